//! Calibrates the simulator's distractor appearance against the perception stage's own score,
//! and checks that the distractor levels the simulator draws score in their bands.
//!
//! A distractor's similarity level is its look's SFC score relative to the target's under the
//! same view: on frames of scenarios/training-4.toml (the target alone, kept in view by the
//! reference controller) the target is rendered once as itself and once wearing the
//! look-alike's look (its shirt's hue turned, `hue_shifted_look`), and the ratio of the two
//! raw scores at the target's block is taken.
//! - Default: the ratio per hue shift 0, 2.5, ..., 50 degrees (either direction), for
//!   `cel_simulator::looks::CALIBRATION_UP` / `CALIBRATION_DOWN` (`--direction 1` / `-1`);
//!   docs/scenarios.md records the tables.
//! - `--check-bands`: per level (normal 55-75 %, moderate 75-90 %, intense > 90 %), looks drawn
//!   the way the simulator draws them (a level uniform in the band, either direction, the
//!   shift `hue_shift_for(level)`), and the share of their frames whose ratio falls in the
//!   band.
//!
//!     cargo run --release -p cel-evaluation --bin cel-calibrate-distractors -- --pixel-step 2 --set background_exponent=0.5 [--check-bands]

use cel_perception::{PerceptionConfig, SimilarityEngine};
use cel_simulator::agents::Walker;
use cel_simulator::looks::{hue_shift_for, hue_shifted_look};
use cel_simulator::oracle::oracle_action;
use cel_simulator::rng::Rng;
use cel_simulator::scenario::{InterferenceLevel, ShirtPattern};
use cel_simulator::{Scenario, Simulation};
use shared_types::*;
use std::process::ExitCode;

/// Distractor similarity levels against the perception stage's own score.
///
/// By default the relative SFC score of a look-alike per hue shift (the calibration curves);
/// with --check-bands the share of drawn looks whose score lands in their level's band.
/// docs/scenarios.md, "Parameters" (distractor appearance and its calibration), holds the
/// tables.
#[derive(clap::Parser)]
struct Args {
    /// Check the simulator's level bands instead of measuring the hue-shift curve.
    #[arg(long)]
    check_bands: bool,
    /// The curve for one direction only: 1 turns the hue up, -1 down (default: both, seed by
    /// seed). Not with --check-bands, which draws directions as the simulator does.
    #[arg(long, allow_hyphen_values = true, conflicts_with = "check_bands")]
    direction: Option<f32>,
    /// Looks drawn per level with --check-bands.
    #[arg(long, default_value_t = 12)]
    looks: u32,
    /// Sample every N-th pixel in x and y (default: the stage's default; the pipelines use 2).
    #[arg(long)]
    pixel_step: Option<usize>,
    /// Perception configuration overrides, KEY=VALUE in TOML syntax (docs/perception.md).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

type Look = ([u8; 3], [u8; 3], ShirtPattern);

/// Ratios of the look's raw score to the target's at the target's block, on the frames of one
/// training-4 episode (seed `seed`; every 8th of 240 steps with the target fully visible).
fn ratios(
    engine: &mut SimilarityEngine,
    scenario: &Scenario,
    seed: u64,
    look: impl Fn(&Walker) -> Look,
) -> Result<Vec<f32>, String> {
    let (w, h) = (
        scenario.uav.image_width as usize,
        scenario.uav.image_height as usize,
    );
    let mut frame = vec![0u8; w * h * 3];
    let mut templates: Box<Templates> = Message::boxed_zeroed();
    let (mut values, mut best) = ([0.0f32; GRID_CELLS], [0u8; GRID_CELLS]);
    let mut sim = Simulation::new(scenario, seed);
    sim.templates(&mut templates, 48);
    engine
        .set_templates(&templates)
        .map_err(|e| format!("templates: {e}"))?;
    let own = (sim.target.shirt, sim.target.alt, sim.target.pattern);
    let look = look(&sim.target);
    let mut out = Vec::new();
    for _ in 0..240 {
        if sim.status != episode_status::RUNNING {
            break;
        }
        if sim.step.is_multiple_of(8) {
            if let Some((c, r)) = sim
                .truth()
                .block
                .filter(|_| sim.truth().visible_fraction > 0.99)
            {
                let mut score = |sim: &mut Simulation| {
                    sim.render(&mut frame, w * 3);
                    engine
                        .compute(&frame, w, h, w * 3, &mut values, &mut best)
                        .map(|_| engine.raw_values()[r * GRID + c])
                        .unwrap_or(0.0)
                };
                let s_target = score(&mut sim);
                (sim.target.shirt, sim.target.alt, sim.target.pattern) = look;
                let s_look = score(&mut sim);
                (sim.target.shirt, sim.target.alt, sim.target.pattern) = own;
                if s_target > 0.3 {
                    out.push((s_look / s_target).min(1.0));
                }
            }
        }
        let a = oracle_action(&sim);
        sim.apply(a);
    }
    Ok(out)
}

fn median(v: &mut [f32]) -> f32 {
    cel_evaluation::quantile(v, 0.5).unwrap_or(f32::NAN)
}

/// p10, p50 and p90 of `v` (NaN when it is empty).
fn quantiles(v: &mut [f32]) -> [f32; 3] {
    [0.1, 0.5, 0.9].map(|q| cel_evaluation::quantile(v, q).unwrap_or(f32::NAN))
}

fn run(args: &Args) -> Result<(), String> {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/training-4.toml");
    let scenario = Scenario::load(&path, &[]).map_err(|e| e.to_string())?;
    let mut cfg: PerceptionConfig =
        toml::from_str(&args.set.join("\n")).map_err(|e| format!("--set: {e}"))?;
    // Threshold 0: the raw score.
    cfg.threshold = 0.0;
    if let Some(p) = args.pixel_step {
        cfg.pixel_step = p;
    }
    let mut engine =
        SimilarityEngine::new(cfg).map_err(|e| format!("perception configuration: {e}"))?;
    if !args.check_bands {
        println!("| hue shift | relative score median / p10 / p90 | frames |\n|---:|---|---:|");
        for step in 0..=20 {
            let d = step as f32 * 2.5;
            let mut all = Vec::new();
            for seed in 0..4u64 {
                // Either way round: seeds 700 and 702 turn the hue up, 701 and 703 down.
                let sign = args.direction.map(f32::signum).unwrap_or(if seed % 2 == 0 {
                    1.0
                } else {
                    -1.0
                });
                all.extend(ratios(&mut engine, &scenario, 700 + seed, |t| {
                    hue_shifted_look(t, sign * d)
                })?);
            }
            if all.is_empty() {
                return Err(format!("shift {d}: no frame with the target fully visible"));
            }
            let [p10, m, p90] = quantiles(&mut all);
            println!("| {d:.1} | {m:.3} / {p10:.3} / {p90:.3} | {} |", all.len());
        }
        return Ok(());
    }
    println!(
        "| level | band | looks | frames | relative score p10 / p50 / p90 | frames in the band | \
         below / above | looks whose median is in the band |\n|---|---|---:|---:|---|---:|---:|---:|"
    );
    for level in [
        InterferenceLevel::Normal,
        InterferenceLevel::Moderate,
        InterferenceLevel::Intense,
    ] {
        let (lo, hi) = level.band();
        // The intense band's top is the target itself (a ratio of 1.0 is in it).
        let top = if hi >= 0.99 { 1.0 } else { hi };
        let mut rng = Rng::new(0x5eed ^ (lo * 100.0) as u64);
        let mut all = Vec::new();
        let mut looks_in = 0;
        for k in 0..args.looks {
            // As `Simulation::new` draws a look-alike: a level in the band, a direction.
            let l = rng.range(lo, hi);
            // `int` is inclusive: 0 or 1, as even or odd in `Simulation::new`.
            let sign = if rng.int(0, 1) == 0 { 1.0 } else { -1.0 };
            let d = hue_shift_for(l, sign);
            let mut one = ratios(&mut engine, &scenario, 800 + k as u64, |t| {
                hue_shifted_look(t, d)
            })?;
            let m = median(&mut one);
            looks_in += (m >= lo && m <= top) as u32;
            all.extend(one);
        }
        if all.is_empty() {
            return Err(format!("{level:?}: no frame with the target fully visible"));
        }
        let [p10, p50, p90] = quantiles(&mut all);
        let inside = all.iter().filter(|&&r| r >= lo && r <= top).count();
        let below = all.iter().filter(|&&r| r < lo).count();
        println!(
            "| {level:?} | {:.0}-{:.0} % | {} | {} | {:.3} / {:.3} / {:.3} | {} | {below} / {} | \
             {looks_in} of {} |",
            100.0 * lo,
            100.0 * hi,
            args.looks,
            all.len(),
            p10,
            p50,
            p90,
            cel_evaluation::share(inside as u64, all.len() as u64),
            all.len() - inside - below,
            args.looks,
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = <Args as clap::Parser>::parse();
    cel_evaluation::finish("cel-calibrate-distractors", run(&args))
}
