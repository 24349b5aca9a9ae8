//! `cel conformance`: a candidate stage process alone against the contract.
//!
//! The harness plays the candidate's neighbours. It starts the candidate in a fresh domain
//! where no service exists yet, so the services the candidate opens are the ones it *creates*:
//! their payload types and QoS are read back from iceoryx2 and compared with the contract
//! (`shared_types::contract`), whatever language the candidate is written in. Then it feeds
//! the candidate's inputs with messages derived from a scenario (the simulator library renders
//! real frames and templates; maps, fused states and decisions are synthesised from the
//! scenario's truth), reads its outputs and heartbeats, and finally sends SIGTERM.
//!
//! Checks, each pass / fail / skipped (docs/stages.md, "Checking a drop-in stage"):
//! `services`, `types`, `qos`, `ports`, `heartbeat`, `answers`, `header`, `trace`, `order`,
//! `latency`, `payload`, `sigterm`.

use crate::harness_error::{iceoryx2, port, HarnessError};
use crate::metrics::{percentiles, Percentiles};
use crate::pipeline::{resolve_command, Pipeline, RestartPolicy, StageSpec};
use crate::supervisor::{ExitRecord, Supervisor};
use cel_simulator::oracle::oracle_action;
use cel_simulator::{Scenario, Simulation};
use cel_stage::{Input, Output, Wakeable};
use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;
use shared_types::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Inputs sent back to back at the end of a run (latest wins: the newest must be answered).
pub const BURST: u64 = 4;
/// Longest gap between two heartbeats a stage may leave (it should beat every ~100 ms).
pub const MAX_HEARTBEAT_GAP: Duration = Duration::from_millis(1000);
/// Shortest time heartbeats are watched, so the gap check means something.
const MIN_WATCH: Duration = Duration::from_millis(1200);
/// Share of inputs that must be answered within the budget.
pub const LATENCY_QUANTILE: f64 = 0.95;

/// Why a conformance run could not be carried out at all (not a failed check).
#[derive(Debug, thiserror::Error)]
pub enum ConformanceError {
    /// Bad input: unknown stage, command not found, unreadable scenario, ... (exit 2).
    #[error("{0}")]
    BadInput(String),
    /// The harness's iceoryx2 configuration, node, wait set, service list or ports, or the
    /// candidate's process.
    #[error(transparent)]
    Harness(#[from] HarnessError),
    /// The harness could not send on its port on a service.
    #[error("{service}: {source}")]
    Send {
        service: &'static str,
        #[source]
        source: cel_stage::StageError,
    },
}

/// For `map_err`: the harness could not send on `service`.
fn send(service: &'static str) -> impl Fn(cel_stage::StageError) -> ConformanceError {
    move |source| ConformanceError::Send { service, source }
}

/// What to check and how.
#[derive(Debug, Clone)]
pub struct ConformanceOptions {
    pub stage: StageId,
    /// The candidate: its command, and the pipeline's `[stages.NAME.config]` as `[stage]`.
    pub spec: StageSpec,
    pub pipeline_name: String,
    /// `[run] pipeline_dir`: stages resolve relative paths in their configuration against it.
    pub pipeline_dir: PathBuf,
    pub scenario: PathBuf,
    pub seed: u64,
    /// Inputs answered one by one (then a burst of `BURST`).
    pub frames: u64,
    /// Latency budget per input (default: the frame period).
    pub budget: Duration,
    /// Time the candidate has to open its services and report ready.
    pub startup_timeout: Duration,
    /// SIGTERM to exit, at most.
    pub stop_grace: Duration,
    pub domain: Domain,
    /// Directory for the candidate's config and log.
    pub work_dir: PathBuf,
    pub log_level: String,
    /// Side of the template images sent to a perception candidate.
    pub template_side: usize,
}

impl ConformanceOptions {
    /// Options for `stage` (a name) with the candidate `command` (program and arguments; empty:
    /// the pipeline's own command for that stage), checked for bad input.
    pub fn new(
        stage: &str,
        pipeline: &Pipeline,
        command: &[String],
        scenario: PathBuf,
        domain: Domain,
        work_dir: PathBuf,
    ) -> Result<Self, ConformanceError> {
        let role = StageId::from_name(stage.trim())
            .filter(|r| *r != StageId::Supervisor)
            .ok_or_else(|| {
                ConformanceError::BadInput(format!(
                    "'{stage}' is not a stage: simulator, perception, memory, cognition or policy"
                ))
            })?;
        let mut spec = pipeline
            .stages
            .iter()
            .find(|s| s.role == role)
            .cloned()
            .ok_or_else(|| {
                ConformanceError::BadInput(format!(
                    "{}: the pipeline has no {} stage",
                    pipeline.path.display(),
                    role.name()
                ))
            })?;
        if let Some((program, args)) = command.split_first() {
            spec.program = resolve_command(program, Path::new(".")).ok_or_else(|| {
                ConformanceError::BadInput(format!(
                    "command '{program}' not found (a path with '/' is taken relative to the \
                     working directory, a bare name is looked up next to cel and on $PATH)"
                ))
            })?;
            spec.args = args.to_vec();
            spec.command_text = command.join(" ");
        }
        // The harness alone decides about the candidate's health: no restarts, and no
        // heartbeat or startup deadline of the supervisor's (it would SIGKILL it).
        spec.restart = RestartPolicy::Never;
        spec.max_restarts = 0;
        spec.heartbeat_timeout_ms = u64::MAX / 4;
        spec.input_deadline_ms = u64::MAX / 4;
        if !scenario.is_file() {
            return Err(ConformanceError::BadInput(format!(
                "{}: scenario file not found",
                scenario.display()
            )));
        }
        let template_side = pipeline
            .stages
            .iter()
            .find(|s| s.role == StageId::Simulator)
            .and_then(|s| s.config.get("template_side"))
            .and_then(|v| v.as_integer())
            .map_or(48, |v| v.clamp(8, MAX_TEMPLATE_SIDE as i64) as usize);
        let pipeline_dir = pipeline
            .path
            .canonicalize()
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .unwrap_or_else(|| PathBuf::from("."));
        Ok(ConformanceOptions {
            stage: role,
            spec,
            pipeline_name: pipeline.name.clone(),
            pipeline_dir,
            scenario,
            seed: 1,
            frames: 60,
            budget: Duration::from_nanos(FRAME_PERIOD_NS),
            startup_timeout: Duration::from_secs(20),
            stop_grace: Duration::from_secs(3),
            domain,
            work_dir,
            log_level: "info".into(),
            template_side,
        })
    }
}

/// Outcome of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Pass,
    Fail,
    /// Could not be checked (an earlier failure made it impossible); counts as a failure.
    Skipped,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Check {
    pub name: &'static str,
    pub status: Status,
    pub detail: String,
}

/// The report `cel conformance` prints (text) and writes (`--json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ConformanceReport {
    pub stage: String,
    pub command: String,
    pub domain: String,
    pub log: String,
    pub pid: Option<u32>,
    /// Inputs sent one by one (actions, for a simulator).
    pub inputs_sent: u64,
    /// Inputs sent back to back after them (none for a simulator).
    pub burst: u64,
    pub answers: u64,
    /// Input sent to answer received, over the inputs sent one by one, ms.
    pub latency_ms: Percentiles,
    /// The candidate's own stamp (send - receive), ms.
    pub stage_time_ms: Percentiles,
    pub budget_ms: f64,
    pub heartbeats: u64,
    /// Inputs the candidate reported as skipped in its last heartbeat.
    pub skipped_reported: u64,
    pub checks: Vec<Check>,
    pub passed: bool,
}

impl ConformanceReport {
    pub fn check(&self, name: &str) -> Option<&Check> {
        self.checks.iter().find(|c| c.name == name)
    }

    pub fn failed_checks(&self) -> Vec<&'static str> {
        self.checks
            .iter()
            .filter(|c| c.status != Status::Pass)
            .map(|c| c.name)
            .collect()
    }

    pub fn render_text(&self) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        let _ = writeln!(
            out,
            "cel conformance {}: {}",
            self.stage,
            if self.command.is_empty() {
                "?"
            } else {
                &self.command
            }
        );
        let _ = writeln!(
            out,
            "  domain {}, pid {}, log {}",
            self.domain,
            self.pid.map_or("-".into(), |p| p.to_string()),
            self.log
        );
        let _ = writeln!(
            out,
            "  inputs {} (then {} back to back), answers {}, latency p50 {:.2} ms p99 {:.2} ms max {:.2} ms (budget {:.1} ms), own stamp p50 {:.2} ms, heartbeats {}",
            self.inputs_sent,
            self.burst,
            self.answers,
            self.latency_ms.p50,
            self.latency_ms.p99,
            self.latency_ms.max,
            self.budget_ms,
            self.stage_time_ms.p50,
            self.heartbeats
        );
        for c in &self.checks {
            let mark = match c.status {
                Status::Pass => "PASS",
                Status::Fail => "FAIL",
                Status::Skipped => "SKIP",
            };
            let _ = writeln!(out, "  {mark}  {:<9} {}", c.name, c.detail);
        }
        let failed = self.failed_checks();
        if failed.is_empty() {
            let _ = writeln!(out, "  conformant: all {} checks pass", self.checks.len());
        } else {
            let _ = writeln!(
                out,
                "  NOT conformant: {} of {} checks fail ({})",
                failed.len(),
                self.checks.len(),
                failed.join(", ")
            );
        }
        out
    }
}

/// The services a stage subscribes (inputs) and publishes (outputs), heartbeat aside.
pub fn stage_services(stage: StageId) -> (&'static [&'static str], &'static [&'static str]) {
    match stage {
        StageId::Simulator => (
            &[Control::SERVICE, Action::SERVICE],
            &[
                Frame::SERVICE,
                Truth::SERVICE,
                Templates::SERVICE,
                WorldMap::SERVICE,
            ],
        ),
        StageId::Perception => (
            &[Frame::SERVICE, Templates::SERVICE],
            &[SimilarityMap::SERVICE],
        ),
        StageId::Memory => (&[SimilarityMap::SERVICE], &[FusedState::SERVICE]),
        StageId::Cognition => (
            &[FusedState::SERVICE, WorldMap::SERVICE],
            &[Decision::SERVICE],
        ),
        StageId::Policy => (&[Decision::SERVICE], &[Action::SERVICE]),
        StageId::Supervisor => (&[], &[]),
    }
}

/// A service as the candidate left it: its static configuration.
#[derive(Debug, Clone, Default)]
struct Found {
    pubsub: Option<PubSubDetails>,
    event: Option<EventDetails>,
}

#[derive(Debug, Clone)]
struct PubSubDetails {
    type_name: String,
    size: usize,
    align: usize,
    subscriber_max_buffer: usize,
    history: usize,
    max_subscribers: usize,
    max_publishers: usize,
    max_nodes: usize,
    max_borrowed: usize,
    safe_overflow: bool,
}

#[derive(Debug, Clone)]
struct EventDetails {
    max_notifiers: usize,
    max_listeners: usize,
    max_nodes: usize,
}

/// Event-service limits every process asks for (`shared_types::open_event`).
const EVENT_MAX_NOTIFIERS: usize = 16;
const EVENT_MAX_LISTENERS: usize = 8;

fn list_services(
    config: &iceoryx2::config::Config,
    domain: &Domain,
) -> Result<BTreeMap<String, Found>, ConformanceError> {
    let prefix = domain.service_name("");
    let mut found: BTreeMap<String, Found> = BTreeMap::new();
    ipc::Service::list(config, |svc| {
        let name = svc.static_details.name().to_string();
        let Some(short) = name.strip_prefix(&prefix) else {
            return CallbackProgression::Continue;
        };
        let entry = found.entry(short.to_string()).or_default();
        match svc.static_details.messaging_pattern() {
            StaticPattern::PublishSubscribe(ps) => {
                let p = ps.message_type_details().payload;
                entry.pubsub = Some(PubSubDetails {
                    type_name: p.type_name().to_string(),
                    size: p.size(),
                    align: p.alignment(),
                    subscriber_max_buffer: ps.subscriber_max_buffer_size(),
                    history: ps.history_size(),
                    max_subscribers: ps.max_subscribers(),
                    max_publishers: ps.max_publishers(),
                    max_nodes: ps.max_nodes(),
                    max_borrowed: ps.subscriber_max_borrowed_samples(),
                    safe_overflow: ps.has_safe_overflow(),
                });
            }
            StaticPattern::Event(ev) => {
                entry.event = Some(EventDetails {
                    max_notifiers: ev.max_notifiers(),
                    max_listeners: ev.max_listeners(),
                    max_nodes: ev.max_nodes(),
                });
            }
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(iceoryx2("cannot list services"))?;
    Ok(found)
}

/// The contract's view of one service.
fn contract_of(service: &str) -> Option<shared_types::contract::ServiceInfo> {
    shared_types::contract::services()
        .into_iter()
        .find(|s| s.service == service)
}

struct TypeAndQos {
    missing: Vec<String>,
    types: Vec<String>,
    qos: Vec<String>,
}

fn compare_with_contract(
    expected: &[&'static str],
    found: &BTreeMap<String, Found>,
    domain: &Domain,
) -> TypeAndQos {
    let mut r = TypeAndQos {
        missing: Vec::new(),
        types: Vec::new(),
        qos: Vec::new(),
    };
    for &service in expected {
        let full = domain.service_name(service);
        let Some(c) = contract_of(service) else {
            continue;
        };
        let f = found.get(service).cloned().unwrap_or_default();
        match &f.pubsub {
            None => r.missing.push(format!("{full} (publish-subscribe)")),
            Some(p) => {
                if p.type_name != c.type_name || p.size != c.size || p.align != c.align {
                    r.types.push(format!(
                        "{full}: the candidate's type is '{}' ({} B, align {}), the contract's '{}' ({} B, align {})",
                        p.type_name, p.size, p.align, c.type_name, c.size, c.align
                    ));
                }
                let mut q = Vec::new();
                let mut cmp = |what: &str, got: usize, want: usize| {
                    if got != want {
                        q.push(format!("{what} {got} (contract {want})"));
                    }
                };
                cmp(
                    "subscriber_max_buffer_size",
                    p.subscriber_max_buffer,
                    c.subscriber_max_buffer,
                );
                cmp("history_size", p.history, c.history);
                cmp("max_subscribers", p.max_subscribers, c.max_subscribers);
                cmp("max_publishers", p.max_publishers, c.max_publishers);
                cmp("max_nodes", p.max_nodes, c.max_nodes);
                cmp(
                    "subscriber_max_borrowed_samples",
                    p.max_borrowed,
                    c.max_borrowed,
                );
                if !p.safe_overflow {
                    q.push("safe overflow off (contract: on)".into());
                }
                if !q.is_empty() {
                    r.qos.push(format!("{full}: {}", q.join(", ")));
                }
            }
        }
        match &f.event {
            None => r.missing.push(format!("{full} (event)")),
            Some(e) => {
                let mut q = Vec::new();
                for (what, got, want) in [
                    ("max_notifiers", e.max_notifiers, EVENT_MAX_NOTIFIERS),
                    ("max_listeners", e.max_listeners, EVENT_MAX_LISTENERS),
                    ("max_nodes", e.max_nodes, c.max_nodes),
                ] {
                    if got != want {
                        q.push(format!("{what} {got} (contract {want})"));
                    }
                }
                if !q.is_empty() {
                    r.qos.push(format!("{full} (event): {}", q.join(", ")));
                }
            }
        }
    }
    r
}

/// Counts of publishers and subscribers on `T`'s service.
fn port_counts<T: Message>(
    node: &Node<ipc::Service>,
    domain: &Domain,
) -> Result<(usize, usize), ServiceError> {
    let f = open_publish_subscribe::<T>(node, domain)?;
    let d = f.dynamic_config();
    Ok((d.number_of_publishers(), d.number_of_subscribers()))
}

fn counts_by_name(
    node: &Node<ipc::Service>,
    domain: &Domain,
    service: &str,
) -> Option<(usize, usize)> {
    let r = match service {
        s if s == Frame::SERVICE => port_counts::<Frame>(node, domain),
        s if s == Templates::SERVICE => port_counts::<Templates>(node, domain),
        s if s == SimilarityMap::SERVICE => port_counts::<SimilarityMap>(node, domain),
        s if s == FusedState::SERVICE => port_counts::<FusedState>(node, domain),
        s if s == Decision::SERVICE => port_counts::<Decision>(node, domain),
        s if s == Action::SERVICE => port_counts::<Action>(node, domain),
        s if s == Truth::SERVICE => port_counts::<Truth>(node, domain),
        s if s == WorldMap::SERVICE => port_counts::<WorldMap>(node, domain),
        s if s == Heartbeat::SERVICE => port_counts::<Heartbeat>(node, domain),
        s if s == Control::SERVICE => port_counts::<Control>(node, domain),
        _ => return None,
    };
    r.ok()
}

/// One heartbeat as seen.
#[derive(Debug, Clone, Copy)]
struct Beat {
    at: Instant,
    stage: u32,
    pid: u32,
    state: u32,
    skipped: u64,
}

/// An input the harness sent.
#[derive(Debug, Clone, Copy)]
struct Sent {
    header: Header,
    send_ns: u64,
    burst: bool,
    pose: UavPose,
    camera: CameraIntrinsics,
}

/// An output the candidate sent, with what was wrong with its payload.
#[derive(Debug, Clone)]
struct Answer {
    header: Header,
    recv_ns: u64,
    problem: Option<String>,
}

/// The harness's running state shared by the drivers.
struct Watch<'a> {
    sup: &'a mut Supervisor,
    heartbeats: &'a Input<Heartbeat>,
    beats: Vec<Beat>,
    ended: bool,
}

impl Watch<'_> {
    fn take_heartbeats(&mut self) {
        self.heartbeats.drain_events();
        let mut got = Vec::new();
        let _ = self.heartbeats.take_all(|hb| got.push(*hb));
        for hb in got {
            self.sup.on_heartbeat(&hb);
            self.beats.push(Beat {
                at: Instant::now(),
                stage: hb.stage,
                pid: hb.pid,
                state: hb.state,
                skipped: hb.skipped,
            });
        }
        if !self.ended {
            let _ = self.sup.poll();
            self.ended = self.sup.stages.first().is_some_and(|s| !s.exits.is_empty());
        }
    }
}

/// Waits up to `timeout` on `listeners` (and the heartbeat), then takes the heartbeats.
fn wait_on(
    watch: &mut Watch<'_>,
    listeners: &[&dyn Wakeable],
    timeout: Duration,
) -> Result<(), ConformanceError> {
    let ws = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(iceoryx2("wait set"))?;
    let mut guards = Vec::new();
    for l in listeners {
        guards.push(
            ws.attach_notification(l.listener())
                .map_err(iceoryx2("wait set"))?,
        );
    }
    let g_hb = ws
        .attach_notification(watch.heartbeats.listener())
        .map_err(iceoryx2("wait set"))?;
    let _ = ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout);
    drop(g_hb);
    drop(guards);
    watch.take_heartbeats();
    Ok(())
}

/// The scenario world that supplies realistic inputs, flown by the truth-steered reference
/// controller, with the similarity-map history the memory would keep.
struct Synth {
    sim: Simulation,
    width: u32,
    height: u32,
    template_side: usize,
    started: bool,
    maps: Vec<[f32; GRID_CELLS]>,
    poses: Vec<UavPose>,
    peaks: Vec<PeakSet>,
}

impl Synth {
    fn new(scenario: &Scenario, seed: u64, template_side: usize) -> Synth {
        Synth {
            sim: Simulation::new(scenario, seed),
            width: scenario.uav.image_width,
            height: scenario.uav.image_height,
            template_side,
            started: false,
            maps: Vec::new(),
            poses: Vec::new(),
            peaks: Vec::new(),
        }
    }

    /// The world of the next input: the first call gives the start, each later one steps the
    /// reference controller once. Keeps the last `HISTORY + 1` maps.
    fn advance(&mut self) {
        if self.started && self.sim.status == episode_status::RUNNING {
            let a = oracle_action(&self.sim);
            self.sim.apply(a);
        }
        self.started = true;
        let map = self.map();
        let peaks = peaks_of(&map);
        self.maps.insert(0, map);
        self.poses.insert(0, self.sim.uav);
        self.peaks.insert(0, peaks);
        self.maps.truncate(HISTORY + 1);
        self.poses.truncate(HISTORY + 1);
        self.peaks.truncate(HISTORY + 1);
    }

    /// The map a good perception would give: a peak at the target's block when it is seen.
    fn map(&self) -> [f32; GRID_CELLS] {
        let mut m = [0.0f32; GRID_CELLS];
        let t = self.sim.truth();
        if let (Some((bx, by)), true) = (t.block, t.visible_fraction > 0.3) {
            for row in 0..GRID {
                for col in 0..GRID {
                    let d2 = (col as f32 - bx as f32).powi(2) + (row as f32 - by as f32).powi(2);
                    let v = 0.92 * (-d2 / 1.5).exp();
                    if v >= 0.7 {
                        m[row * GRID + col] = v;
                    }
                }
            }
        }
        m
    }

    fn frame(&mut self, f: &mut Frame) {
        f.width = self.width;
        f.height = self.height;
        f.stride = self.width * 3;
        f.encoding = encoding::RGB8;
        f.pose = self.sim.uav;
        f.camera = self.sim.camera;
        self.sim.render(&mut f.pixels, (self.width * 3) as usize);
    }

    fn similarity(&self, m: &mut SimilarityMap) {
        m.pose = self.sim.uav;
        m.camera = self.sim.camera;
        m.values = self.maps.first().copied().unwrap_or([0.0; GRID_CELLS]);
    }

    fn fused(&self, f: &mut FusedState) {
        f.pose = self.sim.uav;
        f.camera = self.sim.camera;
        let now = self.maps.first().copied().unwrap_or([0.0; GRID_CELLS]);
        f.raw = now;
        f.fused = now;
        f.peaks = self.peaks.first().copied().unwrap_or_default();
        let past = self.maps.len().saturating_sub(1).min(HISTORY);
        f.history_len = past as u32;
        for i in 0..past {
            f.history_maps[i] = self.maps[i + 1];
            f.history_poses[i] = self.poses[i + 1];
            f.history_peaks[i] = self.peaks[i + 1];
        }
    }

    fn decision(&self, d: &mut Decision) {
        let mut f = FusedState::boxed_zeroed();
        self.fused(&mut f);
        d.pose = self.sim.uav;
        d.mode = mode::NORMAL;
        d.anomaly = anomaly::NONE;
        d.rule = rule::NONE;
        d.aem = aem::IDLE;
        d.rule_action = NO_ACTION;
        d.policy_state_len = POLICY_STATE_DIM as u32;
        shared_types::state::flatten_policy_state(&f, &mut d.policy_state);
    }
}

fn peaks_of(map: &[f32; GRID_CELLS]) -> PeakSet {
    let mut p = PeakSet::default();
    if let Some((i, v)) = map
        .iter()
        .copied()
        .enumerate()
        .filter(|(_, v)| *v > 0.0)
        .max_by(|a, b| a.1.total_cmp(&b.1))
    {
        p.n = 1;
        p.peaks[0] = Peak {
            value: v,
            x: (i % GRID) as f32 + 0.5,
            y: (i / GRID) as f32 + 0.5,
        };
    }
    p
}

/// The header of input `frame_id`, with the stamps of the stages before `stage`.
fn input_header(run_id: u64, frame_id: u64, stage: StageId) -> Header {
    let capture_ns = monotonic_ns();
    let mut h = Header {
        run_id,
        episode: 0,
        flags: 0,
        frame_id,
        capture_ns,
        trace: Trace::default(),
    };
    for (i, up) in StageId::PIPELINE
        .iter()
        .take_while(|s| **s != stage)
        .enumerate()
    {
        let recv_ns = capture_ns + 20_000 * i as u64;
        h.trace.push(TraceStamp {
            stage: *up as u32,
            _reserved: 0,
            recv_ns,
            send_ns: recv_ns + 10_000,
        });
    }
    // The stamps are in the future by at most 100 us; the candidate answers later still.
    h.capture_ns = capture_ns;
    h
}

/// What a driver observed.
#[derive(Default)]
struct Observed {
    sent: Vec<Sent>,
    answers: Vec<Answer>,
    /// Problems of the stage's own kind, for the checks (e.g. the simulator's duties).
    extra: BTreeMap<&'static str, Vec<String>>,
    /// Why the driver stopped early, if it did.
    stopped: Option<String>,
    /// Said with a passing `answers` (a simulator's episode may end before `--frames`).
    note: Option<String>,
}

/// Drives a middle stage: inputs `I` one by one (each waits for an answer or `timeout`), then
/// a burst; `O` are the answers.
#[allow(clippy::too_many_arguments)]
fn drive_relay<I: Message, O: Message>(
    watch: &mut Watch<'_>,
    opts: &ConformanceOptions,
    run_id: u64,
    synth: &mut Synth,
    feed: &Output<I>,
    answers: &Input<O>,
    mut fill: impl FnMut(&mut Synth, &mut I),
    validate: impl Fn(&Sent, &O) -> Option<String>,
) -> Result<Observed, ConformanceError> {
    let mut obs = Observed::default();
    let timeout = answer_timeout(opts);
    let total = opts.frames + BURST;
    let take = |obs: &mut Observed, answers: &Input<O>| take_answers(obs, answers, &validate);
    for k in 0..total {
        let burst = k >= opts.frames;
        synth.advance();
        let header = input_header(run_id, k, opts.stage);
        let send_ns = match feed.publish(header, None, |m| fill(synth, m)) {
            Ok(t) => t,
            Err(e) => {
                obs.stopped = Some(format!("cannot send input {k}: {e}"));
                break;
            }
        };
        obs.sent.push(Sent {
            header,
            send_ns,
            burst,
            pose: synth.sim.uav,
            camera: synth.sim.camera,
        });
        if burst {
            continue;
        }
        let until = Instant::now() + timeout;
        loop {
            if take(&mut obs, answers) > 0 || watch.ended {
                break;
            }
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            wait_on(watch, &[answers as &dyn Wakeable], left)?;
        }
        if watch.ended {
            obs.stopped = Some("the candidate ended during the run".into());
            break;
        }
    }
    // The burst's answers (the newest at least), then nothing more for a short while.
    let wait = timeout.max(Duration::from_secs(2));
    take_burst_answers(watch, &mut obs, answers, total - 1, wait, &validate)?;
    Ok(obs)
}

/// Takes the answers that came, each with what `validate` finds wrong with it (said as
/// `frame N: ...`); how many.
fn take_answers<O: Message>(
    obs: &mut Observed,
    answers: &Input<O>,
    validate: &impl Fn(&Sent, &O) -> Option<String>,
) -> usize {
    answers.drain_events();
    let mut n = 0;
    let _ = answers.take_all(|o| {
        n += 1;
        let sent = obs
            .sent
            .iter()
            .find(|s| s.header.frame_id == o.header().frame_id);
        obs.answers.push(Answer {
            header: *o.header(),
            recv_ns: o.recv_ns,
            problem: sent
                .and_then(|s| validate(s, &o))
                .map(|p| format!("frame {}: {p}", o.header().frame_id)),
        });
    });
    n
}

/// After the burst: its answers up to frame `last` (within `wait`), then 100 ms more for any
/// that come late.
fn take_burst_answers<O: Message>(
    watch: &mut Watch<'_>,
    obs: &mut Observed,
    answers: &Input<O>,
    last: u64,
    wait: Duration,
    validate: &impl Fn(&Sent, &O) -> Option<String>,
) -> Result<(), ConformanceError> {
    let until = Instant::now() + wait;
    while Instant::now() < until && !watch.ended {
        take_answers(obs, answers, validate);
        if obs.answers.iter().any(|a| a.header.frame_id >= last) {
            break;
        }
        wait_on(
            watch,
            &[answers as &dyn Wakeable],
            until.saturating_duration_since(Instant::now()),
        )?;
    }
    let settle = Instant::now() + Duration::from_millis(100);
    while Instant::now() < settle {
        wait_on(
            watch,
            &[answers as &dyn Wakeable],
            Duration::from_millis(20),
        )?;
        take_answers(obs, answers, validate);
    }
    Ok(())
}

/// How long the harness waits for one answer before it sends the next input.
fn answer_timeout(opts: &ConformanceOptions) -> Duration {
    (opts.budget * 10).clamp(Duration::from_millis(500), Duration::from_secs(5))
}

/// Problems of a simulator candidate, by check.
#[derive(Default)]
struct Problems(BTreeMap<&'static str, Vec<String>>);

impl Problems {
    fn note(&mut self, check: &'static str, p: String) {
        self.0.entry(check).or_default().push(p);
    }
}

/// One frame as it came: its header, receive time and what is wrong with its image.
type FrameSeen = (Header, u64, Option<String>);

/// The harness's ports on a simulator candidate, and what they saw so far.
struct SimDriver<'a> {
    opts: &'a ConformanceOptions,
    run_id: u64,
    control: Output<Control>,
    actions: Output<Action>,
    frames: Input<Frame>,
    truths: Input<Truth>,
    templates: Input<Templates>,
    worlds: Input<WorldMap>,
    problems: Problems,
    /// The episode's final status, once a truth said it ended.
    ended: Option<u32>,
    got_templates: bool,
    got_world: bool,
}

/// Drives a simulator candidate: `control` starts a lockstep episode; every frame is answered
/// with an action (rotate left and right in turn) carrying a full trace.
fn drive_simulator(
    watch: &mut Watch<'_>,
    opts: &ConformanceOptions,
    run_id: u64,
    node: &Node<ipc::Service>,
) -> Result<Observed, ConformanceError> {
    let mut sim = SimDriver::open(opts, run_id, node)?;
    let mut obs = Observed::default();
    let total = opts.frames + 1;
    sim.start_episode(total)?;
    let timeout = answer_timeout(opts).max(Duration::from_secs(2));
    let mut last_action: Option<(Header, u64)> = None;
    let mut step_before: Option<u32> = None;
    for k in 0..total {
        let (frame, truth_seen) = sim.await_frame(watch, timeout)?;
        if let Some(status) = sim.ended {
            // The last action was answered by the episode's final truth: an end, not a fault.
            obs.note = Some(format!(
                "; the episode ended after {k} frames ({})",
                episode_status::name(status)
            ));
            break;
        }
        let Some((fh, recv_ns, problem)) = frame else {
            obs.stopped = Some(format!("no frame {k} within {} ms", timeout.as_millis()));
            break;
        };
        obs.answers.push(Answer {
            header: fh,
            recv_ns,
            problem,
        });
        // The frame answers the previous action: lockstep.
        if let Some((ah, send_ns)) = last_action {
            obs.sent.push(Sent {
                header: ah,
                send_ns,
                burst: false,
                pose: UavPose::default(),
                camera: CameraIntrinsics::default(),
            });
        }
        sim.check_frame(&fh);
        match truth_seen {
            None => sim
                .problems
                .note("answers", format!("frame {}: no truth", fh.frame_id)),
            Some(t) => sim.check_truth(&fh, &t, last_action, &mut step_before),
        }
        if k + 1 == total {
            break;
        }
        last_action = Some(sim.send_action(fh, k)?);
        if watch.ended {
            obs.stopped = Some("the candidate ended during the run".into());
            break;
        }
    }
    obs.extra = sim.finish();
    Ok(obs)
}

impl<'a> SimDriver<'a> {
    fn open(
        opts: &'a ConformanceOptions,
        run_id: u64,
        node: &Node<ipc::Service>,
    ) -> Result<SimDriver<'a>, ConformanceError> {
        let d = &opts.domain;
        Ok(SimDriver {
            opts,
            run_id,
            control: Output::open(node, d, StageId::Supervisor).map_err(port("control"))?,
            actions: Output::open(node, d, StageId::Policy).map_err(port("action"))?,
            frames: Input::open_standalone(node, d).map_err(port("frame"))?,
            truths: Input::open_standalone(node, d).map_err(port("truth"))?,
            templates: Input::open_standalone(node, d).map_err(port("templates"))?,
            worlds: Input::open_standalone(node, d).map_err(port("world"))?,
            problems: Problems::default(),
            ended: None,
            got_templates: false,
            got_world: false,
        })
    }

    /// A lockstep episode of a few more steps than `total` frames.
    fn start_episode(&self, total: u64) -> Result<(), ConformanceError> {
        let header = Header {
            run_id: self.run_id,
            episode: 0,
            capture_ns: monotonic_ns(),
            ..Header::default()
        };
        self.control
            .publish(header, None, |c| {
                c.command = command::START_EPISODE;
                c.time_mode = time_mode::LOCKSTEP;
                c.seed = self.opts.seed;
                c.max_steps = (total + 10) as u32;
                c.lockstep_timeout_ms = 5000;
            })
            .map_err(send("control"))?;
        Ok(())
    }

    /// Waits up to `timeout` for the next frame and its truth (or the episode's end, or the
    /// candidate's); takes the templates and world maps that come meanwhile.
    fn await_frame(
        &mut self,
        watch: &mut Watch<'_>,
        timeout: Duration,
    ) -> Result<(Option<FrameSeen>, Option<Truth>), ConformanceError> {
        let until = Instant::now() + timeout;
        let mut frame: Option<FrameSeen> = None;
        let mut truth_seen: Option<Truth> = None;
        loop {
            self.frames.drain_events();
            self.truths.drain_events();
            let _ = self.frames.take_all(|f| {
                let problem = match f.rgb() {
                    Err(e) => Some(format!("frame {}: {e}", f.header.frame_id)),
                    Ok(px) if px.iter().step_by(997).all(|&b| b == 0) => {
                        Some(format!("frame {}: an all-black image", f.header.frame_id))
                    }
                    Ok(_) => None,
                };
                frame = Some((f.header, f.recv_ns, problem));
            });
            let _ = self.truths.take_all(|t| {
                if t.episode_status != episode_status::RUNNING {
                    self.ended = Some(t.episode_status);
                }
                truth_seen = Some(*t);
            });
            self.take_templates_and_worlds();
            if frame.is_some() && truth_seen.is_some() || self.ended.is_some() || watch.ended {
                break;
            }
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            let ls: [&dyn Wakeable; 2] = [&self.frames, &self.truths];
            wait_on(watch, &ls, left)?;
        }
        Ok((frame, truth_seen))
    }

    fn take_templates_and_worlds(&mut self) {
        let run_id = self.run_id;
        self.templates.drain_events();
        let _ = self.templates.take_all(|t| {
            self.got_templates = true;
            if t.header.run_id != run_id || t.count == 0 {
                self.problems.note(
                    "payload",
                    format!(
                        "templates: run id {} count {} (want run {run_id}, at least one image)",
                        t.header.run_id, t.count
                    ),
                );
            }
        });
        self.worlds.drain_events();
        let _ = self.worlds.take_all(|w| {
            self.got_world = true;
            if w.header.run_id != run_id {
                self.problems
                    .note("payload", format!("world: run id {}", w.header.run_id));
            }
        });
    }

    /// The frame's header (run, episode) and trace (exactly the simulator's stamp).
    fn check_frame(&mut self, fh: &Header) {
        let run_id = self.run_id;
        if fh.run_id != run_id || fh.episode != 0 {
            self.problems.note(
                "header",
                format!(
                    "frame {}: run id {} episode {} (control said run {run_id} episode 0)",
                    fh.frame_id, fh.run_id, fh.episode
                ),
            );
        }
        let st = fh.trace.stamps();
        if st.len() != 1
            || st[0].stage != StageId::Simulator as u32
            || st[0].recv_ns > st[0].send_ns
        {
            self.problems.note(
                "trace",
                format!(
                    "frame {}: the trace must hold exactly the simulator's stamp, it holds {:?}",
                    fh.frame_id,
                    st.iter().map(|s| s.stage).collect::<Vec<_>>()
                ),
            );
        }
    }

    /// The frame's truth: the same frame, the last action applied with its trace, the steps
    /// counted one by one.
    fn check_truth(
        &mut self,
        fh: &Header,
        t: &Truth,
        last_action: Option<(Header, u64)>,
        step_before: &mut Option<u32>,
    ) {
        if t.header.frame_id != fh.frame_id || t.header.capture_ns != fh.capture_ns {
            self.problems.note(
                "header",
                format!(
                    "truth for frame {} carries frame id {} / another capture time",
                    fh.frame_id, t.header.frame_id
                ),
            );
        }
        if let Some((ah, _)) = last_action {
            let a = &t.last_action;
            if a.frame_id != ah.frame_id || a.outcome != action_outcome::APPLIED {
                self.problems.note(
                    "answers",
                    format!(
                        "truth of frame {}: last action frame {} outcome {} (want frame {}, applied)",
                        fh.frame_id, a.frame_id, a.outcome, ah.frame_id
                    ),
                );
            }
            if a.trace != ah.trace {
                self.problems.note(
                    "trace",
                    format!(
                        "truth of frame {}: last_action.trace is not the action's trace",
                        fh.frame_id
                    ),
                );
            }
        }
        if let Some(prev) = *step_before {
            if t.step != prev + 1 {
                self.problems
                    .note("payload", format!("truth step {} after {prev}", t.step));
            }
        }
        *step_before = Some(t.step);
    }

    /// Answers frame `fh` (the `k`-th) with an action carrying a full trace (perception to
    /// policy): its header and send time.
    fn send_action(&self, fh: Header, k: u64) -> Result<(Header, u64), ConformanceError> {
        let mut ah = fh;
        let base = monotonic_ns();
        for (i, s) in StageId::PIPELINE.iter().skip(1).enumerate() {
            ah.trace.push(TraceStamp {
                stage: *s as u32,
                _reserved: 0,
                recv_ns: base + 1000 * i as u64,
                send_ns: base + 1000 * i as u64 + 500,
            });
        }
        let index = if k.is_multiple_of(2) {
            FlightAction::RotateLeft.index()
        } else {
            FlightAction::RotateRight.index()
        };
        let send_ns = self
            .actions
            .publish(ah, None, |a| {
                a.action = index;
                a.source = action_source::POLICY;
            })
            .map_err(send("action"))?;
        Ok((ah, send_ns))
    }

    /// Ends the episode; the problems by check, with the templates and world map if none came.
    fn finish(mut self) -> BTreeMap<&'static str, Vec<String>> {
        let stop = Header {
            run_id: self.run_id,
            episode: 0,
            ..Header::default()
        };
        let _ = self
            .control
            .publish(stop, None, |c| c.command = command::STOP_EPISODE);
        if !self.got_templates {
            self.problems
                .note("answers", "no templates for the episode".into());
        }
        if !self.got_world {
            self.problems
                .note("answers", "no world map for the episode".into());
        }
        self.problems.0
    }
}

fn first_few(v: &[String]) -> String {
    let mut s = v.iter().take(3).cloned().collect::<Vec<_>>().join("; ");
    if v.len() > 3 {
        s.push_str(&format!("; and {} more", v.len() - 3));
    }
    s
}

fn check(name: &'static str, problems: &[String], ok: impl Into<String>) -> Check {
    if problems.is_empty() {
        Check {
            name,
            status: Status::Pass,
            detail: ok.into(),
        }
    } else {
        Check {
            name,
            status: Status::Fail,
            detail: first_few(problems),
        }
    }
}

fn skipped(name: &'static str, why: &str) -> Check {
    Check {
        name,
        status: Status::Skipped,
        detail: why.to_string(),
    }
}

/// The checks on what a middle stage answered.
fn judge_relay(
    stage: StageId,
    obs: &Observed,
    budget: Duration,
) -> (Vec<Check>, Vec<u64>, Vec<u64>) {
    let mut answers_p = answer_problems(obs);
    let mut header_p = Vec::new();
    let mut trace_p = Vec::new();
    let mut payload_p = Vec::new();
    let mut latency = Vec::new();
    let mut own = Vec::new();
    for a in &obs.answers {
        let Some(s) = obs
            .sent
            .iter()
            .find(|s| s.header.frame_id == a.header.frame_id)
        else {
            continue;
        };
        let (h, i) = (&a.header, &s.header);
        if h.run_id != i.run_id
            || h.episode != i.episode
            || h.flags != i.flags
            || h.capture_ns != i.capture_ns
        {
            header_p.push(format!(
                "frame {}: run id/episode/flags/capture time differ from its input's",
                h.frame_id
            ));
        }
        match own_stamp_time(stage, a, s) {
            Ok(t) => own.push(t),
            Err(p) => trace_p.push(p),
        }
        if let Some(p) = &a.problem {
            payload_p.push(p.clone());
        }
        if !s.burst {
            latency.push(a.recv_ns.saturating_sub(s.send_ns));
        }
    }
    let order_p = order_problems(obs);
    if let Some(why) = &obs.stopped {
        answers_p.push(why.clone());
    }
    let answered = obs.sent.iter().filter(|s| !s.burst).count();
    let checks = vec![
        check(
            "answers",
            &answers_p,
            format!("each of {answered} inputs answered once, with its frame id"),
        ),
        check(
            "header",
            &header_p,
            "every answer carries its input's run id, episode, flags, frame id and capture time",
        ),
        check(
            "trace",
            &trace_p,
            format!(
                "the input's stamps kept, one {} stamp appended, its times in order",
                stage.name()
            ),
        ),
        check(
            "order",
            &order_p,
            format!(
                "answers in frame order; after {BURST} inputs back to back the newest is answered"
            ),
        ),
        latency_check(&latency, budget),
        check("payload", &payload_p, payload_ok(stage)),
    ];
    (checks, latency, own)
}

/// Answers with frame ids no input had, inputs without an answer, frames answered twice.
fn answer_problems(obs: &Observed) -> Vec<String> {
    let mut answers_p = Vec::new();
    let mut by_id: BTreeMap<u64, usize> = BTreeMap::new();
    for a in &obs.answers {
        *by_id.entry(a.header.frame_id).or_default() += 1;
    }
    let foreign: Vec<u64> = obs
        .answers
        .iter()
        .map(|a| a.header.frame_id)
        .filter(|id| !obs.sent.iter().any(|s| s.header.frame_id == *id))
        .collect();
    if !foreign.is_empty() {
        answers_p.push(format!(
            "{} answers carry frame ids no input had (e.g. {:?}): an answer must carry its input's frame id",
            foreign.len(),
            &foreign[..foreign.len().min(5)]
        ));
    }
    let unanswered: Vec<u64> = obs
        .sent
        .iter()
        .filter(|s| !s.burst && !by_id.contains_key(&s.header.frame_id))
        .map(|s| s.header.frame_id)
        .collect();
    if !unanswered.is_empty() {
        answers_p.push(format!(
            "{} of {} inputs got no answer (e.g. frame {:?})",
            unanswered.len(),
            obs.sent.iter().filter(|s| !s.burst).count(),
            &unanswered[..unanswered.len().min(5)]
        ));
    }
    let dup: Vec<u64> = by_id
        .iter()
        .filter(|(_, n)| **n > 1)
        .map(|(id, _)| *id)
        .collect();
    if !dup.is_empty() {
        answers_p.push(format!("frames answered more than once: {dup:?}"));
    }
    answers_p
}

/// The answer's trace: the input's stamps in front, then exactly one of `stage`'s own, its
/// times between the input's sending and the answer's taking. Its processing time, or what is
/// wrong.
fn own_stamp_time(stage: StageId, a: &Answer, s: &Sent) -> Result<u64, String> {
    let h = &a.header;
    let (got, want) = (h.trace.stamps(), s.header.trace.stamps());
    if got.len() < want.len() || got[..want.len()] != *want {
        return Err(format!(
            "frame {}: the input's {} stamps are not kept in front",
            h.frame_id,
            want.len()
        ));
    }
    if got.len() != want.len() + 1 {
        return Err(format!(
            "frame {}: {} stamps added (want exactly one, its own)",
            h.frame_id,
            got.len() - want.len()
        ));
    }
    let own_stamp = got[want.len()];
    if own_stamp.stage != stage as u32 {
        Err(format!(
            "frame {}: its stamp names stage {} (want {} = {})",
            h.frame_id,
            own_stamp.stage,
            stage as u32,
            stage.name()
        ))
    } else if own_stamp.recv_ns < s.send_ns
        || own_stamp.send_ns < own_stamp.recv_ns
        || own_stamp.send_ns > a.recv_ns
    {
        Err(format!(
            "frame {}: stamp times out of order (input sent {}, stamp {}..{}, answer taken {}; CLOCK_MONOTONIC ns)",
            h.frame_id, s.send_ns, own_stamp.recv_ns, own_stamp.send_ns, a.recv_ns
        ))
    } else {
        Ok(own_stamp.send_ns - own_stamp.recv_ns)
    }
}

/// Answers out of frame order, and the newest input of the burst unanswered (latest wins).
fn order_problems(obs: &Observed) -> Vec<String> {
    let mut order_p = Vec::new();
    for w in obs.answers.windows(2) {
        if w[1].header.frame_id <= w[0].header.frame_id {
            order_p.push(format!(
                "frame {} answered after frame {}",
                w[1].header.frame_id, w[0].header.frame_id
            ));
        }
    }
    let newest = obs.sent.last().map(|s| s.header.frame_id);
    if let Some(n) = newest {
        if obs.stopped.is_none() && !obs.answers.iter().any(|a| a.header.frame_id == n) {
            order_p.push(format!(
                "after {BURST} inputs back to back the newest (frame {n}) got no answer: latest wins"
            ));
        }
    }
    order_p
}

fn payload_ok(stage: StageId) -> &'static str {
    match stage {
        StageId::Simulator => {
            "frames RGB8 with a picture; truth steps by one; templates and world for the run"
        }
        StageId::Perception => {
            "maps finite and non-negative; pose and camera copied from the frame"
        }
        StageId::Memory => "maps finite; pose copied; history and peak counts within bounds",
        StageId::Cognition => {
            "pose copied; rule action 0-11 or 255; policy state within bounds and finite"
        }
        StageId::Policy => "action 0-11 or 255 (hold)",
        StageId::Supervisor => "",
    }
}

fn latency_check(latency: &[u64], budget: Duration) -> Check {
    if latency.is_empty() {
        return Check {
            name: "latency",
            status: Status::Fail,
            detail: "no answer to time".into(),
        };
    }
    let p = percentiles(latency, 1e6);
    let within = latency
        .iter()
        .filter(|l| **l <= budget.as_nanos() as u64)
        .count();
    let share = within as f64 / latency.len() as f64;
    let detail = format!(
        "{within} of {} answers within {:.1} ms (p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms)",
        latency.len(),
        budget.as_secs_f64() * 1e3,
        p.p50,
        p.p99,
        p.max
    );
    Check {
        name: "latency",
        status: if share >= LATENCY_QUANTILE {
            Status::Pass
        } else {
            Status::Fail
        },
        detail: if share >= LATENCY_QUANTILE {
            detail
        } else {
            format!("{detail}: fewer than {:.0} %", LATENCY_QUANTILE * 100.0)
        },
    }
}

fn judge_heartbeats(stage: StageId, pid: Option<u32>, beats: &[Beat], watched: Duration) -> Check {
    let mine: Vec<&Beat> = beats
        .iter()
        .filter(|b| Some(b.pid) == pid && b.stage == stage as u32)
        .collect();
    let mut p = Vec::new();
    if beats.is_empty() {
        p.push(format!(
            "no heartbeat in {:.1} s: publish a Heartbeat (stage {}, your pid, state 1) every ~100 ms",
            watched.as_secs_f64(),
            stage as u32
        ));
    } else if mine.is_empty() {
        let b = beats[0];
        p.push(format!(
            "heartbeats carry stage {} pid {}, the candidate is stage {} pid {}: the supervisor matches them by both (exec the stage; do not fork it from a shell)",
            b.stage,
            b.pid,
            stage as u32,
            pid.unwrap_or(0)
        ));
    } else {
        if !mine.iter().any(|b| b.state == stage_state::READY) {
            p.push("no heartbeat with state 1 (ready)".into());
        }
        let gap = mine
            .windows(2)
            .map(|w| w[1].at.duration_since(w[0].at))
            .max()
            .unwrap_or_default();
        if gap > MAX_HEARTBEAT_GAP {
            p.push(format!(
                "{:.0} ms without a heartbeat (at most {} ms; beat every ~100 ms)",
                gap.as_secs_f64() * 1e3,
                MAX_HEARTBEAT_GAP.as_millis()
            ));
        }
        if mine.len() < 3 {
            p.push(format!(
                "{} heartbeats in {:.1} s",
                mine.len(),
                watched.as_secs_f64()
            ));
        }
    }
    let gap = mine
        .windows(2)
        .map(|w| w[1].at.duration_since(w[0].at))
        .max()
        .unwrap_or_default();
    check(
        "heartbeat",
        &p,
        format!(
            "{} heartbeats in {:.1} s from pid {}, ready, longest gap {:.0} ms",
            mine.len(),
            watched.as_secs_f64(),
            pid.unwrap_or(0),
            gap.as_secs_f64() * 1e3
        ),
    )
}

/// The candidate's `[run]` section (a lockstep run) and its configuration's `${...}`
/// placeholders.
fn candidate_settings(
    opts: &ConformanceOptions,
    run_id: u64,
) -> (shared_types::RunSection, Vec<(String, String)>) {
    let scenario_path = opts
        .scenario
        .canonicalize()
        .unwrap_or_else(|_| opts.scenario.clone());
    let run_section = shared_types::RunSection {
        run_id: Some(run_id.to_string()),
        scenario: Some(scenario_path.clone()),
        mode: Some("lockstep".into()),
        seed: Some(opts.seed as i64),
        pipeline: Some(opts.pipeline_name.clone()),
        pipeline_dir: Some(opts.pipeline_dir.clone()),
        ..Default::default()
    };
    let subs = vec![
        ("scenario".to_string(), scenario_path.display().to_string()),
        ("run_dir".to_string(), opts.work_dir.display().to_string()),
        ("domain".to_string(), opts.domain.to_string()),
    ];
    (run_section, subs)
}

/// The `sigterm` check: how the candidate ended when it was stopped (`already`: it had ended
/// before; `exit`: its last exit; `in_grace`: nothing had to be killed after `grace`).
fn sigterm_check(
    already: Option<ExitRecord>,
    exit: Option<ExitRecord>,
    in_grace: bool,
    grace: Duration,
) -> Check {
    match (already, exit) {
        (Some(e), _) => Check {
            name: "sigterm",
            status: Status::Skipped,
            detail: format!("it had ended before SIGTERM: {}", e.described()),
        },
        (None, Some(e)) if e.code == Some(0) && in_grace => Check {
            name: "sigterm",
            status: Status::Pass,
            detail: "exit 0 on SIGTERM".into(),
        },
        (None, Some(e)) => Check {
            name: "sigterm",
            status: Status::Fail,
            detail: format!(
                "on SIGTERM: {} (want exit 0 within {} ms)",
                e.reason,
                grace.as_millis()
            ),
        },
        (None, None) => skipped("sigterm", "no exit recorded"),
    }
}

/// Runs the candidate alone against the harness and checks it.
pub fn run(opts: &ConformanceOptions) -> Result<ConformanceReport, ConformanceError> {
    let scenario = Scenario::load(&opts.scenario, &[])
        .map_err(|e| ConformanceError::BadInput(e.to_string()))?;
    if opts.frames == 0 {
        return Err(ConformanceError::BadInput(
            "--frames must be at least 1".into(),
        ));
    }
    let config = opts.domain.iceoryx_config().map_err(HarnessError::Config)?;
    crate::cleanup::require_fresh(&opts.domain, &config, "conformance")
        .map_err(ConformanceError::BadInput)?;
    let run_id = monotonic_ns() ^ ((std::process::id() as u64) << 40);
    let (run_section, subs) = candidate_settings(opts, run_id);

    let node = NodeBuilder::new()
        .name(
            &"cel-conformance"
                .try_into()
                .map_err(iceoryx2("node name"))?,
        )
        .config(&config)
        .create::<ipc::Service>()
        .map_err(iceoryx2("cannot create the harness node"))?;
    let mut sup = Supervisor::new(
        std::slice::from_ref(&opts.spec),
        opts.domain.as_str(),
        &opts.work_dir,
        &opts.log_level,
        &run_section,
        subs,
    )
    .map_err(HarnessError::Spawn)?;
    sup.startup_timeout = Duration::from_secs(86_400);
    sup.spawn_all().map_err(HarnessError::Spawn)?;
    let pid = sup.stages.first().and_then(|s| s.pid);
    let log = sup
        .stages
        .first()
        .map(|s| s.log_path.display().to_string())
        .unwrap_or_default();
    let started = Instant::now();

    let result = check_candidate(opts, &config, &node, &mut sup, run_id, &scenario, started);

    // SIGTERM, then the verdict on how it ended.
    let already = sup.stages.first().and_then(|s| s.exits.last().cloned());
    let killed = sup.stop_all(opts.stop_grace);
    let exit = sup.stages.first().and_then(|s| s.exits.last().cloned());
    drop(node);
    crate::cleanup::clean_domain(&opts.domain, &config);

    let (mut checks, mut report) = result?;
    checks.push(sigterm_check(
        already,
        exit,
        killed.is_empty(),
        opts.stop_grace,
    ));
    report.pid = pid;
    report.log = log;
    report.passed = checks.iter().all(|c| c.status == Status::Pass);
    report.checks = checks;
    Ok(report)
}

type Checked = (Vec<Check>, ConformanceReport);

/// Every check of `cel conformance`, in the order of its report: the candidate's services
/// against the contract (`services`, `types`, `qos`), the functional checks, then `sigterm`.
pub const CHECKS: [&str; 12] = [
    "services",
    "types",
    "qos",
    "ports",
    "heartbeat",
    "answers",
    "header",
    "trace",
    "order",
    "latency",
    "payload",
    "sigterm",
];

/// The functional checks (`ports` to `payload`), skipped when the harness cannot join the
/// candidate.
const FUNCTIONAL_CHECKS: &[&str] = CHECKS.split_at(3).1.split_at(8).0;

/// What the steps of a check share: the options, the harness's node, the run, when the
/// candidate started and the stage's input and output services.
struct Harness<'a> {
    opts: &'a ConformanceOptions,
    node: &'a Node<ipc::Service>,
    run_id: u64,
    started: Instant,
    ins: &'static [&'static str],
    outs: &'static [&'static str],
}

/// The candidate's checks but `sigterm`: its services against the contract, then (if the
/// harness can join them) its ports, heartbeat and answers to the inputs it is driven with.
fn check_candidate(
    opts: &ConformanceOptions,
    config: &iceoryx2::config::Config,
    node: &Node<ipc::Service>,
    sup: &mut Supervisor,
    run_id: u64,
    scenario: &Scenario,
    started: Instant,
) -> Result<Checked, ConformanceError> {
    let (ins, outs) = stage_services(opts.stage);
    let h = Harness {
        opts,
        node,
        run_id,
        started,
        ins,
        outs,
    };
    let mut report = new_report(opts);
    let mut checks = Vec::new();
    // 1. Discovery: wait until the candidate has created all its services (or ended).
    let mut expected: Vec<&'static str> = ins.iter().chain(outs.iter()).copied().collect();
    expected.push(Heartbeat::SERVICE);
    let (found, ended) = h.discover(config, sup, &expected)?;
    if !h.contract_checks(&expected, &found, ended.as_ref(), &mut checks) {
        return Ok((checks, report));
    }
    // 2. The harness joins: heartbeats first, then the stage's neighbours.
    let heartbeats: Input<Heartbeat> =
        Input::open_standalone(node, &opts.domain).map_err(port("heartbeat"))?;
    let mut watch = Watch {
        sup,
        heartbeats: &heartbeats,
        beats: Vec::new(),
        ended: false,
    };
    let mut synth = Synth::new(scenario, opts.seed, opts.template_side);
    let (ports, obs) = h.drive(&mut watch, &mut synth)?;
    // Watch the heartbeats long enough for the gap check.
    while started.elapsed() < MIN_WATCH && !watch.ended {
        wait_on(&mut watch, &[], Duration::from_millis(50))?;
    }
    let watched = started.elapsed();
    let pid = watch.sup.stages.first().and_then(|s| s.pid);
    checks.push(ports);
    checks.push(judge_heartbeats(opts.stage, pid, &watch.beats, watched));
    let (mut judged, latency, own) = if opts.stage == StageId::Simulator {
        judge_simulator(&obs, opts.budget)
    } else {
        judge_relay(opts.stage, &obs, opts.budget)
    };
    checks.append(&mut judged);
    report.inputs_sent = obs.sent.iter().filter(|s| !s.burst).count() as u64;
    report.burst = obs.sent.iter().filter(|s| s.burst).count() as u64;
    report.answers = obs.answers.len() as u64;
    report.latency_ms = percentiles(&latency, 1e6);
    report.stage_time_ms = percentiles(&own, 1e6);
    let mine: Vec<&Beat> = watch.beats.iter().filter(|b| Some(b.pid) == pid).collect();
    report.heartbeats = mine.len() as u64;
    report.skipped_reported = mine.last().map_or(0, |b| b.skipped);
    Ok((checks, report))
}

/// The report before any check.
fn new_report(opts: &ConformanceOptions) -> ConformanceReport {
    ConformanceReport {
        stage: opts.stage.name().to_string(),
        command: opts.spec.command_text.clone(),
        domain: opts.domain.to_string(),
        log: String::new(),
        pid: None,
        inputs_sent: 0,
        burst: 0,
        answers: 0,
        latency_ms: Percentiles::default(),
        stage_time_ms: Percentiles::default(),
        budget_ms: opts.budget.as_secs_f64() * 1e3,
        heartbeats: 0,
        skipped_reported: 0,
        checks: Vec::new(),
        passed: false,
    }
}

/// A payload that is out of the contract: a negative or non-finite value, pose or camera not
/// copied from the frame.
fn similarity_problem(sent: &Sent, m: &SimilarityMap) -> Option<String> {
    if m.values.iter().any(|v| !v.is_finite() || *v < 0.0) {
        Some("a map value is negative or not finite".into())
    } else if m.pose != sent.pose || m.camera != sent.camera {
        Some("pose or camera not copied from the frame".into())
    } else {
        None
    }
}

/// A payload that is out of the contract: a non-finite value, the pose not copied, a history
/// or peaks out of bounds.
fn fused_problem(sent: &Sent, f: &FusedState) -> Option<String> {
    let finite = f.raw.iter().chain(f.fused.iter()).all(|v| v.is_finite());
    if !finite {
        Some("a map value is not finite".into())
    } else if f.pose != sent.pose {
        Some("pose not copied".into())
    } else if f.history_len as usize > HISTORY
        || f.peaks.n as usize > MAX_PEAKS
        || f.n_tracked as usize > MAX_PEAKS
    {
        Some(format!(
            "history_len {} / peaks {} / tracked {} out of bounds",
            f.history_len, f.peaks.n, f.n_tracked
        ))
    } else {
        None
    }
}

/// A payload that is out of the contract: the pose not copied, a rule action out of range, a
/// policy state too long or not finite.
fn decision_problem(sent: &Sent, dcs: &Decision) -> Option<String> {
    let n = dcs.policy_state_len as usize;
    if dcs.pose != sent.pose {
        Some("pose not copied".into())
    } else if dcs.rule_action as usize >= NUM_ACTIONS && dcs.rule_action != NO_ACTION {
        Some(format!("rule action {}", dcs.rule_action))
    } else if n > POLICY_STATE_DIM || dcs.policy_state[..n].iter().any(|v| !v.is_finite()) {
        Some(format!("policy state length {n} or a value not finite"))
    } else {
        None
    }
}

/// A payload that is out of the contract: an action index out of range.
fn action_problem(_: &Sent, a: &Action) -> Option<String> {
    (a.action as usize >= NUM_ACTIONS && a.action != NO_ACTION)
        .then(|| format!("action index {}", a.action))
}

impl Harness<'_> {
    /// Waits until the candidate has created every `expected` service (or ended, or the
    /// startup timeout passed): the services found, and how it ended if it did.
    fn discover(
        &self,
        config: &iceoryx2::config::Config,
        sup: &mut Supervisor,
        expected: &[&'static str],
    ) -> Result<(BTreeMap<String, Found>, Option<ExitRecord>), ConformanceError> {
        let opts = self.opts;
        let mut ended = None;
        loop {
            let found = list_services(config, &opts.domain)?;
            let complete = expected.iter().all(|s| {
                found
                    .get(*s)
                    .is_some_and(|f| f.pubsub.is_some() && f.event.is_some())
            });
            let _ = sup.poll();
            if let Some(e) = sup.stages.first().and_then(|s| s.exits.last()) {
                ended = Some(e.clone());
            }
            if complete || ended.is_some() || self.started.elapsed() > opts.startup_timeout {
                return Ok((found, ended));
            }
            std::thread::sleep(Duration::from_millis(25));
        }
    }

    /// The `services`, `types` and `qos` checks; whether the harness can join the candidate
    /// (if not, the functional checks are pushed as skipped).
    fn contract_checks(
        &self,
        expected: &[&'static str],
        found: &BTreeMap<String, Found>,
        ended: Option<&ExitRecord>,
        checks: &mut Vec<Check>,
    ) -> bool {
        let opts = self.opts;
        let cmp = compare_with_contract(expected, found, &opts.domain);
        let names: Vec<String> = expected.iter().map(|s| s.to_string()).collect();
        let mut missing = cmp.missing.clone();
        if let Some(e) = ended {
            missing.insert(
                0,
                format!(
                    "the candidate ended {:.1} s after its start: {}{}",
                    self.started.elapsed().as_secs_f64(),
                    e.reason,
                    if e.last_log_line.is_empty() {
                        String::new()
                    } else {
                        format!(": {}", e.last_log_line)
                    }
                ),
            );
        } else if !missing.is_empty() {
            missing.insert(
                0,
                format!("not opened within {} s", opts.startup_timeout.as_secs_f64()),
            );
        }
        checks.push(check(
            "services",
            &missing,
            format!("opens {} (each with its event service)", names.join(", ")),
        ));
        checks.push(check(
            "types",
            &cmp.types,
            "every payload type name, size and alignment as in the contract",
        ));
        checks.push(check(
            "qos",
            &cmp.qos,
            "buffer, history, port, node and borrow limits and safe overflow as in the contract",
        ));
        if ended.is_some() || !cmp.types.is_empty() || !cmp.qos.is_empty() {
            let why = if ended.is_some() {
                "the candidate had ended"
            } else {
                "its services differ from the contract: the harness cannot join them"
            };
            for name in FUNCTIONAL_CHECKS {
                checks.push(skipped(name, why));
            }
            return false;
        }
        true
    }

    /// The `ports` check: a subscriber on every input, a publisher on every output and on the
    /// heartbeat (given a moment: they exist once its services do, normally).
    fn check_ports(&self, watch: &mut Watch<'_>) -> Check {
        let (node, d) = (self.node, &self.opts.domain);
        let until = Instant::now() + Duration::from_secs(2);
        loop {
            let mut p = Vec::new();
            for s in self.ins {
                match counts_by_name(node, d, s) {
                    Some((_, subs)) if subs >= 1 => {}
                    _ => p.push(format!("no subscriber on {}", d.service_name(s))),
                }
            }
            for s in self.outs.iter().chain([&Heartbeat::SERVICE]) {
                match counts_by_name(node, d, s) {
                    Some((pubs, _)) if pubs >= 1 => {}
                    _ => p.push(format!("no publisher on {}", d.service_name(s))),
                }
            }
            if p.is_empty() || Instant::now() > until {
                return check(
                    "ports",
                    &p,
                    format!(
                        "subscribes {}, publishes {} and heartbeat",
                        self.ins.join(", "),
                        self.outs.join(", ")
                    ),
                );
            }
            watch.take_heartbeats();
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for the candidate's ready heartbeat (or the startup timeout) before the first
    /// input.
    fn wait_ready(&self, watch: &mut Watch<'_>) -> Result<(), ConformanceError> {
        let (opts, stage) = (self.opts, self.opts.stage);
        let pid = watch.sup.stages.first().and_then(|s| s.pid);
        while self.started.elapsed() < opts.startup_timeout && !watch.ended {
            if watch.beats.iter().any(|b| {
                Some(b.pid) == pid && b.stage == stage as u32 && b.state == stage_state::READY
            }) {
                return Ok(());
            }
            wait_on(watch, &[], Duration::from_millis(50))?;
        }
        Ok(())
    }

    /// The driver of the stage: it opens its ports, checks the candidate's, waits for it to
    /// be ready, then drives it. The `ports` check and what was observed.
    fn drive(
        &self,
        watch: &mut Watch<'_>,
        synth: &mut Synth,
    ) -> Result<(Check, Observed), ConformanceError> {
        match self.opts.stage {
            StageId::Simulator => {
                let ports = self.check_ports(watch);
                self.wait_ready(watch)?;
                let obs = drive_simulator(watch, self.opts, self.run_id, self.node)?;
                Ok((ports, obs))
            }
            // The templates first (taken on their own wake-up; give them a moment), then the
            // frames.
            StageId::Perception => self.side_relay::<Frame, Templates, SimilarityMap>(
                watch,
                synth,
                (StageId::Simulator, "frame", "similarity"),
                (StageId::Simulator, "templates", Duration::from_millis(200)),
                |s, t| {
                    let side = s.template_side;
                    t.generation = 1;
                    s.sim.templates(t, side);
                },
                |s, f| s.frame(f),
                similarity_problem,
            ),
            StageId::Memory => self.plain_relay::<SimilarityMap, FusedState>(
                watch,
                synth,
                (StageId::Perception, "similarity", "fused"),
                |s, m| s.similarity(m),
                fused_problem,
            ),
            // The world map first (given a moment), then the fused states.
            StageId::Cognition => self.side_relay::<FusedState, WorldMap, Decision>(
                watch,
                synth,
                (StageId::Memory, "fused", "decision"),
                (StageId::Simulator, "world", Duration::from_millis(100)),
                |s, w| s.sim.world_map(w),
                |s, f| s.fused(f),
                decision_problem,
            ),
            StageId::Policy => self.plain_relay::<Decision, Action>(
                watch,
                synth,
                (StageId::Cognition, "decision", "action"),
                |s, dcs| s.decision(dcs),
                action_problem,
            ),
            StageId::Supervisor => Err(ConformanceError::BadInput(
                "the supervisor is not a stage".into(),
            )),
        }
    }

    /// A middle stage that needs nothing but its input: `ports` = (who publishes the input,
    /// the input's service, the output's service).
    fn plain_relay<I: Message, O: Message>(
        &self,
        watch: &mut Watch<'_>,
        synth: &mut Synth,
        ports: (StageId, &'static str, &'static str),
        fill: impl FnMut(&mut Synth, &mut I),
        validate: impl Fn(&Sent, &O) -> Option<String>,
    ) -> Result<(Check, Observed), ConformanceError> {
        let (node, d) = (self.node, &self.opts.domain);
        let feed: Output<I> = Output::open(node, d, ports.0).map_err(port(ports.1))?;
        let out: Input<O> = Input::open_standalone(node, d).map_err(port(ports.2))?;
        self.join_and_relay(watch, synth, &feed, &out, no_prime, fill, validate)
    }

    /// A middle stage fed on `feed`: the ports check, ready, `prime` (what it needs before
    /// its first input, e.g. the templates; it returns how long to give the candidate to take
    /// it), then the relay.
    #[allow(clippy::too_many_arguments)]
    fn join_and_relay<I: Message, O: Message>(
        &self,
        watch: &mut Watch<'_>,
        synth: &mut Synth,
        feed: &Output<I>,
        out: &Input<O>,
        prime: impl FnOnce(&mut Synth, Header) -> Result<Duration, ConformanceError>,
        fill: impl FnMut(&mut Synth, &mut I),
        validate: impl Fn(&Sent, &O) -> Option<String>,
    ) -> Result<(Check, Observed), ConformanceError> {
        let ports = self.check_ports(watch);
        self.wait_ready(watch)?;
        let h = Header {
            run_id: self.run_id,
            capture_ns: monotonic_ns(),
            ..Header::default()
        };
        let settle = prime(synth, h)?;
        if !settle.is_zero() {
            wait_on(watch, &[], settle)?;
        }
        let obs = drive_relay(
            watch,
            self.opts,
            self.run_id,
            synth,
            feed,
            out,
            fill,
            validate,
        )?;
        Ok((ports, obs))
    }

    /// A middle stage with a side input it needs before its first input (the templates, the
    /// world map): `ports` as in `plain_relay`, `side` = (who publishes the side input, its
    /// service, how long the candidate is given to take it); `write_side` writes it, once.
    #[allow(clippy::too_many_arguments)]
    fn side_relay<I: Message, S: Message, O: Message>(
        &self,
        watch: &mut Watch<'_>,
        synth: &mut Synth,
        ports: (StageId, &'static str, &'static str),
        side: (StageId, &'static str, Duration),
        write_side: impl FnOnce(&mut Synth, &mut S),
        fill: impl FnMut(&mut Synth, &mut I),
        validate: impl Fn(&Sent, &O) -> Option<String>,
    ) -> Result<(Check, Observed), ConformanceError> {
        let (node, d) = (self.node, &self.opts.domain);
        let feed: Output<I> = Output::open(node, d, ports.0).map_err(port(ports.1))?;
        let side_out: Output<S> = Output::open(node, d, side.0).map_err(port(side.1))?;
        let out: Input<O> = Input::open_standalone(node, d).map_err(port(ports.2))?;
        let prime = |synth: &mut Synth, h: Header| {
            side_out
                .publish(h, None, |m| write_side(synth, m))
                .map_err(send(side.1))?;
            Ok(side.2)
        };
        self.join_and_relay(watch, synth, &feed, &out, prime, fill, validate)
    }
}

/// A stage that needs nothing before its first input.
fn no_prime(_: &mut Synth, _: Header) -> Result<Duration, ConformanceError> {
    Ok(Duration::ZERO)
}

/// The checks on a simulator candidate (lockstep: each action answered by the next frame).
fn judge_simulator(obs: &Observed, budget: Duration) -> (Vec<Check>, Vec<u64>, Vec<u64>) {
    let extra = |k: &str| obs.extra.get(k).cloned().unwrap_or_default();
    let mut answers_p = extra("answers");
    if let Some(why) = &obs.stopped {
        answers_p.push(why.clone());
    }
    let mut order_p = Vec::new();
    for w in obs.answers.windows(2) {
        if w[1].header.frame_id != w[0].header.frame_id + 1 {
            order_p.push(format!(
                "frame {} after frame {} (lockstep: one frame per action, in order)",
                w[1].header.frame_id, w[0].header.frame_id
            ));
        }
    }
    if obs.answers.first().is_some_and(|a| a.header.frame_id != 0) {
        order_p.push("the first frame of an episode is not frame 0".into());
    }
    let mut payload_p = extra("payload");
    payload_p.extend(obs.answers.iter().filter_map(|a| a.problem.clone()));
    // Latency: action sent to the next frame taken.
    let mut latency = Vec::new();
    let mut own = Vec::new();
    for s in &obs.sent {
        if let Some(a) = obs
            .answers
            .iter()
            .find(|a| a.header.frame_id == s.header.frame_id + 1)
        {
            latency.push(a.recv_ns.saturating_sub(s.send_ns));
            if let Some(st) = a.header.trace.stamps().first() {
                own.push(st.send_ns.saturating_sub(st.recv_ns));
            }
        }
    }
    let n = obs.sent.len();
    let checks = vec![
        check(
            "answers",
            &answers_p,
            format!(
                "each of {n} actions applied and answered by the next frame and its truth{}",
                obs.note.as_deref().unwrap_or("")
            ),
        ),
        check(
            "header",
            &extra("header"),
            "frames carry the run and episode of control; truth carries its frame's header",
        ),
        check(
            "trace",
            &extra("trace"),
            "each frame starts a trace with the simulator's stamp; truth returns the action's whole trace",
        ),
        check("order", &order_p, "frames 0, 1, 2, ... in order"),
        latency_check(&latency, budget),
        check("payload", &payload_p, payload_ok(StageId::Simulator)),
    ];
    (checks, latency, own)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::harness_error::source_as;

    #[test]
    fn the_functional_checks_are_those_from_ports_to_payload() {
        let at = |name| CHECKS.iter().position(|c| *c == name);
        assert_eq!((at("ports"), at("payload")), (Some(3), Some(10)));
        assert_eq!(FUNCTIONAL_CHECKS, &CHECKS[3..=10]);
    }

    fn header(frame_id: u64, stages: &[StageId]) -> Header {
        let mut h = Header {
            run_id: 7,
            frame_id,
            capture_ns: 1_000 + frame_id,
            ..Header::default()
        };
        for (i, s) in stages.iter().enumerate() {
            h.trace.push(TraceStamp {
                stage: *s as u32,
                _reserved: 0,
                recv_ns: 10 + i as u64,
                send_ns: 11 + i as u64,
            });
        }
        h
    }

    fn sent(frame_id: u64, burst: bool) -> Sent {
        Sent {
            header: header(frame_id, &[StageId::Simulator, StageId::Perception]),
            send_ns: 100 * (frame_id + 1),
            burst,
            pose: UavPose::default(),
            camera: CameraIntrinsics::default(),
        }
    }

    /// A memory answer to `s`: its header and one memory stamp inside the sent..taken window.
    fn answer(s: &Sent, frame_id: u64) -> Answer {
        let mut h = s.header;
        h.frame_id = frame_id;
        h.trace.push(TraceStamp {
            stage: StageId::Memory as u32,
            _reserved: 0,
            recv_ns: s.send_ns + 5,
            send_ns: s.send_ns + 20,
        });
        Answer {
            header: h,
            recv_ns: s.send_ns + 30,
            problem: None,
        }
    }

    fn status(checks: &[Check], name: &str) -> Status {
        checks
            .iter()
            .find(|c| c.name == name)
            .map(|c| c.status)
            .unwrap_or(Status::Skipped)
    }

    #[test]
    fn a_faithful_relay_passes_every_answer_check() {
        let mut obs = Observed::default();
        for k in 0..6 {
            obs.sent.push(sent(k, k >= 4));
        }
        for k in [0, 1, 2, 3, 5] {
            let s = obs.sent[k as usize];
            obs.answers.push(answer(&s, k));
        }
        let (checks, latency, own) = judge_relay(StageId::Memory, &obs, Duration::from_millis(33));
        for c in &checks {
            assert_eq!(c.status, Status::Pass, "{c:?}");
        }
        assert_eq!(
            latency,
            vec![30; 4],
            "only the inputs sent one by one are timed"
        );
        assert_eq!(own, vec![15; 5]);
    }

    #[test]
    fn answers_with_the_next_frame_id_fail_answers_and_header() {
        let mut obs = Observed::default();
        for k in 0..4 {
            obs.sent.push(sent(k, false));
        }
        for k in 0..4 {
            let s = obs.sent[k as usize];
            obs.answers.push(answer(&s, k + 1));
        }
        let (checks, _, _) = judge_relay(StageId::Memory, &obs, Duration::from_millis(33));
        assert_eq!(status(&checks, "answers"), Status::Fail);
        let detail = &checks[0].detail;
        assert!(
            detail.contains("frame ids no input had (e.g. [4])"),
            "{detail}"
        );
        assert!(
            detail.contains("1 of 4 inputs got no answer (e.g. frame [0])"),
            "{detail}"
        );
        // Frames 1..3 are matched with inputs of another capture time.
        assert_eq!(status(&checks, "header"), Status::Fail);
    }

    #[test]
    fn a_lost_stamp_a_foreign_stage_id_and_a_late_answer_are_named() {
        let mut obs = Observed::default();
        for k in 0..3 {
            obs.sent.push(sent(k, false));
        }
        let mut a0 = answer(&obs.sent[0], 0);
        a0.header.trace = header(0, &[StageId::Simulator]).trace; // dropped the perception stamp
        let mut a1 = answer(&obs.sent[1], 1);
        a1.header.trace.stamps[2].stage = StageId::Policy as u32;
        let mut a2 = answer(&obs.sent[2], 2);
        a2.recv_ns = obs.sent[2].send_ns + 50_000_000;
        obs.answers = vec![a0, a1, a2];
        let (checks, _, _) = judge_relay(StageId::Memory, &obs, Duration::from_millis(33));
        assert_eq!(status(&checks, "trace"), Status::Fail);
        let trace = &checks
            .iter()
            .find(|c| c.name == "trace")
            .map(|c| c.detail.clone());
        let trace = trace.as_deref().unwrap_or_default();
        assert!(
            trace.contains("frame 0: the input's 2 stamps are not kept"),
            "{trace}"
        );
        assert!(
            trace.contains("frame 1: its stamp names stage 5"),
            "{trace}"
        );
        // 2 of 3 within the budget is below 95 %.
        assert_eq!(status(&checks, "latency"), Status::Fail);
    }

    #[test]
    fn answers_out_of_order_fail_order() {
        let mut obs = Observed::default();
        for k in 0..3 {
            obs.sent.push(sent(k, false));
        }
        obs.answers = vec![
            answer(&obs.sent[1], 1),
            answer(&obs.sent[0], 0),
            answer(&obs.sent[2], 2),
        ];
        let (checks, _, _) = judge_relay(StageId::Memory, &obs, Duration::from_millis(33));
        assert_eq!(status(&checks, "order"), Status::Fail);
        assert_eq!(status(&checks, "answers"), Status::Pass);
    }

    #[test]
    fn a_service_of_another_type_or_qos_is_named_with_both() {
        let domain = Domain::new("unit").unwrap_or_else(|e| panic!("{e}"));
        let mut found = BTreeMap::new();
        let event = EventDetails {
            max_notifiers: EVENT_MAX_NOTIFIERS,
            max_listeners: EVENT_MAX_LISTENERS,
            max_nodes: 16,
        };
        let c = contract_of(SimilarityMap::SERVICE).unwrap_or_else(|| panic!("similarity"));
        found.insert(
            SimilarityMap::SERVICE.to_string(),
            Found {
                pubsub: Some(PubSubDetails {
                    type_name: "cel::SimilarityMap/v0".into(),
                    size: c.size,
                    align: c.align,
                    subscriber_max_buffer: 2,
                    history: c.history,
                    max_subscribers: c.max_subscribers,
                    max_publishers: c.max_publishers,
                    max_nodes: c.max_nodes,
                    max_borrowed: c.max_borrowed,
                    safe_overflow: true,
                }),
                event: Some(event),
            },
        );
        let r = compare_with_contract(
            &[SimilarityMap::SERVICE, FusedState::SERVICE],
            &found,
            &domain,
        );
        assert_eq!(r.types.len(), 1);
        assert!(r.types[0].contains("cel/unit/similarity"), "{:?}", r.types);
        assert!(r.types[0].contains("'cel::SimilarityMap/v0' (1408 B, align 8)"));
        assert!(r.types[0].contains("the contract's 'cel::SimilarityMap/v1'"));
        assert_eq!(
            r.qos,
            vec!["cel/unit/similarity: subscriber_max_buffer_size 2 (contract 64)".to_string()]
        );
        assert_eq!(
            r.missing,
            vec![
                "cel/unit/fused (publish-subscribe)".to_string(),
                "cel/unit/fused (event)".to_string()
            ]
        );
    }

    #[test]
    fn a_send_that_fails_names_the_service_and_keeps_the_stage_error() {
        let failed = cel_stage::StageError::Send {
            service: "cel/unit/action".into(),
            step: "loan",
            source: "out of slots".into(),
        };
        let e = send("action")(failed);
        let text = e.to_string();
        assert!(
            text.starts_with("action: cannot send on 'cel/unit/action': loan"),
            "{text}"
        );
        let source = source_as::<cel_stage::StageError>(&e).expect("the StageError");
        assert!(matches!(
            source,
            cel_stage::StageError::Send { step: "loan", .. }
        ));
    }

    #[test]
    fn an_iceoryx2_error_of_the_harness_shows_through_with_its_source() {
        let bad = FileName::new(b"no/slash").expect_err("a file name has no '/'");
        let e = ConformanceError::from(iceoryx2("cannot list services")(bad));
        assert!(e.to_string().starts_with("cannot list services: "), "{e}");
        assert!(source_as::<SemanticStringError>(&e).is_some());
    }
}
