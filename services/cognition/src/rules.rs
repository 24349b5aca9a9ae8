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
use shared_types::geometry::{action_towards, centring_cost, ActionSteps};
use shared_types::{rule, CameraIntrinsics, FlightAction, Landmark, Obstacle, UavPose};
use std::f32::consts::FRAC_PI_2;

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
#[derive(Debug, Clone, Copy)]
pub struct Watch {
    pub from: P2,
    pub velocity: P2,
    pub hidden_s: f32,
    pub frame_s: f32,
    pub horizon_s: f32,
    pub lead_max_m: f32,
    pub altitude_m: f32,
    /// The altitude Rule 1 took over at: once the target is seen again the watch brings the
    /// UAV back down to it, keeping the target centred, before it hands back (the network
    /// flies from the altitudes it was trained at).
    pub return_altitude_m: f32,
    /// The target was seen again (and is being approached).
    pub reacquired: bool,
    pub camera: CameraIntrinsics,
}

impl Watch {
    /// The target seen again at world (x, y): follow it there and head back down.
    pub fn sighted(&mut self, at: P2) {
        self.from = at;
        self.velocity = (0.0, 0.0);
        self.hidden_s = 0.0;
        if !self.reacquired {
            self.reacquired = true;
            self.altitude_m = self.return_altitude_m;
        }
    }

    /// Back at the altitude Rule 1 took over at (within `tolerance_m`).
    pub fn returned(&self, z: f32, tolerance_m: f32) -> bool {
        z <= self.return_altitude_m + tolerance_m
    }

    /// Where the target should be now: the last sighting moved along its velocity for the
    /// time hidden (at most `horizon_s`, at most `lead_max_m`).
    pub fn predicted(&self) -> P2 {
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

    /// The action after which the predicted point appears closest to the image centre, with
    /// altitude away from the watch altitude costing a little (one-step look-ahead over the
    /// 12 actions with the world's step sizes).
    fn action(&self, pose: &UavPose, steps: &ActionSteps) -> FlightAction {
        let p = self.predicted();
        let mut best = (f32::INFINITY, FlightAction::Up);
        for a in FlightAction::ALL {
            let next = a.apply(pose, steps);
            let cost = centring_cost(&next, &self.camera, [p.0, p.1, 1.1], self.altitude_m);
            if cost < best.0 {
                best = (cost, a);
            }
        }
        best.1
    }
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

    /// The action this plan wants from `pose` (before the safety check).
    pub fn step(&mut self, pose: &UavPose, p: &StepParams) -> FlightAction {
        if let Some(w) = self.watch.as_mut() {
            w.hidden_s += w.frame_s;
            self.target_estimate = Some(w.predicted());
            self.face_point = self.target_estimate;
            return w.action(pose, &p.steps);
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

/// Ground distance at which the target sits at the image centre: altitude / tan(pitch).
fn standoff(z: f32, cam: &CameraIntrinsics, cfg: &CognitionConfig) -> f32 {
    let r = &cfg.rule_one;
    let pitch = cam.pitch;
    if !(pitch.is_finite() && pitch > 0.05 && pitch < FRAC_PI_2 - 0.05) {
        return r.standoff_default_m;
    }
    (z.max(0.0) / pitch.tan()).clamp(r.standoff_min_m, r.standoff_max_m)
}

/// Nearest ground distance the camera sees ahead: altitude / tan(pitch + half vertical fov).
fn near_ground(z: f32, cam: &CameraIntrinsics) -> f32 {
    let half = if cam.fy.is_finite() && cam.fy > 0.0 && cam.cy.is_finite() {
        (cam.cy / cam.fy).atan()
    } else {
        0.0
    };
    let a = cam.pitch + half;
    if !a.is_finite() || a >= FRAC_PI_2 - 1e-3 {
        0.0
    } else if a <= 0.0 {
        f32::INFINITY
    } else {
        z.max(0.0) / a.tan()
    }
}

/// The predicted target position: last known position plus its heading, moved at its speed
/// for the time it has been hidden, at most `target_lead_max_m`.
fn predict(ctx: &PlanContext) -> Option<P2> {
    let t = ctx.target_last?;
    let Some(v) = ctx.target_velocity else {
        return Some(t);
    };
    let speed = v.0.hypot(v.1);
    let lead = (speed * ctx.seconds_since_seen.max(0.0)).min(ctx.cfg.rule_one.target_lead_max_m);
    Some(match unit(v) {
        Some(u) => (t.0 + u.0 * lead, t.1 + u.1 * lead),
        None => t,
    })
}

/// The fallback of Rule 1: climb to the safe height and, with bounds and a target estimate,
/// approach it to the viewing distance; then face it and search.
fn safe_height_plan(
    ctx: &PlanContext,
    target: Option<P2>,
    notice: Notice,
) -> (Plan, Option<Notice>) {
    let cfg = ctx.cfg;
    let s = &cfg.safety;
    let ceiling = ctx.world.map_or(f32::INFINITY, |w| w.ceiling(s));
    let z = cfg.rule_one.safe_height_m.min(ceiling).max(ctx.pose.z);
    let mut plan = Plan::new(RuleId::One, Route::SafeHeight);
    plan.target_estimate = target;
    let u = (ctx.pose.x, ctx.pose.y);
    let mut goal = u;
    if let (Some(w), Some(t)) = (ctx.world, target) {
        let d = standoff(z, &ctx.camera, cfg);
        goal = match unit((t.0 - u.0, t.1 - u.1)) {
            Some(dir) if dist(u, t) > d => (t.0 - dir.0 * d, t.1 - dir.1 * d),
            _ => u,
        };
        goal = w.clamp_xy(s, goal, 0.5);
        plan.face_point = Some(t);
    } else if ctx.world.is_none() {
        plan.face_point = target;
    }
    plan.push(Waypoint {
        x: goal.0,
        y: goal.1,
        z,
    });
    (plan, Some(notice))
}

/// Rule 1, route "watch": over the occluder, keeping the target's predicted position at the
/// image centre from `rule_one.watch_altitude_m` (clamped below the ceiling, never below the
/// current altitude), so that wherever it comes out it comes out in view (paper, Results: the
/// UAV "flies directly over the obstructions"). Without a target estimate: the safe-height
/// fallback.
fn plan_watch(ctx: &PlanContext) -> (Plan, Option<Notice>) {
    let cfg = ctx.cfg;
    let r1 = &cfg.rule_one;
    let Some(from) = ctx.target_last else {
        return safe_height_plan(ctx, None, Notice::RuleOneNoTargetEstimate);
    };
    let ceiling = ctx.world.map_or(f32::INFINITY, |w| w.ceiling(&cfg.safety));
    let mut plan = Plan::new(RuleId::One, Route::Watch);
    let watch = Watch {
        from,
        velocity: ctx.target_velocity.unwrap_or((0.0, 0.0)),
        hidden_s: ctx.seconds_since_seen.max(0.0),
        frame_s: 1.0 / cfg.frame_rate_hz,
        horizon_s: r1.watch_horizon_s,
        lead_max_m: r1.target_lead_max_m,
        altitude_m: r1.watch_altitude_m.min(ceiling).max(ctx.pose.z),
        return_altitude_m: ctx.pose.z,
        reacquired: false,
        camera: ctx.camera,
    };
    plan.target_estimate = Some(watch.predicted());
    plan.face_point = plan.target_estimate;
    plan.watch = Some(watch);
    (plan, None)
}

/// The obstacle nearest to `t` (by distance to its boundary), if within `radius` of it.
fn nearest_occluder(world: &WorldView, t: P2, radius: f32) -> Option<Obstacle> {
    world
        .obstacles()
        .iter()
        .map(|o| (o, (dist(t, (o.cx, o.cy)) - o.radius).max(0.0)))
        .filter(|(_, d)| *d <= radius)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(o, _)| *o)
}

/// The viewpoint on the occluder's far side: looking away from the occluder at the target
/// when it is far enough ahead to be in view, otherwise beyond the target looking back.
/// `n` is the unit direction from the occluder's centre to its far side.
fn viewpoint(o: P2, r_path: f32, n: P2, t: P2, z: f32, ctx: &PlanContext) -> P2 {
    let cfg = ctx.cfg;
    let s = standoff(z, &ctx.camera, cfg);
    let along = (t.0 - o.0) * n.0 + (t.1 - o.1) * n.1;
    let a = r_path.max(along - s);
    let ahead = along - a;
    if ahead > 0.0 && ahead >= near_ground(z, &ctx.camera) * cfg.rule_one.near_view_factor {
        (o.0 + n.0 * a, o.1 + n.1 * a)
    } else {
        let sb = s.max(r_path - along + 0.5);
        (t.0 + n.0 * sb, t.1 + n.1 * sb)
    }
}

/// Rule 1 (prolonged occlusion): a path P from the UAV U that clears the occluder's boundary
/// (centre O, radius r) and reaches its far side, as close to the target T as the camera
/// allows (paper, Methods). Over the occluder or around it, whichever takes fewer actions.
pub fn plan_rule_one(ctx: &PlanContext) -> (Plan, Option<Notice>) {
    let cfg = ctx.cfg;
    let r1 = &cfg.rule_one;
    let s = &cfg.safety;
    if r1.route == RouteChoice::Watch {
        return plan_watch(ctx);
    }
    let target = predict(ctx);
    let Some(world) = ctx.world else {
        return safe_height_plan(ctx, target, Notice::RuleOneNoWorldMap);
    };
    if world.obstacles().is_empty() {
        return safe_height_plan(ctx, target, Notice::RuleOneNoObstacles);
    }
    let (Some(t_last), Some(t)) = (ctx.target_last, target) else {
        return safe_height_plan(ctx, None, Notice::RuleOneNoTargetEstimate);
    };
    let Some(obs) = nearest_occluder(world, t_last, r1.occluder_search_radius_m) else {
        return safe_height_plan(ctx, target, Notice::RuleOneNoOccluderNearTarget);
    };

    let u = (ctx.pose.x, ctx.pose.y);
    let o = (obs.cx, obs.cy);
    let boundary = obs.radius + r1.boundary_margin_m;
    let arc_step = r1.arc_step_deg.to_radians();
    let r_path = boundary / (arc_step / 2.0).cos();
    // The far side: where the target is (or heads), or opposite the UAV when it is inside
    // the obstacle's own circle (under the trees, behind the umbrella).
    let n = if dist(t, o) > obs.radius {
        unit((t.0 - o.0, t.1 - o.1))
    } else {
        None
    }
    .or_else(|| unit((o.0 - u.0, o.1 - u.1)))
    .unwrap_or((1.0, 0.0));

    let floor = safety::floor(Some(world), s);
    let z_here = ctx.pose.z.max(floor);
    let ceiling = world.ceiling(s);
    let over_z = obs.height + r1.over_margin_m;
    let over_ok = r1.route != RouteChoice::Around && over_z <= ceiling;
    let around_ok = r1.route != RouteChoice::Over || !over_ok;
    // Costs in actions, with the step sizes the simulator applies (the world map's).
    let h = world.steps.horizontal_m;
    let v = world.steps.vertical_m;

    let plan_for = |route: Route| -> (Plan, f32) {
        let mut plan = Plan::new(RuleId::One, route);
        plan.occluder = Some(obs);
        plan.target_estimate = Some(t);
        plan.face_point = Some(t);
        let z = if route == Route::Over {
            z_here.max(over_z)
        } else {
            z_here
        };
        let g = world.clamp_xy(s, viewpoint(o, r_path, n, t, z, ctx), 0.5);
        let cost = match route {
            Route::Over => {
                plan.push(Waypoint { x: g.0, y: g.1, z });
                (z - ctx.pose.z).max(0.0) / v + dist(u, g) / h
            }
            _ => {
                let mut start = u;
                let mut cost = 0.0;
                if dist(u, o) < r_path {
                    // Inside the planning circle: first straight out, radially.
                    let out = unit((u.0 - o.0, u.1 - o.1)).unwrap_or((-n.0, -n.1));
                    start = (o.0 + out.0 * r_path * 1.02, o.1 + out.1 * r_path * 1.02);
                    plan.push(Waypoint {
                        x: start.0,
                        y: start.1,
                        z,
                    });
                    cost += dist(u, start) / h;
                }
                if !segment_hits_circle(start, g, o, boundary) {
                    plan.route = Route::Direct;
                    plan.push(Waypoint { x: g.0, y: g.1, z });
                    cost + dist(start, g) / h
                } else if let Some(arc) = around_circle(start, g, o, r_path, arc_step) {
                    for &(x, y) in arc.points() {
                        plan.push(Waypoint { x, y, z });
                    }
                    cost + arc.length / h
                } else {
                    // The goal is inside the circle (clamped by the bounds): go as near as the
                    // boundary allows, on the far side.
                    let near = (o.0 + n.0 * r_path, o.1 + n.1 * r_path);
                    plan.push(Waypoint {
                        x: near.0,
                        y: near.1,
                        z,
                    });
                    cost + f32::INFINITY
                }
            }
        };
        (plan, cost)
    };

    let around = around_ok.then(|| plan_for(Route::Around));
    if let Some((p, _)) = &around {
        if p.route == Route::Direct {
            return (p.clone(), None);
        }
    }
    let over = over_ok.then(|| plan_for(Route::Over));
    let chosen = match (over, around) {
        (Some(o), Some(a)) => {
            if o.1 <= a.1 {
                o.0
            } else {
                a.0
            }
        }
        (Some(o), None) => o.0,
        (None, Some(a)) => a.0,
        // Both excluded cannot happen (around_ok is true whenever over is not possible).
        (None, None) => plan_for(Route::Around).0,
    };
    (chosen, None)
}

/// Rule 2 (intense interference): back along the recorded history to the landmark L, where
/// the target was last seen with confidence, at the altitude it was seen from; face where it
/// stood and search there (paper, Methods, Rule 2). With an obstacle map, corners of the
/// recorded path are cut where the straight line is clear.
pub fn plan_rule_two(
    ctx: &PlanContext,
    landmark: Option<&Landmark>,
    crumbs: &Breadcrumbs,
) -> (Plan, Option<Notice>) {
    let cfg = ctx.cfg;
    let s = &cfg.safety;
    let Some(l) = landmark else {
        let mut plan = Plan::new(RuleId::Two, Route::InPlace);
        plan.target_estimate = ctx.target_last;
        plan.face_point = ctx.target_last;
        return (plan, Some(Notice::RuleTwoNoLandmark));
    };
    let mut plan = Plan::new(RuleId::Two, Route::Retrace);
    plan.target_estimate = Some((l.x, l.y));
    plan.face_point = Some((l.x, l.y));
    let floor = safety::floor(ctx.world, s) + 0.1;
    let ceiling = ctx.world.map_or(f32::INFINITY, |w| w.ceiling(s));
    let final_z = l.uav.z.clamp(floor, ceiling.max(floor));
    let goal = [l.uav.x, l.uav.y, final_z];

    // The way back: crumbs since the landmark, newest first, then the landmark pose.
    let mut pts = [[0.0f32; 3]; crate::track::BREADCRUMBS + 1];
    let mut m = 0;
    for c in crumbs.back_to(l.frame_id) {
        pts[m] = [c.x, c.y, c.z];
        m += 1;
    }
    pts[m] = goal;
    m += 1;

    let mut kept = [[0.0f32; 3]; crate::track::BREADCRUMBS + 1];
    let mut k = 0;
    match ctx.world.filter(|_| cfg.rule_two.shortcut) {
        Some(w) => {
            // String pulling: from each anchor, the farthest crumb still in straight view.
            let mut anchor = [ctx.pose.x, ctx.pose.y, ctx.pose.z];
            let mut i = 0;
            while i < m {
                let mut j = i;
                while j + 1 < m && safety::segment_clear(anchor, pts[j + 1], w, s) {
                    j += 1;
                }
                kept[k] = pts[j];
                k += 1;
                anchor = pts[j];
                i = j + 1;
            }
        }
        None => {
            kept[..m].copy_from_slice(&pts[..m]);
            k = m;
        }
    }
    // Fit the plan: keep every stride-th point and always the goal.
    let stride = k.div_ceil(MAX_WAYPOINTS - 1).max(1);
    for (idx, p) in kept[..k].iter().enumerate() {
        if idx + 1 == k || idx % stride == stride - 1 {
            plan.push(Waypoint {
                x: p[0],
                y: p[1],
                z: p[2],
            });
        }
    }
    (plan, None)
}
