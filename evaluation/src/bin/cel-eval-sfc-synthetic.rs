//! Perception (SFC) on random synthetic trials (textured ground, the target pasted scaled and
//! rotated) for one configuration: how often the map's arg-max holds the target, and the
//! similarity of the target, of colour-shifted look-alikes and of the bare ground (target
//! hidden). docs/perception.md, "Measurements" ("The feature and its alternatives", "Design
//! choices"), holds its tables.
//!
//!     cargo run --release -p cel-evaluation --bin cel-eval-sfc-synthetic -- \
//!         [--trials 200] [--seed 1] [--scale-min 0.5 --scale-max 1.5] [--set feature="hs"] ...
//!
//! `--set KEY=VALUE` overrides a field of the `[stage]` configuration (TOML syntax). The
//! scenes are `cel_perception::synthetic`'s.

use cel_perception::synthetic::{
    paste, target_sprite, template_image, terrain, Image, Rng, Sprite,
};
use cel_perception::{PerceptionConfig, SimilarityEngine, TemplateView};
use clap::Parser;
use shared_types::{GRID, GRID_CELLS};

#[derive(Parser)]
#[command(
    about = "Perception (SFC) on synthetic trials: arg-max on the target, similarity of the target, look-alikes and bare ground",
    long_about = "Perception (SFC) on synthetic trials (docs/perception.md, \"Measurements\"): \
                  `--trials` frames of textured ground with the target pasted at a random \
                  position, scale and rotation, matched against three templates of it. Prints \
                  how often the map's arg-max holds the target (by scale), the target's value \
                  against the threshold, and the values of colour-shifted or reshaped look-alikes \
                  and of the ground with the target hidden (mean, p5, median, p95, max)."
)]
struct Args {
    /// Frames (trials), each with its own ground and placement.
    #[arg(long, default_value_t = 200)]
    trials: usize,
    /// Seed of the trials (the tuning set is 1; 2 is held out).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frame side in pixels.
    #[arg(long, default_value_t = 480)]
    side: usize,
    /// Target height in pixels at scale 1 (the sprite of the templates).
    #[arg(long, default_value_t = 48)]
    target: usize,
    /// Smallest scale of the pasted target.
    #[arg(long, default_value_t = 0.5)]
    scale_min: f32,
    /// Largest scale of the pasted target.
    #[arg(long, default_value_t = 1.5)]
    scale_max: f32,
    /// Print every miss (and write its frame as miss-TRIAL.ppm into this directory).
    #[arg(long)]
    misses: Option<std::path::PathBuf>,
    /// Configuration overrides, KEY=VALUE in TOML syntax.
    #[arg(long = "set")]
    set: Vec<String>,
}

const HUE_SHIFTS: [f32; 10] = [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 45.0, 60.0, 90.0, 180.0];

/// The look-alikes: the target recoloured or reshaped, pasted where the target would be (the
/// target itself absent).
fn lookalikes(sprite: &Sprite) -> Vec<(String, Sprite)> {
    let mut out: Vec<(String, Sprite)> = HUE_SHIFTS
        .iter()
        .map(|&h| (format!("look-alike hue +{h} deg"), sprite.hue_shifted(h)))
        .collect();
    out.push((
        "look-alike darker (v x 0.6)".into(),
        sprite.recoloured(|h, s, v| (h, s, v * 0.6)),
    ));
    out.push((
        "look-alike paler (s x 0.5)".into(),
        sprite.recoloured(|h, s, v| (h, s * 0.5, v)),
    ));
    out.push(("same colours, other shape".into(), sprite.rearranged()));
    out.push(("same colours, shuffled pixels".into(), sprite.scrambled(7)));
    out
}

struct Summary {
    name: String,
    values: Vec<f32>,
}

impl Summary {
    fn new(name: &str) -> Self {
        Summary {
            name: name.into(),
            values: Vec::new(),
        }
    }
    fn print(&self) {
        let mut v = self.values.clone();
        v.sort_by(|a, b| a.total_cmp(b));
        if v.is_empty() {
            return;
        }
        let q = |p: f32| v[((v.len() - 1) as f32 * p).round() as usize];
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        println!(
            "  {:<28} mean {:.3}  p5 {:.3}  median {:.3}  p95 {:.3}  max {:.3}",
            self.name,
            mean,
            q(0.05),
            q(0.5),
            q(0.95),
            v[v.len() - 1]
        );
    }
}

fn config_from(set: &[String]) -> Result<PerceptionConfig, String> {
    let text = set.join("\n");
    toml::from_str(&text).map_err(|e| format!("--set: {e}"))
}

fn argmax(values: &[f32; GRID_CELLS]) -> usize {
    let mut best = 0;
    for (i, v) in values.iter().enumerate() {
        if *v > values[best] {
            best = i;
        }
    }
    best
}

fn main() {
    let args = Args::parse();
    let config = match config_from(&args.set) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let mut engine = match SimilarityEngine::new(config.clone()) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("config: {e}");
            std::process::exit(2);
        }
    };
    let sprite = target_sprite(args.target);
    // Multi-view templates as the simulator renders them: three headings, two scales.
    let mut rng = Rng::new(args.seed ^ 0xA5A5);
    let side = 64.min(args.target * 4 / 3);
    let templates: Vec<Image> = [(0.0f32, 1.0f32), (2.1, 1.0), (4.2, 0.8)]
        .iter()
        .map(|&(a, s)| template_image(&sprite, side, s, a, &mut rng))
        .collect();
    let views: Vec<TemplateView<'_>> = templates.iter().map(|t| t.template_view()).collect();
    if let Err(e) = engine.set_template_images(&views) {
        eprintln!("templates: {e}");
        std::process::exit(1);
    }
    let lookalikes = lookalikes(&sprite);

    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    let (mut hit_holds, mut hit_centre, mut hit_quarter) = (0usize, 0usize, 0usize);
    let mut by_scale = [(0usize, 0usize); 3];
    let mut target = Summary::new("target (best block on it)");
    let mut hidden = Summary::new("ground, target hidden (max)");
    let mut alike: Vec<Summary> = lookalikes.iter().map(|(n, _)| Summary::new(n)).collect();
    let (mut hidden_zero, mut target_above) = (0usize, 0usize);
    let mut compute_ns = Vec::new();
    let n = args.side;
    for trial in 0..args.trials {
        let mut rng = Rng::new(args.seed * 1_000_003 + trial as u64);
        let ground = terrain(n, n, &mut rng);
        let scale = rng.range(args.scale_min, args.scale_max);
        let angle = rng.range(0.0, std::f32::consts::TAU);
        let margin = args.target as f32 * scale * 0.6;
        let cx = rng.range(margin, n as f32 - margin);
        let cy = rng.range(margin, n as f32 - margin);

        let mut frame = ground.clone();
        let placement = paste(&mut frame, &sprite, cx, cy, scale, angle);
        let t0 = std::time::Instant::now();
        let r = engine.compute(&frame.rgb, n, n, frame.stride(), &mut values, &mut best);
        compute_ns.push(t0.elapsed().as_nanos() as f64);
        if let Err(e) = r {
            eprintln!("trial {trial}: {e}");
            continue;
        }
        let raw = *engine.raw_values();
        let top = argmax(&raw);
        let (col, row) = (top % GRID, top / GRID);
        if placement.holds(col, row, n, n) {
            hit_holds += 1;
        } else if let Some(dir) = &args.misses {
            let (ccol, crow) = placement.centre_block(n, n);
            println!(
                "miss {trial}: scale {scale:.2} angle {angle:.2} centre ({ccol},{crow}) raw {:.3}, arg-max ({col},{row}) raw {:.3} cov {:.3}",
                raw[crow * GRID + ccol],
                raw[top],
                placement.coverage[top]
            );
            let _ = std::fs::write(
                dir.join(format!("miss-{trial}.ppm")),
                cel_perception::ppm::encode(&frame),
            );
        }
        if placement.centre_block(n, n) == (col, row) {
            hit_centre += 1;
        }
        if placement.coverage[top] >= 0.25 || placement.centre_block(n, n) == (col, row) {
            hit_quarter += 1;
        }
        let bucket = ((scale - args.scale_min) / (args.scale_max - args.scale_min) * 3.0) as usize;
        by_scale[bucket.min(2)].0 += 1;
        if placement.holds(col, row, n, n) {
            by_scale[bucket.min(2)].1 += 1;
        }
        let on_target = (0..GRID_CELLS)
            .filter(|&b| placement.holds(b % GRID, b / GRID, n, n))
            .map(|b| raw[b])
            .fold(0.0f32, f32::max);
        target.values.push(on_target);
        if on_target >= config.threshold {
            target_above += 1;
        }

        if let Ok(s) = engine.compute(&ground.rgb, n, n, ground.stride(), &mut values, &mut best) {
            hidden.values.push(s.peak_value);
            if s.blocks_above_threshold == 0 {
                hidden_zero += 1;
            }
        }
        for ((_, s), summary) in lookalikes.iter().zip(alike.iter_mut()) {
            let mut f = ground.clone();
            let p = paste(&mut f, s, cx, cy, scale, angle);
            if engine
                .compute(&f.rgb, n, n, f.stride(), &mut values, &mut best)
                .is_ok()
            {
                let raw = engine.raw_values();
                let v = (0..GRID_CELLS)
                    .filter(|&b| p.holds(b % GRID, b / GRID, n, n))
                    .map(|b| raw[b])
                    .fold(0.0f32, f32::max);
                summary.values.push(v);
            }
        }
    }
    let t = args.trials.max(1) as f32;
    println!(
        "config: feature {:?}, d = {}, windows/block {}, pixel_step {}, threshold {}",
        config.feature,
        engine.feature_dims(),
        engine.windows_per_block(),
        config.pixel_step,
        config.threshold
    );
    println!(
        "trials {}  target {} px x scale {}..{}  frame {}x{}",
        args.trials, args.target, args.scale_min, args.scale_max, n, n
    );
    println!(
        "  arg-max holds the target: {:.1}%   arg-max is the centre block: {:.1}%",
        100.0 * hit_holds as f32 / t,
        100.0 * hit_centre as f32 / t
    );
    println!(
        "  arg-max block >= 25% covered or centre: {:.1}%",
        100.0 * hit_quarter as f32 / t
    );
    let w = (args.scale_max - args.scale_min) / 3.0;
    for (i, (n, h)) in by_scale.iter().enumerate() {
        println!(
            "    scale {:.2}..{:.2}: holds {}/{}",
            args.scale_min + i as f32 * w,
            args.scale_min + (i + 1) as f32 * w,
            h,
            n
        );
    }
    println!(
        "  at threshold {}: target block above it in {:.1}% of frames; hidden target gives the all-zero map in {:.1}%",
        config.threshold,
        100.0 * target_above as f32 / t,
        100.0 * hidden_zero as f32 / t
    );
    target.print();
    hidden.print();
    for a in &alike {
        a.print();
    }
    compute_ns.sort_by(|a, b| a.total_cmp(b));
    if let Some(m) = compute_ns.get(compute_ns.len() / 2) {
        println!("  compute median {:.3} ms (this build)", m / 1e6);
    }
}
