//! ACM, the anomaly cognition module (paper, Results, "Framework of cognitive embodied
//! learning"; Methods, COF: the categorisation of s_t into s_n, s_ocl and s_int).
//!
//! The paper's criteria, with the sums of M over a window t..t+n:
//! - s_n: some peak i dominates every peak j, sum_t^{t+n} M^i >= sum_t^{t+n} M^j, and M != 0;
//! - s_ocl: M(s_t) = 0 (here: the raw map all zero for `occlusion_window_frames`, the paper's
//!   "complete obstruction ... for more than 10 s");
//! - s_int: no peak dominates. Taken literally, some peak always has the largest sum, so
//!   "dominates" needs a margin: the leader dominates when the runner-up's windowed sum is
//!   below `intense_similarity_ratio` times the leader's and below it by `dominance_margin`
//!   (as a window mean). Interference also needs a contest: at least two peaks in the window.
//!
//! Peaks are the memory's tracked peaks (stable ids, cumulative similarity, weighted by the
//! memory's dominance factor with `weight_by_dominance`); without tracked peaks (memory in
//! passthrough, EL(EA)) the ranked peaks of m_t stand in, keyed by rank.

use crate::config::AcmConfig;
use shared_types::ring::Ring;
use shared_types::{anomaly, FusedState, GRID, MAX_PEAKS};

/// The ACM's classification of one state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AnomalyClass {
    /// s_n, a measurable normal state.
    #[default]
    Normal,
    /// s_ocl.
    ProlongedOcclusion,
    /// s_int.
    IntenseInterference,
}

impl AnomalyClass {
    /// The wire value of `Decision::anomaly`.
    pub fn wire(self) -> u8 {
        match self {
            AnomalyClass::Normal => anomaly::NONE,
            AnomalyClass::ProlongedOcclusion => anomaly::PROLONGED_OCCLUSION,
            AnomalyClass::IntenseInterference => anomaly::INTENSE_INTERFERENCE,
        }
    }

    pub fn is_anomalous(self) -> bool {
        self != AnomalyClass::Normal
    }
}

/// Ids given to ranked peaks when the memory tracks none (rank 0 is `RANK_ID_BASE`).
pub const RANK_ID_BASE: u32 = 0xFFFF_FF00;

/// One peak of one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Candidate {
    id: u32,
    value: f32,
}

/// The strongest peak of the current frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leader {
    pub id: u32,
    /// Its cumulative similarity this frame.
    pub cumulative: f32,
    /// World position, when it is a tracked peak.
    pub world: Option<(f32, f32)>,
}

/// Where cognition expects the target this frame (`AcmConfig::target_gate_m`): only a
/// tracked peak within `radius` metres of (x, y) can be the target.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TargetGate {
    pub x: f32,
    pub y: f32,
    pub radius: f32,
    /// Track ids inside the circle that still cannot be the target: the search belief has
    /// ruled out where they are (`AcmConfig::target_gate_belief_particles`).
    pub excluded: [u32; MAX_PEAKS],
    pub n_excluded: usize,
}

impl TargetGate {
    /// The circle of `radius` metres around (x, y), nothing excluded.
    pub fn circle(x: f32, y: f32, radius: f32) -> Self {
        TargetGate {
            x,
            y,
            radius,
            ..TargetGate::default()
        }
    }

    /// Track `id` is ruled out as the target (up to `MAX_PEAKS` ids).
    pub fn exclude(&mut self, id: u32) {
        if self.n_excluded < MAX_PEAKS {
            self.excluded[self.n_excluded] = id;
            self.n_excluded += 1;
        }
    }

    /// Track `id` was ruled out.
    pub fn excludes(&self, id: u32) -> bool {
        self.excluded[..self.n_excluded.min(MAX_PEAKS)].contains(&id)
    }

    /// (x, y) lies inside the gate.
    pub fn holds(&self, (x, y): (f32, f32)) -> bool {
        (x - self.x).hypot(y - self.y) <= self.radius
    }
}

/// What the ACM concluded about one frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AcmFrame {
    pub class: AnomalyClass,
    /// The raw map S_t^raw is all zero this frame.
    pub map_zero: bool,
    /// Length of the current run of all-zero maps, frames (0 when the map is not zero).
    pub zero_run_frames: u64,
    /// The window holds `interference_window_frames` frames.
    pub window_full: bool,
    /// At least two peaks appear in the window (a lone peak is never interference: there is
    /// no distractor to confuse it with).
    pub window_contested: bool,
    /// One peak dominates the window sums.
    pub window_dominant: bool,
    /// One peak dominates this frame alone.
    pub instant_dominant: bool,
    /// This frame's strongest peak.
    pub leader: Option<Leader>,
    /// This frame's strongest peak inside the target gate; without a gate, the leader.
    pub target: Option<Leader>,
    /// The leader is the target (always, without a gate, when there is a leader).
    pub target_leads: bool,
    /// Length of the current run of frames without the target: an all-zero map, or (with a
    /// gate) no peak inside the gate. 0 when the target is seen.
    pub absent_run_frames: u64,
    /// Frames of that run whose map was not zero: peaks were in view, none of them the
    /// target (look-alikes the gate refused). 0 when the target is seen.
    pub absent_run_seen_frames: u64,
    /// Window means of the leader and the runner-up.
    pub window_leader_mean: f32,
    pub window_runner_up_mean: f32,
    /// Cumulative similarity, this frame, of the peak that last dominated (0 if it is gone).
    pub locked_cumulative: f32,
    /// Frame the current anomalous condition began (first zero map, first non-dominated
    /// window), when one is in progress.
    pub onset_frame: Option<u64>,
    /// Values that were NaN or infinite and were ignored.
    pub guarded: u32,
}

impl AcmFrame {
    /// The target is seen this frame as the AEM's recovery test reads it: the state normal,
    /// the map non-zero, one peak dominating, and the target (the gate's peak) leading.
    pub fn target_seen(&self) -> bool {
        self.class == AnomalyClass::Normal
            && !self.map_zero
            && self.instant_dominant
            && self.target_leads
    }
}

/// The anomaly cognition module: windows over the maps and the tracked peaks.
#[derive(Debug, Clone)]
pub struct Acm {
    cfg: AcmConfig,
    /// Candidates of the last `interference_window_frames` frames, each with its count.
    window: Ring<([Candidate; MAX_PEAKS], u8)>,
    /// Running window sums per id: (id, sum, frames present). Sized at construction.
    sums: Vec<(u32, f64, u32)>,
    zero_run_start: Option<u64>,
    nondominant_start: Option<u64>,
    absent_start: Option<u64>,
    /// Frames of the current absent run with a non-zero map (`AcmFrame::absent_run_seen_frames`).
    absent_seen: u64,
    /// First frame of the current run in which the identity check alone rejected the peak
    /// inside the gate.
    identity_reject_start: Option<u64>,
    locked: Option<u32>,
    /// Track ids seen beside the confidently tracked target this episode (at most
    /// `MAX_DISTRACTORS`; `AcmConfig::distractor_separation_m`).
    distractors: Vec<u32>,
    /// Tracks the gate refused on the frames before this one: (id, frames in a row, last
    /// frame) (`AcmConfig::distractor_refused_frames`).
    refused: Vec<(u32, u32, u64)>,
    /// Where each known distractor was last seen: (id, x, y, frame)
    /// (`AcmConfig::distractor_refused_frames`).
    distractor_seen: Vec<(u32, f32, f32, u64)>,
    /// Running identity means per track id (`AcmConfig::identity_mean_frames`).
    identity_means: Vec<IdentityMean>,
}

/// How many known distractor ids an episode remembers; later ones are not added.
const MAX_DISTRACTORS: usize = 64;

/// A track younger than this, frames, that appears within `DISTRACTOR_RENUMBER_M` of where a
/// known distractor was seen at most this many frames before, is that distractor renumbered
/// (`AcmConfig::distractor_refused_frames`).
const DISTRACTOR_RENUMBER_FRAMES: u64 = 60;
const DISTRACTOR_RENUMBER_M: f32 = 2.0;

/// How many tracks keep a running identity mean; the stalest is replaced past it.
const MAX_IDENTITY_MEANS: usize = 32;

/// A track's running mean of the fused map at its block, below the identity altitude: the
/// plain mean of its first N frames, then an exponential mean with horizon N.
#[derive(Debug, Clone, Copy, PartialEq)]
struct IdentityMean {
    id: u32,
    mean: f32,
    frames: u32,
    last_frame: u64,
}

impl IdentityMean {
    fn update(&mut self, value: f32, horizon: u32, frame: u64) {
        self.frames = self.frames.saturating_add(1);
        let n = self.frames.min(horizon.max(1)) as f32;
        self.mean += (value - self.mean) / n;
        self.last_frame = frame;
    }
}

/// The fused map's largest value at the image block where the ground point `world` appears,
/// and its eight neighbours; `None` when the point is outside the image.
fn fused_near(f: &FusedState, (x, y): (f32, f32)) -> Option<f32> {
    let (w, h) = (
        (2.0 * f.camera.cx).round() as u32,
        (2.0 * f.camera.cy).round() as u32,
    );
    let (u, v) = shared_types::geometry::world_to_pixel(&f.pose, &f.camera, [x, y, 0.0])?;
    let (bx, by) = shared_types::geometry::pixel_to_block(u, v, w, h)?;
    let mut best = None::<f32>;
    for dy in -1i32..=1 {
        for dx in -1i32..=1 {
            let (cx, cy) = (bx as i32 + dx, by as i32 + dy);
            if (0..GRID as i32).contains(&cx) && (0..GRID as i32).contains(&cy) {
                let v = f.fused[cy as usize * GRID + cx as usize];
                if v.is_finite() {
                    best = Some(best.map_or(v, |b: f32| b.max(v)));
                }
            }
        }
    }
    best
}

/// Whether the leader dominates the runner-up (0 when there is none).
fn dominates(cfg: &AcmConfig, leader: f32, runner_up: f32) -> bool {
    runner_up < cfg.intense_similarity_ratio * leader && leader - runner_up >= cfg.dominance_margin
}

impl Acm {
    /// A module with empty windows. `cfg` must have been validated.
    pub fn new(cfg: AcmConfig) -> Self {
        let n = cfg.interference_window_frames.max(1) as usize;
        Acm {
            window: Ring::new(n, ([Candidate::default(); MAX_PEAKS], 0)),
            sums: Vec::with_capacity(n * MAX_PEAKS),
            zero_run_start: None,
            nondominant_start: None,
            absent_start: None,
            absent_seen: 0,
            identity_reject_start: None,
            locked: None,
            distractors: Vec::with_capacity(MAX_DISTRACTORS),
            refused: Vec::with_capacity(MAX_PEAKS),
            distractor_seen: Vec::with_capacity(MAX_DISTRACTORS),
            identity_means: Vec::with_capacity(MAX_IDENTITY_MEANS),
            cfg,
        }
    }

    /// Forgets everything (new episode).
    pub fn reset(&mut self) {
        self.window.clear();
        self.sums.clear();
        self.zero_run_start = None;
        self.nondominant_start = None;
        self.absent_start = None;
        self.absent_seen = 0;
        self.identity_reject_start = None;
        self.locked = None;
        self.distractors.clear();
        self.refused.clear();
        self.distractor_seen.clear();
        self.identity_means.clear();
    }

    /// Folds this frame's value at each tracked candidate's block into its running mean
    /// (`AcmConfig::identity_mean_frames`); a track gone for longer than the horizon starts
    /// afresh.
    fn update_identity_means(
        &mut self,
        f: &FusedState,
        cands: &[Candidate],
        worlds: &[(f32, f32)],
        frame: u64,
    ) {
        let horizon = self.cfg.identity_mean_frames;
        let means = &mut self.identity_means;
        means.retain(|m| frame.saturating_sub(m.last_frame) <= horizon as u64);
        for (c, &w) in cands.iter().zip(worlds) {
            let Some(value) = fused_near(f, w) else {
                continue;
            };
            match means.iter_mut().find(|m| m.id == c.id) {
                Some(m) => m.update(value, horizon, frame),
                None => {
                    let fresh = IdentityMean {
                        id: c.id,
                        mean: value,
                        frames: 1,
                        last_frame: frame,
                    };
                    if means.len() < MAX_IDENTITY_MEANS {
                        means.push(fresh);
                    } else if let Some(stalest) = means.iter_mut().min_by_key(|m| m.last_frame) {
                        *stalest = fresh;
                    }
                }
            }
        }
    }

    /// Track ids this episode remembers as distractors: seen beside the confidently tracked
    /// target, or refused by the gate on `distractor_refused_frames` frames in a row.
    pub fn known_distractors(&self) -> &[u32] {
        &self.distractors
    }

    /// The id of the peak that last dominated the window, if any in this episode.
    pub fn locked_id(&self) -> Option<u32> {
        self.locked
    }

    fn add_sum(&mut self, id: u32, value: f32) {
        if let Some(e) = self.sums.iter_mut().find(|e| e.0 == id) {
            e.1 += value as f64;
            e.2 += 1;
        } else {
            // Capacity is window * MAX_PEAKS, the most distinct ids a full window can hold.
            self.sums.push((id, value as f64, 1));
        }
    }

    fn remove_sum(&mut self, id: u32, value: f32) {
        if let Some(i) = self.sums.iter().position(|e| e.0 == id) {
            let e = &mut self.sums[i];
            e.1 -= value as f64;
            e.2 = e.2.saturating_sub(1);
            if e.2 == 0 {
                self.sums.swap_remove(i);
            }
        }
    }

    /// Classifies the state of one fused frame and advances the windows (no target gate:
    /// the paper's criteria alone).
    pub fn observe(&mut self, f: &FusedState, frame_id: u64) -> AcmFrame {
        self.observe_gated(f, frame_id, None)
    }

    /// As [`Acm::observe`], with the target expected inside `gate`: a map whose peaks all lie
    /// outside it counts towards prolonged occlusion like an all-zero map, and only the
    /// target's window can lock.
    pub fn observe_gated(
        &mut self,
        f: &FusedState,
        frame_id: u64,
        gate: Option<TargetGate>,
    ) -> AcmFrame {
        let cfg = &self.cfg;
        let mut out = AcmFrame::default();

        // M(s_t) = 0 on the raw map S_t^raw (the ACM's input, paper Fig. 2a).
        let mut map_zero = true;
        for &v in f.raw.iter() {
            if !v.is_finite() {
                out.guarded += 1;
            } else if v > cfg.zero_epsilon {
                map_zero = false;
            }
        }
        out.map_zero = map_zero;

        // This frame's candidates: tracked peaks, or the ranked peaks of m_t without tracking.
        let mut cands = [Candidate::default(); MAX_PEAKS];
        let mut worlds = [(0.0f32, 0.0f32); MAX_PEAKS];
        let mut n = 0usize;
        let n_tracked = f.n_tracked as usize;
        if n_tracked > MAX_PEAKS {
            out.guarded += 1;
        }
        if n_tracked > 0 {
            for tp in &f.tracked[..n_tracked.min(MAX_PEAKS)] {
                if !(tp.cumulative.is_finite() && tp.world_x.is_finite() && tp.world_y.is_finite())
                {
                    out.guarded += 1;
                    continue;
                }
                let value = if cfg.weight_by_dominance {
                    if !tp.dominance.is_finite() {
                        out.guarded += 1;
                        continue;
                    }
                    tp.cumulative * tp.dominance.clamp(0.0, 1.0)
                } else {
                    tp.cumulative
                };
                if value < cfg.min_peak_cumulative || cands[..n].iter().any(|c| c.id == tp.id) {
                    continue;
                }
                cands[n] = Candidate { id: tp.id, value };
                worlds[n] = (tp.world_x, tp.world_y);
                n += 1;
            }
        } else {
            let np = (f.peaks.n as usize).min(MAX_PEAKS);
            for (rank, p) in f.peaks.peaks[..np].iter().enumerate() {
                if !p.value.is_finite() {
                    out.guarded += 1;
                    continue;
                }
                if p.value < cfg.min_peak_cumulative {
                    continue;
                }
                cands[n] = Candidate {
                    id: RANK_ID_BASE + rank as u32,
                    value: p.value,
                };
                n += 1;
            }
        }

        // The frame's leader and runner-up.
        let (mut top, mut second) = (None::<usize>, 0.0f32);
        for (i, c) in cands[..n].iter().enumerate() {
            match top {
                Some(t) if cands[t].value >= c.value => second = second.max(c.value),
                Some(t) => {
                    second = second.max(cands[t].value);
                    top = Some(i);
                }
                None => top = Some(i),
            }
        }
        out.leader = top.map(|t| Leader {
            id: cands[t].id,
            cumulative: cands[t].value,
            world: (n_tracked > 0).then_some(worlds[t]),
        });
        // The target: the strongest candidate inside the gate (tracked peaks only: ranked
        // peaks have no world position, so without tracking the gate does not apply).
        let gate = gate.filter(|_| n_tracked > 0);
        // Identity by similarity (tracked peaks only): low enough, the target scores above
        // what else leads at its block of the fused map.
        let identity = (cfg.identity_min_similarity > 0.0
            && n_tracked > 0
            && f.pose.z < cfg.identity_max_altitude_m)
            .then_some(cfg.identity_min_similarity);
        let running_mean = identity.is_some() && cfg.identity_mean_frames > 0;
        if running_mean {
            self.update_identity_means(f, &cands[..n], &worlds[..n], frame_id);
        } else {
            self.identity_means.clear();
        }
        let cfg = &self.cfg;
        let means = &self.identity_means;
        let looks_like_target = |i: usize| {
            identity.is_none_or(|min| {
                let value = if running_mean {
                    means.iter().find(|m| m.id == cands[i].id).map(|m| m.mean)
                } else {
                    fused_near(f, worlds[i])
                };
                value.is_some_and(|v| v >= min)
            })
        };
        // Known distractors (tracked peaks only): never the target. A memory whose history
        // restarted numbers its tracks anew, so the ids it had are forgotten.
        if f.history_restarted != 0 {
            self.distractors.clear();
            self.refused.clear();
            self.distractor_seen.clear();
        }
        if gate.is_some() && cfg.distractor_refused_frames > 0 {
            // The memory numbers a track anew when its peak fades for a moment: a young track
            // where a known distractor was just lost is that distractor.
            for i in 0..n {
                let id = cands[i].id;
                let (x, y) = worlds[i];
                if self.distractors.contains(&id) {
                    match self.distractor_seen.iter().position(|d| d.0 == id) {
                        Some(k) => self.distractor_seen[k] = (id, x, y, frame_id),
                        None if self.distractor_seen.len() < MAX_DISTRACTORS => {
                            self.distractor_seen.push((id, x, y, frame_id))
                        }
                        None => {}
                    }
                    continue;
                }
                let young = f.tracked[..n_tracked.min(MAX_PEAKS)]
                    .iter()
                    .find(|t| t.id == id)
                    .is_some_and(|t| (t.age as u64) < DISTRACTOR_RENUMBER_FRAMES);
                let renumbered = young
                    && self.distractor_seen.iter().any(|d| {
                        d.3 < frame_id
                            && frame_id - d.3 <= DISTRACTOR_RENUMBER_FRAMES
                            && (d.1 - x).hypot(d.2 - y) <= DISTRACTOR_RENUMBER_M
                    });
                if renumbered && self.distractors.len() < MAX_DISTRACTORS {
                    self.distractors.push(id);
                }
            }
        }
        let distractors = &self.distractors;
        let pick = |identity_checked: bool| match gate {
            Some(g) => (0..n)
                .filter(|&i| {
                    g.holds(worlds[i])
                        && !g.excludes(cands[i].id)
                        && !distractors.contains(&cands[i].id)
                        && (!identity_checked || looks_like_target(i))
                })
                .max_by(|&i, &j| cands[i].value.total_cmp(&cands[j].value)),
            None => top.filter(|&t| !identity_checked || looks_like_target(t)),
        };
        let mut target = pick(true);
        // A peak that fails the identity check only for a moment is still taken for the
        // target: the target's own block dips below the level now and then (its 5th
        // percentile is 0.89 at 12 m).
        if identity.is_some() && target.is_none() {
            match pick(false) {
                Some(unchecked) => {
                    let start = *self.identity_reject_start.get_or_insert(frame_id);
                    if frame_id.saturating_sub(start) + 1 < cfg.identity_window_frames as u64 {
                        target = Some(unchecked);
                    }
                }
                None => self.identity_reject_start = None,
            }
        } else {
            self.identity_reject_start = None;
        }
        out.target = target.map(|t| Leader {
            id: cands[t].id,
            cumulative: cands[t].value,
            world: (n_tracked > 0).then_some(worlds[t]),
        });
        out.target_leads = top.is_some() && target.map(|t| cands[t].id) == top.map(|t| cands[t].id);
        // Candidates are already above min_peak_cumulative.
        out.instant_dominant = top.is_some_and(|t| dominates(cfg, cands[t].value, second));
        // A track the gate refuses frame after frame is something else, whatever the gate
        // holds later.
        if let Some(g) = gate.filter(|_| cfg.distractor_refused_frames > 0) {
            self.refused.retain(|r| r.2 + 1 == frame_id);
            for i in 0..n {
                let id = cands[i].id;
                if self.distractors.contains(&id) {
                    continue;
                }
                let at = self.refused.iter().position(|r| r.0 == id);
                if g.holds(worlds[i]) && !g.excludes(id) {
                    if let Some(k) = at {
                        self.refused.swap_remove(k);
                    }
                    continue;
                }
                let k = match at {
                    Some(k) => {
                        self.refused[k].1 += 1;
                        self.refused[k].2 = frame_id;
                        k
                    }
                    None if self.refused.len() < MAX_PEAKS => {
                        self.refused.push((id, 1, frame_id));
                        self.refused.len() - 1
                    }
                    None => continue,
                };
                if self.refused[k].1 >= cfg.distractor_refused_frames
                    && self.distractors.len() < MAX_DISTRACTORS
                {
                    self.distractors.push(id);
                    self.refused.swap_remove(k);
                }
            }
        }
        // The target confidently tracked (inside the gate, leading, dominating the frame):
        // every other track far enough from it is something else.
        if let Some(t) = target.filter(|_| {
            cfg.distractor_separation_m > 0.0
                && gate.is_some()
                && out.target_leads
                && out.instant_dominant
        }) {
            let (tx, ty) = worlds[t];
            for i in (0..n).filter(|&i| i != t) {
                let far = (worlds[i].0 - tx).hypot(worlds[i].1 - ty) >= cfg.distractor_separation_m;
                let id = cands[i].id;
                if far
                    && !self.distractors.contains(&id)
                    && self.distractors.len() < MAX_DISTRACTORS
                {
                    self.distractors.push(id);
                }
            }
        }
        out.locked_cumulative = self
            .locked
            .and_then(|id| cands[..n].iter().find(|c| c.id == id))
            .map_or(0.0, |c| c.value);

        // Slide the window: evict the oldest frame, add this one (sum_t^{t+n} M^i per peak).
        if let Some((old, old_n)) = self.window.push((cands, n as u8)) {
            for c in &old[..old_n as usize] {
                self.remove_sum(c.id, c.value);
            }
        }
        for c in &cands[..n] {
            self.add_sum(c.id, c.value);
        }
        let cfg = &self.cfg;

        let (mut lead_id, mut lead_sum, mut runner_sum) = (None::<u32>, 0.0f64, 0.0f64);
        let contested = self.sums.len() >= 2;
        for &(id, sum, _) in &self.sums {
            if lead_id.is_none() || sum > lead_sum {
                if lead_id.is_some() {
                    runner_sum = runner_sum.max(lead_sum);
                }
                lead_id = Some(id);
                lead_sum = sum;
            } else {
                runner_sum = runner_sum.max(sum);
            }
        }
        let frames = self.window.len().max(1) as f64;
        out.window_leader_mean = (lead_sum / frames) as f32;
        out.window_runner_up_mean = (runner_sum / frames) as f32;
        out.window_full = self.window.is_full();
        out.window_contested = contested;
        out.window_dominant =
            lead_id.is_some() && dominates(cfg, out.window_leader_mean, out.window_runner_up_mean);

        // Prolonged occlusion: the run of all-zero maps.
        if map_zero {
            let start = *self.zero_run_start.get_or_insert(frame_id);
            out.zero_run_frames = frame_id.saturating_sub(start) + 1;
        } else {
            self.zero_run_start = None;
        }

        // The run of frames without the target (an all-zero map is one of them).
        let absent = map_zero || (gate.is_some() && target.is_none());
        if absent {
            let start = *self.absent_start.get_or_insert(frame_id);
            out.absent_run_frames = frame_id.saturating_sub(start) + 1;
            if !map_zero {
                self.absent_seen += 1;
            }
            out.absent_run_seen_frames = self.absent_seen;
        } else {
            self.absent_start = None;
            self.absent_seen = 0;
        }
        let target_id = target.map(|t| cands[t].id);
        let may_lock = gate.is_none() || (lead_id.is_some() && lead_id == target_id);

        if !map_zero && out.window_full {
            if out.window_dominant && may_lock {
                self.locked = lead_id;
                self.nondominant_start = None;
            } else if contested {
                self.nondominant_start.get_or_insert(frame_id);
            }
        }

        out.class = if out.absent_run_frames >= cfg.occlusion_window_frames as u64 {
            out.onset_frame = self.absent_start;
            AnomalyClass::ProlongedOcclusion
        } else if !map_zero
            && out.window_full
            && contested
            && !out.window_dominant
            && (self.locked.is_some() || !cfg.interference_requires_lock)
            && !(cfg.interference_requires_lead_change
                && self.locked.is_some()
                && lead_id == self.locked)
        {
            out.onset_frame = self.nondominant_start;
            AnomalyClass::IntenseInterference
        } else {
            AnomalyClass::Normal
        };
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::geometry::{intrinsics_for, pixel_to_ground};
    use shared_types::{Message, TrackedPeak, UavPose};

    /// One tracked peak at the ground point under the image centre, the fused map `value` at
    /// its block, the UAV at `altitude`.
    fn frame_with_peak(value: f32, altitude: f32) -> (Box<FusedState>, (f32, f32)) {
        let mut f = FusedState::boxed_zeroed();
        f.pose = UavPose {
            x: 0.0,
            y: 0.0,
            z: altitude,
            yaw: 0.0,
        };
        f.camera = intrinsics_for(480, 480, 1.2, 0.6);
        let at = pixel_to_ground(&f.pose, &f.camera, 240.0, 240.0, 0.0).expect("ground in view");
        f.fused[7 * GRID + 7] = value;
        f.raw[7 * GRID + 7] = value;
        f.n_tracked = 1;
        f.tracked[0] = TrackedPeak {
            id: 1,
            age: 10,
            world_x: at.0,
            world_y: at.1,
            cumulative: 0.9,
            dominance: 1.0,
        };
        (f, at)
    }

    #[test]
    fn a_peak_is_rejected_by_identity_only_after_failing_it_for_the_window() {
        let cfg = AcmConfig {
            identity_min_similarity: 0.93,
            identity_window_frames: 3,
            ..AcmConfig::default()
        };
        let mut acm = Acm::new(cfg);
        let (low, at) = frame_with_peak(0.88, 12.0);
        let (high, _) = frame_with_peak(0.97, 12.0);
        let gate = Some(TargetGate::circle(at.0, at.1, 3.0));
        let targets: Vec<bool> = [&low, &low, &high, &low, &low, &low, &low]
            .iter()
            .enumerate()
            .map(|(k, f)| acm.observe_gated(f, k as u64, gate).target.is_some())
            .collect();
        // Two low frames pass, a high one resets the run, then the third low in a row fails.
        assert_eq!(targets, [true, true, true, true, true, false, false]);
    }

    #[test]
    fn with_a_running_mean_a_flickering_look_alike_fails_identity_and_the_targets_dips_do_not() {
        let cfg = AcmConfig {
            identity_min_similarity: 0.93,
            identity_mean_frames: 4,
            ..AcmConfig::default()
        };
        let run = |values: &[f32], altitude: f32| -> Vec<bool> {
            let mut acm = Acm::new(cfg.clone());
            values
                .iter()
                .enumerate()
                .map(|(k, &v)| {
                    let (f, at) = frame_with_peak(v, altitude);
                    let gate = TargetGate::circle(at.0, at.1, 3.0);
                    acm.observe_gated(&f, k as u64, Some(gate)).target.is_some()
                })
                .collect()
        };
        // A look-alike flickering around the level: one frame above it is not enough.
        assert_eq!(
            run(&[0.95, 0.88, 0.94, 0.87, 0.94, 0.88], 12.0),
            [true, false, false, false, false, false]
        );
        // The target's own dips below the level leave its mean above it.
        assert_eq!(run(&[0.97, 0.98, 0.89, 0.97, 0.90, 0.98], 12.0), [true; 6]);
        // Above the identity altitude there is no check, and no mean is kept.
        assert_eq!(run(&[0.80, 0.80, 0.80], 20.0), [true; 3]);
    }

    #[test]
    fn below_the_identity_level_a_peak_in_the_gate_is_not_the_target_at_cruise_altitude_only() {
        let cfg = AcmConfig {
            identity_min_similarity: 0.93,
            ..AcmConfig::default()
        };
        let target_of = |value: f32, altitude: f32| {
            let (f, at) = frame_with_peak(value, altitude);
            let gate = TargetGate::circle(at.0, at.1, 3.0);
            Acm::new(cfg.clone())
                .observe_gated(&f, 0, Some(gate))
                .target
        };
        assert!(target_of(0.97, 12.0).is_some(), "the target's level");
        assert!(
            target_of(0.88, 12.0).is_none(),
            "a look-alike's level at 12 m"
        );
        assert!(
            target_of(0.88, 20.0).is_some(),
            "from 14 m up similarity does not tell them apart: the check is off"
        );
        let off = Acm::new(AcmConfig::default())
            .observe_gated(&frame_with_peak(0.88, 12.0).0, 0, None)
            .target;
        assert!(off.is_some(), "off by default");
    }
}
