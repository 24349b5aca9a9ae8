//! A REFERENCE CONTROLLER THAT STEERS BY TRUTH. It keeps the target near the image centre using
//! the simulator's ground truth, which no pipeline stage may do. It exists to render example
//! episodes (`cel sim render`), to test the episode logic, and as an upper-bound baseline in
//! docs; it is never part of a pipeline.

use crate::sim::Simulation;
use shared_types::geometry::world_to_pixel;
use shared_types::FlightAction;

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
