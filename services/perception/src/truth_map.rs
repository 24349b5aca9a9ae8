//! A similarity map made from the simulator's truth: a **diagnostic bound, never an agent's
//! perception**. It answers one question of issue 13 (item 3, "what the agent's inputs allow"):
//! how far would the memory, cognition and the policy get if perception were perfect? Run as the
//! `cel-perception-truth` stage in place of `cel-perception` (pipelines
//! `cel-rules-perfect-perception.toml` and `cel-rules-perception-misses-filled.toml`), it
//! reads the `truth` service, which no evaluated stage may use (docs/perception-eval.md,
//! "Perfect perception, as a bound").
//!
//! Two modes:
//! - [`TruthMapMode::Target`]: the map holds the target's block alone, at `value`, on every
//!   frame in which the target is inside the image and at least `min_visible` visible, and is
//!   all zero otherwise. No look-alike, no miss, no false peak.
//! - [`TruthMapMode::FillMisses`]: SFC's own map, with the target's block raised to at least
//!   `value` on those frames. Look-alikes and SFC's false peaks stay; only its misses of the
//!   visible target go.

use serde::Deserialize;
use shared_types::{GRID, GRID_CELLS};

/// Which map [`truth_map`] makes (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TruthMapMode {
    /// The target's block alone.
    #[default]
    Target,
    /// SFC's map with its misses of the visible target filled in.
    FillMisses,
}

/// `[stage.truth]` of `cel-perception-truth`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TruthMapConfig {
    pub mode: TruthMapMode,
    /// Visible share of the target's sample points from which it is "seen" (0.4, the share
    /// `where_lost.py` and docs/perception-eval.md count as visible).
    pub min_visible: f32,
    /// The similarity given to the target's block (0.95: a confident SFC peak).
    pub value: f32,
}

impl Default for TruthMapConfig {
    fn default() -> Self {
        Self {
            mode: TruthMapMode::Target,
            min_visible: 0.4,
            value: 0.95,
        }
    }
}

/// What [`truth_map`] needs of one frame's `Truth`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetInImage {
    pub visible_fraction: f32,
    pub in_image: bool,
    /// Column and row of the target's centre block, or negative when it is outside the image.
    pub block_x: i32,
    pub block_y: i32,
}

impl TargetInImage {
    /// The row-major index of the target's block when it counts as seen under `config`.
    pub fn seen_block(&self, config: &TruthMapConfig) -> Option<usize> {
        let grid = GRID as i32;
        let inside = (0..grid).contains(&self.block_x) && (0..grid).contains(&self.block_y);
        (self.in_image && inside && self.visible_fraction >= config.min_visible)
            .then(|| (self.block_y * grid + self.block_x) as usize)
    }
}

/// Writes the frame's map into `values` (row-major, `values[row * GRID + col]`). `sfc` is SFC's
/// own map of the frame, used by [`TruthMapMode::FillMisses`] (all zero when `None`). Returns
/// whether the target was put on the map.
pub fn truth_map(
    config: &TruthMapConfig,
    target: &TargetInImage,
    sfc: Option<&[f32; GRID_CELLS]>,
    values: &mut [f32; GRID_CELLS],
) -> bool {
    match (config.mode, sfc) {
        (TruthMapMode::FillMisses, Some(own)) => *values = *own,
        _ => values.fill(0.0),
    }
    match target.seen_block(config) {
        Some(i) => {
            values[i] = values[i].max(config.value);
            true
        }
        None => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen_at(col: i32, row: i32) -> TargetInImage {
        TargetInImage {
            visible_fraction: 1.0,
            in_image: true,
            block_x: col,
            block_y: row,
        }
    }

    #[test]
    fn the_target_mode_puts_the_visible_target_alone_on_the_map() {
        let config = TruthMapConfig::default();
        let mut look_alikes = [0.0f32; GRID_CELLS];
        look_alikes[3] = 0.9;
        let mut values = [0.5f32; GRID_CELLS];
        assert!(truth_map(
            &config,
            &seen_at(7, 4),
            Some(&look_alikes),
            &mut values
        ));
        assert_eq!(values[4 * GRID + 7], 0.95);
        assert_eq!(values.iter().filter(|v| **v != 0.0).count(), 1);
    }

    #[test]
    fn a_hidden_or_outside_target_leaves_the_target_map_empty() {
        let config = TruthMapConfig::default();
        let mut values = [0.5f32; GRID_CELLS];
        let mut hidden = seen_at(7, 4);
        hidden.visible_fraction = 0.3;
        assert!(!truth_map(&config, &hidden, None, &mut values));
        assert!(values.iter().all(|v| *v == 0.0));
        let mut outside = seen_at(-1, -1);
        outside.in_image = false;
        assert!(!truth_map(&config, &outside, None, &mut values));
        assert!(values.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn filling_misses_keeps_what_sfc_saw_and_raises_the_target() {
        let config = TruthMapConfig {
            mode: TruthMapMode::FillMisses,
            ..TruthMapConfig::default()
        };
        let mut own = [0.0f32; GRID_CELLS];
        own[3] = 0.9;
        own[4 * GRID + 7] = 0.72;
        own[4 * GRID + 8] = 0.98;
        let mut values = [0.0f32; GRID_CELLS];
        assert!(truth_map(&config, &seen_at(7, 4), Some(&own), &mut values));
        assert_eq!(values[3], 0.9);
        assert_eq!(values[4 * GRID + 7], 0.95);
        assert_eq!(values[4 * GRID + 8], 0.98);
        let mut hidden = seen_at(8, 4);
        hidden.visible_fraction = 0.0;
        assert!(!truth_map(&config, &hidden, Some(&own), &mut values));
        assert_eq!(values, own);
    }
}
