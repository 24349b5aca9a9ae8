//! `cel eval`: every agent on every scenario, and the table the paper reports (Results, Tables
//! 1-2): success rate (SR), relative path length (RPL, mean and SD over successful episodes),
//! and, per anomaly, whether the target was tracked again (by truth).

use crate::run::RunSummary;
use std::fmt::Write as _;

/// One agent on one scenario.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalCell {
    pub agent: String,
    pub pipeline_file: String,
    pub scenario: String,
    /// The table's column: the scenario, with the sweep's value and the step limit when they
    /// vary (`test-2 occlusion_ratio=0.4`, `test-1 max_steps=1000`).
    pub column: String,
    /// `--sweep KEY=...`: the key and this cell's value.
    pub sweep_key: Option<String>,
    pub sweep_value: Option<String>,
    /// The step limit of this cell (`--max-steps`; 0: the scenario's own).
    pub max_steps: u32,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub rpl_mean: Option<f64>,
    pub rpl_sd: Option<f64>,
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
    /// Why the run did not finish, if it did not.
    pub failure: Option<String>,
}

impl EvalCell {
    pub fn from_summary(s: &RunSummary) -> EvalCell {
        let mut outcomes: std::collections::BTreeMap<String, usize> = Default::default();
        for e in &s.episode_results {
            *outcomes.entry(e.status.clone()).or_default() += 1;
        }
        EvalCell {
            agent: s.pipeline.clone(),
            pipeline_file: s.pipeline_file.clone(),
            scenario: scenario_name(&s.scenario),
            column: scenario_name(&s.scenario),
            sweep_key: None,
            sweep_value: None,
            max_steps: 0,
            episodes: s.episodes,
            successes: s.successes,
            success_rate: s.success_rate,
            rpl_mean: s.rpl_mean,
            rpl_sd: s.rpl_sd,
            anomalies: s.mode_switches.anomalies,
            reacquired: s.mode_switches.reacquired,
            lost_causes: s.lost_causes,
            lost_causes_unrecovered: s.lost_causes_unrecovered,
            outcomes: outcomes.into_iter().collect(),
            e2e_ms_p50: s.e2e_ms_p50,
            run_dir: s.run_dir.clone(),
            failure: s.failure.clone(),
        }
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
            column: scenario.into(),
            sweep_key: None,
            sweep_value: None,
            max_steps: 0,
            episodes: 0,
            successes: 0,
            success_rate: 0.0,
            rpl_mean: None,
            rpl_sd: None,
            anomalies: 0,
            reacquired: 0,
            lost_causes: Default::default(),
            lost_causes_unrecovered: Default::default(),
            outcomes: Vec::new(),
            e2e_ms_p50: 0.0,
            run_dir: run_dir.into(),
            failure: Some(why),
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

/// The markdown tables: SR and RPL per agent (rows) and scenario (columns), then the anomalies
/// and how the episodes ended.
pub fn render_markdown(cells: &[EvalCell]) -> String {
    let mut agents: Vec<&str> = Vec::new();
    let mut scenarios: Vec<&str> = Vec::new();
    for c in cells {
        if !agents.contains(&c.agent.as_str()) {
            agents.push(&c.agent);
        }
        if !scenarios.contains(&c.column.as_str()) {
            scenarios.push(&c.column);
        }
    }
    let find = |a: &str, s: &str| cells.iter().find(|c| c.agent == a && c.column == s);
    let mut out = String::new();
    let header = |out: &mut String, first: &str| {
        let _ = write!(out, "| {first} |");
        for s in &scenarios {
            let _ = write!(out, " {s} |");
        }
        let _ = write!(out, "\n|---|");
        for _ in &scenarios {
            let _ = write!(out, "---:|");
        }
        out.push('\n');
    };
    let table = |out: &mut String, title: &str, f: &dyn Fn(&EvalCell) -> String| {
        let _ = writeln!(out, "{title}\n");
        header(out, "agent");
        for a in &agents {
            let _ = write!(out, "| {a} |");
            for s in &scenarios {
                let v = find(a, s).map(f).unwrap_or_else(|| "-".into());
                let _ = write!(out, " {v} |");
            }
            out.push('\n');
        }
        out.push('\n');
    };
    table(&mut out, "Success rate (successes / episodes):", &|c| {
        if c.failure.is_some() {
            "run failed".into()
        } else {
            format!(
                "{:.0} % ({}/{})",
                100.0 * c.success_rate,
                c.successes,
                c.episodes
            )
        }
    });
    table(
        &mut out,
        "Relative path length of the successful episodes (mean ± SD):",
        &rpl,
    );
    table(
        &mut out,
        "Anomalies after which truth saw the target tracked again (reacquired / anomalies):",
        &|c| format!("{}/{}", c.reacquired, c.anomalies),
    );
    let shares = |l: &crate::lost::LostCauses| match l.percentages() {
        Some(p) => format!("{:.0} / {:.0} / {:.0} / {:.0}", p[0], p[1], p[2], p[3]),
        None => "- / - / - / -".to_string(),
    };
    table(
        &mut out,
        "Why the target was not tracked (% of untracked frames: hidden / look-alike / off-centre / out of view):",
        &|c| shares(&c.lost_causes),
    );
    table(
        &mut out,
        "The same after the anomalies never recovered:",
        &|c| shares(&c.lost_causes_unrecovered),
    );
    table(&mut out, "How the episodes ended:", &|c| {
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
            column: scenario.into(),
            sweep_key: None,
            sweep_value: None,
            max_steps: 0,
            episodes: 4,
            successes,
            success_rate: successes as f64 / 4.0,
            rpl_mean: rpl,
            rpl_sd: rpl.map(|_| 0.25),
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
        }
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
