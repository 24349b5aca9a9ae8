//! Why the target is not tracked (issue 13, "why each episode fails"): for every frame in which
//! truth says the target is not tracked, one cause, judged by truth and by the memory's lead as
//! the decision carries it.
//!
//! - `hidden`: the target projects into the image but an obstacle hides it (truth's prolonged
//!   occlusion class);
//! - `lookalike`: the target is in the image and not hidden, a look-alike is in view, and the
//!   memory's leading peak (m_t's first peak, the one the policy and the ACM follow) is more
//!   than [`LEAD_TOLERANCE_BLOCKS`] from the target's block;
//! - `off_centre`: the target is in the image, not hidden, and either the lead is on it or no
//!   look-alike is in view (the agent sees it, or perception misses it, but it is not near the
//!   image centre);
//! - `out_of_view`: the target's centre is outside the image.

use shared_types::anomaly;

/// A lead peak within this many blocks (Chebyshev distance between block centres) of the
/// target's block is on the target: the fused map's peak of a walker 1.8 m tall spreads over
/// neighbouring blocks.
pub const LEAD_TOLERANCE_BLOCKS: f32 = 1.5;

/// One frame's cause of loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LostCause {
    Hidden,
    Lookalike,
    OffCentre,
    OutOfView,
}

/// What truth says of one frame, as far as the cause needs it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TruthView {
    pub tracking: bool,
    pub anomaly: u8,
    pub in_image: bool,
    /// The target's block (column, row), when its centre is in the image.
    pub block: Option<(i32, i32)>,
    pub distractors_in_view: u32,
}

/// The cause of a frame's loss, or `None` when the target is tracked. `lead` is the memory's
/// leading peak in block units (block centres at .5), `None` for an empty map or when the
/// decision was not seen.
pub fn lost_cause(t: &TruthView, lead: Option<(f32, f32)>) -> Option<LostCause> {
    if t.tracking {
        return None;
    }
    if !t.in_image {
        return Some(LostCause::OutOfView);
    }
    if t.anomaly == anomaly::PROLONGED_OCCLUSION {
        return Some(LostCause::Hidden);
    }
    let lead_elsewhere = match (lead, t.block) {
        (Some((x, y)), Some((bx, by))) => {
            let d = (x - (bx as f32 + 0.5))
                .abs()
                .max((y - (by as f32 + 0.5)).abs());
            d > LEAD_TOLERANCE_BLOCKS
        }
        _ => false,
    };
    if lead_elsewhere && t.distractors_in_view > 0 {
        Some(LostCause::Lookalike)
    } else {
        Some(LostCause::OffCentre)
    }
}

/// Frame counts per cause (JSON `lost_causes`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LostCauses {
    pub hidden: u64,
    pub lookalike: u64,
    pub off_centre: u64,
    pub out_of_view: u64,
}

impl LostCauses {
    pub fn add(&mut self, cause: LostCause) {
        match cause {
            LostCause::Hidden => self.hidden += 1,
            LostCause::Lookalike => self.lookalike += 1,
            LostCause::OffCentre => self.off_centre += 1,
            LostCause::OutOfView => self.out_of_view += 1,
        }
    }
    pub fn merge(&mut self, o: &LostCauses) {
        self.hidden += o.hidden;
        self.lookalike += o.lookalike;
        self.off_centre += o.off_centre;
        self.out_of_view += o.out_of_view;
    }
    pub fn total(&self) -> u64 {
        self.hidden + self.lookalike + self.off_centre + self.out_of_view
    }
    /// Each cause's share of the total in %, in the order hidden, look-alike, off-centre,
    /// out of view; `None` when no frame was lost.
    pub fn percentages(&self) -> Option<[f64; 4]> {
        let n = self.total();
        (n > 0).then(|| {
            [
                self.hidden,
                self.lookalike,
                self.off_centre,
                self.out_of_view,
            ]
            .map(|v| 100.0 * v as f64 / n as f64)
        })
    }
    /// "hidden 40 % / look-alike 10 % / off-centre 20 % / out of view 30 % of 1234 frames".
    pub fn shares(&self) -> String {
        let Some(p) = self.percentages() else {
            return "none".into();
        };
        format!(
            "hidden {:.0} % / look-alike {:.0} % / off-centre {:.0} % / out of view {:.0} % of {} frames",
            p[0],
            p[1],
            p[2],
            p[3],
            self.total()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view() -> TruthView {
        TruthView {
            tracking: false,
            anomaly: anomaly::NONE,
            in_image: true,
            block: Some((7, 7)),
            distractors_in_view: 1,
        }
    }

    #[test]
    fn a_tracked_frame_has_no_cause() {
        let t = TruthView {
            tracking: true,
            ..view()
        };
        assert_eq!(lost_cause(&t, None), None);
    }

    #[test]
    fn each_cause_is_told_apart() {
        let out = TruthView {
            in_image: false,
            block: None,
            ..view()
        };
        assert_eq!(lost_cause(&out, None), Some(LostCause::OutOfView));
        let hidden = TruthView {
            anomaly: anomaly::PROLONGED_OCCLUSION,
            ..view()
        };
        assert_eq!(lost_cause(&hidden, None), Some(LostCause::Hidden));
        // The lead three blocks away with a look-alike in view: the look-alike holds it.
        assert_eq!(
            lost_cause(&view(), Some((10.5, 7.5))),
            Some(LostCause::Lookalike)
        );
        // The lead on the target (one block off): off-centre.
        assert_eq!(
            lost_cause(&view(), Some((8.5, 6.5))),
            Some(LostCause::OffCentre)
        );
        // The lead elsewhere but no look-alike in view: not a look-alike's doing.
        let alone = TruthView {
            distractors_in_view: 0,
            ..view()
        };
        assert_eq!(
            lost_cause(&alone, Some((12.5, 2.5))),
            Some(LostCause::OffCentre)
        );
    }

    #[test]
    fn counts_add_up_and_merge() {
        let mut a = LostCauses::default();
        a.add(LostCause::Hidden);
        a.add(LostCause::OutOfView);
        let mut b = LostCauses::default();
        b.add(LostCause::Hidden);
        b.merge(&a);
        assert_eq!((b.hidden, b.out_of_view, b.total()), (2, 1, 3));
    }
}
