//! Rule 1 (prolonged occlusion; paper, Methods, "Predefined expert rules in the RRM"): over or
//! around the occluder to a viewpoint on its far side, or, with route "watch", up to where the
//! predicted target stays in view (docs/cognition.md, "Rule 1").

use super::*;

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
    let ceiling = ctx.ceiling();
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
    let Some(from) = ctx.target_last else {
        return safe_height_plan(ctx, None, Notice::RuleOneNoTargetEstimate);
    };
    let ceiling = ctx.ceiling();
    let altitude = cfg.rule_one.watch_altitude_m.min(ceiling).max(ctx.pose.z);
    let watch = Watch::new(ctx, from, altitude, cover_path(ctx, from));
    (Plan::watching(RuleId::One, watch), None)
}

/// The cover the hidden target walks under, with `rule_one.watch_follow_cover`.
fn cover_path(ctx: &PlanContext, from: P2) -> Option<CoverPath> {
    CoverPath::for_watch(&ctx.cfg.rule_one, ctx.world, from, ctx.target_velocity)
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

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::geometry::intrinsics_for;

    /// Where the watch puts a target walking 1.2 m/s along +x, hidden for `hidden_s`.
    fn watched(cfg: &CognitionConfig, hidden_s: f32) -> P2 {
        watched_in(cfg, None, hidden_s)
    }

    /// The same in a world with obstacles.
    fn watched_in(cfg: &CognitionConfig, world: Option<&WorldView>, hidden_s: f32) -> P2 {
        let ctx = PlanContext {
            cfg,
            pose: UavPose {
                x: 0.0,
                y: 0.0,
                z: 12.0,
                yaw: 0.0,
            },
            camera: intrinsics_for(480, 480, 50.0, 50.0),
            world,
            target_last: Some((10.0, 0.0)),
            target_velocity: Some((1.2, 0.0)),
            seconds_since_seen: hidden_s,
        };
        let (plan, _) = plan_rule_one(&ctx);
        plan.watch().expect("a watch").predicted()
    }

    /// A watch of a target hidden at (10, 0) for 2 s, its belief walked and thinned, then a
    /// sighting 25 m away (a look-alike taken for it) and the target lost again 1 s later:
    /// the share of the new belief left where the old one had the target.
    fn belief_left_after_a_false_sighting(keep_share: f32) -> f32 {
        let mut cfg = CognitionConfig::default();
        cfg.rule_one.route = RouteChoice::Watch;
        cfg.rule_one.watch_belief_particles = 256;
        cfg.rule_one.watch_belief_keep_share = keep_share;
        let pose = UavPose {
            x: 0.0,
            y: 0.0,
            z: 30.0,
            yaw: 0.0,
        };
        let camera = intrinsics_for(480, 480, 50.0, 50.0);
        let ctx = PlanContext {
            cfg: &cfg,
            pose,
            camera,
            world: None,
            target_last: Some((10.0, 0.0)),
            target_velocity: Some((1.2, 0.0)),
            seconds_since_seen: 0.0,
        };
        let (mut plan, _) = plan_rule_one(&ctx);
        // Nothing in view says anything: the camera looks at a full map throughout.
        let full = [0.9f32; shared_types::GRID_CELLS];
        let w = plan.watch_mut().expect("a watch");
        for _ in 0..60 {
            w.hidden_s += w.frame_s;
            w.observe(&pose, &camera, &full, None, None);
        }
        let near_before = w
            .belief
            .as_ref()
            .expect("a belief")
            .support((12.4, 0.0), 4.0);
        assert!(
            near_before > 0.5,
            "the belief began near the target: {near_before}"
        );
        w.sighted((-5.0, 20.0));
        for _ in 0..30 {
            w.hidden_s += w.frame_s;
            w.observe(&pose, &camera, &full, None, None);
        }
        w.belief
            .as_ref()
            .expect("a belief again")
            .support((13.6, 0.0), 5.0)
    }

    #[test]
    fn a_sighting_sets_the_watchs_belief_aside_and_a_new_one_draws_on_it_when_the_target_is_lost_again(
    ) {
        let afresh = belief_left_after_a_false_sighting(0.0);
        let kept = belief_left_after_a_false_sighting(0.5);
        assert!(
            afresh < 0.02,
            "without the option the old place is forgotten: {afresh}"
        );
        assert!(
            (0.3..=0.6).contains(&kept),
            "with half kept, the old place holds {kept}"
        );
    }

    #[test]
    fn the_watch_follows_a_known_cover_round_its_corner_and_holds_at_its_far_end() {
        // A roofed passage east from x = 14, round a corner, north at x = 35.
        let world = super::super::cover::test_view(&[
            (14.0, 0.0, 5.0),
            (22.0, 0.0, 5.0),
            (30.0, 0.0, 5.0),
            (35.0, 5.0, 5.0),
            (35.0, 13.0, 5.0),
            (35.0, 21.0, 5.0),
        ]);
        let mut cfg = CognitionConfig::default();
        cfg.rule_one.route = RouteChoice::Watch;
        cfg.rule_one.watch_horizon_s = 8.0;
        cfg.rule_one.watch_lead_max_m = Some(10.0);
        let at = |cfg: &CognitionConfig, hidden_s: f32| watched_in(cfg, Some(&world), hidden_s);
        // Without the cover: straight on for the 8 s horizon, then held.
        let p = at(&cfg, 20.0);
        assert!((p.0 - 19.6).abs() < 1e-3 && p.1.abs() < 1e-3, "{p:?}");
        cfg.rule_one.watch_follow_cover = true;
        // 24 m along the cover: 4 m past the box at x = 30 on the link to the corner box.
        let p = at(&cfg, 20.0);
        let k = 4.0 / 2f32.sqrt();
        assert!(
            (p.0 - (30.0 + k)).abs() < 1e-3 && (p.1 - k).abs() < 1e-3,
            "{p:?}"
        );
        // Held at the far end (the last box's edge) however long it stays hidden.
        let p = at(&cfg, 100.0);
        assert!(
            (p.0 - 35.0).abs() < 1e-3 && (p.1 - 26.0).abs() < 1e-3,
            "{p:?}"
        );
    }

    #[test]
    fn the_watch_leads_the_hidden_target_up_to_its_own_cap_and_the_gate_keeps_the_shared_one() {
        let mut cfg = CognitionConfig::default();
        cfg.rule_one.route = RouteChoice::Watch;
        cfg.rule_one.watch_horizon_s = 20.0;
        // Without its own cap the watch stops where the gate's centre does: 6 m on.
        let p = watched(&cfg, 15.0);
        assert!((p.0 - 16.0).abs() < 1e-4, "{p:?}");
        cfg.rule_one.watch_lead_max_m = Some(10.0);
        let p = watched(&cfg, 5.0);
        assert!((p.0 - 16.0).abs() < 1e-4, "5 s at 1.2 m/s: {p:?}");
        let p = watched(&cfg, 15.0);
        assert!((p.0 - 20.0).abs() < 1e-4, "held at 10 m on: {p:?}");
        assert_eq!(
            cfg.rule_one.target_lead_max_m, 6.0,
            "the gate's cap is untouched"
        );
    }
}
