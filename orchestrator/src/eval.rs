//! `cel eval`: every agent on every scenario, and the table the paper reports (Results, Tables
//! 1-2): success rate (SR), relative path length (RPL, mean and SD over successful episodes),
//! and, per anomaly, whether the target was tracked again (by truth).

use crate::run::RunSummary;
use std::fmt::Write as _;

/// One run of a cell: `--episodes` episodes from its own first seed (run r of a cell starts at
/// `--seed + r * --episodes`).
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct RunResult {
    /// The run's first seed.
    pub seed: u64,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub rpl_mean: Option<f64>,
    pub rpl_sd: Option<f64>,
    pub run_dir: String,
    pub failure: Option<String>,
    #[serde(default)]
    pub interrupted: bool,
    /// The RPL of each successful episode (for the pooled mean and SD; not in the JSON).
    #[serde(skip)]
    pub rpls: Vec<f64>,
}

impl RunResult {
    /// A run that finished every episode and did not fail.
    pub fn complete(&self) -> bool {
        self.failure.is_none() && !self.interrupted
    }
}

fn one_run() -> usize {
    1
}

/// One agent on one scenario (at one sweep value and step limit), over `runs` runs.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EvalCell {
    pub agent: String,
    pub pipeline_file: String,
    pub scenario: String,
    /// The scenario file as given (`scenarios/test-2.toml`).
    #[serde(default)]
    pub scenario_file: String,
    /// The table's column: the scenario, with the sweep's value and the step limit when they
    /// vary (`test-2 occlusion_ratio=0.4`, `test-1 max_steps=1000`).
    pub column: String,
    /// `--sweep KEY=...`: the key and this cell's value.
    pub sweep_key: Option<String>,
    pub sweep_value: Option<String>,
    /// The step limit of this cell (`--max-steps`; 0: the scenario's own).
    pub max_steps: u32,
    /// Runs asked for (`--runs`).
    #[serde(default = "one_run")]
    pub runs: usize,
    /// The first seed of the first run; run r's episodes use `seed + r * episodes ..`.
    #[serde(default)]
    pub seed: Option<u64>,
    /// Episodes per run (`--episodes`; with one run, the episodes it ran).
    pub episodes: usize,
    /// Episodes run, over all runs.
    #[serde(default)]
    pub episodes_run: usize,
    /// Successes over all runs.
    pub successes: usize,
    /// successes / episodes_run.
    pub success_rate: f64,
    /// SR's mean and sample SD over the runs that completed (SD 0 for one run).
    #[serde(default)]
    pub sr_mean: f64,
    #[serde(default)]
    pub sr_sd: Option<f64>,
    /// RPL, mean and SD: over the runs' RPL means when runs > 1 (the paper's error bars), over
    /// the successful episodes with one run (as before `--runs`).
    pub rpl_mean: Option<f64>,
    pub rpl_sd: Option<f64>,
    /// RPL over every successful episode of every run.
    #[serde(default)]
    pub rpl_episodes_mean: Option<f64>,
    #[serde(default)]
    pub rpl_episodes_sd: Option<f64>,
    pub anomalies: usize,
    pub reacquired: usize,
    /// Frames in which the target was not tracked, by cause, and the same after the anomalies
    /// that were never recovered (`crate::lost`).
    pub lost_causes: crate::lost::LostCauses,
    pub lost_causes_unrecovered: crate::lost::LostCauses,
    /// Episodes by how they ended ("success", "failed: target lost", ...), sorted by name.
    pub outcomes: Vec<(String, usize)>,
    pub e2e_ms_p50: f64,
    pub run_dir: String,
    /// Why a run did not finish, if one did not.
    pub failure: Option<String>,
    /// Ctrl-C ended a run of this cell.
    #[serde(default)]
    pub interrupted: bool,
    /// Each run on its own.
    #[serde(default)]
    pub per_run: Vec<RunResult>,
}

impl EvalCell {
    pub fn from_summary(s: &RunSummary) -> EvalCell {
        let mut outcomes: std::collections::BTreeMap<String, usize> = Default::default();
        for e in &s.episode_results {
            *outcomes.entry(e.status.clone()).or_default() += 1;
        }
        let rpls: Vec<f64> = s.episode_results.iter().filter_map(|e| e.rpl).collect();
        let run = RunResult {
            seed: s.episode_results.first().map_or(0, |e| e.seed),
            episodes: s.episodes,
            successes: s.successes,
            success_rate: s.success_rate,
            rpl_mean: s.rpl_mean,
            rpl_sd: s.rpl_sd,
            run_dir: s.run_dir.clone(),
            failure: s.failure.clone(),
            interrupted: s.interrupted,
            rpls,
        };
        EvalCell {
            agent: s.pipeline.clone(),
            pipeline_file: s.pipeline_file.clone(),
            scenario: scenario_name(&s.scenario),
            scenario_file: s.scenario.clone(),
            column: scenario_name(&s.scenario),
            sweep_key: None,
            sweep_value: None,
            max_steps: 0,
            runs: 1,
            seed: s.episode_results.first().map(|e| e.seed),
            episodes: s.episodes,
            episodes_run: s.episodes,
            successes: s.successes,
            success_rate: s.success_rate,
            sr_mean: s.success_rate,
            sr_sd: Some(0.0),
            rpl_mean: s.rpl_mean,
            rpl_sd: s.rpl_sd,
            rpl_episodes_mean: s.rpl_mean,
            rpl_episodes_sd: s.rpl_sd,
            anomalies: s.mode_switches.anomalies,
            reacquired: s.mode_switches.reacquired,
            lost_causes: s.lost_causes,
            lost_causes_unrecovered: s.lost_causes_unrecovered,
            outcomes: outcomes.into_iter().collect(),
            e2e_ms_p50: s.e2e_ms_p50,
            run_dir: s.run_dir.clone(),
            failure: s.failure.clone(),
            interrupted: s.interrupted,
            per_run: vec![run],
        }
    }

    /// The cell of `parts`, one single-run cell per run of the same agent and scenario, in run
    /// order: counts summed, SR and RPL as mean and SD over the runs that completed (over all
    /// of them when none did). With one run asked for, the run's own cell (so `--runs 1`
    /// reports what `cel eval` did before it had runs).
    pub fn combine(
        parts: Vec<EvalCell>,
        runs: usize,
        episodes: usize,
        seed: u64,
        run_dir: &str,
    ) -> Option<EvalCell> {
        let mut parts = parts.into_iter();
        let mut cell = parts.next()?;
        cell.runs = runs;
        cell.seed = Some(seed);
        let first_episodes = cell.episodes;
        let mut outcomes: std::collections::BTreeMap<String, usize> =
            cell.outcomes.drain(..).collect();
        let mut p50s = vec![cell.e2e_ms_p50];
        let mut failures: Vec<String> = cell
            .failure
            .take()
            .map(|f| format!("run 1: {f}"))
            .into_iter()
            .collect();
        for (r, p) in parts.enumerate() {
            cell.episodes_run += p.episodes_run;
            cell.successes += p.successes;
            cell.anomalies += p.anomalies;
            cell.reacquired += p.reacquired;
            cell.lost_causes.merge(&p.lost_causes);
            cell.lost_causes_unrecovered
                .merge(&p.lost_causes_unrecovered);
            for (k, n) in p.outcomes {
                *outcomes.entry(k).or_default() += n;
            }
            p50s.push(p.e2e_ms_p50);
            if let Some(f) = p.failure {
                failures.push(format!("run {}: {f}", r + 2));
            }
            cell.interrupted |= p.interrupted;
            cell.per_run.extend(p.per_run);
        }
        cell.outcomes = outcomes.into_iter().collect();
        if runs <= 1 && cell.per_run.len() <= 1 {
            // One run: its own cell, as before `--runs`.
            cell.episodes = first_episodes;
            cell.failure = cell.per_run.first().and_then(|r| r.failure.clone());
            return Some(cell);
        }
        cell.episodes = episodes;
        cell.run_dir = run_dir.to_string();
        cell.failure = (!failures.is_empty()).then(|| failures.join("; "));
        cell.success_rate = if cell.episodes_run > 0 {
            cell.successes as f64 / cell.episodes_run as f64
        } else {
            0.0
        };
        let complete: Vec<&RunResult> = cell.per_run.iter().filter(|r| r.complete()).collect();
        let counted: Vec<&RunResult> = if complete.is_empty() {
            cell.per_run.iter().collect()
        } else {
            complete
        };
        let srs: Vec<f64> = counted.iter().map(|r| r.success_rate).collect();
        let (sr_mean, sr_sd) = crate::metrics::mean_sd(&srs);
        cell.sr_mean = sr_mean.unwrap_or(0.0);
        cell.sr_sd = sr_sd;
        let rpl_means: Vec<f64> = counted.iter().filter_map(|r| r.rpl_mean).collect();
        (cell.rpl_mean, cell.rpl_sd) = crate::metrics::mean_sd(&rpl_means);
        let rpls: Vec<f64> = counted
            .iter()
            .flat_map(|r| r.rpls.iter().copied())
            .collect();
        (cell.rpl_episodes_mean, cell.rpl_episodes_sd) = crate::metrics::mean_sd(&rpls);
        p50s.sort_by(f64::total_cmp);
        cell.e2e_ms_p50 = p50s[p50s.len() / 2];
        Some(cell)
    }

    /// Runs that completed.
    pub fn complete_runs(&self) -> usize {
        self.per_run.iter().filter(|r| r.complete()).count()
    }
}

impl EvalCell {
    /// The cell of a run that could not run or finish: its row says why.
    pub fn failed(
        agent: &str,
        pipeline_file: &str,
        scenario: &str,
        run_dir: &str,
        why: String,
    ) -> EvalCell {
        EvalCell {
            agent: agent.into(),
            pipeline_file: pipeline_file.into(),
            scenario: scenario.into(),
            scenario_file: String::new(),
            column: scenario.into(),
            sweep_key: None,
            sweep_value: None,
            max_steps: 0,
            runs: 1,
            seed: None,
            episodes: 0,
            episodes_run: 0,
            successes: 0,
            success_rate: 0.0,
            sr_mean: 0.0,
            sr_sd: None,
            rpl_mean: None,
            rpl_sd: None,
            rpl_episodes_mean: None,
            rpl_episodes_sd: None,
            anomalies: 0,
            reacquired: 0,
            lost_causes: Default::default(),
            lost_causes_unrecovered: Default::default(),
            outcomes: Vec::new(),
            e2e_ms_p50: 0.0,
            run_dir: run_dir.into(),
            failure: Some(why.clone()),
            interrupted: false,
            per_run: vec![RunResult {
                run_dir: run_dir.into(),
                failure: Some(why),
                ..Default::default()
            }],
        }
    }
}

impl EvalCell {
    /// Marks the cell as one point of a sweep and a step limit; the column says both when
    /// they are set.
    pub fn with_variant(mut self, sweep: Option<(&str, &str)>, max_steps: u32) -> EvalCell {
        self.column = column_label(&self.scenario, sweep, max_steps);
        if let Some((k, v)) = sweep {
            self.sweep_key = Some(k.to_string());
            self.sweep_value = Some(v.to_string());
        }
        self.max_steps = max_steps;
        self
    }
}

/// What makes two cells the same experiment, for `--resume`: agent, pipeline file, scenario
/// file, sweep key and value, step limit, and the seeds (first seed, episodes per run, runs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CellKey {
    pub agent: String,
    pub pipeline_file: String,
    pub scenario_file: String,
    pub sweep: Option<(String, String)>,
    pub max_steps: u32,
    pub seed: Option<u64>,
    pub episodes: usize,
    pub runs: usize,
}

impl EvalCell {
    pub fn key(&self) -> CellKey {
        CellKey {
            agent: self.agent.clone(),
            pipeline_file: self.pipeline_file.clone(),
            scenario_file: self.scenario_file.clone(),
            sweep: self.sweep_key.clone().zip(self.sweep_value.clone()),
            max_steps: self.max_steps,
            seed: self.seed,
            episodes: self.episodes,
            runs: self.runs,
        }
    }

    /// Every run asked for finished without a failure or an interruption: `--resume` keeps it.
    pub fn done(&self) -> bool {
        self.failure.is_none()
            && !self.interrupted
            && self.per_run.len() == self.runs
            && self.per_run.iter().all(RunResult::complete)
    }
}

/// The rows of an eval.json (`--resume DIR`).
pub fn read_rows(path: &std::path::Path) -> Result<Vec<EvalCell>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut rows: Vec<EvalCell> = serde_json::from_str(&text)
        .map_err(|e| format!("{}: not a cel eval table: {e}", path.display()))?;
    for r in &mut rows {
        // Rows written before `--runs` count their episodes in `episodes` only.
        if r.episodes_run == 0 && r.per_run.is_empty() {
            r.episodes_run = r.episodes;
        }
    }
    Ok(rows)
}

/// `--resume`: the finished row of `old` for the planned cell `key`, if there is one.
pub fn resumed<'a>(old: &'a [EvalCell], key: &CellKey) -> Option<&'a EvalCell> {
    old.iter().find(|c| c.done() && c.key() == *key)
}

/// `--resume`: the rows of `old` that no planned cell stands for, kept in the tables after the
/// plan's.
pub fn rows_outside(old: &[EvalCell], planned: &[CellKey]) -> Vec<EvalCell> {
    old.iter()
        .filter(|c| !planned.contains(&c.key()))
        .cloned()
        .collect()
}

/// One column of an eval's plan: a scenario at one sweep value and step limit (0: the
/// scenario's own); every agent runs every point.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlanPoint {
    pub scenario: std::path::PathBuf,
    pub sweep: Option<(String, String)>,
    pub max_steps: u32,
    /// Scenario overrides (`KEY=VALUE`) that go with the sweep value (`--paper`'s
    /// `distractors.near_route`, which may not exceed the distractors).
    pub also: Vec<String>,
}

/// The points of `--scenario S... [--sweep KEY=V...] --max-steps A,B,...`: every scenario at
/// every sweep value and every step limit, in that order.
pub fn grid(
    scenarios: &[std::path::PathBuf],
    sweep: Option<&(String, Vec<String>)>,
    max_steps: &[u32],
) -> Vec<PlanPoint> {
    let values: Vec<Option<(String, String)>> = match sweep {
        Some((k, vs)) => vs.iter().map(|v| Some((k.clone(), v.clone()))).collect(),
        None => vec![None],
    };
    let mut out = Vec::new();
    for scenario in scenarios {
        for v in &values {
            for &m in max_steps {
                out.push(PlanPoint {
                    scenario: scenario.clone(),
                    sweep: v.clone(),
                    max_steps: m,
                    also: Vec::new(),
                });
            }
        }
    }
    out
}

/// The agents of `--paper` when no `--pipeline` is given: the paper's seven built so far
/// (tracker-rules, our reference tracker, is not one of them; EL(SI) and EL(STF) are not built).
pub const PAPER_PIPELINES: [&str; 7] = [
    "orchestrator/pipelines/cel-rules.toml",
    "orchestrator/pipelines/cel-rule1.toml",
    "orchestrator/pipelines/cel-rule2.toml",
    "orchestrator/pipelines/cel-no-rules.toml",
    "orchestrator/pipelines/el-ea-si.toml",
    "orchestrator/pipelines/el-ea.toml",
    "orchestrator/pipelines/nbv.toml",
];

/// Runs per cell of `--paper` when no `--runs` is given (the paper's error bars).
pub const PAPER_RUNS: u32 = 10;

/// `--paper`: the experiments of the paper's Results section, scenario files under
/// `scenarios`: Fig. 5a-b (test-1 at 1000, 2000 and 3000 steps), Fig. 5c-d (test-2, occlusion
/// 0.4-0.7), Fig. 5e-f (test-3, 1-10 distractors), Table 1 (test-4 with 2, 6 and 10
/// distractors) and Table 2 (test-5 at occlusion 0.5, 0.6 and 0.7). The distractors near the
/// route follow the count: all N on test-3 (as its file says: intense interference near the
/// route), min(4, N) on test-4 (its file has 4 of 6 near the route).
pub fn paper_plan(scenarios: &std::path::Path) -> Vec<PlanPoint> {
    let file = |n: u32| vec![scenarios.join(format!("test-{n}.toml"))];
    let sweep = |k: &str, vs: &[&str]| (k.to_string(), vs.iter().map(|v| v.to_string()).collect());
    let mut plan = grid(&file(1), None, &[1000, 2000, 3000]);
    plan.extend(grid(
        &file(2),
        Some(&sweep("occlusion_ratio", &["0.4", "0.5", "0.6", "0.7"])),
        &[0],
    ));
    let near_route = |mut points: Vec<PlanPoint>, at_most: u32| {
        for p in &mut points {
            if let Some(n) = p.sweep.as_ref().and_then(|(_, v)| v.parse::<u32>().ok()) {
                p.also
                    .push(format!("distractors.near_route={}", n.min(at_most)));
            }
        }
        points
    };
    plan.extend(near_route(
        grid(
            &file(3),
            Some(&sweep("distractors", &["1", "2", "4", "6", "8", "10"])),
            &[0],
        ),
        u32::MAX,
    ));
    plan.extend(near_route(
        grid(
            &file(4),
            Some(&sweep("distractors", &["2", "6", "10"])),
            &[0],
        ),
        4,
    ));
    plan.extend(grid(
        &file(5),
        Some(&sweep("occlusion_ratio", &["0.5", "0.6", "0.7"])),
        &[0],
    ));
    plan
}

/// A table column: the scenario, then the sweep's `KEY=VALUE` and `max_steps=N` when set.
pub fn column_label(scenario: &str, sweep: Option<(&str, &str)>, max_steps: u32) -> String {
    let mut column = scenario.to_string();
    if let Some((k, v)) = sweep {
        let _ = write!(column, " {k}={v}");
    }
    if max_steps > 0 {
        let _ = write!(column, " max_steps={max_steps}");
    }
    column
}

/// `--sweep KEY=V1,V2,...` -> the key and its values (at least one; none empty).
pub fn parse_sweep(spec: &str) -> Result<(String, Vec<String>), String> {
    let (key, values) = spec
        .split_once('=')
        .ok_or_else(|| format!("--sweep {spec}: expected KEY=V1,V2,..."))?;
    let key = key.trim();
    let values: Vec<String> = values.split(',').map(|v| v.trim().to_string()).collect();
    if key.is_empty() || values.iter().any(|v| v.is_empty()) {
        return Err(format!(
            "--sweep {spec}: expected KEY=V1,V2,... with a key and no empty value"
        ));
    }
    Ok((key.to_string(), values))
}

/// `scenarios/test-2.toml` -> `test-2`.
pub fn scenario_name(path: &str) -> String {
    std::path::Path::new(path)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.to_string())
}

fn rpl(c: &EvalCell) -> String {
    match (c.rpl_mean, c.rpl_sd) {
        (Some(m), Some(sd)) => format!("{m:.2} ± {sd:.2}"),
        (Some(m), None) => format!("{m:.2}"),
        _ => "-".into(),
    }
}

/// A cell's success rate: `75 % (3/4)` for one run, `72 ± 8 % (29/40)` (mean ± SD over the
/// runs, then the successes of all runs) for several; a cell some of whose runs failed says how
/// many.
fn success_rate(c: &EvalCell) -> String {
    if c.runs <= 1 {
        return if c.failure.is_some() {
            "run failed".into()
        } else {
            format!(
                "{:.0} % ({}/{})",
                100.0 * c.success_rate,
                c.successes,
                c.episodes_run
            )
        };
    }
    let complete = c.complete_runs();
    if c.failure.is_some() && complete == 0 {
        return "runs failed".into();
    }
    let mut v = format!(
        "{:.0} ± {:.0} % ({}/{})",
        100.0 * c.sr_mean,
        100.0 * c.sr_sd.unwrap_or(0.0),
        c.successes,
        c.episodes_run
    );
    let failed = c.per_run.iter().filter(|r| r.failure.is_some()).count();
    if failed > 0 {
        let _ = write!(v, ", {failed} of {} runs failed", c.per_run.len());
    }
    v
}

/// A cell's value on a plot and its SD, if it has one.
type YOf = dyn Fn(&EvalCell) -> Option<(f64, Option<f64>)>;

/// The plots of a sweep or of several step limits (the paper's Fig. 5): for every scenario and
/// sweep key whose cells vary in a numeric sweep value or in the step limit, SR (%) and RPL
/// against that value, a line per agent, with the SD over the runs as error bars when there
/// are several runs. Returns (file stem, chart): `sr-test-2-occlusion_ratio`,
/// `rpl-test-1-max_steps`, with `-max_steps=N` or `-KEY=V` after when the other one varies
/// too. Cells all of whose runs failed are left out; a non-numeric sweep value has no plot.
pub fn plots(cells: &[EvalCell]) -> Vec<(String, crate::plot::Chart)> {
    let cells: Vec<&EvalCell> = cells
        .iter()
        .filter(|c| c.failure.is_none() || c.complete_runs() > 0)
        .collect();
    let mut groups: Vec<(&str, Option<&str>)> = Vec::new();
    for c in &cells {
        let g = (c.scenario.as_str(), c.sweep_key.as_deref());
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    let mut out = Vec::new();
    for (scenario, key) in groups {
        let group: Vec<&EvalCell> = cells
            .iter()
            .copied()
            .filter(|c| c.scenario == scenario && c.sweep_key.as_deref() == key)
            .collect();
        for axis in plot_axes(&group, key) {
            for other in &axis.others {
                out.extend(plot_pair(scenario, &axis, other, &group));
            }
        }
    }
    out
}

/// One x axis of a group's plots: the sweep value or the step limit. The other of the two
/// takes `others`, a pair of plots for each.
struct PlotAxis<'a> {
    name: String,
    x_of: fn(&EvalCell) -> Option<f64>,
    other_of: fn(&EvalCell) -> String,
    others: Vec<String>,
    other_name: &'a str,
}

/// The axes a group of cells (one scenario and sweep key) is plotted against: the sweep key
/// if it takes two numeric values or more, the step limit if it takes two or more.
fn plot_axes<'a>(group: &[&EvalCell], key: Option<&'a str>) -> Vec<PlotAxis<'a>> {
    let distinct = |f: &dyn Fn(&EvalCell) -> String| {
        let mut v: Vec<String> = Vec::new();
        for c in group {
            let x = f(c);
            if !v.contains(&x) {
                v.push(x);
            }
        }
        v
    };
    let values = distinct(&|c| c.sweep_value.clone().unwrap_or_default());
    let limits = distinct(&|c| c.max_steps.to_string());
    let numeric = values.iter().all(|v| v.parse::<f64>().is_ok());
    let mut axes = Vec::new();
    if let (Some(k), true, true) = (key, values.len() >= 2, numeric) {
        axes.push(PlotAxis {
            name: k.to_string(),
            x_of: |c| c.sweep_value.as_deref().and_then(|v| v.parse().ok()),
            other_of: |c| c.max_steps.to_string(),
            others: limits.clone(),
            other_name: "max_steps",
        });
    }
    if limits.len() >= 2 {
        axes.push(PlotAxis {
            name: "max_steps".to_string(),
            x_of: |c| Some(c.max_steps as f64),
            other_of: |c| c.sweep_value.clone().unwrap_or_default(),
            others: values,
            other_name: key.unwrap_or(""),
        });
    }
    axes
}

/// SR and RPL of the cells of `group` at `other`, against `axis`.
fn plot_pair(
    scenario: &str,
    axis: &PlotAxis,
    other: &str,
    group: &[&EvalCell],
) -> [(String, crate::plot::Chart); 2] {
    let x_name = &axis.name;
    let at: Vec<&EvalCell> = group
        .iter()
        .copied()
        .filter(|c| (axis.other_of)(c) == other)
        .collect();
    let mut stem_tail = format!("{scenario}-{x_name}");
    let mut title_tail = format!("{scenario}, against {x_name}");
    if axis.others.len() > 1 {
        let _ = write!(stem_tail, "-{}={other}", axis.other_name);
        let _ = write!(title_tail, ", {}={other}", axis.other_name);
    }
    let runs = at.iter().map(|c| c.runs).max().unwrap_or(1);
    if runs > 1 {
        let _ = write!(title_tail, " (mean ± SD over {runs} runs)");
    }
    let series = |y: &YOf| agent_series(&at, axis.x_of, y);
    [
        (
            format!("sr-{stem_tail}"),
            crate::plot::Chart {
                title: format!("Success rate, {title_tail}"),
                x_label: x_name.clone(),
                y_label: "SR (%)".into(),
                series: series(&|c| Some((100.0 * c.sr_mean, c.sr_sd.map(|sd| 100.0 * sd)))),
                y_range: Some((0.0, 100.0)),
            },
        ),
        (
            format!("rpl-{stem_tail}"),
            crate::plot::Chart {
                title: format!("Relative path length, {title_tail}"),
                x_label: x_name.clone(),
                y_label: "RPL".into(),
                series: series(&|c| c.rpl_mean.map(|m| (m, c.rpl_sd))),
                y_range: None,
            },
        ),
    ]
}

/// A line per agent of `at`: `y` of its cells against `x_of`, with the SD as error bars when
/// a cell has several runs.
fn agent_series(
    at: &[&EvalCell],
    x_of: fn(&EvalCell) -> Option<f64>,
    y: &YOf,
) -> Vec<crate::plot::Series> {
    let mut agents: Vec<&str> = Vec::new();
    for c in at {
        if !agents.contains(&c.agent.as_str()) {
            agents.push(&c.agent);
        }
    }
    agents
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let mut points: Vec<(f64, f64, Option<f64>)> = at
                .iter()
                .filter(|c| c.agent == *a)
                .filter_map(|c| {
                    let (v, sd) = y(c)?;
                    Some((x_of(c)?, v, sd.filter(|_| c.runs > 1)))
                })
                .collect();
            points.sort_by(|p, q| p.0.total_cmp(&q.0));
            crate::plot::Series {
                label: a.to_string(),
                points,
                colour: crate::plot::PALETTE[i % crate::plot::PALETTE.len()],
                stroke: 2,
                marks: true,
            }
        })
        .collect()
}

/// The agents (rows) and columns of the tables, in the order the cells come.
struct Grid<'a> {
    cells: &'a [EvalCell],
    agents: Vec<&'a str>,
    columns: Vec<&'a str>,
}

impl<'a> Grid<'a> {
    fn new(cells: &'a [EvalCell]) -> Grid<'a> {
        let mut agents: Vec<&str> = Vec::new();
        let mut columns: Vec<&str> = Vec::new();
        for c in cells {
            if !agents.contains(&c.agent.as_str()) {
                agents.push(&c.agent);
            }
            if !columns.contains(&c.column.as_str()) {
                columns.push(&c.column);
            }
        }
        Grid {
            cells,
            agents,
            columns,
        }
    }

    /// A table under `title`: `f` of each agent's cell in each column, `-` where there is none.
    fn table(&self, out: &mut String, title: &str, f: &dyn Fn(&EvalCell) -> String) {
        let _ = writeln!(out, "{title}\n");
        let _ = write!(out, "| agent |");
        for s in &self.columns {
            let _ = write!(out, " {s} |");
        }
        let _ = write!(out, "\n|---|");
        for _ in &self.columns {
            let _ = write!(out, "---:|");
        }
        out.push('\n');
        for a in &self.agents {
            let _ = write!(out, "| {a} |");
            for s in &self.columns {
                let cell = self.cells.iter().find(|c| c.agent == *a && c.column == *s);
                let v = cell.map(f).unwrap_or_else(|| "-".into());
                let _ = write!(out, " {v} |");
            }
            out.push('\n');
        }
        out.push('\n');
    }
}

/// The markdown tables: SR and RPL per agent (rows) and scenario (columns), then the anomalies
/// and how the episodes ended.
pub fn render_markdown(cells: &[EvalCell]) -> String {
    let grid = Grid::new(cells);
    let mut out = String::new();
    if cells.iter().any(|c| c.runs > 1) {
        grid.table(
            &mut out,
            "Success rate (mean ± SD over the runs; successes / episodes of all runs):",
            &success_rate,
        );
        grid.table(
            &mut out,
            "Relative path length of the successful episodes (mean ± SD of the runs' means; with one run, over its episodes):",
            &rpl,
        );
    } else {
        grid.table(
            &mut out,
            "Success rate (successes / episodes):",
            &success_rate,
        );
        grid.table(
            &mut out,
            "Relative path length of the successful episodes (mean ± SD):",
            &rpl,
        );
    }
    grid.table(
        &mut out,
        "Anomalies after which truth saw the target tracked again (reacquired / anomalies):",
        &|c| format!("{}/{}", c.reacquired, c.anomalies),
    );
    let shares = |l: &crate::lost::LostCauses| match l.percentages() {
        Some(p) => format!("{:.0} / {:.0} / {:.0} / {:.0}", p[0], p[1], p[2], p[3]),
        None => "- / - / - / -".to_string(),
    };
    grid.table(
        &mut out,
        "Why the target was not tracked (% of untracked frames: hidden / look-alike / off-centre / out of view):",
        &|c| shares(&c.lost_causes),
    );
    grid.table(
        &mut out,
        "The same after the anomalies never recovered:",
        &|c| shares(&c.lost_causes_unrecovered),
    );
    grid.table(&mut out, "How the episodes ended:", &|c| {
        c.outcomes
            .iter()
            .map(|(k, n)| format!("{n} {}", k.trim_start_matches("failed: ")))
            .collect::<Vec<_>>()
            .join(", ")
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(agent: &str, scenario: &str, successes: usize, rpl: Option<f64>) -> EvalCell {
        EvalCell {
            agent: agent.into(),
            pipeline_file: String::new(),
            scenario: scenario.into(),
            scenario_file: format!("scenarios/{scenario}.toml"),
            column: scenario.into(),
            sweep_key: None,
            sweep_value: None,
            max_steps: 0,
            runs: 1,
            seed: Some(1),
            episodes: 4,
            episodes_run: 4,
            successes,
            success_rate: successes as f64 / 4.0,
            sr_mean: successes as f64 / 4.0,
            sr_sd: Some(0.0),
            rpl_mean: rpl,
            rpl_sd: rpl.map(|_| 0.25),
            rpl_episodes_mean: rpl,
            rpl_episodes_sd: rpl.map(|_| 0.25),
            anomalies: 3,
            reacquired: 2,
            lost_causes: crate::lost::LostCauses {
                hidden: 10,
                lookalike: 20,
                off_centre: 30,
                out_of_view: 40,
            },
            lost_causes_unrecovered: Default::default(),
            outcomes: vec![
                ("failed: target lost".into(), 4 - successes),
                ("success".into(), successes),
            ],
            e2e_ms_p50: 2.0,
            run_dir: String::new(),
            failure: None,
            interrupted: false,
            per_run: vec![RunResult {
                seed: 1,
                episodes: 4,
                successes,
                success_rate: successes as f64 / 4.0,
                rpl_mean: rpl,
                rpl_sd: rpl.map(|_| 0.25),
                rpls: rpl.map(|r| vec![r - 0.25, r + 0.25]).unwrap_or_default(),
                ..Default::default()
            }],
        }
    }

    /// Run `r` of a cell: `successes` of 4 episodes from seed 1 + 4r, RPLs as given.
    fn run_cell(r: u64, successes: usize, rpls: &[f64]) -> EvalCell {
        let mut c = cell("CEL(Rules)", "test-1", successes, None);
        let (m, sd) = crate::metrics::mean_sd(rpls);
        c.seed = Some(1 + 4 * r);
        c.rpl_mean = m;
        c.rpl_sd = sd;
        c.per_run[0].seed = 1 + 4 * r;
        c.per_run[0].rpl_mean = m;
        c.per_run[0].rpl_sd = sd;
        c.per_run[0].rpls = rpls.to_vec();
        c.e2e_ms_p50 = r as f64;
        c
    }

    #[test]
    fn runs_give_the_mean_and_sample_sd_of_sr_and_rpl_over_the_runs() {
        let parts = vec![
            run_cell(0, 1, &[2.0]),
            run_cell(1, 2, &[1.0, 3.0]),
            run_cell(2, 3, &[3.0, 3.0, 6.0]),
        ];
        let c = EvalCell::combine(parts, 3, 4, 1, "out/x").expect("a cell");
        assert_eq!((c.runs, c.episodes, c.episodes_run), (3, 4, 12));
        assert_eq!(c.successes, 6);
        assert_eq!(c.seed, Some(1));
        assert!((c.success_rate - 0.5).abs() < 1e-12);
        // SR per run 0.25, 0.5, 0.75: mean 0.5, sample SD 0.25.
        assert!((c.sr_mean - 0.5).abs() < 1e-12);
        assert!((c.sr_sd.unwrap_or(0.0) - 0.25).abs() < 1e-12);
        // RPL per run 2, 2, 4: mean 8/3, sample SD sqrt(4/3).
        assert!((c.rpl_mean.unwrap_or(0.0) - 8.0 / 3.0).abs() < 1e-12);
        assert!((c.rpl_sd.unwrap_or(0.0) - (4.0f64 / 3.0).sqrt()).abs() < 1e-12);
        // Pooled over the six successful episodes: mean 3.
        assert!((c.rpl_episodes_mean.unwrap_or(0.0) - 3.0).abs() < 1e-12);
        assert_eq!((c.anomalies, c.reacquired), (9, 6));
        assert_eq!(c.lost_causes.hidden, 30);
        assert_eq!(
            c.outcomes,
            vec![("failed: target lost".into(), 6), ("success".into(), 6)]
        );
        assert_eq!(c.per_run.len(), 3);
        assert_eq!(c.per_run[2].seed, 9);
        assert_eq!(c.e2e_ms_p50, 1.0);
        assert_eq!(c.run_dir, "out/x");
        let md = render_markdown(&[c]);
        assert!(md.contains("| CEL(Rules) | 50 ± 25 % (6/12) |"), "{md}");
        assert!(md.contains("| CEL(Rules) | 2.67 ± 1.15 |"), "{md}");
        assert!(md.contains("mean ± SD over the runs"), "{md}");
    }

    #[test]
    fn one_run_is_the_runs_own_cell() {
        let one = run_cell(0, 3, &[1.0, 2.0, 3.0]);
        let c = EvalCell::combine(vec![one.clone()], 1, 4, 1, "ignored").expect("a cell");
        assert_eq!(c.run_dir, one.run_dir);
        assert_eq!((c.rpl_mean, c.rpl_sd), (one.rpl_mean, one.rpl_sd));
        assert_eq!(render_markdown(&[c]), render_markdown(&[one]));
    }

    #[test]
    fn failed_runs_are_left_out_of_the_mean_and_counted() {
        let mut bad = run_cell(1, 0, &[]);
        bad.failure = Some("perception gave up".into());
        bad.per_run[0].failure = bad.failure.clone();
        let c = EvalCell::combine(vec![run_cell(0, 2, &[1.5]), bad], 2, 4, 1, "d").expect("cell");
        assert!((c.sr_mean - 0.5).abs() < 1e-12);
        assert_eq!(c.failure.as_deref(), Some("run 2: perception gave up"));
        let md = render_markdown(&[c]);
        assert!(md.contains("50 ± 0 % (2/8), 1 of 2 runs failed"), "{md}");
    }

    #[test]
    fn the_table_has_a_row_per_agent_and_a_column_per_scenario() {
        let cells = vec![
            cell("CEL(Rules)", "test-1", 3, Some(1.5)),
            cell("CEL(Rules)", "test-2", 1, Some(2.0)),
            cell("EL(EA)", "test-1", 0, None),
        ];
        let md = render_markdown(&cells);
        assert!(md.contains("| agent | test-1 | test-2 |"), "{md}");
        assert!(
            md.contains("| CEL(Rules) | 75 % (3/4) | 25 % (1/4) |"),
            "{md}"
        );
        // A pair that was not run shows a dash; an agent without successes has no RPL.
        assert!(md.contains("| EL(EA) | 0 % (0/4) | - |"), "{md}");
        assert!(
            md.contains("| CEL(Rules) | 1.50 ± 0.25 | 2.00 ± 0.25 |"),
            "{md}"
        );
        assert!(md.contains("| EL(EA) | - | - |"), "{md}");
        assert!(md.contains("| CEL(Rules) | 2/3 | 2/3 |"), "{md}");
        assert!(md.contains("1 target lost, 3 success"), "{md}");
        assert!(md.contains("| EL(EA) | 10 / 20 / 30 / 40 |"), "{md}");
    }

    #[test]
    fn a_sweep_gives_a_column_per_value_and_keeps_the_scenario_and_key_apart() {
        let cells = vec![
            cell("CEL(Rules)", "test-2", 3, Some(1.5))
                .with_variant(Some(("occlusion_ratio", "0.4")), 0),
            cell("CEL(Rules)", "test-2", 1, None).with_variant(Some(("occlusion_ratio", "0.7")), 0),
            cell("CEL(Rules)", "test-1", 2, None).with_variant(None, 1000),
        ];
        assert_eq!(cells[0].scenario, "test-2");
        assert_eq!(cells[0].sweep_key.as_deref(), Some("occlusion_ratio"));
        assert_eq!(cells[1].sweep_value.as_deref(), Some("0.7"));
        assert_eq!(cells[2].max_steps, 1000);
        let md = render_markdown(&cells);
        let header = md
            .lines()
            .find(|l| l.starts_with("| agent"))
            .expect("a header row");
        assert_eq!(
            header,
            "| agent | test-2 occlusion_ratio=0.4 | test-2 occlusion_ratio=0.7 | test-1 max_steps=1000 |"
        );
        assert!(md.contains("75 % (3/4) | 25 % (1/4) | 50 % (2/4)"), "{md}");
    }

    #[test]
    fn resume_keeps_a_finished_cell_with_the_same_agent_scenario_variant_and_seeds() {
        let done = run_cell(0, 2, &[1.0]).with_variant(Some(("distractors", "4")), 0);
        let key = done.key();
        let old = vec![done.clone()];
        assert!(resumed(&old, &key).is_some());
        // Anything else that makes the experiment differ: not the same cell.
        type Change = Box<dyn Fn(&mut CellKey)>;
        let variants: Vec<Change> = vec![
            Box::new(|k| k.agent = "EL(EA)".into()),
            Box::new(|k| k.pipeline_file = "other.toml".into()),
            Box::new(|k| k.scenario_file = "scenarios/test-2.toml".into()),
            Box::new(|k| k.sweep = Some(("distractors".into(), "6".into()))),
            Box::new(|k| k.sweep = None),
            Box::new(|k| k.max_steps = 1000),
            Box::new(|k| k.seed = Some(101)),
            Box::new(|k| k.episodes = 5),
            Box::new(|k| k.runs = 2),
        ];
        for (i, change) in variants.iter().enumerate() {
            let mut k = key.clone();
            change(&mut k);
            assert!(resumed(&old, &k).is_none(), "variant {i}");
        }
        // A failed, an interrupted or a short cell is run again.
        let mut failed = done.clone();
        failed.failure = Some("run 1: policy gave up".into());
        let mut interrupted = done.clone();
        interrupted.interrupted = true;
        let mut short = done.clone();
        short.runs = 2;
        for c in [failed, interrupted, short] {
            let k = c.key();
            assert!(resumed(&[c], &k).is_none());
        }
        // Rows of other experiments are kept after the plan's.
        let other = cell("EL(EA)", "test-5", 1, None);
        let kept = rows_outside(&[done, other.clone()], &[key]);
        assert_eq!(kept.len(), 1);
        assert_eq!(kept[0].agent, "EL(EA)");
    }

    #[test]
    fn eval_json_rows_read_back_and_old_rows_count_their_episodes() {
        let dir = std::env::temp_dir().join(format!("cel-eval-rows-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("eval.json");
        let c = EvalCell::combine(
            vec![run_cell(0, 1, &[2.0]), run_cell(1, 3, &[1.0, 2.0, 3.0])],
            2,
            4,
            1,
            "d",
        )
        .expect("cell");
        std::fs::write(&path, serde_json::to_string(&[&c]).expect("json")).expect("write");
        let rows = read_rows(&path).expect("rows");
        assert_eq!(rows[0].key(), c.key());
        assert!(rows[0].done());
        // A row from before --runs: no seed, so never resumed; its episodes still show.
        let old = r#"[{"agent":"A","pipeline_file":"p","scenario":"test-1","column":"test-1","sweep_key":null,"sweep_value":null,"max_steps":0,"episodes":8,"successes":2,"success_rate":0.25,"rpl_mean":null,"rpl_sd":null,"anomalies":0,"reacquired":0,"lost_causes":{"hidden":0,"lookalike":0,"off_centre":0,"out_of_view":0},"lost_causes_unrecovered":{"hidden":0,"lookalike":0,"off_centre":0,"out_of_view":0},"outcomes":[],"e2e_ms_p50":1.0,"run_dir":"x","failure":null}]"#;
        std::fs::write(&path, old).expect("write");
        let rows = read_rows(&path).expect("old rows");
        assert_eq!(
            (rows[0].runs, rows[0].seed, rows[0].episodes_run),
            (1, None, 8)
        );
        assert!(render_markdown(&rows).contains("25 % (2/8)"));
        std::fs::write(&path, "{}").expect("write");
        assert!(read_rows(&path)
            .err()
            .is_some_and(|e| e.contains("not a cel eval table")));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_sweep_and_several_step_limits_are_plotted_a_line_per_agent_with_sd_bars() {
        let mut cells = Vec::new();
        for (agent, base) in [("CEL(Rules)", 3), ("EL(EA)", 1)] {
            for (i, v) in ["0.6", "0.4"].iter().enumerate() {
                let mut c = EvalCell::combine(
                    vec![run_cell(0, base - i, &[2.0]), run_cell(1, base, &[3.0])],
                    2,
                    4,
                    1,
                    "d",
                )
                .expect("cell");
                c.agent = agent.into();
                c.scenario = "test-2".into();
                cells.push(c.with_variant(Some(("occlusion_ratio", v)), 0));
            }
        }
        for m in [1000, 3000] {
            cells.push(cell("CEL(Rules)", "test-1", 2, Some(1.5)).with_variant(None, m));
        }
        // One value only, or a word: no plot.
        cells.push(
            cell("CEL(Rules)", "test-3", 2, None).with_variant(Some(("distractors", "4")), 0),
        );
        cells.push(
            cell("CEL(Rules)", "test-5", 2, None)
                .with_variant(Some(("distractor_level", "mild")), 0),
        );
        cells.push(
            cell("CEL(Rules)", "test-5", 2, None)
                .with_variant(Some(("distractor_level", "intense")), 0),
        );
        let plots = plots(&cells);
        let stems: Vec<&str> = plots.iter().map(|(s, _)| s.as_str()).collect();
        assert_eq!(
            stems,
            [
                "sr-test-2-occlusion_ratio",
                "rpl-test-2-occlusion_ratio",
                "sr-test-1-max_steps",
                "rpl-test-1-max_steps"
            ]
        );
        let sr = &plots[0].1;
        assert_eq!(sr.x_label, "occlusion_ratio");
        assert!(sr.title.contains("mean ± SD over 2 runs"), "{}", sr.title);
        assert_eq!(sr.series.len(), 2);
        assert_eq!(sr.series[1].label, "EL(EA)");
        // Sorted by x; SR in %, the SD over the runs as the bar.
        let p = &sr.series[0].points;
        assert_eq!((p[0].0, p[0].1), (0.4, 62.5));
        assert!((p[0].2.unwrap_or(0.0) - 17.677).abs() < 1e-3);
        assert_eq!((p[1].0, p[1].1), (0.6, 75.0));
        assert_eq!(sr.series[1].points[0].1, 12.5);
        // RPL: the mean of the runs' means.
        assert_eq!(plots[1].1.series[0].points[0].1, 2.5);
        // One run: no bars.
        let steps = &plots[2].1.series[0].points;
        assert_eq!(steps, &vec![(1000.0, 50.0, None), (3000.0, 50.0, None)]);
    }

    #[test]
    fn the_paper_plan_is_figure_5_and_tables_1_and_2() {
        let plan = paper_plan(std::path::Path::new("scenarios"));
        let cols: Vec<String> = plan
            .iter()
            .map(|p| {
                column_label(
                    &scenario_name(&p.scenario.display().to_string()),
                    p.sweep.as_ref().map(|(k, v)| (k.as_str(), v.as_str())),
                    p.max_steps,
                )
            })
            .collect();
        assert_eq!(
            cols,
            [
                "test-1 max_steps=1000",
                "test-1 max_steps=2000",
                "test-1 max_steps=3000",
                "test-2 occlusion_ratio=0.4",
                "test-2 occlusion_ratio=0.5",
                "test-2 occlusion_ratio=0.6",
                "test-2 occlusion_ratio=0.7",
                "test-3 distractors=1",
                "test-3 distractors=2",
                "test-3 distractors=4",
                "test-3 distractors=6",
                "test-3 distractors=8",
                "test-3 distractors=10",
                "test-4 distractors=2",
                "test-4 distractors=6",
                "test-4 distractors=10",
                "test-5 occlusion_ratio=0.5",
                "test-5 occlusion_ratio=0.6",
                "test-5 occlusion_ratio=0.7",
            ]
        );
        assert_eq!(
            plan[0].scenario,
            std::path::Path::new("scenarios/test-1.toml")
        );
        let also = |i: usize| plan[i].also.clone();
        assert_eq!(also(7), ["distractors.near_route=1"]);
        assert_eq!(also(12), ["distractors.near_route=10"]);
        assert_eq!(also(13), ["distractors.near_route=2"]);
        assert_eq!(also(15), ["distractors.near_route=4"]);
        assert!(also(0).is_empty() && also(3).is_empty() && also(18).is_empty());
        assert!(!PAPER_PIPELINES.iter().any(|p| p.contains("tracker")));
        assert_eq!(PAPER_PIPELINES.len(), 7);
        // Every point is a valid scenario with its sweep value.
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        for p in paper_plan(&root.join("scenarios")) {
            let mut set: Vec<String> = p.sweep.iter().map(|(k, v)| format!("{k}={v}")).collect();
            set.extend(p.also.iter().cloned());
            assert!(
                cel_simulator::scenario::Scenario::load(&p.scenario, &set).is_ok(),
                "{p:?}"
            );
        }
        for p in PAPER_PIPELINES {
            assert!(root.join(p).is_file(), "{p}");
        }
    }

    #[test]
    fn a_grid_is_every_scenario_at_every_value_and_limit() {
        let s = [
            std::path::PathBuf::from("a.toml"),
            std::path::PathBuf::from("b.toml"),
        ];
        let sweep = ("distractors".to_string(), vec!["1".into(), "2".into()]);
        let g = grid(&s, Some(&sweep), &[0, 500]);
        assert_eq!(g.len(), 8);
        assert_eq!(g[1].max_steps, 500);
        assert_eq!(g[2].sweep, Some(("distractors".into(), "2".into())));
        assert_eq!(g[4].scenario, s[1]);
        assert_eq!(grid(&s, None, &[0]).len(), 2);
    }

    #[test]
    fn a_sweep_spec_needs_a_key_and_values() {
        assert_eq!(
            parse_sweep("distractors=1, 2,10"),
            Ok((
                "distractors".into(),
                vec!["1".into(), "2".into(), "10".into()]
            ))
        );
        for bad in ["distractors", "=1,2", "distractors=1,,2", "distractors="] {
            assert!(parse_sweep(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn scenario_names_are_file_stems() {
        assert_eq!(scenario_name("scenarios/test-2.toml"), "test-2");
        assert_eq!(scenario_name("x"), "x");
    }
}
