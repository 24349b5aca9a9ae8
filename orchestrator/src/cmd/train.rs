//! `cel train`: the policy trained through the whole pipeline in lockstep; the weights, the
//! training curve (CSV and SVG) and the summary.

use super::{
    bad_input, check_scenarios_and_episodes, choose_domain, code, default_run_dir, load_pipeline,
    parse_setting, run_to_summary, summary_exit_code, write_all,
};
use crate::run::{render_summary, RunOptions, RunSummary, TimeMode, Timeouts};
use crate::train::{self, CurvePoint, TrainingSetup};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Pipeline file of the agent to train.
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Training scenarios; episode i runs the (i mod n)-th.
    #[arg(long = "scenario", default_values = ["scenarios/training-1.toml", "scenarios/training-2.toml", "scenarios/training-3.toml", "scenarios/training-4.toml"])]
    scenarios: Vec<PathBuf>,
    #[arg(long, default_value_t = 200)]
    episodes: u32,
    /// Start from these weights (resume); default: a fresh network.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Store every transition in the replay buffer, rule-decided ones too (no COF): reproduces
    /// the divergence the paper reports for agents without it.
    #[arg(long)]
    store_all: bool,
    /// A training setting of the policy (`[stages.policy.config.train]`), as KEY=VALUE with a
    /// TOML value, e.g. `--train-set guide_start=0.9 --train-set epsilon_decay_steps=50000`.
    /// The keys are in docs/policy.md; an unknown key stops the policy with exit 2.
    #[arg(long = "train-set", value_name = "KEY=VALUE")]
    train_set: Vec<String>,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Step limit per episode; 0 uses the scenario's.
    #[arg(long, default_value_t = 0)]
    max_steps: u32,
    /// Run directory; default: runs/<time>-train-<pipeline>.
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    domain: Option<String>,
    #[arg(long)]
    quiet: bool,
}

/// `cel train`.
pub fn command(args: TrainArgs) -> ExitCode {
    match train_and_report(&args) {
        Ok(code) | Err(code) => code,
    }
}

/// The training run, its summary written, its curve written as SVG and the report printed
/// (exit 1 where a file cannot be written).
fn train_and_report(args: &TrainArgs) -> Result<ExitCode, ExitCode> {
    let (opts, training_dir) = options(args)?;
    let (summary, json) = run_to_summary(&opts)?;
    let summary_written = write_all(vec![(opts.run_dir.join("summary.json"), json)], None, "");
    let csv = std::fs::read_to_string(training_dir.join("training.csv")).unwrap_or_default();
    let curve = train::read_curve(&csv);
    let svg_written = write_curve_svg(&curve, &opts.pipeline.name, &training_dir);
    print_report(&summary, &curve, &training_dir);
    if !summary_written || !svg_written {
        return Ok(ExitCode::from(code::RUN_FAILED));
    }
    Ok(summary_exit_code(&summary))
}

/// The training run the arguments ask for, every input checked (exit 2 otherwise), and the
/// directory the policy writes into.
fn options(args: &TrainArgs) -> Result<(RunOptions, PathBuf), ExitCode> {
    let mut pipeline = load_pipeline(&args.pipeline)?;
    check_scenarios_and_episodes(&args.scenarios, args.episodes)?;
    if let Some(r) = &args.resume {
        if !r.is_file() {
            return Err(bad_input(format!(
                "{}: weights file not found",
                r.display()
            )));
        }
    }
    let mut settings = Vec::with_capacity(args.train_set.len());
    for kv in &args.train_set {
        let setting =
            parse_setting(kv, false).map_err(|e| bad_input(format!("--train-set {kv}: {e}")))?;
        settings.push(setting);
    }
    let domain = choose_domain(args.domain.as_deref(), "train")?;
    let run_dir = args
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&format!("train-{}", pipeline.name)));
    if let Err(e) = std::fs::create_dir_all(run_dir.join("training")) {
        return Err(bad_input(format!("{}: {e}", run_dir.display())));
    }
    let training_dir = run_dir
        .join("training")
        .canonicalize()
        .unwrap_or_else(|_| run_dir.join("training"));
    let setup = TrainingSetup {
        out_dir: training_dir.clone(),
        resume: args.resume.clone(),
        store_all: args.store_all,
        settings,
    };
    train::training_pipeline(&mut pipeline, &setup).map_err(bad_input)?;
    let opts = RunOptions {
        scenarios: args.scenarios.clone(),
        episodes: args.episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        timeouts: Timeouts::TRAIN,
        progress: !args.quiet,
        ..RunOptions::new(
            pipeline,
            args.scenarios[0].clone(),
            TimeMode::Lockstep,
            domain,
            run_dir,
        )
    };
    Ok((opts, training_dir))
}

/// training.svg, the curve of the agent `name`; whether it was written (a failure is said).
fn write_curve_svg(curve: &[CurvePoint], name: &str, training_dir: &Path) -> bool {
    match train::curve_svg(curve, &format!("Training {name}")) {
        Ok(svg) => {
            if let Err(e) = std::fs::write(training_dir.join("training.svg"), svg) {
                eprintln!("cel: cannot write training.svg: {e}");
                return false;
            }
            true
        }
        Err(e) => {
            eprintln!("cel: training.svg: {e}");
            false
        }
    }
}

fn print_report(summary: &RunSummary, curve: &[CurvePoint], training_dir: &Path) {
    let steps_per_s = if summary.wall_s > 0.0 {
        summary.frames as f64 / summary.wall_s
    } else {
        0.0
    };
    print!("{}", render_summary(summary));
    println!(
        "  training: {} episodes, {} environment steps in {:.0} s ({:.0} steps/s); final average episode reward {}",
        curve.len(),
        summary.frames,
        summary.wall_s,
        steps_per_s,
        curve.last().map(|p| format!("{:.3}", p.average)).unwrap_or_else(|| "n/a".into())
    );
    println!(
        "  weights: {}   curve: {} and training.svg",
        training_dir.join("policy.celq").display(),
        training_dir.join("training.csv").display()
    );
}
