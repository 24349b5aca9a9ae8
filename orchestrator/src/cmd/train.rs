//! `cel train`: the policy trained through the whole pipeline in lockstep; the weights, the
//! training curve (CSV and SVG) and the summary.

use super::{
    bad_input, check_scenarios_and_episodes, choose_domain, code, default_run_dir, load_pipeline,
    parse_setting, run_to_summary, summary_exit_code, write_all,
};
use crate::run::{render_summary, RunOptions, RunSummary, TimeMode, Timeouts};
use crate::train::{self, CurvePoint, TrainManifest, TrainingSetup};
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
    /// Episodes in all [default: 200; with --continue, the run's own].
    #[arg(long)]
    episodes: Option<u32>,
    /// Start from these weights; default: a fresh network. Only the network is taken: Adam,
    /// the replay buffer and the schedules start afresh (to go on with all of them, use
    /// --continue).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Go on with the training run in this directory from its last checkpoint, exactly as if
    /// it had not stopped: the same pipeline, scenarios, seeds and settings, its networks,
    /// Adam's state, replay buffer and schedules. --episodes raises the total; --train-set
    /// adds settings (e.g. a lower learning rate). The run's own part goes into
    /// DIR/continued-from-<episode>/, the training record stays in DIR/training/.
    #[arg(long = "continue", value_name = "DIR", conflicts_with_all = ["pipeline", "scenarios", "resume", "store_all", "seed", "max_steps", "out"])]
    continue_from: Option<PathBuf>,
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
    if let Some(dir) = &args.continue_from {
        return continue_options(args, dir);
    }
    let episodes = args.episodes.unwrap_or(DEFAULT_EPISODES);
    let mut pipeline = load_pipeline(&args.pipeline)?;
    check_scenarios_and_episodes(&args.scenarios, episodes)?;
    if let Some(r) = &args.resume {
        if !r.is_file() {
            return Err(bad_input(format!(
                "{}: weights file not found",
                r.display()
            )));
        }
    }
    let settings = parse_train_set(&args.train_set)?;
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
    let manifest = TrainManifest {
        format: train::MANIFEST_FORMAT,
        pipeline: absolute(&args.pipeline),
        scenarios: args.scenarios.iter().map(|s| absolute(s)).collect(),
        episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        train_set: args.train_set.clone(),
        store_all: args.store_all,
        resume: args.resume.as_deref().map(absolute),
    };
    write_manifest(&run_dir, &manifest)?;
    let setup = TrainingSetup {
        out_dir: training_dir.clone(),
        resume: args.resume.clone(),
        store_all: args.store_all,
        settings,
        first_episode: 0,
    };
    train::training_pipeline(&mut pipeline, &setup).map_err(bad_input)?;
    let opts = RunOptions {
        episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        ..training_run(
            pipeline,
            args.scenarios.clone(),
            domain,
            run_dir,
            args.quiet,
        )
    };
    Ok((opts, training_dir))
}

const DEFAULT_EPISODES: u32 = 200;

/// A lockstep training run of `pipeline` over `scenarios` (episode i on the (i mod n)-th)
/// with `cel train`'s timeouts; the caller sets episodes, seed and step limit.
fn training_run(
    pipeline: crate::pipeline::Pipeline,
    scenarios: Vec<PathBuf>,
    domain: shared_types::Domain,
    run_dir: PathBuf,
    quiet: bool,
) -> RunOptions {
    let first = scenarios[0].clone();
    RunOptions {
        scenarios,
        timeouts: Timeouts::TRAIN,
        progress: !quiet,
        ..RunOptions::new(pipeline, first, TimeMode::Lockstep, domain, run_dir)
    }
}

fn absolute(p: &Path) -> PathBuf {
    p.canonicalize().unwrap_or_else(|_| p.to_path_buf())
}

fn parse_train_set(kvs: &[String]) -> Result<Vec<(String, toml::Value)>, ExitCode> {
    kvs.iter()
        .map(|kv| parse_setting(kv, false).map_err(|e| bad_input(format!("--train-set {kv}: {e}"))))
        .collect()
}

/// A file of the run directory that cannot be written: exit 1.
fn io(p: &Path, e: std::io::Error) -> ExitCode {
    eprintln!("cel: {}: {e}", p.display());
    ExitCode::from(code::RUN_FAILED)
}

fn write_manifest(run_dir: &Path, m: &TrainManifest) -> Result<(), ExitCode> {
    let path = run_dir.join(train::MANIFEST);
    let json = serde_json::to_string_pretty(m).unwrap_or_default();
    std::fs::write(&path, json).map_err(|e| bad_input(format!("{}: {e}", path.display())))
}

/// `--continue DIR`: the run's manifest and the episodes its checkpoint holds make the run
/// that goes on (exit 2 when either is missing or there is nothing left to do).
fn continue_options(args: &TrainArgs, dir: &Path) -> Result<(RunOptions, PathBuf), ExitCode> {
    let manifest_path = dir.join(train::MANIFEST);
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| {
        bad_input(format!(
            "{}: {e} (not the directory of a `cel train` run, or of one made before --continue)",
            manifest_path.display()
        ))
    })?;
    let mut manifest: TrainManifest = serde_json::from_str(&text)
        .map_err(|e| bad_input(format!("{}: {e}", manifest_path.display())))?;
    let training_dir = dir.join("training");
    let state_path = training_dir.join(train::CHECKPOINT_SUMMARY);
    let done = std::fs::read_to_string(&state_path)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("episodes")?.as_u64())
        .ok_or_else(|| {
            bad_input(format!(
                "{}: no readable checkpoint (the run stopped before its first one, or predates them); start it again, or use --resume {}",
                state_path.display(),
                training_dir.join("policy-latest.celq").display()
            ))
        })? as u32;
    let episodes = args.episodes.unwrap_or(manifest.episodes);
    if episodes <= done {
        return Err(bad_input(format!(
            "{}: {done} episodes done of {episodes}; ask for more with --episodes",
            dir.display()
        )));
    }
    let mut pipeline = load_pipeline(&manifest.pipeline)?;
    check_scenarios_and_episodes(&manifest.scenarios, episodes)?;
    manifest.train_set.extend(args.train_set.iter().cloned());
    let settings = parse_train_set(&manifest.train_set)?;
    let domain = choose_domain(args.domain.as_deref(), "train")?;
    // The record keeps the rows of the episodes the checkpoint holds; those after it are run
    // again.
    let csv_path = training_dir.join("training.csv");
    let csv = std::fs::read_to_string(&csv_path)
        .map_err(|e| bad_input(format!("{}: {e}", csv_path.display())))?;
    let (kept, rows) = train::csv_up_to(&csv, done);
    if rows != done {
        eprintln!(
            "cel: {}: {rows} rows for the {done} episodes of the checkpoint",
            csv_path.display()
        );
    }
    let tmp = csv_path.with_extension("csv.tmp");
    std::fs::write(&tmp, kept)
        .and_then(|()| std::fs::rename(&tmp, &csv_path))
        .map_err(|e| io(&csv_path, e))?;
    let run_dir = dir.join(format!("continued-from-{done}"));
    if run_dir.exists() {
        std::fs::remove_dir_all(&run_dir).map_err(|e| io(&run_dir, e))?;
    }
    std::fs::create_dir_all(&run_dir).map_err(|e| io(&run_dir, e))?;
    manifest.episodes = episodes;
    write_manifest(dir, &manifest)?;
    let training_dir = absolute(&training_dir);
    // The checkpoint replaces the network's parameters; a weights file of the run's own gives
    // it the run's shape (which a `--resume` file may have set, not the pipeline).
    let shape_from = ["policy.celq", "policy-latest.celq"]
        .iter()
        .map(|f| training_dir.join(f))
        .find(|p| p.is_file());
    let setup = TrainingSetup {
        out_dir: training_dir.clone(),
        resume: shape_from,
        store_all: manifest.store_all,
        settings,
        first_episode: done,
    };
    train::training_pipeline(&mut pipeline, &setup).map_err(bad_input)?;
    let scenarios = manifest.scenarios_from(done);
    eprintln!(
        "cel: going on with {} from episode {done} to {episodes}",
        dir.display()
    );
    let opts = RunOptions {
        episodes: episodes - done,
        seed: manifest.seed.wrapping_add(u64::from(done)),
        max_steps: manifest.max_steps,
        ..training_run(pipeline, scenarios, domain, run_dir, args.quiet)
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
