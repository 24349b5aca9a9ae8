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

/// Heights of the points of a look-alike's body tested for "in view", metres (feet, legs,
/// shirt, head).
const LOOK_ALIKE_HEIGHTS_M: [f32; 4] = [0.15, 0.9, 1.1, 1.65];
/// Horizontal offsets of those points from its centre, metres (a body's half width).
const LOOK_ALIKE_OFFSETS_M: [(f32, f32); 5] = [
    (0.0, 0.0),
    (0.25, 0.0),
    (-0.25, 0.0),
    (0.0, 0.25),
    (0.0, -0.25),
];

/// Perception (SFC) quality on simulator frames labelled by truth, per scenario.
#[derive(clap::Parser)]
struct Args {
    /// Similarity threshold (default: the stage's default).
    #[arg(long)]
    threshold: Option<f32>,
    /// Sample every N-th pixel in x and y (default: the stage's default).
    #[arg(long)]
    pixel_step: Option<usize>,
    /// Scenario files.
    #[arg(required = true)]
    scenarios: Vec<String>,
}

fn main() {
    let args = <Args as clap::Parser>::parse();
    let (threshold, pixel_step, paths) = (args.threshold, args.pixel_step, args.scenarios);
    println!(
        "threshold {}\n",
        threshold
            .map(|t| t.to_string())
            .unwrap_or_else(|| "default".into())
    );
    println!(
        "| scenario | frames | visible, no look-alike within 4 blocks: arg-max on target | \
         occluded: all-zero map | visible, no look-alike in view: arg-max on target | \
         occluded, no look-alike in view: all-zero map | clear misses: all-zero / elsewhere | \
         look-alike block value p50 (n) |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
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
        if let Some(p) = pixel_step {
            cfg.pixel_step = p;
        }
        let mut engine = match SimilarityEngine::new(cfg) {
            Ok(e) => e,
            Err(e) => {
                eprintln!("cel-eval-sfc: perception configuration: {e}");
                std::process::exit(2);
            }
        };
        let (w, h) = (scenario.uav.image_width, scenario.uav.image_height);
        let mut frame = vec![0u8; (w * h * 3) as usize];
        let mut templates: Box<Templates> = Message::boxed_zeroed();
        let (mut clear, mut clear_hit, mut occluded, mut occluded_zero, mut frames) =
            (0, 0, 0, 0, 0);
        let mut distractor_values = Vec::new();
        let mut occluded_max: Vec<f32> = Vec::new();
        // Misses among clear frames: the map all zero (the target under the threshold), or
        // the arg-max elsewhere; and the best raw score within one block of the target.
        let (mut miss_zero, mut miss_elsewhere) = (0usize, 0usize);
        // The same two tests on frames with no distractor in view at all.
        let (mut alone, mut alone_hit, mut alone_occ, mut alone_occ_zero) = (0, 0, 0, 0);
        let mut clear_raw: Vec<f32> = Vec::new();
        let mut values = [0.0f32; GRID_CELLS];
        let mut best = [0u8; GRID_CELLS];
        for seed in 0..3u64 {
            let mut sim = Simulation::new(&scenario, 100 + seed);
            sim.templates(&mut templates, 48);
            if let Err(e) = engine.set_templates(&templates) {
                eprintln!("cel-eval-sfc: {}: templates: {e}", scenario.name);
                std::process::exit(1);
            }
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
                        // A look-alike's value at its centre point (1.1 m), for the band
                        // statistics.
                        for d in &sim.distractors {
                            if let Some((c, r)) =
                                world_to_pixel(&sim.uav, &sim.camera, [d.x, d.y, 1.1])
                                    .and_then(|(u, v)| pixel_to_block(u, v, w, h))
                            {
                                distractor_values.push(values[r * GRID + c]);
                            }
                        }
                        // "In view" and "near": every block that any point of a look-alike's
                        // body falls in (feet to head, a body's width either side), so one
                        // cut by the image edge counts (docs/perception-eval.md).
                        let mut dblocks: Vec<(usize, usize)> = Vec::new();
                        for d in &sim.distractors {
                            for z in LOOK_ALIKE_HEIGHTS_M {
                                for (dx, dy) in LOOK_ALIKE_OFFSETS_M {
                                    let p = [d.x + dx, d.y + dy, z];
                                    if let Some(b) = world_to_pixel(&sim.uav, &sim.camera, p)
                                        .and_then(|(u, v)| pixel_to_block(u, v, w, h))
                                    {
                                        if !dblocks.contains(&b) {
                                            dblocks.push(b);
                                        }
                                    }
                                }
                            }
                        }
                        if let Some((tc, tr)) = t.block {
                            if t.visible_fraction >= 0.99 {
                                let near = dblocks
                                    .iter()
                                    .any(|&(c, r)| c.abs_diff(tc) <= 4 && r.abs_diff(tr) <= 4);
                                let arg = (0..GRID_CELLS)
                                    .max_by(|&a, &b| values[a].total_cmp(&values[b]))
                                    .unwrap_or(0);
                                let hit = values[arg] > 0.0
                                    && (arg % GRID).abs_diff(tc) <= 1
                                    && (arg / GRID).abs_diff(tr) <= 1;
                                if dblocks.is_empty() {
                                    alone += 1;
                                    alone_hit += hit as usize;
                                }
                                if !near {
                                    clear += 1;
                                    if hit {
                                        clear_hit += 1;
                                    } else if values[arg] == 0.0 {
                                        miss_zero += 1;
                                    } else {
                                        miss_elsewhere += 1;
                                    }
                                    let raw = engine.raw_values();
                                    let mut near_raw = 0.0f32;
                                    for r in tr.saturating_sub(1)..(tr + 2).min(GRID) {
                                        for c in tc.saturating_sub(1)..(tc + 2).min(GRID) {
                                            near_raw = near_raw.max(raw[r * GRID + c]);
                                        }
                                    }
                                    clear_raw.push(near_raw);
                                }
                            }
                        }
                        if t.in_image && t.visible_fraction == 0.0 {
                            occluded_max.push(values.iter().cloned().fold(0.0f32, f32::max));
                            occluded += 1;
                            let zero = values.iter().all(|v| *v == 0.0);
                            if zero {
                                occluded_zero += 1;
                            }
                            if dblocks.is_empty() {
                                alone_occ += 1;
                                alone_occ_zero += zero as usize;
                            }
                        }
                    }
                }
                let a = oracle_action(&sim);
                sim.apply(a);
            }
        }
        let pct = |a: usize, b: usize| match cel_benches::share(a as u64, b as u64) {
            s if b == 0 => s,
            s => format!("{s} ({a}/{b})"),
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
        clear_raw.sort_by(|a, b| a.total_cmp(b));
        if !clear_raw.is_empty() {
            eprintln!(
                "{}: clear misses: {miss_zero} all-zero map, {miss_elsewhere} arg-max elsewhere; \
                 best raw score at the target p10 {:.3} p50 {:.3}",
                scenario.name,
                clear_raw[clear_raw.len() / 10],
                clear_raw[clear_raw.len() / 2],
            );
        }
        println!(
            "| {} | {frames} | {} | {} | {} | {} | {miss_zero} / {miss_elsewhere} | {} ({}) |",
            scenario.name,
            pct(clear_hit, clear),
            pct(occluded_zero, occluded),
            pct(alone_hit, alone),
            pct(alone_occ_zero, alone_occ),
            med(&mut distractor_values),
            distractor_values.len(),
        );
    }
}
