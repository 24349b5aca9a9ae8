//! Evaluation of the memory on a sequence of (similarity map, true target ground position):
//! the share of frames whose arg-max is the true target and the number of pseudo-peaks, for
//! the raw map S_t^raw and the fused map S_t (paper, Results, Fig. 6a: "the real task target
//! becomes maximally highlighted, while the number of pseudo-targets is minimized").

use crate::config::{ConfigError, MemoryConfig, PeakConfig};
use crate::memory::SequentialMemory;
use crate::peaks::{arg_max, for_each_peak};
use crate::projection::View;
use serde::{Deserialize, Serialize};
use shared_types::{FusedState, Message, SimilarityMap, GRID, GRID_CELLS};

/// How the metrics are scored.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// The arg-max (or a peak) is the true target when its block is within this Chebyshev
    /// distance of the target's block. Default 1 (the target's blob spans about 3x3 blocks).
    pub hit_radius_blocks: u32,
    /// A peak other than the true one counts as a pseudo-peak at this value or above.
    /// Default 0.5 (below the 0.55 the paper calls interference).
    pub pseudo_threshold: f32,
    /// Peak extraction used for counting (all peaks, not only the 8 of m_t).
    pub peaks: PeakConfig,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            hit_radius_blocks: 1,
            pseudo_threshold: 0.5,
            peaks: PeakConfig::default(),
        }
    }
}

/// Totals over one sequence.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SequenceMetrics {
    pub frames: u64,
    /// Frames whose true target projects into the image (the denominator of the hit shares).
    pub scored_frames: u64,
    pub raw_hits: u64,
    pub fused_hits: u64,
    pub raw_pseudo_peaks: u64,
    pub fused_pseudo_peaks: u64,
    /// Updates that returned an error (scored on the safe state they still produce).
    pub memory_errors: u64,
    pub resets: u64,
    pub gaps: u64,
}

impl SequenceMetrics {
    fn share(n: u64, d: u64) -> f64 {
        if d == 0 {
            0.0
        } else {
            n as f64 / d as f64
        }
    }
    /// Share of scored frames whose raw arg-max is the true target.
    pub fn raw_hit_share(&self) -> f64 {
        Self::share(self.raw_hits, self.scored_frames)
    }
    /// Share of scored frames whose fused arg-max is the true target.
    pub fn fused_hit_share(&self) -> f64 {
        Self::share(self.fused_hits, self.scored_frames)
    }
    /// Pseudo-peaks per frame in the raw maps.
    pub fn raw_pseudo_per_frame(&self) -> f64 {
        Self::share(self.raw_pseudo_peaks, self.frames)
    }
    /// Pseudo-peaks per frame in the fused maps.
    pub fn fused_pseudo_per_frame(&self) -> f64 {
        Self::share(self.fused_pseudo_peaks, self.frames)
    }
    /// Adds another sequence's totals.
    pub fn add(&mut self, o: &SequenceMetrics) {
        self.frames += o.frames;
        self.scored_frames += o.scored_frames;
        self.raw_hits += o.raw_hits;
        self.fused_hits += o.fused_hits;
        self.raw_pseudo_peaks += o.raw_pseudo_peaks;
        self.fused_pseudo_peaks += o.fused_pseudo_peaks;
        self.memory_errors += o.memory_errors;
        self.resets += o.resets;
        self.gaps += o.gaps;
    }
}

/// Scores one map against the target's block (col, row), if known: whether its arg-max is
/// within `eval.hit_radius_blocks` of it, and its pseudo-peaks (peaks of at least
/// `eval.pseudo_threshold` farther than that from it; all of them without a target block).
pub fn score_map(
    values: &[f32; GRID_CELLS],
    target: Option<(usize, usize)>,
    eval: &EvalConfig,
) -> (bool, u64) {
    let r = eval.hit_radius_blocks as usize;
    let near = |idx: usize| {
        target.is_some_and(|(tc, tr)| {
            let (c, row) = (idx % GRID, idx / GRID);
            c.abs_diff(tc) <= r && row.abs_diff(tr) <= r
        })
    };
    let hit = arg_max(values).is_some_and(near);
    let mut pseudo = 0;
    for_each_peak(values, &eval.peaks, |idx, v| {
        if v >= eval.pseudo_threshold && !near(idx) {
            pseudo += 1;
        }
    });
    (hit, pseudo)
}

/// Runs `frames` (map, true target ground position if known) through a fresh memory with
/// `memory` and scores raw and fused maps. The target's block in each frame comes from
/// projecting its ground position with the map's pose and camera.
pub fn evaluate_sequence<'a, I>(
    memory: &MemoryConfig,
    eval: &EvalConfig,
    frames: I,
) -> Result<SequenceMetrics, ConfigError>
where
    I: IntoIterator<Item = (&'a SimilarityMap, Option<[f32; 2]>)>,
{
    eval.peaks.validate()?;
    let mut mem = Box::new(SequentialMemory::new(*memory)?);
    let mut out: Box<FusedState> = Box::new(FusedState::zeroed());
    let mut m = SequenceMetrics::default();
    for (map, target) in frames {
        m.frames += 1;
        if mem.update(map, &mut out).is_err() {
            m.memory_errors += 1;
        }
        let block = match (View::new(&map.pose, &map.camera, memory), target) {
            (Ok(view), Some(t)) => view.ground_to_block(t, memory.ground_z),
            _ => None,
        };
        if block.is_some() {
            m.scored_frames += 1;
        }
        let (raw_hit, raw_pseudo) = score_map(&out.raw, block, eval);
        let (fused_hit, fused_pseudo) = score_map(&out.fused, block, eval);
        m.raw_hits += raw_hit as u64;
        m.fused_hits += fused_hit as u64;
        m.raw_pseudo_peaks += raw_pseudo;
        m.fused_pseudo_peaks += fused_pseudo;
    }
    m.resets = mem.stats().resets;
    m.gaps = mem.stats().gaps;
    Ok(m)
}
