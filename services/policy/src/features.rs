//! What the network sees, and the policy's own reward term.
//!
//! `normalise_state` maps s_t (shared_types::state layout) to network inputs: similarities
//! stay in 0..1; the absolute position is dropped (it is scenario-specific: zeroed), altitude
//! and yaw are scaled; history poses become offsets from the current pose; peak positions are
//! scaled to 0..1 of the grid and n to 0..1 of MAX_PEAKS. Versioned by
//! `weights::STATE_LAYOUT_VERSION`.

use shared_types::state::layout;
use shared_types::{GRID, HISTORY, MAX_PEAKS, PEAK_STATE_DIM, POLICY_STATE_DIM};

/// Normalises s_t in place into `out`.
pub fn normalise_state(s: &[f32; POLICY_STATE_DIM], out: &mut [f32; POLICY_STATE_DIM]) {
    out[layout::S_O..layout::P_T].copy_from_slice(&s[layout::S_O..layout::P_T]);
    let (z, yaw) = (s[layout::P_T + 2], s[layout::P_T + 3]);
    out[layout::P_T] = 0.0;
    out[layout::P_T + 1] = 0.0;
    out[layout::P_T + 2] = z / 20.0;
    out[layout::P_T + 3] = yaw / std::f32::consts::PI;
    let (x, y) = (s[layout::P_T], s[layout::P_T + 1]);
    for k in 0..HISTORY {
        let o = layout::P_H + 4 * k;
        let present = s[o..o + 4].iter().any(|v| *v != 0.0);
        if present {
            out[o] = (s[o] - x) / 5.0;
            out[o + 1] = (s[o + 1] - y) / 5.0;
            out[o + 2] = (s[o + 2] - z) / 5.0;
            let dyaw = (s[o + 3] - yaw + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
                - std::f32::consts::PI;
            out[o + 3] = dyaw / std::f32::consts::PI;
        } else {
            out[o..o + 4].fill(0.0);
        }
    }
    for k in 0..=HISTORY {
        let o = layout::M_T + k * PEAK_STATE_DIM;
        out[o] = s[o] / MAX_PEAKS as f32;
        for i in 0..MAX_PEAKS {
            out[o + 1 + 3 * i] = s[o + 1 + 3 * i];
            out[o + 2 + 3 * i] = s[o + 2 + 3 * i] / GRID as f32;
            out[o + 3 + 3 * i] = s[o + 3 + 3 * i] / GRID as f32;
        }
    }
}

/// Weights of the similarity-map reward r_m.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapRewardWeights {
    /// Weight of the gap between the top peak and the mean of the others.
    pub contrast: f32,
    /// Weight of the share of pseudo peaks.
    pub pseudo: f32,
}

impl Default for MapRewardWeights {
    fn default() -> Self {
        MapRewardWeights {
            contrast: 0.5,
            pseudo: 0.2,
        }
    }
}

/// r_m, the semantic similarity map reward (paper, Results: it "encourages the agent to
/// generate trajectories with distinct semantic similarity ... increasing the difference
/// between the true and pseudo peaks while reducing the number of pseudo peaks"; the formula
/// is not printed, so: r_m = contrast * (v1 - mean(v2..vn)) - pseudo * (n - 1) / N, with N =
/// MAX_PEAKS, and 0 for an empty map).
pub fn map_reward(m_t: &[f32], w: &MapRewardWeights) -> f32 {
    let n = (m_t[0].round() as usize).min(MAX_PEAKS);
    if n == 0 {
        return 0.0;
    }
    let v1 = m_t[1];
    let rest = if n > 1 {
        (1..n).map(|i| m_t[1 + 3 * i]).sum::<f32>() / (n - 1) as f32
    } else {
        0.0
    };
    w.contrast * (v1 - rest) - w.pseudo * (n - 1) as f32 / MAX_PEAKS as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_clear_peak_is_rewarded_more_than_a_crowd_of_equals() {
        let w = MapRewardWeights::default();
        let mut one = [0.0f32; PEAK_STATE_DIM];
        one[0] = 1.0;
        one[1] = 0.9;
        let mut crowd = [0.0f32; PEAK_STATE_DIM];
        crowd[0] = 4.0;
        for i in 0..4 {
            crowd[1 + 3 * i] = 0.85;
        }
        assert!(map_reward(&one, &w) > map_reward(&crowd, &w));
        assert_eq!(map_reward(&[0.0; PEAK_STATE_DIM], &w), 0.0);
    }

    #[test]
    fn history_poses_become_offsets_and_position_is_dropped() {
        let mut s = [0.0f32; POLICY_STATE_DIM];
        s[layout::P_T] = 50.0;
        s[layout::P_T + 1] = 20.0;
        s[layout::P_T + 2] = 12.0;
        s[layout::P_H] = 49.0;
        s[layout::P_H + 1] = 20.0;
        s[layout::P_H + 2] = 12.0;
        let mut out = [0.0f32; POLICY_STATE_DIM];
        normalise_state(&s, &mut out);
        assert_eq!(out[layout::P_T], 0.0);
        assert!((out[layout::P_H] + 0.2).abs() < 1e-6);
        assert_eq!(
            out[layout::P_H + 4],
            0.0,
            "an absent history entry stays zero"
        );
    }
}
