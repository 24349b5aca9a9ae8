//! Calibrates the simulator's distractor appearance against the perception stage's own score.
//! A distractor's similarity level is its look's SFC score relative to the target's under the
//! same view: on frames of scenarios/training-4.toml (the target alone, kept in view by the
//! reference controller) the target is rendered once as itself and once wearing the
//! distractor look for appearance blend b, and the ratio of the two scores at the target's
//! block is taken. The median ratio per blend goes into `cel_simulator::sim::CALIBRATION`;
//! docs/scenarios.md records the table.
//!
//!     cargo run --release -p cel-benches --bin cel-calibrate-distractors

use cel_perception::{PerceptionConfig, SimilarityEngine};
use cel_simulator::oracle::oracle_action;
use cel_simulator::sim::distractor_look;
use cel_simulator::{Scenario, Simulation};
use shared_types::*;

fn main() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/training-4.toml");
    let scenario = Scenario::load(&path, &[]).expect("training-4");
    // Threshold 0: the raw score.
    let cfg = PerceptionConfig {
        threshold: 0.0,
        ..PerceptionConfig::default()
    };
    let mut engine = SimilarityEngine::new(cfg).expect("config");
    let (w, h) = (
        scenario.uav.image_width as usize,
        scenario.uav.image_height as usize,
    );
    let mut frame = vec![0u8; w * h * 3];
    let layout = std::alloc::Layout::new::<Templates>();
    // SAFETY: Templates is plain data: zeroed memory is a valid value.
    let mut templates: Box<Templates> =
        unsafe { Box::from_raw(std::alloc::alloc_zeroed(layout) as *mut Templates) };
    let (mut values, mut best) = ([0.0f32; GRID_CELLS], [0u8; GRID_CELLS]);
    let others: [[u8; 3]; 4] = [[40, 160, 200], [230, 200, 60], [90, 90, 90], [60, 200, 90]];
    println!("| blend | median relative score | frames |\n|---:|---:|---:|");
    for step in 0..=10 {
        let b = step as f32 / 10.0;
        let mut ratios = Vec::new();
        for seed in 0..4u64 {
            let mut sim = Simulation::new(&scenario, 700 + seed);
            sim.templates(&mut templates, 48);
            engine.set_templates(&templates).expect("templates");
            let own = (sim.target.shirt, sim.target.alt, sim.target.pattern);
            let target = sim.target.clone();
            let look = distractor_look(&target, others[seed as usize % others.len()], b);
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
                                .map(|_| values[r * GRID + c])
                                .unwrap_or(0.0)
                        };
                        let s_target = score(&mut sim);
                        (sim.target.shirt, sim.target.alt, sim.target.pattern) = look;
                        let s_look = score(&mut sim);
                        (sim.target.shirt, sim.target.alt, sim.target.pattern) = own;
                        if s_target > 0.3 {
                            ratios.push((s_look / s_target).min(1.0));
                        }
                    }
                }
                let a = oracle_action(&sim);
                sim.apply(a);
            }
        }
        ratios.sort_by(|a, b| a.total_cmp(b));
        let med = ratios.get(ratios.len() / 2).copied().unwrap_or(f32::NAN);
        println!("| {b:.1} | {med:.3} | {} |", ratios.len());
    }
}
