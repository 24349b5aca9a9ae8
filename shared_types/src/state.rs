//! The policy state s_t = [s_o, s_h, p_t, p_h, m_t, m_h] (paper, Results, "The training
//! process of CEL ..."), flattened into `POLICY_STATE_DIM` floats in that order. Cognition
//! fills it into `Decision::policy_state`; the policy network reads it. Values are raw
//! (similarities in 0..1, poses in metres and radians, peak positions in block units): any
//! normalisation is the network's own business and travels with its weights.

use crate::constants::{GRID_CELLS, HISTORY, MAX_PEAKS, PEAK_STATE_DIM, POLICY_STATE_DIM};
use crate::messages::{FusedState, PeakSet, UavPose};

/// Offsets of each part inside the flattened state.
pub mod layout {
    use super::*;
    pub const S_O: usize = 0;
    pub const S_H: usize = S_O + GRID_CELLS;
    pub const P_T: usize = S_H + HISTORY * GRID_CELLS;
    pub const P_H: usize = P_T + 4;
    pub const M_T: usize = P_H + HISTORY * 4;
    pub const M_H: usize = M_T + PEAK_STATE_DIM;
    pub const END: usize = M_H + HISTORY * PEAK_STATE_DIM;
}

const _: () = assert!(layout::END == POLICY_STATE_DIM);

fn write_pose(out: &mut [f32], p: &UavPose) {
    out[0] = p.x;
    out[1] = p.y;
    out[2] = p.z;
    out[3] = p.yaw;
}

/// m = [n, v1, x1, y1, ..., v8, x8, y8]; unused peaks are zeros.
pub fn write_peaks(out: &mut [f32], m: &PeakSet) {
    let n = (m.n as usize).min(MAX_PEAKS);
    out[0] = n as f32;
    for i in 0..MAX_PEAKS {
        let (v, x, y) = if i < n {
            (m.peaks[i].value, m.peaks[i].x, m.peaks[i].y)
        } else {
            (0.0, 0.0, 0.0)
        };
        out[1 + 3 * i] = v;
        out[2 + 3 * i] = x;
        out[3 + 3 * i] = y;
    }
}

/// Flattens a fused state into s_t. History entries beyond `history_len` are zeros.
pub fn flatten_policy_state(f: &FusedState, out: &mut [f32; POLICY_STATE_DIM]) {
    use layout::*;
    out[S_O..S_H].copy_from_slice(&f.fused);
    let hist = (f.history_len as usize).min(HISTORY);
    for k in 0..HISTORY {
        let maps = &mut out[S_H + k * GRID_CELLS..S_H + (k + 1) * GRID_CELLS];
        if k < hist {
            maps.copy_from_slice(&f.history_maps[k]);
        } else {
            maps.fill(0.0);
        }
        let poses = &mut out[P_H + 4 * k..P_H + 4 * (k + 1)];
        if k < hist {
            write_pose(poses, &f.history_poses[k]);
        } else {
            poses.fill(0.0);
        }
    }
    write_pose(&mut out[P_T..P_H], &f.pose);
    write_peaks(&mut out[M_T..M_H], &f.peaks);
    for k in 0..HISTORY {
        let slot = &mut out[M_H + k * PEAK_STATE_DIM..M_H + (k + 1) * PEAK_STATE_DIM];
        if k < hist {
            write_peaks(slot, &f.history_peaks[k]);
        } else {
            slot.fill(0.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::Peak;
    use crate::Message;

    #[test]
    fn the_state_is_laid_out_in_the_papers_order() {
        let mut f = FusedState::zeroed();
        f.fused[3] = 0.9;
        f.history_len = 2;
        f.history_maps[1][7] = 0.5;
        f.pose = UavPose {
            x: 1.0,
            y: 2.0,
            z: 3.0,
            yaw: 0.5,
        };
        f.peaks.n = 1;
        f.peaks.peaks[0] = Peak {
            value: 0.9,
            x: 3.5,
            y: 0.5,
        };
        f.history_maps[3][0] = 7.0; // beyond history_len: ignored
        let mut out = [1.0f32; POLICY_STATE_DIM];
        flatten_policy_state(&f, &mut out);
        assert_eq!(out[layout::S_O + 3], 0.9);
        assert_eq!(out[layout::S_H + GRID_CELLS + 7], 0.5);
        assert_eq!(out[layout::S_H + 3 * GRID_CELLS], 0.0);
        assert_eq!(&out[layout::P_T..layout::P_H], &[1.0, 2.0, 3.0, 0.5]);
        assert_eq!(&out[layout::M_T..layout::M_T + 4], &[1.0, 0.9, 3.5, 0.5]);
        assert_eq!(out[layout::M_T + 4], 0.0);
    }
}
