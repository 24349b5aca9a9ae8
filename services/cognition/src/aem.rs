//! The anomaly elimination module (AEM; paper, Results, "Framework of cognitive embodied
//! learning", and Methods, "The categorical objective function"): while a rule acts, it tests
//! every frame whether the rule has eliminated the anomaly (the correction function delta on
//! the cumulative similarity, `cof::correction`), and hands back to the policy, escalates to
//! the other rule, or gives up (docs/cognition.md, "AEM: anomaly elimination").

use crate::acm::{AcmFrame, AnomalyClass};
use crate::cof;
use crate::rules::{Plan, RuleId};
use crate::Cognition;
use shared_types::Landmark;

/// The rule handling one anomaly.
#[derive(Debug, Clone)]
pub(crate) struct Handler {
    pub(crate) rule: RuleId,
    pub(crate) anomaly: AnomalyClass,
    /// First frame of the handling (across escalation): the AEM's give-up clock.
    pub(crate) handling_start: u64,
    /// First frame of the rule in force.
    pub(crate) rule_start: u64,
    /// s: the cumulative similarity before the rule's actions A_r (the locked peak's).
    pub(crate) s_before: f32,
    pub(crate) plan: Plan,
    pub(crate) streak: u32,
    /// The rule in force changed once already (at most one switch per anomaly, so an
    /// escalation cannot ping-pong).
    pub(crate) switched: bool,
    /// A descent (`aem.descend_after_give_up_frames`): Rule 1's watch bringing a target seen
    /// after a give-up back down; it never escalates.
    pub(crate) descent: bool,
}

pub(crate) enum Verdict {
    Continue,
    Recovered { delta: f32 },
    GiveUp,
    Switch(RuleId),
}

impl Cognition {
    /// The AEM: has the rule eliminated the anomaly, should it hand over, or give up?
    pub(crate) fn evaluate(
        &self,
        h: &mut Handler,
        a: &AcmFrame,
        frame: u64,
        landmark: Option<Landmark>,
        z: f32,
    ) -> Verdict {
        let e = &self.cfg.aem;
        let s_new = a.leader.map_or(0.0, |l| l.cumulative);
        let delta = cof::correction(h.s_before, s_new, e.theta);
        // Back to s_n: a peak dominates, M != 0, and delta(s, s_new) > 0.
        let seen = a.target_seen();
        // Rule 1's watch hands back only once it has brought the UAV back down to the altitude
        // it took over at, following the target it sees again (docs/cognition.md). Rule 2's
        // watch follows the gate's peak through the interference too: telling it apart from
        // the look-alikes is the gate's job, not the class's.
        let follows_through_interference = h.rule == RuleId::Two;
        let watch_done = match h.plan.watch_mut() {
            Some(w) => {
                if (a.class == AnomalyClass::Normal || follows_through_interference) && !a.map_zero
                {
                    if let Some(at) = a.target.and_then(|l| l.world) {
                        w.sighted(at);
                    }
                }
                !w.reacquired || w.returned(z, self.cfg.rule_one.watch_return_tolerance_m)
            }
            None => true,
        };
        if seen && delta > 0.0 && watch_done {
            h.streak += 1;
            if h.streak >= e.confirm_frames {
                return Verdict::Recovered { delta };
            }
        } else {
            h.streak = 0;
        }
        if h.descent {
            let lost = h.plan.watch().is_none_or(|w| !w.reacquired);
            let spent = frame.saturating_sub(h.rule_start) >= e.descend_after_give_up_frames as u64;
            return if lost || spent {
                Verdict::GiveUp
            } else {
                Verdict::Continue
            };
        }
        // A watch bringing a target it found again back down keeps its budgets for up to
        // `return_grace_frames` more (a target found late is handed back, not given up).
        let bringing_back = h.rule == RuleId::One && h.plan.watch().is_some_and(|w| w.reacquired);
        let grace = if bringing_back {
            e.return_grace_frames as u64
        } else {
            0
        };
        if frame.saturating_sub(h.handling_start) >= e.give_up_frames as u64 + grace {
            return Verdict::GiveUp;
        }
        let in_rule = frame.saturating_sub(h.rule_start);
        match h.rule {
            RuleId::One => {
                let out_of_time = in_rule >= e.rule_one_max_frames as u64 + grace;
                let interference =
                    e.escalate_on_interference && a.class == AnomalyClass::IntenseInterference;
                let can_escalate = e.escalate
                    && !h.switched
                    && self.cfg.rules.has_rule_two()
                    && self.landmark_for_rule_two(landmark).is_some();
                if (out_of_time || interference) && can_escalate {
                    Verdict::Switch(RuleId::Two)
                } else if out_of_time {
                    Verdict::GiveUp
                } else {
                    Verdict::Continue
                }
            }
            RuleId::Two => {
                if a.class == AnomalyClass::ProlongedOcclusion
                    && !self.lost_among_look_alikes(a)
                    && e.escalate
                    && !h.switched
                    && self.cfg.rules.has_rule_one()
                {
                    Verdict::Switch(RuleId::One)
                } else if in_rule >= e.rule_two_max_frames as u64 {
                    Verdict::GiveUp
                } else {
                    Verdict::Continue
                }
            }
        }
    }
}
