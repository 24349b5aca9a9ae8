//! `cel run`: start the pipeline, run the episodes through `control`, account them from
//! `truth`, stop everything and report.

use crate::cleanup;
use crate::pipeline::Pipeline;
use shared_types::*;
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
    pub domain: Domain,
    pub run_dir: PathBuf,
    pub log_level: String,
    pub timeouts: Timeouts,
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

/// How long a run waits, in one of the named presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Timeouts {
    /// Lockstep: how long the simulator waits for an action before counting a miss, ms.
    pub lockstep_ms: u32,
    /// How long a stage may take to report ready.
    pub startup: Duration,
    /// How long one episode may take before it is aborted.
    pub episode: Duration,
    /// Between SIGTERM and SIGKILL when the stages are stopped.
    pub stop_grace: Duration,
}

impl Timeouts {
    /// Every command's but `cel train`'s (and `cel run`'s defaults): a 1 s lockstep timeout,
    /// 20 s to start, 600 s per episode, 3 s between SIGTERM and SIGKILL.
    pub const RUN: Timeouts = Timeouts {
        lockstep_ms: 1000,
        startup: Duration::from_secs(20),
        episode: Duration::from_secs(600),
        stop_grace: Duration::from_millis(3000),
    };
    /// `cel eval`'s: what [`Timeouts::RUN`] gives, with a 15 s lockstep timeout. An eval is a
    /// measurement that must not depend on the machine's load: on a loaded machine a starved
    /// simulator took over a second for an action (and for an episode's world), and a 1 s
    /// timeout then moved the episode on without the action (docs/eval.md).
    pub const EVAL: Timeouts = Timeouts {
        lockstep_ms: 15_000,
        ..Timeouts::RUN
    };
    /// `cel train`'s, for a policy that trains: a 15 s lockstep timeout, 30 s to start, 1200 s
    /// per episode, 5 s between SIGTERM and SIGKILL. The lockstep timeout is the training
    /// policy's hang limit (`train::TRAIN_POLICY_DEADLINE_MS`): the policy writes its
    /// checkpoint (2.4-3 s at a full 50 000-transition replay buffer) between two frames, and a
    /// shorter timeout moved the next episode's first frame on without its action.
    pub const TRAIN: Timeouts = Timeouts {
        lockstep_ms: crate::train::TRAIN_POLICY_DEADLINE_MS as u32,
        startup: Duration::from_secs(30),
        episode: Duration::from_secs(1200),
        stop_grace: Duration::from_millis(5000),
    };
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

impl RecordSpec {
    /// `cel run --record PATH`: every 3rd camera frame, images up to 2048 MB, the raw samples.
    pub fn asked_for(path: PathBuf) -> RecordSpec {
        RecordSpec {
            path,
            every: 3,
            cap_mb: 2048,
            contract: true,
        }
    }

    /// `cel run` without `--record`: run.mcap in the run directory, every 30th camera frame,
    /// images up to 32 MB, no raw samples.
    pub fn in_run_dir(run_dir: &std::path::Path) -> RecordSpec {
        RecordSpec {
            path: run_dir.join("run.mcap"),
            every: 30,
            cap_mb: 32,
            contract: false,
        }
    }

    /// `cel bench --record PATH`: every 3rd camera frame, images up to 4096 MB, the raw samples.
    pub fn bench(path: PathBuf) -> RecordSpec {
        RecordSpec {
            path,
            every: 3,
            cap_mb: 4096,
            contract: true,
        }
    }
}

mod logs;
mod ports;
mod recorder;
mod run_loop;
mod summary;

pub use summary::{
    render_summary, CleanupSummary, FrameControl, HopSummary, RecordingSummary, RunSummary,
    StageSummary, E2E_BINS, E2E_BIN_MS,
};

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
    /// scenario's step limit, the [`Timeouts::RUN`] timeouts, no progress lines.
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
            domain,
            run_dir,
            log_level: "info".into(),
            timeouts: Timeouts::RUN,
            progress: false,
            stop_after_frames: None,
            record: None,
            control: None,
            on_episode: None,
        }
    }

    /// The seed of episode `episode`.
    fn seed_of(&self, episode: u32) -> u64 {
        self.seed.wrapping_add(episode as u64)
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
    /// A file or process the run needs (the recorder's log, the recorder itself).
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// A service of the contract could not be opened or created: a type or QoS mismatch
    /// stays one.
    #[error(transparent)]
    Service(#[from] shared_types::ServiceError),
    /// The supervisor's node or wait set could not be made.
    #[error("{what}: {source}")]
    Iceoryx2 {
        what: &'static str,
        #[source]
        source: cel_stage::Iceoryx2Error,
    },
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
    let config = opts.domain.iceoryx_config()?;
    let run_id = new_run_id();
    let run_started = Instant::now();
    let ports = ports::Ports::open(&config, &opts.domain)?;
    let mut run = run_loop::RunLoop::start(opts, &ports, run_id, run_started)?;
    let waitset = ports::new_waitset()?;
    let wakeups = ports::Wakeups::attach(&waitset, &ports)?;
    run.drive(&wakeups);
    let stopped = run.stop();
    // Every port closed before the domain is cleaned.
    drop(wakeups);
    drop(waitset);
    drop(ports);
    Ok(stopped.finish(&config))
}
