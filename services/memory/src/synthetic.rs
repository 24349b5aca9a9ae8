//! Synthetic similarity-map sequences with ground truth, for tests, benchmarks and the
//! measurements in docs/memory.md (the simulator's sequences come later).
//!
//! A UAV follows a target on the ground plane z = 0 at a known pose (altitude, heading and
//! position wobble, so the target moves across the image and changes scale); the target is a
//! persistent blob at its projected grid position; transient distractors appear at random
//! ground points in view for 1..=`distractor_life_max` frames; every block is at least uniform
//! noise, and values below a perception-like floor are zeroed. Deterministic for a given seed.

use crate::config::MemoryConfig;
use crate::projection::{GeometryError, View};
use shared_types::geometry::intrinsics_for;
use shared_types::{Header, Message, SimilarityMap, UavPose, GRID, GRID_CELLS};

/// Parameters of one synthetic sequence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneConfig {
    pub frames: usize,
    pub seed: u64,
    pub run_id: u64,
    pub episode: u32,
    pub first_frame_id: u64,
    /// Square image side, pixels.
    pub image_side: u32,
    pub hfov_deg: f32,
    pub pitch_deg: f32,
    pub altitude_m: f32,
    /// Altitude oscillation amplitude (scale changes), metres.
    pub altitude_swing_m: f32,
    pub target_start: [f32; 2],
    /// Target motion per frame, metres.
    pub target_velocity: [f32; 2],
    /// Mean similarity of the target's block and its frame-to-frame jitter (+-).
    pub target_value: f32,
    pub target_jitter: f32,
    /// Width of a blob, blocks.
    pub blob_sigma_blocks: f32,
    /// Offset of the UAV from the ideal follow point, metres, and its period, frames.
    pub follow_wobble_m: f32,
    pub wobble_period_frames: f32,
    /// Heading oscillation amplitude, degrees, and its period, frames.
    pub yaw_swing_deg: f32,
    pub yaw_period_frames: f32,
    /// Expected number of new transient distractors per frame.
    pub distractor_rate: f32,
    /// A distractor lives 1..=this many frames.
    pub distractor_life_max: u32,
    /// Distractor similarity range.
    pub distractor_value: [f32; 2],
    /// Distractors appear at least this far from the target, blocks.
    pub distractor_min_distance_blocks: f32,
    /// Every block is at least uniform noise in [0, amplitude); values below `noise_floor` are
    /// zeroed (perception's similarity threshold).
    pub noise_amplitude: f32,
    pub noise_floor: f32,
}

impl SceneConfig {
    /// A clean sequence: the target and low noise, no distractors.
    pub fn clean(seed: u64) -> Self {
        SceneConfig {
            frames: 300,
            seed,
            run_id: 1,
            episode: 0,
            first_frame_id: 0,
            image_side: 480,
            hfov_deg: 70.0,
            pitch_deg: 50.0,
            altitude_m: 20.0,
            altitude_swing_m: 3.0,
            target_start: [0.0, 0.0],
            target_velocity: [0.05, 0.02],
            target_value: 0.8,
            target_jitter: 0.1,
            blob_sigma_blocks: 0.6,
            follow_wobble_m: 4.0,
            wobble_period_frames: 40.0,
            yaw_swing_deg: 10.0,
            yaw_period_frames: 60.0,
            distractor_rate: 0.0,
            distractor_life_max: 2,
            distractor_value: [0.7, 1.0],
            distractor_min_distance_blocks: 3.0,
            noise_amplitude: 0.4,
            noise_floor: 0.15,
        }
    }

    /// Intense interference: on average 1.5 new transient distractors per frame, as similar
    /// as the target or more (0.7..1.0, the paper's "intense" is > 0.9).
    pub fn interference(seed: u64) -> Self {
        SceneConfig {
            distractor_rate: 1.5,
            ..Self::clean(seed)
        }
    }

    /// Interference with fast UAV motion: the target crosses a block or more per frame in the
    /// image.
    pub fn fast_motion(seed: u64) -> Self {
        SceneConfig {
            follow_wobble_m: 6.0,
            wobble_period_frames: 8.0,
            yaw_period_frames: 10.0,
            yaw_swing_deg: 15.0,
            ..Self::interference(seed)
        }
    }
}

/// A distractor present in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticDistractor {
    pub id: u32,
    pub world: [f32; 2],
    /// Its grid position in this frame, if in front of the camera.
    pub grid: Option<[f32; 2]>,
    pub value: f32,
}

/// One frame of a sequence with its ground truth.
#[derive(Debug, Clone)]
pub struct SyntheticFrame {
    pub map: SimilarityMap,
    /// True target ground position, world metres.
    pub target: [f32; 2],
    /// The target's grid position in this frame, if in front of the camera.
    pub target_grid: Option<[f32; 2]>,
    pub distractors: Vec<SyntheticDistractor>,
}

/// The synthetic scenes' generator: the workspace's SplitMix64.
pub use shared_types::rng::SplitMix64 as Rng;

/// The maps of `frames` with the poses withheld (every map claims the first frame's pose), each
/// with the target's ground position re-derived for that pose (`None` where it does not
/// project): the memory cannot compensate the UAV's motion.
pub fn without_motion(
    frames: &[SyntheticFrame],
    mem: &MemoryConfig,
) -> Vec<(SimilarityMap, Option<[f32; 2]>)> {
    let Some(first) = frames.first() else {
        return Vec::new();
    };
    let pose = first.map.pose;
    frames
        .iter()
        .map(|f| {
            let mut map = f.map;
            map.pose = pose;
            let target = View::new(&pose, &map.camera, mem)
                .ok()
                .zip(f.target_grid)
                .and_then(|(v, g)| v.grid_to_ground(g[0], g[1], 0.0));
            (map, target)
        })
        .collect()
}

/// Why [`add_transient`] could not place its distractor.
#[derive(Debug, thiserror::Error)]
pub enum TransientError {
    #[error("target out of view")]
    TargetOutOfView,
    #[error("off the ground")]
    OffTheGround,
    #[error("behind")]
    Behind,
    #[error(transparent)]
    Geometry(#[from] GeometryError),
}

/// Adds Fig. 6a's transient distractor to `frames`: a blob as similar as the target can be
/// (0.95) in the two frames from frame `at`, at the ground point five blocks across the image
/// from where the target is in frame `at`. Returns that ground point.
pub fn add_transient(
    frames: &mut [SyntheticFrame],
    at: usize,
    mem: &MemoryConfig,
) -> Result<[f32; 2], TransientError> {
    let first = frames.get(at).ok_or(TransientError::TargetOutOfView)?;
    let tg = first.target_grid.ok_or(TransientError::TargetOutOfView)?;
    let g = [
        if tg[0] < 7.5 {
            tg[0] + 5.0
        } else {
            tg[0] - 5.0
        },
        tg[1],
    ];
    let view = View::new(&first.map.pose, &first.map.camera, mem)?;
    let world = view
        .grid_to_ground(g[0], g[1], 0.0)
        .ok_or(TransientError::OffTheGround)?;
    for f in frames.iter_mut().skip(at).take(2) {
        let v = View::new(&f.map.pose, &f.map.camera, mem)?;
        let gg = v.ground_to_grid(world, 0.0).ok_or(TransientError::Behind)?;
        add_blob(&mut f.map.values, gg, 0.95, 0.6);
    }
    Ok(world)
}

/// The UAV pose of frame `t` following `target`.
pub fn follow_pose(cfg: &SceneConfig, t: usize, target: [f32; 2]) -> UavPose {
    use std::f32::consts::TAU;
    let tf = t as f32;
    let yaw = 0.4 + cfg.yaw_swing_deg.to_radians() * (TAU * tf / cfg.yaw_period_frames).sin();
    let z =
        cfg.altitude_m + cfg.altitude_swing_m * (TAU * tf / (1.7 * cfg.wobble_period_frames)).sin();
    let look = z / cfg.pitch_deg.to_radians().tan();
    let w = cfg.follow_wobble_m;
    let p = cfg.wobble_period_frames;
    UavPose {
        x: target[0] - look * yaw.cos() + w * (TAU * tf / p).sin(),
        y: target[1] - look * yaw.sin() + w * (TAU * tf / (1.3 * p) + 1.0).sin(),
        z,
        yaw,
    }
}

/// Draws a blob of peak value `v` at grid position `g` (block units) into `values` (max with
/// what is there).
pub fn add_blob(values: &mut [f32; GRID_CELLS], g: [f32; 2], v: f32, sigma: f32) {
    let inv = 1.0 / (2.0 * sigma * sigma);
    for row in 0..GRID {
        for col in 0..GRID {
            let d2 = (col as f32 + 0.5 - g[0]).powi(2) + (row as f32 + 0.5 - g[1]).powi(2);
            let idx = row * GRID + col;
            values[idx] = values[idx].max(v * (-d2 * inv).exp());
        }
    }
}

/// Generates the sequence `cfg` describes.
pub fn generate(cfg: &SceneConfig) -> Vec<SyntheticFrame> {
    let mut rng = Rng::new(cfg.seed);
    let cam = intrinsics_for(
        cfg.image_side,
        cfg.image_side,
        cfg.hfov_deg.to_radians(),
        cfg.pitch_deg.to_radians(),
    );
    let mem_cfg = MemoryConfig::default();
    let mut live: Vec<(SyntheticDistractor, u32)> = Vec::new();
    let mut next_id = 1u32;
    let mut frames = Vec::with_capacity(cfg.frames);
    for t in 0..cfg.frames {
        let target = [
            cfg.target_start[0] + cfg.target_velocity[0] * t as f32,
            cfg.target_start[1] + cfg.target_velocity[1] * t as f32,
        ];
        let pose = follow_pose(cfg, t, target);
        let Ok(view) = View::new(&pose, &cam, &mem_cfg) else {
            continue;
        };
        let target_grid = view.ground_to_grid(target, 0.0);
        // Age the distractors, then spawn new ones.
        live.retain_mut(|(_, life)| {
            *life = life.saturating_sub(1);
            *life > 0
        });
        let rate = cfg.distractor_rate.max(0.0);
        let mut spawn = rate.floor() as u32;
        if rng.unit() < rate.fract() {
            spawn += 1;
        }
        for _ in 0..spawn {
            for _attempt in 0..16 {
                let g = [
                    rng.range(0.5, GRID as f32 - 0.5),
                    rng.range(0.5, GRID as f32 - 0.5),
                ];
                let far = target_grid.is_none_or(|tg| {
                    (g[0] - tg[0]).hypot(g[1] - tg[1]) >= cfg.distractor_min_distance_blocks
                });
                if !far {
                    continue;
                }
                if let Some(world) = view.grid_to_ground(g[0], g[1], 0.0) {
                    let life = 1 + (rng.unit() * cfg.distractor_life_max.max(1) as f32) as u32;
                    let value = rng.range(cfg.distractor_value[0], cfg.distractor_value[1]);
                    live.push((
                        SyntheticDistractor {
                            id: next_id,
                            world,
                            grid: None,
                            value,
                        },
                        life.min(cfg.distractor_life_max.max(1)),
                    ));
                    next_id += 1;
                    break;
                }
            }
        }
        let mut map = SimilarityMap::zeroed();
        map.header = Header {
            run_id: cfg.run_id,
            episode: cfg.episode,
            frame_id: cfg.first_frame_id + t as u64,
            capture_ns: (cfg.first_frame_id + t as u64) * shared_types::FRAME_PERIOD_NS,
            ..Header::default()
        };
        map.pose = pose;
        map.camera = cam;
        let mut values = [0.0f32; GRID_CELLS];
        if let Some(g) = target_grid {
            let v = (cfg.target_value + rng.range(-cfg.target_jitter, cfg.target_jitter))
                .clamp(0.0, 1.0);
            add_blob(&mut values, g, v, cfg.blob_sigma_blocks);
        }
        let mut distractors = Vec::with_capacity(live.len());
        for (d, _) in live.iter_mut() {
            d.grid = view.ground_to_grid(d.world, 0.0);
            if let Some(g) = d.grid {
                add_blob(&mut values, g, d.value, cfg.blob_sigma_blocks);
            }
            distractors.push(*d);
        }
        for v in values.iter_mut() {
            let n = (*v).max(rng.range(0.0, cfg.noise_amplitude)).min(1.0);
            *v = if n < cfg.noise_floor { 0.0 } else { n };
        }
        map.values = values;
        frames.push(SyntheticFrame {
            map,
            target,
            target_grid,
            distractors,
        });
    }
    frames
}
