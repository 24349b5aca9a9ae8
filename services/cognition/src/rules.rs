//! RRM, the rule reasoning module (paper, Methods, "Predefined expert rules in the RRM").
//!
//! A rule is planned once, when it takes over, into a [`Plan`]: waypoints to fly through,
//! a point to face at the end, then a search (a widening heading sweep). Each frame the plan
//! gives one discrete action (`geometry::action_towards` to follow waypoints, rotations to
//! face), which the safety check then approves or replaces.

use crate::config::{CognitionConfig, RouteChoice};
use crate::path::{around_circle, dist, segment_hits_circle, unit, wrap_angle, P2};
use crate::safety::{self, WorldView};
use crate::track::Breadcrumbs;
use shared_types::geometry::{action_towards, centring_cost, ActionSteps, ALTITUDE_COST_PER_M2};
use shared_types::{rule, CameraIntrinsics, FlightAction, Landmark, Obstacle, UavPose};
use std::f32::consts::FRAC_PI_2;

mod belief;
mod cover;
mod rule_one;
mod rule_two;
pub use belief::{Belief, BeliefModel, ParticleView, MAX_BELIEF_PARTICLES};
pub use cover::{CoverPath, CoverSearch, MAX_COVER_POINTS};
pub use rule_one::plan_rule_one;
pub use rule_two::plan_rule_two;

/// Most waypoints one plan holds.
pub const MAX_WAYPOINTS: usize = 64;

/// The rule in force.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RuleId {
    /// Rule 1, prolonged occlusion.
    One,
    /// Rule 2, intense interference.
    Two,
}

impl RuleId {
    /// The wire value of `Decision::rule`.
    pub fn wire(self) -> u8 {
        match self {
            RuleId::One => rule::RULE_ONE,
            RuleId::Two => rule::RULE_TWO,
        }
    }
}

/// How a plan gets where it goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// Rule 1: climb above the occluder and fly straight over it.
    Over,
    /// Rule 1: around the occluder's boundary circle (tangent, arc, tangent).
    Around,
    /// Rule 1: the straight line to the viewpoint already clears the occluder.
    Direct,
    /// Rule 1 fallback: climb to the safe height, then (with bounds) approach the target.
    SafeHeight,
    /// Rule 1: over the occluder, watching the target's predicted position (`Watch`).
    Watch,
    /// Rule 2: back along the recorded path to the landmark.
    Retrace,
    /// Search where the UAV is (no landmark, no target estimate).
    InPlace,
}

/// Something a plan wants the operator to know, once per plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Notice {
    /// No world map received yet: Rule 1 only climbs to the safe height (no horizontal
    /// motion without known bounds) and searches.
    RuleOneNoWorldMap,
    /// The world map has no obstacles: Rule 1 climbs to the safe height and approaches the
    /// target's last known position from above.
    RuleOneNoObstacles,
    /// No obstacle within reach of the target's last known position: as above.
    RuleOneNoOccluderNearTarget,
    /// No target position known at all: Rule 1 climbs to the safe height and searches.
    RuleOneNoTargetEstimate,
    /// No landmark in this episode: Rule 2 searches where the UAV is.
    RuleTwoNoLandmark,
}

impl Notice {
    pub fn message(self) -> &'static str {
        match self {
            Notice::RuleOneNoWorldMap => "rule 1: no world map yet; climbing to the safe height and searching in place (no horizontal rule motion without bounds)",
            Notice::RuleOneNoObstacles => "rule 1: the obstacle map is empty; climbing to the safe height and approaching the last known target position",
            Notice::RuleOneNoOccluderNearTarget => "rule 1: no obstacle near the last known target position; climbing to the safe height and approaching it",
            Notice::RuleOneNoTargetEstimate => "rule 1: no target position known; climbing to the safe height and searching",
            Notice::RuleTwoNoLandmark => "rule 2: no landmark in this episode; searching in place",
        }
    }
}

/// A point to fly through.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Waypoint {
    pub x: f32,
    pub y: f32,
    pub z: f32,
}

/// Where a plan is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Travel,
    Face,
    Search,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Sweep {
    center: f32,
    dir: f32,
    amplitude: f32,
}

/// One rule's plan.
#[derive(Debug, Clone)]
pub struct Plan {
    pub rule: RuleId,
    pub route: Route,
    waypoints: [Waypoint; MAX_WAYPOINTS],
    n: usize,
    next: usize,
    /// Point to face once the waypoints are done.
    pub face_point: Option<P2>,
    /// The target position the plan aims to see (Rule 1: predicted along its heading).
    pub target_estimate: Option<P2>,
    /// Rule 1's occluder.
    pub occluder: Option<Obstacle>,
    pub phase: Phase,
    sweep: Sweep,
    /// Route "watch": what the UAV keeps in view.
    watch: Option<Watch>,
}

/// Rule 1's watch (route "watch"): the target's last sighting and velocity, how long it has
/// been hidden, and the altitude to watch from.
#[derive(Debug, Clone)]
pub struct Watch {
    pub from: P2,
    pub velocity: P2,
    pub hidden_s: f32,
    pub frame_s: f32,
    pub horizon_s: f32,
    pub lead_max_m: f32,
    pub altitude_m: f32,
    /// The altitude climbed to while the target is unseen (`altitude_m` until a sighting).
    pub climb_altitude_m: f32,
    /// Unseen this long after a sighting, seconds, the watch climbs again (0: never).
    pub rearm_s: f32,
    /// The altitude Rule 1 took over at: once the target is seen again the watch brings the
    /// UAV back down to it, keeping the target centred, before it hands back (the network
    /// flies from the altitudes it was trained at).
    pub return_altitude_m: f32,
    /// The target was seen again (and is being approached).
    pub reacquired: bool,
    pub camera: CameraIntrinsics,
    /// The chain of obstacles the hidden target walks under, if it was found
    /// (`rule_one.watch_follow_cover`): the prediction follows it instead of the straight
    /// heading.
    pub cover: Option<CoverPath>,
    /// `rule_one.watch_belief_particles`: the search belief's model (`None`: off).
    pub belief_model: Option<BeliefModel>,
    /// The search belief while the target has been unseen for `BELIEF_AFTER_S` or more.
    pub belief: Option<Belief>,
    /// The target's velocity as the stage last estimated it (for a belief begun after a
    /// sighting, when `velocity` is zero).
    pub velocity_hint: Option<P2>,
    /// `rule_one.watch_belief_sightlines`.
    pub belief_sightlines: bool,
    /// `rule_one.watch_belief_sightlines_trees`.
    pub belief_sightlines_trees: bool,
    /// `rule_one.watch_belief_keep_share`, and the belief a sighting set aside (walked and
    /// thinned on while the target is seen; drawn from when it is lost again).
    pub belief_keep_share: f32,
    pub kept_belief: Option<Belief>,
    /// The share the next belief begun draws from `kept_belief`: the keep share after a
    /// sighting, `rule_one.watch_belief_carry_share` for a belief carried in from an earlier
    /// watch.
    pub merge_share: f32,
    /// A sighting sets the belief aside (with either share on).
    sets_aside: bool,

    /// Frames seen by this watch (seeds the belief's generator).
    frames: u64,
}

/// Unseen this long, seconds, the watch's search belief takes over from the prediction.
pub const BELIEF_AFTER_S: f32 = 0.5;

impl Watch {
    /// A watch of the target last seen at `from` (with the context's velocity and time since),
    /// climbing to `altitude_m` until a sighting and coming back down to the altitude of the
    /// takeover after one; the prediction along `cover`, if any.
    pub fn new(ctx: &PlanContext, from: P2, altitude_m: f32, cover: Option<CoverPath>) -> Watch {
        let r1 = &ctx.cfg.rule_one;
        Watch {
            from,
            velocity: ctx.target_velocity.unwrap_or((0.0, 0.0)),
            hidden_s: ctx.seconds_since_seen.max(0.0),
            frame_s: 1.0 / ctx.cfg.frame_rate_hz,
            horizon_s: r1.watch_horizon_s,
            lead_max_m: r1.watch_lead_max_m.unwrap_or(r1.target_lead_max_m),
            altitude_m,
            climb_altitude_m: altitude_m,
            rearm_s: r1.watch_rearm_s,
            return_altitude_m: ctx.pose.z,
            reacquired: false,
            camera: ctx.camera,
            cover,
            belief_model: (r1.watch_belief_particles > 0).then(|| {
                BeliefModel::new(r1, ctx.cfg.frame_rate_hz, r1.watch_belief_particles, false)
            }),
            belief: None,
            velocity_hint: ctx.target_velocity,
            belief_sightlines: r1.watch_belief_sightlines,
            belief_sightlines_trees: r1.watch_belief_sightlines_trees,
            belief_keep_share: r1.watch_belief_keep_share,
            kept_belief: None,
            merge_share: 0.0,
            sets_aside: r1.watch_belief_keep_share > 0.0 || r1.watch_belief_carry_share > 0.0,

            frames: 0,
        }
    }

    /// What this frame shows the search belief (with one on): begun once the target has been
    /// unseen for `BELIEF_AFTER_S`, walked one frame, thinned where the camera sees open
    /// ground and perception found nothing.
    pub fn observe(
        &mut self,
        pose: &UavPose,
        cam: &CameraIntrinsics,
        raw: &[f32; shared_types::GRID_CELLS],
        world: Option<&WorldView>,
        velocity: Option<P2>,
    ) {
        self.frames += 1;
        if velocity.is_some() {
            self.velocity_hint = velocity;
        }
        let Some(model) = self.belief_model else {
            return;
        };
        if self.hidden_s < BELIEF_AFTER_S {
            self.belief = None;
            // What the set-aside belief knew goes on being walked and thinned.
            if let Some(k) = self.kept_belief.as_mut() {
                k.predict();
                k.observe(pose, cam, raw, world);
            }
            return;
        }
        match self.belief.as_mut() {
            Some(b) => b.predict(),
            None => {
                let v = (self.velocity.0.hypot(self.velocity.1) > 0.0)
                    .then_some(self.velocity)
                    .or(self.velocity_hint);
                let cover = self.cover.filter(|_| self.follows_cover());
                self.belief = Some(Belief::new(
                    model,
                    self.from,
                    v,
                    cover,
                    self.hidden_s,
                    self.frames
                        ^ ((self.from.0.to_bits() as u64) << 32)
                        ^ self.from.1.to_bits() as u64,
                ));
                if let (Some(b), Some(k)) = (self.belief.as_mut(), self.kept_belief.take()) {
                    b.merge_from(&k, self.merge_share);
                }
            }
        }
        if let Some(b) = self.belief.as_mut() {
            b.observe(pose, cam, raw, world);
        }
    }

    /// The target seen again at world (x, y): follow it there and head back down.
    pub fn sighted(&mut self, at: P2) {
        self.from = at;
        self.velocity = (0.0, 0.0);
        self.hidden_s = 0.0;
        self.cover = None;
        // Kept through the sighting (with the option on): the first frame of a run of
        // sightings sets the belief aside; a belief begun after that is one walked since.
        let belief = self.belief.take();
        if self.sets_aside && belief.is_some() {
            self.kept_belief = belief;
            self.merge_share = self.belief_keep_share;
        }
        if !self.reacquired {
            self.reacquired = true;
            self.altitude_m = self.return_altitude_m;
        }
    }

    /// The belief this watch would hand on when it ends: the one set aside at the last
    /// sighting (it knows nothing of what was sighted), else the one searching now.
    pub fn take_search_belief(&mut self) -> Option<Belief> {
        self.kept_belief.take().or_else(|| self.belief.take())
    }

    /// A belief an earlier watch handed on: the belief this watch begins draws `share` of
    /// its particles from it.
    pub fn carry_in(&mut self, belief: Belief, share: f32) {
        self.kept_belief = Some(belief);
        self.merge_share = share;
    }

    /// Back at the altitude Rule 1 took over at (within `tolerance_m`).
    pub fn returned(&self, z: f32, tolerance_m: f32) -> bool {
        z <= self.return_altitude_m + tolerance_m
    }

    /// Where the target should be now: the last sighting moved along its velocity for the
    /// time hidden (at most `horizon_s`, at most `lead_max_m`); under a known cover, along the
    /// cover at its speed to the cover's far end.
    pub fn predicted(&self) -> P2 {
        if let Some(b) = &self.belief {
            return b.mean();
        }
        // A cover shorter than the straight lead says less than the heading does.
        if let Some(cover) = self.cover.filter(|_| self.follows_cover()) {
            let speed = self.velocity.0.hypot(self.velocity.1);
            return cover.at(speed * self.hidden_s.max(0.0));
        }
        let t = self.hidden_s.min(self.horizon_s).max(0.0);
        let (dx, dy) = (self.velocity.0 * t, self.velocity.1 * t);
        let d = dx.hypot(dy);
        let k = if d > self.lead_max_m && d > 0.0 {
            self.lead_max_m / d
        } else {
            1.0
        };
        (self.from.0 + dx * k, self.from.1 + dy * k)
    }

    /// The prediction walks along a known cover (one longer than the straight lead, not yet
    /// given up for a sighting).
    pub fn follows_cover(&self) -> bool {
        self.cover.is_some_and(|c| c.length() > self.lead_max_m)
    }

    /// The action after which the predicted point appears closest to the image centre, with
    /// altitude away from the watch altitude costing a little (one-step look-ahead over the
    /// 12 actions with the world's step sizes).
    fn action(
        &self,
        pose: &UavPose,
        steps: &ActionSteps,
        world: Option<&WorldView>,
    ) -> FlightAction {
        let p = self.predicted();
        // Which particles a building hides, from here: one step moves the UAV a few
        // centimetres, so the 12 candidate views share the sight lines of this one.
        let mut blocked = [false; MAX_BELIEF_PARTICLES];
        let sightlines = match (&self.belief, world) {
            (Some(b), Some(w)) if self.belief_sightlines => {
                b.blocked_by(pose, w, self.belief_sightlines_trees, &mut blocked);
                Some(&blocked)
            }
            _ => None,
        };
        let mut best = (f32::INFINITY, FlightAction::Up);
        for a in FlightAction::ALL {
            let next = a.apply(pose, steps);
            let cost = match &self.belief {
                // With a search belief: as much of it in view as can be, nearest the centre.
                Some(b) => {
                    b.framing_cost(&next, &self.camera, sightlines)
                        + ALTITUDE_COST_PER_M2 * (next.z - self.altitude_m).powi(2)
                }
                None => centring_cost(&next, &self.camera, [p.0, p.1, 1.1], self.altitude_m),
            };
            if cost < best.0 {
                best = (cost, a);
            }
        }
        best.1
    }
}

/// The ground size of one map block at the image centre seen from `pose`, metres: the slant
/// range to the centre times the block's angle.
pub fn block_ground_m(pose: &UavPose, cam: &CameraIntrinsics) -> f32 {
    let pitch = cam.pitch;
    if !(pitch.is_finite() && pitch > 0.05 && cam.fx.is_finite() && cam.fx > 0.0) {
        return 1.0;
    }
    let slant = pose.z.max(0.5) / pitch.sin();
    let block_px = 2.0 * cam.cx / shared_types::GRID as f32;
    slant * block_px / cam.fx
}

/// Parameters of following a plan.
#[derive(Debug, Clone, Copy)]
pub struct StepParams {
    pub steps: ActionSteps,
    pub reach_m: f32,
    pub sweep_step: f32,
    pub sweep_max: f32,
}

impl StepParams {
    /// The parameters with the step sizes of `steps` (the world's, or
    /// `ActionSteps::default()` before a world map arrived).
    pub fn from_config(cfg: &CognitionConfig, steps: ActionSteps) -> Self {
        StepParams {
            steps,
            reach_m: cfg.rule_one.waypoint_reach_m,
            sweep_step: cfg.rule_two.search_sweep_step_deg.to_radians(),
            // +-180 degrees is one heading: stop just short so the sweep keeps turning.
            sweep_max: cfg.rule_two.search_sweep_max_deg.min(175.0).to_radians(),
        }
    }
}

/// The rotation that turns `yaw` towards `desired`, or `None` within half a turn step.
pub fn turn_towards(yaw: f32, desired: f32, steps: &ActionSteps) -> Option<FlightAction> {
    let err = wrap_angle(desired - yaw);
    let half = steps.yaw_deg.to_radians() / 2.0;
    if err.abs() <= half + 1e-4 {
        None
    } else if err > 0.0 {
        Some(FlightAction::RotateLeft)
    } else {
        Some(FlightAction::RotateRight)
    }
}

/// One step towards a waypoint: climb first, then the horizontal move, and descend only at
/// the final waypoint (higher is never closer to an obstacle). `None` when it is reached.
fn follow(pose: &UavPose, wp: &Waypoint, last: bool, p: &StepParams) -> Option<FlightAction> {
    let vtol = p.steps.vertical_m / 2.0;
    let dz = wp.z - pose.z;
    let (dx, dy) = (wp.x - pose.x, wp.y - pose.y);
    if dz > vtol {
        Some(FlightAction::Up)
    } else if dx.hypot(dy) > p.reach_m {
        Some(action_towards(pose.yaw, dx, dy))
    } else if last && dz < -vtol {
        Some(FlightAction::Down)
    } else {
        None
    }
}

impl Plan {
    /// The plan of `rule` that keeps `watch`'s prediction at the image centre.
    fn watching(rule: RuleId, watch: Watch) -> Self {
        let mut plan = Plan::new(rule, Route::Watch);
        plan.target_estimate = Some(watch.predicted());
        plan.face_point = plan.target_estimate;
        plan.watch = Some(watch);
        plan
    }

    fn new(rule: RuleId, route: Route) -> Self {
        Plan {
            rule,
            route,
            waypoints: [Waypoint::default(); MAX_WAYPOINTS],
            n: 0,
            next: 0,
            face_point: None,
            target_estimate: None,
            occluder: None,
            phase: Phase::Travel,
            sweep: Sweep {
                center: 0.0,
                dir: 1.0,
                amplitude: 0.0,
            },
            watch: None,
        }
    }

    /// Route "watch": what the UAV keeps in view.
    pub fn watch(&self) -> Option<&Watch> {
        self.watch.as_ref()
    }

    pub fn watch_mut(&mut self) -> Option<&mut Watch> {
        self.watch.as_mut()
    }

    fn push(&mut self, wp: Waypoint) {
        if self.n < MAX_WAYPOINTS {
            self.waypoints[self.n] = wp;
            self.n += 1;
        } else {
            // Keep the goal: the last slot always holds the newest (final) point.
            self.waypoints[MAX_WAYPOINTS - 1] = wp;
        }
    }

    pub fn waypoints(&self) -> &[Waypoint] {
        &self.waypoints[..self.n]
    }

    /// The last waypoint, where the travel ends.
    pub fn goal(&self) -> Option<Waypoint> {
        self.waypoints().last().copied()
    }

    /// Index of the next waypoint to reach.
    pub fn next_waypoint(&self) -> usize {
        self.next
    }

    /// The action this plan wants from `pose` (before the safety check); `world` is the
    /// obstacle map, if there is one.
    pub fn step(
        &mut self,
        pose: &UavPose,
        p: &StepParams,
        world: Option<&WorldView>,
    ) -> FlightAction {
        if let Some(w) = self.watch.as_mut() {
            w.hidden_s += w.frame_s;
            if w.reacquired && w.rearm_s > 0.0 && w.hidden_s >= w.rearm_s {
                // Seen again, then lost again: back up to watch from the last sighting.
                w.reacquired = false;
                w.altitude_m = w.climb_altitude_m;
            }
            self.target_estimate = Some(w.predicted());
            self.face_point = self.target_estimate;
            return w.action(pose, &p.steps, world);
        }
        // A frame never goes without an action: finishing a phase falls through to the next.
        for _ in 0..(MAX_WAYPOINTS + 3) {
            match self.phase {
                Phase::Travel => {
                    if self.next >= self.n {
                        self.phase = Phase::Face;
                        continue;
                    }
                    let last = self.next + 1 == self.n;
                    match follow(pose, &self.waypoints[self.next], last, p) {
                        Some(a) => return a,
                        None => self.next += 1,
                    }
                }
                Phase::Face => {
                    if let Some(fp) = self.face_point {
                        let desired = (fp.1 - pose.y).atan2(fp.0 - pose.x);
                        if dist(fp, (pose.x, pose.y)) > 1e-3 {
                            if let Some(a) = turn_towards(pose.yaw, desired, &p.steps) {
                                return a;
                            }
                        }
                    }
                    self.phase = Phase::Search;
                    self.sweep = Sweep {
                        center: pose.yaw,
                        dir: 1.0,
                        amplitude: p.sweep_step.min(p.sweep_max),
                    };
                }
                Phase::Search => return self.sweep_step(pose.yaw, p),
            }
        }
        self.sweep_step(pose.yaw, p)
    }

    /// The search: sweep the heading left and right of where the UAV looked on arrival,
    /// widening every full sweep.
    fn sweep_step(&mut self, yaw: f32, p: &StepParams) -> FlightAction {
        let s = &mut self.sweep;
        for _ in 0..2 {
            let target = s.center + s.dir * s.amplitude;
            if let Some(a) = turn_towards(yaw, target, &p.steps) {
                return a;
            }
            s.dir = -s.dir;
            if s.dir > 0.0 {
                s.amplitude = (s.amplitude + p.sweep_step).min(p.sweep_max);
            }
        }
        if s.dir > 0.0 {
            FlightAction::RotateLeft
        } else {
            FlightAction::RotateRight
        }
    }
}

/// What the rules know when they plan.
#[derive(Debug, Clone, Copy)]
pub struct PlanContext<'a> {
    pub cfg: &'a CognitionConfig,
    pub pose: UavPose,
    pub camera: CameraIntrinsics,
    pub world: Option<&'a WorldView>,
    /// The target's last known position (landmark or last confident tracked peak).
    pub target_last: Option<P2>,
    /// Its estimated velocity, m/s.
    pub target_velocity: Option<P2>,
    /// Seconds since the target was last known there.
    pub seconds_since_seen: f32,
}

impl PlanContext<'_> {
    /// The highest altitude a plan may climb to: the world's ceiling less the safety margin,
    /// unbounded without a world map.
    pub fn ceiling(&self) -> f32 {
        self.world
            .map_or(f32::INFINITY, |w| w.ceiling(&self.cfg.safety))
    }
}
