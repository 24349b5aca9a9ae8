//! `cel run`: episodes of a pipeline on a scenario; the summary printed and written.

use super::{
    bad_input, choose_domain, code, default_run_dir, load_pipeline, run_to_summary,
    summary_exit_code, write_all,
};
use crate::pipeline::Pipeline;
use crate::run::{render_summary, RecordSpec, RunOptions, TimeMode, Timeouts};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

#[derive(clap::Args)]
pub struct RunArgs {
    /// Pipeline file (which program runs each stage).
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Scenario file.
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    /// Number of episodes.
    #[arg(long, default_value_t = 10)]
    episodes: u32,
    /// realtime: 30 fps camera, late actions are deadline misses; lockstep: as fast as the
    /// pipeline goes, deterministic.
    #[arg(long, value_enum, default_value = "lockstep")]
    mode: TimeMode,
    /// Write the summary as JSON here (it is also in the run directory).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Step limit per episode; 0 uses the scenario's.
    #[arg(long, default_value_t = 0)]
    max_steps: u32,
    /// Lockstep: how long the simulator waits for an action before counting a miss.
    #[arg(long, default_value_t = Timeouts::RUN.lockstep_ms)]
    lockstep_timeout_ms: u32,
    /// Domain (isolates this run's services); default: a fresh one per run.
    #[arg(long)]
    domain: Option<String>,
    /// Run directory (summary, logs, stage configs); default: runs/<time>-<pipeline>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Replace one stage's command: NAME=COMMAND [ARGS...]. Repeatable.
    #[arg(long = "stage", value_name = "NAME=COMMAND")]
    stage_overrides: Vec<String>,
    /// Log level passed to every stage.
    #[arg(long, default_value = "info")]
    log_level: String,
    /// Seconds a stage may take to report ready.
    #[arg(long, default_value_t = Timeouts::RUN.startup.as_secs())]
    startup_timeout_s: u64,
    /// Seconds one episode may take before it is aborted.
    #[arg(long, default_value_t = Timeouts::RUN.episode.as_secs())]
    episode_timeout_s: u64,
    /// Milliseconds between SIGTERM and SIGKILL when stopping.
    #[arg(long, default_value_t = Timeouts::RUN.stop_grace.as_millis() as u64)]
    stop_grace_ms: u64,
    /// No per-episode progress lines.
    #[arg(long)]
    quiet: bool,
    /// Record the run into this MCAP file (Foxglove opens it; docs/recording.md): every
    /// `--record-every`-th camera frame, the maps, decisions, actions, poses, latency and the
    /// stages' events, and every sample of the small services byte for byte with the stages'
    /// configurations, so that `cel replay` can feed a stage from it. Without it the run
    /// directory gets run.mcap with every 30th frame, at most 32 MB of images and no raw
    /// samples (`--record-contract` adds them).
    #[arg(long, value_name = "PATH.mcap", conflicts_with = "no_record")]
    record: Option<PathBuf>,
    /// Every n-th camera frame is recorded (default 3 with --record, 30 otherwise).
    #[arg(long, value_name = "N")]
    record_every: Option<u64>,
    /// Images stop past this many MB of recording; the small channels go on (default 2048
    /// with --record, 32 otherwise).
    #[arg(long, value_name = "MB")]
    record_cap_mb: Option<u64>,
    /// Record every sample of the small services byte for byte (for `cel replay`) also in the
    /// run directory's run.mcap (about 15 kB a frame; on by default with --record).
    #[arg(long, conflicts_with = "no_record")]
    record_contract: bool,
    /// No recording at all.
    #[arg(long)]
    no_record: bool,
    /// How every stage waits for its inputs, overriding the pipeline file's `wait`: `block` or
    /// `spin:US` (docs/benchmarks.md, "Wait strategies"; pays off in realtime only).
    #[arg(long, value_name = "block|spin:US")]
    wait: Option<cel_stage::WaitStrategy>,
    /// How the data services travel: `iceoryx2` (zero-copy) or `uds` (Unix domain sockets,
    /// every message serialised and copied; the same trajectory in lockstep;
    /// docs/benchmarks.md).
    #[arg(long, default_value = "iceoryx2", value_name = "iceoryx2|uds")]
    transport: shared_types::Transport,
}

/// `cel run`.
pub fn command(args: RunArgs) -> ExitCode {
    match run_and_report(&args) {
        Ok(code) | Err(code) => code,
    }
}

/// The run, its summary printed and written (exit 1 where a file cannot be written).
fn run_and_report(args: &RunArgs) -> Result<ExitCode, ExitCode> {
    let opts = options(args)?;
    let (summary, json) = run_to_summary(&opts)?;
    let text = render_summary(&summary);
    // The summary is printed whatever happens; a file that cannot be written is said and
    // fails the command (a full disk must not pass for a finished run).
    let written = write_all(
        vec![
            (opts.run_dir.join("summary.json"), json.clone()),
            (opts.run_dir.join("summary.txt"), text.clone()),
        ],
        args.json.as_deref(),
        &json,
    );
    print!("{text}");
    if !written {
        return Ok(ExitCode::from(code::RUN_FAILED));
    }
    Ok(summary_exit_code(&summary))
}

/// The run the arguments ask for, every input checked (exit 2 otherwise).
fn options(args: &RunArgs) -> Result<RunOptions, ExitCode> {
    let pipeline = pipeline(args)?;
    if !args.scenario.is_file() {
        return Err(bad_input(format!(
            "{}: scenario file not found",
            args.scenario.display()
        )));
    }
    if args.episodes == 0 {
        return Err(bad_input("--episodes must be at least 1"));
    }
    let domain = choose_domain(args.domain.as_deref(), "run")?.with_transport(args.transport);
    let run_dir = args
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&pipeline.name));
    let record = record_spec(args, &run_dir)?;
    Ok(RunOptions {
        record,
        episodes: args.episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        log_level: args.log_level.clone(),
        timeouts: Timeouts {
            lockstep_ms: args.lockstep_timeout_ms,
            startup: Duration::from_secs(args.startup_timeout_s),
            episode: Duration::from_secs(args.episode_timeout_s),
            stop_grace: Duration::from_millis(args.stop_grace_ms),
        },
        progress: !args.quiet,
        ..RunOptions::new(pipeline, args.scenario.clone(), args.mode, domain, run_dir)
    })
}

/// The pipeline file with the `--stage` and `--wait` overrides.
fn pipeline(args: &RunArgs) -> Result<Pipeline, ExitCode> {
    let mut pipeline = load_pipeline(&args.pipeline)?;
    for spec in &args.stage_overrides {
        pipeline.override_stage(spec).map_err(bad_input)?;
    }
    if let Some(w) = args.wait {
        pipeline.set_wait(w);
    }
    Ok(pipeline)
}

/// What the run records, and where (none with `--no-record`).
fn record_spec(args: &RunArgs, run_dir: &Path) -> Result<Option<RecordSpec>, ExitCode> {
    if args.record_every == Some(0) {
        return Err(bad_input("--record-every must be at least 1"));
    }
    if args.no_record {
        return Ok(None);
    }
    let mut spec = match args.record.clone() {
        Some(path) => RecordSpec::asked_for(path),
        None => RecordSpec::in_run_dir(run_dir),
    };
    spec.every = args.record_every.unwrap_or(spec.every);
    spec.cap_mb = args.record_cap_mb.unwrap_or(spec.cap_mb);
    spec.contract |= args.record_contract;
    if let Some(dir) = spec
        .path
        .parent()
        .filter(|d| !d.as_os_str().is_empty() && *d != run_dir)
    {
        if !dir.is_dir() {
            return Err(bad_input(format!(
                "--record: no directory {}",
                dir.display()
            )));
        }
    }
    Ok(Some(spec))
}
