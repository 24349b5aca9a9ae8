//! Memory (SCM) on the synthetic sequences of `cel_memory::synthetic`: the share of frames
//! whose arg-max is the true target, and pseudo-peaks per frame, raw against fused; then Fig. 6a
//! (the cumulative similarity of the target's track and of a transient distractor).
//! docs/memory.md, "Measurements on synthetic sequences", holds its tables.
//!
//!     cargo run --release -p cel-evaluation --bin cel-eval-scm-synthetic [-- SEEDS]

use cel_memory::synthetic::{add_transient, generate, without_motion, SceneConfig, SyntheticFrame};
use cel_memory::{evaluate_sequence, EvalConfig, MemoryConfig, SequenceMetrics, SequentialMemory};
use clap::Parser;
use shared_types::{FusedState, Message};

/// A third of the interference's distractors.
fn moderate(seed: u64) -> SceneConfig {
    SceneConfig {
        distractor_rate: 0.5,
        ..SceneConfig::interference(seed)
    }
}

/// Mean image motion of the target, blocks per frame.
fn image_speed(frames: &[SyntheticFrame]) -> f32 {
    let mut sum = 0.0;
    let mut n = 0;
    for w in frames.windows(2) {
        if let (Some(a), Some(b)) = (w[0].target_grid, w[1].target_grid) {
            sum += (a[0] - b[0]).hypot(a[1] - b[1]);
            n += 1;
        }
    }
    sum / n.max(1) as f32
}

fn run(
    name: &str,
    scene: fn(u64) -> SceneConfig,
    seeds: u64,
    static_poses: bool,
) -> Result<(), Box<dyn std::error::Error>> {
    let mem = MemoryConfig::default();
    let eval = EvalConfig::default();
    let mut total = SequenceMetrics::default();
    let mut speed = 0.0;
    for seed in 0..seeds {
        let frames = generate(&scene(seed));
        speed += image_speed(&frames) / seeds as f32;
        let m = if static_poses {
            let f = without_motion(&frames, &mem);
            evaluate_sequence(&mem, &eval, f.iter().map(|(m, t)| (m, *t)))?
        } else {
            evaluate_sequence(&mem, &eval, frames.iter().map(|f| (&f.map, Some(f.target))))?
        };
        total.add(&m);
    }
    println!(
        "| {name} | {} | {speed:.2} | {:.1} % | {:.1} % | {:.2} | {:.2} |",
        total.frames,
        100.0 * total.raw_hit_share(),
        100.0 * total.fused_hit_share(),
        total.raw_pseudo_per_frame(),
        total.fused_pseudo_per_frame()
    );
    Ok(())
}

/// Fig. 6a on a synthetic sequence: the cumulative similarity of the target's track and of a
/// transient distractor (0.95, two frames from frame 20, five blocks from the target).
fn fig_6a(noise: f32) -> Result<(), Box<dyn std::error::Error>> {
    let cfg = MemoryConfig::default();
    let mut frames = generate(&SceneConfig {
        frames: 32,
        noise_amplitude: noise,
        ..SceneConfig::clean(3)
    });
    let at = 20;
    let world = add_transient(&mut frames, at, &cfg)?;
    let near = |out: &FusedState, p: [f32; 2]| {
        out.tracked[..out.n_tracked as usize]
            .iter()
            .filter(|t| (t.world_x - p[0]).hypot(t.world_y - p[1]) < 3.0)
            .map(|t| (t.id, t.cumulative))
            .next()
    };
    let mut mem = SequentialMemory::new(cfg)?;
    let mut out = Box::new(FusedState::zeroed());
    let mut id = None;
    let mut rows = (String::new(), String::new(), String::new());
    for (t, f) in frames.iter().enumerate() {
        mem.update(&f.map, &mut out)?;
        if t == at {
            id = near(&out, world).map(|x| x.0);
        }
        if t < 6 || t >= at - 1 {
            let tr = out.tracked[..out.n_tracked as usize]
                .iter()
                .find(|p| Some(p.id) == id);
            rows.0 += &format!(" {t} |");
            rows.1 += &format!(" {:.2} |", near(&out, f.target).map_or(0.0, |x| x.1));
            rows.2 += &tr.map_or(" - |".to_string(), |p| format!(" {:.2} |", p.cumulative));
        }
    }
    println!(
        "\nFig. 6a, background noise amplitude {noise}:\n\n| frame |{}",
        rows.0
    );
    println!("|---|{}", "---|".repeat(rows.0.matches('|').count()));
    println!(
        "| target cumulative |{}\n| transient cumulative |{}",
        rows.1, rows.2
    );
    Ok(())
}

#[derive(Parser)]
#[command(
    about = "Memory (SCM) on synthetic sequences: arg-max on target and pseudo-peaks, raw vs fused, and Fig. 6a",
    long_about = "Memory (SCM) on the synthetic sequences of cel_memory::synthetic \
                  (docs/memory.md, \"Measurements on synthetic sequences\"): for the clean, \
                  moderate, interference and fast-motion sequences (and the ablation with the \
                  poses withheld), SEEDS sequences of 300 frames each through a memory with the \
                  default configuration. Prints a markdown table of the share of frames whose \
                  arg-max is the true target and the pseudo-peaks per frame, raw against fused; \
                  then Fig. 6a, the cumulative similarity of the target's track and of a transient \
                  distractor, without and with background noise."
)]
struct Args {
    /// Sequences (seeds 0, 1, ...) per kind.
    #[arg(default_value_t = 10)]
    seeds: u64,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let seeds = Args::parse().seeds;
    println!("| sequence ({seeds} seeds x 300 frames) | frames | target motion, blocks/frame | arg-max = target, raw | fused | pseudo-peaks/frame, raw | fused |");
    println!("|---|---|---|---|---|---|---|");
    run("clean", SceneConfig::clean, seeds, false)?;
    run(
        "interference, moderate (0.5 new distractors/frame)",
        moderate,
        seeds,
        false,
    )?;
    run("interference", SceneConfig::interference, seeds, false)?;
    run(
        "interference, fast UAV motion",
        SceneConfig::fast_motion,
        seeds,
        false,
    )?;
    run(
        "interference, fast motion, poses withheld (ablation)",
        SceneConfig::fast_motion,
        seeds,
        true,
    )?;
    fig_6a(0.0)?;
    fig_6a(0.4)?;
    Ok(())
}
