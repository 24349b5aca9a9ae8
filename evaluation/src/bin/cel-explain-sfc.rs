//! What the perception (SFC) misses show, on the frames of `cel-eval-sfc` (`cel_evaluation::sfc`:
//! the same frames, the same truth by pixel):
//! - `--select occluded` (default): the target fully occluded and no look-alike in view, yet the
//!   map is not all zero: every non-zero block;
//! - `--select missed`: the target visible and no look-alike in view, yet the arg-max is not on
//!   it: the target's block and the arg-max block (when the map is not all zero), with the
//!   target's pixel count, its colour and its best raw score.
//!
//!     target/release/cel-explain-sfc --threshold 0.7 --pixel-step 2 scenarios/test-4.toml
//!
//! Every pixel is labelled by the renderer (`Simulation::render_labelled`: the object drawn
//! there); ground pixels are split into the route's footpath and other ground. Prints, per
//! scenario, two tables (by the object most of a block's pixels show, and by which walker's
//! pixels are in the block or its 8 neighbours) of frames (by the frame's highest block),
//! blocks and the blocks' p50 value and raw score; `--frames` adds one line per block. (Since
//! the truth is by pixel, an occluded frame with no look-alike in view has no walker pixel at
//! all: what its non-zero blocks show is scenery.)

use cel_evaluation::sfc::{self, SfcArgs, SfcFrame};
use cel_simulator::{PixelShows, SceneLabel, WalkerPart};
use shared_types::geometry::pixel_to_ground;
use shared_types::GRID;
use std::collections::BTreeMap;
use std::process::ExitCode;

/// What the SFC's misses on simulator frames show, pixel by pixel.
///
/// On the frames of cel-eval-sfc it selects (--select occluded: the target hidden yet the map
/// not all zero; --select missed: the target visible yet the arg-max elsewhere), what the
/// pixels of the blocks in question show, from the labelled render: tables by object and by
/// walker near. docs/perception-eval.md, "What the misses show", holds its tables.
#[derive(clap::Parser)]
struct Args {
    #[command(flatten)]
    sfc: SfcArgs,
    /// Which frames to explain.
    #[arg(long, value_enum, default_value_t = Select::Occluded)]
    select: Select,
    /// Also print one line per labelled block.
    #[arg(long)]
    frames: bool,
    /// Write each explained frame as a PNG into this directory
    /// (`<scenario>_seed<S>_step<N>.png`), the target's block outlined in green, the other
    /// labelled blocks in red.
    #[arg(long, value_name = "DIR")]
    images: Option<std::path::PathBuf>,
}

/// Draws a 1-pixel outline of u0..u1 x v0..v1 into an RGB8 image of width `w`.
fn outline(img: &mut [u8], w: usize, (u0, u1, v0, v1): (usize, usize, usize, usize), c: [u8; 3]) {
    let mut put = |u: usize, v: usize| {
        let i = (v * w + u) * 3;
        if let Some(px) = img.get_mut(i..i + 3) {
            px.copy_from_slice(&c);
        }
    };
    for u in u0..u1 {
        put(u, v0);
        put(u, v1.saturating_sub(1));
    }
    for v in v0..v1 {
        put(u0, v);
        put(u1.saturating_sub(1), v);
    }
}

/// Writes frame `f` with `blocks` outlined.
fn write_image(
    dir: &std::path::Path,
    scenario: &str,
    f: &SfcFrame<'_>,
    blocks: &[Block],
) -> Result<(), String> {
    let mut img = f.rgb.to_vec();
    for b in blocks {
        let colour = if Some((b.col, b.row)) == f.truth.block {
            [0, 255, 0]
        } else {
            [255, 0, 0]
        };
        outline(&mut img, f.width, f.block_bounds(b.col, b.row), colour);
    }
    let path = dir.join(format!(
        "{scenario}_seed{}_step{:04}.png",
        f.seed, f.sim.step
    ));
    cel_simulator::image::write_png(&path, f.width as u32, f.height as u32, &img)
        .map_err(|e| e.to_string())
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
enum Select {
    /// Target occluded, no look-alike in view, a non-zero map.
    Occluded,
    /// Target visible, no look-alike in view, the arg-max not on it.
    Missed,
}

/// What one pixel shows, coarsely.
fn kind(f: &SfcFrame<'_>, u: usize, v: usize) -> String {
    let occ = |id: u32| {
        if id as i32 == f.truth.occluder_id {
            " (the occluder)"
        } else {
            ""
        }
    };
    let label = match f.labels.at(u, v) {
        PixelShows::Sky => return "sky".into(),
        PixelShows::Ground => {
            let on_route = pixel_to_ground(
                &f.sim.uav,
                &f.sim.camera,
                u as f32 + 0.5,
                v as f32 + 0.5,
                0.0,
            )
            .is_some_and(|(x, y)| f.sim.world.distance_to_route([x, y]) < 0.7);
            return if on_route {
                "ground: the route's footpath".into()
            } else {
                "ground: other (lawn, paving, road, shadow)".into()
            };
        }
        PixelShows::Object(l) => l,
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
        SceneLabel::Distractor { part, .. } => format!("look-alike ({})", part_name(part)),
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

/// One labelled block.
struct Block {
    seed: u64,
    step: u32,
    col: usize,
    row: usize,
    value: f32,
    raw: f32,
    /// What the block is in the frame (`missed`: "the target's block" or "the arg-max").
    role: &'static str,
    pixels: usize,
    /// The majority kind and its share of the block's pixels, and the runner-up.
    kind: String,
    share: f32,
    second: Option<(String, f32)>,
    /// Pixels showing the target / a look-alike in the block, and in it and its 8 neighbours
    /// (the engine's windows reach up to 3 blocks, centred on the block).
    target_own: u32,
    lookalike_own: u32,
    target_px: u32,
    lookalike_px: u32,
    mean_rgb: [u8; 3],
    /// The frame's target: pixels shown / footprint, and the mean colour of its pixels.
    target_shown: (usize, usize),
    target_rgb: Option<[u8; 3]>,
    /// The frame's highest block.
    top: bool,
}

impl Block {
    fn walker(&self) -> &'static str {
        match (self.lookalike_px > 0, self.target_px > 0) {
            (true, true) => "a look-alike and the target",
            (true, false) => "a look-alike",
            (false, true) => "the target",
            (false, false) => "no walker",
        }
    }
}

/// The mean colour of the pixels `pred` selects in u0..u1, v0..v1.
fn mean_rgb(
    f: &SfcFrame<'_>,
    (u0, u1, v0, v1): (usize, usize, usize, usize),
    pred: impl Fn(usize, usize) -> bool,
) -> Option<[u8; 3]> {
    let (mut sum, mut n) = ([0u64; 3], 0u64);
    for v in v0..v1 {
        for u in u0..u1 {
            if pred(u, v) {
                let i = (v * f.width + u) * 3;
                for (k, s) in sum.iter_mut().enumerate() {
                    *s += f.rgb[i + k] as u64;
                }
                n += 1;
            }
        }
    }
    (n > 0).then(|| sum.map(|s| (s / n) as u8))
}

/// The mean colour of the pixels that show the target's body in frame `f`.
fn target_rgb(f: &SfcFrame<'_>) -> Option<[u8; 3]> {
    mean_rgb(
        f,
        (0, f.width, 0, f.height),
        |u, v| matches!(f.labels.at(u, v), PixelShows::Object(l) if l.is_target_body()),
    )
}

/// Labels block (col, row) of frame `f`, whose target's body has the mean colour
/// `target_rgb` (`target_rgb()`, once per frame).
fn label_block(
    f: &SfcFrame<'_>,
    (col, row): (usize, usize),
    role: &'static str,
    target_rgb: Option<[u8; 3]>,
) -> Block {
    let bounds = f.block_bounds(col, row);
    let (u0, u1, v0, v1) = bounds;
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for v in v0..v1 {
        for u in u0..u1 {
            *counts.entry(kind(f, u, v)).or_default() += 1;
        }
    }
    let mut ranked: Vec<(String, usize)> = counts.into_iter().collect();
    ranked.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    let pixels = (u1 - u0) * (v1 - v0);
    let n = pixels.max(1) as f32;
    let (mut target_px, mut lookalike_px) = (0, 0);
    for r in row.saturating_sub(1)..(row + 2).min(GRID) {
        for c in col.saturating_sub(1)..(col + 2).min(GRID) {
            target_px += f.blocks.target[r * GRID + c];
            lookalike_px += f.blocks.look_alike[r * GRID + c];
        }
    }
    let (kind, count) = ranked
        .first()
        .cloned()
        .unwrap_or_else(|| ("nothing".into(), 0));
    Block {
        seed: f.seed,
        step: f.sim.step,
        col,
        row,
        value: f.values[row * GRID + col],
        raw: f.raw[row * GRID + col],
        role,
        pixels,
        kind,
        share: count as f32 / n,
        second: ranked.get(1).map(|(k, m)| (k.clone(), *m as f32 / n)),
        target_own: f.blocks.target[row * GRID + col],
        lookalike_own: f.blocks.look_alike[row * GRID + col],
        target_px,
        lookalike_px,
        mean_rgb: mean_rgb(f, bounds, |_, _| true).unwrap_or([0; 3]),
        target_shown: (f.target_pixels, f.target_footprint),
        target_rgb,
        top: false,
    }
}

fn p50(v: &mut [f32]) -> String {
    cel_evaluation::quantile(v, 0.5).map_or_else(|| "n/a".into(), |x| format!("{x:.3}"))
}

/// A table of `key` -> frames (counted by their highest block), blocks, the blocks' p50 value
/// and raw score, and the p50 share of the block's own pixels that show a walker.
fn table(title: &str, blocks: &[Block], key: impl Fn(&Block) -> String) {
    // key -> (frames, block values, raw scores, walker shares)
    type Row = (usize, Vec<f32>, Vec<f32>, Vec<f32>);
    let mut rows: BTreeMap<String, Row> = BTreeMap::new();
    for b in blocks {
        let row = rows.entry(key(b)).or_default();
        row.0 += b.top as usize;
        row.1.push(b.value);
        row.2.push(b.raw);
        row.3
            .push((b.target_own + b.lookalike_own) as f32 / b.pixels.max(1) as f32);
    }
    let mut rows: Vec<_> = rows.into_iter().collect();
    rows.sort_by(|a, b| {
        (b.1 .0, b.1 .1.len())
            .cmp(&(a.1 .0, a.1 .1.len()))
            .then_with(|| a.0.cmp(&b.0))
    });
    println!(
        "| {title} | frames (highest block) | blocks | block value p50 | raw score p50 | \
         walker share of the block's pixels p50 |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    for (k, (frames, mut values, mut raw, mut walker)) in rows {
        let share = cel_evaluation::quantile(&mut walker, 0.5)
            .map_or_else(|| "n/a".into(), |x| format!("{:.0} %", 100.0 * x));
        println!(
            "| {k} | {frames} | {} | {} | {} | {share} |",
            values.len(),
            p50(&mut values),
            p50(&mut raw),
        );
    }
    println!();
}

fn run(args: &Args) -> Result<(), String> {
    let mut engine = args.sfc.engine()?;
    let scenarios = args
        .sfc
        .scenarios
        .iter()
        .map(|p| sfc::load_scenario(p))
        .collect::<Result<Vec<_>, _>>()?;
    for scenario in &scenarios {
        let (mut selected, mut flagged) = (0usize, 0usize);
        let mut lines: Vec<Block> = Vec::new();
        let mut image_error: Option<String> = None;
        if let Some(dir) = &args.images {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        sfc::for_each_frame(&args.sfc, scenario, &mut engine, |f| {
            if f.look_alike_in_view() {
                return;
            }
            let mut blocks = Vec::new();
            match args.select {
                Select::Occluded => {
                    if !f.target_occluded() {
                        return;
                    }
                    selected += 1;
                    if f.values.iter().all(|v| *v == 0.0) {
                        return;
                    }
                    flagged += 1;
                    let rgb = target_rgb(f);
                    for i in 0..f.values.len() {
                        if f.values[i] > 0.0 {
                            let cell = (i % GRID, i / GRID);
                            blocks.push(label_block(f, cell, "non-zero block", rgb));
                        }
                    }
                }
                Select::Missed => {
                    if !f.target_visible() {
                        return;
                    }
                    selected += 1;
                    if f.arg_max_on_target() {
                        return;
                    }
                    flagged += 1;
                    let rgb = target_rgb(f);
                    let (arg, zero) = f.arg_max();
                    if let Some(cell) = f.truth.block {
                        blocks.push(label_block(f, cell, "the target's block", rgb));
                    }
                    if !zero {
                        blocks.push(label_block(f, (arg % GRID, arg / GRID), "the arg-max", rgb));
                    }
                }
            }
            if let Some(top) = blocks
                .iter_mut()
                .max_by(|a, b| a.value.total_cmp(&b.value).then(a.raw.total_cmp(&b.raw)))
            {
                top.top = true;
            }
            if let (Some(dir), None) = (&args.images, &image_error) {
                if !blocks.is_empty() {
                    image_error = write_image(dir, &scenario.name, f, &blocks).err();
                }
            }
            lines.extend(blocks);
        })?;
        if let Some(e) = image_error {
            return Err(e);
        }
        match args.select {
            Select::Occluded => println!(
                "{}: {flagged} of {selected} occluded frames with no look-alike in view have a \
                 non-zero map ({} blocks)\n",
                scenario.name,
                lines.len()
            ),
            Select::Missed => println!(
                "{}: {flagged} of {selected} visible frames with no look-alike in view have \
                 the arg-max off the target\n",
                scenario.name,
            ),
        }
        table(
            "object the block shows (majority of its pixels)",
            &lines,
            |b| format!("{}: {}", b.role, b.kind),
        );
        table(
            "walker pixels in the block or its 8 neighbours",
            &lines,
            |b| format!("{}: {}", b.role, b.walker()),
        );
        if args.frames {
            for b in &lines {
                let second = b
                    .second
                    .as_ref()
                    .map(|(k, s)| format!("; then {k} {:.0} %", 100.0 * s))
                    .unwrap_or_default();
                println!(
                    "{} seed {} step {} {} ({}, {}) value {:.3} raw {:.3}: {} {:.0} %{second}; \
                     mean RGB {:?}; target / look-alike pixels in the block {} / {}, in the \
                     3x3 blocks {} / {}; the target shows {} of {} pixels, mean RGB {:?}",
                    scenario.name,
                    b.seed,
                    b.step,
                    b.role,
                    b.col,
                    b.row,
                    b.value,
                    b.raw,
                    b.kind,
                    100.0 * b.share,
                    b.mean_rgb,
                    b.target_own,
                    b.lookalike_own,
                    b.target_px,
                    b.lookalike_px,
                    b.target_shown.0,
                    b.target_shown.1,
                    b.target_rgb,
                );
            }
            println!();
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = <Args as clap::Parser>::parse();
    cel_evaluation::finish("cel-explain-sfc", run(&args))
}
