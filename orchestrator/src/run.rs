//! `cel run`: start the pipeline, run the episodes through `control`, account them from
//! `truth`, stop everything and report.

use crate::cleanup;
use crate::metrics::{mean_sd, percentiles, stage_name, EpisodeResult, LatencyStats, Percentiles};
use crate::pipeline::Pipeline;
use crate::supervisor::{StageEvent, Supervisor};
use cel_stage::{Input, Output, Wakeable};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use shared_types::*;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Time mode of a run (DESIGN.md, Time).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeMode {
    Realtime,
    Lockstep,
}

impl TimeMode {
    fn wire(self) -> u32 {
        match self {
            TimeMode::Realtime => time_mode::REALTIME,
            TimeMode::Lockstep => time_mode::LOCKSTEP,
        }
    }
}

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub pipeline: Pipeline,
    pub scenario: PathBuf,
    /// Training: several scenarios, episode i runs scenarios[i % n] (the first is `scenario`).
    pub scenarios: Vec<PathBuf>,
    pub episodes: u32,
    pub mode: TimeMode,
    pub seed: u64,
    /// 0: the scenario's own step limit.
    pub max_steps: u32,
    pub lockstep_timeout_ms: u32,
    pub domain: Domain,
    pub run_dir: PathBuf,
    pub log_level: String,
    pub startup_timeout: Duration,
    pub episode_timeout: Duration,
    pub stop_grace: Duration,
    /// Print a line per episode on stderr.
    pub progress: bool,
    /// End the run once this many frames have been captured (`cel bench`); the episode in
    /// flight is stopped and reported as aborted.
    pub stop_after_frames: Option<u64>,
    /// Lets another thread end the run and see it ending (`cel chaos`).
    pub control: Option<std::sync::Arc<RunControl>>,
    /// Called once for every episode that ends with its final truth (`cel eval`'s progress).
    pub on_episode: Option<EpisodeHook>,
    /// Record the run's services into an MCAP file (`cel-recorder`, docs/recording.md).
    pub record: Option<RecordSpec>,
}

/// What `cel-recorder` writes, and where.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSpec {
    pub path: PathBuf,
    /// Every n-th camera frame.
    pub every: u64,
    /// Images stop past this size (MB); the small channels go on.
    pub cap_mb: u64,
    /// Every sample of the small services byte for byte, and the stages' configurations
    /// attached: what `cel replay` needs.
    pub contract: bool,
}

/// The recorder process of a run: an observer beside the stages, outside the supervisor's
/// restart and heartbeat rules (a recorder that dies loses the recording, not the run).
struct RecorderProcess {
    child: std::process::Child,
    stats: PathBuf,
    /// Made by the recorder once its subscriptions are open.
    ready_file: PathBuf,
    started: Instant,
}

/// What the recorder made, and what it cost.
struct RecorderOutcome {
    stats: Option<serde_json::Value>,
    cpu_seconds: Option<f64>,
    wall_seconds: f64,
}

impl RecorderProcess {
    fn start(
        spec: &RecordSpec,
        domain: &Domain,
        run_dir: &std::path::Path,
        stages: &[crate::supervisor::ManagedStage],
    ) -> Result<Self, RunError> {
        let program = crate::pipeline::resolve_command("cel-recorder", std::path::Path::new("."))
            .unwrap_or_else(|| PathBuf::from("cel-recorder"));
        let stats = run_dir.join("recording.json");
        let ready_file = run_dir.join("recorder.ready");
        let _ = std::fs::remove_file(&ready_file);
        let log = std::fs::File::create(run_dir.join("logs").join("recorder.log"))
            .map_err(|e| RunError::Setup(format!("recorder log: {e}")))?;
        let mut cmd = std::process::Command::new(&program);
        if spec.contract {
            cmd.arg("--contract");
            for stage in stages {
                let name = stage.spec.role.name();
                cmd.arg("--attach").arg(format!(
                    "{}={}",
                    cel_recorder::config_attachment(name),
                    stage.config_path.display()
                ));
            }
        }
        cmd.arg("--ready-file").arg(&ready_file);
        cmd.arg("--transport").arg(domain.transport().name());
        cmd.arg("--domain")
            .arg(domain.as_str())
            .arg("--out")
            .arg(&spec.path)
            .arg("--every")
            .arg(spec.every.to_string())
            .arg("--cap-mb")
            .arg(spec.cap_mb.to_string())
            .arg("--stats")
            .arg(&stats)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::from(log));
        crate::supervisor::die_with_supervisor(&mut cmd);
        let child = cmd
            .spawn()
            .map_err(|e| RunError::Setup(format!("cannot start {}: {e}", program.display())))?;
        Ok(RecorderProcess {
            child,
            stats,
            ready_file,
            started: Instant::now(),
        })
    }

    /// Whether its subscriptions are open (or it has ended: nothing to wait for).
    fn ready(&mut self) -> bool {
        self.ready_file.exists() || !matches!(self.child.try_wait(), Ok(None))
    }

    /// SIGTERM, then up to `grace` for the file's summary and footer, then SIGKILL.
    fn stop(mut self, grace: Duration) -> RecorderOutcome {
        let wall_seconds = self.started.elapsed().as_secs_f64();
        let _ = std::fs::remove_file(&self.ready_file);
        if let Ok(Some(status)) = self.child.try_wait() {
            eprintln!(
                "cel: the recorder ended before the run ({status}); the recording reads back up to its last flush"
            );
            return RecorderOutcome {
                stats: None,
                cpu_seconds: None,
                wall_seconds,
            };
        }
        // Its CPU time so far (it is idle from here on: the stages are stopped).
        let cpu_seconds = crate::supervisor::proc_cpu_ticks(self.child.id())
            .map(|t| t as f64 / crate::supervisor::clock_ticks_per_second());
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let until = Instant::now() + grace;
        loop {
            match self.child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(10)),
                _ => {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    eprintln!("cel: the recorder did not finish in time; the recording reads back up to its last flush");
                    break;
                }
            }
        }
        RecorderOutcome {
            stats: std::fs::read_to_string(&self.stats)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok()),
            cpu_seconds,
            wall_seconds,
        }
    }
}

/// A callback for each finished episode, shareable between runs on several threads.
#[derive(Clone)]
pub struct EpisodeHook(pub std::sync::Arc<dyn Fn() + Send + Sync>);

impl std::fmt::Debug for EpisodeHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("EpisodeHook")
    }
}

impl RunOptions {
    /// Options with the defaults every command starts from: one episode from seed 1 at the
    /// scenario's step limit, a 1 s lockstep timeout, 20 s to start, 600 s per episode, 3 s
    /// between SIGTERM and SIGKILL, no progress lines.
    pub fn new(
        pipeline: Pipeline,
        scenario: PathBuf,
        mode: TimeMode,
        domain: Domain,
        run_dir: PathBuf,
    ) -> RunOptions {
        RunOptions {
            pipeline,
            scenario,
            scenarios: Vec::new(),
            episodes: 1,
            mode,
            seed: 1,
            max_steps: 0,
            lockstep_timeout_ms: 1000,
            domain,
            run_dir,
            log_level: "info".into(),
            startup_timeout: Duration::from_secs(20),
            episode_timeout: Duration::from_secs(600),
            stop_grace: Duration::from_millis(3000),
            progress: false,
            stop_after_frames: None,
            record: None,
            control: None,
            on_episode: None,
        }
    }
}

/// Set from another thread: `stop` ends the run at the next tick (the episode in flight is
/// reported as aborted); the run sets `stopping` once it stops its stages.
#[derive(Debug, Default)]
pub struct RunControl {
    pub stop: std::sync::atomic::AtomicBool,
    pub stopping: std::sync::atomic::AtomicBool,
}

/// Why a run could not be carried out.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Setup(String),
    /// The supervisor's own port on a service could not be opened: a contract mismatch
    /// (another type or QoS on the service) keeps its typed source.
    #[error("the supervisor's port on '{service}': {source}")]
    Port {
        service: &'static str,
        #[source]
        source: cel_stage::StageError,
    },
    #[error(transparent)]
    Spawn(#[from] crate::supervisor::SpawnError),
}

/// Per-stage lines of the summary.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageSummary {
    pub stage: String,
    pub command: String,
    pub starts: u32,
    pub restarts: u32,
    pub cpu_seconds: f64,
    /// CPU time over the run's wall time, in % of one core.
    pub cpu_percent: f64,
    pub latency_us: Percentiles,
    pub exits: Vec<crate::supervisor::ExitRecord>,
    pub recovery_ms: Vec<f64>,
    pub gave_up: Option<String>,
    pub log: String,
    /// Inputs the stage skipped (latest wins: it processed a newer one instead).
    pub skipped: u64,
}

/// One hop's latency.
#[derive(Debug, Clone, serde::Serialize)]
pub struct HopSummary {
    pub from: String,
    pub to: String,
    pub latency_us: Percentiles,
}

/// Width of one bin of `RunSummary::e2e_histogram`, ms.
/// How often the supervisor checks its children for exits and hangs: a killed stage is seen
/// within this (docs/faults.md).
const SUPERVISOR_TICK: Duration = Duration::from_millis(20);

/// An output service the supervisor observes for the input deadline: it reports the
/// (episode, frame) of each sample of this run.
trait OutputSeen {
    fn seen(&self, run_id: u64, f: &mut dyn FnMut(u32, u64));
}

impl<T: Message> OutputSeen for Input<T> {
    fn seen(&self, run_id: u64, f: &mut dyn FnMut(u32, u64)) {
        self.drain_events();
        let _ = self.take_all(|m| {
            let h = m.header();
            if h.run_id == run_id {
                f(h.episode, h.frame_id);
            }
        });
    }
}

pub const E2E_BIN_MS: f64 = 0.25;
/// Bins of `RunSummary::e2e_histogram` (the last holds everything from 39.75 ms up).
pub const E2E_BINS: usize = 160;

/// The summary `cel run` prints and writes as JSON.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub pipeline: String,
    pub pipeline_file: String,
    pub scenario: String,
    pub mode: TimeMode,
    pub domain: String,
    pub run_id: u64,
    pub run_dir: String,
    pub episodes: usize,
    pub episodes_requested: u32,
    pub successes: usize,
    pub success_rate: f64,
    pub rpl_mean: Option<f64>,
    pub rpl_sd: Option<f64>,
    pub frames: u64,
    pub e2e_ms_p50: f64,
    pub e2e_ms_p99: f64,
    pub e2e_ms: Percentiles,
    /// End-to-end latency histogram: `E2E_BIN_MS`-wide bins from 0, the last one open.
    pub e2e_histogram: Vec<u64>,
    pub deadline_misses: u64,
    pub rejected_actions: u64,
    pub restarts: u32,
    pub wall_s: f64,
    pub interrupted: bool,
    /// Set when the run could not go on (a stage gave up, a contract mismatch, ...).
    pub failure: Option<String>,
    pub hops: Vec<HopSummary>,
    pub stages: Vec<StageSummary>,
    pub episode_results: Vec<EpisodeResult>,
    pub cleanup: CleanupSummary,
    /// Mode-switch timing medians (details in switches.json in the run directory).
    pub mode_switches: crate::switches::SwitchSummary,
    /// Frames in which the target was not tracked, by cause (`crate::lost`).
    pub lost_causes: crate::lost::LostCauses,
    /// The same, over the frames from the onset of an anomaly after which the target was never
    /// tracked again to the end of its episode.
    pub lost_causes_unrecovered: crate::lost::LostCauses,
    /// Every frame's capture time and whether its action was applied, in the order the frames
    /// came (`cel chaos` counts the frames each fault cost). Not in the JSON summary.
    #[serde(skip)]
    pub frame_control: Vec<FrameControl>,
    /// The MCAP recording, if the run made one: its path and the recorder's counts.
    pub recording: Option<RecordingSummary>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordingSummary {
    pub path: String,
    /// The recorder's counts (messages, bytes, images, images_skipped, images_capped,
    /// dropped), or null if it wrote none.
    pub stats: Option<serde_json::Value>,
    /// The recorder's CPU time over the run, and as a share of one core.
    pub cpu_seconds: Option<f64>,
    pub cpu_percent: Option<f64>,
}

/// One frame of a run, for the frames-lost count of `cel chaos`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameControl {
    /// CLOCK_MONOTONIC ns of the frame's capture.
    pub capture_ns: u64,
    pub episode: u32,
    pub frame: u64,
    /// The frame whose action this frame's truth reports applied, if one was.
    pub applied_for: Option<u64>,
}

/// Frames kept for `RunSummary::frame_control`: 18 hours at 30 fps, 40 bytes each.
const FRAME_CONTROL_CAP: usize = 2_000_000;

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct CleanupSummary {
    pub killed_after_grace: usize,
    pub dead_nodes_removed: usize,
    pub files_removed: usize,
    pub files_left: usize,
}

enum Phase {
    WaitingForStages { since: Instant },
    Episode { index: u32, started: Instant },
    Done,
}

/// Set once any run of this process has seen SIGINT or SIGTERM: iceoryx2 reports a signal to
/// one wait set only, and `cel eval --jobs N` runs N at once, so every run checks this too and
/// all of them stop (within the 20 ms tick), not only the one that saw it.
static STOP_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

fn setup<E: std::fmt::Display>(what: &str) -> impl Fn(E) -> RunError + '_ {
    move |e| RunError::Setup(format!("{what}: {e}"))
}

fn port(service: &'static str) -> impl Fn(cel_stage::StageError) -> RunError {
    move |source| RunError::Port { service, source }
}

/// The supervisor's subscriber on `T`'s service (named by the contract in an error).
fn observe<T: Message>(node: &Node<ipc::Service>, domain: &Domain) -> Result<Input<T>, RunError> {
    Input::open_standalone(node, domain).map_err(port(T::SERVICE))
}

/// A fresh run id: time and pid, so two runs never share one.
fn new_run_id() -> u64 {
    monotonic_ns() ^ ((std::process::id() as u64) << 40)
}

/// Runs the pipeline. Returns the summary even when the run failed or was interrupted; the
/// error is for what stopped it from starting at all.
pub fn run(opts: &RunOptions) -> Result<RunSummary, RunError> {
    // What runs whose supervisor is gone (SIGKILLed, crashed) left behind, whatever their
    // domain: removed, and said (docs/architecture.md).
    for d in cleanup::remove_dead_domains(Some(&opts.domain)) {
        eprintln!(
            "cel: removed what the dead run in domain '{}' left: {} dead nodes, {} files",
            d.domain, d.dead_nodes, d.files
        );
    }
    let config = opts
        .domain
        .iceoryx_config()
        .map_err(setup("iceoryx2 config"))?;
    let run_id = new_run_id();
    let run_started = Instant::now();

    // The supervisor's node and ports. Creating every service first fixes its QoS to the
    // contract's before any stage (or a replacement) opens it.
    let node = NodeBuilder::new()
        .name(
            &"cel-supervisor"
                .try_into()
                .map_err(|e| RunError::Setup(format!("{e:?}")))?,
        )
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| RunError::Setup(format!("cannot create the supervisor node: {e:?}")))?;
    let services = open_all_services(&node, &opts.domain)?;
    let control: Output<Control> =
        Output::open(&node, &opts.domain, StageId::Supervisor).map_err(port(Control::SERVICE))?;
    let truth: Input<Truth> = observe(&node, &opts.domain)?;
    let heartbeats: Input<Heartbeat> = observe(&node, &opts.domain)?;
    // Decisions, for the mode-switch timing (observer: every sample, not the latest).
    let decisions: Input<Decision> = observe(&node, &opts.domain)?;
    // The other stages' outputs, for the input deadline (Supervisor::on_output): read on
    // every wake-up, never waited on.
    let similarity: Input<SimilarityMap> = observe(&node, &opts.domain)?;
    let fused: Input<FusedState> = observe(&node, &opts.domain)?;
    let actions: Input<Action> = observe(&node, &opts.domain)?;
    // Frames: only their headers are read, and each sample is released at once.
    let frames: Input<Frame> = observe(&node, &opts.domain)?.headers_only();
    let mut switch_log = crate::switches::SwitchLog::default();

    let scenario = opts
        .scenario
        .canonicalize()
        .unwrap_or_else(|_| opts.scenario.clone());
    // Stages resolve relative paths in their configuration (weights, ...) against this.
    let pipeline_dir = opts
        .pipeline
        .path
        .canonicalize()
        .ok()
        .and_then(|p| p.parent().map(std::path::Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."));
    let run_section = shared_types::RunSection {
        run_id: Some(run_id.to_string()),
        scenario: Some(scenario.clone()),
        mode: Some(format!("{:?}", opts.mode).to_lowercase()),
        seed: Some(opts.seed as i64),
        pipeline: Some(opts.pipeline.name.clone()),
        pipeline_dir: Some(pipeline_dir),
        scenarios: (opts.scenarios.len() > 1).then(|| {
            opts.scenarios
                .iter()
                .map(|p| p.canonicalize().unwrap_or_else(|_| p.clone()))
                .collect()
        }),
        wait: None,
        transport: Some(opts.domain.transport().to_string()),
        connect_timeout_ms: None,
    };
    let subs = vec![
        ("scenario".to_string(), scenario.display().to_string()),
        ("run_dir".to_string(), opts.run_dir.display().to_string()),
        ("domain".to_string(), opts.domain.to_string()),
    ];
    let mut sup = Supervisor::new(
        &opts.pipeline.stages,
        opts.domain.as_str(),
        &opts.run_dir,
        &opts.log_level,
        &run_section,
        subs,
    )?;
    let mut recorder = match &opts.record {
        Some(spec) => Some(RecorderProcess::start(
            spec,
            &opts.domain,
            &opts.run_dir,
            &sup.stages,
        )?),
        None => None,
    };
    sup.startup_timeout = opts.startup_timeout;
    sup.realtime = opts.mode == TimeMode::Realtime;
    sup.spawn_all()?;

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| RunError::Setup(format!("wait set: {e:?}")))?;
    let g_truth = waitset
        .attach_notification(truth.listener())
        .map_err(|e| RunError::Setup(format!("wait set: {e:?}")))?;
    let g_heartbeat = waitset
        .attach_notification(heartbeats.listener())
        .map_err(|e| RunError::Setup(format!("wait set: {e:?}")))?;
    let g_decision = waitset
        .attach_notification(decisions.listener())
        .map_err(|e| RunError::Setup(format!("wait set: {e:?}")))?;
    let tick = waitset
        .attach_interval(SUPERVISOR_TICK)
        .map_err(|e| RunError::Setup(format!("wait set: {e:?}")))?;

    // Every frame's truth, for plots and the determinism test.
    let mut trajectory = std::fs::File::create(opts.run_dir.join("trajectory.csv"))
        .ok()
        .map(std::io::BufWriter::new);
    if let Some(w) = trajectory.as_mut() {
        let _ = writeln!(w, "episode,frame,step,uav_x,uav_y,uav_z,uav_yaw,target_x,target_y,visible,last_action,last_source,status,tracking,in_image,anomaly,occluder,block_x,block_y");
    }
    // Every frame's decision: what cognition made of it (mode, anomaly, rule, the lead peak).
    let mut decision_log = std::fs::File::create(opts.run_dir.join("decisions.csv"))
        .ok()
        .map(std::io::BufWriter::new);
    if let Some(w) = decision_log.as_mut() {
        let _ = writeln!(
            w,
            "episode,frame,mode,anomaly,rule,aem,rule_action,lead_col,lead_row,lead_value,peaks"
        );
    }
    let mut phase = Phase::WaitingForStages {
        since: Instant::now(),
    };
    let mut results: Vec<EpisodeResult> = Vec::new();
    let mut stats = LatencyStats::default();
    let mut failure: Option<String> = None;
    let mut interrupted = false;
    let mut last_cpu_sample = Instant::now();
    let mut max_rejected_this_episode = 0u32;
    let mut frame_control: Vec<FrameControl> = Vec::new();
    let seed_of = |episode: u32| opts.seed.wrapping_add(episode as u64);

    let start_episode = |index: u32| -> Result<(), String> {
        let header = Header {
            run_id,
            episode: index,
            capture_ns: monotonic_ns(),
            ..Header::default()
        };
        control
            .publish(header, None, |c| {
                c.command = command::START_EPISODE;
                c.time_mode = opts.mode.wire();
                c.seed = seed_of(index);
                c.max_steps = opts.max_steps;
                c.lockstep_timeout_ms = opts.lockstep_timeout_ms;
            })
            .map(|_| ())
            .map_err(|e| e.to_string())
    };

    while !matches!(phase, Phase::Done) {
        let (mut got_truth, mut got_heartbeat, mut got_tick, mut got_decision) =
            (false, false, false, false);
        let waited = waitset.wait_and_process_once(|id| {
            got_truth |= id.has_event_from(&g_truth);
            got_decision |= id.has_event_from(&g_decision);
            got_heartbeat |= id.has_event_from(&g_heartbeat);
            got_tick |= id.has_event_from(&tick);
            CallbackProgression::Continue
        });
        let signalled = matches!(
            waited,
            Ok(WaitSetRunResult::TerminationRequest) | Ok(WaitSetRunResult::Interrupt)
        );
        if signalled {
            STOP_REQUESTED.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        match waited {
            _ if signalled || STOP_REQUESTED.load(std::sync::atomic::Ordering::SeqCst) => {
                interrupted = true;
                if let Phase::Episode { index, started } = phase {
                    results.push(EpisodeResult::aborted(
                        index,
                        seed_of(index),
                        "interrupted",
                        started.elapsed().as_secs_f64(),
                    ));
                }
                break;
            }
            Ok(_) => {}
            Err(e) => {
                failure = Some(format!("wait set failed: {e:?}"));
                break;
            }
        }
        // Who answered what (the input deadline).
        frames.seen(run_id, &mut |episode, frame| sup.on_frame(episode, frame));
        for (role, input) in [
            (StageId::Perception, &similarity as &dyn OutputSeen),
            (StageId::Memory, &fused),
            (StageId::Policy, &actions),
        ] {
            input.seen(run_id, &mut |episode, frame| {
                sup.on_output(role, episode, frame)
            });
        }
        if got_decision {
            decisions.drain_events();
            let _ = decisions.take_all(|d| {
                if d.header.run_id == run_id {
                    sup.on_output(StageId::Cognition, d.header.episode, d.header.frame_id);
                    switch_log.record_decision(d.header.episode, d.header.frame_id, d.mode, d.aem);
                    let lead = lead_peak(&d);
                    switch_log.record_lead(d.header.episode, d.header.frame_id, lead);
                    if let Some(w) = decision_log.as_mut() {
                        let _ = write_decision_row(w, &d, lead);
                    }
                }
            });
        }
        // On every tick too: a lost wake-up must not starve the hang check of the heartbeats
        // already waiting in the queue (one eval run once declared all five stages hung at
        // once; docs/architecture.md).
        if got_heartbeat || got_tick {
            heartbeats.drain_events();
            let mut beats = Vec::new();
            let _ = heartbeats.take_all(|hb| beats.push(*hb));
            for hb in beats {
                if let Some(role) = sup.on_heartbeat(&hb) {
                    if opts.progress {
                        eprintln!("cel: {} ready (pid {})", role.name(), hb.pid);
                    }
                }
            }
        }
        if got_truth {
            truth.drain_events();
            let mut finals = Vec::new();
            let _ = truth.take_all(|t| {
                if t.header.run_id != run_id {
                    return;
                }
                sup.on_truth(
                    t.header.episode,
                    t.header.frame_id,
                    t.episode_status == episode_status::RUNNING,
                );
                stats.record(&t);
                if frame_control.len() < FRAME_CONTROL_CAP {
                    frame_control.push(FrameControl {
                        capture_ns: t.header.capture_ns,
                        episode: t.header.episode,
                        frame: t.header.frame_id,
                        applied_for: (t.last_action.outcome == action_outcome::APPLIED)
                            .then_some(t.last_action.frame_id),
                    });
                }
                switch_log.record_truth(
                    t.header.episode,
                    t.header.frame_id,
                    t.header.capture_ns,
                    crate::lost::TruthView {
                        tracking: t.tracking != 0,
                        anomaly: t.anomaly_truth as u8,
                        in_image: t.in_image != 0,
                        block: (t.block_x >= 0 && t.block_y >= 0).then_some((t.block_x, t.block_y)),
                        distractors_in_view: t.distractors_in_view,
                    },
                );
                if t.last_action.outcome == action_outcome::APPLIED {
                    switch_log.record_applied(
                        t.header.episode,
                        t.last_action.frame_id,
                        t.last_action.source,
                    );
                }
                if let Some(w) = trajectory.as_mut() {
                    let a = &t.last_action;
                    let _ = writeln!(
                        w,
                        "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{},{},{},{},{},{},{},{},{}",
                        t.header.episode,
                        t.header.frame_id,
                        t.step,
                        t.uav.x,
                        t.uav.y,
                        t.uav.z,
                        t.uav.yaw,
                        t.target_x,
                        t.target_y,
                        t.visible_fraction,
                        if a.outcome == action_outcome::NONE {
                            -1
                        } else {
                            a.action as i32
                        },
                        a.source,
                        t.episode_status,
                        t.tracking,
                        t.in_image,
                        t.anomaly_truth,
                        t.occluder_id,
                        t.block_x,
                        t.block_y
                    );
                }
                if let Phase::Episode { index, .. } = phase {
                    if t.header.episode == index {
                        max_rejected_this_episode =
                            max_rejected_this_episode.max(t.rejected_actions);
                        if t.episode_status != episode_status::RUNNING {
                            finals.push(*t);
                        }
                    }
                }
            });
            let captured = stats.applied + stats.missed + stats.rejected;
            if let (Some(limit), Phase::Episode { index, started }) =
                (opts.stop_after_frames, &phase)
            {
                if captured >= limit && finals.is_empty() {
                    results.push(EpisodeResult::aborted(
                        *index,
                        seed_of(*index),
                        "frame budget reached",
                        started.elapsed().as_secs_f64(),
                    ));
                    stop_episode(&control, run_id, *index);
                    phase = Phase::Done;
                    continue;
                }
            }
            if let (Some(t), Phase::Episode { index, started }) = (finals.first(), &phase) {
                let result = EpisodeResult::from_final_truth(
                    t,
                    seed_of(*index),
                    started.elapsed().as_secs_f64(),
                );
                if opts.progress {
                    let frames = stats.applied + stats.missed + stats.rejected;
                    eprintln!(
                        "cel: episode {}/{}: {}, {} steps{} ({:.1} s; {:.0} steps/s overall)",
                        index + 1,
                        opts.episodes,
                        result.status,
                        result.steps,
                        result
                            .rpl
                            .map(|r| format!(", RPL {r:.2}"))
                            .unwrap_or_default(),
                        result.wall_s,
                        frames as f64 / run_started.elapsed().as_secs_f64().max(1e-9)
                    );
                }
                results.push(result);
                if let Some(hook) = &opts.on_episode {
                    (hook.0)();
                }
                max_rejected_this_episode = 0;
                phase = if opts
                    .stop_after_frames
                    .is_some_and(|limit| captured >= limit)
                {
                    Phase::Done
                } else {
                    next_episode(*index + 1, opts.episodes)
                };
                if let Phase::Episode { index, .. } = phase {
                    sup.on_episode_started(index);
                    if let Err(e) = start_episode(index) {
                        failure = Some(format!("cannot send control: {e}"));
                        break;
                    }
                }
            }
        }
        if got_tick
            && opts
                .control
                .as_ref()
                .is_some_and(|c| c.stop.load(std::sync::atomic::Ordering::SeqCst))
        {
            if let Phase::Episode { index, started } = phase {
                results.push(EpisodeResult::aborted(
                    index,
                    seed_of(index),
                    "run stopped",
                    started.elapsed().as_secs_f64(),
                ));
                stop_episode(&control, run_id, index);
            }
            break;
        }
        if got_tick {
            if last_cpu_sample.elapsed() >= Duration::from_millis(500) {
                sup.sample_cpu();
                last_cpu_sample = Instant::now();
            }
            for event in sup.poll() {
                match &event {
                    StageEvent::GaveUp { role, reason } => {
                        failure = Some(format!("stage {} failed: {reason}", role.name()));
                    }
                    StageEvent::Exited {
                        role,
                        record_index,
                        restarting,
                    } => {
                        let stage = sup.stages.iter().find(|s| s.spec.role == *role);
                        if let Some(rec) = stage.and_then(|s| s.exits.get(*record_index)) {
                            eprintln!(
                                "cel: {} (pid {}) {}{}{}",
                                role.name(),
                                rec.pid,
                                rec.reason,
                                if rec.last_log_line.is_empty() {
                                    String::new()
                                } else {
                                    format!(": {}", rec.last_log_line)
                                },
                                if *restarting { "; restarting" } else { "" }
                            );
                        }
                        // The episode in flight dies with the simulator; the next one
                        // starts once a new simulator is ready.
                        if *role == StageId::Simulator {
                            if let Phase::Episode { index, started } = phase {
                                sup.on_episode_ended(index);
                                results.push(EpisodeResult::aborted(
                                    index,
                                    seed_of(index),
                                    "simulator ended",
                                    started.elapsed().as_secs_f64(),
                                ));
                                phase = Phase::WaitingForStages {
                                    since: Instant::now(),
                                };
                            }
                        }
                    }
                    StageEvent::Hung { role } => {
                        eprintln!("cel: {} hung; killing it", role.name());
                    }
                    StageEvent::Restarted { role, pid } => {
                        eprintln!("cel: {} restarted (pid {pid})", role.name());
                    }
                    StageEvent::Ready { .. } => {}
                }
            }
            if failure.is_some() {
                break;
            }
            match phase {
                Phase::WaitingForStages { since } => {
                    // The recorder's subscriptions open before the first episode (it would miss
                    // the start otherwise); it is given 10 s, then the run goes on without.
                    let recorder_ready = recorder
                        .as_mut()
                        .is_none_or(|r| r.ready() || since.elapsed() > Duration::from_secs(10));
                    if recorder_ready
                        && (sup.all_ready()
                            || (!results.is_empty() && sup.is_ready(StageId::Simulator)))
                    {
                        let index = results.len() as u32;
                        phase = next_episode(index, opts.episodes);
                        if let Phase::Episode { index, .. } = phase {
                            sup.on_episode_started(index);
                            if let Err(e) = start_episode(index) {
                                failure = Some(format!("cannot send control: {e}"));
                                break;
                            }
                        }
                    } else if since.elapsed() > opts.startup_timeout + Duration::from_secs(5) {
                        let missing: Vec<_> = sup
                            .stages
                            .iter()
                            .filter(|s| !s.ready)
                            .map(|s| s.spec.role.name())
                            .collect();
                        failure = Some(format!("stages not ready: {}", missing.join(", ")));
                        break;
                    }
                }
                Phase::Episode { index, started } if started.elapsed() > opts.episode_timeout => {
                    results.push(EpisodeResult::aborted(
                        index,
                        seed_of(index),
                        "episode timeout",
                        started.elapsed().as_secs_f64(),
                    ));
                    stop_episode(&control, run_id, index);
                    phase = next_episode(index + 1, opts.episodes);
                    if let Phase::Episode { index, .. } = phase {
                        sup.on_episode_started(index);
                        if let Err(e) = start_episode(index) {
                            failure = Some(format!("cannot send control: {e}"));
                            break;
                        }
                    }
                }
                _ => {}
            }
        }
    }

    for mut w in [trajectory.take(), decision_log.take()]
        .into_iter()
        .flatten()
    {
        let _ = w.flush();
    }
    // Stop everything, then leave the shared memory as we found it.
    let wall_s = run_started.elapsed().as_secs_f64();
    if let Some(c) = &opts.control {
        c.stopping.store(true, std::sync::atomic::Ordering::SeqCst);
    }
    let killed = sup.stop_all(opts.stop_grace);
    let recording = recorder.map(|r| r.stop(Duration::from_secs(10)));
    drop(g_truth);
    drop(g_heartbeat);
    drop(g_decision);
    drop(decisions);
    drop(similarity);
    drop(fused);
    drop(actions);
    drop(frames);
    drop(tick);
    drop(waitset);
    drop(control);
    drop(truth);
    drop(heartbeats);
    drop(services);
    drop(node);
    let report = cleanup::clean_domain(&opts.domain, &config);
    let files_left = cleanup::domain_files(&opts.domain, &config).len();

    let switches = switch_log.switches();
    if let Err(e) = std::fs::write(
        opts.run_dir.join("switches.json"),
        serde_json::to_string_pretty(&switches).unwrap_or_default(),
    ) {
        eprintln!("cel: cannot write switches.json: {e}");
    }
    let mut summary = summarize(
        opts,
        run_id,
        wall_s,
        &sup,
        &stats,
        results,
        interrupted,
        failure,
        CleanupSummary {
            killed_after_grace: killed.len(),
            dead_nodes_removed: report.dead_nodes,
            files_removed: report.files,
            files_left,
        },
    );
    summary.mode_switches = crate::switches::summarize(&switches);
    let (by_episode, unrecovered) = switch_log.lost_causes(&switches);
    for r in summary.episode_results.iter_mut() {
        r.lost_causes = by_episode.get(&r.episode).copied().unwrap_or_default();
        summary.lost_causes.merge(&r.lost_causes);
    }
    summary.lost_causes_unrecovered = unrecovered;
    summary.frame_control = frame_control;
    summary.recording = recording.map(|r| RecordingSummary {
        path: opts
            .record
            .as_ref()
            .map(|r| r.path.display().to_string())
            .unwrap_or_default(),
        stats: r.stats,
        cpu_seconds: r.cpu_seconds,
        cpu_percent: r.cpu_seconds.map(|c| 100.0 * c / r.wall_seconds.max(1e-9)),
    });
    Ok(summary)
}

fn next_episode(index: u32, total: u32) -> Phase {
    if index < total {
        Phase::Episode {
            index,
            started: Instant::now(),
        }
    } else {
        Phase::Done
    }
}

/// Keeps every service of the domain open (and so created with the contract's QoS) for the
/// whole run, so a restarted stage finds it as it was.
struct ServiceHandles(#[allow(dead_code)] Vec<Box<dyn std::any::Any>>);

fn open_all_services(
    node: &Node<ipc::Service>,
    domain: &Domain,
) -> Result<ServiceHandles, RunError> {
    fn both<T: Message>(
        node: &Node<ipc::Service>,
        domain: &Domain,
        out: &mut Vec<Box<dyn std::any::Any>>,
    ) -> Result<(), RunError> {
        let ps = open_publish_subscribe::<T>(node, domain)
            .map_err(|e| RunError::Setup(e.to_string()))?;
        let ev = open_event::<T>(node, domain).map_err(|e| RunError::Setup(e.to_string()))?;
        out.push(Box::new(ps));
        out.push(Box::new(ev));
        Ok(())
    }
    let mut v = Vec::new();
    both::<Frame>(node, domain, &mut v)?;
    both::<Templates>(node, domain, &mut v)?;
    both::<SimilarityMap>(node, domain, &mut v)?;
    both::<FusedState>(node, domain, &mut v)?;
    both::<Decision>(node, domain, &mut v)?;
    both::<Action>(node, domain, &mut v)?;
    both::<Truth>(node, domain, &mut v)?;
    both::<WorldMap>(node, domain, &mut v)?;
    both::<Heartbeat>(node, domain, &mut v)?;
    both::<Control>(node, domain, &mut v)?;
    Ok(ServiceHandles(v))
}

#[allow(clippy::too_many_arguments)]
fn summarize(
    opts: &RunOptions,
    run_id: u64,
    wall_s: f64,
    sup: &Supervisor,
    stats: &LatencyStats,
    results: Vec<EpisodeResult>,
    interrupted: bool,
    failure: Option<String>,
    cleanup: CleanupSummary,
) -> RunSummary {
    let successes = results.iter().filter(|r| r.success).count();
    let rpls: Vec<f64> = results.iter().filter_map(|r| r.rpl).collect();
    let (rpl_mean, rpl_sd) = mean_sd(&rpls);
    let e2e = percentiles(&stats.e2e_ns, 1e6);
    let order = |id: u32| {
        StageId::from_u32(id)
            .and_then(|s| StageId::PIPELINE.iter().position(|p| *p == s))
            .unwrap_or(99)
    };
    let mut hops: Vec<_> = stats.hops.iter().collect();
    hops.sort_by_key(|((from, to), _)| (order(*from), order(*to)));
    let stages = sup
        .stages
        .iter()
        .enumerate()
        .map(|(i, s)| StageSummary {
            stage: s.spec.role.name().to_string(),
            command: s.spec.command_text.clone(),
            starts: s.starts,
            restarts: s.restarts,
            cpu_seconds: sup.cpu_seconds(i),
            cpu_percent: if wall_s > 0.0 {
                100.0 * sup.cpu_seconds(i) / wall_s
            } else {
                0.0
            },
            latency_us: stats
                .stage_ns
                .get(&(s.spec.role as u32))
                .map(|v| percentiles(v, 1e3))
                .unwrap_or_default(),
            exits: s.exits.clone(),
            recovery_ms: s.recovery_ms(),
            gave_up: s.gave_up.clone(),
            log: s.log_path.display().to_string(),
            skipped: s.skipped_by_pid.values().sum(),
        })
        .collect();
    RunSummary {
        pipeline: opts.pipeline.name.clone(),
        pipeline_file: opts.pipeline.path.display().to_string(),
        scenario: opts.scenario.display().to_string(),
        mode: opts.mode,
        domain: opts.domain.to_string(),
        run_id,
        run_dir: opts.run_dir.display().to_string(),
        episodes: results.len(),
        episodes_requested: opts.episodes,
        successes,
        success_rate: if results.is_empty() {
            0.0
        } else {
            successes as f64 / results.len() as f64
        },
        rpl_mean,
        rpl_sd,
        frames: stats.applied + stats.missed + stats.rejected,
        e2e_ms_p50: e2e.p50,
        e2e_ms_p99: e2e.p99,
        e2e_ms: e2e,
        e2e_histogram: crate::metrics::histogram(&stats.e2e_ns, E2E_BIN_MS * 1e6, E2E_BINS),
        deadline_misses: stats.missed,
        rejected_actions: results.iter().map(|r| r.rejected_actions as u64).sum(),
        restarts: sup.stages.iter().map(|s| s.restarts).sum(),
        wall_s,
        interrupted,
        failure,
        hops: hops
            .into_iter()
            .map(|((from, to), v)| HopSummary {
                from: stage_name(*from),
                to: stage_name(*to),
                latency_us: percentiles(v, 1e3),
            })
            .collect(),
        stages,
        episode_results: results,
        cleanup,
        mode_switches: Default::default(),
        lost_causes: Default::default(),
        lost_causes_unrecovered: Default::default(),
        frame_control: Vec::new(),
        recording: None,
    }
}

/// Tells the simulator to end episode `episode` of run `run_id` (it reports it as aborted).
fn stop_episode(control: &Output<Control>, run_id: u64, episode: u32) {
    let header = Header {
        run_id,
        episode,
        ..Header::default()
    };
    let _ = control.publish(header, None, |c| c.command = command::STOP_EPISODE);
}

/// The memory's leading peak as a decision carries it: m_t's first peak (block units), or
/// `None` for an empty map or a decision without a state.
/// One row of decisions.csv (the lead peak in block units, empty for an empty map).
fn write_decision_row(
    w: &mut impl Write,
    d: &Decision,
    lead: Option<(f32, f32)>,
) -> std::io::Result<()> {
    use shared_types::state::layout::M_T;
    let s = &d.policy_state;
    let (col, row, value) = match lead {
        Some((c, r)) => (
            format!("{c:.2}"),
            format!("{r:.2}"),
            format!("{:.3}", s[M_T + 1]),
        ),
        None => (String::new(), String::new(), String::new()),
    };
    writeln!(
        w,
        "{},{},{},{},{},{},{},{col},{row},{value},{}",
        d.header.episode,
        d.header.frame_id,
        d.mode,
        d.anomaly,
        d.rule,
        d.aem,
        d.rule_action,
        if d.policy_state_len as usize > M_T {
            s[M_T]
        } else {
            0.0
        }
    )
}

fn lead_peak(d: &Decision) -> Option<(f32, f32)> {
    use shared_types::state::layout::M_T;
    let s = &d.policy_state;
    (d.policy_state_len as usize > M_T + 3 && s[M_T] >= 1.0).then(|| (s[M_T + 2], s[M_T + 3]))
}

/// The human-readable summary.
pub fn render_summary(s: &RunSummary) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "CEL run: {} on {} ({:?}, domain {})",
        s.pipeline, s.scenario, s.mode, s.domain
    );
    let _ = writeln!(
        out,
        "  episodes {} of {}   success rate {:.3}   RPL {}",
        s.episodes,
        s.episodes_requested,
        s.success_rate,
        match (s.rpl_mean, s.rpl_sd) {
            (Some(m), Some(sd)) => format!("{m:.2} ± {sd:.2}"),
            _ => "n/a (no successful episode)".into(),
        }
    );
    let _ = writeln!(
        out,
        "  frames {}   end-to-end latency p50 {:.3} ms  p99 {:.3} ms   deadline misses {}   rejected actions {}   restarts {}",
        s.frames, s.e2e_ms_p50, s.e2e_ms_p99, s.deadline_misses, s.rejected_actions, s.restarts
    );
    if !s.hops.is_empty() {
        let _ = writeln!(out, "  per hop (p50 / p99 us):");
        for h in &s.hops {
            let _ = writeln!(
                out,
                "    {:>10} -> {:<10} {:>9.1} / {:>9.1}",
                h.from, h.to, h.latency_us.p50, h.latency_us.p99
            );
        }
    }
    let _ = writeln!(
        out,
        "  per stage (processing p50 us, CPU % of a core, restarts):"
    );
    for st in &s.stages {
        let _ = writeln!(
            out,
            "    {:<11} {:>9.1} us  {:>6.2} %  {}{}",
            st.stage,
            st.latency_us.p50,
            st.cpu_percent,
            st.restarts,
            st.gave_up
                .as_ref()
                .map(|g| format!("  FAILED: {g}"))
                .unwrap_or_default()
        );
    }
    let m = &s.mode_switches;
    if m.anomalies > 0 {
        let f = |v: Option<f64>| v.map(|x| format!("{x:.0}")).unwrap_or_else(|| "-".into());
        let _ = writeln!(
            out,
            "  anomalies {} ({} began during anomaly handling; of the others: recognised {}, recovered {}): onset to recognition p50 {} frames ({} ms), to first rule action {} frames, to recovery {} frames ({} ms)",
            m.anomalies, m.already_in_anomaly_mode, m.recognised, m.recovered,
            f(m.recognition_frames_p50), f(m.recognition_ms_p50), f(m.first_rule_action_frames_p50),
            f(m.recovery_frames_p50), f(m.recovery_ms_p50)
        );
        let _ = writeln!(
            out,
            "  target tracked again (truth) after {} of {} anomalies",
            m.reacquired, m.anomalies
        );
    }
    if s.lost_causes.total() > 0 {
        let _ = writeln!(out, "  target not tracked: {}", s.lost_causes.shares());
        let _ = writeln!(
            out,
            "  after the anomalies never recovered: {}",
            s.lost_causes_unrecovered.shares()
        );
    }
    if let Some(f) = &s.failure {
        let _ = writeln!(out, "  run failed: {f}");
    }
    if s.interrupted {
        let _ = writeln!(out, "  interrupted");
    }
    if let Some(r) = &s.recording {
        let n = |k: &str| {
            r.stats
                .as_ref()
                .and_then(|v| v.get(k))
                .and_then(|v| v.as_u64())
                .map_or("?".to_string(), |v| v.to_string())
        };
        let _ = writeln!(
            out,
            "  recording: {} ({} messages, {} images, {} images past the cap, {} samples missed; recorder CPU {})",
            r.path,
            n("messages"),
            n("images"),
            n("images_capped"),
            n("dropped"),
            r.cpu_percent
                .map_or("?".to_string(), |p| format!("{p:.1} % of a core"))
        );
    }
    let _ = writeln!(out, "  run directory: {}", s.run_dir);
    out
}
