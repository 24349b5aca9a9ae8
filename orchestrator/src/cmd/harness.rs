//! `cel conformance` and `cel replay`: a candidate stage alone against the contract, or fed a
//! recording's inputs.

use super::{bad_input, choose_domain, code, default_run_dir, load_pipeline, parse_setting};
use super::{run_failed, write_all};
use crate::conformance::{self, ConformanceError, ConformanceOptions};
use crate::replay::{self, ReplayError, ReplayOptions};
use shared_types::StageId;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

#[derive(clap::Args)]
pub struct ConformanceArgs {
    /// The stage the candidate replaces: simulator, perception, memory, cognition or policy.
    stage: String,
    /// Inputs sent one by one (each waits for its answer); then 4 more back to back.
    #[arg(long, default_value_t = 60)]
    frames: u64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Pipeline whose `[stages.NAME]` gives the candidate its `[stage]` configuration (and
    /// its command when none is given).
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Scenario the inputs come from (frames, templates, world, poses, the target's block).
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Latency budget per input, ms: 95 % of the answers must come within it.
    #[arg(long, default_value_t = 33.3)]
    budget_ms: f64,
    /// Milliseconds the candidate may take to exit after SIGTERM.
    #[arg(long, default_value_t = 3000)]
    stop_grace_ms: u64,
    #[command(flatten)]
    candidate: CandidateArgs,
}

/// How `cel conformance` and `cel replay` start their candidate.
#[derive(clap::Args)]
pub struct CandidateArgs {
    /// Seconds the candidate may take to open its services and report ready.
    #[arg(long, default_value_t = 20)]
    startup_timeout_s: u64,
    /// Domain; default: a fresh one. It must have no live node.
    #[arg(long)]
    domain: Option<String>,
    /// Directory for the candidate's config and log and the report (conformance or replay,
    /// .txt and .json); default: runs/<time>-conformance-STAGE or runs/<time>-replay-STAGE.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Log level passed to the candidate.
    #[arg(long, default_value = "info")]
    log_level: String,
    /// The candidate: program and arguments, after `--` (default: the pipeline's command for
    /// conformance, the stage's own binary, cel-memory, cel-cognition or cel-policy, for
    /// replay).
    #[arg(last = true, value_name = "CMD")]
    command: Vec<String>,
}

#[derive(clap::Args)]
pub struct ReplayArgs {
    /// The recording (made with `cel run --record PATH`, or with --record-contract).
    recording: PathBuf,
    /// The stage whose inputs are fed: memory, cognition or policy.
    #[arg(long)]
    stage: String,
    /// Largest absolute difference of a float that still counts as equal (0: exactly).
    #[arg(long, default_value_t = 0.0)]
    tolerance: f64,
    /// Only this episode of the recording (default: all).
    #[arg(long)]
    episode: Option<u32>,
    /// Stop after this many answers.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Change the candidate's recorded `[stage]` configuration, KEY=VALUE (a TOML value;
    /// dotted keys reach nested tables, e.g. `rule_one.route=over`); repeatable. Shows
    /// what a parameter changes, answer by answer.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Seconds the candidate may take for one answer.
    #[arg(long, default_value_t = 5.0)]
    answer_timeout_s: f64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    #[command(flatten)]
    candidate: CandidateArgs,
}

/// `cel conformance`.
pub fn conformance(args: ConformanceArgs) -> ExitCode {
    let opts = match conformance_options(&args) {
        Ok(o) => o,
        Err(code) => return code,
    };
    let report = match conformance::run(&opts) {
        Ok(r) => r,
        Err(ConformanceError::BadInput(e)) => return bad_input(e),
        Err(e) => return run_failed(e),
    };
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    report_and_exit(
        &report.render_text(),
        &json,
        &opts.work_dir,
        "conformance",
        args.json.as_deref(),
        report.passed,
    )
}

fn conformance_options(args: &ConformanceArgs) -> Result<ConformanceOptions, ExitCode> {
    let pipeline = load_pipeline(&args.pipeline)?;
    if !(args.budget_ms.is_finite() && args.budget_ms > 0.0) {
        return Err(bad_input("--budget-ms must be above 0"));
    }
    if args.frames == 0 {
        return Err(bad_input("--frames must be at least 1"));
    }
    let domain = choose_domain(args.candidate.domain.as_deref(), "conf")?;
    let out = args
        .candidate
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&format!("conformance-{}", args.stage)));
    let mut opts = ConformanceOptions::new(
        &args.stage,
        &pipeline,
        &args.candidate.command,
        args.scenario.clone(),
        domain,
        out,
    )
    .map_err(bad_input)?;
    opts.frames = args.frames;
    opts.seed = args.seed;
    opts.budget = Duration::from_secs_f64(args.budget_ms / 1e3);
    opts.startup_timeout = Duration::from_secs(args.candidate.startup_timeout_s.max(1));
    opts.stop_grace = Duration::from_millis(args.stop_grace_ms);
    opts.log_level = args.candidate.log_level.clone();
    Ok(opts)
}

/// `cel replay`.
pub fn replay(args: ReplayArgs) -> ExitCode {
    let opts = match replay_options(&args) {
        Ok(o) => o,
        Err(code) => return code,
    };
    let report = match replay::run(&opts) {
        Ok(r) => r,
        Err(ReplayError::BadInput(e)) => return bad_input(e),
        Err(e) => return run_failed(e),
    };
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    report_and_exit(
        &report.render_text(),
        &json,
        &opts.work_dir,
        "replay",
        args.json.as_deref(),
        report.passed,
    )
}

fn replay_options(args: &ReplayArgs) -> Result<ReplayOptions, ExitCode> {
    let Some(stage) = StageId::from_name(args.stage.trim()).filter(|s| *s != StageId::Supervisor)
    else {
        return Err(bad_input(format!(
            "--stage {}: not a stage (memory, cognition or policy can be replayed)",
            args.stage
        )));
    };
    if !args.recording.is_file() {
        return Err(bad_input(format!(
            "{}: recording not found",
            args.recording.display()
        )));
    }
    if !(args.answer_timeout_s.is_finite() && args.answer_timeout_s > 0.0) {
        return Err(bad_input("--answer-timeout-s must be above 0"));
    }
    let mut settings = Vec::with_capacity(args.set.len());
    for kv in &args.set {
        let setting = parse_setting(kv, true).map_err(|e| bad_input(format!("--set {kv}: {e}")))?;
        settings.push(setting);
    }
    let domain = choose_domain(args.candidate.domain.as_deref(), "replay")?;
    let out = args
        .candidate
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&format!("replay-{}", stage.name())));
    Ok(ReplayOptions {
        recording: args.recording.clone(),
        stage,
        command: args.candidate.command.clone(),
        tolerance: args.tolerance,
        episode: args.episode,
        max_frames: args.max_frames,
        settings,
        domain,
        work_dir: out,
        startup_timeout: Duration::from_secs(args.candidate.startup_timeout_s.max(1)),
        answer_timeout: Duration::from_secs_f64(args.answer_timeout_s),
        stop_grace: Duration::from_secs(3),
        log_level: args.candidate.log_level.clone(),
    })
}

/// Prints a harness's report, writes it as DIR/NAME.txt and .json (and the JSON to `json_path`
/// too): exit 0 if it passed, 1 if not or if a file could not be written.
fn report_and_exit(
    text: &str,
    json: &str,
    dir: &Path,
    name: &str,
    json_path: Option<&Path>,
    passed: bool,
) -> ExitCode {
    print!("{text}");
    let written = write_all(
        vec![
            (dir.join(format!("{name}.json")), json.to_string()),
            (dir.join(format!("{name}.txt")), text.to_string()),
        ],
        json_path,
        json,
    );
    if written && passed {
        ExitCode::from(code::OK)
    } else {
        ExitCode::from(code::RUN_FAILED)
    }
}
