//! The run's per-frame files: trajectory.csv (every truth, for plots and the determinism
//! test) and decisions.csv (every decision: what cognition made of the frame).

use shared_types::*;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

const TRAJECTORY_HEADER: &str = "episode,frame,step,uav_x,uav_y,uav_z,uav_yaw,target_x,target_y,visible,last_action,last_source,status,tracking,in_image,anomaly,occluder,block_x,block_y";
const DECISIONS_HEADER: &str =
    "episode,frame,mode,anomaly,rule,aem,rule_action,lead_col,lead_row,lead_value,peaks";

/// The two files; one that cannot be created is left out (and the run goes on).
pub(super) struct RunLogs {
    trajectory: Option<BufWriter<File>>,
    decisions: Option<BufWriter<File>>,
}

/// `name` in `dir` with its header line written.
fn create_csv(dir: &Path, name: &str, header: &str) -> Option<BufWriter<File>> {
    let mut w = File::create(dir.join(name)).ok().map(BufWriter::new);
    if let Some(w) = w.as_mut() {
        let _ = writeln!(w, "{header}");
    }
    w
}

impl RunLogs {
    pub(super) fn create(run_dir: &Path) -> RunLogs {
        let trajectory = create_csv(run_dir, "trajectory.csv", TRAJECTORY_HEADER);
        let decisions = create_csv(run_dir, "decisions.csv", DECISIONS_HEADER);
        RunLogs {
            trajectory,
            decisions,
        }
    }

    /// One row of trajectory.csv.
    pub(super) fn truth(&mut self, t: &Truth) {
        if let Some(w) = self.trajectory.as_mut() {
            let _ = write_trajectory_row(w, t);
        }
    }

    /// One row of decisions.csv.
    pub(super) fn decision(&mut self, d: &Decision, lead: Option<(f32, f32)>) {
        if let Some(w) = self.decisions.as_mut() {
            let _ = write_decision_row(w, d, lead);
        }
    }

    /// Flushes and closes both files.
    pub(super) fn close(self) {
        for mut w in [self.trajectory, self.decisions].into_iter().flatten() {
            let _ = w.flush();
        }
    }
}

fn write_trajectory_row(w: &mut impl Write, t: &Truth) -> std::io::Result<()> {
    let a = &t.last_action;
    writeln!(
        w,
        "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{},{},{},{},{},{},{},{},{}",
        t.header.episode,
        t.header.frame_id,
        t.step,
        t.uav.x,
        t.uav.y,
        t.uav.z,
        t.uav.yaw,
        t.target_x,
        t.target_y,
        t.visible_fraction,
        if a.outcome == action_outcome::NONE {
            -1
        } else {
            a.action as i32
        },
        a.source,
        t.episode_status,
        t.tracking,
        t.in_image,
        t.anomaly_truth,
        t.occluder_id,
        t.block_x,
        t.block_y
    )
}

/// One row of decisions.csv (the lead peak in block units, empty for an empty map).
fn write_decision_row(
    w: &mut impl Write,
    d: &Decision,
    lead: Option<(f32, f32)>,
) -> std::io::Result<()> {
    use shared_types::state::layout::M_T;
    let s = &d.policy_state;
    let (col, row, value) = match lead {
        Some((c, r)) => (
            format!("{c:.2}"),
            format!("{r:.2}"),
            format!("{:.3}", s[M_T + 1]),
        ),
        None => (String::new(), String::new(), String::new()),
    };
    writeln!(
        w,
        "{},{},{},{},{},{},{},{col},{row},{value},{}",
        d.header.episode,
        d.header.frame_id,
        d.mode,
        d.anomaly,
        d.rule,
        d.aem,
        d.rule_action,
        if d.policy_state_len as usize > M_T {
            s[M_T]
        } else {
            0.0
        }
    )
}

/// The memory's leading peak as a decision carries it: m_t's first peak (block units), or
/// `None` for an empty map or a decision without a state.
pub(super) fn lead_peak(d: &Decision) -> Option<(f32, f32)> {
    use shared_types::state::layout::M_T;
    let s = &d.policy_state;
    (d.policy_state_len as usize > M_T + 3 && s[M_T] >= 1.0).then(|| (s[M_T + 2], s[M_T + 3]))
}
