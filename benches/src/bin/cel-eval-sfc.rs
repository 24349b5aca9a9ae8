//! Perception (SFC) quality on simulator frames labelled by truth, per scenario:
//! - target visible, no distractor within 4 blocks: share of frames whose arg-max block holds
//!   the target (within one block);
//! - target fully occluded: share of all-zero maps;
//! - the map value at distractors' blocks, for the calibration of the similarity levels.
//!
//!     cargo run --release -p cel-benches --bin cel-eval-sfc -- scenarios/test-1.toml ...
//!
//! The UAV is flown by the truth-steered reference controller so the target stays in view.

use cel_perception::{PerceptionConfig, SimilarityEngine};
use cel_simulator::oracle::oracle_action;
use cel_simulator::{Scenario, Simulation};
use shared_types::geometry::{pixel_to_block, world_to_pixel};
use shared_types::*;

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    // --threshold X: the similarity threshold to evaluate (default: the stage's default).
    let mut threshold = None;
    if let Some(i) = args.iter().position(|a| a == "--threshold") {
        threshold = args.get(i + 1).and_then(|v| v.parse::<f32>().ok());
        args.drain(i..(i + 2).min(args.len()));
    }
    let paths = args;
    if paths.is_empty() {
        eprintln!("usage: cel-eval-sfc SCENARIO.toml [...]");
        std::process::exit(2);
    }
    println!(
        "threshold {}\n",
        threshold
            .map(|t| t.to_string())
            .unwrap_or_else(|| "default".into())
    );
    println!("| scenario | frames | visible, clear: arg-max on target | occluded: all-zero map | distractor block value p50 (n) | target block value p50 |");
    println!("|---|---:|---:|---:|---:|---:|");
    for p in paths {
        let scenario = match Scenario::load(std::path::Path::new(&p), &[]) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("{e}");
                std::process::exit(2);
            }
        };
        let mut cfg = PerceptionConfig::default();
        if let Some(t) = threshold {
            cfg.threshold = t;
        }
        let mut engine = SimilarityEngine::new(cfg).expect("perception config");
        let (w, h) = (scenario.uav.image_width, scenario.uav.image_height);
        let mut frame = vec![0u8; (w * h * 3) as usize];
        let mut templates: Box<Templates> = boxed();
        let (mut clear, mut clear_hit, mut occluded, mut occluded_zero, mut frames) =
            (0, 0, 0, 0, 0);
        let mut distractor_values = Vec::new();
        let mut target_values = Vec::new();
        let mut occluded_max: Vec<f32> = Vec::new();
        let mut values = [0.0f32; GRID_CELLS];
        let mut best = [0u8; GRID_CELLS];
        for seed in 0..3u64 {
            let mut sim = Simulation::new(&scenario, 100 + seed);
            sim.templates(&mut templates, 48);
            engine.set_templates(&templates).expect("templates");
            while sim.status == episode_status::RUNNING && sim.step < 900 {
                if sim.step.is_multiple_of(3) {
                    sim.render(&mut frame, (w * 3) as usize);
                    if engine
                        .compute(
                            &frame,
                            w as usize,
                            h as usize,
                            (w * 3) as usize,
                            &mut values,
                            &mut best,
                        )
                        .is_ok()
                    {
                        frames += 1;
                        let t = *sim.truth();
                        let dblocks: Vec<(usize, usize)> = sim
                            .distractors
                            .iter()
                            .filter_map(|d| world_to_pixel(&sim.uav, &sim.camera, [d.x, d.y, 1.1]))
                            .filter_map(|(u, v)| pixel_to_block(u, v, w, h))
                            .collect();
                        for &(c, r) in &dblocks {
                            distractor_values.push(values[r * GRID + c]);
                        }
                        if let Some((tc, tr)) = t.block {
                            if t.visible_fraction >= 0.99 {
                                target_values.push(values[tr * GRID + tc]);
                                let near = dblocks
                                    .iter()
                                    .any(|&(c, r)| c.abs_diff(tc) <= 4 && r.abs_diff(tr) <= 4);
                                if !near {
                                    clear += 1;
                                    let arg = (0..GRID_CELLS)
                                        .max_by(|&a, &b| values[a].total_cmp(&values[b]))
                                        .unwrap_or(0);
                                    let (ac, ar) = (arg % GRID, arg / GRID);
                                    if values[arg] > 0.0
                                        && ac.abs_diff(tc) <= 1
                                        && ar.abs_diff(tr) <= 1
                                    {
                                        clear_hit += 1;
                                    }
                                }
                            }
                        }
                        if t.in_image && t.visible_fraction == 0.0 {
                            occluded_max.push(values.iter().cloned().fold(0.0f32, f32::max));
                            occluded += 1;
                            if values.iter().all(|v| *v == 0.0) {
                                occluded_zero += 1;
                            }
                        }
                    }
                }
                let a = oracle_action(&sim);
                sim.apply(a);
            }
        }
        let pct = |a: usize, b: usize| {
            if b == 0 {
                "n/a".to_string()
            } else {
                format!("{:.1} % ({a}/{b})", 100.0 * a as f64 / b as f64)
            }
        };
        let med = |v: &mut Vec<f32>| {
            v.sort_by(|a, b| a.total_cmp(b));
            v.get(v.len() / 2)
                .map(|x| format!("{x:.3}"))
                .unwrap_or_else(|| "n/a".into())
        };
        let mut om = occluded_max.clone();
        om.sort_by(|a, b| a.total_cmp(b));
        if !om.is_empty() {
            eprintln!(
                "{}: occluded-frame map maximum p10 {:.3} p50 {:.3} p90 {:.3}",
                scenario.name,
                om[om.len() / 10],
                om[om.len() / 2],
                om[om.len() * 9 / 10]
            );
        }
        println!(
            "| {} | {frames} | {} | {} | {} ({}) | {} |",
            scenario.name,
            pct(clear_hit, clear),
            pct(occluded_zero, occluded),
            med(&mut distractor_values),
            distractor_values.len(),
            med(&mut target_values)
        );
    }
}

fn boxed<T: Message>() -> Box<T> {
    let layout = std::alloc::Layout::new::<T>();
    // SAFETY: contract messages are plain data (see `Message`): all-zero bytes are a valid
    // value; the pointer comes from the global allocator with T's layout.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout) as *mut T;
        assert!(!p.is_null(), "out of memory");
        Box::from_raw(p)
    }
}
