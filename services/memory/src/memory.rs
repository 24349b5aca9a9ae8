//! The sequential memory and fake peak elimination (paper, Results, SCM and Fig. 2b; Fig. 6a).
//!
//! Per frame t (formulas and reasons in docs/memory.md):
//!
//! 1. Peak cognition of S_t^raw gives the queries q_i = (v_i, u_i) (value, grid position) and
//!    their ground points g_i.
//! 2. Every history entry k (real age a_k = frame_t - frame_k >= 1) offers its peaks as keys,
//!    projected into the current view: g_kj -> u^_kj, with values v_kj.
//! 3. Attention of q_i over the keys of entry k, with a null key ("nothing there"):
//!    e_ikj = -|u_i - u^_kj|^2 / (2 sigma_d^2) - (v_i - v_kj)^2 / (2 sigma_v^2),
//!    e_null = -r_null^2 / (2 sigma_d^2),
//!    r_ik = sum_j softmax_{j + null}(e_ikj) v_kj   (the null key has value 0).
//! 4. Temporal fusion by real age: R_i = sum_k gamma^{a_k} r_ik / sum_{n=1..K} gamma^n, and the
//!    evidence of q_i: E_i = eta v_i + (1 - eta) R_i.
//! 5. Tracks (world positions) continue with the nearest query in the current view; the
//!    cumulative similarity is the decayed sum C <- lambda^{dt} C + (1 - lambda) E, the
//!    persistence its slow counterpart P <- mu^{dt} P + (1 - mu) E.
//! 6. S_t = reweight(S_t^raw, alpha + (g - alpha) * support), with
//!    support(b) = max_T rho_T exp(-|b - u^_T|^2 / (2 sigma_s^2)),
//!    rho_T = min(1, C_T / max(M_T, v_min)) * (P_T / P_max)^kappa: the consistency (M_T the
//!    decayed maximum of the track's raw values, M <- max(lambda^{dt} M, v)) times the
//!    dominance (persistence relative to the most persistent track). `reweight` scales a value
//!    by a factor <= 1 and scales its odds by a factor > 1 (no clip at 1, so enhanced blocks
//!    keep their order).

use crate::config::{ConfigError, MemoryConfig};
use crate::peaks::peak_cognition;
use crate::projection::{GeometryError, View};
use shared_types::ring::Ring;
use shared_types::{
    FusedState, Header, Landmark, PeakSet, SimilarityMap, TrackedPeak, UavPose, GRID, GRID_CELLS,
    HISTORY, MAX_PEAKS,
};

/// Tracks the memory follows internally; the `MAX_PEAKS` with the highest cumulative
/// similarity are published.
pub const TRACK_CAPACITY: usize = 2 * MAX_PEAKS;

/// A track as [`SequentialMemory::tracks`] reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackInfo {
    pub id: u32,
    /// World position (x, y on the ground plane), metres.
    pub world: [f32; 2],
    /// Cumulative similarity C.
    pub cumulative: f32,
    /// Persistence P.
    pub persistence: f32,
}

/// Why the history was cleared.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetReason {
    /// `header.run_id` changed.
    NewRun,
    /// `header.episode` changed.
    NewEpisode,
    /// The frame id did not increase (went backwards, or repeated).
    FrameIdNotIncreasing,
    /// The gap in frame ids exceeded `max_gap_frames`.
    GapTooLong,
}

/// What one update did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateStats {
    /// Set when this update cleared the history first.
    pub reset: Option<ResetReason>,
    /// Frames missing between the previous map and this one (0 without a gap).
    pub gap_frames: u64,
    /// Map values that were not finite or outside [0, 1] and were replaced (0 or clamped).
    pub guarded_values: u32,
    /// Raw peaks whose ray misses the ground (not tracked, no support).
    pub unprojected_peaks: u32,
    /// History entries after the update, current included.
    pub history_len: u32,
    /// Tracks followed after the update (all of them, not only the published ones).
    pub n_tracks: u32,
    /// The landmark was (re)recorded by this update.
    pub landmark_updated: bool,
}

/// Counters over the memory's lifetime.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MemoryStats {
    pub updates: u64,
    pub resets: u64,
    pub resets_new_run: u64,
    pub resets_new_episode: u64,
    pub resets_frame_id: u64,
    pub resets_gap_too_long: u64,
    /// Updates that followed a gap in frame ids, and the frames missing in total.
    pub gaps: u64,
    pub gap_frames: u64,
    pub guarded_values: u64,
    pub unprojected_peaks: u64,
    /// Maps whose pose or camera could not be used (passed through, not stored).
    pub invalid_geometry: u64,
}

/// Why an update could not fuse.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum MemoryError {
    /// The map's pose or camera cannot be projected. `out` still holds a safe state: the
    /// (guarded) raw map as fused map, its peaks, `history_len` = 0, the current tracks and
    /// landmark. The map is not stored; the next map sees a gap of real age.
    #[error("map not fused: {0}")]
    InvalidGeometry(#[from] GeometryError),
}

#[derive(Debug, Clone, Copy)]
struct HistoryEntry {
    map: [f32; GRID_CELLS],
    peaks: PeakSet,
    ground: [[f32; 2]; MAX_PEAKS],
    grounded: [bool; MAX_PEAKS],
    view: View,
    frame_id: u64,
}

impl HistoryEntry {
    fn empty() -> HistoryEntry {
        HistoryEntry {
            map: [0.0; GRID_CELLS],
            peaks: PeakSet::default(),
            ground: [[0.0; 2]; MAX_PEAKS],
            grounded: [false; MAX_PEAKS],
            view: View::default(),
            frame_id: 0,
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Track {
    id: u32,
    born_frame: u64,
    world: [f32; 2],
    cumulative: f32,
    /// Decayed maximum of the raw values of the peaks that continued the track.
    peak_value: f32,
    /// Persistence P: the slowly decaying sum of the track's evidence.
    persistence: f32,
    /// Frames since a peak last continued the track.
    missed: u64,
    /// Position in the current view, if in front of the camera.
    grid: Option<[f32; 2]>,
}

/// The SCM: peak cognition, sequential memory of k + 1 = `HISTORY` steps and fake peak
/// elimination. Allocation-free per update: everything is preallocated here.
#[derive(Debug, Clone)]
pub struct SequentialMemory {
    cfg: MemoryConfig,
    /// The last `HISTORY` entries; `get(0)` is the newest.
    history: Ring<HistoryEntry>,
    tracks: [Track; TRACK_CAPACITY],
    n_tracks: usize,
    next_track_id: u32,
    landmark: Landmark,
    last: Option<(u64, u32, u64)>,
    /// The history does not reach back to the episode's start (`FusedState::history_restarted`).
    history_restarted: bool,
    stats: MemoryStats,
    // Scratch of one update.
    current: HistoryEntry,
    key_grid: [[Option<[f32; 2]>; MAX_PEAKS]; HISTORY],
    evidence: [f32; MAX_PEAKS],
    query_track: [bool; MAX_PEAKS],
}

impl SequentialMemory {
    /// A memory with an empty history, after checking `cfg`.
    pub fn new(cfg: MemoryConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(SequentialMemory {
            cfg,
            history: Ring::new(HISTORY, HistoryEntry::empty()),
            tracks: [Track::default(); TRACK_CAPACITY],
            n_tracks: 0,
            next_track_id: 1,
            landmark: Landmark::default(),
            last: None,
            history_restarted: false,
            stats: MemoryStats::default(),
            current: HistoryEntry::empty(),
            key_grid: [[None; MAX_PEAKS]; HISTORY],
            evidence: [0.0; MAX_PEAKS],
            query_track: [false; MAX_PEAKS],
        })
    }

    pub fn config(&self) -> &MemoryConfig {
        &self.cfg
    }

    /// Counters since the memory was created.
    pub fn stats(&self) -> &MemoryStats {
        &self.stats
    }

    /// Entries in the history (current included once an update has run).
    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    /// The raw peaks (m_t of S_t^raw) of the last fused update and the FPE evidence E_i of
    /// each, in the same order (0 for a peak whose ray misses the ground).
    pub fn evidence(&self) -> (&PeakSet, &[f32; MAX_PEAKS]) {
        (&self.current.peaks, &self.evidence)
    }

    /// The tracks followed now (all of them, unordered): id, world position, cumulative
    /// similarity C and persistence P. For evaluation and diagnostics.
    pub fn tracks(&self) -> impl Iterator<Item = TrackInfo> + '_ {
        self.tracks[..self.n_tracks].iter().map(|t| TrackInfo {
            id: t.id,
            world: t.world,
            cumulative: t.cumulative,
            persistence: t.persistence,
        })
    }

    /// The landmark of the current episode.
    pub fn landmark(&self) -> &Landmark {
        &self.landmark
    }

    /// Clears history, tracks and (unless the episode goes on) the landmark.
    fn reset(&mut self, reason: ResetReason) {
        self.history.clear();
        self.n_tracks = 0;
        if reason != ResetReason::GapTooLong {
            self.landmark = Landmark::default();
        }
        let s = &mut self.stats;
        s.resets += 1;
        match reason {
            ResetReason::NewRun => s.resets_new_run += 1,
            ResetReason::NewEpisode => s.resets_new_episode += 1,
            ResetReason::FrameIdNotIncreasing => s.resets_frame_id += 1,
            ResetReason::GapTooLong => s.resets_gap_too_long += 1,
        }
    }

    /// Run / episode / frame id bookkeeping: decides whether to reset and counts gaps.
    fn sequence_check(&mut self, h: &Header, st: &mut UpdateStats) -> Option<ResetReason> {
        let (run, episode, frame) = self.last?;
        if h.run_id != run {
            return Some(ResetReason::NewRun);
        }
        if h.episode != episode {
            return Some(ResetReason::NewEpisode);
        }
        if h.frame_id <= frame {
            return Some(ResetReason::FrameIdNotIncreasing);
        }
        let gap = h.frame_id - frame - 1;
        if gap > 0 {
            st.gap_frames = gap;
            self.stats.gaps += 1;
            self.stats.gap_frames += gap;
            if gap > self.cfg.max_gap_frames {
                return Some(ResetReason::GapTooLong);
            }
        }
        None
    }

    /// Fuses `map` into the memory and writes the whole fused state into `out` (every field;
    /// `out` may hold anything before). The header is copied from the map; a stage publishing
    /// with `Output::publish_derived` sets it again with its trace stamp.
    pub fn update(
        &mut self,
        map: &SimilarityMap,
        out: &mut FusedState,
    ) -> Result<UpdateStats, MemoryError> {
        let mut st = UpdateStats::default();
        self.stats.updates += 1;
        out.header = Header::derived_from(&map.header);
        out.pose = map.pose;
        out.camera = map.camera;
        out.passthrough = 0;
        // Guard the raw map: NaN/inf -> 0, outside [0, 1] -> clamped.
        for (dst, &v) in out.raw.iter_mut().zip(map.values.iter()) {
            let g = if v.is_finite() {
                v.clamp(0.0, 1.0)
            } else {
                0.0
            };
            if g != v {
                st.guarded_values += 1;
            }
            *dst = g;
        }
        self.stats.guarded_values += st.guarded_values as u64;

        let first_of_run = self.last.is_none();
        let reset = self.sequence_check(&map.header, &mut st);
        if let Some(reason) = reset {
            self.reset(reason);
            st.reset = Some(reason);
        }
        // Whether the history reaches back to the episode's start: a memory that begins (a
        // fresh process, a new episode) more than a tolerated gap into the episode was
        // restarted, and a reset inside the episode lost what came before.
        match reset {
            None if !first_of_run => {}
            None | Some(ResetReason::NewRun) | Some(ResetReason::NewEpisode) => {
                self.history_restarted = map.header.frame_id > self.cfg.max_gap_frames;
            }
            Some(ResetReason::FrameIdNotIncreasing) | Some(ResetReason::GapTooLong) => {
                self.history_restarted = true;
            }
        }
        out.history_restarted = self.history_restarted as u32;
        self.last = Some((map.header.run_id, map.header.episode, map.header.frame_id));

        if self.cfg.passthrough {
            self.fill_without_history(out);
            // No history is kept, so none can be lost.
            out.history_restarted = 0;
            out.passthrough = 1;
            return Ok(st);
        }
        let view = match View::new(&map.pose, &map.camera, &self.cfg) {
            Ok(v) => v,
            Err(e) => {
                self.stats.invalid_geometry += 1;
                self.fill_without_history(out);
                self.write_tracked(out);
                out.landmark = self.landmark;
                return Err(MemoryError::InvalidGeometry(e));
            }
        };
        let frame = map.header.frame_id;
        let gz = self.cfg.ground_z;

        // 1. Peak cognition of S_t^raw: the queries and their ground points.
        let cur = &mut self.current;
        cur.map = out.raw;
        peak_cognition(&cur.map, &self.cfg.peaks, &mut cur.peaks);
        cur.view = view;
        cur.frame_id = frame;
        for j in 0..MAX_PEAKS {
            cur.grounded[j] = false;
            if j < cur.peaks.n as usize {
                let p = cur.peaks.peaks[j];
                if let Some(g) = view.grid_to_ground(p.x, p.y, gz) {
                    cur.ground[j] = g;
                    cur.grounded[j] = true;
                } else {
                    st.unprojected_peaks += 1;
                }
            }
        }
        self.stats.unprojected_peaks += st.unprojected_peaks as u64;

        // 2.-4. Attention of the queries over the projected history, fused by real age.
        let had_history = !self.history.is_empty();
        self.fake_peak_elimination(&view, frame);

        // 5. Tracks and their cumulative similarity.
        let step = self
            .history
            .get(0)
            .map_or(1, |e| frame.saturating_sub(e.frame_id).max(1));
        self.update_tracks(&view, frame, step);

        // 6. The fused map S_t.
        if had_history {
            self.fuse_map(out);
        } else {
            out.fused = out.raw;
        }
        peak_cognition(&out.fused, &self.cfg.peaks, &mut out.peaks);

        // The current step joins the memory; publish s_h, p_h, m_h newest first.
        self.history.push(self.current);
        for k in 0..HISTORY {
            match self.history.get(k) {
                Some(e) => {
                    out.history_maps[k] = e.map;
                    out.history_poses[k] = *e.view.pose();
                    out.history_peaks[k] = e.peaks;
                }
                None => {
                    out.history_maps[k] = [0.0; GRID_CELLS];
                    out.history_poses[k] = UavPose::default();
                    out.history_peaks[k] = PeakSet::default();
                }
            }
        }
        out.history_len = self.history.len() as u32;

        self.write_tracked(out);
        st.landmark_updated = self.update_landmark(&map.pose, frame);
        out.landmark = self.landmark;
        st.history_len = out.history_len;
        st.n_tracks = self.n_tracks as u32;
        Ok(st)
    }

    /// fused = raw, peaks of raw, no history, no tracks, no landmark (passthrough, and the
    /// safe state of a map that cannot be projected).
    fn fill_without_history(&self, out: &mut FusedState) {
        out.fused = out.raw;
        peak_cognition(&out.raw, &self.cfg.peaks, &mut out.peaks);
        out.history_len = 0;
        out.history_maps = [[0.0; GRID_CELLS]; HISTORY];
        out.history_poses = [UavPose::default(); HISTORY];
        out.history_peaks = [PeakSet::default(); HISTORY];
        out.n_tracked = 0;
        out.tracked = [TrackedPeak::default(); MAX_PEAKS];
        out.landmark = Landmark::default();
    }

    /// Evidence E_i of every current peak (steps 2-4 of the module doc).
    fn fake_peak_elimination(&mut self, view: &View, frame: u64) {
        let cfg = &self.cfg;
        let gz = cfg.ground_z;
        let hist_len = self.history.len();
        // Keys: history peaks projected into the current view.
        for k in 0..HISTORY {
            for j in 0..MAX_PEAKS {
                self.key_grid[k][j] = match self.history.get(k) {
                    Some(e) if j < e.peaks.n as usize && e.grounded[j] => {
                        view.ground_to_grid(e.ground[j], gz)
                    }
                    _ => None,
                };
            }
        }
        let inv_d = 1.0 / (2.0 * cfg.match_sigma_blocks * cfg.match_sigma_blocks);
        let inv_v = 1.0 / (2.0 * cfg.value_sigma * cfg.value_sigma);
        let null_w = (-cfg.null_distance_blocks * cfg.null_distance_blocks * inv_d).exp();
        let gamma = cfg.recency_decay;
        // Normaliser with the nominal ages 1..K: without a gap the age weights sum to 1, after
        // a gap the stale history counts for less.
        let mut z = 0.0f32;
        let mut w = gamma;
        for _ in 0..hist_len {
            z += w;
            w *= gamma;
        }
        let cur = &self.current;
        for i in 0..MAX_PEAKS {
            self.evidence[i] = 0.0;
            if i >= cur.peaks.n as usize || !cur.grounded[i] {
                continue;
            }
            let q = cur.peaks.peaks[i];
            let mut fused = 0.0f32;
            for k in 0..hist_len {
                let Some(e) = self.history.get(k) else {
                    continue;
                };
                let age = frame.saturating_sub(e.frame_id).max(1);
                let w_k = gamma.powf(age as f32);
                let mut denom = null_w;
                let mut acc = 0.0f32;
                for j in 0..(e.peaks.n as usize).min(MAX_PEAKS) {
                    let Some(u) = self.key_grid[k][j] else {
                        continue;
                    };
                    let key = e.peaks.peaks[j];
                    let (dx, dy, dv) = (q.x - u[0], q.y - u[1], q.value - key.value);
                    let a = (-(dx * dx + dy * dy) * inv_d - dv * dv * inv_v).exp();
                    denom += a;
                    acc += a * key.value;
                }
                fused += w_k * acc / denom;
            }
            let retrieved = if z > 0.0 { fused / z } else { 0.0 };
            self.evidence[i] =
                cfg.novelty_weight * q.value + (1.0 - cfg.novelty_weight) * retrieved;
        }
    }

    /// Continues, decays, drops and creates tracks (step 5).
    fn update_tracks(&mut self, view: &View, frame: u64, step: u64) {
        let cfg = self.cfg;
        let gz = cfg.ground_z;
        let decay = cfg.cumulative_decay.powf(step as f32);
        let p_decay = cfg.persistence_decay.powf(step as f32);
        let n = self.n_tracks;
        for t in &mut self.tracks[..n] {
            t.grid = view.ground_to_grid(t.world, gz);
        }
        // Strongest tracks choose first: the nearest free query within the gate.
        let mut order = [0usize; TRACK_CAPACITY];
        sort_by_cumulative(&self.tracks[..n], &mut order);
        self.query_track = [false; MAX_PEAKS];
        let cur = &self.current;
        let gate2 = cfg.track_gate_blocks * cfg.track_gate_blocks;
        let mut matched = [None::<usize>; TRACK_CAPACITY];
        for &ti in &order[..n] {
            let Some(g) = self.tracks[ti].grid else {
                continue;
            };
            let mut best: Option<(usize, f32)> = None;
            for i in 0..(cur.peaks.n as usize).min(MAX_PEAKS) {
                if self.query_track[i] || !cur.grounded[i] {
                    continue;
                }
                let p = cur.peaks.peaks[i];
                let d2 = (p.x - g[0]).powi(2) + (p.y - g[1]).powi(2);
                if d2 <= gate2 && best.is_none_or(|(_, b)| d2 < b) {
                    best = Some((i, d2));
                }
            }
            if let Some((i, _)) = best {
                self.query_track[i] = true;
                matched[ti] = Some(i);
            }
        }
        for (ti, t) in self.tracks[..n].iter_mut().enumerate() {
            t.cumulative *= decay;
            t.persistence *= p_decay;
            match matched[ti] {
                Some(i) => {
                    let p = cur.peaks.peaks[i];
                    t.cumulative += (1.0 - cfg.cumulative_decay) * self.evidence[i];
                    t.persistence += (1.0 - cfg.persistence_decay) * self.evidence[i];
                    t.world = cur.ground[i];
                    t.peak_value = (t.peak_value * decay).max(p.value);
                    t.missed = 0;
                    t.grid = Some([p.x, p.y]);
                }
                None => {
                    t.missed += step;
                    t.peak_value *= decay;
                }
            }
        }
        // Drop faded and long-missed tracks.
        let mut kept = 0;
        for ti in 0..n {
            let t = self.tracks[ti];
            if t.cumulative >= cfg.track_min_cumulative && t.missed <= cfg.track_max_missed as u64 {
                self.tracks[kept] = t;
                kept += 1;
            }
        }
        self.n_tracks = kept;
        // New tracks for the peaks no track continued.
        for i in 0..(cur.peaks.n as usize).min(MAX_PEAKS) {
            if self.query_track[i] || !cur.grounded[i] {
                continue;
            }
            let p = cur.peaks.peaks[i];
            let track = Track {
                id: self.next_track_id,
                born_frame: frame,
                world: cur.ground[i],
                cumulative: (1.0 - cfg.cumulative_decay) * self.evidence[i],
                peak_value: p.value,
                persistence: (1.0 - cfg.persistence_decay) * self.evidence[i],
                missed: 0,
                grid: Some([p.x, p.y]),
            };
            let slot = if self.n_tracks < TRACK_CAPACITY {
                self.n_tracks += 1;
                Some(self.n_tracks - 1)
            } else {
                // Full: replace the weakest track if the newcomer is stronger.
                let mut weakest = 0;
                for (ti, t) in self.tracks.iter().enumerate() {
                    if t.cumulative < self.tracks[weakest].cumulative {
                        weakest = ti;
                    }
                }
                (self.tracks[weakest].cumulative < track.cumulative).then_some(weakest)
            };
            if let Some(s) = slot {
                self.tracks[s] = track;
                self.next_track_id = self.next_track_id.wrapping_add(1).max(1);
            }
        }
    }

    /// S_t = clip(raw * (alpha + (g - alpha) * support), 0, 1) (step 6).
    fn fuse_map(&self, out: &mut FusedState) {
        let cfg = &self.cfg;
        let inv_s = 1.0 / (2.0 * cfg.support_sigma_blocks * cfg.support_sigma_blocks);
        let reach2 = 9.0 * cfg.support_sigma_blocks * cfg.support_sigma_blocks;
        let floor_v = cfg.peaks.min_value.max(1e-3);
        let mut sources = [([0.0f32; 2], 0.0f32); TRACK_CAPACITY];
        let mut n_src = 0;
        let p_max = self.p_max();
        for t in &self.tracks[..self.n_tracks] {
            if let Some(g) = t.grid {
                let consistency = (t.cumulative / t.peak_value.max(floor_v)).clamp(0.0, 1.0);
                let rho = consistency * self.dominance(t, p_max);
                if rho > 0.0 {
                    sources[n_src] = (g, rho);
                    n_src += 1;
                }
            }
        }
        let (alpha, gain) = (cfg.suppression_floor, cfg.enhancement_gain);
        for row in 0..GRID {
            let by = row as f32 + 0.5;
            for col in 0..GRID {
                let bx = col as f32 + 0.5;
                let mut support = 0.0f32;
                for &(g, rho) in &sources[..n_src] {
                    let d2 = (bx - g[0]).powi(2) + (by - g[1]).powi(2);
                    if d2 <= reach2 {
                        support = support.max(rho * (-d2 * inv_s).exp());
                    }
                }
                let idx = row * GRID + col;
                out.fused[idx] = reweight(out.raw[idx], alpha + (gain - alpha) * support);
            }
        }
    }

    /// P_max, the persistence of the most persistent track (0 without tracks).
    fn p_max(&self) -> f32 {
        self.tracks[..self.n_tracks]
            .iter()
            .fold(0.0f32, |m, t| m.max(t.persistence))
    }

    /// The dominance factor (P_T / P_max)^kappa of step 6; 1 when kappa is 0 (the term off).
    fn dominance(&self, t: &Track, p_max: f32) -> f32 {
        let kappa = self.cfg.dominance_exponent;
        if kappa > 0.0 && p_max > 0.0 {
            (t.persistence / p_max).clamp(0.0, 1.0).powf(kappa)
        } else {
            1.0
        }
    }

    /// The `MAX_PEAKS` tracks with the highest cumulative similarity, strongest first.
    fn write_tracked(&self, out: &mut FusedState) {
        let n = self.n_tracks;
        let mut order = [0usize; TRACK_CAPACITY];
        sort_by_cumulative(&self.tracks[..n], &mut order);
        let frame = self.last.map_or(0, |l| l.2);
        out.tracked = [TrackedPeak::default(); MAX_PEAKS];
        let shown = n.min(MAX_PEAKS);
        let p_max = self.p_max();
        for (slot, &ti) in out.tracked.iter_mut().zip(order[..shown].iter()) {
            let t = &self.tracks[ti];
            *slot = TrackedPeak {
                id: t.id,
                age: (frame.saturating_sub(t.born_frame) + 1).min(u32::MAX as u64) as u32,
                world_x: t.world[0],
                world_y: t.world[1],
                cumulative: t.cumulative,
                dominance: self.dominance(t, p_max),
            };
        }
        out.n_tracked = shown as u32;
    }

    /// Records the landmark when the dominant track is seen now, confident and unambiguous.
    fn update_landmark(&mut self, pose: &UavPose, frame: u64) -> bool {
        let n = self.n_tracks;
        let Some(dom) = (0..n).max_by(|&a, &b| {
            self.tracks[a]
                .cumulative
                .total_cmp(&self.tracks[b].cumulative)
        }) else {
            return false;
        };
        let d = self.tracks[dom];
        if d.missed != 0 || d.cumulative < self.cfg.landmark_min_confidence {
            return false;
        }
        let gate2 = self.cfg.track_gate_blocks * self.cfg.track_gate_blocks;
        let mut runner_up = 0.0f32;
        for (ti, t) in self.tracks[..n].iter().enumerate() {
            let near = match (t.grid, d.grid) {
                (Some(a), Some(b)) => (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) <= gate2,
                _ => false,
            };
            if ti != dom && !near {
                runner_up = runner_up.max(t.cumulative);
            }
        }
        if d.cumulative - runner_up < self.cfg.landmark_min_margin {
            return false;
        }
        self.landmark = Landmark {
            valid: 1,
            confidence: d.cumulative,
            x: d.world[0],
            y: d.world[1],
            uav: *pose,
            frame_id: frame,
        };
        true
    }
}

/// A raw value `r` in [0, 1] reweighted by the factor `f` >= 0: scaled (`r * f`) when `f` <= 1;
/// when `f` > 1 its odds r / (1 - r) are scaled instead, so an enhanced value approaches 1
/// without reaching it and equally enhanced blocks keep the order of their raw values (a clip
/// at 1 would tie every enhanced block above 1 / f).
fn reweight(r: f32, f: f32) -> f32 {
    if f <= 1.0 {
        (r * f).clamp(0.0, 1.0)
    } else {
        (r * f / (1.0 + (f - 1.0) * r)).clamp(0.0, 1.0)
    }
}

/// Indices of `tracks` by cumulative similarity, highest first (insertion sort, no allocation).
fn sort_by_cumulative(tracks: &[Track], order: &mut [usize; TRACK_CAPACITY]) {
    let n = tracks.len().min(TRACK_CAPACITY);
    for i in 0..n {
        order[i] = i;
        let mut j = i;
        while j > 0 && tracks[order[j - 1]].cumulative < tracks[order[j]].cumulative {
            order.swap(j - 1, j);
            j -= 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::reweight;

    #[test]
    fn reweighting_keeps_the_order_of_enhanced_values_near_one() {
        // A clip at 1 would tie these (0.97 * 1.2 and 0.92 * 1.2 are both above 1).
        let (a, b) = (reweight(0.97, 1.2), reweight(0.92, 1.2));
        assert!(a > b && a < 1.0 && b > 0.92, "{a} {b}");
        // Suppression scales; the factor 1 is the identity; 0 and 1 stay put.
        assert!((reweight(0.9, 0.3) - 0.27).abs() < 1e-6);
        assert_eq!(reweight(0.6, 1.0), 0.6);
        assert_eq!(reweight(0.0, 1.2), 0.0);
        assert_eq!(reweight(1.0, 1.2), 1.0);
        // Monotone in the factor across 1.
        assert!(
            reweight(0.8, 0.99) < reweight(0.8, 1.0) && reweight(0.8, 1.0) < reweight(0.8, 1.01)
        );
    }
}
