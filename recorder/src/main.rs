//! `cel-recorder`: records a domain's services into an MCAP file (docs/recording.md). An
//! observer: it only subscribes, so a slow disk never stalls the pipeline; what it misses is
//! counted. The supervisor starts it for `cel run --record`; it can also be started by hand
//! beside a running pipeline. SIGTERM or SIGINT finish the file (summary and footer); after a
//! SIGKILL the file reads back up to its last flush (every second).

use cel_recorder::{RecordOptions, Recorder};
use cel_stage::{Input, Wakeable};
use clap::Parser;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use shared_types::*;
use std::path::PathBuf;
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

/// After `written` (its Foxglove message), `m`'s bytes on its raw contract channel when `raw`.
fn also_raw<T: Message, W: std::io::Write + std::io::Seek>(
    rec: &mut Recorder<W>,
    m: &cel_stage::Received<T>,
    raw: bool,
    written: Result<(), cel_recorder::RecordError>,
) -> Result<(), cel_recorder::RecordError> {
    written?;
    if raw {
        rec.contract(T::SERVICE, T::contract_type_name(), m.header(), m.bytes())?;
    }
    Ok(())
}

/// The recorder's subscriber on `T`'s service; an error is prefixed by the contract's name.
fn subscribe<T: Message>(node: &Node<ipc::Service>, domain: &Domain) -> Result<Input<T>, String> {
    Input::open_standalone(node, domain).map_err(|e| format!("{}: {e}", T::SERVICE))
}

/// A file to carry in the recording: its name, media type and bytes.
struct Attachment {
    name: String,
    media: &'static str,
    data: Vec<u8>,
}

/// The arguments checked before anything is created: bad input exits 2 and leaves no file.
fn check(args: &Args) -> Result<(Domain, Vec<Attachment>), String> {
    if args.every == 0 {
        return Err("--every must be at least 1".into());
    }
    let domain = Domain::new(&args.domain)
        .map_err(|e| format!("--domain: {e}"))?
        .with_transport(args.transport);
    let mut attachments = Vec::new();
    for a in &args.attach {
        let (name, path) = a
            .split_once('=')
            .ok_or_else(|| format!("--attach {a}: want NAME=PATH"))?;
        let data = std::fs::read(path).map_err(|e| format!("--attach {a}: {path}: {e}"))?;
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
    let (domain, attachments) = match check(&args) {
        Ok(checked) => checked,
        Err(e) => {
            eprintln!("cel-recorder: {e}");
            return ExitCode::from(2);
        }
    };
    match run(&args, &domain, &attachments) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cel-recorder: {e}");
            ExitCode::from(1)
        }
    }
}

fn run(args: &Args, domain: &Domain, attachments: &[Attachment]) -> Result<(), String> {
    let config = domain
        .iceoryx_config()
        .map_err(|e| format!("iceoryx2 config: {e}"))?;
    let file =
        std::fs::File::create(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    let mut rec = Recorder::new(
        std::io::BufWriter::with_capacity(1 << 20, file),
        RecordOptions {
            every_nth_frame: args.every,
            image_cap_bytes: args.cap_mb.saturating_mul(1024 * 1024),
            ..RecordOptions::default()
        },
    )
    .map_err(|e| e.to_string())?;
    let node = NodeBuilder::new()
        .name(&"cel-recorder".try_into().map_err(|e| format!("{e:?}"))?)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| format!("cannot create the recorder's node: {e:?}"))?;
    let frames: Input<Frame> = subscribe(&node, domain)?;
    let similarity: Input<SimilarityMap> = subscribe(&node, domain)?;
    let fused: Input<FusedState> = subscribe(&node, domain)?;
    let decisions: Input<Decision> = subscribe(&node, domain)?;
    let actions: Input<Action> = subscribe(&node, domain)?;
    let truth: Input<Truth> = subscribe(&node, domain)?;
    let world: Input<WorldMap> = subscribe(&node, domain)?;
    let heartbeats: Input<Heartbeat> = subscribe(&node, domain)?;
    for a in attachments {
        rec.attach(&a.name, a.media, &a.data)
            .map_err(|e| e.to_string())?;
    }
    if let Some(path) = &args.ready_file {
        std::fs::write(path, b"ready\n").map_err(|e| format!("{}: {e}", path.display()))?;
    }
    let raw = args.contract;

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| format!("wait set: {e:?}"))?;
    let wake_on: [&dyn Wakeable; 2] = [&frames, &truth];
    let mut guards = Vec::new();
    for w in wake_on {
        guards.push(
            waitset
                .attach_notification(w.listener())
                .map_err(|e| format!("wait set: {e:?}"))?,
        );
    }
    // The small channels and the heartbeats are read on every wake-up and at least this often.
    let tick = waitset
        .attach_interval(Duration::from_millis(20))
        .map_err(|e| format!("wait set: {e:?}"))?;
    let mut last_flush = Instant::now();
    // The stages' lifecycle as their heartbeats show it: (stage) -> (pid, state).
    let mut seen: std::collections::BTreeMap<u32, (u32, u32, u64)> = Default::default();
    let mut error: Option<String> = None;
    loop {
        let result = waitset.wait_and_process_once(|_| CallbackProgression::Continue);
        match result {
            Ok(WaitSetRunResult::TerminationRequest) | Ok(WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => {
                error = Some(format!("wait set: {e:?}"));
                break;
            }
        }
        let mut fail = |r: Result<(), cel_recorder::RecordError>| {
            if let Err(e) = r {
                error.get_or_insert(e.to_string());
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
                error = Some(e.to_string());
                break;
            }
            last_flush = Instant::now();
        }
    }
    drop(tick);
    drop(guards);
    let stats = rec.finish().map_err(|e| e.to_string())?;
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
        std::fs::write(path, json).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    match error {
        Some(e) => Err(e),
        None => Ok(()),
    }
}
