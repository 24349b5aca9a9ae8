//! What the perception (SFC) false positives under occlusion show. On the frames of
//! `cel-eval-sfc` (3 seeds per scenario, every third frame of up to 900 steps, the UAV flown by
//! the truth-steered reference controller) where the target is in the image but fully occluded
//! (no body point visible) and no look-alike is in view, yet the map is not all zero, every
//! non-zero block is labelled by the object most of its pixels show. Pixels are labelled by
//! casting the pixel-centre ray against the scene's triangles (`Simulation::labelled_triangles`,
//! the geometry the renderer draws) and the ground plane.
//!
//!     target/release/cel-explain-sfc --threshold 0.7 --pixel-step 2 scenarios/test-4.toml
//!
//! Prints, per scenario, two tables (by the object most of a block's pixels show, and by which
//! walker's pixels are in the block or its 8 neighbours) of frames (by the frame's highest
//! block), blocks (every non-zero block) and the blocks' p50 value; `--frames` adds one line per
//! block; `--whole-frame` labels every block and counts the frames with no walker pixel at all.

use cel_perception::{PerceptionConfig, SimilarityEngine};
use cel_simulator::oracle::oracle_action;
use cel_simulator::render::Tri;
use cel_simulator::{FrameTruth, Scenario, SceneLabel, Simulation, WalkerPart};
use shared_types::geometry::{pixel_ray, pixel_to_block, world_to_camera, world_to_pixel};
use shared_types::*;
use std::cell::Cell;
use std::collections::BTreeMap;
use std::process::ExitCode;

/// What the SFC's non-zero blocks under full occlusion (no look-alike in view) show.
#[derive(clap::Parser)]
struct Args {
    /// Similarity threshold (default: the stage's default).
    #[arg(long)]
    threshold: Option<f32>,
    /// Sample every N-th pixel in x and y (default: the stage's default).
    #[arg(long)]
    pixel_step: Option<usize>,
    /// Seeds per scenario (100, 101, ...; cel-eval-sfc uses 3).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Also label every block of those frames (all-zero maps too) and count the frames in
    /// which no pixel shows a look-alike or the target (slower).
    #[arg(long)]
    whole_frame: bool,
    /// Also print one line per non-zero block (seed, step, block, value, labels, colour).
    #[arg(long)]
    frames: bool,
    /// Scenario files.
    #[arg(required = true)]
    scenarios: Vec<String>,
}

/// What one pixel shows.
#[derive(Debug, Clone, Copy)]
enum Pixel {
    Object(SceneLabel),
    /// The ground within the footpath's half width (0.7 m) of the route.
    Route,
    Ground,
    Sky,
}

/// Coarse object kinds for the summary.
fn kind(pixel: Pixel, occluder: i32) -> String {
    let occ = |id: u32| {
        if id as i32 == occluder {
            " (the occluder)"
        } else {
            ""
        }
    };
    let label = match pixel {
        Pixel::Route => return "ground: the route's footpath".into(),
        Pixel::Ground => return "ground: other (lawn, paving, road, shadow)".into(),
        Pixel::Sky => return "sky".into(),
        Pixel::Object(l) => l,
    };
    match label {
        SceneLabel::BuildingWall { id, passage } => format!(
            "{} wall{}",
            if passage { "passage" } else { "building" },
            occ(id)
        ),
        SceneLabel::BuildingRoof { id, passage } => format!(
            "{} roof{}",
            if passage { "passage" } else { "building" },
            occ(id)
        ),
        SceneLabel::TreeTrunk { id } => format!("tree trunk{}", occ(id)),
        SceneLabel::TreeCanopy { id } => format!("tree canopy{}", occ(id)),
        SceneLabel::Target(part) => format!("target ({})", part_name(part)),
        SceneLabel::Distractor { part, .. } => {
            format!("look-alike outside the in-view test ({})", part_name(part))
        }
        SceneLabel::Vehicle { .. } => "vehicle".into(),
    }
}

fn part_name(p: WalkerPart) -> &'static str {
    match p {
        WalkerPart::Legs => "legs",
        WalkerPart::Shirt => "shirt",
        WalkerPart::Head => "head",
        WalkerPart::Umbrella => "umbrella",
    }
}

/// Distance along the ray `o + t d` to the triangle, if it is hit (Moller-Trumbore).
fn hit(o: [f32; 3], d: [f32; 3], tri: &Tri) -> Option<f32> {
    let sub = |a: [f32; 3], b: [f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let cross = |a: [f32; 3], b: [f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let dot = |a: [f32; 3], b: [f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let [v0, v1, v2] = tri.v;
    let (e1, e2) = (sub(v1, v0), sub(v2, v0));
    let p = cross(d, e2);
    let det = dot(e1, p);
    if det.abs() < 1e-9 {
        return None;
    }
    let inv = 1.0 / det;
    let s = sub(o, v0);
    let u = dot(s, p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = cross(s, e1);
    let v = dot(d, q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = dot(e2, q) * inv;
    (t > 0.05).then_some(t)
}

/// One labelled block.
struct Block {
    seed: u64,
    step: u32,
    col: usize,
    row: usize,
    value: f32,
    /// The block's pixel count.
    pixels: usize,
    /// The majority kind and its share of the block's pixels.
    kind: String,
    share: f32,
    /// The runner-up kind and its share.
    second: Option<(String, f32)>,
    /// Pixels showing the target / a look-alike in the block and its 8 neighbours (the
    /// engine's windows reach up to 3 blocks, centred on the block).
    target_px: usize,
    lookalike_px: usize,
    /// The same within the block itself.
    target_own: usize,
    lookalike_own: usize,
    mean_rgb: [u8; 3],
    /// The frame's highest block.
    top: bool,
}

impl Block {
    /// Which walker, if any, shows in the block or its neighbours: in these frames a look-alike
    /// has its centre point (1.1 m) outside the image, and none of the target's 9 body points
    /// is visible.
    fn walker(&self) -> &'static str {
        match (self.lookalike_px > 0, self.target_px > 0) {
            (true, true) => "a look-alike and the target",
            (true, false) => "a look-alike, its centre point outside the image",
            (false, true) => "the target, none of its 9 body points visible",
            (false, false) => "no walker",
        }
    }
}

/// Labels every pixel of the blocks `cells` (col, row) and their neighbours.
#[allow(clippy::too_many_arguments)]
fn label_blocks(
    sim: &Simulation,
    truth: &FrameTruth,
    tris: &[(SceneLabel, Tri)],
    frame: &[u8],
    (w, h): (usize, usize),
    cells: &[(usize, usize, f32)],
    seed: u64,
) -> (Vec<Block>, Check) {
    let (pose, cam) = (&sim.uav, &sim.camera);
    let o = [pose.x, pose.y, pose.z];
    let bounds = |c: usize, r: usize| {
        (
            c * w / GRID,
            (c + 1) * w / GRID,
            r * h / GRID,
            (r + 1) * h / GRID,
        )
    };
    let (ground_px, ground_same) = (Cell::new(0usize), Cell::new(0usize));
    // What every pixel of a block shows.
    let label_block = |c: usize, r: usize| -> Vec<Pixel> {
        let (u0, u1, v0, v1) = bounds(c, r);
        // Only triangles whose projection can overlap the block (any vertex behind the camera:
        // kept).
        let near: Vec<&(SceneLabel, Tri)> = tris
            .iter()
            .filter(|(_, t)| {
                let mut lo = [f32::MAX; 2];
                let mut hi = [f32::MIN; 2];
                for p in t.v {
                    if world_to_camera(pose, cam, p)[2] <= 0.05 {
                        return true;
                    }
                    if let Some((u, v)) = world_to_pixel(pose, cam, p) {
                        lo = [lo[0].min(u), lo[1].min(v)];
                        hi = [hi[0].max(u), hi[1].max(v)];
                    }
                }
                hi[0] >= u0 as f32 - 1.0
                    && lo[0] <= u1 as f32 + 1.0
                    && hi[1] >= v0 as f32 - 1.0
                    && lo[1] <= v1 as f32 + 1.0
            })
            .collect();
        let mut out = Vec::with_capacity((u1 - u0) * (v1 - v0));
        for v in v0..v1 {
            for u in u0..u1 {
                let d = pixel_ray(pose, cam, u as f32 + 0.5, v as f32 + 0.5);
                let mut best = if d[2] < -1e-6 {
                    -o[2] / d[2]
                } else {
                    f32::INFINITY
                };
                let mut label = None;
                for (l, t) in &near {
                    if let Some(th) = hit(o, d, t) {
                        if th < best {
                            best = th;
                            label = Some(*l);
                        }
                    }
                }
                let (gx, gy) = (o[0] + best * d[0], o[1] + best * d[1]);
                if label.is_none() && best.is_finite() {
                    // The check: a ground pixel shows the ground texel unshaded.
                    ground_px.set(ground_px.get() + 1);
                    let i = (v * w + u) * 3;
                    if frame[i..i + 3] == sim.world.ground.sample(gx, gy) {
                        ground_same.set(ground_same.get() + 1);
                    }
                }
                out.push(match label {
                    Some(l) => Pixel::Object(l),
                    None if !best.is_finite() => Pixel::Sky,
                    None if sim.world.distance_to_route([gx, gy]) < 0.7 => Pixel::Route,
                    None => Pixel::Ground,
                });
            }
        }
        out
    };
    let mut cache: BTreeMap<(usize, usize), Vec<Pixel>> = BTreeMap::new();
    let mut blocks = Vec::new();
    for &(c, r, value) in cells {
        for rr in r.saturating_sub(1)..(r + 2).min(GRID) {
            for cc in c.saturating_sub(1)..(c + 2).min(GRID) {
                cache.entry((cc, rr)).or_insert_with(|| label_block(cc, rr));
            }
        }
        let own = &cache[&(c, r)];
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        for &px in own {
            *counts.entry(kind(px, truth.occluder_id)).or_default() += 1;
        }
        let mut ranked: Vec<(String, usize)> = counts.into_iter().collect();
        ranked.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        let n = own.len().max(1) as f32;
        let (mut target_px, mut lookalike_px) = (0, 0);
        let (mut target_own, mut lookalike_own) = (0, 0);
        for px in own {
            match px {
                Pixel::Object(SceneLabel::Target(_)) => target_own += 1,
                Pixel::Object(SceneLabel::Distractor { .. }) => lookalike_own += 1,
                _ => {}
            }
        }
        for rr in r.saturating_sub(1)..(r + 2).min(GRID) {
            for cc in c.saturating_sub(1)..(c + 2).min(GRID) {
                for px in &cache[&(cc, rr)] {
                    match px {
                        Pixel::Object(SceneLabel::Target(_)) => target_px += 1,
                        Pixel::Object(SceneLabel::Distractor { .. }) => lookalike_px += 1,
                        _ => {}
                    }
                }
            }
        }
        let (u0, u1, v0, v1) = bounds(c, r);
        let mut sum = [0u64; 3];
        for v in v0..v1 {
            for u in u0..u1 {
                for (k, s) in sum.iter_mut().enumerate() {
                    *s += frame[(v * w + u) * 3 + k] as u64;
                }
            }
        }
        let px = ((u1 - u0) * (v1 - v0)).max(1) as u64;
        let (kind, count) = ranked
            .first()
            .cloned()
            .unwrap_or_else(|| ("nothing".into(), 0));
        blocks.push(Block {
            seed,
            step: sim.step,
            col: c,
            row: r,
            value,
            kind,
            pixels: own.len(),
            share: count as f32 / n,
            second: ranked.get(1).map(|(k, m)| (k.clone(), *m as f32 / n)),
            target_px,
            lookalike_px,
            target_own,
            lookalike_own,
            top: false,
            mean_rgb: sum.map(|s| (s / px) as u8),
        });
    }
    (
        blocks,
        Check {
            ground_px: ground_px.get(),
            ground_same: ground_same.get(),
        },
    )
}

/// How well the ray-cast labels agree with the rendered image: of the pixels labelled ground,
/// how many have exactly the colour of the ground texel the ray meets.
#[derive(Default)]
struct Check {
    ground_px: usize,
    ground_same: usize,
}

fn p50(v: &mut [f32]) -> String {
    v.sort_by(|a, b| a.total_cmp(b));
    v.get(v.len() / 2)
        .map(|x| format!("{x:.3}"))
        .unwrap_or_else(|| "n/a".into())
}

/// A table of `key` -> frames (counted by their highest block), blocks, the blocks' p50 value
/// and the p50 share of the block's own pixels that show a walker.
fn table(title: &str, blocks: &[Block], key: impl Fn(&Block) -> String) {
    // key -> (frames, block values, walker shares)
    let mut rows: BTreeMap<String, (usize, Vec<f32>, Vec<f32>)> = BTreeMap::new();
    for b in blocks {
        let row = rows.entry(key(b)).or_default();
        row.0 += b.top as usize;
        row.1.push(b.value);
        row.2
            .push((b.target_own + b.lookalike_own) as f32 / b.pixels.max(1) as f32);
    }
    let mut rows: Vec<_> = rows.into_iter().collect();
    rows.sort_by(|a, b| {
        (b.1 .0, b.1 .1.len())
            .cmp(&(a.1 .0, a.1 .1.len()))
            .then_with(|| a.0.cmp(&b.0))
    });
    println!(
        "| {title} | frames (highest block) | blocks | block value p50 | \
         walker share of the block's pixels p50 |"
    );
    println!("|---|---:|---:|---:|---:|");
    for (k, (frames, mut values, mut walker)) in rows {
        let share = {
            walker.sort_by(|a, b| a.total_cmp(b));
            walker
                .get(walker.len() / 2)
                .map(|x| format!("{:.0} %", 100.0 * x))
                .unwrap_or_else(|| "n/a".into())
        };
        println!(
            "| {k} | {frames} | {} | {} | {share} |",
            values.len(),
            p50(&mut values)
        );
    }
    println!();
}

fn run(args: &Args) -> Result<(), String> {
    for p in &args.scenarios {
        let scenario = Scenario::load(std::path::Path::new(p), &[]).map_err(|e| e.to_string())?;
        let mut cfg = PerceptionConfig::default();
        if let Some(t) = args.threshold {
            cfg.threshold = t;
        }
        if let Some(s) = args.pixel_step {
            cfg.pixel_step = s;
        }
        let mut engine =
            SimilarityEngine::new(cfg).map_err(|e| format!("perception configuration: {e}"))?;
        let (w, h) = (
            scenario.uav.image_width as usize,
            scenario.uav.image_height as usize,
        );
        let mut frame = vec![0u8; w * h * 3];
        let mut templates: Box<Templates> = Message::boxed_zeroed();
        let mut values = [0.0f32; GRID_CELLS];
        let mut best = [0u8; GRID_CELLS];
        let (mut alone_occ, mut flagged) = (0usize, 0usize);
        let mut lines = Vec::new();
        let mut check = Check::default();
        // --whole-frame: frames with no look-alike or target pixel at all, and all-zero ones.
        let (mut no_walker, mut no_walker_zero) = (0usize, 0usize);
        for seed in 0..args.seeds {
            let mut sim = Simulation::new(&scenario, 100 + seed);
            sim.templates(&mut templates, 48);
            engine
                .set_templates(&templates)
                .map_err(|e| format!("{}: templates: {e}", scenario.name))?;
            while sim.status == episode_status::RUNNING && sim.step < 900 {
                if sim.step.is_multiple_of(3) {
                    sim.render(&mut frame, w * 3);
                    let ok = engine
                        .compute(&frame, w, h, w * 3, &mut values, &mut best)
                        .is_ok();
                    let t = *sim.truth();
                    let in_view = sim
                        .distractors
                        .iter()
                        .filter_map(|d| world_to_pixel(&sim.uav, &sim.camera, [d.x, d.y, 1.1]))
                        .any(|(u, v)| pixel_to_block(u, v, w as u32, h as u32).is_some());
                    if ok && t.in_image && t.visible_fraction == 0.0 && !in_view {
                        alone_occ += 1;
                        let non_zero = values.iter().any(|v| *v > 0.0);
                        let cells: Vec<(usize, usize, f32)> = (0..GRID_CELLS)
                            .filter(|&i| values[i] > 0.0 || args.whole_frame)
                            .map(|i| (i % GRID, i / GRID, values[i]))
                            .collect();
                        flagged += non_zero as usize;
                        if !cells.is_empty() {
                            let tris = sim.labelled_triangles();
                            let (blocks, c) =
                                label_blocks(&sim, &t, &tris, &frame, (w, h), &cells, 100 + seed);
                            check.ground_px += c.ground_px;
                            check.ground_same += c.ground_same;
                            if args.whole_frame {
                                let walker_px: usize =
                                    blocks.iter().map(|b| b.target_own + b.lookalike_own).sum();
                                if walker_px == 0 {
                                    no_walker += 1;
                                    no_walker_zero += (!non_zero) as usize;
                                }
                            }
                            let mut blocks: Vec<Block> =
                                blocks.into_iter().filter(|b| b.value > 0.0).collect();
                            if let Some(top) =
                                blocks.iter_mut().max_by(|a, b| a.value.total_cmp(&b.value))
                            {
                                top.top = true;
                            }
                            lines.extend(blocks);
                        }
                    }
                }
                let a = oracle_action(&sim);
                sim.apply(a);
            }
        }
        println!(
            "{}: {flagged} of {alone_occ} occluded frames with no look-alike in view have a \
             non-zero map ({} blocks)\n",
            scenario.name,
            lines.len()
        );
        println!(
            "label check: {} of {} pixels labelled ground have exactly the ground texel's \
             colour in the rendered frame\n",
            check.ground_same, check.ground_px
        );
        if args.whole_frame {
            println!(
                "whole frames: {no_walker} of the {alone_occ} frames show no pixel of a \
                 look-alike or of the target; of those, {} have an all-zero map\n",
                cel_benches::share(no_walker_zero as u64, no_walker as u64)
            );
        }
        table(
            "object the block shows (majority of its pixels)",
            &lines,
            |b| b.kind.clone(),
        );
        table(
            "walker pixels in the block or its 8 neighbours",
            &lines,
            |b| b.walker().to_string(),
        );
        if args.frames {
            for b in &lines {
                let second = b
                    .second
                    .as_ref()
                    .map(|(k, s)| format!("; then {k} {:.0} %", 100.0 * s))
                    .unwrap_or_default();
                println!(
                    "{} seed {} step {} block ({}, {}) value {:.3}: {} {:.0} %{second}; \
                     mean RGB {:?}; target / look-alike pixels in the block {} / {}, in the \
                     3x3 blocks {} / {}",
                    scenario.name,
                    b.seed,
                    b.step,
                    b.col,
                    b.row,
                    b.value,
                    b.kind,
                    100.0 * b.share,
                    b.mean_rgb,
                    b.target_own,
                    b.lookalike_own,
                    b.target_px,
                    b.lookalike_px
                );
            }
            println!();
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = <Args as clap::Parser>::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cel-explain-sfc: {e}");
            ExitCode::from(2)
        }
    }
}
