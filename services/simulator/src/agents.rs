//! The people and vehicles of an episode: the target walking its route (pausing at waypoints,
//! under an umbrella where the route says so), the distractors walking towards goals (the
//! near-route ones towards goals near the target), and the vehicles driving straight and
//! turning back at the world's edge; where each starts and how each moves in one step.
//!
//! Every draw comes from the episode's one `Rng`, in a fixed order (the distractors, then the
//! vehicles at the start; new distractor goals in the steps): the world of a seed stays the same.

use crate::looks::{hue_shift_for, hue_shifted_look, shirt_alt};
use crate::rng::Rng;
use crate::scenario::{Scenario, ShirtPattern};
use crate::world::{Route, World};
use shared_types::Bounds;

/// A walker: the target or a distractor.
#[derive(Debug, Clone)]
pub struct Walker {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub shirt: [u8; 3],
    pub alt: [u8; 3],
    pub pattern: ShirtPattern,
    pub umbrella: bool,
    /// Distractors: the paper's similarity level they were drawn at (0..1).
    pub level: f32,
    /// Distractors: the point they walk towards.
    pub(crate) goal: [f32; 2],
}

#[derive(Debug, Clone)]
pub(crate) struct Vehicle {
    pub(crate) x: f32,
    pub(crate) y: f32,
    pub(crate) heading: f32,
    pub(crate) colour: [u8; 3],
}

/// How far the target has walked along its route, and the pause it is in.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RouteWalk {
    /// Distance walked along the route, m.
    s: f32,
    /// Steps left in a pause.
    pause_left: u32,
    next_waypoint: usize,
}

impl RouteWalk {
    /// At the route's start, walking.
    pub(crate) fn start() -> RouteWalk {
        RouteWalk {
            s: 0.0,
            pause_left: 0,
            next_waypoint: 1,
        }
    }

    pub(crate) fn done(&self, route: &Route) -> bool {
        self.s >= route.length()
    }

    pub(crate) fn paused(&self) -> bool {
        self.pause_left > 0
    }

    /// One step of `dt` seconds at `speed` m/s: a step of a pause, or a walk that may reach
    /// the next waypoint and start its pause.
    fn advance(&mut self, route: &Route, speed: f32, dt: f32) {
        let wps = route.waypoint_distances();
        if self.pause_left > 0 {
            self.pause_left -= 1;
        } else if !self.done(route) {
            self.s = (self.s + speed * dt).min(route.length());
            if self.next_waypoint < wps.len() && self.s >= wps[self.next_waypoint] {
                self.pause_left = route.pauses.get(self.next_waypoint).copied().unwrap_or(0);
                self.next_waypoint += 1;
            }
        }
    }
}

/// The target at the start of its route, in the scenario's look.
pub(crate) fn place_target(scenario: &Scenario, route: &Route) -> Walker {
    let (p0, h0) = route.at(0.0);
    Walker {
        x: p0[0],
        y: p0[1],
        heading: h0,
        shirt: scenario.target.shirt,
        alt: shirt_alt(scenario.target.shirt),
        pattern: scenario.target.pattern,
        umbrella: false,
        level: 1.0,
        goal: p0,
    }
}

/// The distractors: the target's look with its hue turned, by their similarity level; the
/// first `near_route` of them near a random point of the route, the others anywhere.
pub(crate) fn place_distractors(
    scenario: &Scenario,
    world: &World,
    target: &Walker,
    rng: &mut Rng,
) -> Vec<Walker> {
    let (lo, hi) = scenario.distractors.level.band();
    let mut distractors = Vec::new();
    let route_len = world.route.length();
    for k in 0..scenario.distractors.count {
        let level = rng.range(lo, hi);
        // Three draws are left from an earlier look (a colour blended towards the
        // target's), so every later draw of the world, and so every position, stays
        // what it was; the first one's parity turns the hue one way or the other.
        let turn = rng.int(30, 230);
        let _ = (rng.int(30, 230), rng.int(30, 230));
        let shift = hue_shift_for(level, if turn.is_multiple_of(2) { 1.0 } else { -1.0 });
        let (shirt, alt, pattern) = hue_shifted_look(target, shift);
        let near = k < scenario.distractors.near_route;
        let (x, y) = if near {
            let (p, _) = world.route.at(rng.range(0.0, route_len));
            (p[0] + rng.range(-4.0, 4.0), p[1] + rng.range(-4.0, 4.0))
        } else {
            (
                rng.range(3.0, world.bounds.x_max - 3.0),
                rng.range(3.0, world.bounds.y_max - 3.0),
            )
        };
        distractors.push(Walker {
            x,
            y,
            heading: rng.range(-3.1, 3.1),
            shirt,
            alt,
            pattern,
            umbrella: false,
            level,
            goal: [x, y],
        });
    }
    distractors
}

/// The vehicles: anywhere, driving along x or y, in a random colour.
pub(crate) fn place_vehicles(scenario: &Scenario, world: &World, rng: &mut Rng) -> Vec<Vehicle> {
    (0..scenario.vehicles.count)
        .map(|_| Vehicle {
            x: rng.range(0.0, world.bounds.x_max),
            y: rng.range(0.0, world.bounds.y_max),
            heading: if rng.chance(0.5) {
                0.0
            } else {
                std::f32::consts::FRAC_PI_2
            },
            colour: [
                rng.int(40, 220) as u8,
                rng.int(40, 220) as u8,
                rng.int(40, 220) as u8,
            ],
        })
        .collect()
}

/// The target walks its route for one step of `dt` seconds, pausing at waypoints; it carries
/// its umbrella on the route's umbrella stretches.
pub(crate) fn walk_target(
    target: &mut Walker,
    walk: &mut RouteWalk,
    route: &Route,
    speed: f32,
    dt: f32,
) {
    walk.advance(route, speed, dt);
    let (p, heading) = route.at(walk.s);
    target.x = p[0];
    target.y = p[1];
    target.heading = heading;
    target.umbrella = route
        .umbrella
        .iter()
        .any(|&(a, b)| walk.s >= a && walk.s <= b);
}

/// The distractors walk one step of `dt` seconds towards their goals; one that has reached its
/// goal stays this step and picks the next (near the target for the first `near_route`,
/// anywhere for the others).
pub(crate) fn walk_distractors(
    distractors: &mut [Walker],
    target: &Walker,
    scenario: &Scenario,
    bounds: &Bounds,
    rng: &mut Rng,
    dt: f32,
) {
    let (bx, by) = (bounds.x_max, bounds.y_max);
    for (k, d) in distractors.iter_mut().enumerate() {
        let (gx, gy) = (d.goal[0] - d.x, d.goal[1] - d.y);
        let dist = (gx * gx + gy * gy).sqrt();
        if dist < 0.5 {
            let near = (k as u32) < scenario.distractors.near_route;
            d.goal = if near {
                [
                    target.x + rng.range(-6.0, 6.0),
                    target.y + rng.range(-6.0, 6.0),
                ]
            } else {
                [rng.range(3.0, bx - 3.0), rng.range(3.0, by - 3.0)]
            };
            continue;
        }
        d.heading = gy.atan2(gx);
        let step = scenario.distractors.speed_mps * dt;
        d.x = (d.x + step * d.heading.cos()).clamp(0.5, bx - 0.5);
        d.y = (d.y + step * d.heading.sin()).clamp(0.5, by - 0.5);
    }
}

/// The vehicles drive one step of `dt` seconds at `speed` m/s; one past the world's edge turns
/// back.
pub(crate) fn drive_vehicles(vehicles: &mut [Vehicle], speed: f32, bounds: &Bounds, dt: f32) {
    let (bx, by) = (bounds.x_max, bounds.y_max);
    for v in vehicles {
        let step = speed * dt;
        v.x += step * v.heading.cos();
        v.y += step * v.heading.sin();
        if v.x < 0.0 || v.x > bx || v.y < 0.0 || v.y > by {
            v.heading += std::f32::consts::PI;
        }
    }
}
