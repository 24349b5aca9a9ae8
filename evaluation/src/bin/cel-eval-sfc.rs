//! Perception (SFC) quality on simulator frames labelled by truth, per scenario:
//! - target visible, no look-alike near (within 4 blocks) / none in view: share of frames whose
//!   arg-max block holds the target (within one block);
//! - target fully occluded: share of all-zero maps, with and without a look-alike in view;
//! - the map value at look-alikes' blocks, for the calibration of the similarity levels.
//!
//!     cargo run --release -p cel-evaluation --bin cel-eval-sfc -- --threshold 0.7 --pixel-step 2 scenarios/*.toml
//!
//! The frames and their truth by pixel are `cel_evaluation::sfc`'s (shared with
//! `cel-explain-sfc`).

use cel_evaluation::quantile;
use cel_evaluation::sfc::{self, SfcArgs};
use shared_types::geometry::{pixel_to_block, world_to_pixel};
use shared_types::GRID;
use std::process::ExitCode;

/// Perception (SFC) quality on simulator frames labelled by truth (per pixel), per scenario.
///
/// For every scenario, arg-max on the target where it is visible (with and without a look-alike
/// near or in view), all-zero maps where it is occluded, and the map's values at look-alikes.
/// docs/perception-eval.md, "Result", holds the table.
#[derive(clap::Parser)]
struct Args {
    #[command(flatten)]
    sfc: SfcArgs,
}

/// The counts of one scenario.
#[derive(Default)]
struct Tally {
    frames: usize,
    /// Visible, no look-alike near: frames, hits, misses by all-zero map / arg-max elsewhere.
    clear: usize,
    clear_hit: usize,
    miss_zero: usize,
    miss_elsewhere: usize,
    /// The best raw score within one block of the target in those frames.
    clear_raw: Vec<f32>,
    /// Visible, no look-alike in view.
    alone: usize,
    alone_hit: usize,
    /// Occluded: frames and all-zero maps, and the same with no look-alike in view.
    occluded: usize,
    occluded_zero: usize,
    alone_occ: usize,
    alone_occ_zero: usize,
    occluded_max: Vec<f32>,
    /// Partly visible (some pixels, under the visible share).
    partly: usize,
    look_alike_values: Vec<f32>,
}

fn run(args: &Args) -> Result<(), String> {
    let a = &args.sfc;
    // Every file is read before the first line of the table.
    let scenarios = a
        .scenarios
        .iter()
        .map(|p| sfc::load_scenario(p))
        .collect::<Result<Vec<_>, _>>()?;
    println!(
        "threshold {}, pixel step {}, {} seeds; visible: >= {:.0} % of the target's footprint \
         shows it; look-alike in view: any pixel shows one\n",
        a.threshold
            .map(|t| t.to_string())
            .unwrap_or_else(|| "default".into()),
        a.pixel_step
            .map(|t| t.to_string())
            .unwrap_or_else(|| "default".into()),
        a.seeds,
        100.0 * sfc::VISIBLE_SHARE,
    );
    println!(
        "| scenario | frames | visible, no look-alike within 4 blocks: arg-max on target | \
         occluded: all-zero map | visible, no look-alike in view: arg-max on target | \
         occluded, no look-alike in view: all-zero map | clear misses: all-zero / elsewhere | \
         look-alike block value p50 (n) |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    let mut engine = a.engine()?;
    for scenario in &scenarios {
        let mut t = Tally::default();
        sfc::for_each_frame(a, scenario, &mut engine, |f| {
            t.frames += 1;
            let (w, h) = (f.width as u32, f.height as u32);
            // A look-alike's value at its centre point (1.1 m), for the band statistics.
            for d in &f.sim.distractors {
                if let Some((c, r)) = world_to_pixel(&f.sim.uav, &f.sim.camera, [d.x, d.y, 1.1])
                    .and_then(|(u, v)| pixel_to_block(u, v, w, h))
                {
                    t.look_alike_values.push(f.values[r * GRID + c]);
                }
            }
            if f.target_visible() {
                let hit = f.arg_max_on_target();
                if !f.look_alike_in_view() {
                    t.alone += 1;
                    t.alone_hit += hit as usize;
                }
                if !f.look_alike_near() {
                    t.clear += 1;
                    if hit {
                        t.clear_hit += 1;
                    } else if f.arg_max().1 {
                        t.miss_zero += 1;
                    } else {
                        t.miss_elsewhere += 1;
                    }
                    t.clear_raw.push(f.raw_near_target());
                }
            } else if f.target_occluded() {
                let zero = f.values.iter().all(|v| *v == 0.0);
                t.occluded_max
                    .push(f.values.iter().cloned().fold(0.0f32, f32::max));
                t.occluded += 1;
                t.occluded_zero += zero as usize;
                if !f.look_alike_in_view() {
                    t.alone_occ += 1;
                    t.alone_occ_zero += zero as usize;
                }
            } else if f.target_pixels > 0 {
                t.partly += 1;
            }
        })?;
        let pct = |a: usize, b: usize| match cel_evaluation::share(a as u64, b as u64) {
            s if b == 0 => s,
            s => format!("{s} ({a}/{b})"),
        };
        let fmt = |x: Option<f32>| x.map_or("n/a".into(), |x| format!("{x:.3}"));
        if !t.occluded_max.is_empty() {
            eprintln!(
                "{}: occluded-frame map maximum p10 {} p50 {} p90 {}",
                scenario.name,
                fmt(quantile(&mut t.occluded_max, 0.1)),
                fmt(quantile(&mut t.occluded_max, 0.5)),
                fmt(quantile(&mut t.occluded_max, 0.9)),
            );
        }
        if !t.clear_raw.is_empty() {
            eprintln!(
                "{}: clear misses: {} all-zero map, {} arg-max elsewhere; best raw score at the \
                 target p10 {} p50 {}; {} partly visible frames (not counted)",
                scenario.name,
                t.miss_zero,
                t.miss_elsewhere,
                fmt(quantile(&mut t.clear_raw, 0.1)),
                fmt(quantile(&mut t.clear_raw, 0.5)),
                t.partly,
            );
        }
        let n = t.look_alike_values.len();
        println!(
            "| {} | {} | {} | {} | {} | {} | {} / {} | {} ({n}) |",
            scenario.name,
            t.frames,
            pct(t.clear_hit, t.clear),
            pct(t.occluded_zero, t.occluded),
            pct(t.alone_hit, t.alone),
            pct(t.alone_occ_zero, t.alone_occ),
            t.miss_zero,
            t.miss_elsewhere,
            fmt(quantile(&mut t.look_alike_values, 0.5)),
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = <Args as clap::Parser>::parse();
    cel_evaluation::finish("cel-eval-sfc", run(&args))
}
