//! The world of one episode, generated from a scenario and a seed: textured ground (roads,
//! grass, plazas, baked shadows), buildings, trees, the target's route with its occluders,
//! and the rapier3d colliders used for line-of-sight truth.

use crate::rng::{value_noise, Rng};
use crate::scenario::{LayoutKind, OccluderKind, Scenario};
use rapier3d::prelude::*;
use shared_types::{obstacle_kind, Bounds, Obstacle, MAX_OBSTACLES};

/// Ground texels per metre (10 cm texels).
pub const TEXELS_PER_M: f32 = 10.0;

/// The ground, baked once per episode into an RGB texture (roads, grass, plazas, shadows).
pub struct Ground {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// The end of the route kept clear of occluders, metres (more than a canopy's radius, so no
/// crown overhangs the route's end).
pub const ROUTE_CLEAR_TAIL_M: f32 = 8.0;

impl Ground {
    /// Texel colour at world (x, y); outside the area, a dark border.
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> [u8; 3] {
        let ix = (x * TEXELS_PER_M) as isize;
        let iy = (y * TEXELS_PER_M) as isize;
        if ix < 0 || iy < 0 || ix >= self.width as isize || iy >= self.height as isize {
            return [40, 40, 44];
        }
        let i = (iy as usize * self.width + ix as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
}

/// An axis-aligned box building.
#[derive(Debug, Clone)]
pub struct Building {
    pub id: u32,
    pub cx: f32,
    pub cy: f32,
    pub hx: f32,
    pub hy: f32,
    pub height: f32,
    pub wall: [u8; 3],
    pub roof: [u8; 3],
    /// A roofed passage the route runs through (an occluder of the route).
    pub passage: bool,
}

/// A tree: a trunk and an ellipsoidal canopy.
#[derive(Debug, Clone)]
pub struct Tree {
    pub id: u32,
    pub x: f32,
    pub y: f32,
    pub canopy_r: f32,
    /// Height of the canopy's centre.
    pub canopy_z: f32,
    pub colour: [u8; 3],
}

/// The route the target walks: waypoints and a pause (steps) at each.
#[derive(Debug, Clone)]
pub struct Route {
    pub points: Vec<[f32; 2]>,
    pub pauses: Vec<u32>,
    /// (start, end) distances along the route where the umbrella is open.
    pub umbrella: Vec<(f32, f32)>,
}

impl Route {
    pub fn length(&self) -> f32 {
        self.points
            .windows(2)
            .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
            .sum()
    }

    /// Point and heading at distance `s` along the route.
    pub fn at(&self, s: f32) -> ([f32; 2], f32) {
        let mut left = s.max(0.0);
        for w in self.points.windows(2) {
            let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
            let len = (dx * dx + dy * dy).sqrt();
            if left <= len || len == 0.0 {
                let t = if len > 0.0 { left / len } else { 0.0 };
                return ([w[0][0] + t * dx, w[0][1] + t * dy], dy.atan2(dx));
            }
            left -= len;
        }
        let n = self.points.len();
        let (a, b) = (self.points[n.saturating_sub(2)], self.points[n - 1]);
        (b, (b[1] - a[1]).atan2(b[0] - a[0]))
    }

    /// Distance along the route of each waypoint.
    pub fn waypoint_distances(&self) -> Vec<f32> {
        let mut d = vec![0.0];
        let mut acc = 0.0;
        for w in self.points.windows(2) {
            acc += ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            d.push(acc);
        }
        d
    }
}

/// The static world of an episode.
pub struct World {
    pub bounds: Bounds,
    pub ground: Ground,
    pub buildings: Vec<Building>,
    pub trees: Vec<Tree>,
    pub route: Route,
    /// Stretches of the route (distance ranges) placed under or behind occluders.
    pub occluded_stretches: Vec<(f32, f32)>,
    pub physics: PhysicsWorld,
    /// Sun direction (towards the sun), for shading and shadows.
    pub sun: [f32; 3],
}

fn dist_to_segment(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = vx * vx + vy * vy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * vx + (p[1] - a[1]) * vy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((p[0] - a[0] - t * vx).powi(2) + (p[1] - a[1] - t * vy).powi(2)).sqrt()
}

impl World {
    /// Distance from (x, y) to the route polyline.
    pub fn distance_to_route(&self, p: [f32; 2]) -> f32 {
        self.route
            .points
            .windows(2)
            .map(|w| dist_to_segment(p, w[0], w[1]))
            .fold(f32::MAX, f32::min)
    }

    /// Generates the world of `scenario` for `seed`.
    pub fn generate(scenario: &Scenario, seed: u64) -> World {
        let rng = Rng::new(seed);
        let (w, h) = (scenario.area.width_m, scenario.area.height_m);
        let bounds = Bounds {
            x_min: 0.0,
            x_max: w,
            y_min: 0.0,
            y_max: h,
            z_min: scenario.uav.min_altitude_m,
            z_max: scenario.uav.max_altitude_m,
        };
        let route = make_route(scenario, &mut rng.fork(1));
        let mut next_id = 1u32;
        let mut buildings = Vec::new();
        let mut trees = Vec::new();

        // Occluders along the route: stretches covering `occlusion.ratio` of its length.
        let length = route.length();
        let mut stretches = Vec::new();
        let mut r = rng.fork(2);
        let covered = scenario.occlusion.ratio * length;
        if covered > 0.5 {
            let pieces = if scenario.occlusion.random_placement {
                r.int(2, 4) as usize
            } else {
                1
            };
            let piece = covered / pieces as f32;
            // Spread the pieces over the route (not its first 4 m: the UAV must first see the
            // target, nor its last ROUTE_CLEAR_TAIL_M: the episode succeeds only if the target
            // is tracked where its route ends), leaving gaps between them.
            let tail = (length - 4.0 - covered).clamp(0.0, ROUTE_CLEAR_TAIL_M);
            let free = (length - 4.0 - covered - tail).max(0.0);
            let mut gaps: Vec<f32> = (0..pieces).map(|_| r.unit() + 0.2).collect();
            let sum: f32 = gaps.iter().sum::<f32>() + 0.2;
            gaps.iter_mut().for_each(|g| *g *= free / sum);
            let mut s = 4.0;
            for g in gaps {
                s += g;
                stretches.push((s, (s + piece).min(length)));
                s += piece;
            }
        }
        for (k, &(a, b)) in stretches.iter().enumerate() {
            let kind = match scenario.occlusion.kind {
                OccluderKind::Trees => OccluderKind::Trees,
                OccluderKind::Buildings => OccluderKind::Buildings,
                OccluderKind::Mixed => {
                    if k % 2 == 0 {
                        OccluderKind::Trees
                    } else {
                        OccluderKind::Buildings
                    }
                }
            };
            match kind {
                OccluderKind::Buildings => {
                    // A roofed passage over the stretch: boxes along it, 4 m wide.
                    let mut s = a;
                    while s < b {
                        let seg = (b - s).min(8.0);
                        let (p, _) = route.at(s + seg / 2.0);
                        let half = seg / 2.0 + 1.0;
                        buildings.push(Building {
                            id: next_id,
                            cx: p[0],
                            cy: p[1],
                            hx: half.max(2.5),
                            hy: half.max(2.5),
                            height: r.range(
                                scenario.buildings.height_m[0],
                                scenario.buildings.height_m[1],
                            ),
                            wall: wall_colour(&mut r),
                            roof: [90, 88, 96],
                            passage: true,
                        });
                        next_id += 1;
                        s += seg;
                    }
                }
                _ => {
                    // A row of trees whose canopies cover the stretch.
                    let mut s = a;
                    while s <= b {
                        let (p, heading) = route.at(s);
                        let rad = r.range(
                            scenario.trees.canopy_radius_m[0].max(2.0),
                            scenario.trees.canopy_radius_m[1].max(2.4),
                        );
                        let off = r.range(-0.3, 0.3);
                        trees.push(Tree {
                            id: next_id,
                            x: p[0] - off * heading.sin(),
                            y: p[1] + off * heading.cos(),
                            canopy_r: rad,
                            // A dense, low grove: the canopy reaches down to about 1 m, so the
                            // walker under it is hidden from oblique views too.
                            canopy_z: rad + 1.0,
                            colour: tree_colour(&mut r),
                        });
                        next_id += 1;
                        s += rad * 0.9;
                    }
                }
            }
        }

        // Scenery off the route.
        let mut r = rng.fork(3);
        let mut tries = 0;
        let mut placed = 0;
        while placed < scenario.buildings.count && tries < 2000 {
            tries += 1;
            let sx = r.range(scenario.buildings.size_m[0], scenario.buildings.size_m[1]) / 2.0;
            let sy = r.range(scenario.buildings.size_m[0], scenario.buildings.size_m[1]) / 2.0;
            let cx = r.range(sx + 2.0, w - sx - 2.0);
            let cy = r.range(sy + 2.0, h - sy - 2.0);
            let clearance = sx.max(sy) * 1.42 + 4.0;
            if route_clearance(&route, [cx, cy]) < clearance {
                continue;
            }
            if buildings
                .iter()
                .any(|b| (b.cx - cx).abs() < b.hx + sx + 2.0 && (b.cy - cy).abs() < b.hy + sy + 2.0)
            {
                continue;
            }
            buildings.push(Building {
                id: next_id,
                cx,
                cy,
                hx: sx,
                hy: sy,
                height: r.range(
                    scenario.buildings.height_m[0],
                    scenario.buildings.height_m[1],
                ),
                wall: wall_colour(&mut r),
                roof: [100 + r.int(0, 40) as u8, 96, 92],
                passage: false,
            });
            next_id += 1;
            placed += 1;
        }
        let mut placed = 0;
        let mut tries = 0;
        while placed < scenario.trees.count && tries < 5000 {
            tries += 1;
            let rad = r.range(
                scenario.trees.canopy_radius_m[0],
                scenario.trees.canopy_radius_m[1],
            );
            let (x, y) = (r.range(2.0, w - 2.0), r.range(2.0, h - 2.0));
            if route_clearance(&route, [x, y]) < rad + 3.0 {
                continue;
            }
            if buildings
                .iter()
                .any(|b| (b.cx - x).abs() < b.hx + rad && (b.cy - y).abs() < b.hy + rad)
            {
                continue;
            }
            trees.push(Tree {
                id: next_id,
                x,
                y,
                canopy_r: rad,
                canopy_z: r
                    .range(scenario.trees.height_m[0], scenario.trees.height_m[1])
                    .max(rad + 1.5),
                colour: tree_colour(&mut r),
            });
            next_id += 1;
            placed += 1;
        }

        let sun = {
            let (az, el) = (0.8f32, 0.95f32);
            [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
        };
        let ground = bake_ground(scenario, seed, &buildings, &trees, &route, sun);

        let mut physics = PhysicsWorld::new();
        for b in &buildings {
            physics.insert_collider(
                ColliderBuilder::cuboid(b.hx, b.hy, b.height / 2.0)
                    .translation(Vector::new(b.cx, b.cy, b.height / 2.0))
                    .user_data(b.id as u128)
                    .build(),
                None,
            );
        }
        for t in &trees {
            physics.insert_collider(
                ColliderBuilder::ball(t.canopy_r)
                    .translation(Vector::new(t.x, t.y, t.canopy_z))
                    .user_data(t.id as u128)
                    .build(),
                None,
            );
        }
        physics.detect_collisions(&(), &());

        World {
            bounds,
            ground,
            buildings,
            trees,
            route,
            occluded_stretches: stretches,
            physics,
            sun,
        }
    }

    /// The obstacle map published on `world` (LiDAR / prior map stand-in): buildings and tree
    /// canopies as circles; the radius circumscribes a building's footprint.
    pub fn obstacles(&self) -> Vec<Obstacle> {
        let mut v: Vec<Obstacle> = self
            .buildings
            .iter()
            .map(|b| Obstacle {
                id: b.id,
                kind: obstacle_kind::BUILDING,
                cx: b.cx,
                cy: b.cy,
                radius: (b.hx * b.hx + b.hy * b.hy).sqrt(),
                height: b.height,
            })
            .chain(self.trees.iter().map(|t| Obstacle {
                id: t.id,
                kind: obstacle_kind::TREE,
                cx: t.x,
                cy: t.y,
                radius: t.canopy_r,
                height: t.canopy_z + t.canopy_r,
            }))
            .collect();
        // The route's occluders first: they matter most to Rule 1 when the map is full.
        v.sort_by(|a, b| {
            let da = self.distance_to_route([a.cx, a.cy]);
            let db = self.distance_to_route([b.cx, b.cy]);
            da.total_cmp(&db)
        });
        v.truncate(MAX_OBSTACLES);
        v
    }

    /// Whether a sphere of `radius` at p intersects a building or canopy.
    pub fn collides(&self, p: [f32; 3], radius: f32) -> bool {
        self.buildings.iter().any(|b| {
            let dx = ((p[0] - b.cx).abs() - b.hx).max(0.0);
            let dy = ((p[1] - b.cy).abs() - b.hy).max(0.0);
            let dz = (p[2] - b.height).max(0.0);
            dx * dx + dy * dy + dz * dz < radius * radius
        }) || self.trees.iter().any(|t| {
            let d2 = (p[0] - t.x).powi(2) + (p[1] - t.y).powi(2) + (p[2] - t.canopy_z).powi(2);
            d2 < (t.canopy_r + radius).powi(2)
        })
    }
}

fn route_clearance(route: &Route, p: [f32; 2]) -> f32 {
    route
        .points
        .windows(2)
        .map(|w| dist_to_segment(p, w[0], w[1]))
        .fold(f32::MAX, f32::min)
}

fn wall_colour(r: &mut Rng) -> [u8; 3] {
    let base = [
        [180u8, 170, 150],
        [150, 150, 160],
        [190, 140, 110],
        [120, 130, 140],
        [200, 190, 170],
    ];
    let c = base[r.int(0, 4) as usize];
    let j = r.int(0, 20) as u8;
    [
        c[0].saturating_sub(j),
        c[1].saturating_sub(j),
        c[2].saturating_sub(j),
    ]
}

fn tree_colour(r: &mut Rng) -> [u8; 3] {
    [
        30 + r.int(0, 30) as u8,
        90 + r.int(0, 50) as u8,
        30 + r.int(0, 25) as u8,
    ]
}

fn make_route(s: &Scenario, r: &mut Rng) -> Route {
    let (w, h) = (s.area.width_m, s.area.height_m);
    let margin = 12.0f32.min(w / 4.0);
    for _ in 0..200 {
        let mut p = [r.range(margin, w - margin), r.range(margin, h - margin)];
        let mut heading = r.range(-std::f32::consts::PI, std::f32::consts::PI);
        let segments = s.target.turns + 1;
        let seg_len = s.target.route_length_m / segments as f32;
        let mut points = vec![p];
        let mut ok = true;
        for k in 0..segments {
            if k > 0 {
                let turn = r.range(0.5, 1.6) * if r.chance(0.5) { 1.0 } else { -1.0 };
                heading += turn;
            }
            let q = [
                p[0] + seg_len * heading.cos(),
                p[1] + seg_len * heading.sin(),
            ];
            if q[0] < margin || q[1] < margin || q[0] > w - margin || q[1] > h - margin {
                ok = false;
                break;
            }
            points.push(q);
            p = q;
        }
        if !ok {
            continue;
        }
        let pauses = points
            .iter()
            .map(|_| {
                if r.chance(s.target.pause_probability) {
                    r.int(s.target.pause_steps[0], s.target.pause_steps[1])
                } else {
                    0
                }
            })
            .collect();
        let route_len = s.target.route_length_m;
        let mut umbrella = Vec::new();
        for k in 0..segments {
            if r.chance(s.target.umbrella_probability) {
                let start = route_len * (k as f32 + r.range(0.1, 0.5)) / segments as f32;
                let steps = r.int(s.target.umbrella_steps[0], s.target.umbrella_steps[1]);
                let metres = steps as f32 * s.target.speed_mps / shared_types::FRAME_RATE_HZ as f32;
                umbrella.push((start, (start + metres).min(route_len)));
            }
        }
        return Route {
            points,
            pauses,
            umbrella,
        };
    }
    // A straight route across the middle when no random one fits (tiny areas).
    Route {
        points: vec![[margin, h / 2.0], [w - margin, h / 2.0]],
        pauses: vec![0, 0],
        umbrella: Vec::new(),
    }
}

fn bake_ground(
    s: &Scenario,
    seed: u64,
    buildings: &[Building],
    trees: &[Tree],
    route: &Route,
    sun: [f32; 3],
) -> Ground {
    let width = (s.area.width_m * TEXELS_PER_M) as usize;
    let height = (s.area.height_m * TEXELS_PER_M) as usize;
    let mut rgb = vec![0u8; width * height * 3];
    let nseed = (seed as u32).wrapping_mul(2_654_435_761);
    let roads = s.layout.roads.max(1) as f32;
    let (w, h) = (s.area.width_m, s.area.height_m);
    for iy in 0..height {
        let y = (iy as f32 + 0.5) / TEXELS_PER_M;
        for ix in 0..width {
            let x = (ix as f32 + 0.5) / TEXELS_PER_M;
            let n1 = value_noise(x * 0.9, y * 0.9, nseed);
            let n2 = value_noise(x * 4.0, y * 4.0, nseed ^ 0x55);
            let grass = [
                (55.0 + 40.0 * n1 + 20.0 * n2) as u8,
                (105.0 + 45.0 * n1 + 25.0 * n2) as u8,
                (40.0 + 25.0 * n1) as u8,
            ];
            let road_col = {
                let g = (95.0 + 25.0 * n2) as u8;
                [g, g, (g as f32 * 1.05) as u8]
            };
            let mut c = grass;
            match s.layout.kind {
                LayoutKind::Blocks => {
                    let sx = w / (roads + 1.0);
                    let sy = h / (roads + 1.0);
                    let dx = ((x / sx).round() * sx - x).abs();
                    let dy = ((y / sy).round() * sy - y).abs();
                    let on_x = dx < 3.0 && (x / sx).round() >= 1.0 && (x / sx).round() <= roads;
                    let on_y = dy < 3.0 && (y / sy).round() >= 1.0 && (y / sy).round() <= roads;
                    if on_x || on_y {
                        c = road_col;
                        // Lane markings.
                        if (on_x && dx < 0.12 && (y * 0.5).fract() < 0.5)
                            || (on_y && dy < 0.12 && (x * 0.5).fract() < 0.5)
                        {
                            c = [225, 225, 210];
                        }
                    }
                    // A plaza at the centre.
                    if (x - w / 2.0).abs() < w * 0.12 && (y - h / 2.0).abs() < h * 0.12 {
                        let tile = ((x * 0.5).floor() as i32 + (y * 0.5).floor() as i32) & 1;
                        c = if tile == 0 {
                            [175, 165, 150]
                        } else {
                            [150, 140, 128]
                        };
                    }
                }
                LayoutKind::Park => {
                    for k in 0..roads as usize {
                        let y0 = h * (k as f32 + 1.0) / (roads + 1.0);
                        let py = y0 + 8.0 * (x * 0.07 + k as f32).sin();
                        if (y - py).abs() < 1.5 {
                            c = [165 + (20.0 * n2) as u8, 140 + (15.0 * n2) as u8, 100];
                        }
                    }
                    // Flower beds.
                    if value_noise(x * 0.15, y * 0.15, nseed ^ 0x77) > 0.82 {
                        c = [170 + (60.0 * n2) as u8, 60, 120];
                    }
                }
                LayoutKind::Campus => {
                    let cell = w / (roads + 1.0);
                    let in_square = ((x / cell).fract() - 0.5).abs() < 0.3
                        && ((y / cell).fract() - 0.5).abs() < 0.3;
                    if !in_square {
                        let tile = ((x * 0.8).floor() as i32 + (y * 0.8).floor() as i32) & 1;
                        c = if tile == 0 {
                            [190, 180, 170]
                        } else {
                            [165, 150, 140]
                        };
                    }
                }
            }
            // The route is a footpath.
            if route
                .points
                .windows(2)
                .any(|wnd| dist_to_segment([x, y], wnd[0], wnd[1]) < 0.7)
            {
                c = [150 + (20.0 * n2) as u8, 130 + (15.0 * n2) as u8, 105];
            }
            let i = (iy * width + ix) * 3;
            rgb[i..i + 3].copy_from_slice(&c);
        }
    }
    // Shadows: buildings and canopies darken the ground away from the sun.
    let shade =
        |rgb: &mut [u8], x0: f32, y0: f32, x1: f32, y1: f32, inside: &dyn Fn(f32, f32) -> bool| {
            let (ix0, iy0) = (
                (x0 * TEXELS_PER_M).max(0.0) as usize,
                (y0 * TEXELS_PER_M).max(0.0) as usize,
            );
            let (ix1, iy1) = (
                ((x1 * TEXELS_PER_M) as usize).min(width),
                ((y1 * TEXELS_PER_M) as usize).min(height),
            );
            for iy in iy0..iy1 {
                for ix in ix0..ix1 {
                    let (x, y) = (
                        (ix as f32 + 0.5) / TEXELS_PER_M,
                        (iy as f32 + 0.5) / TEXELS_PER_M,
                    );
                    if inside(x, y) {
                        let i = (iy * width + ix) * 3;
                        for c in &mut rgb[i..i + 3] {
                            *c = (*c as f32 * 0.55) as u8;
                        }
                    }
                }
            }
        };
    let k = 1.0 / sun[2] * 0.0 + (1.0 - sun[2] * sun[2]).sqrt() / sun[2];
    let (ux, uy) = {
        let n = (sun[0] * sun[0] + sun[1] * sun[1]).sqrt().max(1e-6);
        (-sun[0] / n, -sun[1] / n)
    };
    for t in trees {
        let off = t.canopy_z * k;
        let (cx, cy) = (t.x + ux * off, t.y + uy * off);
        let r = t.canopy_r;
        shade(&mut rgb, cx - r, cy - r, cx + r, cy + r, &|x, y| {
            (x - cx).powi(2) + (y - cy).powi(2) < r * r
        });
    }
    for b in buildings {
        let off = b.height * k;
        let (cx, cy) = (b.cx + ux * off / 2.0, b.cy + uy * off / 2.0);
        let (hx, hy) = (b.hx + (ux * off).abs() / 2.0, b.hy + (uy * off).abs() / 2.0);
        shade(&mut rgb, cx - hx, cy - hy, cx + hx, cy + hy, &|x, y| {
            (x - cx).abs() < hx && (y - cy).abs() < hy
        });
    }
    Ground { width, height, rgb }
}
