//! One episode of the simulated world, tying its parts together: the world (`world`), the
//! agents and how they move (`agents`), what the camera draws (`scene`, `render`), the truth
//! of every frame (`truth`), the labels of every pixel (`labels`) and the walkers' looks
//! (`looks`); the UAV and its camera, its actions, and the episode's end (success and failure
//! exactly as DESIGN.md defines them).

use crate::agents::{
    drive_vehicles, place_distractors, place_target, place_vehicles, walk_distractors, walk_target,
    RouteWalk, Vehicle,
};
use crate::render::{RenderStats, Renderer, Tri, LABEL_GROUND};
use crate::rng::Rng;
use crate::scenario::Scenario;
use crate::scene::{build_dynamic, build_static, cull_static, push_walker, Object};
use crate::truth::{compute_truth, start_view_is_clear};
use crate::world::World;
use shared_types::geometry::intrinsics_for;
use shared_types::*;

pub use crate::agents::Walker;
pub use crate::labels::{LabelledPixels, PixelShows, SceneLabel, WalkerPart};
pub use crate::looks::{
    hue_rotated, hue_shift_for, hue_shifted_look, CALIBRATION_DOWN, CALIBRATION_UP,
};
pub use crate::truth::FrameTruth;

/// What happened to an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applied {
    Moved,
    /// No action (hold): the flight controller hovers.
    Held,
    /// The move would collide: the UAV held instead.
    Blocked,
}

/// The simulation of one episode.
pub struct Simulation {
    pub scenario: Scenario,
    pub seed: u64,
    pub world: World,
    static_tris: Vec<Tri>,
    objects: Vec<Object>,
    dynamic_tris: Vec<Tri>,
    visible_objects: Vec<Tri>,
    renderer: Renderer,
    pub uav: UavPose,
    pub uav_start: UavPose,
    pub camera: CameraIntrinsics,
    pub target: Walker,
    /// The target's progress along its route.
    walk: RouteWalk,
    pub distractors: Vec<Walker>,
    vehicles: Vec<Vehicle>,
    rng: Rng,
    pub step: u32,
    pub path_length: f32,
    pub lost_steps: u32,
    pub status: u32,
    pub collisions: u32,
    truth: FrameTruth,
}

impl Simulation {
    /// Builds the world of `scenario` for `seed` and places everyone at the start.
    pub fn new(scenario: &Scenario, seed: u64) -> Simulation {
        let world = World::generate(scenario, seed);
        let mut rng = Rng::new(seed).fork(10);
        let (static_tris, objects) = build_static(&world);
        let target = place_target(scenario, &world.route);
        let distractors = place_distractors(scenario, &world, &target, &mut rng);
        let vehicles = place_vehicles(scenario, &world, &mut rng);
        let camera = intrinsics_for(
            scenario.uav.image_width,
            scenario.uav.image_height,
            scenario.uav.hfov_deg.to_radians(),
            scenario.uav.pitch_deg.to_radians(),
        );
        let uav = start_pose(scenario, &world, &camera, &mut rng);
        let mut sim = Simulation {
            scenario: scenario.clone(),
            seed,
            world,
            static_tris,
            objects,
            dynamic_tris: Vec::with_capacity(1024),
            visible_objects: Vec::with_capacity(8192),
            renderer: Renderer::new(),
            uav,
            uav_start: uav,
            camera,
            target,
            walk: RouteWalk::start(),
            distractors,
            vehicles,
            rng,
            step: 0,
            path_length: 0.0,
            lost_steps: 0,
            status: episode_status::RUNNING,
            collisions: 0,
            truth: FrameTruth::default(),
        };
        sim.truth = sim.compute_truth();
        sim
    }

    /// Straight-line distance from the UAV's start to the route's end (the RPL denominator).
    pub fn straight_line(&self) -> f32 {
        let end = *self.world.route.points.last().unwrap_or(&[0.0, 0.0]);
        ((end[0] - self.uav_start.x).powi(2) + (end[1] - self.uav_start.y).powi(2)).sqrt()
    }

    pub fn truth(&self) -> &FrameTruth {
        &self.truth
    }

    /// The target's ground velocity over the next step, m/s (0 while it pauses or has
    /// finished its route). For the reference controller's look-ahead.
    pub fn target_velocity(&self) -> [f32; 2] {
        if self.walk.paused() || self.route_done() {
            return [0.0, 0.0];
        }
        let v = self.scenario.target.speed_mps;
        let (s, c) = self.target.heading.sin_cos();
        [v * c, v * s]
    }

    pub fn route_done(&self) -> bool {
        self.walk.done(&self.world.route)
    }

    /// Renders in this many horizontal bands at once (1 = on the calling thread); the image
    /// does not depend on it.
    pub fn set_render_threads(&mut self, threads: usize) {
        self.renderer.set_threads(threads);
    }

    /// The camera image's width and height in pixels.
    fn image_size(&self) -> (usize, usize) {
        (
            self.scenario.uav.image_width as usize,
            self.scenario.uav.image_height as usize,
        )
    }

    /// Renders the current camera image into `out` (RGB8, `stride` bytes per row).
    pub fn render(&mut self, out: &mut [u8], stride: usize) -> RenderStats {
        let (w, h) = self.image_size();
        build_dynamic(
            &mut self.dynamic_tris,
            &self.target,
            &self.distractors,
            &self.vehicles,
        );
        cull_static(
            &self.objects,
            &self.static_tris,
            &self.uav,
            &self.camera,
            (w as f32, h as f32),
            &mut self.visible_objects,
        );
        let pose = self.uav;
        let cam = self.camera;
        self.renderer.render(
            &self.world.ground,
            &[&self.visible_objects, &self.dynamic_tris],
            self.world.sun,
            &pose,
            &cam,
            w,
            h,
            stride,
            out,
        )
    }

    /// `render`, and what every pixel shows (`labels`). The image is the same bit for bit as
    /// `render`'s (the same triangles in the same order; the view culling only skips objects
    /// that draw no pixel). For evaluation truth and diagnostics: slower than `render` (the
    /// scene's triangles are rebuilt with their labels).
    pub fn render_labelled(
        &mut self,
        out: &mut [u8],
        stride: usize,
        labels: &mut LabelledPixels,
    ) -> RenderStats {
        let (w, h) = self.image_size();
        let scene = self.labelled_triangles();
        labels.prepare(w, h);
        let mut ids = Vec::with_capacity(scene.len());
        let mut tris = Vec::with_capacity(scene.len());
        for (label, tri) in scene {
            ids.push(labels.id_of(label));
            tris.push(tri);
        }
        self.draw_labelled(&tris, &ids, out, stride, &mut labels.ids)
    }

    /// Draws `tris` (one label each in `ids`) over the ground from the UAV's camera.
    fn draw_labelled(
        &mut self,
        tris: &[Tri],
        ids: &[u16],
        out: &mut [u8],
        stride: usize,
        labels: &mut [u16],
    ) -> RenderStats {
        let (w, h) = self.image_size();
        let (pose, cam) = (self.uav, self.camera);
        self.renderer.render_labelled(
            &self.world.ground,
            &[tris],
            &[ids],
            self.world.sun,
            &pose,
            &cam,
            w,
            h,
            stride,
            out,
            labels,
        )
    }

    /// How many pixels of the image the target's body would cover if nothing stood in front
    /// of it (the body alone over the ground, without its umbrella): with `LabelledPixels::target_pixels` of a
    /// `render_labelled` frame, the share of the target that is visible.
    pub fn target_footprint_pixels(&mut self) -> usize {
        let (w, h) = self.image_size();
        // The body only: the umbrella is what hides it (`SceneLabel::is_target_body`).
        let body = Walker {
            umbrella: false,
            ..self.target.clone()
        };
        let mut tris = Vec::new();
        push_walker(&mut tris, &body);
        let ids = vec![1u16; tris.len()];
        let mut rgb = vec![0u8; w * h * 3];
        let mut labels = vec![LABEL_GROUND; w * h];
        self.draw_labelled(&tris, &ids, &mut rgb, w * 3, &mut labels);
        labels.iter().filter(|&&l| l == 1).count()
    }

    /// Every triangle of the scene in its current state, each with the object it shows: the
    /// same geometry `render` draws (built by the same helpers), without the view culling.
    /// For diagnostics (`render_labelled` draws them); `render` does not use it.
    pub fn labelled_triangles(&self) -> Vec<(SceneLabel, Tri)> {
        crate::labels::labelled_triangles(
            &self.world,
            &self.objects,
            &self.static_tris,
            &self.target,
            &self.distractors,
            &self.vehicles,
        )
    }

    /// Applies one action (None = hold) and advances the world by one step; then updates the
    /// truth and the episode's status.
    pub fn apply(&mut self, action: Option<FlightAction>) -> Applied {
        if self.status != episode_status::RUNNING {
            return Applied::Held;
        }
        let applied = match action {
            None => Applied::Held,
            Some(a) => {
                let mut next = a.apply(&self.uav, &self.scenario.steps);
                next.z = next
                    .z
                    .clamp(self.world.bounds.z_min, self.world.bounds.z_max);
                if self
                    .world
                    .collides([next.x, next.y, next.z], self.scenario.uav.radius_m)
                {
                    self.collisions += 1;
                    Applied::Blocked
                } else {
                    self.path_length += ((next.x - self.uav.x).powi(2)
                        + (next.y - self.uav.y).powi(2)
                        + (next.z - self.uav.z).powi(2))
                    .sqrt();
                    self.uav = next;
                    Applied::Moved
                }
            }
        };
        self.advance_agents();
        self.step += 1;
        self.truth = self.compute_truth();
        self.update_status();
        applied
    }

    /// Moves the target, the distractors and the vehicles by one step.
    fn advance_agents(&mut self) {
        let dt = 1.0 / FRAME_RATE_HZ as f32;
        let route = &self.world.route;
        let speed = self.scenario.target.speed_mps;
        walk_target(&mut self.target, &mut self.walk, route, speed, dt);
        let bounds = &self.world.bounds;
        walk_distractors(
            &mut self.distractors,
            &self.target,
            &self.scenario,
            bounds,
            &mut self.rng,
            dt,
        );
        let speed = self.scenario.vehicles.speed_mps;
        drive_vehicles(&mut self.vehicles, speed, bounds, dt);
    }

    fn compute_truth(&self) -> FrameTruth {
        compute_truth(
            &self.scenario,
            &self.world,
            &self.uav,
            &self.camera,
            &self.target,
            &self.distractors,
        )
    }

    /// The episode's status after the truth of this step (and the lost-target count).
    fn update_status(&mut self) {
        // "Target lost" counts the frames the agent has lost the target, not the frames an
        // obstacle hides it while the agent keeps the spot in view (the prolonged occlusion of
        // the paper): those hold the count where it is. Looking away counts again.
        if self.truth.tracking {
            self.lost_steps = 0;
        } else if self.truth.anomaly != anomaly::PROLONGED_OCCLUSION {
            self.lost_steps += 1;
        }
        let b = &self.world.bounds;
        let rules = &self.scenario.episode;
        self.status = if self.uav.x < b.x_min
            || self.uav.x > b.x_max
            || self.uav.y < b.y_min
            || self.uav.y > b.y_max
        {
            episode_status::FAILED_OUT_OF_BOUNDS
        } else if self.route_done() && self.truth.tracking {
            episode_status::SUCCESS
        } else if self.lost_steps > rules.loss_limit_steps {
            episode_status::FAILED_TARGET_LOST
        } else if self.step >= rules.max_steps {
            episode_status::FAILED_STEP_LIMIT
        } else {
            episode_status::RUNNING
        };
    }

    /// Fills the obstacle map for `world`.
    pub fn world_map(&self, out: &mut WorldMap) {
        out.bounds = self.world.bounds;
        out.steps = self.scenario.steps;
        out.frame_rate_hz = FRAME_RATE_HZ as f32;
        let obstacles = self.world.obstacles();
        out.n_obstacles = obstacles.len() as u32;
        for (slot, o) in out.obstacles.iter_mut().zip(obstacles.iter()) {
            *slot = *o;
        }
    }

    /// Renders the multi-view, multi-scale templates of the target: 4 views (front, left,
    /// back, right) x 2 framings (tight: the body fills about 90 % of the width; loose: about
    /// 60 %), each `side / 2` x `side` pixels (portrait: a standing person), against the local
    /// ground, from the UAV's usual pitch and distance.
    pub fn templates(&mut self, out: &mut Templates, side: usize) {
        let side = side.clamp(8, MAX_TEMPLATE_SIDE);
        let (tw, th) = (side / 2, side);
        let mut walker = self.target.clone();
        walker.umbrella = false;
        let mut tris = Vec::new();
        push_walker(&mut tris, &walker);
        let mut renderer = Renderer::new();
        let mut count = 0;
        let pitch = self.scenario.uav.pitch_deg.to_radians();
        let dist = 6.0f32;
        for half_width in [0.32f32, 0.5] {
            for vi in 0..4 {
                if count >= MAX_TEMPLATES {
                    break;
                }
                let view = walker.heading + vi as f32 * std::f32::consts::FRAC_PI_2;
                let horiz = dist * pitch.cos();
                let pose = UavPose {
                    x: walker.x - horiz * view.cos(),
                    y: walker.y - horiz * view.sin(),
                    z: 0.95 + dist * pitch.sin(),
                    yaw: view,
                };
                let hfov = 2.0 * (half_width / dist).atan();
                let cam = intrinsics_for(tw as u32, th as u32, hfov, pitch);
                let img = &mut out.images[count];
                img.width = tw as u32;
                img.height = th as u32;
                img.scale = 2.0 * half_width / tw as f32;
                img.view_yaw = vi as f32 * std::f32::consts::FRAC_PI_2;
                renderer.render(
                    &self.world.ground,
                    &[&tris],
                    self.world.sun,
                    &pose,
                    &cam,
                    tw,
                    th,
                    tw * 3,
                    &mut img.pixels,
                );
                count += 1;
            }
        }
        out.count = count as u32;
    }
}

/// Where the UAV starts: behind the target, facing it, at the scenario's altitude, where it
/// sees the target; candidates around the start are tried until one has a clear view.
fn start_pose(
    scenario: &Scenario,
    world: &World,
    camera: &CameraIntrinsics,
    rng: &mut Rng,
) -> UavPose {
    let (p0, h0) = world.route.at(0.0);
    let mut uav = UavPose {
        x: p0[0],
        y: p0[1],
        z: scenario.uav.altitude_m,
        yaw: h0,
    };
    for attempt in 0..48 {
        let dist = rng.range(
            scenario.uav.start_distance_m[0],
            scenario.uav.start_distance_m[1],
        );
        let yaw_err = rng.range(-1.0, 1.0) * scenario.uav.start_yaw_error_deg.to_radians();
        // First behind the target, then from ever wider angles around it.
        let around = if attempt < 8 {
            0.0
        } else {
            rng.range(-3.1, 3.1)
        };
        let from = h0 + around;
        let mut cand = UavPose {
            x: (p0[0] - dist * from.cos()).clamp(1.0, world.bounds.x_max - 1.0),
            y: (p0[1] - dist * from.sin()).clamp(1.0, world.bounds.y_max - 1.0),
            z: scenario.uav.altitude_m,
            yaw: 0.0,
        };
        cand.yaw = (p0[1] - cand.y).atan2(p0[0] - cand.x) + yaw_err;
        if world.collides([cand.x, cand.y, cand.z], scenario.uav.radius_m) {
            continue;
        }
        uav = cand;
        if start_view_is_clear(world, &uav, camera, scenario, p0) {
            break;
        }
    }
    while world.collides([uav.x, uav.y, uav.z], scenario.uav.radius_m) && uav.z < world.bounds.z_max
    {
        uav.z += 1.0;
    }
    uav
}
