//! Rule 1's search belief (route "watch", `rule_one.watch_belief_particles`): where a hidden
//! target may be, as a cloud of particles that walk as a pedestrian walks, and that the frames
//! thin out. A particle the camera should see (inside the image, in the open, its line of
//! sight clear of every known obstacle) where the perception map is empty is less likely to be
//! the target: the empty map is evidence too, not only a peak. What survives is the part of
//! the ground the camera has not ruled out: under the cover, or out of the image. The watch
//! keeps as much of it in view as it can (docs/cognition.md, "Rule 1: a search belief").
//!
//! This is an addition to the paper's Rule 1 (Methods: the UAV re-establishes contact "on the
//! opposite side of the obstruction"; where that side is, it does not say). Deterministic: the
//! random numbers come from a generator seeded by the frame the belief began on.

use super::cover::CoverPath;
use crate::config::BeliefRangeUse;
use crate::path::P2;
use crate::safety::WorldView;
use shared_types::geometry::{pixel_to_block, Camera};
use shared_types::{CameraIntrinsics, UavPose, GRID, GRID_CELLS};
use std::f32::consts::{PI, TAU};

/// Most particles a belief holds.
pub const MAX_BELIEF_PARTICLES: usize = 256;

/// Height of the target's centre above the ground, metres (the simulator's walker).
const TARGET_CENTRE_Z: f32 = 1.1;

/// How the belief's particles walk and what a frame tells about them.
#[derive(Debug, Clone, Copy)]
pub struct BeliefModel {
    pub particles: usize,
    /// Per frame, the chance that perception finds a visible target (so the chance that an
    /// empty map at a visible particle means it is not there).
    pub detect: f32,
    /// Mean time between turns of a walking particle, seconds.
    pub turn_s: f32,
    pub frame_s: f32,
    /// One particle a frame is drawn anew anywhere the target could have reached
    /// (`Belief::inject`): for a belief that judges where the target cannot be, not for
    /// one that picks where to look.
    pub inject: bool,
    /// The slant ranges (near, far), metres, between which perception's chance of finding a
    /// visible target falls from `detect` to nothing (`rule_one.watch_belief_range_near_m`
    /// and `_far_m`); `None`: the same at every range.
    pub range_m: Option<(f32, f32)>,
    /// Where `range_m` counts (`rule_one.watch_belief_range_use`).
    pub range_use: BeliefRangeUse,
    /// A tree hides as its canopy ball does, not as a cylinder from the ground
    /// (`rule_one.watch_belief_canopies`).
    pub canopies: bool,
    /// A walker does not stay behind one obstacle for longer than it takes to cross it and
    /// its shadow at this speed, m/s, plus `dwell_pause_s`: a particle that has stayed hidden
    /// by the same obstacle in the image for longer is moved out to where a walker that left
    /// it would be (`rule_one.watch_belief_dwell_mps`). `None`: a hidden particle stays
    /// however long it is hidden.
    pub dwell_mps: Option<f32>,
    /// The pauses a walker may make behind one obstacle, seconds
    /// (`rule_one.watch_belief_dwell_pause_s`).
    pub dwell_pause_s: f32,
}

impl BeliefModel {
    /// `particles` particles walking and thinned as Rule 1's `watch_belief_detect` and
    /// `watch_belief_turn_s` say, at `frame_rate_hz`.
    pub fn new(
        r1: &crate::config::RuleOneConfig,
        frame_rate_hz: f32,
        particles: u32,
        inject: bool,
    ) -> Self {
        BeliefModel {
            particles: particles as usize,
            detect: r1.watch_belief_detect,
            turn_s: r1.watch_belief_turn_s,
            frame_s: 1.0 / frame_rate_hz,
            inject,
            range_m: (r1.watch_belief_range_far_m > 0.0)
                .then_some((r1.watch_belief_range_near_m, r1.watch_belief_range_far_m)),
            range_use: r1.watch_belief_range_use,
            canopies: r1.watch_belief_canopies,
            dwell_mps: (r1.watch_belief_dwell_mps > 0.0).then_some(r1.watch_belief_dwell_mps),
            dwell_pause_s: r1.watch_belief_dwell_pause_s,
        }
    }

    /// The longest a walker at `dwell_mps` stays hidden by `o` from `pose`: the time it takes
    /// to cross the obstacle's footprint and the ground its top hides behind it, plus the
    /// pauses; `None` when the dwell is off, or the camera is not above the obstacle's top
    /// (its shadow has no end).
    fn dwell_limit_s(&self, pose: &UavPose, o: &shared_types::Obstacle) -> Option<f32> {
        let v = self.dwell_mps?;
        let above_m = pose.z - o.height;
        if above_m < 0.5 {
            return None;
        }
        // The sight line over the far edge of the top meets the target's centre height this
        // far behind it (similar triangles, from the camera's horizontal distance to it).
        let far_edge_m = (o.cx - pose.x).hypot(o.cy - pose.y) + o.radius;
        let shadow_m = ((o.height - TARGET_CENTRE_Z).max(0.0) * far_edge_m / above_m).min(40.0);
        Some((2.0 * o.radius + shadow_m) / v + self.dwell_pause_s)
    }

    /// The share of perception's near-range chance of finding a visible target at `p` that
    /// is left from the camera at `pose`: 1 within the near slant range, 0 beyond the far
    /// one, linear between (1 everywhere without a range, where no distance is computed).
    pub fn seen_share(&self, pose: &UavPose, p: [f32; 3]) -> f32 {
        let Some((near, far)) = self.range_m else {
            return 1.0;
        };
        let slant_m =
            ((p[0] - pose.x).powi(2) + (p[1] - pose.y).powi(2) + (p[2] - pose.z).powi(2)).sqrt();
        if slant_m > near {
            ((far - slant_m) / (far - near)).clamp(0.0, 1.0)
        } else {
            1.0
        }
    }

    /// [`BeliefModel::seen_share`] where the thinning uses it (`range_use`), else 1.
    fn thinning_share(&self, pose: &UavPose, p: [f32; 3]) -> f32 {
        match self.range_use {
            BeliefRangeUse::Framing => 1.0,
            _ => self.seen_share(pose, p),
        }
    }

    /// [`BeliefModel::seen_share`] where the framing uses it (`range_use`), else 1.
    fn framing_share(&self, pose: &UavPose, p: [f32; 3]) -> f32 {
        match self.range_use {
            BeliefRangeUse::Thinning => 1.0,
            _ => self.seen_share(pose, p),
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Particle {
    x: f32,
    y: f32,
    heading: f32,
    speed: f32,
    /// Seconds it stands still before walking on.
    pause_s: f32,
    /// Distance walked along the cover path, metres; negative once it walks freely.
    cover_s: f32,
    /// The obstacle that hid it in the last frame that had it in the image (its index in
    /// the world's obstacles, plus one; 0: none), and for how long, seconds, it has.
    hid_by: u16,
    hid_s: f32,
    w: f32,
}

impl Particle {
    /// A particle that stayed behind obstacle `o` for longer than a walker does is a target
    /// that left it some time in that stay: it is put where such a walker is now, outside the
    /// obstacle along its heading (give or take half a radian), as far out as walking at
    /// `v_mps` for a random part of the stay takes it. The next frames judge it there.
    fn leave(&mut self, o: &shared_types::Obstacle, v_mps: f32, rng: &mut Rng) {
        let heading = self.heading + 0.5 * rng.normal();
        let out_m = o.radius + v_mps * self.hid_s * rng.unit();
        self.x = o.cx + out_m * heading.cos();
        self.y = o.cy + out_m * heading.sin();
        self.heading = (heading + PI).rem_euclid(TAU) - PI;
        self.pause_s = 0.0;
        self.cover_s = -1.0;
        self.hid_by = 0;
        self.hid_s = 0.0;
    }
}

/// Systematic resampling's draw: `count` picks from `p` by weight, at `first`, `first +
/// step`, ... along the weights' running sum; `pick(k, i)` is told that draw k took `p[i]`.
fn systematic_draw(
    p: &[Particle],
    count: usize,
    first: f32,
    step: f32,
    mut pick: impl FnMut(usize, usize),
) {
    let (mut u, mut acc, mut i) = (first, 0.0, 0);
    for k in 0..count {
        while i + 1 < p.len() && acc + p[i].w < u {
            acc += p[i].w;
            i += 1;
        }
        pick(k, i);
        u += step;
    }
}

/// A small deterministic generator (xorshift64*).
#[derive(Debug, Clone, Copy)]
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn next_u32(&mut self) -> u32 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        (x.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 32) as u32
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 / (1u32 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    /// Roughly normal with SD 1 (sum of four uniforms).
    fn normal(&mut self) -> f32 {
        (self.unit() + self.unit() + self.unit() + self.unit() - 2.0) * 1.732
    }
}

/// One particle as a diagnostic sees it ([`Belief::particles`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParticleView {
    pub x: f32,
    pub y: f32,
    pub w: f32,
    /// "paused", "cover" (walking along the known cover) or "free".
    pub state: &'static str,
    /// Where the belief's own model puts it from the camera: "out" of the image, "open" in
    /// it, or "hidden" in it by an obstacle.
    pub class: &'static str,
}

/// The belief over a hidden target's position.
#[derive(Debug, Clone)]
pub struct Belief {
    /// The particles; `n` of them are in use (no allocation after construction: a belief
    /// lives inside the plan and the stage, which decide a frame without allocating).
    p: [Particle; MAX_BELIEF_PARTICLES],
    n: usize,
    model: BeliefModel,
    cover: Option<CoverPath>,
    rng: Rng,
    /// Where the belief began and how long ago, seconds: every position within
    /// `MAX_SPEED_MPS` x that time of it is reachable.
    origin: P2,
    age_s: f32,
}

/// The fastest a target walks, m/s (the scenarios' 1.2 m/s and more).
const MAX_SPEED_MPS: f32 = 1.8;

impl Belief {
    /// Particles at `from` heading along `velocity` (any heading when it is unknown), on
    /// `cover` for part of them, already walked for `hidden_s` seconds.
    pub fn new(
        model: BeliefModel,
        from: P2,
        velocity: Option<P2>,
        cover: Option<CoverPath>,
        hidden_s: f32,
        seed: u64,
    ) -> Belief {
        let n = model.particles.clamp(1, MAX_BELIEF_PARTICLES);
        let mut rng = Rng::new(seed);
        let known = velocity.filter(|v| v.0.hypot(v.1) > 0.2);
        let mut p = [Particle::default(); MAX_BELIEF_PARTICLES];
        for (i, slot) in p.iter_mut().enumerate().take(n) {
            // A fifth walk off in any direction: the target may have turned since its
            // velocity was last estimated.
            let (heading, speed) = match known.filter(|_| i % 5 != 4) {
                Some(v) => (
                    v.1.atan2(v.0) + 0.35 * rng.normal(),
                    v.0.hypot(v.1) * rng.range(0.6, 1.3),
                ),
                None => (rng.range(-PI, PI), rng.range(0.4, 1.6)),
            };
            let on_cover = cover.is_some() && i % 5 < 2;
            *slot = Particle {
                x: from.0,
                y: from.1,
                heading,
                speed,
                pause_s: if rng.unit() < 0.25 {
                    rng.range(0.0, 3.0)
                } else {
                    0.0
                },
                cover_s: if on_cover { 0.0 } else { -1.0 },
                hid_by: 0,
                hid_s: 0.0,
                w: 1.0 / n as f32,
            };
        }
        let mut b = Belief {
            p,
            n,
            model,
            cover,
            rng,
            origin: from,
            age_s: 0.0,
        };
        // Walk them for the time the target has been hidden already, in tenths of a second.
        let mut t = hidden_s.clamp(0.0, 60.0);
        while t > 0.0 {
            let dt = t.min(0.1);
            b.walk(dt);
            t -= dt;
        }
        b
    }

    /// One frame's walk.
    pub fn predict(&mut self) {
        self.walk(self.model.frame_s);
    }

    fn walk(&mut self, dt: f32) {
        self.age_s += dt;
        let turn_p = (dt / self.model.turn_s.max(0.1)).min(1.0);
        for q in self.p[..self.n].iter_mut() {
            if q.pause_s > 0.0 {
                q.pause_s -= dt;
                continue;
            }
            if q.cover_s >= 0.0 {
                if let Some(c) = self.cover {
                    q.cover_s += q.speed * dt;
                    let len = c.length();
                    if q.cover_s < len {
                        let at = c.at(q.cover_s);
                        q.x = at.0;
                        q.y = at.1;
                        continue;
                    }
                    // Out at the far end: on along the last stretch.
                    let end = c.at(len);
                    let before = c.at((len - 1.0).max(0.0));
                    q.x = end.0;
                    q.y = end.1;
                    q.heading = (end.1 - before.1).atan2(end.0 - before.0);
                }
                q.cover_s = -1.0;
            }
            if self.rng.unit() < turn_p {
                let side = if self.rng.unit() < 0.5 { -1.0 } else { 1.0 };
                q.heading += side * self.rng.range(0.5, 1.6);
                if self.rng.unit() < 0.3 {
                    q.pause_s = self.rng.range(1.0, 3.0);
                }
            }
            q.heading = (q.heading + 0.02 * self.rng.normal() + PI).rem_euclid(TAU) - PI;
            q.x += q.speed * q.heading.cos() * dt;
            q.y += q.speed * q.heading.sin() * dt;
        }
    }

    /// What frame `raw` (perception's map, taken from `pose`) says: a particle in plain view
    /// where the map is empty around its block loses weight; one outside the world's bounds
    /// is dropped.
    pub fn observe(
        &mut self,
        pose: &UavPose,
        cam: &CameraIntrinsics,
        raw: &[f32; GRID_CELLS],
        world: Option<&WorldView>,
    ) {
        let (w_px, h_px) = ((2.0 * cam.cx) as u32, (2.0 * cam.cy) as u32);
        let camera = Camera::new(pose, cam);
        let detect = self.model.detect.clamp(0.0, 1.0);
        if self.model.inject {
            self.inject();
        }
        let mut total = 0.0;
        let model = self.model;
        let rng = &mut self.rng;
        for q in self.p[..self.n].iter_mut() {
            if let Some(wv) = world {
                let b = &wv.bounds;
                if q.x < b.x_min || q.x > b.x_max || q.y < b.y_min || q.y > b.y_max {
                    q.w = 0.0;
                    continue;
                }
            }
            let target = [q.x, q.y, TARGET_CENTRE_Z];
            if let Some((col, row)) = image_block(&camera, w_px, h_px, target) {
                match hider(pose, target, world, model.canopies) {
                    None => {
                        q.hid_by = 0;
                        q.hid_s = 0.0;
                        if empty_around(raw, col, row) {
                            // Far off, an empty map says less: the target may be too small
                            // to find.
                            q.w *= 1.0 - detect * model.thinning_share(pose, target);
                        }
                    }
                    Some(k) => {
                        let id = (k + 1).min(u16::MAX as usize) as u16;
                        if q.hid_by == id {
                            q.hid_s += model.frame_s;
                        } else {
                            q.hid_by = id;
                            q.hid_s = 0.0;
                        }
                        let obstacle = world.and_then(|w| w.obstacles().get(k));
                        if let (Some(v), Some(o)) = (model.dwell_mps, obstacle) {
                            if model.dwell_limit_s(pose, o).is_some_and(|l| q.hid_s > l) {
                                q.leave(o, v, rng);
                            }
                        }
                    }
                }
            }
            total += q.w;
        }
        if total.is_nan() || total <= 1e-30 {
            // Everything ruled out: the model was wrong somewhere; start from even weights.
            let even = 1.0 / self.n as f32;
            self.p[..self.n].iter_mut().for_each(|q| q.w = even);
        } else {
            self.p[..self.n].iter_mut().for_each(|q| q.w /= total);
        }
        let ess = 1.0 / self.p[..self.n].iter().map(|q| q.w * q.w).sum::<f32>();
        if ess < self.n as f32 / 2.0 {
            self.resample();
        }
    }

    /// One particle a frame anywhere the target could have walked to since the belief
    /// began: a place the cloud missed (a turn, a long pause) is not ruled out by the sample
    /// alone, only by frames that watched it.
    fn inject(&mut self) {
        let n = self.n;
        if n < 2 {
            return;
        }
        let i = (self.rng.next_u32() as usize) % n;
        let reach = (MAX_SPEED_MPS * self.age_s).min(60.0);
        let r = reach * self.rng.unit().sqrt();
        let a = self.rng.range(-PI, PI);
        self.p[i] = Particle {
            x: self.origin.0 + r * a.cos(),
            y: self.origin.1 + r * a.sin(),
            heading: self.rng.range(-PI, PI),
            speed: self.rng.range(0.4, 1.6),
            pause_s: 0.0,
            cover_s: -1.0,
            hid_by: 0,
            hid_s: 0.0,
            w: 1.0 / n as f32,
        };
    }

    /// Systematic resampling, with a little jitter so copies spread again.
    fn resample(&mut self) {
        let n = self.n;
        let step = 1.0 / n as f32;
        let first = self.rng.unit() * step;
        let mut drawn = [0usize; MAX_BELIEF_PARTICLES];
        systematic_draw(&self.p[..n], n, first, step, |k, i| drawn[k] = i);
        let mut out = [Particle::default(); MAX_BELIEF_PARTICLES];
        for (slot, &i) in out.iter_mut().zip(&drawn[..n]) {
            let mut q = self.p[i];
            if q.cover_s < 0.0 {
                q.x += 0.3 * self.rng.normal();
                q.y += 0.3 * self.rng.normal();
                q.heading += 0.15 * self.rng.normal();
            }
            q.w = step;
            *slot = q;
        }
        self.p = out;
    }

    /// Replaces `share` of the particles, spread evenly over the set, by particles drawn from
    /// `kept` by weight (systematically), and gives every particle an even weight: a belief
    /// begun at a sighting that also keeps what an older belief knew.
    pub fn merge_from(&mut self, kept: &Belief, share: f32) {
        let n = self.n;
        let take = ((n as f32 * share.clamp(0.0, 1.0)).round() as usize).min(n);
        if take == 0 || kept.n == 0 {
            return;
        }
        let total: f32 = kept.p[..kept.n].iter().map(|q| q.w).sum();
        if !(total.is_finite() && total > 0.0) {
            return;
        }
        let step = total / take as f32;
        // Draw k of `take` goes to slot k * n / take: spread over the n slots.
        systematic_draw(&kept.p[..kept.n], take, 0.5 * step, step, |k, j| {
            self.p[k * n / take] = kept.p[j];
        });
        let even = 1.0 / n as f32;
        self.p[..n].iter_mut().for_each(|q| q.w = even);
    }

    /// Every particle with its state, and its class as seen from `pose` (a diagnostic: the
    /// belief dump of the cognition stage, docs/cognition.md, "Looking at the beliefs").
    pub fn particles<'a>(
        &'a self,
        pose: &'a UavPose,
        cam: &'a CameraIntrinsics,
        world: Option<&'a WorldView>,
    ) -> impl Iterator<Item = ParticleView> + 'a {
        let (w_px, h_px) = ((2.0 * cam.cx) as u32, (2.0 * cam.cy) as u32);
        let camera = Camera::new(pose, cam);
        let canopies = self.model.canopies;
        self.p[..self.n].iter().map(move |q| {
            let target = [q.x, q.y, TARGET_CENTRE_Z];
            let in_image = image_block(&camera, w_px, h_px, target).is_some();
            let class = match (in_image, hider(pose, target, world, canopies)) {
                (false, _) => "out",
                (true, None) => "open",
                (true, Some(_)) => "hidden",
            };
            let state = if q.pause_s > 0.0 {
                "paused"
            } else if q.cover_s >= 0.0 {
                "cover"
            } else {
                "free"
            };
            ParticleView {
                x: q.x,
                y: q.y,
                w: q.w,
                state,
                class,
            }
        })
    }

    /// The belief's mass within `radius_m` of `at`.
    pub fn support(&self, at: P2, radius_m: f32) -> f32 {
        let r2 = radius_m * radius_m;
        self.p[..self.n]
            .iter()
            .filter(|q| (q.x - at.0).powi(2) + (q.y - at.1).powi(2) <= r2)
            .map(|q| q.w)
            .sum()
    }

    /// The root mean square distance of the particles from the mean, metres.
    pub fn spread(&self) -> f32 {
        let m = self.mean();
        let (mut v, mut s) = (0.0, 0.0);
        for q in &self.p[..self.n] {
            v += q.w * ((q.x - m.0).powi(2) + (q.y - m.1).powi(2));
            s += q.w;
        }
        if s > 0.0 {
            (v / s).sqrt()
        } else {
            0.0
        }
    }

    /// The weighted mean position.
    pub fn mean(&self) -> P2 {
        let (mut x, mut y, mut s) = (0.0, 0.0, 0.0);
        for q in &self.p[..self.n] {
            x += q.w * q.x;
            y += q.w * q.y;
            s += q.w;
        }
        if s > 0.0 {
            (x / s, y / s)
        } else {
            (0.0, 0.0)
        }
    }

    /// For each particle, whether a building hides it from `pose` (under its footprint, or its
    /// cylinder crossing the sight line). Without `trees`, trees do not count: their crowns
    /// leave the sight lines below them open, and the cylinder is the pessimistic model the
    /// belief is thinned by, not the one to choose views by. With `trees`
    /// (`rule_one.watch_belief_sightlines_trees`) a tree counts too, as the model has trees
    /// (canopy ball or cylinder).
    pub fn blocked_by(
        &self,
        pose: &UavPose,
        world: &WorldView,
        trees: bool,
        out: &mut [bool; MAX_BELIEF_PARTICLES],
    ) {
        let canopies = self.model.canopies;
        for (o, q) in out.iter_mut().zip(&self.p[..self.n]) {
            *o = hidden_by(
                pose,
                [q.x, q.y, TARGET_CENTRE_Z],
                Some(world),
                canopies,
                |ob| {
                    ob.kind == shared_types::obstacle_kind::BUILDING
                        || (trees && ob.kind == shared_types::obstacle_kind::TREE)
                },
            );
        }
    }

    /// How badly a UAV at `pose` frames the belief: the weighted mean over particles of the
    /// squared offset from the image centre (at most 0.5) for those in the image, and more,
    /// growing with the turn it would take to bring it in, for those out of it. With
    /// `blocked` ([`Belief::blocked_by`]), a particle in the image whose sight line
    /// a building blocks costs 0.55, as good as out of it (`rule_one.watch_belief_sightlines`).
    /// With a detection range (`BeliefModel::range_m`), one in the image costs more as its
    /// slant range passes the near range, and 0.55 beyond the far one.
    pub fn framing_cost(
        &self,
        pose: &UavPose,
        cam: &CameraIntrinsics,
        blocked: Option<&[bool; MAX_BELIEF_PARTICLES]>,
    ) -> f32 {
        let mut cost = 0.0;
        let camera = Camera::new(pose, cam);
        for (i, q) in self.p[..self.n].iter().enumerate() {
            let pixel = camera
                .world_to_pixel(&[q.x, q.y, TARGET_CENTRE_Z].into())
                .map(|q| (q.x, q.y));
            let c = match pixel {
                Some((u, v))
                    if u >= 0.0
                        && v >= 0.0
                        && u <= 2.0 * cam.cx
                        && v <= 2.0 * cam.cy
                        && blocked.is_some_and(|b| b[i]) =>
                {
                    0.55
                }
                Some((u, v)) if u >= 0.0 && v >= 0.0 && u <= 2.0 * cam.cx && v <= 2.0 * cam.cy => {
                    let du = (u - cam.cx) / (2.0 * cam.cx);
                    let dv = (v - cam.cy) / (2.0 * cam.cy);
                    let centred = (du * du + dv * dv).min(0.5);
                    // Beyond perception's range, as good as hidden: 0.55.
                    let seen = self.model.framing_share(pose, [q.x, q.y, TARGET_CENTRE_Z]);
                    seen * centred + (1.0 - seen) * 0.55
                }
                _ => {
                    let bearing = (q.y - pose.y).atan2(q.x - pose.x);
                    let off = (bearing - pose.yaw + PI).rem_euclid(TAU) - PI;
                    0.6 + 0.3 * off.abs()
                }
            };
            cost += q.w * c;
        }
        cost
    }
}

/// The block of the `w_px` x `h_px` image the point falls in, if it is in the image.
fn image_block(camera: &Camera, w_px: u32, h_px: u32, p: [f32; 3]) -> Option<(usize, usize)> {
    camera
        .world_to_pixel(&p.into())
        .and_then(|px| pixel_to_block(px.x, px.y, w_px, h_px))
}

/// The map is zero at (col, row) and its eight neighbours.
fn empty_around(raw: &[f32; GRID_CELLS], col: usize, row: usize) -> bool {
    let (c0, c1) = (col.saturating_sub(1), (col + 1).min(GRID - 1));
    let (r0, r1) = (row.saturating_sub(1), (row + 1).min(GRID - 1));
    (r0..=r1).all(|r| (c0..=c1).all(|c| raw[r * GRID + c].is_nan() || raw[r * GRID + c] <= 0.0))
}

/// The first of the world's obstacles (its index) that hides the point: the point is under
/// its footprint, or it stands between the point and the camera (boundary circles as
/// vertical cylinders of the obstacle's height; with `canopies` a tree as its canopy ball).
fn hider(pose: &UavPose, p: [f32; 3], world: Option<&WorldView>, canopies: bool) -> Option<usize> {
    let w = world?;
    w.obstacles()
        .iter()
        .position(|o| hides(pose, p, o, canopies))
}

/// Some obstacle for which `counts` holds hides the point ([`hides`]).
fn hidden_by(
    pose: &UavPose,
    p: [f32; 3],
    world: Option<&WorldView>,
    canopies: bool,
    counts: impl Fn(&shared_types::Obstacle) -> bool,
) -> bool {
    let Some(w) = world else {
        return false;
    };
    w.obstacles()
        .iter()
        .filter(|o| counts(o))
        .any(|o| hides(pose, p, o, canopies))
}

/// Obstacle `o` hides the point from the camera at `pose`: the point is under its footprint,
/// or its boundary circle's cylinder crosses the sight line below its top. With `canopies`, a
/// tree is the ball of its radius under its top (the simulator's canopy; its trunk hides
/// nothing) and hides the point where the sight line passes through it.
fn hides(pose: &UavPose, p: [f32; 3], o: &shared_types::Obstacle, canopies: bool) -> bool {
    let (ax, ay, az) = (pose.x, pose.y, pose.z);
    let (dx, dy, dz) = (p[0] - ax, p[1] - ay, p[2] - az);
    let len2 = dx * dx + dy * dy;
    if canopies && o.kind == shared_types::obstacle_kind::TREE {
        let (ox, oy, oz) = (o.cx - ax, o.cy - ay, o.height - o.radius - az);
        let l2 = len2 + dz * dz;
        let t = if l2 > 1e-9 {
            ((ox * dx + oy * dy + oz * dz) / l2).clamp(0.0, 1.0)
        } else {
            1.0
        };
        let (cx, cy, cz) = (t * dx - ox, t * dy - oy, t * dz - oz);
        return cx * cx + cy * cy + cz * cz <= o.radius * o.radius;
    }
    let (ox, oy) = (o.cx - ax, o.cy - ay);
    // Closest point of the sight line (in the plane) to the obstacle's centre.
    let t = if len2 > 1e-9 {
        ((ox * dx + oy * dy) / len2).clamp(0.0, 1.0)
    } else {
        1.0
    };
    let (cx, cy) = (ax + t * dx - o.cx, ay + t * dy - o.cy);
    if cx * cx + cy * cy > o.radius * o.radius {
        return false;
    }
    // Under the obstacle's top where the line passes it (the target's own spot: t = 1).
    az + t * dz <= o.height
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::geometry::intrinsics_for;
    use shared_types::Obstacle;

    /// Some obstacle hides the point ([`hider`]).
    fn hidden(pose: &UavPose, p: [f32; 3], world: Option<&WorldView>, canopies: bool) -> bool {
        hider(pose, p, world, canopies).is_some()
    }

    /// The tests' 200 m square world with `obstacles`, as cognition sees it.
    fn zeroed_world(obstacles: &[Obstacle]) -> WorldView {
        WorldView::from_map(&crate::tests::world(obstacles))
            .expect("valid world")
            .0
    }

    fn model(inject: bool) -> BeliefModel {
        BeliefModel {
            particles: MAX_BELIEF_PARTICLES,
            detect: 0.15,
            turn_s: 8.0,
            frame_s: 1.0 / 30.0,
            inject,
            range_m: None,
            range_use: BeliefRangeUse::Both,
            canopies: false,
            dwell_mps: None,
            dwell_pause_s: 4.0,
        }
    }

    /// A UAV 20 m up at the origin looking along +x at the ground around (17, 0).
    fn overhead() -> (UavPose, CameraIntrinsics) {
        let pose = UavPose {
            x: 0.0,
            y: 0.0,
            z: 20.0,
            yaw: 0.0,
        };
        (
            pose,
            intrinsics_for(480, 480, 50f32.to_radians(), 50f32.to_radians()),
        )
    }

    /// A tree at (17, 4), beside the ground around (17, 0) that `overhead` looks at.
    fn tree_beside() -> Obstacle {
        Obstacle {
            id: 1,
            kind: shared_types::obstacle_kind::TREE,
            cx: 17.0,
            cy: 4.0,
            radius: 3.0,
            height: 6.0,
        }
    }

    /// A tree of canopy radius 2.5 m with its top at 7.5 m, seen from 36 m up and 30 m to
    /// the west: as a cylinder it hides all the ground under its crown; as the canopy ball it
    /// is (its bottom 2.5 m up), the ground under the crown's near half is seen under the
    /// canopy, the far edge and the ground just behind it are not, and farther behind the
    /// sight line clears the top.
    #[test]
    fn a_tree_hides_as_its_canopy_does_not_as_a_cylinder_from_the_ground() {
        let tree = Obstacle {
            kind: shared_types::obstacle_kind::TREE,
            ..crate::tests::building(10.0, 0.0, 2.5, 7.5)
        };
        let world = zeroed_world(&[tree]);
        let pose = UavPose {
            x: -20.0,
            y: 0.0,
            z: 36.0,
            yaw: 0.0,
        };
        let at = |x: f32| [x, 0.0, TARGET_CENTRE_Z];
        for x in [8.0, 10.0] {
            assert!(hidden(&pose, at(x), Some(&world), false), "{x}");
            assert!(!hidden(&pose, at(x), Some(&world), true), "{x}");
        }
        for x in [12.0, 14.0] {
            assert!(hidden(&pose, at(x), Some(&world), true), "{x}");
        }
        assert!(!hidden(&pose, at(20.0), Some(&world), true));
        assert!(!hidden(&pose, at(20.0), Some(&world), false));
    }

    #[test]
    fn frames_of_empty_open_ground_rule_the_target_out_there_and_a_cover_in_view_keeps_it() {
        let (pose, cam) = overhead();
        // The target vanished at (17, 0) standing still; a tree at (17, 4) covers part of
        // the ground around it, everything else in view is open.
        let tree = tree_beside();
        let world = zeroed_world(&[tree]);
        let mut b = Belief::new(model(false), (17.0, 0.0), None, None, 1.0, 7);
        let open_before = b.support((17.0, -2.5), 1.5);
        let empty = [0.0f32; GRID_CELLS];
        for _ in 0..60 {
            b.predict();
            b.observe(&pose, &cam, &empty, Some(&world));
        }
        let open_after = b.support((17.0, -2.5), 1.5);
        let under_tree = b.support((tree.cx, tree.cy), tree.radius);
        assert!(
            open_before > 0.05,
            "the open ground began with mass {open_before}"
        );
        assert!(
            open_after < open_before / 4.0,
            "two seconds of empty open ground left {open_after} of {open_before}"
        );
        assert!(
            under_tree > 0.5,
            "what survives is under the tree: {under_tree}"
        );
    }

    #[test]
    fn the_dump_view_names_each_particle_as_the_belief_sees_it() {
        let (pose, cam) = overhead();
        let tree = tree_beside();
        let world = zeroed_world(&[tree]);
        let b = Belief::new(model(false), (tree.cx, tree.cy), None, None, 0.0, 7);
        let view: Vec<ParticleView> = b.particles(&pose, &cam, Some(&world)).collect();
        assert_eq!(view.len(), MAX_BELIEF_PARTICLES);
        let mass: f32 = view.iter().map(|q| q.w).sum();
        assert!((mass - 1.0).abs() < 1e-4, "{mass}");
        // Begun under the crown, in the image: every particle is hidden there.
        assert!(view.iter().all(|q| q.class == "hidden"), "{:?}", view[0]);
        // Behind the camera, out of the image.
        let away = Belief::new(model(false), (-30.0, 0.0), None, None, 0.0, 7);
        assert!(away
            .particles(&pose, &cam, Some(&world))
            .all(|q| q.class == "out" && ["free", "paused"].contains(&q.state)));
    }

    #[test]
    fn a_cover_holds_the_belief_only_as_long_as_a_walker_takes_to_cross_it_and_its_shadow() {
        let (pose, cam) = overhead();
        // The target vanished under the tree at (17, 4): seen from 20 m up at the origin, the
        // tree hides its crown's 6 m and about 7 m behind it, 17 s of a walker at 1 m/s with
        // the 4 s of pauses.
        let tree = tree_beside();
        let world = zeroed_world(&[tree]);
        let dwelling = BeliefModel {
            dwell_mps: Some(1.0),
            ..model(false)
        };
        let limit = dwelling
            .dwell_limit_s(&pose, &tree)
            .expect("the camera is above it");
        assert!((16.0..19.0).contains(&limit), "{limit}");
        let empty = [0.0f32; GRID_CELLS];
        let under_tree_after = |m: BeliefModel, frames: usize| {
            let mut b = Belief::new(m, (tree.cx, tree.cy), None, None, 0.5, 7);
            for _ in 0..frames {
                b.predict();
                b.observe(&pose, &cam, &empty, Some(&world));
            }
            b.support((tree.cx, tree.cy), tree.radius + 4.0)
        };
        // Before the cover's time is up the release changes nothing ...
        let (kept, released) = (
            under_tree_after(model(false), 300),
            under_tree_after(dwelling, 300),
        );
        assert!(kept > 0.3, "10 s in, the cover held {kept}");
        assert_eq!(kept, released, "the release began before the cover's time");
        // ... after it, what is left behind the tree goes to where the target may have gone.
        let (kept, released) = (
            under_tree_after(model(false), 900),
            under_tree_after(dwelling, 900),
        );
        assert!(
            released < kept / 3.0,
            "30 s in, the cover held {released} with the release and {kept} without"
        );
    }

    #[test]
    fn an_empty_map_rules_out_a_far_place_less_and_the_watch_counts_it_as_unseen_each_where_range_use_says(
    ) {
        // The same open ground watched from 20 m up (a slant of about 26 m) and from 50 m up
        // (about 53 m), with perception's range falling off from 30 m to 60 m.
        let (near_pose, cam) = overhead();
        let far_pose = UavPose {
            x: -20.0,
            z: 50.0,
            ..near_pose
        };
        // A tree beside it keeps what is under it either way (as in the test above).
        let world = zeroed_world(&[tree_beside()]);
        let ranged = BeliefModel {
            range_m: Some((30.0, 60.0)),
            ..model(false)
        };
        let empty = [0.0f32; GRID_CELLS];
        let watched = |pose: &UavPose| {
            let mut b = Belief::new(ranged, (17.0, 0.0), None, None, 1.0, 7);
            let before = b.support((17.0, -2.5), 1.5);
            assert!(before > 0.05, "the open ground began with {before}");
            for _ in 0..30 {
                b.predict();
                b.observe(pose, &cam, &empty, Some(&world));
            }
            b.support((17.0, -2.5), 1.5) / before
        };
        let (near_left, far_left) = (watched(&near_pose), watched(&far_pose));
        assert!(
            far_left > near_left * 3.0,
            "a second of empty frames left {far_left} of the far belief, {near_left} of the near"
        );
        // In the image from both, but beyond the far range it costs what a hidden one does.
        let b = Belief::new(ranged, (17.0, 0.0), None, None, 0.5, 5);
        let beyond = UavPose {
            x: -50.0,
            z: 40.0,
            ..near_pose
        };
        let cost = b.framing_cost(&beyond, &cam, None);
        assert!(
            (cost - 0.55).abs() < 0.02,
            "beyond the range the cost is {cost}"
        );
        let unranged = Belief::new(model(false), (17.0, 0.0), None, None, 0.5, 5);
        assert!(unranged.framing_cost(&beyond, &cam, None) < 0.3);
        // `range_use` splits the two: the range thins, or it frames, not both.
        let thinning_only = Belief::new(
            BeliefModel {
                range_use: BeliefRangeUse::Thinning,
                ..ranged
            },
            (17.0, 0.0),
            None,
            None,
            0.5,
            5,
        );
        assert_eq!(
            thinning_only.framing_cost(&beyond, &cam, None),
            unranged.framing_cost(&beyond, &cam, None)
        );
        let framing_only = BeliefModel {
            range_use: BeliefRangeUse::Framing,
            ..ranged
        };
        assert_eq!(
            framing_only.thinning_share(&far_pose, [17.0, -2.5, 1.0]),
            1.0
        );
        assert!(ranged.thinning_share(&far_pose, [17.0, -2.5, 1.0]) < 0.5);
        assert!(
            (Belief::new(framing_only, (17.0, 0.0), None, None, 0.5, 5)
                .framing_cost(&beyond, &cam, None)
                - 0.55)
                .abs()
                < 0.02
        );
    }

    #[test]
    fn a_peak_where_the_target_may_be_keeps_the_belief_there() {
        let (pose, cam) = overhead();
        let world = zeroed_world(&[]);
        let mut b = Belief::new(model(false), (17.0, 0.0), None, None, 1.0, 7);
        // Every block holds a peak: nothing in view is ruled out.
        let full = [0.9f32; GRID_CELLS];
        let before = b.support((17.0, 0.0), 2.0);
        for _ in 0..30 {
            b.predict();
            b.observe(&pose, &cam, &full, Some(&world));
        }
        let after = b.support((17.0, 0.0), 2.0);
        assert!(
            after > before * 0.5,
            "peaks everywhere rule nothing out: {after} of {before}"
        );
    }

    #[test]
    fn with_injection_a_reachable_place_the_cloud_missed_is_not_ruled_out_by_the_sample_alone() {
        // The cloud walks east, and nothing is watched for 10 s: the injected belief holds
        // more of the ground behind it, where the target may have turned back to.
        let (mut pose, cam) = overhead();
        pose.yaw = 0.0;
        let world = zeroed_world(&[]);
        let v = Some((1.2, 0.0));
        let mut plain = Belief::new(model(false), (17.0, 0.0), v, None, 0.1, 3);
        let mut injected = Belief::new(model(true), (17.0, 0.0), v, None, 0.1, 3);
        let empty = [0.0f32; GRID_CELLS];
        // Looking away (yaw pi): nothing is watched, only the sample moves.
        pose.yaw = PI;
        for _ in 0..300 {
            plain.predict();
            plain.observe(&pose, &cam, &empty, Some(&world));
            injected.predict();
            injected.observe(&pose, &cam, &empty, Some(&world));
        }
        // The ground behind where the cloud walks, within 10 m of a point 10 m behind the
        // start: reachable, never watched.
        let behind = (7.0, 0.0);
        let (with, without) = (injected.support(behind, 10.0), plain.support(behind, 10.0));
        assert!(with > without + 0.05, "injected {with}, plain {without}");
    }

    #[test]
    fn the_same_inputs_give_the_same_belief() {
        let (pose, cam) = overhead();
        let world = zeroed_world(&[]);
        let run = || {
            let mut b = Belief::new(model(true), (17.0, 0.0), Some((1.0, 0.5)), None, 1.0, 11);
            let empty = [0.0f32; GRID_CELLS];
            for _ in 0..90 {
                b.predict();
                b.observe(&pose, &cam, &empty, Some(&world));
            }
            (b.mean(), b.spread())
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn the_framing_cost_prefers_the_view_that_holds_the_belief() {
        let (pose, cam) = overhead();
        let b = Belief::new(model(false), (17.0, 0.0), None, None, 0.5, 5);
        let away = UavPose { yaw: PI, ..pose };
        assert!(b.framing_cost(&pose, &cam, None) < b.framing_cost(&away, &cam, None));
    }

    #[test]
    fn with_sight_lines_the_watch_prefers_the_view_an_obstacle_does_not_block() {
        let cam = intrinsics_for(480, 480, 50f32.to_radians(), 50f32.to_radians());
        let b = Belief::new(model(false), (17.0, 0.0), None, None, 0.5, 5);
        // Both 17 m from the belief at 10 m: one along x with a 20 m building between, one
        // along y with nothing in the way.
        let blocked = UavPose {
            x: 0.0,
            y: 0.0,
            z: 10.0,
            yaw: 0.0,
        };
        let clear = UavPose {
            x: 17.0,
            y: -17.0,
            z: 10.0,
            yaw: PI / 2.0,
        };
        let world = zeroed_world(&[crate::tests::building(8.0, 0.0, 3.0, 20.0)]);
        let cost = |pose: &UavPose, w: Option<&WorldView>| {
            let mut blocked = [false; MAX_BELIEF_PARTICLES];
            if let Some(w) = w {
                b.blocked_by(pose, w, false, &mut blocked);
            }
            b.framing_cost(pose, &cam, w.map(|_| &blocked))
        };
        assert!(
            cost(&blocked, Some(&world)) > cost(&clear, Some(&world)) + 0.1,
            "blocked {} clear {}",
            cost(&blocked, Some(&world)),
            cost(&clear, Some(&world))
        );
        assert_eq!(
            cost(&clear, Some(&world)),
            cost(&clear, None),
            "nothing hides it"
        );
        assert!(cost(&blocked, None) < cost(&blocked, Some(&world)));
    }
}
