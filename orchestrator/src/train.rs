//! `cel train`: the whole multi-process pipeline in lockstep with the policy stage in train
//! mode, and the training curve as a picture.

use crate::pipeline::Pipeline;
use shared_types::StageId;
use std::path::PathBuf;

/// One row of the policy's training.csv.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurvePoint {
    pub episode: f64,
    pub reward: f64,
    pub average: f64,
}

/// Reads the (episode, episode_reward, avg_reward_1000) columns of training.csv.
pub fn read_curve(csv: &str) -> Vec<CurvePoint> {
    let mut lines = csv.lines();
    let Some(header) = lines.next() else {
        return Vec::new();
    };
    let cols: Vec<&str> = header.split(',').collect();
    let find = |name: &str| cols.iter().position(|c| *c == name);
    let (Some(e), Some(r), Some(a)) = (
        find("episode"),
        find("episode_reward"),
        find("avg_reward_1000"),
    ) else {
        return Vec::new();
    };
    lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some(CurvePoint {
                episode: f.get(e)?.parse().ok()?,
                reward: f.get(r)?.parse().ok()?,
                average: f.get(a)?.parse().ok()?,
            })
        })
        .collect()
}

/// The training curve as a chart: episode reward (thin) and the average over the last 1000
/// episodes (thick), as the paper plots it (Fig. 4).
pub fn curve_chart(points: &[CurvePoint], title: &str) -> crate::plot::Chart {
    let line = |label: &str, colour, stroke, f: &dyn Fn(&CurvePoint) -> f64| crate::plot::Series {
        label: label.into(),
        points: points.iter().map(|p| (p.episode, f(p), None)).collect(),
        colour,
        stroke,
        marks: false,
    };
    crate::plot::Chart {
        title: title.into(),
        x_label: "episode".into(),
        y_label: "episode reward".into(),
        series: vec![
            line("episode reward", (155, 184, 216), 1, &|p| p.reward),
            line(
                "average of the last 1000 episodes",
                (31, 78, 140),
                3,
                &|p| p.average,
            ),
        ],
        y_range: None,
    }
}

/// The training curve as SVG (`cel train`'s training.svg).
pub fn curve_svg(points: &[CurvePoint], title: &str) -> Result<String, String> {
    crate::plot::svg(&curve_chart(points, title))
}

/// Several agents' training curves in one chart, as the paper's Fig. 4: the average episode
/// reward over the last 1000 episodes against episodes, a line per agent.
pub fn curves_chart(curves: &[(String, Vec<CurvePoint>)]) -> crate::plot::Chart {
    crate::plot::Chart {
        title: "Training: average episode reward over the last 1000 episodes".into(),
        x_label: "episode".into(),
        y_label: "average episode reward".into(),
        series: curves
            .iter()
            .enumerate()
            .map(|(i, (label, points))| crate::plot::Series {
                label: label.clone(),
                points: points
                    .iter()
                    .map(|p| (p.episode, p.average, None))
                    .collect(),
                colour: crate::plot::PALETTE[i % crate::plot::PALETTE.len()],
                stroke: 2,
                marks: false,
            })
            .collect(),
        y_range: None,
    }
}

/// How `cel train` turns an agent's pipeline into its training run.
#[derive(Debug, Clone, Default)]
pub struct TrainingSetup {
    /// Where the policy writes its weights, checkpoints and training.csv.
    pub out_dir: PathBuf,
    /// Weights to start from; none: a fresh network.
    pub resume: Option<PathBuf>,
    /// Store every transition in the replay buffer, rule-decided ones too (no COF).
    pub store_all: bool,
    /// Training settings of the policy (`[stages.policy.config.train]`), KEY = VALUE.
    pub settings: Vec<(String, toml::Value)>,
    /// The number in training.csv of the run's first episode (a run that goes on from a
    /// checkpoint: the episodes done).
    pub first_episode: u32,
}

/// The training policy's hang limits, at least (input deadline and heartbeat timeout), ms.
pub const TRAIN_POLICY_DEADLINE_MS: u64 = 15_000;

/// Rewrites the stages' configurations for training: the simulator computes its reference
/// actions (guided exploration reads them; docs/policy.md), the policy runs in train mode,
/// writes into `out_dir`, starts from `resume` (absolute) or from a fresh network, and takes
/// `store_all` and the settings into its `train` table. Fails if there is no policy stage.
pub fn training_pipeline(pipeline: &mut Pipeline, setup: &TrainingSetup) -> Result<(), String> {
    if let Some(sim) = pipeline
        .stages
        .iter_mut()
        .find(|s| s.role == StageId::Simulator)
    {
        sim.config
            .insert("reference_actions".into(), toml::Value::Boolean(true));
    }
    let Some(policy) = pipeline
        .stages
        .iter_mut()
        .find(|s| s.role == StageId::Policy)
    else {
        return Err("the pipeline has no policy stage".into());
    };
    // A training policy holds an input while it writes a checkpoint (about 0.6 s with a replay
    // buffer of 50,000 transitions): the pipeline's default deadline (1 s) took that for a
    // hang and killed it (2026-12-24).
    policy.input_deadline_ms = policy.input_deadline_ms.max(TRAIN_POLICY_DEADLINE_MS);
    policy.heartbeat_timeout_ms = policy.heartbeat_timeout_ms.max(TRAIN_POLICY_DEADLINE_MS);
    let config = &mut policy.config;
    config.insert("mode".into(), toml::Value::String("train".into()));
    config.insert(
        "out_dir".into(),
        toml::Value::String(setup.out_dir.display().to_string()),
    );
    if setup.first_episode > 0 {
        config.insert(
            "first_episode".into(),
            toml::Value::Integer(i64::from(setup.first_episode)),
        );
    }
    match &setup.resume {
        Some(r) => {
            let abs = r.canonicalize().unwrap_or_else(|_| r.clone());
            config.insert(
                "weights".into(),
                toml::Value::String(abs.display().to_string()),
            );
        }
        None => {
            config.remove("weights");
        }
    }
    let mut train = config
        .get("train")
        .and_then(|v| v.as_table().cloned())
        .unwrap_or_default();
    if setup.store_all {
        train.insert("store_all".into(), toml::Value::Boolean(true));
    }
    for (k, v) in &setup.settings {
        train.insert(k.clone(), v.clone());
    }
    if !train.is_empty() {
        config.insert("train".into(), toml::Value::Table(train));
    }
    Ok(())
}

/// What `cel train` was asked, kept in the run directory (`train.json`) so that
/// `cel train --continue DIR` goes on with the same pipeline, scenarios, seeds and settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainManifest {
    pub format: u32,
    /// The pipeline file, absolute.
    pub pipeline: PathBuf,
    /// The training scenarios, absolute; episode i runs the (i mod n)-th.
    pub scenarios: Vec<PathBuf>,
    /// Episodes asked for in all (a continued run may raise it).
    pub episodes: u32,
    /// Episode i's seed is `seed + i`.
    pub seed: u64,
    pub max_steps: u32,
    /// `--train-set` KEY=VALUE, in order (a continued run appends its own).
    pub train_set: Vec<String>,
    pub store_all: bool,
    /// The weights the run started from, absolute; none: a fresh network.
    pub resume: Option<PathBuf>,
}

/// The counters the policy writes beside its training checkpoint, in the run's `training/`
/// (`cel_policy::checkpoint::LATEST_SUMMARY`; the episodes it holds decide where a continued
/// run begins).
pub const CHECKPOINT_SUMMARY: &str = "trainer-latest.json";

/// The manifest's name in a training run's directory.
pub const MANIFEST: &str = "train.json";
pub const MANIFEST_FORMAT: u32 = 1;

impl TrainManifest {
    /// The scenarios of a run that begins at episode `first`: the same rotation as if the
    /// run had never stopped.
    pub fn scenarios_from(&self, first: u32) -> Vec<PathBuf> {
        let n = self.scenarios.len().max(1);
        let k = first as usize % n;
        self.scenarios[k..]
            .iter()
            .chain(&self.scenarios[..k])
            .cloned()
            .collect()
    }
}

/// training.csv with only its header and the rows of episodes below `episodes` (the episodes
/// a checkpoint holds; rows written after it belong to episodes the continued run repeats).
/// Also returns how many rows it kept.
pub fn csv_up_to(csv: &str, episodes: u32) -> (String, u32) {
    let mut lines = csv.lines();
    let Some(header) = lines.next() else {
        return (String::new(), 0);
    };
    let col = header.split(',').position(|c| c == "episode").unwrap_or(0);
    let mut out = format!("{header}\n");
    let mut kept = 0;
    for l in lines {
        let e: Option<u32> = l.split(',').nth(col).and_then(|v| v.parse().ok());
        if e.is_some_and(|e| e < episodes) {
            out.push_str(l);
            out.push('\n');
            kept += 1;
        }
    }
    (out, kept)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pipeline(policy_config: &str) -> Pipeline {
        let text: String = StageId::PIPELINE
            .iter()
            .map(|r| format!("[stages.{}]\ncommand = \"/bin/sh\"\n", r.name()))
            .collect();
        Pipeline::parse(
            std::path::Path::new("p.toml"),
            &format!("{text}{policy_config}"),
        )
        .unwrap()
    }

    fn stage(p: &Pipeline, role: StageId) -> &toml::Table {
        &p.stages.iter().find(|s| s.role == role).unwrap().config
    }

    #[test]
    fn a_training_pipeline_asks_for_reference_actions_and_trains_the_policy() {
        let mut p = pipeline(
            "[stages.policy.config]\nweights = \"w.celq\"\n[stages.policy.config.train]\ngamma = 0.9\n",
        );
        let setup = TrainingSetup {
            out_dir: PathBuf::from("/tmp/out"),
            resume: None,
            store_all: true,
            settings: vec![("guide_start".into(), toml::Value::Float(0.5))],
            first_episode: 0,
        };
        training_pipeline(&mut p, &setup).unwrap();
        let sim = stage(&p, StageId::Simulator);
        assert_eq!(sim["reference_actions"], toml::Value::Boolean(true));
        let policy = p.stages.iter().find(|s| s.role == StageId::Policy).unwrap();
        assert!(
            policy.input_deadline_ms >= TRAIN_POLICY_DEADLINE_MS
                && policy.heartbeat_timeout_ms >= TRAIN_POLICY_DEADLINE_MS,
            "a checkpoint's write is no hang"
        );
        let policy = stage(&p, StageId::Policy);
        assert_eq!(policy["mode"].as_str(), Some("train"));
        assert_eq!(policy["out_dir"].as_str(), Some("/tmp/out"));
        // No resume: a fresh network, whatever the pipeline's weights.
        assert!(!policy.contains_key("weights"));
        let train = policy["train"].as_table().unwrap();
        assert_eq!(train["gamma"].as_float(), Some(0.9));
        assert_eq!(train["store_all"].as_bool(), Some(true));
        assert_eq!(train["guide_start"].as_float(), Some(0.5));
    }

    #[test]
    fn a_continued_run_keeps_the_scenario_rotation_and_the_rows_its_checkpoint_holds() {
        let m = TrainManifest {
            format: MANIFEST_FORMAT,
            pipeline: "p.toml".into(),
            scenarios: vec!["a".into(), "b".into(), "c".into()],
            episodes: 10,
            seed: 1000,
            max_steps: 0,
            train_set: vec![],
            store_all: false,
            resume: None,
        };
        let names = |v: Vec<PathBuf>| {
            v.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
        };
        assert_eq!(names(m.scenarios_from(0)), ["a", "b", "c"]);
        assert_eq!(names(m.scenarios_from(4)), ["b", "c", "a"]);
        let csv = "episode,steps,x\n0,10,1\n1,10,2\n2,10,3\n3,9,4\n";
        let (kept, n) = csv_up_to(csv, 2);
        assert_eq!(kept, "episode,steps,x\n0,10,1\n1,10,2\n");
        assert_eq!(n, 2);
        assert_eq!(csv_up_to("", 2), (String::new(), 0));
    }

    #[test]
    fn a_training_pipeline_resumes_from_given_weights_and_needs_a_policy() {
        let mut p = pipeline("");
        let setup = TrainingSetup {
            resume: Some(PathBuf::from("/nonexistent/w.celq")),
            ..TrainingSetup::default()
        };
        training_pipeline(&mut p, &setup).unwrap();
        let policy = stage(&p, StageId::Policy);
        assert_eq!(policy["weights"].as_str(), Some("/nonexistent/w.celq"));
        assert!(!policy.contains_key("train"));
        p.stages.retain(|s| s.role != StageId::Policy);
        assert!(training_pipeline(&mut p, &setup).is_err());
    }

    #[test]
    fn the_curve_is_read_from_the_policys_csv() {
        let csv = "episode,steps,episode_reward,avg_reward_1000,epsilon\n0,10,1.5,1.5,0.9\n1,12,2.5,2.0,0.8\nbad line\n";
        let c = read_curve(csv);
        assert_eq!(c.len(), 2);
        assert_eq!(
            c[1],
            CurvePoint {
                episode: 1.0,
                reward: 2.5,
                average: 2.0
            }
        );
        let svg = curve_svg(&c, "CEL(Rules) <test>").expect("svg");
        assert!(svg.starts_with("<svg") && svg.contains("&lt;test&gt;"));
        assert!(svg.contains("average of the last 1000 episodes"));
        let chart = curve_chart(&c, "t");
        assert_eq!(chart.series.len(), 2);
        assert_eq!(
            chart.series[1].points,
            vec![(0.0, 1.5, None), (1.0, 2.0, None)]
        );
        let both = curves_chart(&[("CEL(Rules)".into(), c.clone()), ("EL(EA)".into(), c)]);
        assert_eq!(both.series.len(), 2);
        assert_eq!(both.series[1].label, "EL(EA)");
    }
}
