//! THE MAP-STEERED REFERENCE AGENT (issue 13, "what the agent's inputs allow"): a learning-free
//! controller that steers from the policy state s_t alone, i.e. from what the memory sends on
//! (m_t's leading peak, the UAV's altitude). No truth, no world map. Beside the
//! truth-steered bounds (`cel-eval-bounds`) it tells, per scenario, whether the network, the
//! rules or perception and memory hold an agent back: where this agent beats the network, the
//! network has not learned what its input allows.
//!
//! - A lead (m_t's first peak at least `min_peak_value`): centre it, with the thresholds of the
//!   simulator's truth-steered controller applied to the peak's block instead of truth: turn
//!   when it is far off to the side, fly forward when it is above the centre, back when below,
//!   sidestep when slightly off. Centred: return to `cruise_altitude_m` (after the rules'
//!   climb), else hold.
//! - An empty map, for `follow_frames`: keep going where the lead was last seen (the same
//!   steering on its last position), since a target walks out of the image where it was
//!   heading.
//! - Then: climb towards `search_altitude_m` (a wider view), holding the heading.

use serde::{Deserialize, Serialize};
use shared_types::state::layout::{M_T, P_T};
use shared_types::{FlightAction, GRID, NO_ACTION, POLICY_STATE_DIM};

/// `[stages.policy.config.tracker]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// A peak below this fused similarity is no lead. Default 0.3.
    pub min_peak_value: f32,
    /// Frames an empty map is followed along the lead's last position. Default 60 (2 s).
    pub follow_frames: u32,
    /// The altitude to return to while the lead is centred, metres. Default 12 (the
    /// scenarios' start altitude).
    pub cruise_altitude_m: f32,
    /// The altitude climbed to once the empty map has been followed, metres. Default 20.
    pub search_altitude_m: f32,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            min_peak_value: 0.3,
            follow_frames: 60,
            cruise_altitude_m: 12.0,
            search_altitude_m: 20.0,
        }
    }
}

/// The agent's memory between frames: where the lead was last seen, in normalised image
/// offsets from the centre, and how many frames the map has been empty.
#[derive(Debug, Clone, Default)]
pub struct MapTracker {
    cfg: TrackerConfig,
    last_seen: Option<(f32, f32)>,
    empty_frames: u32,
}

impl MapTracker {
    pub fn new(cfg: TrackerConfig) -> Self {
        MapTracker {
            cfg,
            ..Self::default()
        }
    }

    /// Forgets the episode.
    pub fn reset(&mut self) {
        self.last_seen = None;
        self.empty_frames = 0;
    }

    /// The action index for state `s` (raw, as cognition flattens it), or `NO_ACTION` to hold.
    pub fn act(&mut self, s: &[f32; POLICY_STATE_DIM]) -> u8 {
        let n = s[M_T];
        let z = s[P_T + 2];
        let lead = (n >= 1.0 && s[M_T + 1] >= self.cfg.min_peak_value).then(|| {
            (
                s[M_T + 2] / GRID as f32 - 0.5,
                s[M_T + 3] / GRID as f32 - 0.5,
            )
        });
        let action = match lead {
            Some((du, dv)) => {
                self.last_seen = Some((du, dv));
                self.empty_frames = 0;
                let altitude = if z > self.cfg.cruise_altitude_m + 0.5 {
                    Some(FlightAction::Down)
                } else if z < self.cfg.cruise_altitude_m - 0.5 {
                    Some(FlightAction::Up)
                } else {
                    None
                };
                centre(du, dv).or(altitude)
            }
            None => {
                self.empty_frames += 1;
                match self.last_seen {
                    Some((du, dv)) if self.empty_frames <= self.cfg.follow_frames => centre(du, dv),
                    _ if z < self.cfg.search_altitude_m => Some(FlightAction::Up),
                    _ => None,
                }
            }
        };
        action.map_or(NO_ACTION, |a| a.index())
    }
}

/// The move that re-centres a lead at normalised offset (du right, dv down) from the image
/// centre: the rule the simulator's truth-steered controller applies to truth.
fn centre(du: f32, dv: f32) -> Option<FlightAction> {
    shared_types::geometry::recentre_action(du, dv)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(peak: Option<(f32, f32, f32)>, z: f32) -> Box<[f32; POLICY_STATE_DIM]> {
        let mut s = Box::new([0.0f32; POLICY_STATE_DIM]);
        s[P_T + 2] = z;
        if let Some((v, x, y)) = peak {
            s[M_T] = 1.0;
            s[M_T + 1] = v;
            s[M_T + 2] = x;
            s[M_T + 3] = y;
        }
        s
    }

    #[test]
    fn a_lead_is_centred_and_a_centred_one_brings_the_uav_back_to_cruise_altitude() {
        let mut t = MapTracker::new(TrackerConfig::default());
        // Far to the right: turn right. Above the centre: forward. Below: back.
        assert_eq!(
            t.act(&state(Some((0.9, 13.5, 7.5)), 12.0)),
            FlightAction::RotateRight.index()
        );
        assert_eq!(
            t.act(&state(Some((0.9, 7.5, 2.5)), 12.0)),
            FlightAction::Forward.index()
        );
        assert_eq!(
            t.act(&state(Some((0.9, 7.5, 12.5)), 12.0)),
            FlightAction::Back.index()
        );
        // Centred at 30 m: descend; at cruise altitude: hold.
        assert_eq!(
            t.act(&state(Some((0.9, 7.5, 7.5)), 30.0)),
            FlightAction::Down.index()
        );
        assert_eq!(t.act(&state(Some((0.9, 7.5, 7.5)), 12.0)), NO_ACTION);
        // A weak peak is no lead.
        let mut fresh = MapTracker::new(TrackerConfig::default());
        assert_eq!(
            fresh.act(&state(Some((0.1, 13.5, 7.5)), 12.0)),
            FlightAction::Up.index()
        );
    }

    #[test]
    fn an_empty_map_is_followed_where_the_lead_went_then_the_uav_climbs() {
        let cfg = TrackerConfig {
            follow_frames: 3,
            ..TrackerConfig::default()
        };
        let mut t = MapTracker::new(cfg);
        t.act(&state(Some((0.9, 7.5, 1.5)), 12.0));
        for _ in 0..3 {
            assert_eq!(t.act(&state(None, 12.0)), FlightAction::Forward.index());
        }
        assert_eq!(t.act(&state(None, 12.0)), FlightAction::Up.index());
        assert_eq!(t.act(&state(None, 25.0)), NO_ACTION);
        t.reset();
        assert_eq!(t.act(&state(None, 12.0)), FlightAction::Up.index());
    }
}
