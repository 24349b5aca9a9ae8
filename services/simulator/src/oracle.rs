//! REFERENCE CONTROLLERS THAT STEER BY TRUTH. They keep the target near the image centre using
//! the simulator's ground truth, which no pipeline stage may do in evaluation. `oracle_action`
//! renders example episodes (`cel sim render`), drives the perception and memory evaluations
//! and tests the episode logic; `reference_action` is published on `truth` for training's
//! guided exploration (docs/policy.md). Neither steers a pipeline.

use crate::sim::Simulation;
use shared_types::geometry::world_to_pixel;
use shared_types::{FlightAction, FRAME_RATE_HZ};

/// The action, among all 12, after which the target will appear closest to the image centre
/// (a one-step look-ahead on truth: the UAV's next pose, the target's next position), never
/// one that leaves the bounds or hits an obstacle; altitude changes pay a small cost so the
/// height stays where it is unless climbing helps. Unlike [`oracle_action`] it always names an
/// action (the action space has no "hold"), so training can be shown what to do in every
/// normal state. `None` only when every action is blocked.
pub fn reference_action(sim: &Simulation) -> Option<FlightAction> {
    let t = sim.truth();
    let (w, h) = (
        sim.scenario.uav.image_width as f32,
        sim.scenario.uav.image_height as f32,
    );
    let vel = sim.target_velocity();
    let dt = 1.0 / FRAME_RATE_HZ as f32;
    let target = [t.target[0] + vel[0] * dt, t.target[1] + vel[1] * dt, 1.1];
    let b = &sim.world.bounds;
    let mut best: Option<(f32, FlightAction)> = None;
    for a in FlightAction::ALL {
        let mut next = a.apply(&sim.uav, &sim.scenario.steps);
        next.z = next.z.clamp(b.z_min, b.z_max);
        if next.x < b.x_min
            || next.x > b.x_max
            || next.y < b.y_min
            || next.y > b.y_max
            || sim
                .world
                .collides([next.x, next.y, next.z], sim.scenario.uav.radius_m)
        {
            continue;
        }
        let cost = match world_to_pixel(&next, &sim.camera, target) {
            Some((u, v)) => {
                let du = (u - w / 2.0) / w;
                let dv = (v - h / 2.0) / h;
                du * du + dv * dv
            }
            // Behind the camera: worse than anything in view, better turned towards it.
            None => {
                let bearing = (target[1] - next.y).atan2(target[0] - next.x);
                let off = (bearing - next.yaw + std::f32::consts::PI)
                    .rem_euclid(std::f32::consts::TAU)
                    - std::f32::consts::PI;
                10.0 + off.abs()
            }
        } + 0.002 * (next.z - sim.uav_start.z).powi(2);
        if best.is_none_or(|(c, _)| cost < c) {
            best = Some((cost, a));
        }
    }
    best.map(|(_, a)| a)
}

/// The action that best re-centres the target (truth-steered).
pub fn oracle_action(sim: &Simulation) -> Option<FlightAction> {
    let t = sim.truth();
    let (w, h) = (
        sim.scenario.uav.image_width as f32,
        sim.scenario.uav.image_height as f32,
    );
    let target = [t.target[0], t.target[1], 1.1];
    let Some((u, v)) = world_to_pixel(&sim.uav, &sim.camera, target) else {
        // Behind the camera: turn towards it.
        let bearing = (target[1] - sim.uav.y).atan2(target[0] - sim.uav.x);
        let diff = (bearing - sim.uav.yaw + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
            - std::f32::consts::PI;
        return Some(if diff > 0.0 {
            FlightAction::RotateLeft
        } else {
            FlightAction::RotateRight
        });
    };
    let du = (u - w / 2.0) / w;
    let dv = (v - h / 2.0) / h;
    if du.abs() > 0.12 {
        return Some(if du > 0.0 {
            FlightAction::RotateRight
        } else {
            FlightAction::RotateLeft
        });
    }
    if dv < -0.04 {
        // Target above the centre: it is ahead of the look-at point.
        return Some(if du > 0.03 {
            FlightAction::UpRight
        } else if du < -0.03 {
            FlightAction::UpLeft
        } else {
            FlightAction::Forward
        });
    }
    if dv > 0.08 {
        return Some(FlightAction::Back);
    }
    if du.abs() > 0.04 {
        return Some(if du > 0.0 {
            FlightAction::Right
        } else {
            FlightAction::Left
        });
    }
    None
}
