//! REFERENCE CONTROLLERS THAT STEER BY TRUTH. They keep the target near the image centre using
//! the simulator's ground truth, which no pipeline stage may do in evaluation. `oracle_action`
//! renders example episodes (`cel sim render`), drives the perception and memory evaluations
//! and tests the episode logic; `reference_action` is published on `truth` for training's
//! guided exploration (docs/policy.md). Neither steers a pipeline.

use crate::sim::Simulation;
use shared_types::geometry::{centring_cost, world_to_pixel};
use shared_types::{FlightAction, FRAME_RATE_HZ};

/// The action, among all 12, after which the target will appear closest to the image centre
/// (a one-step look-ahead on truth: the UAV's next pose, the target's next position), never
/// one that leaves the bounds or hits an obstacle; altitude changes pay a small cost so the
/// height stays where it is unless climbing helps. Unlike [`oracle_action`] it always names an
/// action (the action space has no "hold"), so training can be shown what to do in every
/// normal state. `None` only when every action is blocked.
pub fn reference_action(sim: &Simulation) -> Option<FlightAction> {
    let t = sim.truth();
    centring_action(
        sim,
        [t.target[0], t.target[1]],
        sim.target_velocity(),
        sim.uav_start.z,
    )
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
    shared_types::geometry::recentre_action(du, dv)
}

/// THE PREDICTIVE BOUND (issue 13, "scenarios that a seeing agent can win"): a controller that
/// has truth only while the target is truly visible (visible fraction at least the scenario's
/// `visible_threshold`) and, once it goes under cover, only its own prediction: the last
/// visible position moved along the last visible velocity, for at most `horizon_s` seconds,
/// then held. It steers with [`reference_action`]'s one-step look-ahead onto that point. What
/// it cannot win, no agent that sees only the camera can win either (up to the prediction's
/// form): a scenario it fails is miscalibrated, not the agent.
#[derive(Debug, Clone, Default)]
pub struct PredictiveBound {
    last_seen: Option<([f32; 2], [f32; 2])>,
    hidden_frames: u32,
    /// How long the prediction runs on along the last velocity before it holds, seconds.
    pub horizon_s: f32,
    /// While the target is hidden, climb towards this altitude (a wider view keeps more of
    /// the ground where it may come out in the image); `None`: keep the start altitude.
    pub climb_to_m: Option<f32>,
}

impl PredictiveBound {
    pub fn new(horizon_s: f32, climb_to_m: Option<f32>) -> Self {
        PredictiveBound {
            horizon_s,
            climb_to_m,
            ..Self::default()
        }
    }

    /// The point the bound believes the target is at this frame.
    pub fn belief(&mut self, sim: &Simulation) -> [f32; 2] {
        let t = sim.truth();
        if t.visible_fraction >= sim.scenario.episode.visible_threshold || self.last_seen.is_none()
        {
            self.last_seen = Some(([t.target[0], t.target[1]], sim.target_velocity()));
            self.hidden_frames = 0;
            return [t.target[0], t.target[1]];
        }
        self.hidden_frames += 1;
        let (p, v) = self.last_seen.unwrap_or_default();
        let dt = (self.hidden_frames as f32 / FRAME_RATE_HZ as f32).min(self.horizon_s);
        [p[0] + v[0] * dt, p[1] + v[1] * dt]
    }

    pub fn action(&mut self, sim: &Simulation) -> Option<FlightAction> {
        let p = self.belief(sim);
        let altitude = match self.climb_to_m {
            Some(z) if self.hidden_frames > 0 => z,
            _ => sim.uav_start.z,
        };
        centring_action(sim, p, [0.0, 0.0], altitude)
    }
}

/// The action after which the ground point `p` (moving at `vel`) appears closest to the image
/// centre: [`reference_action`]'s look-ahead on any point. Altitude away from `altitude_m`
/// costs a little, so the height stays there unless moving helps.
pub fn centring_action(
    sim: &Simulation,
    p: [f32; 2],
    vel: [f32; 2],
    altitude_m: f32,
) -> Option<FlightAction> {
    let dt = 1.0 / FRAME_RATE_HZ as f32;
    let target = [p[0] + vel[0] * dt, p[1] + vel[1] * dt, 1.1];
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
        let cost = centring_cost(&next, &sim.camera, target, altitude_m);
        if best.is_none_or(|(c, _)| cost < c) {
            best = Some((cost, a));
        }
    }
    best.map(|(_, a)| a)
}
