//! `cel eval`: every agent on every scenario (lockstep), cells run side by side, and the SR /
//! RPL tables and plots; `--training-curves` plots training curves instead.

use super::{
    bad_input, check_scenarios_and_episodes, choose_domain, code, default_run_dir, load_pipeline,
    slug, write_all,
};
use crate::eval::{self, CellKey, EvalCell, PlanPoint};
use crate::pipeline::Pipeline;
use crate::run::{render_summary, run, EpisodeHook, RunOptions, RunSummary, TimeMode, Timeouts};
use shared_types::Domain;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Pipeline files of the agents (rows of the table); default: cel-rules, el-ea-si and
    /// el-ea in orchestrator/pipelines (with --paper: the paper's seven built so far, NBV included, all but tracker-rules).
    #[arg(long = "pipeline")]
    pipelines: Vec<PathBuf>,
    /// Scenario files (columns of the table); default: scenarios/test-1.toml .. test-5.toml.
    #[arg(long = "scenario", conflicts_with = "paper")]
    scenarios: Vec<PathBuf>,
    /// Episodes per run of each agent and scenario; every agent sees the same seeds.
    #[arg(long, default_value_t = 10)]
    episodes: u32,
    /// Runs per agent and scenario, each with its own seeds (run r: seed + r * episodes, ...);
    /// SR and RPL are then reported as mean ± SD over the runs, as the paper's error bars. Each
    /// run costs --episodes episodes: --runs 10 --episodes 10 is 100 episodes per cell.
    /// Default 1 (what cel eval did before it had runs; the commands in docs/ reproduce with
    /// it); with --paper 10.
    #[arg(long)]
    runs: Option<u32>,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Step limits per episode, comma-separated (a column each, as the paper's Fig. 5a-b:
    /// `--max-steps 1000,2000,3000`); 0 uses the scenario's.
    #[arg(long, value_delimiter = ',', default_values_t = [0u32], conflicts_with = "paper")]
    max_steps: Vec<u32>,
    /// Sweep one scenario key, a column per value: KEY=V1,V2,... with the keys of `--set`
    /// (`--sweep occlusion_ratio=0.4,0.5,0.6,0.7`, `--sweep distractors=1,2,4,6,8,10`).
    #[arg(long, value_name = "KEY=V1,V2,...", conflicts_with = "paper")]
    sweep: Option<String>,
    /// The paper's experiments as one plan, for every agent: test-1 at --max-steps
    /// 1000,2000,3000 (Fig. 5a-b), test-2 at occlusion_ratio 0.4-0.7 (Fig. 5c-d), test-3 at
    /// 1, 2, 4, 6, 8, 10 distractors (Fig. 5e-f), test-4 at 2, 6, 10 distractors (Table 1),
    /// test-5 at occlusion_ratio 0.5, 0.6, 0.7 (Table 2): 19 columns (the distractors near
    /// the route follow the count: N on test-3, min(4, N) on test-4); with the nine agents,
    /// --runs 10 and --episodes 10, 17,100 episodes (hours; see --dry-run).
    #[arg(long)]
    paper: bool,
    /// Print the plan (every cell, its seeds, what --resume keeps) and the episodes it costs;
    /// run nothing.
    #[arg(long)]
    dry_run: bool,
    /// Directory for the runs and the tables (eval.md, eval.json); default: runs/<time>-eval
    /// (with --resume: the resumed directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Go on with the eval in DIR: cells whose result is in DIR/eval.json (same agent, pipeline
    /// file, scenario file, sweep value, max steps and seeds, every run finished) are not run
    /// again and their rows are kept; the tables are rewritten with the old and the new rows.
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Run nothing; plot training curves as the paper's Fig. 4: the average episode reward over
    /// the last 1000 episodes against episodes, a line per CSV (`cel train`'s training.csv, e.g.
    /// weights/*-training.csv), into --out as training-curves.svg and .png.
    #[arg(long, num_args = 1.., value_name = "CSV")]
    training_curves: Vec<PathBuf>,
    /// Runs side by side, each pipeline in its own domain (lockstep results do not depend on
    /// it); default: the number of cores.
    #[arg(long)]
    jobs: Option<usize>,
}

impl EvalArgs {
    /// Runs per cell (`--runs`, once the default is filled in).
    fn runs(&self) -> u32 {
        self.runs.unwrap_or(1).max(1)
    }

    /// Episodes each cell costs: its runs of `--episodes`.
    fn episodes_per_cell(&self) -> u64 {
        self.runs.unwrap_or(1) as u64 * self.episodes as u64
    }
}

/// One cell of `cel eval`: an agent on a scenario, at one sweep value and step limit.
struct EvalPlanCell {
    pipeline: Pipeline,
    scenario: PathBuf,
    sweep: Option<(String, String)>,
    max_steps: u32,
    domain: Domain,
}

/// The cells of an eval, and which of them `--resume` keeps.
struct Plan {
    cells: Vec<EvalPlanCell>,
    /// Each cell's key, for `--resume` to find it in the old rows.
    keys: Vec<CellKey>,
    /// The old rows of the cells already done.
    kept: Vec<Option<EvalCell>>,
    /// The cells to run.
    todo: Vec<usize>,
    /// The rows of the resumed eval.json.
    old_rows: Vec<EvalCell>,
}

/// What the cells that were run came to.
struct Ran {
    cells: Vec<Option<EvalCell>>,
    interrupted: bool,
    /// A run directory's summary.json or summary.txt could not be written.
    unwritten: bool,
}

/// `cel eval`.
pub fn command(args: EvalArgs) -> ExitCode {
    if !args.training_curves.is_empty() {
        return training_curves(&args.training_curves, args.out.as_deref());
    }
    match eval_all(args) {
        Ok(code) | Err(code) => code,
    }
}

/// Every input checked before the first run starts; then the cells, the tables and the plots.
fn eval_all(args: EvalArgs) -> Result<ExitCode, ExitCode> {
    let pipelines = load_pipelines(&args)?;
    if args.runs == Some(0) {
        return Err(bad_input("--runs must be at least 1"));
    }
    let runs = args
        .runs
        .unwrap_or(if args.paper { eval::PAPER_RUNS } else { 1 });
    let args = EvalArgs {
        runs: Some(runs),
        ..args
    };
    let points = plan_points(&args)?;
    check_points(&args, &points)?;
    let old_rows = old_rows(&args)?;
    let out = args
        .out
        .clone()
        .or_else(|| args.resume.clone())
        .unwrap_or_else(|| default_run_dir("eval"));
    if !args.dry_run {
        if let Err(e) = std::fs::create_dir_all(&out) {
            return Err(bad_input(format!("{}: {e}", out.display())));
        }
    }
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    let plan = plan(&args, &pipelines, &points, old_rows)?;
    if let Some(dir) = &args.resume {
        eprintln!(
            "cel: --resume {}: {} of {} cells already done; running {}",
            dir.display(),
            plan.cells.len() - plan.todo.len(),
            plan.cells.len(),
            plan.todo.len()
        );
    }
    if args.dry_run {
        print_plan(&args, &plan.cells, &plan.kept, jobs);
        return Ok(ExitCode::SUCCESS);
    }
    let ran = run_cells(&args, &out, &plan, jobs);
    Ok(report(&args, &out, plan, ran))
}

/// The agents: `--pipeline`, or the default ones (`--paper`'s with it).
fn load_pipelines(args: &EvalArgs) -> Result<Vec<Pipeline>, ExitCode> {
    let default_pipelines: &[&str] = if args.paper {
        &eval::PAPER_PIPELINES
    } else {
        &[
            "orchestrator/pipelines/cel-rules.toml",
            "orchestrator/pipelines/el-ea-si.toml",
            "orchestrator/pipelines/el-ea.toml",
        ]
    };
    let pipeline_files: Vec<PathBuf> = if args.pipelines.is_empty() {
        default_pipelines.iter().map(PathBuf::from).collect()
    } else {
        args.pipelines.clone()
    };
    let pipelines: Vec<Pipeline> = pipeline_files
        .iter()
        .map(|p| load_pipeline(p))
        .collect::<Result<_, _>>()?;
    // A row and its run directories are named after the pipeline's `name`: two pipelines of
    // one name would write into each other's directories and show as one row.
    for (j, b) in pipelines.iter().enumerate() {
        if let Some((i, a)) = pipelines[..j]
            .iter()
            .enumerate()
            .find(|(_, a)| slug(&a.name) == slug(&b.name))
        {
            return Err(bad_input(format!(
                "{} and {} are both named {:?} (run directories `{}-*`): give one of them another `name`",
                pipeline_files[i].display(),
                pipeline_files[j].display(),
                a.name,
                slug(&b.name)
            )));
        }
    }
    Ok(pipelines)
}

/// The plan's columns: --paper's, or every scenario at every sweep value and step limit.
fn plan_points(args: &EvalArgs) -> Result<Vec<PlanPoint>, ExitCode> {
    if args.paper {
        return Ok(eval::paper_plan(Path::new("scenarios")));
    }
    let sweep = args
        .sweep
        .as_deref()
        .map(eval::parse_sweep)
        .transpose()
        .map_err(bad_input)?;
    let scenarios: Vec<PathBuf> = if args.scenarios.is_empty() {
        (1..=5)
            .map(|n| PathBuf::from(format!("scenarios/test-{n}.toml")))
            .collect()
    } else {
        args.scenarios.clone()
    };
    Ok(eval::grid(&scenarios, sweep.as_ref(), &args.max_steps))
}

/// Every scenario file exists, and each sweep value loads with its scenario.
fn check_points(args: &EvalArgs, points: &[PlanPoint]) -> Result<(), ExitCode> {
    let mut scenario_files: Vec<PathBuf> = Vec::new();
    for p in points {
        if !scenario_files.contains(&p.scenario) {
            scenario_files.push(p.scenario.clone());
        }
    }
    check_scenarios_and_episodes(&scenario_files, args.episodes)?;
    for p in points {
        if let Some((key, v)) = &p.sweep {
            let mut set = vec![format!("{key}={v}")];
            set.extend(p.also.iter().cloned());
            if let Err(e) = cel_simulator::scenario::Scenario::load(&p.scenario, &set) {
                let flag = if args.paper { "--paper" } else { "--sweep" };
                return Err(bad_input(format!("{flag} {key}={v}: {e}")));
            }
        }
    }
    Ok(())
}

/// `--resume DIR`: the rows of DIR/eval.json (none without it).
fn old_rows(args: &EvalArgs) -> Result<Vec<EvalCell>, ExitCode> {
    let Some(dir) = &args.resume else {
        return Ok(Vec::new());
    };
    if args.out.as_ref().is_some_and(|o| o != dir) {
        return Err(bad_input(format!(
            "--resume {}: the tables are rewritten there; leave out --out or give the same directory",
            dir.display()
        )));
    }
    eval::read_rows(&dir.join("eval.json"))
        .map_err(|e| bad_input(format!("--resume {}: {e}", dir.display())))
}

/// Every (agent, scenario, sweep value, step limit), in table order (workers take them in
/// that order), each in its own domain; `--resume`'s done cells keep their rows.
fn plan(
    args: &EvalArgs,
    pipelines: &[Pipeline],
    points: &[PlanPoint],
    old_rows: Vec<EvalCell>,
) -> Result<Plan, ExitCode> {
    let mut cells = Vec::new();
    for pipeline in pipelines {
        for point in points {
            let k = cells.len() + 1;
            let domain = choose_domain(None, &format!("eval{k}x"))?;
            let mut pipeline = pipeline.clone();
            if let Some((key, value)) = &point.sweep {
                pipeline.add_scenario_override(&format!("{key}={value}"));
            }
            for kv in &point.also {
                pipeline.add_scenario_override(kv);
            }
            cells.push(EvalPlanCell {
                pipeline,
                scenario: point.scenario.clone(),
                sweep: point.sweep.clone(),
                max_steps: point.max_steps,
                domain,
            });
        }
    }
    let keys: Vec<CellKey> = cells.iter().map(|p| plan_key(args, p)).collect();
    let kept: Vec<Option<EvalCell>> = keys
        .iter()
        .map(|k| eval::resumed(&old_rows, k).cloned())
        .collect();
    let todo = (0..cells.len()).filter(|&i| kept[i].is_none()).collect();
    Ok(Plan {
        cells,
        keys,
        kept,
        todo,
        old_rows,
    })
}

/// What a planned cell will be, for `--resume` to find it in the old rows.
fn plan_key(args: &EvalArgs, p: &EvalPlanCell) -> CellKey {
    CellKey {
        agent: p.pipeline.name.clone(),
        pipeline_file: p.pipeline.path.display().to_string(),
        scenario_file: p.scenario.display().to_string(),
        sweep: p.sweep.clone(),
        max_steps: p.max_steps,
        seed: Some(args.seed),
        episodes: args.episodes as usize,
        runs: args.runs() as usize,
    }
}

/// `--dry-run`: every planned cell with its seeds, and what the plan costs.
fn print_plan(args: &EvalArgs, plan: &[EvalPlanCell], kept: &[Option<EvalCell>], jobs: usize) {
    let runs = args.runs.unwrap_or(1);
    let episodes_per_cell = args.episodes_per_cell();
    for (i, (p, k)) in plan.iter().zip(kept).enumerate() {
        let column = eval::column_label(
            &eval::scenario_name(&p.scenario.display().to_string()),
            p.sweep.as_ref().map(|(k, v)| (k.as_str(), v.as_str())),
            p.max_steps,
        );
        println!(
            "[{}/{}] {} on {column}: {runs} x {} episodes, seeds {}..{}{}",
            i + 1,
            plan.len(),
            p.pipeline.name,
            args.episodes,
            args.seed,
            args.seed + episodes_per_cell - 1,
            if k.is_some() { " (done: kept)" } else { "" }
        );
    }
    let to_run = kept.iter().filter(|k| k.is_none()).count();
    println!(
        "{} cells, {to_run} to run: {} episodes ({runs} runs of {} per cell), {jobs} side by side",
        plan.len(),
        to_run as u64 * episodes_per_cell,
        args.episodes
    );
}

/// The cells to run, `jobs` at a time in plan order; an interrupted cell stops the workers.
fn run_cells(args: &EvalArgs, out: &Path, plan: &Plan, jobs: usize) -> Ran {
    let total = plan.cells.len();
    let started = Instant::now();
    let bar = progress_bar(plan.todo.len() as u64 * args.episodes_per_cell());
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let summaries_unwritten = AtomicBool::new(false);
    let results: Mutex<Vec<Option<EvalCell>>> = Mutex::new(vec![None; total]);
    std::thread::scope(|scope| {
        for _ in 0..jobs.min(plan.todo.len()) {
            scope.spawn(|| loop {
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                let Some(&i) = plan.todo.get(next.fetch_add(1, Ordering::SeqCst)) else {
                    break;
                };
                let cell = eval_cell(args, out, &plan.cells[i], (i, total), started, &bar);
                if cell.interrupted {
                    stop.store(true, Ordering::SeqCst);
                }
                if cell.unwritten {
                    summaries_unwritten.store(true, Ordering::SeqCst);
                }
                if let Ok(mut r) = results.lock() {
                    r[i] = Some(cell.cell);
                }
            });
        }
    });
    bar.finish_and_clear();
    Ran {
        cells: results.into_inner().unwrap_or_default(),
        interrupted: stop.load(Ordering::SeqCst),
        unwritten: summaries_unwritten.load(Ordering::SeqCst),
    }
}

/// The tables (eval.md, eval.json) and plots of the new and the kept rows, and the exit code.
fn report(args: &EvalArgs, out: &Path, plan: Plan, ran: Ran) -> ExitCode {
    let finished = ran.cells.iter().flatten().count();
    let mut kept = plan.kept;
    let mut cells: Vec<_> = ran
        .cells
        .into_iter()
        .zip(kept.iter_mut())
        .filter_map(|(new, old)| new.or_else(|| old.take()))
        .collect();
    cells.extend(eval::rows_outside(&plan.old_rows, &plan.keys));
    let md = tables_markdown(args, &cells);
    let written = write_all(
        vec![
            (out.join("eval.md"), md.clone()),
            (
                out.join("eval.json"),
                serde_json::to_string_pretty(&cells).unwrap_or_default(),
            ),
        ],
        None,
        "",
    );
    print!("{md}");
    if !written {
        return ExitCode::from(code::RUN_FAILED);
    }
    println!("tables: {}  (and eval.json)", out.join("eval.md").display());
    let plots_written = write_plots(&eval::plots(&cells), out);
    if ran.interrupted {
        eprintln!(
            "cel: interrupted; the tables hold the {finished} cells that were run and {} kept",
            cells.len() - finished
        );
        return ExitCode::from(code::INTERRUPTED);
    }
    // A run directory's summary or a plot that could not be written fails the command too.
    if cells.iter().any(|c| c.failure.is_some()) || !plots_written || ran.unwritten {
        ExitCode::from(code::RUN_FAILED)
    } else {
        ExitCode::SUCCESS
    }
}

/// eval.md: a title with the runs and seeds, then the tables.
fn tables_markdown(args: &EvalArgs, cells: &[EvalCell]) -> String {
    let runs = args.runs.unwrap_or(1);
    let last_seed = args.seed + args.episodes_per_cell() - 1;
    if runs > 1 {
        format!(
            "# cel eval: {} runs of {} episodes per agent and scenario (run r from seed {} + {} r), seeds {}..{}, lockstep\n\n{}",
            runs,
            args.episodes,
            args.seed,
            args.episodes,
            args.seed,
            last_seed,
            eval::render_markdown(cells)
        )
    } else {
        format!(
            "# cel eval: {} episodes per agent and scenario, seeds {}..{}, lockstep\n\n{}",
            args.episodes,
            args.seed,
            last_seed,
            eval::render_markdown(cells)
        )
    }
}

/// Writes each chart as SVG and PNG into `dir`, and says where; a chart that cannot be drawn
/// is said and the others go on. Returns whether all were written.
fn write_plots(plots: &[(String, crate::plot::Chart)], dir: &Path) -> bool {
    let mut written = Vec::new();
    let mut ok = true;
    for (stem, chart) in plots {
        match crate::plot::write(chart, dir, stem) {
            Ok(files) => written.extend(files),
            Err(e) => {
                eprintln!("cel: plot {stem}: {e}");
                ok = false;
            }
        }
    }
    if !written.is_empty() {
        let names: Vec<String> = written
            .iter()
            .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect();
        println!("plots: {} in {}", names.join(", "), dir.display());
    }
    ok
}

/// `cel eval --training-curves CSV...`: the curves of several trainings in one chart (Fig. 4).
fn training_curves(files: &[PathBuf], out: Option<&Path>) -> ExitCode {
    let mut curves = Vec::new();
    for f in files {
        let text = match std::fs::read_to_string(f) {
            Ok(t) => t,
            Err(e) => return bad_input(format!("--training-curves {}: {e}", f.display())),
        };
        let curve = crate::train::read_curve(&text);
        if curve.is_empty() {
            return bad_input(format!(
                "--training-curves {}: no rows with episode, episode_reward and avg_reward_1000",
                f.display()
            ));
        }
        let stem = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let label = stem.strip_suffix("-training").unwrap_or(&stem).to_string();
        curves.push((label, curve));
    }
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| default_run_dir("training-curves"));
    if let Err(e) = std::fs::create_dir_all(&out) {
        return bad_input(format!("--out {}: {e}", out.display()));
    }
    let chart = crate::train::curves_chart(&curves);
    if !write_plots(&[("training-curves".to_string(), chart)], &out) {
        return ExitCode::from(code::RUN_FAILED);
    }
    ExitCode::SUCCESS
}

/// The bar over every episode of every cell, with ETA, on stderr; hidden (and `say` prints
/// plain lines) when stderr is not a terminal.
fn progress_bar(episodes: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(episodes);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{wide_bar}] {pos}/{len} episodes, ETA {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// A line on stderr above the bar (or alone when there is none).
fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// One cell's outcome.
struct CellOutcome {
    cell: EvalCell,
    interrupted: bool,
    /// A run directory's summary.json or summary.txt could not be written.
    unwritten: bool,
}

/// Where a cell is and what it is called.
struct CellNames<'a> {
    pipeline: &'a Pipeline,
    /// The scenario's name alone.
    scenario: String,
    /// The table's column: the scenario with its sweep value and step limit.
    column: String,
    dir: PathBuf,
}

/// One cell of `cel eval`: its `--runs` runs one after the other (run r from seed
/// `--seed + r * --episodes`), each with its run directory and summary files, and the cell
/// over them. A run that cannot start or fails is reported in the cell; the others go on.
fn eval_cell(
    args: &EvalArgs,
    out: &Path,
    planned: &EvalPlanCell,
    (index, total): (usize, usize),
    started: Instant,
    bar: &indicatif::ProgressBar,
) -> CellOutcome {
    let pipeline = &planned.pipeline;
    let sweep = planned
        .sweep
        .as_ref()
        .map(|(k, v)| (k.as_str(), v.as_str()));
    let scenario = eval::scenario_name(&planned.scenario.display().to_string());
    let column = eval::column_label(&scenario, sweep, planned.max_steps);
    let dir = out.join(format!("{}-{}", slug(&pipeline.name), slug(&column)));
    let names = CellNames {
        pipeline,
        scenario,
        column,
        dir,
    };
    let runs = args.runs();
    say(
        bar,
        format!(
            "[{}/{total}] {} on {}: {} ({:.0} s so far)",
            index + 1,
            pipeline.name,
            names.column,
            if runs > 1 {
                format!("{runs} runs of {} episodes", args.episodes)
            } else {
                format!("{} episodes", args.episodes)
            },
            started.elapsed().as_secs_f64()
        ),
    );
    let mut parts = Vec::new();
    let (mut interrupted, mut unwritten) = (false, false);
    for r in 0..runs {
        let (part, run_interrupted, run_unwritten) = eval_run(args, planned, &names, r, bar);
        parts.push(part);
        unwritten |= run_unwritten;
        if run_interrupted {
            interrupted = true;
            break;
        }
    }
    let cell = combine_cell(args, planned, &names, parts);
    say_cell(bar, &names, &cell, runs);
    CellOutcome {
        cell,
        interrupted,
        unwritten,
    }
}

/// How long an eval lets a stage hold an input, or go without a heartbeat, before it is
/// declared hung, ms: at least this, whatever the pipeline file says. A lockstep eval measures
/// the agent, not the machine: at a load average of 9-14 on two cores the simulator held an
/// episode's last action for over a second while it built the next world, the default 1 s
/// deadline killed it, and the cell lost episodes to the restarts (docs/eval.md).
const EVAL_HANG_MS: u64 = 15_000;

/// `pipeline` with its stages' hang limits raised to [`EVAL_HANG_MS`].
fn patient(pipeline: &Pipeline) -> Pipeline {
    let mut p = pipeline.clone();
    for s in &mut p.stages {
        s.input_deadline_ms = s.input_deadline_ms.max(EVAL_HANG_MS);
        s.heartbeat_timeout_ms = s.heartbeat_timeout_ms.max(EVAL_HANG_MS);
    }
    p
}

/// Run `r` of a cell, its summary files written: its part of the cell, whether it was
/// interrupted, whether a summary file could not be written.
fn eval_run(
    args: &EvalArgs,
    planned: &EvalPlanCell,
    names: &CellNames,
    r: u32,
    bar: &indicatif::ProgressBar,
) -> (EvalCell, bool, bool) {
    let pipeline = names.pipeline;
    let run_dir = if args.runs() > 1 {
        names.dir.join(format!("run-{:02}", r + 1))
    } else {
        names.dir.clone()
    };
    let seed = args.seed + r as u64 * args.episodes as u64;
    let finished = Arc::new(AtomicU64::new(0));
    let on_episode = {
        let (bar, finished) = (bar.clone(), finished.clone());
        EpisodeHook(Arc::new(move || {
            finished.fetch_add(1, Ordering::Relaxed);
            bar.inc(1);
        }))
    };
    let opts = RunOptions {
        episodes: args.episodes,
        seed,
        max_steps: planned.max_steps,
        on_episode: Some(on_episode),
        timeouts: Timeouts::EVAL,
        ..RunOptions::new(
            patient(pipeline),
            planned.scenario.clone(),
            TimeMode::Lockstep,
            planned.domain.clone(),
            run_dir.clone(),
        )
    };
    let result = run(&opts);
    // Episodes that ended without a final truth (aborted, or the run did not start).
    let ended = finished.load(Ordering::Relaxed);
    bar.inc((args.episodes as u64).saturating_sub(ended));
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            say(
                bar,
                format!("cel: {} on {}: {e}", pipeline.name, names.column),
            );
            let mut failed = EvalCell::failed(
                &pipeline.name,
                &pipeline.path.display().to_string(),
                &names.scenario,
                &run_dir.display().to_string(),
                e.to_string(),
            );
            if let Some(p) = failed.per_run.first_mut() {
                p.seed = seed;
            }
            return (failed, false, false);
        }
    };
    let unwritten = !write_run_summary(&summary, &run_dir);
    (
        EvalCell::from_summary(&summary),
        summary.interrupted,
        unwritten,
    )
}

/// A run's summary.json and summary.txt; whether both were written (a failure is said).
fn write_run_summary(summary: &RunSummary, run_dir: &Path) -> bool {
    let mut ok = true;
    for (file, text) in [
        (
            "summary.json",
            serde_json::to_string_pretty(summary).unwrap_or_default(),
        ),
        ("summary.txt", render_summary(summary)),
    ] {
        if let Err(e) = std::fs::write(run_dir.join(file), text) {
            eprintln!("cel: {}: {e}", run_dir.join(file).display());
            ok = false;
        }
    }
    ok
}

/// The cell over its runs, under the plan's names (so that --resume finds it again).
fn combine_cell(
    args: &EvalArgs,
    planned: &EvalPlanCell,
    names: &CellNames,
    parts: Vec<EvalCell>,
) -> EvalCell {
    let pipeline = names.pipeline;
    let dir = names.dir.display().to_string();
    let cell = EvalCell::combine(
        parts,
        args.runs() as usize,
        args.episodes as usize,
        args.seed,
        &dir,
    )
    .unwrap_or_else(|| {
        EvalCell::failed(
            &pipeline.name,
            &pipeline.path.display().to_string(),
            &names.scenario,
            &dir,
            "no run was made".into(),
        )
    });
    let sweep = planned
        .sweep
        .as_ref()
        .map(|(k, v)| (k.as_str(), v.as_str()));
    let mut cell = cell.with_variant(sweep, planned.max_steps);
    cell.agent = pipeline.name.clone();
    cell.pipeline_file = pipeline.path.display().to_string();
    cell.scenario_file = planned.scenario.display().to_string();
    cell
}

/// The cell's line: SR, over the runs, and the anomalies reacquired.
fn say_cell(bar: &indicatif::ProgressBar, names: &CellNames, cell: &EvalCell, runs: u32) {
    say(
        bar,
        format!(
            "        {} on {}: SR {:.0} % ({}/{}){}, anomalies reacquired {}/{}",
            names.pipeline.name,
            names.column,
            100.0 * cell.success_rate,
            cell.successes,
            cell.episodes_run,
            if runs > 1 {
                format!(
                    " over {} runs, {:.0} ± {:.0} %",
                    cell.per_run.len(),
                    100.0 * cell.sr_mean,
                    100.0 * cell.sr_sd.unwrap_or(0.0)
                )
            } else {
                String::new()
            },
            cell.reacquired,
            cell.anomalies
        ) + &cell.failure.as_ref().map_or(String::new(), |f| {
            format!("; RUN FAILED, the cell is incomplete: {f}")
        }),
    );
}
