//! `cel-recorder`: records a domain's services into an MCAP file (docs/recording.md). An
//! observer: it only subscribes, so a slow disk never stalls the pipeline; what it misses is
//! counted. The supervisor starts it for `cel run --record`; it can also be started by hand
//! beside a running pipeline. SIGTERM or SIGINT finish the file (summary and footer); after a
//! SIGKILL the file reads back up to its last flush (every second).

use cel_recorder::{RecordError, RecordOptions, Recorder};
use cel_stage::{Input, StageError, Wakeable};
use clap::Parser;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use shared_types::*;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(about = "Record a pipeline's services into an MCAP file that Foxglove opens")]
struct Args {
    /// The domain of the pipeline to record (as `cel status` lists it).
    #[arg(long)]
    domain: String,
    /// How the pipeline carries its data services (`cel run --transport`): `iceoryx2` or
    /// `uds` (the recorder then connects to their sockets as an observer).
    #[arg(long, default_value = "iceoryx2", value_name = "iceoryx2|uds")]
    transport: Transport,
    /// The MCAP file to write.
    #[arg(long)]
    out: PathBuf,
    /// Write every n-th camera frame (1 = every frame).
    #[arg(long, default_value_t = 3)]
    every: u64,
    /// Stop writing images past this many MB of recording (the small channels go on).
    #[arg(long, default_value_t = 512)]
    cap_mb: u64,
    /// Write a JSON summary of what was recorded here when done.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Also record every sample of the small services (world, similarity, fused, decision,
    /// action) byte for byte on `/cel/contract/<service>`, for `cel replay`.
    #[arg(long)]
    contract: bool,
    /// Carry a file in the recording as an attachment, `NAME=PATH` (repeatable; `cel run`
    /// attaches the stages' configuration files as `config/<stage>.toml`).
    #[arg(long, value_name = "NAME=PATH")]
    attach: Vec<String>,
    /// Create this file once every subscription is open (`cel run` waits for it before the
    /// first episode, so nothing of the run is missed).
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

/// Why the recorder could not start or finish its file; each says what failed and where.
#[derive(Debug, thiserror::Error)]
enum RecorderError {
    /// A bad argument, said with its flag (exit 2).
    #[error("{0}")]
    Usage(String),
    /// `--domain` is not a domain name (exit 2).
    #[error("--domain: {0}")]
    Domain(#[source] shared_types::DomainError),
    /// A file to attach that cannot be read (exit 2).
    #[error("--attach {arg}: {path}: {source}")]
    Attach {
        arg: String,
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The domain's iceoryx2 configuration could not be built.
    #[error("iceoryx2 config: {0}")]
    Config(#[source] shared_types::ServiceError),
    /// The recorder's node or wait set, as the stage library reports them.
    #[error(transparent)]
    Stage(#[from] StageError),
    /// The recorder's subscriber on a service could not be opened.
    #[error("{service}: {source}")]
    Subscribe {
        service: &'static str,
        #[source]
        source: StageError,
    },
    /// A file the recorder writes: the recording, the ready file, the summary.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The recording could not be written.
    #[error(transparent)]
    Record(#[from] RecordError),
}

impl RecorderError {
    /// Bad input exits 2 (and leaves no file), anything else 1.
    fn exit_code(&self) -> u8 {
        match self {
            RecorderError::Usage(_) | RecorderError::Domain(_) | RecorderError::Attach { .. } => 2,
            _ => 1,
        }
    }

    /// The file at `path` could not be created or written.
    fn io(path: &Path, source: std::io::Error) -> Self {
        RecorderError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// After `written` (its Foxglove message), `m`'s bytes on its raw contract channel when `raw`.
fn also_raw<T: Message, W: std::io::Write + std::io::Seek>(
    rec: &mut Recorder<W>,
    m: &cel_stage::Received<T>,
    raw: bool,
    written: Result<(), RecordError>,
) -> Result<(), RecordError> {
    written?;
    if raw {
        rec.contract(T::SERVICE, T::contract_type_name(), m.header(), m.bytes())?;
    }
    Ok(())
}

/// The recorder's subscriber on `T`'s service; an error names the contract's service.
fn subscribe<T: Message>(
    node: &Node<ipc::Service>,
    domain: &Domain,
) -> Result<Input<T>, RecorderError> {
    Input::open_standalone(node, domain).map_err(|source| RecorderError::Subscribe {
        service: T::SERVICE,
        source,
    })
}

/// A file to carry in the recording: its name, media type and bytes.
struct Attachment {
    name: String,
    media: &'static str,
    data: Vec<u8>,
}

/// The arguments checked before anything is created: bad input exits 2 and leaves no file.
fn check(args: &Args) -> Result<(Domain, Vec<Attachment>), RecorderError> {
    if args.every == 0 {
        return Err(RecorderError::Usage("--every must be at least 1".into()));
    }
    let domain = Domain::new(&args.domain)
        .map_err(RecorderError::Domain)?
        .with_transport(args.transport);
    let mut attachments = Vec::new();
    for a in &args.attach {
        let (name, path) = a
            .split_once('=')
            .ok_or_else(|| RecorderError::Usage(format!("--attach {a}: want NAME=PATH")))?;
        let data = std::fs::read(path).map_err(|source| RecorderError::Attach {
            arg: a.clone(),
            path: path.to_string(),
            source,
        })?;
        let media = if path.ends_with(".toml") {
            "application/toml"
        } else {
            "application/octet-stream"
        };
        attachments.push(Attachment {
            name: name.to_string(),
            media,
            data,
        });
    }
    Ok((domain, attachments))
}

fn main() -> ExitCode {
    let args = Args::parse();
    match check(&args).and_then(|(domain, attachments)| run(&args, &domain, &attachments)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cel-recorder: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

fn run(args: &Args, domain: &Domain, attachments: &[Attachment]) -> Result<(), RecorderError> {
    let config = domain.iceoryx_config().map_err(RecorderError::Config)?;
    let file = std::fs::File::create(&args.out).map_err(|e| RecorderError::io(&args.out, e))?;
    let mut rec = Recorder::new(
        std::io::BufWriter::with_capacity(1 << 20, file),
        RecordOptions {
            every_nth_frame: args.every,
            image_cap_bytes: args.cap_mb.saturating_mul(1024 * 1024),
            ..RecordOptions::default()
        },
    )?;
    let node_error = |e: cel_stage::Iceoryx2Error| StageError::Node {
        name: "cel-recorder".into(),
        source: e,
    };
    let node = NodeBuilder::new()
        .name(
            &"cel-recorder"
                .try_into()
                .map_err(|e| node_error(Box::new(e)))?,
        )
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| node_error(Box::new(e)))?;
    let frames: Input<Frame> = subscribe(&node, domain)?;
    let similarity: Input<SimilarityMap> = subscribe(&node, domain)?;
    let fused: Input<FusedState> = subscribe(&node, domain)?;
    let decisions: Input<Decision> = subscribe(&node, domain)?;
    let actions: Input<Action> = subscribe(&node, domain)?;
    let truth: Input<Truth> = subscribe(&node, domain)?;
    let world: Input<WorldMap> = subscribe(&node, domain)?;
    let heartbeats: Input<Heartbeat> = subscribe(&node, domain)?;
    for a in attachments {
        rec.attach(&a.name, a.media, &a.data)?;
    }
    if let Some(path) = &args.ready_file {
        std::fs::write(path, b"ready\n").map_err(|e| RecorderError::io(path, e))?;
    }
    let raw = args.contract;

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| StageError::WaitSet(Box::new(e)))?;
    let wake_on: [&dyn Wakeable; 2] = [&frames, &truth];
    let mut guards = Vec::new();
    for w in wake_on {
        guards.push(
            waitset
                .attach_notification(w.listener())
                .map_err(|e| StageError::WaitSet(Box::new(e)))?,
        );
    }
    // The small channels and the heartbeats are read on every wake-up and at least this often.
    let tick = waitset
        .attach_interval(Duration::from_millis(20))
        .map_err(|e| StageError::WaitSet(Box::new(e)))?;
    let mut last_flush = Instant::now();
    // The stages' lifecycle as their heartbeats show it: (stage) -> (pid, state).
    let mut seen: std::collections::BTreeMap<u32, (u32, u32, u64)> = Default::default();
    let mut error: Option<RecorderError> = None;
    loop {
        let result = waitset.wait_and_process_once(|_| CallbackProgression::Continue);
        match result {
            Ok(WaitSetRunResult::TerminationRequest) | Ok(WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => {
                error = Some(StageError::WaitSet(Box::new(e)).into());
                break;
            }
        }
        let mut fail = |r: Result<(), RecordError>| {
            if let Err(e) = r {
                error.get_or_insert(e.into());
            }
        };
        for w in [
            &frames as &dyn Wakeable,
            &truth,
            &similarity,
            &fused,
            &decisions,
            &actions,
            &world,
            &heartbeats,
        ] {
            w.drain_events();
        }
        let _ = world.take_all(|m| {
            let r = rec.world(&m);
            fail(also_raw(&mut rec, &m, raw, r))
        });
        let _ = truth.take_all(|m| fail(rec.truth(&m)));
        let _ = frames.take_all(|m| fail(rec.frame(&m)));
        let _ = similarity.take_all(|m| {
            let r = rec.similarity(&m);
            fail(also_raw(&mut rec, &m, raw, r))
        });
        let _ = fused.take_all(|m| {
            let r = rec.fused(&m);
            fail(also_raw(&mut rec, &m, raw, r))
        });
        let _ = decisions.take_all(|m| {
            let r = rec.decision(&m);
            fail(also_raw(&mut rec, &m, raw, r))
        });
        let _ = actions.take_all(|m| {
            let r = rec.action(&m);
            fail(also_raw(&mut rec, &m, raw, r))
        });
        let mut beats = Vec::new();
        let _ = heartbeats.take_all(|hb| beats.push(*hb));
        for hb in beats {
            let name = StageId::from_u32(hb.stage).map_or("stage", |s| s.name());
            let before = seen.insert(hb.stage, (hb.pid, hb.state, hb.time_ns));
            let message = match before {
                None if hb.state == stage_state::READY => Some(format!("ready (pid {})", hb.pid)),
                Some((pid, _, _)) if pid != hb.pid => {
                    Some(format!("new process (pid {}, was {pid})", hb.pid))
                }
                Some((_, state, _)) if state != hb.state && hb.state == stage_state::READY => {
                    Some(format!("ready (pid {})", hb.pid))
                }
                Some((_, state, _)) if state != hb.state && hb.state == stage_state::STOPPING => {
                    Some(format!("stopping (pid {})", hb.pid))
                }
                _ => None,
            };
            if let Some(m) = message {
                fail(rec.event(hb.time_ns, 2, name, &m));
            }
        }
        if error.is_some() {
            break;
        }
        if last_flush.elapsed() >= Duration::from_secs(1) {
            if let Err(e) = rec.flush() {
                error = Some(e.into());
                break;
            }
            last_flush = Instant::now();
        }
    }
    drop(tick);
    drop(guards);
    let stats = rec.finish()?;
    if let Some(path) = &args.stats {
        let json = format!(
            "{{\"messages\": {}, \"bytes\": {}, \"images\": {}, \"images_skipped\": {}, \"images_capped\": {}, \"dropped\": {}}}\n",
            stats.messages,
            stats.bytes,
            stats.images,
            stats.images_skipped,
            stats.images_capped,
            stats.dropped
        );
        std::fs::write(path, json).map_err(|e| RecorderError::io(path, e))?;
    }
    match error {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;
    use std::io::ErrorKind;

    /// A path in a directory that does not exist.
    fn nowhere(file: &str) -> PathBuf {
        std::env::temp_dir()
            .join(format!("cel-recorder-unit-{}", std::process::id()))
            .join("missing")
            .join(file)
    }

    fn args(extra: &[&str]) -> Args {
        let out = nowhere("r.mcap");
        let mut argv = vec!["cel-recorder", "--domain", "cel-recorder-unit", "--out"];
        argv.push(out.to_str().expect("a UTF-8 temp dir"));
        argv.extend_from_slice(extra);
        Args::try_parse_from(argv).expect("the arguments parse")
    }

    #[test]
    fn an_attachment_that_cannot_be_read_names_flag_and_path_keeps_the_io_error_and_exits_2() {
        let missing = nowhere("x.toml");
        let arg = format!("config/x.toml={}", missing.display());
        let e = check(&args(&["--attach", &arg])).err().expect("refused");
        assert_eq!(e.exit_code(), 2);
        let text = e.to_string();
        assert!(
            text.starts_with(&format!("--attach {arg}: {}: ", missing.display())),
            "{text}"
        );
        let io = e.source().and_then(|s| s.downcast_ref::<std::io::Error>());
        assert_eq!(io.map(std::io::Error::kind), Some(ErrorKind::NotFound));
    }

    #[test]
    fn a_domain_that_is_no_name_keeps_the_domain_error_and_exits_2() {
        let mut bad = args(&[]);
        bad.domain = "bad_domain".into();
        let e = check(&bad).err().expect("refused");
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().starts_with("--domain: "), "{e}");
        let source = e.source().and_then(|s| s.downcast_ref::<DomainError>());
        assert!(matches!(source, Some(DomainError::BadCharacter(_))), "{e}");
    }

    #[test]
    fn a_recording_that_cannot_be_created_names_its_path_keeps_the_io_error_and_exits_1() {
        let a = args(&[]);
        let (domain, attachments) = check(&a).expect("good arguments");
        let e = run(&a, &domain, &attachments).expect_err("its directory does not exist");
        assert_eq!(e.exit_code(), 1);
        let text = e.to_string();
        assert!(
            text.starts_with(&format!("{}: ", a.out.display())),
            "{text}"
        );
        let io = e.source().and_then(|s| s.downcast_ref::<std::io::Error>());
        assert_eq!(io.map(std::io::Error::kind), Some(ErrorKind::NotFound));
    }

    #[test]
    fn a_wait_set_error_still_says_wait_set_keeps_the_iceoryx2_error_and_exits_1() {
        let iceoryx2 = FileName::new(b"no/slash").expect_err("a file name has no '/'");
        let e = RecorderError::from(StageError::WaitSet(Box::new(iceoryx2)));
        assert_eq!(e.exit_code(), 1);
        assert!(e.to_string().starts_with("wait set: "), "{e}");
        let source = e
            .source()
            .and_then(|s| s.downcast_ref::<SemanticStringError>());
        assert!(source.is_some(), "{e}");
    }
}
