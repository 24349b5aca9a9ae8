//! The safety check every rule action passes: the next pose (`FlightAction::apply`) must stay
//! inside the flight bounds (with a margin) and outside every obstacle cylinder (radius +
//! margin, up to height + margin). An unsafe action is replaced by the safe action that best
//! keeps its direction, or by a hold when none makes progress.

use crate::config::SafetyConfig;
use shared_types::geometry::ActionSteps;
use shared_types::{Bounds, FlightAction, Obstacle, UavPose, WorldMap, MAX_OBSTACLES};

/// Why a world map was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum WorldError {
    #[error("world map bounds are not finite")]
    NonFiniteBounds,
    #[error("world map bounds are empty or inverted (x {x_min}..{x_max}, y {y_min}..{y_max}, z {z_min}..{z_max})")]
    EmptyBounds {
        x_min: f32,
        x_max: f32,
        y_min: f32,
        y_max: f32,
        z_min: f32,
        z_max: f32,
    },
    #[error("world map step sizes are not positive and finite (horizontal {horizontal_m} m, vertical {vertical_m} m, yaw {yaw_deg} deg)")]
    BadSteps {
        horizontal_m: f32,
        vertical_m: f32,
        yaw_deg: f32,
    },
}

/// What was taken from a world map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WorldSummary {
    pub obstacles: usize,
    /// Obstacles with non-finite values or a non-positive radius or height, skipped.
    pub rejected: usize,
    /// `n_obstacles` claimed more than `MAX_OBSTACLES`.
    pub truncated: bool,
}

/// A validated copy of the world map: bounds and the usable obstacles.
#[derive(Debug, Clone)]
pub struct WorldView {
    pub bounds: Bounds,
    /// The step sizes the simulator applies in this world.
    pub steps: ActionSteps,
    obstacles: [Obstacle; MAX_OBSTACLES],
    n: usize,
}

impl WorldView {
    /// Validates a map: bounds must be finite and non-empty; bad obstacles are skipped.
    pub fn from_map(map: &WorldMap) -> Result<(WorldView, WorldSummary), WorldError> {
        let b = map.bounds;
        let all = [b.x_min, b.x_max, b.y_min, b.y_max, b.z_min, b.z_max];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(WorldError::NonFiniteBounds);
        }
        if b.x_max <= b.x_min || b.y_max <= b.y_min || b.z_max <= b.z_min {
            return Err(WorldError::EmptyBounds {
                x_min: b.x_min,
                x_max: b.x_max,
                y_min: b.y_min,
                y_max: b.y_max,
                z_min: b.z_min,
                z_max: b.z_max,
            });
        }
        let st = map.steps;
        if [st.horizontal_m, st.vertical_m, st.yaw_deg]
            .iter()
            .any(|v| !v.is_finite() || *v <= 0.0)
        {
            return Err(WorldError::BadSteps {
                horizontal_m: st.horizontal_m,
                vertical_m: st.vertical_m,
                yaw_deg: st.yaw_deg,
            });
        }
        let claimed = map.n_obstacles as usize;
        let mut summary = WorldSummary {
            truncated: claimed > MAX_OBSTACLES,
            ..WorldSummary::default()
        };
        let mut view = WorldView {
            bounds: b,
            steps: st,
            obstacles: [Obstacle::default(); MAX_OBSTACLES],
            n: 0,
        };
        for o in &map.obstacles[..claimed.min(MAX_OBSTACLES)] {
            let ok = [o.cx, o.cy, o.radius, o.height]
                .iter()
                .all(|v| v.is_finite())
                && o.radius > 0.0
                && o.height > 0.0;
            if ok {
                view.obstacles[view.n] = *o;
                view.n += 1;
            } else {
                summary.rejected += 1;
            }
        }
        summary.obstacles = view.n;
        Ok((view, summary))
    }

    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles[..self.n]
    }

    /// Highest altitude a rule may reach.
    pub fn ceiling(&self, cfg: &SafetyConfig) -> f32 {
        self.bounds.z_max - cfg.bounds_margin_m
    }

    /// The point clamped into the bounds shrunk by the margin and `extra`.
    pub fn clamp_xy(&self, cfg: &SafetyConfig, p: (f32, f32), extra: f32) -> (f32, f32) {
        let m = cfg.bounds_margin_m + extra;
        let b = &self.bounds;
        let cx = |v: f32, lo: f32, hi: f32| {
            if lo <= hi {
                v.clamp(lo, hi)
            } else {
                (lo + hi) / 2.0
            }
        };
        (
            cx(p.0, b.x_min + m, b.x_max - m),
            cx(p.1, b.y_min + m, b.y_max - m),
        )
    }
}

/// Lowest altitude a rule may fly.
pub fn floor(world: Option<&WorldView>, cfg: &SafetyConfig) -> f32 {
    match world {
        Some(w) => (w.bounds.z_min + cfg.bounds_margin_m).max(cfg.min_altitude_m),
        None => cfg.min_altitude_m,
    }
}

/// How deep `pose` is inside a forbidden region, metres: 0 when it is safe. Without a world
/// map only the minimum altitude is known.
pub fn violation(pose: &UavPose, world: Option<&WorldView>, cfg: &SafetyConfig) -> f32 {
    let mut v = (floor(world, cfg) - pose.z).max(0.0);
    if let Some(w) = world {
        let b = &w.bounds;
        let m = cfg.bounds_margin_m;
        v = v
            .max(b.x_min + m - pose.x)
            .max(pose.x - (b.x_max - m))
            .max(b.y_min + m - pose.y)
            .max(pose.y - (b.y_max - m))
            .max(pose.z - (b.z_max - m));
        for o in w.obstacles() {
            let top = o.height + cfg.obstacle_margin_m;
            if pose.z >= top {
                continue;
            }
            let inside = o.radius + cfg.obstacle_margin_m - (pose.x - o.cx).hypot(pose.y - o.cy);
            if inside > 0.0 {
                // The cheaper way out: sideways or up.
                v = v.max(inside.min(top - pose.z));
            }
        }
    }
    v.max(0.0)
}

/// Whether a straight flight from `a` to `b` (at the lower of their altitudes) keeps clear of
/// every obstacle cylinder and stays inside the bounds.
pub fn segment_clear(a: [f32; 3], b: [f32; 3], world: &WorldView, cfg: &SafetyConfig) -> bool {
    let z = a[2].min(b[2]);
    let inside = |p: [f32; 3]| {
        violation(
            &UavPose {
                x: p[0],
                y: p[1],
                z: p[2].max(floor(Some(world), cfg)),
                yaw: 0.0,
            },
            Some(world),
            cfg,
        ) == 0.0
    };
    if !inside(a) || !inside(b) {
        return false;
    }
    world.obstacles().iter().all(|o| {
        z >= o.height + cfg.obstacle_margin_m
            || crate::path::point_segment_distance((o.cx, o.cy), (a[0], a[1]), (b[0], b[1]))
                >= o.radius + cfg.obstacle_margin_m
    })
}

/// What the safety check did to a rule's action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SafetyOutcome {
    /// The action was safe (or no rule acted).
    #[default]
    Clear,
    /// The action was unsafe and another one was taken.
    Replaced {
        wanted: FlightAction,
        chosen: FlightAction,
    },
    /// No safe action makes progress: hold.
    Held { wanted: FlightAction },
}

/// A next pose is acceptable when it is safe, or when the UAV is already in a forbidden
/// region and the step gets it out (strictly less deep).
fn acceptable(now: f32, next: f32) -> bool {
    next <= 0.0 || next < now - 1e-4
}

/// The action to fly instead of `wanted` (the same when it is safe), or `None` to hold.
pub fn filter(
    pose: &UavPose,
    wanted: FlightAction,
    world: Option<&WorldView>,
    cfg: &SafetyConfig,
    steps: &ActionSteps,
) -> (Option<FlightAction>, SafetyOutcome) {
    let (_, _, _, turn) = wanted.body_motion();
    if turn != 0.0 {
        // A rotation does not move the UAV: it can never make its position worse.
        return (Some(wanted), SafetyOutcome::Clear);
    }
    let now = violation(pose, world, cfg);
    let next = wanted.apply(pose, steps);
    if acceptable(now, violation(&next, world, cfg)) {
        return (Some(wanted), SafetyOutcome::Clear);
    }
    let d = [next.x - pose.x, next.y - pose.y, next.z - pose.z];
    let norm = |v: [f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let dn = norm(d).max(1e-6);
    let mut best: Option<(FlightAction, f32)> = None;
    for a in FlightAction::ALL {
        if a == wanted || a.body_motion().3 != 0.0 {
            continue;
        }
        let p = a.apply(pose, steps);
        if !acceptable(now, violation(&p, world, cfg)) {
            continue;
        }
        let e = [p.x - pose.x, p.y - pose.y, p.z - pose.z];
        let score = (e[0] * d[0] + e[1] * d[1] + e[2] * d[2]) / (norm(e).max(1e-6) * dn);
        if score > 1e-3 && best.is_none_or(|(_, s)| score > s) {
            best = Some((a, score));
        }
    }
    match best {
        Some((chosen, _)) => (Some(chosen), SafetyOutcome::Replaced { wanted, chosen }),
        None => (None, SafetyOutcome::Held { wanted }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::Message;

    fn world(obstacles: &[Obstacle]) -> WorldView {
        let mut m = WorldMap::zeroed();
        m.bounds = Bounds {
            x_min: -50.0,
            x_max: 50.0,
            y_min: -50.0,
            y_max: 50.0,
            z_min: 0.0,
            z_max: 40.0,
        };
        m.steps = ActionSteps::default();
        m.n_obstacles = obstacles.len() as u32;
        m.obstacles[..obstacles.len()].copy_from_slice(obstacles);
        WorldView::from_map(&m).expect("valid").0
    }

    #[test]
    fn a_pose_inside_an_obstacle_cylinder_is_unsafe_and_one_above_it_is_safe() {
        let cfg = SafetyConfig::default();
        let w = world(&[Obstacle {
            id: 1,
            kind: 1,
            cx: 0.0,
            cy: 0.0,
            radius: 5.0,
            height: 10.0,
        }]);
        let beside = UavPose {
            x: 5.5,
            y: 0.0,
            z: 5.0,
            yaw: 0.0,
        };
        assert!((violation(&beside, Some(&w), &cfg) - 0.5).abs() < 1e-5);
        let above = UavPose { z: 11.5, ..beside };
        assert_eq!(violation(&above, Some(&w), &cfg), 0.0);
        let clear = UavPose { x: 6.5, ..beside };
        assert_eq!(violation(&clear, Some(&w), &cfg), 0.0);
    }

    #[test]
    fn bad_world_maps_are_refused_and_bad_obstacles_skipped() {
        let mut m = WorldMap::zeroed();
        assert!(matches!(
            WorldView::from_map(&m),
            Err(WorldError::EmptyBounds { .. })
        ));
        m.bounds = Bounds {
            x_min: 0.0,
            x_max: 10.0,
            y_min: 0.0,
            y_max: f32::NAN,
            z_min: 0.0,
            z_max: 5.0,
        };
        assert_eq!(
            WorldView::from_map(&m).err(),
            Some(WorldError::NonFiniteBounds)
        );
        m.bounds.y_max = 10.0;
        // Step sizes that move nothing are refused: the rules could not plan with them.
        assert!(matches!(
            WorldView::from_map(&m),
            Err(WorldError::BadSteps { .. })
        ));
        m.steps = ActionSteps::default();
        m.n_obstacles = 3;
        m.obstacles[0] = Obstacle {
            radius: 1.0,
            height: 2.0,
            ..Obstacle::default()
        };
        m.obstacles[1] = Obstacle {
            radius: f32::INFINITY,
            height: 2.0,
            ..Obstacle::default()
        };
        m.obstacles[2] = Obstacle {
            radius: -1.0,
            height: 2.0,
            ..Obstacle::default()
        };
        let (v, s) = WorldView::from_map(&m).expect("valid");
        assert_eq!(
            (v.obstacles().len(), s.rejected, s.truncated),
            (1, 2, false)
        );
    }
}
