//! Rule 2 (intense interference; paper, Methods, "Predefined expert rules in the RRM"): back to
//! the landmark along the recorded path, or, with route "watch", stay with the target's
//! estimate (docs/cognition.md, "Rule 2").

use super::*;
use crate::config::RuleTwoRoute;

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
    if cfg.rule_two.route == RuleTwoRoute::Watch {
        if let Some(plan) = plan_watch(ctx) {
            return (plan, None);
        }
    }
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
    let ceiling = ctx.ceiling();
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

/// Rule 2, route "watch": where the look-alikes are, the target is the peak the target gate
/// holds (docs/cognition.md, "The target gate"), so instead of flying back to the landmark
/// while the target walks on, keep the gate's peak (each frame the AEM hands its position to
/// the watch; with none, the last confident sighting moved along its heading) at the image
/// centre until it dominates again. `None` without a target estimate.
fn plan_watch(ctx: &PlanContext) -> Option<Plan> {
    let cfg = ctx.cfg;
    let from = ctx.target_last?;
    let ceiling = ctx.ceiling();
    let climb = (ctx.pose.z + cfg.rule_two.watch_climb_m)
        .min(ceiling)
        .max(ctx.pose.z);
    Some(Plan::watching(
        RuleId::Two,
        Watch::new(ctx, from, climb, None),
    ))
}
