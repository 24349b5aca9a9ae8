//! `cel chaos`: a realtime run whose stages are killed or hung while it flies, and the report
//! of every fault's detection and recovery.

use super::{
    bad_input, check_scenarios_and_episodes, choose_domain, code, default_run_dir, load_pipeline,
    run_failed, write_run_report,
};
use crate::chaos::{self, ChaosPlan, ChaosReport, FaultSignal};
use crate::pipeline::Pipeline;
use crate::run::{run, RunControl, RunOptions, RunSummary, TimeMode};
use shared_types::StageId;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::Duration;

#[derive(clap::Args)]
pub struct ChaosArgs {
    /// Pipeline file.
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Scenario file.
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    /// Episodes at most (realtime); the run ends when the faults are all sent and the last
    /// replacement had 5 s to come up, or after this many episodes, whichever comes first.
    #[arg(long, default_value_t = 100)]
    episodes: u32,
    /// Stages to hit, in turn (e.g. `perception,memory`).
    #[arg(long, value_delimiter = ',', conflicts_with = "random")]
    kill: Vec<String>,
    /// This many faults on stages drawn at random (the simulator included).
    #[arg(long, value_name = "N")]
    random: Option<usize>,
    /// With --kill: how many times each listed stage is hit, in turn.
    #[arg(long, default_value_t = 1)]
    rounds: u32,
    /// Time between faults, seconds (`3` or `3s`).
    #[arg(long, default_value = "3s")]
    every: String,
    /// Signals to send, drawn at random per fault: kill (SIGKILL), stop (SIGSTOP).
    #[arg(long, value_delimiter = ',', default_value = "kill")]
    signals: Vec<String>,
    /// Seed of the first episode and of the fault draws.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Restarts allowed per stage within `--restart-window-s` for this run (raised above the
    /// pipeline's so the faults themselves do not end it).
    #[arg(long, default_value_t = 1000)]
    max_restarts: u32,
    #[arg(long, default_value_t = 60.0)]
    restart_window_s: f64,
    /// Heartbeat timeout for this run, ms: a stopped stage is declared hung this long after
    /// its last heartbeat (stages beat every 100 ms).
    #[arg(long, default_value_t = 500)]
    hang_timeout_ms: u64,
    /// Input deadline for this run, ms: a stage that holds an input this long without
    /// publishing its output is declared hung (the supervisor observes every service), however
    /// its heartbeat goes.
    #[arg(long, default_value_t = 250)]
    input_deadline_ms: u64,
    #[command(flatten)]
    report: super::ReportArgs,
}

/// `cel chaos`.
pub fn command(args: ChaosArgs) -> ExitCode {
    match chaos_run(&args) {
        Ok(code) | Err(code) => code,
    }
}

fn chaos_run(args: &ChaosArgs) -> Result<ExitCode, ExitCode> {
    let mut pipeline = load_pipeline(&args.pipeline)?;
    check_scenarios_and_episodes(std::slice::from_ref(&args.scenario), args.episodes)?;
    let plan = plan(args)?;
    if !(args.restart_window_s.is_finite() && args.restart_window_s > 0.0) {
        return Err(bad_input("--restart-window-s must be above 0"));
    }
    loosen_restarts(&mut pipeline, args);
    let domain = choose_domain(args.report.domain.as_deref(), "chaos")?;
    let run_dir = args
        .report
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir("chaos"));
    let opts = RunOptions {
        episodes: args.episodes,
        seed: args.seed,
        progress: true,
        control: Some(std::sync::Arc::new(Default::default())),
        ..RunOptions::new(
            pipeline,
            args.scenario.clone(),
            TimeMode::Realtime,
            domain.clone(),
            run_dir.clone(),
        )
    };
    let faults = std::sync::Mutex::new(Vec::new());
    let started_ns = shared_types::monotonic_ns();
    let control = opts.control.clone().unwrap_or_default();
    let result = std::thread::scope(|scope| {
        scope.spawn(|| inject_then_stop(domain.as_str(), &plan, &control, &faults));
        run(&opts)
    });
    let summary = result.map_err(run_failed)?;
    let orphans = chaos::processes_in_domain(domain.as_str()).len();
    let faults = faults.into_inner().unwrap_or_default();
    let report = ChaosReport::new(&summary, &faults, started_ns, orphans);
    let written = write_report(&report, &summary, &run_dir, args);
    if !written || !report.all_recovered() {
        Ok(ExitCode::from(code::RUN_FAILED))
    } else {
        Ok(ExitCode::SUCCESS)
    }
}

/// The faults the arguments ask for (exit 2 for a stage, a signal or a period that is none).
fn plan(args: &ChaosArgs) -> Result<ChaosPlan, ExitCode> {
    let mut targets = Vec::new();
    for name in &args.kill {
        match StageId::PIPELINE.iter().find(|s| s.name() == name.trim()) {
            Some(s) => targets.push(*s),
            None => {
                return Err(bad_input(format!(
                    "--kill {name}: not a stage (simulator, perception, memory, cognition, policy)"
                )))
            }
        }
    }
    if targets.is_empty() && args.random.is_none() {
        return Err(bad_input(
            "say what to hit: --kill STAGE[,STAGE...] or --random N",
        ));
    }
    let mut signals = Vec::new();
    for s in &args.signals {
        match FaultSignal::parse(s) {
            Some(sig) => signals.push(sig),
            None => return Err(bad_input(format!("--signals {s}: expected kill or stop"))),
        }
    }
    let every_s: f64 = match args.every.trim().trim_end_matches('s').parse() {
        Ok(v) if v > 0.0 && f64::is_finite(v) => v,
        _ => {
            return Err(bad_input(format!(
                "--every {}: expected seconds, e.g. 3 or 0.5s",
                args.every
            )))
        }
    };
    Ok(ChaosPlan {
        count: args
            .random
            .unwrap_or(targets.len() * args.rounds.max(1) as usize),
        random: args.random.is_some(),
        targets,
        every: Duration::from_secs_f64(every_s),
        first_after: Duration::from_secs(3),
        settle: Duration::from_secs(1),
        signals,
        seed: args.seed,
    })
}

/// This run's restart budget, heartbeat timeout and input deadline, for every stage.
fn loosen_restarts(pipeline: &mut Pipeline, args: &ChaosArgs) {
    for st in pipeline.stages.iter_mut() {
        st.max_restarts = args.max_restarts;
        st.restart_window = Duration::from_secs_f64(args.restart_window_s);
        st.heartbeat_timeout_ms = args.hang_timeout_ms.max(150);
        st.input_deadline_ms = args.input_deadline_ms.max(50);
    }
}

/// The injector thread: the faults, then 5 s for the last replacement to come up, then the
/// run is told to end.
fn inject_then_stop(
    domain: &str,
    plan: &ChaosPlan,
    control: &RunControl,
    faults: &std::sync::Mutex<Vec<chaos::Fault>>,
) {
    chaos::inject(domain, plan, &control.stopping, faults);
    // The last replacement gets time to come up; then the run ends.
    let until = std::time::Instant::now() + Duration::from_secs(5);
    while std::time::Instant::now() < until && !control.stopping.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
    }
    control.stop.store(true, Ordering::SeqCst);
}

/// Prints the report and writes it (chaos.json, chaos.md, summary.json, and `--json`);
/// whether every file was written.
fn write_report(
    report: &ChaosReport,
    summary: &RunSummary,
    run_dir: &std::path::Path,
    args: &ChaosArgs,
) -> bool {
    let json = serde_json::to_string_pretty(report).unwrap_or_default();
    write_run_report(
        run_dir,
        "chaos",
        (json, report.render_markdown()),
        Vec::new(),
        summary,
        args.report.json.as_deref(),
    )
}
