//! The frames the perception (SFC) evaluations look at, and their truth by pixel: shared by
//! `cel-eval-sfc` (quality per scenario) and `cel-explain-sfc` (what its misses show), so both
//! see the same frames and call a target "visible" or a look-alike "in view" the same way.
//!
//! Frames: `seeds` seeds per scenario (100, 101, ...), every third frame of up to `max_steps`
//! (900) steps,
//! the UAV flown by the truth-steered reference controller so the target stays in view. Every
//! frame is rendered with labels (`Simulation::render_labelled`, the same image the pipeline
//! gets), so the truth is what the pixels show:
//! - the target is **visible** when at least `VISIBLE_SHARE` of the pixels it would cover with
//!   nothing in front of it show it, and **occluded** when its centre is in the image and no
//!   pixel shows it;
//! - a look-alike is **in view** when any pixel shows it, and **near** when such a pixel is
//!   within `NEAR_BLOCKS` blocks of the target's block.

use cel_perception::{PerceptionConfig, SimilarityEngine};
use cel_simulator::oracle::oracle_action;
use cel_simulator::{FrameTruth, LabelledPixels, PixelShows, Scenario, Simulation};
use shared_types::{episode_status, FlightAction, Message, Templates, GRID, GRID_CELLS};

/// The share of its unoccluded footprint the target must show to count as visible.
pub const VISIBLE_SHARE: f32 = 0.9;
/// A look-alike is "near" the target within this many blocks (Chebyshev distance).
pub const NEAR_BLOCKS: usize = 4;
/// With `--altitude`, frames are evaluated once the UAV is this close to it, metres.
pub const ALTITUDE_TOLERANCE_M: f32 = 0.5;
/// Every this many steps a frame is evaluated.
pub const FRAME_EVERY: u32 = 3;

/// The options both tools share.
#[derive(clap::Args, Debug, Clone)]
pub struct SfcArgs {
    /// Similarity threshold (default: the stage's default; the pipelines use 0.7).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Sample every N-th pixel in x and y (default: the stage's default; the pipelines use 2).
    #[arg(long)]
    pub pixel_step: Option<usize>,
    /// Perception configuration overrides, KEY=VALUE in TOML syntax (a `[stage]` field of
    /// docs/perception.md), e.g. `--set background_exponent=0.5`; `--threshold` and
    /// `--pixel-step` win over them.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Seeds per scenario (100, 101, ...).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Steps per episode at most (every third frame is evaluated).
    #[arg(long, default_value_t = 900)]
    pub max_steps: u32,
    /// Fly the reference controller at this altitude, metres, instead of the start altitude
    /// (it climbs or descends on every second step until within 0.5 m, re-centring on the
    /// others; frames are evaluated once it is there). Rule 1's watch flies at 36 m.
    #[arg(long)]
    pub altitude: Option<f32>,
    /// Scenario files.
    #[arg(required = true)]
    pub scenarios: Vec<String>,
}

impl SfcArgs {
    /// The perception engine these options ask for.
    pub fn engine(&self) -> Result<SimilarityEngine, String> {
        let mut cfg: PerceptionConfig =
            toml::from_str(&self.set.join("\n")).map_err(|e| format!("--set: {e}"))?;
        if let Some(t) = self.threshold {
            cfg.threshold = t;
        }
        if let Some(p) = self.pixel_step {
            cfg.pixel_step = p;
        }
        SimilarityEngine::new(cfg).map_err(|e| format!("perception configuration: {e}"))
    }
}

/// Which walker pixels fall in each block: the target's body (`SceneLabel::is_target_body`)
/// and look-alikes.
#[derive(Debug, Clone)]
pub struct BlockPixels {
    pub target: [u32; GRID_CELLS],
    pub look_alike: [u32; GRID_CELLS],
}

impl BlockPixels {
    fn count(labels: &LabelledPixels) -> Self {
        let (w, h) = (labels.width(), labels.height());
        let mut out = BlockPixels {
            target: [0; GRID_CELLS],
            look_alike: [0; GRID_CELLS],
        };
        for v in 0..h {
            let row = v * GRID / h.max(1);
            for u in 0..w {
                let col = u * GRID / w.max(1);
                if let PixelShows::Object(l) = labels.at(u, v) {
                    if l.is_target_body() {
                        out.target[row * GRID + col] += 1;
                    } else if l.is_look_alike() {
                        out.look_alike[row * GRID + col] += 1;
                    }
                }
            }
        }
        out
    }
}

/// One evaluated frame and its truth.
pub struct SfcFrame<'a> {
    pub sim: &'a Simulation,
    pub seed: u64,
    pub truth: FrameTruth,
    pub rgb: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub labels: &'a LabelledPixels,
    /// The published map (after the threshold) and the scores before it.
    pub values: &'a [f32; GRID_CELLS],
    pub raw: &'a [f32; GRID_CELLS],
    /// Pixels showing the target's body (the sum of `blocks.target`), and those it would
    /// cover with nothing in front of it.
    pub target_pixels: usize,
    pub target_footprint: usize,
    pub blocks: BlockPixels,
}

impl SfcFrame<'_> {
    /// The share of its footprint the target shows (0 when it has none in the image).
    pub fn visible_share(&self) -> f32 {
        if self.target_footprint == 0 {
            0.0
        } else {
            self.target_pixels as f32 / self.target_footprint as f32
        }
    }

    /// At least `VISIBLE_SHARE` of the target shows, and its centre is in the image.
    pub fn target_visible(&self) -> bool {
        self.truth.block.is_some() && self.visible_share() >= VISIBLE_SHARE
    }

    /// The target's centre is in the image, its body would show there, and no pixel shows it.
    pub fn target_occluded(&self) -> bool {
        self.truth.in_image && self.target_footprint > 0 && self.target_pixels == 0
    }

    /// Some pixel shows a look-alike.
    pub fn look_alike_in_view(&self) -> bool {
        self.blocks.look_alike.iter().any(|&n| n > 0)
    }

    /// Some pixel within `NEAR_BLOCKS` blocks of the target's block shows a look-alike.
    pub fn look_alike_near(&self) -> bool {
        let Some((tc, tr)) = self.truth.block else {
            return self.look_alike_in_view();
        };
        (0..GRID_CELLS).any(|i| {
            self.blocks.look_alike[i] > 0
                && (i % GRID).abs_diff(tc) <= NEAR_BLOCKS
                && (i / GRID).abs_diff(tr) <= NEAR_BLOCKS
        })
    }

    /// The arg-max block of the published map (index), and whether the map is all zero.
    pub fn arg_max(&self) -> (usize, bool) {
        let arg = (0..GRID_CELLS)
            .max_by(|&a, &b| self.values[a].total_cmp(&self.values[b]))
            .unwrap_or(0);
        (arg, self.values[arg] <= 0.0)
    }

    /// The arg-max is non-zero and within one block of the target's block.
    pub fn arg_max_on_target(&self) -> bool {
        let (arg, zero) = self.arg_max();
        match self.truth.block {
            Some((tc, tr)) if !zero => {
                (arg % GRID).abs_diff(tc) <= 1 && (arg / GRID).abs_diff(tr) <= 1
            }
            _ => false,
        }
    }

    /// The best raw score within one block of the target's block.
    pub fn raw_near_target(&self) -> f32 {
        let Some((tc, tr)) = self.truth.block else {
            return 0.0;
        };
        let mut best = 0.0f32;
        for r in tr.saturating_sub(1)..(tr + 2).min(GRID) {
            for c in tc.saturating_sub(1)..(tc + 2).min(GRID) {
                best = best.max(self.raw[r * GRID + c]);
            }
        }
        best
    }

    /// Pixel bounds of block (col, row): u0..u1, v0..v1.
    pub fn block_bounds(&self, col: usize, row: usize) -> (usize, usize, usize, usize) {
        let (w, h) = (self.width, self.height);
        // The inverse of `BlockPixels::count`'s u * GRID / w.
        let lo = |k: usize, n: usize| (k * n).div_ceil(GRID);
        (lo(col, w), lo(col + 1, w), lo(row, h), lo(row + 1, h))
    }
}

/// Runs the frames of one scenario through `engine`, calling `visit` on each.
pub fn for_each_frame(
    args: &SfcArgs,
    scenario: &Scenario,
    engine: &mut SimilarityEngine,
    mut visit: impl FnMut(&SfcFrame<'_>),
) -> Result<(), String> {
    let (w, h) = (
        scenario.uav.image_width as usize,
        scenario.uav.image_height as usize,
    );
    let mut rgb = vec![0u8; w * h * 3];
    let mut labels = LabelledPixels::new();
    let mut templates: Box<Templates> = Message::boxed_zeroed();
    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    for k in 0..args.seeds {
        let seed = 100 + k;
        let mut sim = Simulation::new(scenario, seed);
        sim.templates(&mut templates, 48);
        engine
            .set_templates(&templates)
            .map_err(|e| format!("{}: templates: {e}", scenario.name))?;
        while sim.status == episode_status::RUNNING && sim.step < args.max_steps {
            let off_altitude = args
                .altitude
                .is_some_and(|z| (z - sim.uav.z).abs() > ALTITUDE_TOLERANCE_M);
            if sim.step.is_multiple_of(FRAME_EVERY) && !off_altitude {
                sim.render_labelled(&mut rgb, w * 3, &mut labels);
                let target_footprint = sim.target_footprint_pixels();
                if engine
                    .compute(&rgb, w, h, w * 3, &mut values, &mut best)
                    .is_ok()
                {
                    let raw = *engine.raw_values();
                    let blocks = BlockPixels::count(&labels);
                    let frame = SfcFrame {
                        sim: &sim,
                        seed,
                        truth: *sim.truth(),
                        rgb: &rgb,
                        width: w,
                        height: h,
                        labels: &labels,
                        values: &values,
                        raw: &raw,
                        target_pixels: blocks.target.iter().map(|&n| n as usize).sum(),
                        target_footprint,
                        blocks,
                    };
                    visit(&frame);
                }
            }
            let a = match args.altitude {
                Some(z) if off_altitude && sim.step.is_multiple_of(2) => Some(if z > sim.uav.z {
                    FlightAction::Up
                } else {
                    FlightAction::Down
                }),
                _ => oracle_action(&sim),
            };
            sim.apply(a);
        }
    }
    Ok(())
}

/// Loads a scenario file, with the error naming it.
pub fn load_scenario(path: &str) -> Result<Scenario, String> {
    Scenario::load(std::path::Path::new(path), &[]).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args_for(max_steps: u32) -> SfcArgs {
        SfcArgs {
            threshold: Some(0.7),
            pixel_step: Some(2),
            set: vec!["background_exponent = 0.5".into()],
            seeds: 1,
            max_steps,
            altitude: None,
            scenarios: Vec::new(),
        }
    }
    #[test]
    fn an_unhidden_target_alone_is_visible_and_found_in_every_frame() {
        let scenario = Scenario::parse(
            "alone.toml",
            "[target]\nroute_length_m = 15.0\npause_probability = 0.0\n[buildings]\ncount = 0\n[trees]\ncount = 0\n",
            &[],
        )
        .expect("scenario");
        let args = args_for(90);
        let mut engine = args.engine().expect("engine");
        let (mut frames, mut visible, mut hits, mut look_alikes) = (0, 0, 0, 0);
        for_each_frame(&args, &scenario, &mut engine, |f| {
            frames += 1;
            visible += f.target_visible() as usize;
            hits += f.arg_max_on_target() as usize;
            look_alikes += f.look_alike_in_view() as usize;
            assert!(!f.target_occluded(), "step {}", f.sim.step);
            assert!(f.target_pixels <= f.target_footprint);
        })
        .expect("frames");
        assert_eq!(frames, 30);
        assert_eq!(look_alikes, 0);
        assert!(visible >= 28, "{visible} of {frames} visible");
        assert!(
            hits >= visible - 1,
            "{hits} hits of {visible} visible frames"
        );
    }

    #[test]
    fn with_an_altitude_frames_are_evaluated_only_once_the_uav_flies_there() {
        let scenario = Scenario::parse(
            "alone.toml",
            "[target]\nroute_length_m = 40.0\npause_probability = 0.0\n[buildings]\ncount = 0\n[trees]\ncount = 0\n",
            &[],
        )
        .expect("scenario");
        let mut args = args_for(600);
        args.altitude = Some(24.0);
        let mut engine = args.engine().expect("engine");
        let (mut frames, mut first_step, mut visible) = (0, None, 0);
        for_each_frame(&args, &scenario, &mut engine, |f| {
            frames += 1;
            first_step.get_or_insert(f.sim.step);
            visible += f.target_visible() as usize;
            assert!(
                (f.sim.uav.z - 24.0).abs() <= ALTITUDE_TOLERANCE_M,
                "step {} at {} m",
                f.sim.step,
                f.sim.uav.z
            );
        })
        .expect("frames");
        // From 12 m, one vertical step every second step: no frame before 2 (24 - 12 - 0.5) /
        // the vertical step, and the target still in view up there.
        let climb = 2.0 * (24.0 - 12.0 - ALTITUDE_TOLERANCE_M) / scenario.steps.vertical_m;
        assert!(
            first_step.is_some_and(|s| s as f32 >= climb - 2.0),
            "{first_step:?}"
        );
        assert!(
            frames > 50 && visible * 2 > frames,
            "{visible} of {frames} visible"
        );
    }

    #[test]
    fn look_alikes_beside_the_route_are_seen_in_view_by_their_pixels() {
        let scenario = Scenario::parse(
            "crowd.toml",
            "[buildings]\ncount = 0\n[trees]\ncount = 0\n[distractors]\ncount = 6\nnear_route = 6\n",
            &[],
        )
        .expect("scenario");
        let args = args_for(150);
        let mut engine = args.engine().expect("engine");
        let (mut in_view, mut near, mut frames) = (0, 0, 0);
        for_each_frame(&args, &scenario, &mut engine, |f| {
            frames += 1;
            let seen = f.look_alike_in_view();
            in_view += seen as usize;
            near += f.look_alike_near() as usize;
            // Near implies in view; in view means some block holds look-alike pixels.
            assert!(!f.look_alike_near() || seen);
            assert_eq!(seen, f.labels.look_alike_pixels() > 0);
        })
        .expect("frames");
        assert!(
            in_view > 0 && near > 0,
            "{in_view} in view, {near} near, of {frames}"
        );
    }

    #[test]
    fn block_bounds_invert_the_block_of_a_pixel() {
        for (w, h) in [(480usize, 480usize), (640, 480), (100, 70)] {
            let labels = LabelledPixels::new();
            let values = [0.0; GRID_CELLS];
            let scenario = Scenario::parse("t.toml", "", &[]).expect("scenario");
            let sim = Simulation::new(&scenario, 1);
            let frame = SfcFrame {
                sim: &sim,
                seed: 1,
                truth: FrameTruth::default(),
                rgb: &[],
                width: w,
                height: h,
                labels: &labels,
                values: &values,
                raw: &values,
                target_pixels: 0,
                target_footprint: 0,
                blocks: BlockPixels {
                    target: [0; GRID_CELLS],
                    look_alike: [0; GRID_CELLS],
                },
            };
            for col in 0..GRID {
                let (u0, u1, _, _) = frame.block_bounds(col, 0);
                assert!(u0 < u1, "{w}: block {col} is empty");
                for u in u0..u1 {
                    assert_eq!(u * GRID / w, col, "{w}: pixel {u}");
                }
            }
            for row in 0..GRID {
                let (_, _, v0, v1) = frame.block_bounds(0, row);
                for v in v0..v1 {
                    assert_eq!(v * GRID / h, row, "{h}: pixel row {v}");
                }
            }
        }
    }
}
