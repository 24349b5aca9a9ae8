//! `cel replay`: one stage's recorded inputs fed to a live candidate in lockstep, and its
//! answers compared with the recorded ones (issue 17; docs/recording.md, "Replay").
//!
//! A recording made with `cel run --record PATH` carries every sample of the small services
//! byte for byte (`/cel/contract/<service>`, see `cel_recorder`) and the stages' configuration
//! files. Replay starts the candidate alone in a fresh domain with the recorded `[run]` and
//! `[stage]` configuration, plays the stage's neighbours from the recording (each input waits
//! for its answer, so the candidate sees exactly the sequence the recorded stage saw), and
//! compares every answer field by field with the recorded one, leaf by leaf through the
//! contract's field tables (`shared_types::contract`), except the trace stamps (times of this
//! replay). Floats compare exactly, or within `--tolerance`.
//!
//! Stages whose inputs are recorded in full: memory (similarity -> fused), cognition (world
//! and fused -> decision) and policy (decision -> action). Perception's input is the camera
//! frame, recorded as an image every n-th frame, and the simulator's the supervisor's control
//! with the actions: they are refused with that reason.

use crate::harness_error::{iceoryx2, port, HarnessError};
use crate::pipeline::{resolve_command, RestartPolicy, StageSpec};
use crate::supervisor::Supervisor;
use cel_stage::{Input, Output, Wakeable};
use iceoryx2::prelude::*;
use shared_types::contract::{types, TypeInfo};
use shared_types::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Why a replay could not be carried out (not a difference found).
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Bad input: the file, the stage, the command (exit 2).
    #[error("{0}")]
    BadInput(String),
    /// The harness could not go on, with no error underneath: the candidate never came up, a
    /// recording that does not fit.
    #[error("{0}")]
    Setup(String),
    /// The harness's iceoryx2 configuration, node, wait set or ports, or the candidate's
    /// process.
    #[error(transparent)]
    Harness(#[from] HarnessError),
    /// A recorded sample could not be sent to the candidate on `service`.
    #[error("sending {service}: {source}")]
    Send {
        service: &'static str,
        #[source]
        source: cel_stage::StageError,
    },
}

/// `bytes` sent as a message of `T` on the harness's port, if it has one.
fn publish<T: Message>(port: Option<&Output<T>>, bytes: &[u8]) -> Option<Result<(), ReplayError>> {
    port.map(|o| {
        o.publish_bytes(bytes)
            .map(drop)
            .map_err(|source| ReplayError::Send {
                service: T::SERVICE,
                source,
            })
    })
}

/// What to replay and how.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub recording: PathBuf,
    pub stage: StageId,
    /// The candidate's program and arguments; empty: the stage's own binary (`cel-memory`, ...).
    pub command: Vec<String>,
    /// Largest absolute difference of a float that still counts as equal (0: exact).
    pub tolerance: f64,
    /// Only this episode of the recording.
    pub episode: Option<u32>,
    /// At most this many inputs answered.
    pub max_frames: Option<u64>,
    /// Changes to the recorded `[stage]` configuration: dotted key, value.
    pub settings: Vec<(String, toml::Value)>,
    pub domain: Domain,
    /// Directory for the candidate's configuration and log.
    pub work_dir: PathBuf,
    pub startup_timeout: Duration,
    pub answer_timeout: Duration,
    pub stop_grace: Duration,
    pub log_level: String,
}

/// One field that differs.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Difference {
    pub episode: u32,
    pub frame_id: u64,
    /// The leaf's path in the message (`fused[112]`, `peaks.peaks[0].value`).
    pub field: String,
    pub recorded: String,
    pub candidate: String,
    /// Leaves of this answer that differ.
    pub fields_differing: usize,
}

/// What a replay found.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReplayReport {
    pub recording: String,
    pub stage: String,
    pub command: String,
    pub tolerance: f64,
    pub episodes: Vec<u32>,
    /// Inputs sent (the driving input's and the others', e.g. cognition's world).
    pub inputs_sent: u64,
    /// Driving inputs left out because the recording holds no answer to them (the stage
    /// skipped them live, or the recorder missed the answer).
    pub inputs_without_recorded_answer: u64,
    pub answers: u64,
    pub answers_equal: u64,
    pub answers_differing: u64,
    /// Inputs the candidate did not answer within the answer timeout.
    pub answers_missing: u64,
    /// Per top-level field, the answers in which it differs.
    pub differing_fields: BTreeMap<String, u64>,
    pub first_difference: Option<Difference>,
    /// Why the replay stopped early, if it did.
    pub stopped: Option<String>,
    /// The recording ended in a damaged record (a recorder killed mid-write): what came
    /// before it was replayed.
    pub truncated: Option<String>,
    pub seconds: f64,
    pub frames_per_second: f64,
    pub log: String,
    pub passed: bool,
}

impl ReplayReport {
    pub fn render_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "replay of {} into {} ({})",
            self.recording, self.stage, self.command
        );
        if let Some(t) = &self.truncated {
            let _ = writeln!(s, "  note: {t}");
        }
        let _ = writeln!(
            s,
            "  episodes {:?}: {} answers, {} equal, {} differing, {} missing; {} inputs sent, {} left out (no recorded answer)",
            self.episodes,
            self.answers,
            self.answers_equal,
            self.answers_differing,
            self.answers_missing,
            self.inputs_sent,
            self.inputs_without_recorded_answer
        );
        let _ = writeln!(
            s,
            "  {:.2} s, {:.0} frames/s; floats compared {}",
            self.seconds,
            self.frames_per_second,
            if self.tolerance > 0.0 {
                format!("within {}", self.tolerance)
            } else {
                "exactly".into()
            }
        );
        if let Some(d) = &self.first_difference {
            let _ = writeln!(
                s,
                "  first difference: episode {} frame {}: {}: recorded {}, candidate {} ({} field(s) of that answer differ)",
                d.episode, d.frame_id, d.field, d.recorded, d.candidate, d.fields_differing
            );
            let fields: Vec<String> = self
                .differing_fields
                .iter()
                .map(|(k, v)| format!("{k} ({v})"))
                .collect();
            let _ = writeln!(s, "  differing fields (answers): {}", fields.join(", "));
        }
        if let Some(why) = &self.stopped {
            let _ = writeln!(s, "  stopped: {why}");
        }
        let _ = writeln!(s, "  candidate log: {}", self.log);
        let _ = writeln!(
            s,
            "{}",
            if self.passed {
                "PASS: every answer as recorded"
            } else {
                "FAIL"
            }
        );
        s
    }
}

// ---------------------------------------------------------------------------------------
// Reading the recording

/// One recorded sample of a contract service.
#[derive(Debug, Clone)]
struct Recorded {
    service: String,
    bytes: Vec<u8>,
}

impl Recorded {
    fn episode(&self) -> u32 {
        read_u32(&self.bytes, core::mem::offset_of!(Header, episode))
    }
    fn frame_id(&self) -> u64 {
        read_u64(&self.bytes, core::mem::offset_of!(Header, frame_id))
    }
}

fn read_u32(b: &[u8], at: usize) -> u32 {
    b.get(at..at + 4)
        .and_then(|s| s.try_into().ok())
        .map_or(0, u32::from_le_bytes)
}

fn read_u64(b: &[u8], at: usize) -> u64 {
    b.get(at..at + 8)
        .and_then(|s| s.try_into().ok())
        .map_or(0, u64::from_le_bytes)
}

/// What replay needs of a recording.
struct Recording {
    /// The contract samples in the order they were recorded.
    samples: Vec<Recorded>,
    /// Attachments by name.
    attachments: BTreeMap<String, Vec<u8>>,
    truncated: Option<String>,
}

fn read_recording(path: &Path) -> Result<Recording, ReplayError> {
    let bytes = std::fs::read(path)
        .map_err(|e| ReplayError::BadInput(format!("{}: {e}", path.display())))?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(ReplayError::BadInput(format!(
            "{}: not an MCAP file (it does not begin with the MCAP magic)",
            path.display()
        )));
    }
    let reader = mcap::read::ChunkFlattener::new(&bytes)
        .map_err(|e| ReplayError::BadInput(format!("{}: not an MCAP file: {e}", path.display())))?;
    let mut topics: HashMap<u16, Option<String>> = HashMap::new();
    let mut rec = Recording {
        samples: Vec::new(),
        attachments: BTreeMap::new(),
        truncated: None,
    };
    let prefix = cel_recorder::contract_topic("");
    for record in reader {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                rec.truncated = Some(format!(
                    "the recording ends in a damaged record ({e}); what comes before it is replayed"
                ));
                break;
            }
        };
        match record {
            mcap::records::Record::Channel(c) => {
                let service = (c.message_encoding == cel_recorder::CONTRACT_ENCODING)
                    .then(|| c.topic.strip_prefix(&prefix).map(str::to_string))
                    .flatten();
                topics.insert(c.id, service);
            }
            mcap::records::Record::Message { header, data } => {
                if let Some(Some(service)) = topics.get(&header.channel_id) {
                    rec.samples.push(Recorded {
                        service: service.clone(),
                        bytes: data.into_owned(),
                    });
                }
            }
            mcap::records::Record::Attachment { header, data, .. } => {
                rec.attachments.insert(header.name, data.into_owned());
            }
            _ => {}
        }
    }
    Ok(rec)
}

// ---------------------------------------------------------------------------------------
// Comparing answers leaf by leaf

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    U8,
    U32,
    I32,
    U64,
    F32,
    /// A type this table does not know: compared byte for byte.
    Bytes(usize),
}

/// One scalar of a message: where it is and what it is.
#[derive(Debug, Clone)]
struct Leaf {
    path: String,
    /// Its top-level field (for the per-field counts).
    top: String,
    offset: usize,
    kind: Kind,
}

/// Array lengths the contract's types are written with.
fn constant(name: &str) -> Option<usize> {
    if let Ok(n) = name.parse() {
        return Some(n);
    }
    Some(match name {
        "GRID_CELLS" => GRID_CELLS,
        "HISTORY" => HISTORY,
        "MAX_PEAKS" => MAX_PEAKS,
        "MAX_TRACE" => MAX_TRACE,
        "POLICY_STATE_DIM" => POLICY_STATE_DIM,
        "MAX_OBSTACLES" => MAX_OBSTACLES,
        _ => return None,
    })
}

/// `[T; N]` as (T, N).
fn array_of(ty: &str) -> Option<(&str, usize)> {
    let inner = ty.strip_prefix('[')?.strip_suffix(']')?;
    let (elem, n) = inner.rsplit_once(';')?;
    Some((elem.trim(), constant(n.trim())?))
}

fn primitive(ty: &str) -> Option<Kind> {
    Some(match ty {
        "u8" => Kind::U8,
        "u32" => Kind::U32,
        "i32" => Kind::I32,
        "u64" => Kind::U64,
        "f32" => Kind::F32,
        _ => return None,
    })
}

/// Appends the leaves of a value of type `ty` (`size` bytes at `offset`) named `path`.
fn leaves_of(
    all: &[TypeInfo],
    ty: &str,
    size: usize,
    offset: usize,
    path: String,
    top: &str,
    out: &mut Vec<Leaf>,
) {
    let push = |out: &mut Vec<Leaf>, path: String, kind: Kind| {
        out.push(Leaf {
            path,
            top: top.to_string(),
            offset,
            kind,
        })
    };
    if let Some(kind) = primitive(ty) {
        push(out, path, kind);
    } else if let Some((elem, n)) = array_of(ty) {
        let step = size.checked_div(n).unwrap_or(0);
        for i in 0..n {
            leaves_of(
                all,
                elem,
                step,
                offset + i * step,
                format!("{path}[{i}]"),
                top,
                out,
            );
        }
    } else if let Some(t) = all.iter().find(|t| t.name == ty) {
        for f in &t.fields {
            if f.name.starts_with("_pad") || f.name.starts_with("_reserved") {
                continue;
            }
            leaves_of(
                all,
                f.ty,
                f.size,
                offset + f.offset,
                format!("{path}.{}", f.name),
                top,
                out,
            );
        }
    } else {
        push(out, path, Kind::Bytes(size));
    }
}

/// The leaves of message type `rust_type` that a replay compares: all but the trace (times of
/// the replay) and the padding.
fn compared_leaves(rust_type: &str) -> Vec<Leaf> {
    let all = types();
    let mut out = Vec::new();
    if let Some(t) = all.iter().find(|t| t.name == rust_type) {
        for f in &t.fields {
            if f.name.starts_with("_pad") || f.name.starts_with("_reserved") {
                continue;
            }
            leaves_of(
                &all,
                f.ty,
                f.size,
                f.offset,
                f.name.to_string(),
                f.name,
                &mut out,
            );
        }
    }
    out.retain(|l| !l.path.starts_with("header.trace"));
    out
}

/// The value of `leaf` in `b`, as text, and whether two of them are equal.
fn leaf_value(b: &[u8], leaf: &Leaf) -> String {
    let at = leaf.offset;
    match leaf.kind {
        Kind::U8 => b.get(at).map_or("?".into(), |v| v.to_string()),
        Kind::U32 => read_u32(b, at).to_string(),
        Kind::I32 => (read_u32(b, at) as i32).to_string(),
        Kind::U64 => read_u64(b, at).to_string(),
        Kind::F32 => format!("{:?}", f32::from_bits(read_u32(b, at))),
        Kind::Bytes(n) => format!("{:02x?}", b.get(at..at + n).unwrap_or(&[])),
    }
}

fn leaf_equal(a: &[u8], b: &[u8], leaf: &Leaf, tolerance: f64) -> bool {
    let at = leaf.offset;
    match leaf.kind {
        Kind::F32 => {
            let (x, y) = (
                f32::from_bits(read_u32(a, at)),
                f32::from_bits(read_u32(b, at)),
            );
            x == y || (x.is_nan() && y.is_nan()) || ((x - y).abs() as f64) <= tolerance
        }
        Kind::U8 => a.get(at) == b.get(at),
        Kind::U32 | Kind::I32 => read_u32(a, at) == read_u32(b, at),
        Kind::U64 => read_u64(a, at) == read_u64(b, at),
        Kind::Bytes(n) => a.get(at..at + n) == b.get(at..at + n),
    }
}

// ---------------------------------------------------------------------------------------
// Driving the candidate

/// The services of a replayable stage: the inputs it reads (the first drives an answer), the
/// answer.
fn replay_services(stage: StageId) -> Result<(&'static [&'static str], &'static str), String> {
    match stage {
        StageId::Memory => Ok((&[SimilarityMap::SERVICE], FusedState::SERVICE)),
        StageId::Cognition => Ok((&[FusedState::SERVICE, WorldMap::SERVICE], Decision::SERVICE)),
        StageId::Policy => Ok((&[Decision::SERVICE], Action::SERVICE)),
        StageId::Perception => Err("perception's input is the camera frame, which a recording holds only as an image of every n-th frame: replay feeds memory, cognition or policy".into()),
        StageId::Simulator => Err("the simulator's inputs are the supervisor's control and the actions, and its answer a rendered world: replay feeds memory, cognition or policy".into()),
        StageId::Supervisor => Err("the supervisor is not a stage".into()),
    }
}

/// The candidate's `[run]` and `[stage]` tables from the recorded configuration file.
fn recorded_config(
    rec: &Recording,
    stage: StageId,
    path: &Path,
) -> Result<(shared_types::RunSection, toml::Table), ReplayError> {
    let name = cel_recorder::config_attachment(stage.name());
    let data = rec.attachments.get(&name).ok_or_else(|| {
        ReplayError::BadInput(format!(
            "{}: no {name} attached: record with `cel run --record PATH` (or --record-contract) to replay a stage",
            path.display()
        ))
    })?;
    let text = std::str::from_utf8(data)
        .map_err(|e| ReplayError::BadInput(format!("{}: {name}: {e}", path.display())))?;
    let mut table: toml::Table = text
        .parse()
        .map_err(|e| ReplayError::BadInput(format!("{}: {name}: {e}", path.display())))?;
    let take = |t: &mut toml::Table, key: &str| match t.remove(key) {
        Some(toml::Value::Table(t)) => t,
        _ => toml::Table::new(),
    };
    let run: shared_types::RunSection = take(&mut table, "run")
        .try_into()
        .map_err(|e| ReplayError::BadInput(format!("{}: {name}: [run]: {e}", path.display())))?;
    let stage_table = take(&mut table, "stage");
    Ok((run, stage_table))
}

/// The typed ports of one replay.
trait Feed {
    fn send(&self, service: &str, bytes: &[u8]) -> Result<(), ReplayError>;
    /// Every answer waiting: (episode, frame id, bytes).
    fn answers(&self, out: &mut Vec<(u32, u64, Vec<u8>)>);
    fn answer_listener(&self) -> &dyn Wakeable;
}

struct Ports<A: Message> {
    similarity: Option<Output<SimilarityMap>>,
    fused: Option<Output<FusedState>>,
    world: Option<Output<WorldMap>>,
    decision: Option<Output<Decision>>,
    answer: Input<A>,
}

impl<A: Message> Feed for Ports<A> {
    fn send(&self, service: &str, bytes: &[u8]) -> Result<(), ReplayError> {
        let sent = match service {
            s if s == SimilarityMap::SERVICE => publish(self.similarity.as_ref(), bytes),
            s if s == FusedState::SERVICE => publish(self.fused.as_ref(), bytes),
            s if s == WorldMap::SERVICE => publish(self.world.as_ref(), bytes),
            s if s == Decision::SERVICE => publish(self.decision.as_ref(), bytes),
            _ => None,
        };
        sent.unwrap_or_else(|| {
            Err(ReplayError::Setup(format!(
                "sending {service}: no port for {service}"
            )))
        })
    }
    fn answers(&self, out: &mut Vec<(u32, u64, Vec<u8>)>) {
        self.answer.drain_events();
        let _ = self
            .answer
            .take_all(|m| out.push((m.header().episode, m.header().frame_id, m.bytes().to_vec())));
    }
    fn answer_listener(&self) -> &dyn Wakeable {
        &self.answer
    }
}

fn open_ports(
    stage: StageId,
    node: &Node<ipc::Service>,
    d: &Domain,
) -> Result<Box<dyn Feed>, ReplayError> {
    fn out<T: Message>(
        node: &Node<ipc::Service>,
        d: &Domain,
        as_stage: StageId,
    ) -> Result<Option<Output<T>>, ReplayError> {
        Ok(Some(
            Output::open(node, d, as_stage).map_err(port(T::SERVICE))?,
        ))
    }
    fn answer<T: Message>(node: &Node<ipc::Service>, d: &Domain) -> Result<Input<T>, ReplayError> {
        Ok(Input::open_standalone(node, d).map_err(port(T::SERVICE))?)
    }
    Ok(match stage {
        StageId::Memory => Box::new(Ports::<FusedState> {
            similarity: out(node, d, StageId::Perception)?,
            fused: None,
            world: None,
            decision: None,
            answer: answer(node, d)?,
        }),
        StageId::Cognition => Box::new(Ports::<Decision> {
            similarity: None,
            fused: out(node, d, StageId::Memory)?,
            world: out(node, d, StageId::Simulator)?,
            decision: None,
            answer: answer(node, d)?,
        }),
        _ => Box::new(Ports::<Action> {
            similarity: None,
            fused: None,
            world: None,
            decision: out(node, d, StageId::Cognition)?,
            answer: answer(node, d)?,
        }),
    })
}

/// What a replay feeds and expects, from the recording.
struct ReplayPlan<'r> {
    /// The input services fed; `drive`, the first, is answered.
    inputs: &'static [&'static str],
    drive: &'static str,
    /// The recorded answers, by (episode, frame id); the first if a stage answered twice.
    recorded: HashMap<(u32, u64), &'r Recorded>,
    episodes: Vec<u32>,
    /// The answer's fields compared.
    leaves: Vec<Leaf>,
}

/// The recorded answers, the episodes (only `--episode` if given: it must be there) and the
/// answer's fields.
fn replay_plan<'r>(
    opts: &ReplayOptions,
    rec: &'r Recording,
    inputs: &'static [&'static str],
    answer_service: &'static str,
) -> Result<ReplayPlan<'r>, ReplayError> {
    let drive = inputs[0];
    let mut recorded: HashMap<(u32, u64), &Recorded> = HashMap::new();
    for s in rec.samples.iter().filter(|s| s.service == answer_service) {
        recorded.entry((s.episode(), s.frame_id())).or_insert(s);
    }
    let mut episodes: Vec<u32> = rec
        .samples
        .iter()
        .filter(|s| s.service == drive)
        .map(Recorded::episode)
        .collect();
    episodes.dedup();
    episodes.sort_unstable();
    episodes.dedup();
    if let Some(e) = opts.episode {
        if !episodes.contains(&e) {
            return Err(ReplayError::BadInput(format!(
                "--episode {e}: the recording holds episodes {episodes:?}"
            )));
        }
        episodes = vec![e];
    }
    let answer_type = shared_types::contract::services()
        .into_iter()
        .find(|s| s.service == answer_service)
        .map(|s| s.rust_type)
        .unwrap_or_default();
    Ok(ReplayPlan {
        inputs,
        drive,
        recorded,
        episodes,
        leaves: compared_leaves(answer_type),
    })
}

/// Checks the options and reads the recording: everything that can be refused is refused here
/// (exit 2), before a process starts.
pub fn run(opts: &ReplayOptions) -> Result<ReplayReport, ReplayError> {
    let (inputs, answer_service) = replay_services(opts.stage).map_err(ReplayError::BadInput)?;
    if !(opts.tolerance.is_finite() && opts.tolerance >= 0.0) {
        return Err(ReplayError::BadInput(
            "--tolerance must be a number at least 0".into(),
        ));
    }
    let rec = read_recording(&opts.recording)?;
    if rec.samples.is_empty() {
        return Err(ReplayError::BadInput(format!(
            "{}: no raw contract samples (/cel/contract/...): record with `cel run --record PATH` (or --record-contract) to replay a stage",
            opts.recording.display()
        )));
    }
    let (run_section, mut stage_config) = recorded_config(&rec, opts.stage, &opts.recording)?;
    let plan = replay_plan(opts, &rec, inputs, answer_service)?;
    for (key, value) in &opts.settings {
        set_dotted(&mut stage_config, key, value.clone());
    }
    let spec = candidate_spec(opts, stage_config)?;
    let config = opts.domain.iceoryx_config().map_err(HarnessError::Config)?;
    crate::cleanup::require_fresh(&opts.domain, &config, "replay")
        .map_err(ReplayError::BadInput)?;
    let node = NodeBuilder::new()
        .name(&"cel-replay".try_into().map_err(iceoryx2("node name"))?)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(iceoryx2("cannot create the harness node"))?;
    let mut sup = candidate_supervisor(opts, &spec, &run_section)?;
    let mut report = ReplayReport {
        recording: opts.recording.display().to_string(),
        stage: opts.stage.name().to_string(),
        command: spec.command_text.clone(),
        tolerance: opts.tolerance,
        episodes: plan.episodes.clone(),
        truncated: rec.truncated.clone(),
        log: sup
            .stages
            .first()
            .map(|s| s.log_path.display().to_string())
            .unwrap_or_default(),
        ..ReplayReport::default()
    };
    let result = feed(opts, &rec, &plan, &node, &mut sup, &mut report);
    let _ = sup.stop_all(opts.stop_grace);
    drop(node);
    crate::cleanup::clean_domain(&opts.domain, &config);
    result?;
    report.frames_per_second = if report.seconds > 0.0 {
        report.answers as f64 / report.seconds
    } else {
        0.0
    };
    report.passed = report.stopped.is_none()
        && report.answers > 0
        && report.answers_differing == 0
        && report.answers_missing == 0;
    Ok(report)
}

/// The candidate's supervisor (nothing spawned yet), with the recorded `[run]` section.
fn candidate_supervisor(
    opts: &ReplayOptions,
    spec: &StageSpec,
    run_section: &shared_types::RunSection,
) -> Result<Supervisor, ReplayError> {
    let scenario = run_section
        .scenario
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    let subs = vec![
        ("scenario".to_string(), scenario),
        ("run_dir".to_string(), opts.work_dir.display().to_string()),
        ("domain".to_string(), opts.domain.to_string()),
    ];
    let mut sup = Supervisor::new(
        std::slice::from_ref(spec),
        opts.domain.as_str(),
        &opts.work_dir,
        &opts.log_level,
        run_section,
        subs,
    )
    .map_err(HarnessError::Spawn)?;
    sup.startup_timeout = Duration::from_secs(86_400);
    Ok(sup)
}

/// Opens the harness's ports, starts the candidate and waits for it to be ready, then feeds it
/// the recorded inputs in order, each answer compared with the recorded one.
fn feed(
    opts: &ReplayOptions,
    rec: &Recording,
    plan: &ReplayPlan,
    node: &Node<ipc::Service>,
    sup: &mut Supervisor,
    report: &mut ReplayReport,
) -> Result<(), ReplayError> {
    // Our ports first, so the candidate's inputs are connected when it comes up.
    let ports = open_ports(opts.stage, node, &opts.domain)?;
    let heartbeats: Input<Heartbeat> =
        Input::open_standalone(node, &opts.domain).map_err(port(Heartbeat::SERVICE))?;
    sup.spawn_all().map_err(HarnessError::Spawn)?;
    wait_ready(sup, &heartbeats, opts)?;
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(iceoryx2("wait set"))?;
    let _guard = waitset
        .attach_notification(ports.answer_listener().listener())
        .map_err(iceoryx2("wait set"))?;
    let started = Instant::now();
    let mut got = Vec::new();
    for sample in rec
        .samples
        .iter()
        .filter(|s| plan.inputs.contains(&s.service.as_str()))
        .filter(|s| plan.episodes.contains(&s.episode()))
    {
        if opts.max_frames.is_some_and(|m| report.answers >= m) {
            break;
        }
        let key = (sample.episode(), sample.frame_id());
        let expected = if sample.service == plan.drive {
            match plan.recorded.get(&key) {
                Some(r) => Some(*r),
                None => {
                    report.inputs_without_recorded_answer += 1;
                    continue;
                }
            }
        } else {
            None
        };
        ports.send(&sample.service, &sample.bytes)?;
        report.inputs_sent += 1;
        let Some(expected) = expected else {
            // A state input (cognition's world): read on the candidate's next wake-up,
            // before the input that follows it.
            std::thread::sleep(Duration::from_millis(20));
            continue;
        };
        let Some(answer) = await_answer(&*ports, &waitset, sup, &mut got, key, opts.answer_timeout)
        else {
            report.answers_missing += 1;
            if let Some(e) = sup.stages.first().and_then(|s| s.exits.last()) {
                report.stopped = Some(format!(
                    "the candidate ended at episode {} frame {}: {}",
                    key.0,
                    key.1,
                    e.described()
                ));
                break;
            }
            continue;
        };
        report.answers += 1;
        let (leaves, tolerance) = (&plan.leaves, opts.tolerance);
        compare(report, leaves, key, &expected.bytes, &answer, tolerance);
    }
    report.seconds = started.elapsed().as_secs_f64();
    Ok(())
}

/// The candidate's answer to the input `key`, within `timeout`; none if it did not come or the
/// candidate ended. Answers to other inputs that come meanwhile are dropped.
fn await_answer(
    ports: &dyn Feed,
    waitset: &WaitSet<ipc::Service>,
    sup: &mut Supervisor,
    got: &mut Vec<(u32, u64, Vec<u8>)>,
    key: (u32, u64),
    timeout: Duration,
) -> Option<Vec<u8>> {
    let until = Instant::now() + timeout;
    loop {
        ports.answers(got);
        if let Some(i) = got.iter().position(|(e, f, _)| (*e, *f) == key) {
            return Some(got.swap_remove(i).2);
        }
        got.clear();
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return None;
        }
        let _ = waitset.wait_and_process_once_with_timeout(
            |_| CallbackProgression::Stop,
            left.min(Duration::from_millis(100)),
        );
        let _ = sup.poll();
        if sup.stages.first().is_some_and(|s| !s.exits.is_empty()) {
            return None;
        }
    }
}

fn compare(
    report: &mut ReplayReport,
    leaves: &[Leaf],
    key: (u32, u64),
    recorded: &[u8],
    candidate: &[u8],
    tolerance: f64,
) {
    if candidate.len() != recorded.len() {
        report.answers_differing += 1;
        report.first_difference.get_or_insert(Difference {
            episode: key.0,
            frame_id: key.1,
            field: "(size)".into(),
            recorded: recorded.len().to_string(),
            candidate: candidate.len().to_string(),
            fields_differing: 1,
        });
        return;
    }
    let differing: Vec<&Leaf> = leaves
        .iter()
        .filter(|l| !leaf_equal(recorded, candidate, l, tolerance))
        .collect();
    let Some(first) = differing.first() else {
        report.answers_equal += 1;
        return;
    };
    report.answers_differing += 1;
    let mut tops: Vec<&str> = differing.iter().map(|l| l.top.as_str()).collect();
    tops.dedup();
    for t in tops {
        *report.differing_fields.entry(t.to_string()).or_insert(0) += 1;
    }
    if report.first_difference.is_none() {
        report.first_difference = Some(Difference {
            episode: key.0,
            frame_id: key.1,
            field: first.path.clone(),
            recorded: leaf_value(recorded, first),
            candidate: leaf_value(candidate, first),
            fields_differing: differing.len(),
        });
    }
}

/// Sets `key` (`a.b.c`) in `table`, making the tables on the way.
fn set_dotted(table: &mut toml::Table, key: &str, value: toml::Value) {
    match key.split_once('.') {
        None => {
            table.insert(key.to_string(), value);
        }
        Some((head, rest)) => {
            let entry = table
                .entry(head.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if !entry.is_table() {
                *entry = toml::Value::Table(toml::Table::new());
            }
            if let toml::Value::Table(t) = entry {
                set_dotted(t, rest, value);
            }
        }
    }
}

/// The candidate as the supervisor starts it: no restarts, no deadlines of the supervisor's.
fn candidate_spec(opts: &ReplayOptions, config: toml::Table) -> Result<StageSpec, ReplayError> {
    let default = [format!("cel-{}", opts.stage.name())];
    let command: &[String] = if opts.command.is_empty() {
        &default
    } else {
        &opts.command
    };
    let (program, args) = command
        .split_first()
        .ok_or_else(|| ReplayError::BadInput("an empty command".into()))?;
    let resolved = resolve_command(program, Path::new(".")).ok_or_else(|| {
        ReplayError::BadInput(format!(
            "command '{program}' not found (a path with '/' is taken relative to the working \
             directory, a bare name is looked up next to cel and on $PATH)"
        ))
    })?;
    Ok(StageSpec {
        role: opts.stage,
        command_text: command.join(" "),
        program: resolved,
        args: args.to_vec(),
        env: BTreeMap::new(),
        restart: RestartPolicy::Never,
        max_restarts: 0,
        restart_window: Duration::from_secs(60),
        heartbeat_timeout_ms: u64::MAX / 4,
        input_deadline_ms: u64::MAX / 4,
        wait: cel_stage::WaitStrategy::Block,
        cpus: None,
        config,
    })
}

/// Until the candidate's heartbeat says ready (or it ends, or the startup timeout).
fn wait_ready(
    sup: &mut Supervisor,
    heartbeats: &Input<Heartbeat>,
    opts: &ReplayOptions,
) -> Result<(), ReplayError> {
    let started = Instant::now();
    let pid = sup.stages.first().and_then(|s| s.pid);
    loop {
        heartbeats.drain_events();
        let mut ready = false;
        let _ = heartbeats.take_all(|hb| {
            sup.on_heartbeat(&hb);
            ready |= Some(hb.pid) == pid
                && hb.stage == opts.stage as u32
                && hb.state == stage_state::READY;
        });
        if ready {
            return Ok(());
        }
        let _ = sup.poll();
        if let Some(e) = sup.stages.first().and_then(|s| s.exits.last()) {
            return Err(ReplayError::Setup(format!(
                "the candidate ended before it was ready: {}",
                e.described()
            )));
        }
        if started.elapsed() > opts.startup_timeout {
            return Err(ReplayError::Setup(format!(
                "the candidate did not report ready within {} s",
                opts.startup_timeout.as_secs()
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::harness_error::source_as;

    #[test]
    fn the_fused_state_is_compared_leaf_by_leaf_without_its_trace() {
        let leaves = compared_leaves("FusedState");
        let paths: Vec<&str> = leaves.iter().map(|l| l.path.as_str()).collect();
        assert!(paths.contains(&"fused[224]"));
        assert!(paths.contains(&"history_maps[4][0]"));
        assert!(paths.contains(&"peaks.peaks[0].value"));
        assert!(paths.contains(&"header.frame_id"));
        assert!(!paths.iter().any(|p| p.starts_with("header.trace")));
        assert!(!leaves.iter().any(|l| matches!(l.kind, Kind::Bytes(_))));
        // Every compared byte lies inside the message.
        for l in &leaves {
            assert!(l.offset < core::mem::size_of::<FusedState>(), "{}", l.path);
        }
    }

    #[test]
    fn a_float_within_the_tolerance_is_equal_and_the_first_difference_is_named() {
        let leaves = compared_leaves("Action");
        let mut a = vec![0u8; core::mem::size_of::<Action>()];
        let q = core::mem::offset_of!(Action, q_value);
        a[q..q + 4].copy_from_slice(&1.0f32.to_le_bytes());
        let mut b = a.clone();
        b[q..q + 4].copy_from_slice(&1.001f32.to_le_bytes());
        let mut report_exact = empty_report();
        compare(&mut report_exact, &leaves, (0, 7), &a, &b, 0.0);
        assert_eq!(report_exact.answers_differing, 1);
        let d = report_exact.first_difference.expect("a difference");
        assert_eq!((d.field.as_str(), d.frame_id), ("q_value", 7));
        let mut report_tol = empty_report();
        compare(&mut report_tol, &leaves, (0, 7), &a, &b, 0.01);
        assert_eq!(report_tol.answers_equal, 1);
    }

    fn empty_report() -> ReplayReport {
        ReplayReport::default()
    }

    #[test]
    fn perception_and_the_simulator_are_refused_with_the_reason() {
        for s in [StageId::Perception, StageId::Simulator] {
            let why = replay_services(s).expect_err("refused");
            assert!(why.contains("memory, cognition or policy"), "{why}");
        }
    }

    #[test]
    fn a_candidate_that_cannot_be_started_keeps_the_io_error_under_the_spawn_error() {
        let spawn = crate::supervisor::SpawnError::Spawn {
            role: "memory",
            program: "/nowhere/cel-memory".into(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        };
        let e = ReplayError::from(HarnessError::Spawn(spawn));
        let text = e.to_string();
        assert!(
            text.starts_with("candidate: cannot start memory (/nowhere/cel-memory)"),
            "{text}"
        );
        let spawn = source_as::<crate::supervisor::SpawnError>(&e).expect("the SpawnError");
        let io = source_as::<std::io::Error>(spawn).expect("the io::Error under it");
        assert_eq!(io.kind(), std::io::ErrorKind::NotFound);
    }

    #[test]
    fn a_sample_that_cannot_be_sent_names_the_service_and_keeps_the_stage_error() {
        let recorded = cel_stage::StageError::Recorded {
            service: "cel/unit/fused".into(),
            detail: "a recorded sample of 3 bytes".into(),
        };
        let e = ReplayError::Send {
            service: "fused",
            source: recorded,
        };
        assert!(
            e.to_string().starts_with("sending fused: cannot send on"),
            "{e}"
        );
        let source = source_as::<cel_stage::StageError>(&e).expect("the StageError");
        assert!(matches!(source, cel_stage::StageError::Recorded { .. }));
    }
}
