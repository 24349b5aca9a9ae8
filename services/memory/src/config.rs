//! Configuration of the sequential cognitive memory (SCM).
//!
//! The paper fixes the history length (k + 1 = 5, `shared_types::HISTORY`) and the map size;
//! every other threshold, weight and size of peak cognition and fake peak elimination is left
//! open by the paper and lives here. docs/memory.md gives the reason for each default.

use serde::{Deserialize, Serialize};

/// Peak cognition: which blocks of a similarity map count as peaks (paper, Results, SCM:
/// "extracts the peak values and their corresponding location information").
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PeakConfig {
    /// A block is a peak only if its value is at least this. Default 0.3: low enough for a
    /// partly occluded target, well below the 0.55 the paper calls interference, and above
    /// most background similarity, so the 8 slots of m_t go to candidates, not noise.
    pub min_value: f32,
    /// Half-width of the square neighbourhood a peak must dominate, in blocks (1 = 3x3).
    /// Default 1. Allowed 1..=7.
    pub neighbourhood: u32,
}

impl Default for PeakConfig {
    fn default() -> Self {
        PeakConfig {
            min_value: 0.3,
            neighbourhood: 1,
        }
    }
}

/// Everything the memory stage reads from the `[stage]` section of its configuration.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryConfig {
    /// EL(EA) mode: no fusion and no history; `fused` = `raw`, `history_len` = 0. Default false.
    pub passthrough: bool,
    /// Peak cognition of the raw and of the fused map.
    pub peaks: PeakConfig,
    /// Height of the ground plane the target walks on, world metres. Default 0.
    pub ground_z: f32,
    /// Width in pixels of the image the map was computed from; 0 = derive it from the
    /// camera as 2 * cx (the contract's `SimilarityMap` carries no image size). Default 0.
    pub image_width: u32,
    /// Height in pixels; 0 = 2 * cy. Default 0.
    pub image_height: u32,
    /// sigma_d: proximity scale of a query to a projected history key, in blocks of the
    /// current view. Default 1.0 (peaks sit at block centres, so a static target projected
    /// from another view lands up to ~0.7 blocks off).
    pub match_sigma_blocks: f32,
    /// sigma_v: value-agreement scale between a query and a key. Default 0.25.
    pub value_sigma: f32,
    /// r_null: distance at which a key is as likely as "nothing" (the null key of the
    /// attention), in blocks. Default 2.0.
    pub null_distance_blocks: f32,
    /// gamma: weight of a history entry of real age a frames is gamma^a. Default 0.8.
    pub recency_decay: f32,
    /// eta: share of the current similarity in a peak's evidence (the rest is retrieved from
    /// the history). Default 0.3.
    pub novelty_weight: f32,
    /// lambda: per-frame decay of a tracked peak's cumulative similarity. Default 0.6.
    pub cumulative_decay: f32,
    /// mu: per-frame decay of a track's persistence P, the slow counterpart of the cumulative
    /// similarity (P <- mu^dt P + (1 - mu) E), which keeps growing over a track's first
    /// ~1 / (1 - mu) frames. Default 0.97.
    pub persistence_decay: f32,
    /// kappa: a track's support in the fused map is scaled by (P_T / P_max)^kappa, its
    /// persistence relative to the most persistent track; 0 = off. Default 8.
    pub dominance_exponent: f32,
    /// A current peak continues a track whose world position projects within this many
    /// blocks of it in the current view. Default 2.0.
    pub track_gate_blocks: f32,
    /// A track whose cumulative similarity falls below this is dropped. Default 0.03.
    pub track_min_cumulative: f32,
    /// A track missed (no peak continued it) for more than this many frames is dropped.
    /// Default 5.
    pub track_max_missed: u32,
    /// alpha: factor of a block with no support in the fused map. Default 0.3.
    pub suppression_floor: f32,
    /// g: factor of a block at a fully supported track (>= 1 lets the true peak grow, as in
    /// Fig. 2b). Default 1.2.
    pub enhancement_gain: f32,
    /// sigma_s: spatial extent of a track's support in the fused map, in blocks. Default 1.0.
    pub support_sigma_blocks: f32,
    /// A gap in frame ids longer than this resets the history (the evidence is too old).
    /// Default 15 (half a second at 30 fps).
    pub max_gap_frames: u64,
    /// The dominant track becomes the landmark when its cumulative similarity reaches this.
    /// Default 0.5.
    pub landmark_min_confidence: f32,
    /// ... and exceeds every other track (farther than `track_gate_blocks`) by this margin.
    /// Default 0.1.
    pub landmark_min_margin: f32,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        MemoryConfig {
            passthrough: false,
            peaks: PeakConfig::default(),
            ground_z: 0.0,
            image_width: 0,
            image_height: 0,
            match_sigma_blocks: 1.0,
            value_sigma: 0.25,
            null_distance_blocks: 2.0,
            recency_decay: 0.8,
            novelty_weight: 0.3,
            cumulative_decay: 0.6,
            persistence_decay: 0.97,
            dominance_exponent: 8.0,
            track_gate_blocks: 2.0,
            track_min_cumulative: 0.03,
            track_max_missed: 5,
            suppression_floor: 0.3,
            enhancement_gain: 1.2,
            support_sigma_blocks: 1.0,
            max_gap_frames: 15,
            landmark_min_confidence: 0.5,
            landmark_min_margin: 0.1,
        }
    }
}

/// A configuration value outside its allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("memory config: {field} = {value} is outside {allowed}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        allowed: &'static str,
    },
}

fn check(
    field: &'static str,
    value: f64,
    ok: bool,
    allowed: &'static str,
) -> Result<(), ConfigError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            allowed,
        })
    }
}

impl PeakConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let v = self.min_value;
        check(
            "peaks.min_value",
            v as f64,
            (0.0..=1.0).contains(&v),
            "[0, 1]",
        )?;
        let n = self.neighbourhood;
        check(
            "peaks.neighbourhood",
            n as f64,
            (1..=7).contains(&n),
            "1..=7",
        )
    }
}

impl MemoryConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.peaks.validate()?;
        let pos = |field, v: f32| check(field, v as f64, v > 0.0, "(0, inf)");
        let unit = |field, v: f32| check(field, v as f64, (0.0..=1.0).contains(&v), "[0, 1]");
        check("ground_z", self.ground_z as f64, true, "a finite number")?;
        check(
            "image_width",
            self.image_width as f64,
            self.image_width <= 100_000,
            "0..=100000",
        )?;
        check(
            "image_height",
            self.image_height as f64,
            self.image_height <= 100_000,
            "0..=100000",
        )?;
        pos("match_sigma_blocks", self.match_sigma_blocks)?;
        pos("value_sigma", self.value_sigma)?;
        pos("null_distance_blocks", self.null_distance_blocks)?;
        pos("track_gate_blocks", self.track_gate_blocks)?;
        pos("support_sigma_blocks", self.support_sigma_blocks)?;
        check(
            "recency_decay",
            self.recency_decay as f64,
            self.recency_decay > 0.0 && self.recency_decay <= 1.0,
            "(0, 1]",
        )?;
        unit("novelty_weight", self.novelty_weight)?;
        check(
            "cumulative_decay",
            self.cumulative_decay as f64,
            (0.0..1.0).contains(&self.cumulative_decay),
            "[0, 1)",
        )?;
        check(
            "persistence_decay",
            self.persistence_decay as f64,
            (0.0..1.0).contains(&self.persistence_decay),
            "[0, 1)",
        )?;
        check(
            "dominance_exponent",
            self.dominance_exponent as f64,
            (0.0..=16.0).contains(&self.dominance_exponent),
            "[0, 16]",
        )?;
        unit("track_min_cumulative", self.track_min_cumulative)?;
        unit("suppression_floor", self.suppression_floor)?;
        check(
            "enhancement_gain",
            self.enhancement_gain as f64,
            self.enhancement_gain >= self.suppression_floor && self.enhancement_gain <= 4.0,
            "[suppression_floor, 4]",
        )?;
        unit("landmark_min_confidence", self.landmark_min_confidence)?;
        unit("landmark_min_margin", self.landmark_min_margin)?;
        Ok(())
    }
}
