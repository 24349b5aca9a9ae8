//! What a scenario allows (issue 13, "scenarios that a seeing agent can win"): per scenario,
//! the success rate of two truth-steered controllers that bound what an agent can reach.
//!
//!     cargo run --release -p cel-evaluation --bin cel-eval-bounds -- scenarios/*.toml
//!
//! - `sees-through`: `reference_action`, truth every frame, through occluders (the guide of
//!   guided training): the worlds' upper bound.
//! - `predicts`: `PredictiveBound`, truth only while the target is truly visible, then its own
//!   constant-velocity prediction for `--horizon` seconds, then held: what an agent that sees
//!   only the camera could reach with a perfect detector and a simple prediction. A scenario it
//!   fails often is one where the target stays hidden longer than anything can infer.
//!
//! No frame is rendered (truth needs none), so a scenario of 10 episodes takes about a second.
//! Per scenario the table gives SR, the episodes' longest hidden stretch (frames in which the
//! target is in the image but hidden, and in which it is outside the image while no
//! controller could see it: visible fraction below the threshold), and how the failures
//! ended.

use cel_simulator::oracle::{reference_action, PredictiveBound};
use cel_simulator::{Scenario, Simulation};
use clap::Parser;
use shared_types::episode_status;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    about = "Upper bounds per scenario: SR of a controller that sees through occluders and of one that only predicts while the target is hidden",
    long_about = "Upper bounds per scenario (docs/scenarios.md, \"What a seeing agent can win\"): for \
                  every scenario, `--seeds` episodes flown by the truth-steered reference controller \
                  (sees through occluders) and by the predictive bound (truth while the target is \
                  visible, then its own constant-velocity prediction). Prints a markdown table of SR, \
                  the longest hidden stretch and the failures' causes."
)]
struct Args {
    /// Scenario files (TOML), e.g. scenarios/*.toml.
    #[arg(required = true, value_name = "SCENARIO.toml")]
    scenarios: Vec<PathBuf>,
    /// Override scenario keys for every scenario (`--set occlusion_ratio=0.7`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Episodes per scenario (seeds `--first-seed`, `--first-seed` + 1, ...).
    #[arg(long, default_value_t = 20)]
    seeds: u64,
    /// Simulator seed of the first episode (`cel eval` uses 1).
    #[arg(long, default_value_t = 1)]
    first_seed: u64,
    /// How long the prediction follows the last visible velocity before it holds, seconds.
    #[arg(long, default_value_t = 4.0)]
    horizon: f32,
    /// While the target is hidden, the predictive bound climbs towards this altitude (metres).
    #[arg(long)]
    climb_to: Option<f32>,
}

#[derive(Default)]
struct Tally {
    episodes: u32,
    successes: u32,
    outcomes: BTreeMap<&'static str, u32>,
    longest_hidden: Vec<u32>,
}

impl Tally {
    fn row(&self) -> String {
        let mut h = self.longest_hidden.clone();
        h.sort_unstable();
        let med = h.get(h.len().saturating_sub(1) / 2).copied().unwrap_or(0);
        let max = h.last().copied().unwrap_or(0);
        let fails: Vec<String> = self
            .outcomes
            .iter()
            .filter(|(k, _)| **k != "success")
            .map(|(k, n)| format!("{n} {k}"))
            .collect();
        format!(
            "{}/{} | {} / {} | {}",
            self.successes,
            self.episodes,
            med,
            max,
            if fails.is_empty() {
                "-".into()
            } else {
                fails.join(", ")
            }
        )
    }
}

fn outcome(status: u32) -> &'static str {
    match status {
        episode_status::SUCCESS => "success",
        episode_status::FAILED_TARGET_LOST => "target lost",
        episode_status::FAILED_OUT_OF_BOUNDS => "out of bounds",
        episode_status::FAILED_STEP_LIMIT => "step limit",
        _ => "other",
    }
}

fn episode(
    scenario: &Scenario,
    seed: u64,
    mut policy: impl FnMut(&Simulation) -> Option<shared_types::FlightAction>,
) -> (u32, u32) {
    let mut sim = Simulation::new(scenario, seed);
    let (mut run, mut longest) = (0u32, 0u32);
    while sim.status == episode_status::RUNNING {
        let a = policy(&sim);
        sim.apply(a);
        if sim.truth().visible_fraction < scenario.episode.visible_threshold {
            run += 1;
            longest = longest.max(run);
        } else {
            run = 0;
        }
    }
    (sim.status, longest)
}

fn main() -> ExitCode {
    let args = Args::parse();
    cel_evaluation::finish("cel-eval-bounds", run(&args))
}

fn run(args: &Args) -> Result<(), String> {
    let mut scenarios = Vec::new();
    for path in &args.scenarios {
        scenarios.push(Scenario::load(path, &args.set).map_err(|e| e.to_string())?);
    }
    println!(
        "| scenario | sees through: SR | longest unseen stretch, median / max (frames) | failures | predicts ({} s): SR | longest unseen stretch | failures |",
        args.horizon
    );
    println!("|---|---:|---:|---|---:|---:|---|");
    for (path, scenario) in args.scenarios.iter().zip(&scenarios) {
        let (mut through, mut predicts) = (Tally::default(), Tally::default());
        for seed in args.first_seed..args.first_seed + args.seeds {
            let (s, h) = episode(scenario, seed, reference_action);
            through.episodes += 1;
            through.successes += (s == episode_status::SUCCESS) as u32;
            *through.outcomes.entry(outcome(s)).or_default() += 1;
            through.longest_hidden.push(h);
            let mut bound = PredictiveBound::new(args.horizon, args.climb_to);
            let (s, h) = episode(scenario, seed, |sim| bound.action(sim));
            predicts.episodes += 1;
            predicts.successes += (s == episode_status::SUCCESS) as u32;
            *predicts.outcomes.entry(outcome(s)).or_default() += 1;
            predicts.longest_hidden.push(h);
        }
        println!(
            "| {} | {} | {} |",
            path.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            through.row(),
            predicts.row()
        );
    }
    Ok(())
}
