//! The cognition stage of CEL: the anomaly handling mode (paper, Results, "Framework of
//! cognitive embodied learning", Fig. 2a).
//!
//! Per fused state S_t (from the memory, SCM) the stage
//! 1. classifies the state (ACM, [`acm`]): normal, prolonged occlusion or intense interference;
//! 2. decides the control signal C_t: NORMAL lets the policy act; ANOMALY hands the frame to
//!    the rule in force (RRM, [`rules`]): Rule 1 for prolonged occlusion, Rule 2 for intense
//!    interference, when the configured rule set holds it;
//! 3. while a rule acts, tests recovery with the correction function delta on the
//!    cumulative similarity (AEM, `aem.rs`) and switches back, escalates, or gives up;
//! 4. computes the terms of the categorical objective function (COF, [`cof`]);
//! 5. writes the [`Decision`]: mode, anomaly, rule, rule action (safety-checked, [`safety`]),
//!    AEM status, COF terms, the pose, and the policy state s_t.
//!
//! The switch is decided on frame k for frame k: the decision for frame k carries frame k's
//! rule action (or NO_ACTION and mode NORMAL on the frame the AEM hands back), so no frame
//! is lost between the modes. No transport code here: `main.rs` wires it to iceoryx2.

pub mod acm;
mod aem;
pub mod cof;
pub mod config;
pub mod path;
pub mod rules;
pub mod safety;
pub mod track;

pub use acm::{AcmFrame, AnomalyClass};
pub use config::{CognitionConfig, ConfigError, RuleSet};
pub use rules::{Belief, Notice, ParticleView, Phase, Plan, Route, RuleId, Waypoint};
pub use safety::{SafetyOutcome, WorldError, WorldSummary, WorldView};

use acm::Acm;
use aem::{Handler, Verdict};
use cof::{Cof, CofFrame};
use rules::{PlanContext, StepParams};
use shared_types::geometry::ActionSteps;
use shared_types::state::flatten_policy_state;
use shared_types::{
    aem as aem_status, mode, rule, Decision, FusedState, Landmark, WorldMap, HISTORY, NO_ACTION,
    POLICY_STATE_DIM,
};
use track::{Breadcrumbs, Sighting, TargetTrack};

/// Why a fused state could not be decided on. The decision written is a hold.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CognitionError {
    #[error("frame {frame_id}: the UAV pose is not finite ({x}, {y}, {z}, yaw {yaw})")]
    NonFinitePose {
        frame_id: u64,
        x: f32,
        y: f32,
        z: f32,
        yaw: f32,
    },
}

/// A mode change on this frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Transition {
    #[default]
    None,
    /// Normal -> anomaly handling with this rule.
    Entered(RuleId),
    /// The rule in force changed (Rule 1 -> Rule 2 on escalation, or back).
    Switched { from: RuleId, to: RuleId },
    /// The AEM found the target again: back to normal.
    Recovered,
    /// The AEM's limit ran out: back to normal, aem_status::GAVE_UP.
    GaveUp,
}

/// What `decide` did, for logs and tests.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DecisionStats {
    /// The ACM's classification of this frame (also when no rule handles it).
    pub class: AnomalyClass,
    pub transition: Transition,
    /// Set on the frame a plan that falls back is made.
    pub notice: Option<Notice>,
    /// What the safety check did to the rule action.
    pub safety: SafetyOutcome,
    /// The route of the plan in force.
    pub route: Option<Route>,
    /// The episode changed or the frame id went back: all state was reset first.
    pub reset: bool,
    /// Non-finite input values that were ignored.
    pub guarded: u32,
    /// The UAV holds while the memory rebuilds a history it lost mid-episode (a restarted
    /// memory; docs/faults.md): `rule::HOLD`.
    pub held_for_history: bool,
}

/// An anomaly the ACM recognised that no rule handles (its COF terms still run).
#[derive(Debug, Clone, Copy)]
struct Unhandled {
    s_before: f32,
}

/// The cognition stage's algorithm.
#[derive(Debug, Clone)]
pub struct Cognition {
    cfg: CognitionConfig,
    params: StepParams,
    world: Option<WorldView>,
    acm: Acm,
    cof: Cof,
    handler: Option<Handler>,
    unhandled: Option<Unhandled>,
    cooldown_until: Option<u64>,
    /// The anomaly the AEM gave up on: while it lasts it is not counted as a new loss.
    given_up: Option<AnomalyClass>,
    aem_status: u8,
    episode: Option<(u64, u32)>,
    last_frame: Option<u64>,
    crumbs: Breadcrumbs,
    sightings: TargetTrack,
    /// The landmark as of the last frame a peak clearly dominated (Rule 2 goes back there,
    /// not to a position the memory may have recorded while a distractor took over).
    confirmed_landmark: Option<Landmark>,
    /// The last confidently tracked target position (frame, x, y).
    last_confident: Option<Sighting>,
    /// Where the target may be since its last confident sighting, by what the camera has
    /// watched since (`acm.target_gate_belief_particles`; docs/cognition.md).
    gate_belief: Option<rules::Belief>,
    /// The last frame a peak inside the gate was taken for the target, where it was
    /// (`acm.target_gate_belief_from_gated`).
    last_gated: Option<Sighting>,
    /// The search belief of a watch that ended, walked and thinned on until the frame given
    /// (`rule_one.watch_belief_carry_share`).
    carried: Option<(rules::Belief, u64)>,
    /// The altitude a given-up watch took over at, while the UAV may still be above it
    /// (`aem.descend_after_give_up_frames`).
    descend_to: Option<f32>,
}

fn finite_landmark(l: &Landmark) -> Option<Landmark> {
    let u = &l.uav;
    let ok = [l.x, l.y, u.x, u.y, u.z, u.yaw]
        .iter()
        .all(|v| v.is_finite());
    (l.valid != 0 && ok).then_some(*l)
}

impl Cognition {
    /// A stage with no world map yet; the configuration is validated.
    pub fn new(cfg: CognitionConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(Cognition {
            params: StepParams::from_config(&cfg, ActionSteps::default()),
            acm: Acm::new(cfg.acm.clone()),
            cof: Cof::new(cfg.cof.clone(), cfg.frame_rate_hz),
            world: None,
            handler: None,
            unhandled: None,
            cooldown_until: None,
            given_up: None,
            aem_status: aem_status::IDLE,
            episode: None,
            last_frame: None,
            crumbs: Breadcrumbs::default(),
            sightings: TargetTrack::default(),
            confirmed_landmark: None,
            last_confident: None,
            gate_belief: None,
            last_gated: None,
            carried: None,
            descend_to: None,
            cfg,
        })
    }

    pub fn config(&self) -> &CognitionConfig {
        &self.cfg
    }

    /// The step sizes the rules plan with: the world map's, or `ActionSteps::default()` until
    /// a map arrives.
    pub fn steps(&self) -> ActionSteps {
        self.params.steps
    }

    /// Takes a new obstacle map (service `world`). A map with unusable bounds is refused and
    /// the previous one kept.
    pub fn set_world(&mut self, map: &WorldMap) -> Result<WorldSummary, WorldError> {
        let (view, summary) = WorldView::from_map(map)?;
        // The rules plan and the safety check predicts with the steps the simulator applies.
        self.params.steps = view.steps;
        self.world = Some(view);
        Ok(summary)
    }

    /// Forgets the world map (Rule 1 then falls back to the safe height).
    pub fn clear_world(&mut self) {
        self.world = None;
    }

    /// The two search beliefs as they stand after the last frame: Rule 1's watch's (while a
    /// watch holds one) and the target gate's. For diagnostics (the stage's belief dump).
    pub fn beliefs(&self) -> (Option<&rules::Belief>, Option<&rules::Belief>) {
        let watch = self
            .handler
            .as_ref()
            .and_then(|h| h.plan.watch())
            .and_then(|w| w.belief.as_ref());
        (watch, self.gate_belief.as_ref())
    }

    pub fn world(&self) -> Option<&WorldView> {
        self.world.as_ref()
    }

    /// The anomaly cognition module (its windows, lock and known distractors).
    pub fn acm(&self) -> &acm::Acm {
        &self.acm
    }

    /// The plan of the rule in force, if one is.
    pub fn plan(&self) -> Option<&Plan> {
        self.handler.as_ref().map(|h| &h.plan)
    }

    /// Forgets the episode: windows, records, the rule in force and the COF sums.
    pub fn reset(&mut self) {
        self.acm.reset();
        self.cof.reset();
        self.handler = None;
        self.unhandled = None;
        self.cooldown_until = None;
        self.given_up = None;
        self.aem_status = aem_status::IDLE;
        self.episode = None;
        self.last_frame = None;
        self.crumbs.reset();
        self.sightings.reset();
        self.confirmed_landmark = None;
        self.last_confident = None;
        self.gate_belief = None;
        self.last_gated = None;
        self.carried = None;
        self.descend_to = None;
    }

    /// A watch ends (`plan` is dropped or replaced): its search belief is carried on
    /// (`rule_one.watch_belief_carry_share`; docs/cognition.md, "Where the watch's belief sits,
    /// and carrying it over a hand-back").
    fn carry_from(&mut self, plan: &mut Plan, frame: u64) {
        let r1 = &self.cfg.rule_one;
        if r1.watch_belief_carry_share <= 0.0 {
            return;
        }
        let keep = (r1.watch_belief_carry_s * self.cfg.frame_rate_hz).round() as u64;
        if let Some(b) = plan.watch_mut().and_then(|w| w.take_search_belief()) {
            self.carried = Some((b, frame + keep));
        } else if let Some((_, until)) = self.carried.as_mut() {
            // Carried through a rule without a watch (Rule 2's retrace after Rule 1): kept
            // from the end of the handling on.
            *until = frame + keep;
        }
    }

    /// A watch begins: it draws from the belief carried on from the last one, if any.
    fn carry_into(&mut self, plan: &mut Plan) {
        let share = self.cfg.rule_one.watch_belief_carry_share;
        if let Some(w) = plan.watch_mut() {
            if let Some((b, _)) = self.carried.take() {
                w.carry_in(b, share);
            }
        }
    }

    /// The search belief of the target gate: begun on the first frame after the last
    /// confident sighting (the target walked on from there, along its cover if it went under
    /// one), walked and thinned every frame after; dropped while the target is confidently
    /// seen.
    fn update_gate_belief(&mut self, fused: &FusedState, frame: u64) {
        let a = &self.cfg.acm;
        let anchor = match (self.last_confident, self.last_gated) {
            (Some(c), Some(g)) if a.target_gate_belief_from_gated && g.frame > c.frame => Some(g),
            (c, _) => c,
        };
        let Some(c) = anchor.filter(|_| a.target_gate_belief_particles > 0) else {
            self.gate_belief = None;
            return;
        };
        if c.frame + 1 >= frame {
            self.gate_belief = None;
            return;
        }
        match self.gate_belief.as_mut() {
            Some(b) => b.predict(),
            None => {
                let r1 = &self.cfg.rule_one;
                let fps = self.cfg.frame_rate_hz;
                let velocity = self.target_velocity();
                let cover =
                    rules::CoverPath::for_watch(r1, self.world.as_ref(), (c.x, c.y), velocity);
                let mut model = rules::BeliefModel::new(
                    r1,
                    fps,
                    a.target_gate_belief_particles,
                    a.target_gate_belief_inject,
                );
                if !a.target_gate_belief_dwell {
                    model.dwell_mps = None;
                }
                let mut b = rules::Belief::new(
                    model,
                    (c.x, c.y),
                    velocity,
                    cover,
                    frame.saturating_sub(c.frame) as f32 / fps,
                    c.frame,
                );
                if let Some((carried, _)) = &self.carried {
                    b.merge_from(carried, a.target_gate_belief_carry_share);
                }
                self.gate_belief = Some(b);
            }
        }
        if let Some(b) = self.gate_belief.as_mut() {
            b.observe(&fused.pose, &fused.camera, &fused.raw, self.world.as_ref());
        }
    }

    /// A prolonged absence of the target with look-alikes in view for at least
    /// `rule_two.lost_among_look_alikes_share` of its frames: the target lost to interference,
    /// Rule 2's anomaly (paper, Methods, Rule 2), though the ACM classes it by its absence.
    pub(crate) fn lost_among_look_alikes(&self, a: &AcmFrame) -> bool {
        let share = self.cfg.rule_two.lost_among_look_alikes_share;
        share > 0.0
            && self.cfg.rules.has_rule_two()
            && a.class == AnomalyClass::ProlongedOcclusion
            && a.absent_run_frames > 0
            && a.absent_run_seen_frames as f32 >= share * a.absent_run_frames as f32
    }

    fn rule_for(&self, a: &AcmFrame) -> Option<RuleId> {
        match a.class {
            AnomalyClass::ProlongedOcclusion if self.lost_among_look_alikes(a) => Some(RuleId::Two),
            AnomalyClass::ProlongedOcclusion if self.cfg.rules.has_rule_one() => Some(RuleId::One),
            AnomalyClass::IntenseInterference
                if self.cfg.rules.has_rule_two() && self.cfg.rule_two.on_interference =>
            {
                Some(RuleId::Two)
            }
            _ => None,
        }
    }

    /// Writes the decision for a fused state that cannot be used: C_t = ANOMALY, `rule::HOLD`
    /// and no rule action, so the policy holds.
    fn write_hold(&self, fused: &FusedState, out: &mut Decision) {
        out.header = fused.header;
        out.pose = fused.pose;
        out.mode = mode::ANOMALY;
        out.anomaly = shared_types::anomaly::NONE;
        out.rule = rule::HOLD;
        out.aem = self.aem_status;
        out.rule_action = NO_ACTION;
        out.cof = shared_types::CofTerms::default();
        out.policy_state_len = 0;
    }

    fn landmark_for_rule_two(&self, current: Option<Landmark>) -> Option<Landmark> {
        self.confirmed_landmark.or(current)
    }

    fn make_plan(
        &self,
        rule: RuleId,
        fused: &FusedState,
        frame: u64,
        landmark: Option<Landmark>,
    ) -> (Plan, Option<Notice>) {
        let last = match (landmark, self.last_confident) {
            (Some(l), Some(c)) if c.frame > l.frame_id => Some((c.frame, (c.x, c.y))),
            (Some(l), _) => Some((l.frame_id, (l.x, l.y))),
            (None, Some(c)) => Some((c.frame, (c.x, c.y))),
            (None, None) => None,
        };
        let fps = self.cfg.frame_rate_hz;
        let ctx = PlanContext {
            cfg: &self.cfg,
            pose: fused.pose,
            camera: fused.camera,
            world: self.world.as_ref(),
            target_last: last.map(|l| l.1),
            target_velocity: self.target_velocity(),
            seconds_since_seen: last.map_or(0.0, |l| frame.saturating_sub(l.0) as f32 / fps),
        };
        match rule {
            RuleId::One => rules::plan_rule_one(&ctx),
            RuleId::Two => rules::plan_rule_two(
                &ctx,
                self.landmark_for_rule_two(landmark).as_ref(),
                &self.crumbs,
            ),
        }
    }

    /// Decides frame `fused.header.frame_id`: writes every field of `out` except the
    /// transport's trace (the header is copied from `fused`).
    pub fn decide(
        &mut self,
        fused: &FusedState,
        out: &mut Decision,
    ) -> Result<DecisionStats, CognitionError> {
        let h = fused.header;
        let p = fused.pose;
        if ![p.x, p.y, p.z, p.yaw].iter().all(|v| v.is_finite()) {
            self.write_hold(fused, out);
            return Err(CognitionError::NonFinitePose {
                frame_id: h.frame_id,
                x: p.x,
                y: p.y,
                z: p.z,
                yaw: p.yaw,
            });
        }
        let mut stats = DecisionStats::default();
        let key = (h.run_id, h.episode);
        let frame = h.frame_id;
        if self.episode != Some(key) || self.last_frame.is_some_and(|f| frame < f) {
            stats.reset = self.episode.is_some();
            self.reset();
            self.episode = Some(key);
        }
        self.last_frame = Some(frame);
        // A memory restarted mid-episode has lost the history the ACM, the policy state and
        // the rules read: hold until its history is full again (docs/faults.md). A memory that
        // ran from the episode's start has a short history only in the first steps, which
        // are not held.
        if fused.passthrough == 0
            && fused.history_restarted != 0
            && (fused.history_len as usize) < HISTORY
        {
            self.write_hold(fused, out);
            stats.held_for_history = true;
            return Ok(stats);
        }

        // What the memory recorded: the UAV's path and the target's sightings.
        self.crumbs
            .record(frame, &p, self.cfg.rule_two.breadcrumb_spacing_m);
        // The stage's own prediction of the target, before this frame's sighting (for e).
        let predicted = self.predicted_target(frame);
        let landmark = finite_landmark(&fused.landmark);
        if fused.landmark.valid != 0 && landmark.is_none() {
            stats.guarded += 1;
        }
        // The target gate: where the target can be this frame (docs/cognition.md).
        self.update_gate_belief(fused, frame);
        let gate = self.target_gate(frame, fused);
        if let Some(l) = landmark {
            // With a gate, a landmark the memory moved onto a look-alike far from the target
            // is not a sighting of it.
            if gate.is_none_or(|g| g.holds((l.x, l.y))) {
                self.sightings.observe(Sighting {
                    frame: l.frame_id,
                    x: l.x,
                    y: l.y,
                });
            }
        }

        // ACM.
        let a = self.acm.observe_gated(fused, frame, gate);
        stats.class = a.class;
        stats.guarded += a.guarded;
        let confident = a.class == AnomalyClass::Normal
            && !a.map_zero
            && a.window_dominant
            && a.instant_dominant
            && a.target_leads;
        if confident {
            if landmark.is_some() {
                self.confirmed_landmark = landmark;
            }
            if let Some((x, y)) = a.leader.and_then(|l| l.world) {
                self.last_confident = Some(Sighting { frame, x, y });
            }
        }

        if let Some((x, y)) = a
            .target
            .filter(|_| gate.is_some() && !a.map_zero)
            .and_then(|t| t.world)
        {
            self.last_gated = Some(Sighting { frame, x, y });
        }

        if !a.class.is_anomalous() {
            self.given_up = None;
        }
        let tolerance = self.cfg.rule_one.watch_return_tolerance_m;
        if self.handler.is_none() && self.descend_to.is_some_and(|alt| p.z <= alt + tolerance) {
            // Back at the altitude the network flies: nothing to bring down.
            self.descend_to = None;
        }

        // AEM for the rule in force, or the RRM taking over.
        if let Some(mut handler) = self.handler.take() {
            match self.evaluate(&mut handler, &a, frame, landmark, p.z) {
                Verdict::Continue => self.handler = Some(handler),
                Verdict::Recovered { delta } => {
                    // Handed back at the altitude the network flies: nothing left to bring down.
                    self.descend_to = None;
                    self.carry_from(&mut handler.plan, frame);
                    stats.transition = Transition::Recovered;
                    self.aem_status = aem_status::RECOVERED;
                    self.cof.end(frame, true, delta);
                }
                Verdict::GiveUp => {
                    self.carry_from(&mut handler.plan, frame);
                    stats.transition = Transition::GaveUp;
                    self.aem_status = aem_status::GAVE_UP;
                    if handler.descent {
                        // One descent per give-up; it was no anomaly, so no cool-down and no
                        // given-up class: a target that really goes under cover now is Rule 1's.
                        self.descend_to = None;
                    } else {
                        if self.cfg.aem.descend_after_give_up_frames > 0 {
                            if let Some(w) = handler.plan.watch() {
                                self.descend_to = Some(w.return_altitude_m);
                            }
                        }
                        self.cooldown_until = Some(frame + self.cfg.aem.cooldown_frames as u64);
                        self.given_up = Some(handler.anomaly);
                        self.cof.end(frame, false, 0.0);
                    }
                }
                Verdict::Switch(to) => {
                    let (mut plan, notice) = self.make_plan(to, fused, frame, landmark);
                    // A watch handed on from the other rule's watch brings the UAV back down to
                    // where the anomaly was first handled, not to where the switch happened.
                    if let (Some(old), Some(new)) = (handler.plan.watch(), plan.watch_mut()) {
                        new.return_altitude_m = old.return_altitude_m;
                    }
                    self.carry_from(&mut handler.plan, frame);
                    self.carry_into(&mut plan);
                    stats.transition = Transition::Switched {
                        from: handler.rule,
                        to,
                    };
                    stats.notice = notice;
                    handler.rule = to;
                    handler.rule_start = frame;
                    handler.streak = 0;
                    handler.switched = true;
                    handler.plan = plan;
                    self.handler = Some(handler);
                }
            }
        } else {
            let cooling = self.cooldown_until.is_some_and(|until| frame < until);
            if let Some(rule) = self.rule_for(&a).filter(|_| !cooling) {
                let (mut plan, notice) = self.make_plan(rule, fused, frame, landmark);
                self.carry_into(&mut plan);
                if let (Some(alt), Some(w)) = (self.descend_to, plan.watch_mut()) {
                    // Begun high up after a give-up: hand back where the network flies.
                    w.return_altitude_m = w.return_altitude_m.min(alt);
                }
                if self.cof.active_class().is_some_and(|c| c != a.class) {
                    self.cof.end(frame, false, 0.0);
                }
                let s_before = self
                    .unhandled
                    .take()
                    .map_or(a.locked_cumulative, |u| u.s_before);
                self.handler = Some(Handler {
                    rule,
                    anomaly: a.class,
                    handling_start: frame,
                    rule_start: frame,
                    s_before,
                    plan,
                    streak: 0,
                    switched: false,
                    descent: false,
                });
                stats.transition = Transition::Entered(rule);
                stats.notice = notice;
                self.aem_status = aem_status::HANDLING;
                self.cof.start(a.class, a.onset_frame.unwrap_or(frame));
            } else if let Some((alt, at)) = self.descent_due(&a, p.z) {
                // The target seen again high up after a give-up: Rule 1's watch brings it back
                // down as on a recovery (docs/cognition.md, "A descent after a give-up").
                let (mut plan, notice) = self.make_plan(RuleId::One, fused, frame, landmark);
                if let Some(w) = plan.watch_mut() {
                    w.return_altitude_m = alt;
                    w.sighted(at);
                    self.handler = Some(Handler {
                        rule: RuleId::One,
                        anomaly: AnomalyClass::ProlongedOcclusion,
                        handling_start: frame,
                        rule_start: frame,
                        // Handed back on the AEM's test against theta alone: the target is
                        // already seen.
                        s_before: 0.0,
                        plan,
                        streak: 0,
                        switched: true,
                        descent: true,
                    });
                    stats.transition = Transition::Entered(RuleId::One);
                    stats.notice = notice;
                    self.aem_status = aem_status::HANDLING;
                }
            } else if a.class.is_anomalous() {
                // Recognised, not handled (no rule for it, or cooling down): the COF still
                // accounts for it.
                if self.cof.active_class() != Some(a.class) && self.given_up != Some(a.class) {
                    self.cof.end(frame, false, 0.0);
                    self.cof.start(a.class, a.onset_frame.unwrap_or(frame));
                    self.unhandled = Some(Unhandled {
                        s_before: a.locked_cumulative,
                    });
                }
            } else if let Some(u) = self.unhandled.take() {
                let s_new = a.leader.map_or(0.0, |l| l.cumulative);
                let delta = cof::correction(u.s_before, s_new, self.cfg.aem.theta);
                let recovered = !a.map_zero && a.instant_dominant && delta > 0.0;
                self.cof.end(frame, recovered, delta);
            }
        }

        // The decision.
        out.header = h;
        out.pose = p;
        let velocity = self.target_velocity();
        match self.handler.as_mut() {
            Some(handler) => {
                if let Some(w) = handler.plan.watch_mut() {
                    w.observe(&p, &fused.camera, &fused.raw, self.world.as_ref(), velocity);
                }
                let wanted = handler.plan.step(&p, &self.params, self.world.as_ref());
                let (action, outcome) = safety::filter(
                    &p,
                    wanted,
                    self.world.as_ref(),
                    &self.cfg.safety,
                    &self.params.steps,
                );
                stats.safety = outcome;
                stats.route = Some(handler.plan.route);
                out.mode = mode::ANOMALY;
                out.anomaly = handler.anomaly.wire();
                out.rule = handler.rule.wire();
                out.aem = aem_status::HANDLING;
                out.rule_action = action.map_or(NO_ACTION, |a| a.index());
            }
            None => {
                out.mode = mode::NORMAL;
                out.anomaly = a.class.wire();
                out.rule = rule::NONE;
                out.aem = self.aem_status;
                out.rule_action = NO_ACTION;
            }
        }

        // A carried belief goes on being walked and thinned until it is drawn from, or too
        // long after the handling ended.
        let handling = self.handler.is_some();
        if let Some((b, until)) = self.carried.as_mut() {
            if !handling && frame >= *until {
                self.carried = None;
            } else {
                b.predict();
                b.observe(&p, &fused.camera, &fused.raw, self.world.as_ref());
            }
        }

        // COF (a descent is no anomaly: its frames count as the ACM classes them).
        let category = self
            .handler
            .as_ref()
            .filter(|h| !h.descent)
            .map_or(a.class, |h| h.anomaly);
        let np = (fused.peaks.n as usize).min(shared_types::MAX_PEAKS);
        let mut values = [0.0f32; shared_types::MAX_PEAKS];
        for (v, pk) in values.iter_mut().zip(&fused.peaks.peaks[..np]) {
            *v = pk.value;
        }
        let observed = a
            .leader
            .filter(|_| a.instant_dominant && !a.map_zero)
            .and_then(|l| l.world);
        let error_m = match (observed, predicted) {
            (Some(o), Some(pr)) => path::dist(o, pr),
            (Some(_), None) => 0.0,
            (None, _) => self.cfg.cof.error_unobserved_m,
        };
        out.cof = self.cof.frame(&CofFrame {
            frame,
            category,
            reward: cof::map_reward(&values[..np]),
            error_m,
            tracking: a.instant_dominant && !a.map_zero,
        });

        flatten_policy_state(fused, &mut out.policy_state);
        out.policy_state_len = POLICY_STATE_DIM as u32;
        Ok(stats)
    }

    /// The target gate for `frame` (`AcmConfig::target_gate_m`): around the last confident
    /// position moved along the target's velocity (at most `rule_one.target_lead_max_m`), its
    /// radius widening with the time since. `None` with the gate off or before the first
    /// confident sighting of the episode.
    fn target_gate(&self, frame: u64, fused: &FusedState) -> Option<acm::TargetGate> {
        let a = &self.cfg.acm;
        if a.target_gate_m <= 0.0 {
            return None;
        }
        let c = self.last_confident?;
        let fps = self.cfg.frame_rate_hz;
        let dt = frame.saturating_sub(c.frame) as f32 / fps;
        let (vx, vy) = self
            .target_velocity()
            .filter(|_| a.target_gate_lead)
            .unwrap_or((0.0, 0.0));
        let (mut dx, mut dy) = (vx * dt, vy * dt);
        let lead = dx.hypot(dy);
        let cap = self.cfg.rule_one.target_lead_max_m;
        if lead > cap && lead > 0.0 {
            dx *= cap / lead;
            dy *= cap / lead;
        }
        let mut gate = acm::TargetGate::circle(
            c.x + dx,
            c.y + dy,
            (a.target_gate_m + a.target_gate_growth_mps * dt).min(a.target_gate_max_m),
        );
        if let Some(b) = &self.gate_belief {
            // Where the target cannot be by what the camera has watched since: not the target
            // (docs/cognition.md, "The search belief").
            let n = (fused.n_tracked as usize).min(shared_types::MAX_PEAKS);
            let block = rules::block_ground_m(&fused.pose, &fused.camera);
            let r = a.target_gate_belief_m + block;
            let spread = b.spread();
            let need = a.target_gate_belief_density * r * r / (r * r + spread * spread);
            for tp in &fused.tracked[..n] {
                if tp.world_x.is_finite()
                    && tp.world_y.is_finite()
                    && b.support((tp.world_x, tp.world_y), r) < need
                {
                    gate.exclude(tp.id);
                }
            }
        }
        Some(gate)
    }

    /// A descent is due (`aem.descend_after_give_up_frames`): the UAV is above the altitude a
    /// given-up watch took over at and the target is seen, as the AEM sees a recovery. The
    /// altitude and where the target is.
    fn descent_due(&self, a: &AcmFrame, z: f32) -> Option<(f32, (f32, f32))> {
        let alt = self.descend_to?;
        // Only Rule 1's watch can bring a target down; an anomaly the COF still has open
        // (`unhandled`) is closed on this normal frame first, and the descent may begin on the
        // next.
        let on = self.cfg.aem.descend_after_give_up_frames > 0
            && self.cfg.rules.has_rule_one()
            && self.cfg.rule_one.route == config::RouteChoice::Watch
            && self.unhandled.is_none();
        let high = z > alt + self.cfg.rule_one.watch_return_tolerance_m;
        if !(on && high && a.target_seen()) {
            return None;
        }
        a.target.and_then(|l| l.world).map(|at| (alt, at))
    }

    /// The target's velocity from the memory's sightings (`rule_one.heading_window_frames`),
    /// `None` below `rule_one.heading_min_speed_mps`.
    fn target_velocity(&self) -> Option<(f32, f32)> {
        self.sightings.velocity(
            self.cfg.rule_one.heading_window_frames as u64,
            self.cfg.frame_rate_hz,
            self.cfg.rule_one.heading_min_speed_mps,
        )
    }

    /// Where the stage expects the target now: the newest sighting moved along its velocity.
    fn predicted_target(&self, frame: u64) -> Option<(f32, f32)> {
        let s = self.sightings.newest()?;
        let fps = self.cfg.frame_rate_hz;
        let dt = frame.saturating_sub(s.frame) as f32 / fps;
        let v = self.target_velocity().unwrap_or((0.0, 0.0));
        Some((s.x + v.0 * dt, s.y + v.1 * dt))
    }
}

#[cfg(test)]
mod tests;
