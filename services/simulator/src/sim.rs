//! One episode of the simulated world: the UAV and its camera, the target walking its route,
//! the distractors and vehicles, the truth of every frame, and the episode's end (success and
//! failure exactly as DESIGN.md defines them).

use crate::render::{
    push_box, push_disc, push_ellipsoid, Pattern, RenderStats, Renderer, Tri, LABEL_GROUND,
    LABEL_SKY,
};
use crate::rng::Rng;
use crate::scenario::{Scenario, ShirtPattern};
use crate::world::World;
use rapier3d::prelude::*;
use shared_types::geometry::{camera_axes, intrinsics_for, world_to_pixel};
use shared_types::*;

/// A static object's triangles with a bounding sphere for view culling.
struct Object {
    centre: [f32; 3],
    radius: f32,
    start: usize,
    end: usize,
}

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
    goal: [f32; 2],
}

#[derive(Debug, Clone)]
struct Vehicle {
    x: f32,
    y: f32,
    heading: f32,
    colour: [u8; 3],
}

/// The part of a walker a triangle belongs to (`SceneLabel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WalkerPart {
    Legs,
    Shirt,
    Head,
    Umbrella,
}

/// What a triangle of the scene shows: for diagnostics that need to know which object covers
/// a pixel (`Simulation::labelled_triangles`). Ids are `Building::id` / `Tree::id` (the
/// colliders' `user_data`, so `FrameTruth::occluder_id` names the same object); indices are
/// into `Simulation::distractors` and the vehicles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SceneLabel {
    BuildingWall { id: u32, passage: bool },
    BuildingRoof { id: u32, passage: bool },
    TreeTrunk { id: u32 },
    TreeCanopy { id: u32 },
    Target(WalkerPart),
    Distractor { index: usize, part: WalkerPart },
    Vehicle { index: usize },
}

impl SceneLabel {
    /// The target's body: its legs, shirt or head, not its umbrella (which hides the body from
    /// above, as an occluder does).
    pub fn is_target_body(&self) -> bool {
        matches!(self, SceneLabel::Target(p) if *p != WalkerPart::Umbrella)
    }

    /// Any part of a look-alike (a distractor walker).
    pub fn is_look_alike(&self) -> bool {
        matches!(self, SceneLabel::Distractor { .. })
    }
}

/// What one pixel of a labelled render shows (`Simulation::render_labelled`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelShows {
    Ground,
    Sky,
    Object(SceneLabel),
}

/// The label buffer of a labelled render: one id per pixel, row-major, and the table of the
/// objects the ids name. Reusable across frames.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LabelledPixels {
    width: usize,
    height: usize,
    ids: Vec<u16>,
    table: Vec<SceneLabel>,
    index: std::collections::HashMap<SceneLabel, u16>,
}

impl LabelledPixels {
    pub fn new() -> Self {
        Self::default()
    }

    fn prepare(&mut self, width: usize, height: usize) {
        self.width = width;
        self.height = height;
        self.ids.clear();
        self.ids.resize(width * height, LABEL_GROUND);
        self.table.clear();
        self.index.clear();
    }

    /// The id of `label`, 1.. (0 and `LABEL_SKY` are the ground and the sky). A scene has
    /// far fewer distinct labels than 65,534 (a few per object).
    fn id_of(&mut self, label: SceneLabel) -> u16 {
        if let Some(&id) = self.index.get(&label) {
            return id;
        }
        debug_assert!(self.table.len() + 1 < LABEL_SKY as usize, "too many labels");
        let id = (self.table.len() + 1).min(LABEL_SKY as usize - 1) as u16;
        self.table.push(label);
        self.index.insert(label, id);
        id
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// What pixel (u, v) shows; the sky outside the image.
    pub fn at(&self, u: usize, v: usize) -> PixelShows {
        if u >= self.width || v >= self.height {
            return PixelShows::Sky;
        }
        match self.ids[v * self.width + u] {
            LABEL_GROUND => PixelShows::Ground,
            LABEL_SKY => PixelShows::Sky,
            id => self
                .table
                .get(id as usize - 1)
                .map_or(PixelShows::Sky, |&l| PixelShows::Object(l)),
        }
    }

    /// Pixels that show the target's body (`SceneLabel::is_target_body`).
    pub fn target_pixels(&self) -> usize {
        self.count(SceneLabel::is_target_body)
    }

    /// Pixels that show a look-alike (`SceneLabel::is_look_alike`).
    pub fn look_alike_pixels(&self) -> usize {
        self.count(SceneLabel::is_look_alike)
    }

    /// Pixels that show an object `pred` accepts.
    pub fn count(&self, pred: impl Fn(&SceneLabel) -> bool) -> usize {
        let wanted: Vec<bool> = self.table.iter().map(&pred).collect();
        self.ids
            .iter()
            .filter(|&&id| {
                id != LABEL_GROUND
                    && id != LABEL_SKY
                    && wanted.get(id as usize - 1).copied().unwrap_or(false)
            })
            .count()
    }
}

/// What happened to an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applied {
    Moved,
    /// No action (hold): the flight controller hovers.
    Held,
    /// The move would collide: the UAV held instead.
    Blocked,
}

/// Truth of the current frame.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameTruth {
    pub target: [f32; 3],
    pub target_heading: f32,
    pub visible_fraction: f32,
    pub in_image: bool,
    pub image_uv: (f32, f32),
    pub block: Option<(usize, usize)>,
    pub occluder_id: i32,
    pub distractors_in_view: u32,
    pub tracking: bool,
    pub r_g: f32,
    pub r_l: f32,
    pub r_b: f32,
    pub anomaly: u8,
}

/// Body sample points of a walker for line-of-sight checks (relative: forward, left, up).
const BODY_POINTS: [[f32; 3]; 9] = [
    [0.0, 0.0, 1.62],
    [0.0, 0.18, 1.35],
    [0.0, -0.18, 1.35],
    [0.0, 0.18, 0.95],
    [0.0, -0.18, 0.95],
    [0.0, 0.0, 1.15],
    [0.0, 0.1, 0.4],
    [0.0, -0.1, 0.4],
    [0.0, 0.0, 0.1],
];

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
    /// Distance walked along the route, and steps left in a pause.
    route_s: f32,
    pause_left: u32,
    next_waypoint: usize,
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

fn shirt_alt(c: [u8; 3]) -> [u8; 3] {
    [255 - c[0] / 2, 255 - c[1] / 2, 255 - c[2] / 2]
}

impl Simulation {
    /// Builds the world of `scenario` for `seed` and places everyone at the start.
    pub fn new(scenario: &Scenario, seed: u64) -> Simulation {
        let world = World::generate(scenario, seed);
        let mut rng = Rng::new(seed).fork(10);
        let mut static_tris = Vec::new();
        let mut objects = Vec::new();
        for b in &world.buildings {
            let start = static_tris.len();
            push_box(
                &mut static_tris,
                [b.cx, b.cy, b.height / 2.0],
                [b.hx, b.hy, b.height / 2.0],
                0.0,
                b.wall,
                Pattern::Windows,
            );
            // Roofs are drawn flat in their own colour: replace the top quad's colour.
            let top = static_tris.len() - 2;
            for t in &mut static_tris[top..] {
                t.colour = b.roof;
                t.pattern = Pattern::Flat;
            }
            objects.push(Object {
                centre: [b.cx, b.cy, b.height / 2.0],
                radius: (b.hx * b.hx + b.hy * b.hy + b.height * b.height / 4.0).sqrt(),
                start,
                end: static_tris.len(),
            });
        }
        for t in &world.trees {
            let start = static_tris.len();
            push_box(
                &mut static_tris,
                [t.x, t.y, t.canopy_z / 2.0],
                [0.15, 0.15, t.canopy_z / 2.0],
                0.0,
                [90, 65, 40],
                Pattern::Flat,
            );
            push_ellipsoid(
                &mut static_tris,
                [t.x, t.y, t.canopy_z],
                [t.canopy_r, t.canopy_r, t.canopy_r],
                t.colour,
                t.id,
            );
            objects.push(Object {
                centre: [t.x, t.y, t.canopy_z / 2.0 + t.canopy_r / 2.0],
                radius: t.canopy_z / 2.0 + t.canopy_r * 1.5,
                start,
                end: static_tris.len(),
            });
        }
        let (p0, h0) = world.route.at(0.0);
        let target = Walker {
            x: p0[0],
            y: p0[1],
            heading: h0,
            shirt: scenario.target.shirt,
            alt: shirt_alt(scenario.target.shirt),
            pattern: scenario.target.pattern,
            umbrella: false,
            level: 1.0,
            goal: p0,
        };
        // Distractors: the target's look with its hue turned, by their similarity level.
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
            let (shirt, alt, pattern) = hue_shifted_look(&target, shift);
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
        let vehicles = (0..scenario.vehicles.count)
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
            .collect();
        let camera = intrinsics_for(
            scenario.uav.image_width,
            scenario.uav.image_height,
            scenario.uav.hfov_deg.to_radians(),
            scenario.uav.pitch_deg.to_radians(),
        );
        // The UAV starts behind the target, facing it, at the scenario's altitude, where it
        // sees the target: candidates around the start are tried until one has a clear view.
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
            if start_view_is_clear(&world, &uav, &camera, scenario, p0) {
                break;
            }
        }
        while world.collides([uav.x, uav.y, uav.z], scenario.uav.radius_m)
            && uav.z < world.bounds.z_max
        {
            uav.z += 1.0;
        }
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
            route_s: 0.0,
            pause_left: 0,
            next_waypoint: 1,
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
        if self.pause_left > 0 || self.route_done() {
            return [0.0, 0.0];
        }
        let v = self.scenario.target.speed_mps;
        let (s, c) = self.target.heading.sin_cos();
        [v * c, v * s]
    }

    pub fn route_done(&self) -> bool {
        self.route_s >= self.world.route.length()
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
        self.build_dynamic();
        self.cull_static();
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
        Self::push_walker(&mut tris, &body);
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
        let box_tris = {
            let mut v = Vec::new();
            push_box(&mut v, [0.0; 3], [1.0; 3], 0.0, [0; 3], Pattern::Flat);
            v.len()
        };
        let mut out = Vec::with_capacity(self.static_tris.len() + self.dynamic_tris.len());
        let nb = self.world.buildings.len();
        for (k, o) in self.objects.iter().enumerate() {
            let tris = &self.static_tris[o.start..o.end];
            if let Some(b) = self.world.buildings.get(k) {
                // The last quad (two triangles) is the roof.
                let roof = tris.len().saturating_sub(2);
                out.extend(tris.iter().enumerate().map(|(i, t)| {
                    let (id, passage) = (b.id, b.passage);
                    let label = if i >= roof {
                        SceneLabel::BuildingRoof { id, passage }
                    } else {
                        SceneLabel::BuildingWall { id, passage }
                    };
                    (label, *t)
                }));
            } else if let Some(tree) = self.world.trees.get(k - nb) {
                // The trunk's box first, then the canopy.
                out.extend(tris.iter().enumerate().map(|(i, t)| {
                    let label = if i < box_tris {
                        SceneLabel::TreeTrunk { id: tree.id }
                    } else {
                        SceneLabel::TreeCanopy { id: tree.id }
                    };
                    (label, *t)
                }));
            }
        }
        let walker = |w: &Walker, label: &dyn Fn(WalkerPart) -> SceneLabel, out: &mut Vec<_>| {
            let mut tris = Vec::new();
            Self::push_walker(&mut tris, w);
            // push_walker draws legs, shirt, head (one box each), then the umbrella.
            let parts = [WalkerPart::Legs, WalkerPart::Shirt, WalkerPart::Head];
            out.extend(tris.into_iter().enumerate().map(|(i, t)| {
                let part = parts
                    .get(i / box_tris)
                    .copied()
                    .unwrap_or(WalkerPart::Umbrella);
                (label(part), t)
            }));
        };
        walker(&self.target, &SceneLabel::Target, &mut out);
        for (index, d) in self.distractors.iter().enumerate() {
            walker(d, &|part| SceneLabel::Distractor { index, part }, &mut out);
        }
        for (index, v) in self.vehicles.iter().enumerate() {
            let mut tris = Vec::new();
            Self::push_vehicle(&mut tris, v);
            out.extend(tris.into_iter().map(|t| (SceneLabel::Vehicle { index }, t)));
        }
        out
    }

    fn cull_static(&mut self) {
        let (f, r, d) = camera_axes(&self.uav, &self.camera);
        let (w, h) = (
            self.scenario.uav.image_width as f32,
            self.scenario.uav.image_height as f32,
        );
        let tx = (w / 2.0) / self.camera.fx;
        let ty = (h / 2.0) / self.camera.fy;
        self.visible_objects.clear();
        for o in &self.objects {
            let q = [
                o.centre[0] - self.uav.x,
                o.centre[1] - self.uav.y,
                o.centre[2] - self.uav.z,
            ];
            let z = f[0] * q[0] + f[1] * q[1] + f[2] * q[2];
            let x = r[0] * q[0] + r[1] * q[1] + r[2] * q[2];
            let y = d[0] * q[0] + d[1] * q[1] + d[2] * q[2];
            if z + o.radius < 0.05 {
                continue;
            }
            // Side planes of the frustum (normalised by the plane's slope).
            let kx = (1.0 + tx * tx).sqrt();
            let ky = (1.0 + ty * ty).sqrt();
            if (x.abs() - tx * z) / kx > o.radius || (y.abs() - ty * z) / ky > o.radius {
                continue;
            }
            self.visible_objects
                .extend_from_slice(&self.static_tris[o.start..o.end]);
        }
    }

    fn push_walker(out: &mut Vec<Tri>, w: &Walker) {
        let shirt_pattern = match w.pattern {
            ShirtPattern::Plain => Pattern::Flat,
            ShirtPattern::Stripes => Pattern::Stripes {
                period: 0.12,
                alt: w.alt,
            },
            ShirtPattern::Checks => Pattern::Checks {
                period: 0.12,
                alt: w.alt,
            },
        };
        push_box(
            out,
            [w.x, w.y, 0.42],
            [0.12, 0.2, 0.42],
            w.heading,
            [45, 45, 60],
            Pattern::Flat,
        );
        push_box(
            out,
            [w.x, w.y, 1.15],
            [0.14, 0.25, 0.32],
            w.heading,
            w.shirt,
            shirt_pattern,
        );
        push_box(
            out,
            [w.x, w.y, 1.6],
            [0.11, 0.11, 0.12],
            w.heading,
            [225, 185, 150],
            Pattern::Flat,
        );
        if w.umbrella {
            push_disc(out, [w.x, w.y, 2.1], 0.75, [30, 30, 120], [200, 200, 40]);
        }
    }

    fn build_dynamic(&mut self) {
        self.dynamic_tris.clear();
        Self::push_walker(&mut self.dynamic_tris, &self.target);
        for d in &self.distractors {
            Self::push_walker(&mut self.dynamic_tris, d);
        }
        for v in &self.vehicles {
            Self::push_vehicle(&mut self.dynamic_tris, v);
        }
    }

    fn push_vehicle(out: &mut Vec<Tri>, v: &Vehicle) {
        push_box(
            out,
            [v.x, v.y, 0.75],
            [2.2, 0.9, 0.75],
            v.heading,
            v.colour,
            Pattern::Flat,
        );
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

    fn advance_agents(&mut self) {
        let dt = 1.0 / FRAME_RATE_HZ as f32;
        // The target walks its route, pausing at waypoints.
        let wps = self.world.route.waypoint_distances();
        if self.pause_left > 0 {
            self.pause_left -= 1;
        } else if !self.route_done() {
            self.route_s =
                (self.route_s + self.scenario.target.speed_mps * dt).min(self.world.route.length());
            if self.next_waypoint < wps.len() && self.route_s >= wps[self.next_waypoint] {
                self.pause_left = self
                    .world
                    .route
                    .pauses
                    .get(self.next_waypoint)
                    .copied()
                    .unwrap_or(0);
                self.next_waypoint += 1;
            }
        }
        let (p, heading) = self.world.route.at(self.route_s);
        self.target.x = p[0];
        self.target.y = p[1];
        self.target.heading = heading;
        self.target.umbrella = self
            .world
            .route
            .umbrella
            .iter()
            .any(|&(a, b)| self.route_s >= a && self.route_s <= b);
        // Distractors walk towards goals; near-route ones pick goals near the target.
        let (bx, by) = (self.world.bounds.x_max, self.world.bounds.y_max);
        for (k, d) in self.distractors.iter_mut().enumerate() {
            let (gx, gy) = (d.goal[0] - d.x, d.goal[1] - d.y);
            let dist = (gx * gx + gy * gy).sqrt();
            if dist < 0.5 {
                let near = (k as u32) < self.scenario.distractors.near_route;
                d.goal = if near {
                    [
                        self.target.x + self.rng.range(-6.0, 6.0),
                        self.target.y + self.rng.range(-6.0, 6.0),
                    ]
                } else {
                    [self.rng.range(3.0, bx - 3.0), self.rng.range(3.0, by - 3.0)]
                };
                continue;
            }
            d.heading = gy.atan2(gx);
            let step = self.scenario.distractors.speed_mps * dt;
            d.x = (d.x + step * d.heading.cos()).clamp(0.5, bx - 0.5);
            d.y = (d.y + step * d.heading.sin()).clamp(0.5, by - 0.5);
        }
        for v in &mut self.vehicles {
            let step = self.scenario.vehicles.speed_mps * dt;
            v.x += step * v.heading.cos();
            v.y += step * v.heading.sin();
            if v.x < 0.0 || v.x > bx || v.y < 0.0 || v.y > by {
                v.heading += std::f32::consts::PI;
            }
        }
    }

    fn point_visible(&self, p: [f32; 3]) -> (bool, i32) {
        let o = [self.uav.x, self.uav.y, self.uav.z];
        let dir = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        let len = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
        if len < 1e-3 {
            return (true, -1);
        }
        let ray = Ray::new(
            Vector::new(o[0], o[1], o[2]),
            Vector::new(dir[0] / len, dir[1] / len, dir[2] / len),
        );
        if let Some((handle, _toi)) =
            self.world
                .physics
                .cast_ray(&ray, len - 0.05, true, QueryFilter::default())
        {
            let id = self
                .world
                .physics
                .colliders
                .get(handle)
                .map(|c| c.user_data as i32)
                .unwrap_or(-1);
            return (false, id);
        }
        // The umbrella: a disc of radius 0.75 m at 2.1 m over the target.
        if self.target.umbrella && p[2] < 2.0 {
            let t = (2.1 - o[2]) / (dir[2] / len);
            if t > 0.0 && t < len {
                let (ux, uy) = (o[0] + t * dir[0] / len, o[1] + t * dir[1] / len);
                if (ux - self.target.x).powi(2) + (uy - self.target.y).powi(2) < 0.75 * 0.75 {
                    return (false, 0);
                }
            }
        }
        (true, -1)
    }

    fn compute_truth(&self) -> FrameTruth {
        let (w, h) = (
            self.scenario.uav.image_width as f32,
            self.scenario.uav.image_height as f32,
        );
        let t = &self.target;
        let (s, c) = t.heading.sin_cos();
        let mut visible = 0;
        let mut occluder = -1;
        for bp in BODY_POINTS {
            let p = [
                t.x + bp[0] * c - bp[1] * s,
                t.y + bp[0] * s + bp[1] * c,
                bp[2],
            ];
            let in_view = world_to_pixel(&self.uav, &self.camera, p)
                .is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h);
            if !in_view {
                continue;
            }
            let (ok, id) = self.point_visible(p);
            if ok {
                visible += 1;
            } else if occluder < 0 {
                occluder = id;
            }
        }
        let visible_fraction = visible as f32 / BODY_POINTS.len() as f32;
        let centre = [t.x, t.y, 1.1];
        let uv = world_to_pixel(&self.uav, &self.camera, centre);
        let in_image = uv.is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h);
        let (u, v) = uv.unwrap_or((-1.0, -1.0));
        let block = if in_image {
            shared_types::geometry::pixel_to_block(u, v, w as u32, h as u32)
        } else {
            None
        };
        let rules = &self.scenario.episode;
        let near_centre = in_image
            && (u - w / 2.0).abs() < rules.centre_fraction * w
            && (v - h / 2.0).abs() < rules.centre_fraction * h;
        let tracking = visible_fraction >= rules.visible_threshold && near_centre;
        let distractors_in_view = self
            .distractors
            .iter()
            .filter(|d| {
                world_to_pixel(&self.uav, &self.camera, [d.x, d.y, 1.1])
                    .is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h)
            })
            .count() as u32;
        // Rewards (docs/scenarios.md): tracking quality, loss penalty, boundary penalty.
        let r_g = if visible_fraction >= rules.visible_threshold && in_image {
            let du = (u - w / 2.0) / (w / 2.0);
            let dv = (v - h / 2.0) / (h / 2.0);
            (1.0 - (du * du + dv * dv).sqrt() / std::f32::consts::SQRT_2).max(0.0)
        } else {
            0.0
        };
        let r_l = if tracking { 0.0 } else { -1.0 };
        let b = &self.world.bounds;
        let edge = (self.uav.x - b.x_min)
            .min(b.x_max - self.uav.x)
            .min(self.uav.y - b.y_min)
            .min(b.y_max - self.uav.y);
        let r_b = if edge < 0.0 {
            -10.0
        } else if edge < rules.boundary_margin_m {
            -(1.0 - edge / rules.boundary_margin_m.max(1e-3))
        } else {
            0.0
        };
        let occluded = in_image && visible_fraction < rules.visible_threshold && occluder >= 0;
        let confusable = self.distractors.iter().any(|d| {
            d.level >= 0.9
                && (d.x - t.x).powi(2) + (d.y - t.y).powi(2) < 36.0
                && world_to_pixel(&self.uav, &self.camera, [d.x, d.y, 1.1])
                    .is_some_and(|(u, v)| u >= 0.0 && v >= 0.0 && u < w && v < h)
        });
        let anomaly = if occluded {
            anomaly::PROLONGED_OCCLUSION
        } else if confusable {
            anomaly::INTENSE_INTERFERENCE
        } else {
            anomaly::NONE
        };
        FrameTruth {
            target: [t.x, t.y, 0.0],
            target_heading: t.heading,
            visible_fraction,
            in_image,
            image_uv: (u, v),
            block,
            occluder_id: occluder,
            distractors_in_view,
            tracking,
            r_g,
            r_l,
            r_b,
            anomaly,
        }
    }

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
        Self::push_walker(&mut tris, &walker);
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

/// Whether the target's start is in view, near the image centre, with a clear line of sight
/// to its torso from `uav`.
fn start_view_is_clear(
    world: &World,
    uav: &UavPose,
    cam: &CameraIntrinsics,
    s: &Scenario,
    p0: [f32; 2],
) -> bool {
    let (w, h) = (s.uav.image_width as f32, s.uav.image_height as f32);
    let torso = [p0[0], p0[1], 1.2];
    let Some((u, v)) = world_to_pixel(uav, cam, torso) else {
        return false;
    };
    if (u - w / 2.0).abs() > 0.25 * w || (v - h / 2.0).abs() > 0.25 * h {
        return false;
    }
    let o = [uav.x, uav.y, uav.z];
    let d = [torso[0] - o[0], torso[1] - o[1], torso[2] - o[2]];
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let ray = Ray::new(
        Vector::new(o[0], o[1], o[2]),
        Vector::new(d[0] / len, d[1] / len, d[2] / len),
    );
    world
        .physics
        .cast_ray(&ray, len - 0.05, true, QueryFilter::default())
        .is_none()
}

/// `c` with its hue turned by `degrees` (HSV: saturation and value kept).
pub fn hue_rotated(c: [u8; 3], degrees: f32) -> [u8; 3] {
    let [r, g, b] = c.map(|x| x as f32 / 255.0);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let delta = max - min;
    if delta <= 0.0 {
        return c;
    }
    let hue = if max == r {
        60.0 * ((g - b) / delta).rem_euclid(6.0)
    } else if max == g {
        60.0 * ((b - r) / delta + 2.0)
    } else {
        60.0 * ((r - g) / delta + 4.0)
    };
    let h = (hue + degrees).rem_euclid(360.0) / 60.0;
    let x = delta * (1.0 - (h.rem_euclid(2.0) - 1.0).abs());
    let (r1, g1, b1) = match h as u32 {
        0 => (delta, x, 0.0),
        1 => (x, delta, 0.0),
        2 => (0.0, delta, x),
        3 => (0.0, x, delta),
        4 => (x, 0.0, delta),
        _ => (delta, 0.0, x),
    };
    [r1, g1, b1].map(|v| ((v + min) * 255.0).round().clamp(0.0, 255.0) as u8)
}

/// A look-alike's look: the target's, its shirt and stripe colours turned by `hue_shift`
/// degrees (the feature sees hue: docs/perception.md, "Similarity levels").
pub fn hue_shifted_look(target: &Walker, hue_shift: f32) -> ([u8; 3], [u8; 3], ShirtPattern) {
    (
        hue_rotated(target.shirt, hue_shift),
        hue_rotated(target.alt, hue_shift),
        target.pattern,
    )
}

/// The hue shift (degrees, of the sign of `direction`: up or down the hue circle) that gives
/// a look-alike the perception similarity `level` (the paper's 55-75 / 75-90 / >90 % bands):
/// the inverse of the measured, decreasing curve of that direction (`CALIBRATION_UP`,
/// `CALIBRATION_DOWN`; docs/scenarios.md). Levels below a curve's last point get its shift.
pub fn hue_shift_for(level: f32, direction: f32) -> f32 {
    let c: &[(f32, f32)] = if direction < 0.0 {
        &CALIBRATION_DOWN
    } else {
        &CALIBRATION_UP
    };
    let magnitude = inverse_of_decreasing(c, level);
    if direction < 0.0 {
        -magnitude
    } else {
        magnitude
    }
}

/// The x at which the decreasing curve `c` of (x, y) points, linearly interpolated, takes
/// the value `y`: its first x above its first y, its last x below its last y; on a plateau
/// of equal y, the plateau's first x.
fn inverse_of_decreasing(c: &[(f32, f32)], y: f32) -> f32 {
    let (Some(&(x_first, y_first)), Some(&(x_last, _))) = (c.first(), c.last()) else {
        return 0.0;
    };
    if y >= y_first {
        return x_first;
    }
    for w in c.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        if y >= y1 && y0 > y1 {
            return x0 + (x1 - x0) * (y0 - y) / (y0 - y1);
        }
    }
    x_last
}

/// (hue shift of the shirt in degrees, median SFC score of that look relative to the target's
/// under the same view), turning the hue up; measured with `cel-calibrate-distractors
/// --pixel-step 2 --set background_exponent=0.5 --direction 1` (the pipelines' perception) on
/// training-4: 4 seeds, 120 frames per shift. Decreasing; it flattens out after 47.5 degrees.
/// Re-measure when the perception stage's feature changes.
pub const CALIBRATION_UP: [(f32, f32); 20] = [
    (0.0, 1.000),
    (2.5, 0.990),
    (5.0, 0.983),
    (7.5, 0.967),
    (10.0, 0.929),
    (12.5, 0.903),
    (15.0, 0.819),
    (17.5, 0.797),
    (20.0, 0.789),
    (22.5, 0.777),
    (25.0, 0.762),
    (27.5, 0.753),
    (30.0, 0.735),
    (32.5, 0.709),
    (35.0, 0.690),
    (37.5, 0.650),
    (40.0, 0.613),
    (42.5, 0.538),
    (45.0, 0.528),
    (47.5, 0.518),
];

/// As `CALIBRATION_UP`, turning the hue down (`--direction -1`).
pub const CALIBRATION_DOWN: [(f32, f32); 20] = [
    (0.0, 1.000),
    (2.5, 0.990),
    (5.0, 0.983),
    (7.5, 0.967),
    (10.0, 0.929),
    (12.5, 0.903),
    (15.0, 0.816),
    (17.5, 0.765),
    (20.0, 0.744),
    (22.5, 0.718),
    (25.0, 0.695),
    (27.5, 0.687),
    (30.0, 0.658),
    (32.5, 0.622),
    (35.0, 0.598),
    (37.5, 0.568),
    (40.0, 0.522),
    (42.5, 0.480),
    (45.0, 0.480),
    (47.5, 0.474),
];
