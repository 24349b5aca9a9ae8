//! NBV, the paper's computational next-best-view baseline (Results, "Comparison methods": a
//! method with no training that, from a region-based analysis of the observation, chooses the
//! next viewpoint). The paper gives no equations; what we do (docs/policy.md, "NBV"):
//!
//! - The observation is the current similarity map s_o (15x15), not the memory's fused map:
//!   NBV has no sequential memory.
//! - Regions: the map is cut into 5x5 regions of 3x3 blocks; a region's score is the sum of
//!   its blocks at or above `min_block_value`.
//! - The next view centres the best region: the move that re-centres a point at its offset
//!   from the image centre (the rule the tracker and the truth-steered controller use); a
//!   centred region holds the view.
//! - Nothing scores: the next view is the one turned towards the side where the best region
//!   was last seen (where a target that left the image went), one turn step a frame; before
//!   any sighting, to the left.
//!
//! It takes the strongest region for the target whatever it is, so a look-alike that scores
//! higher draws it away: the paper reports NBV failing completely with ten distractors in
//! Test Scenario-4.

use serde::{Deserialize, Serialize};
use shared_types::state::layout::S_O;
use shared_types::{FlightAction, GRID, NO_ACTION, POLICY_STATE_DIM};

/// Blocks per region side.
const REGION: usize = 3;

/// `[stages.policy.config.nbv]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NbvConfig {
    /// A block below this similarity adds nothing to its region's score. Default 0.3.
    pub min_block_value: f32,
}

impl Default for NbvConfig {
    fn default() -> Self {
        NbvConfig {
            min_block_value: 0.3,
        }
    }
}

/// The next-best-view agent's memory between frames: the side the best region was last seen
/// on (negative left, positive right).
#[derive(Debug, Clone, Default)]
pub struct NextBestView {
    cfg: NbvConfig,
    last_side: f32,
}

impl NextBestView {
    pub fn new(cfg: NbvConfig) -> Self {
        NextBestView {
            cfg,
            last_side: 0.0,
        }
    }

    /// Forgets the episode.
    pub fn reset(&mut self) {
        self.last_side = 0.0;
    }

    /// The best region of the observation: its centre as a normalised offset from the image
    /// centre (right, down), or `None` when no block reaches `min_block_value`.
    pub fn best_region(&self, s: &[f32; POLICY_STATE_DIM]) -> Option<(f32, f32)> {
        let regions = GRID / REGION;
        let mut best: Option<(f32, usize, usize)> = None;
        for ry in 0..regions {
            for rx in 0..regions {
                let mut score = 0.0f32;
                for y in ry * REGION..(ry + 1) * REGION {
                    for x in rx * REGION..(rx + 1) * REGION {
                        let v = s[S_O + y * GRID + x];
                        if v.is_finite() && v >= self.cfg.min_block_value {
                            score += v;
                        }
                    }
                }
                if score > 0.0 && best.is_none_or(|(b, _, _)| score > b) {
                    best = Some((score, rx, ry));
                }
            }
        }
        best.map(|(_, rx, ry)| {
            let centre = |r: usize| ((r * REGION) as f32 + REGION as f32 / 2.0) / GRID as f32 - 0.5;
            (centre(rx), centre(ry))
        })
    }

    /// The action index for state `s` (raw, as cognition flattens it), or `NO_ACTION` to hold.
    pub fn act(&mut self, s: &[f32; POLICY_STATE_DIM]) -> u8 {
        let action = match self.best_region(s) {
            Some((du, dv)) => {
                if du != 0.0 {
                    self.last_side = du;
                }
                shared_types::geometry::recentre_action(du, dv)
            }
            None if self.last_side > 0.0 => Some(FlightAction::RotateRight),
            None => Some(FlightAction::RotateLeft),
        };
        action.map_or(NO_ACTION, |a| a.index())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn observation(blocks: &[(usize, usize, f32)]) -> Box<[f32; POLICY_STATE_DIM]> {
        let mut s = Box::new([0.0f32; POLICY_STATE_DIM]);
        for &(x, y, v) in blocks {
            s[S_O + y * GRID + x] = v;
        }
        s
    }

    #[test]
    fn the_region_with_the_most_similarity_is_the_next_view_whatever_holds_it() {
        let nbv = NextBestView::new(NbvConfig::default());
        // One strong block on the left against three weaker ones together on the right: the
        // right region wins (a region's score is its mass).
        let s = observation(&[(1, 7, 0.9), (12, 7, 0.6), (13, 7, 0.6), (13, 8, 0.6)]);
        let (du, dv) = nbv.best_region(&s).unwrap();
        assert!(du > 0.3 && dv.abs() < 0.1, "{du} {dv}");
        // Blocks under the threshold count for nothing.
        assert_eq!(nbv.best_region(&observation(&[(7, 7, 0.2)])), None);
    }

    #[test]
    fn it_centres_the_best_region_and_turns_to_where_it_was_last_seen_when_nothing_scores() {
        let mut nbv = NextBestView::new(NbvConfig::default());
        assert_eq!(
            nbv.act(&observation(&[])),
            FlightAction::RotateLeft.index(),
            "nothing seen yet: turn left"
        );
        let right = observation(&[(14, 7, 0.9)]);
        assert_eq!(nbv.act(&right), FlightAction::RotateRight.index());
        assert_eq!(
            nbv.act(&observation(&[])),
            FlightAction::RotateRight.index(),
            "it left on the right: turn right"
        );
        assert_eq!(
            nbv.act(&observation(&[(7, 7, 0.9)])),
            NO_ACTION,
            "centred: hold"
        );
        nbv.reset();
        assert_eq!(nbv.act(&observation(&[])), FlightAction::RotateLeft.index());
    }
}
