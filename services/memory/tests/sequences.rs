//! Behaviour of the SCM on synthetic sequences: a UAV moving with known poses over a ground
//! plane, a persistent true target, transient distractors and noise.

use cel_memory::synthetic::{
    add_blob, add_transient, generate, without_motion, SceneConfig, SyntheticFrame,
};
use cel_memory::{
    evaluate_sequence, peak_cognition, EvalConfig, MemoryConfig, MemoryError, ResetReason,
    SequenceMetrics, SequentialMemory,
};
use shared_types::{FusedState, Message, PeakSet, SimilarityMap, GRID_CELLS, HISTORY};

const SEEDS: u64 = 5;

fn metrics(scene: impl Fn(u64) -> SceneConfig, mem: &MemoryConfig) -> SequenceMetrics {
    let mut total = SequenceMetrics::default();
    for seed in 0..SEEDS {
        let frames = generate(&scene(seed));
        let m = evaluate_sequence(
            mem,
            &EvalConfig::default(),
            frames.iter().map(|f| (&f.map, Some(f.target))),
        )
        .expect("valid config");
        assert_eq!(m.memory_errors, 0);
        total.add(&m);
    }
    total
}

fn new_memory() -> SequentialMemory {
    SequentialMemory::new(MemoryConfig::default()).expect("default config is valid")
}

fn fused() -> Box<FusedState> {
    Box::new(FusedState::zeroed())
}

#[test]
fn fused_arg_max_is_the_true_target_far_more_often_than_raw_under_interference() {
    let m = metrics(SceneConfig::interference, &MemoryConfig::default());
    assert!(m.scored_frames > 0);
    let (raw, fused) = (m.raw_hit_share(), m.fused_hit_share());
    assert!(
        fused >= raw + 0.3,
        "raw {raw:.3} vs fused {fused:.3}: the memory must clearly beat the raw map"
    );
}

#[test]
fn fused_maps_have_fewer_pseudo_peaks_than_raw_under_interference() {
    let m = metrics(SceneConfig::interference, &MemoryConfig::default());
    assert!(m.raw_pseudo_peaks > 0, "the sequence must have distractors");
    assert!(
        2 * m.fused_pseudo_peaks < m.raw_pseudo_peaks,
        "raw {} vs fused {}",
        m.raw_pseudo_peaks,
        m.fused_pseudo_peaks
    );
}

#[test]
fn fused_does_not_lose_to_raw_on_a_clean_sequence() {
    let m = metrics(SceneConfig::clean, &MemoryConfig::default());
    assert!(m.fused_hits >= m.raw_hits, "{m:?}");
    assert!(m.fused_pseudo_peaks <= m.raw_pseudo_peaks, "{m:?}");
}

#[test]
fn projecting_the_history_with_the_poses_beats_ignoring_the_uav_motion() {
    let mem = MemoryConfig::default();
    let with_poses = metrics(SceneConfig::fast_motion, &mem);
    // The same maps, every one claiming the first pose: no motion compensation possible.
    let mut withheld = SequenceMetrics::default();
    for seed in 0..SEEDS {
        let maps = without_motion(&generate(&SceneConfig::fast_motion(seed)), &mem);
        let m = evaluate_sequence(
            &mem,
            &EvalConfig::default(),
            maps.iter().map(|(m, t)| (m, *t)),
        )
        .expect("valid config");
        withheld.add(&m);
    }
    assert!(
        with_poses.fused_hit_share() > withheld.fused_hit_share() + 0.1,
        "with poses {:.3}, poses withheld {:.3}",
        with_poses.fused_hit_share(),
        withheld.fused_hit_share()
    );
}

/// The tracked peak nearest `world`, within `radius` metres: (id, cumulative).
fn tracked_near(out: &FusedState, world: [f32; 2], radius: f32) -> Option<(u32, f32)> {
    out.tracked[..out.n_tracked as usize]
        .iter()
        .map(|t| (t, (t.world_x - world[0]).hypot(t.world_y - world[1])))
        .filter(|(_, d)| *d <= radius)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(t, _)| (t.id, t.cumulative))
}

/// A target sequence with one transient distractor, as similar as the target can be, for two
/// frames from frame `at`, far from the target. Returns the cumulative similarity of the
/// target's track per frame and that of the transient's track from `at` while it exists.
fn target_and_transient(scene: SceneConfig, at: usize) -> (Vec<f32>, Vec<f32>) {
    let mut frames = generate(&scene);
    let world = add_transient(&mut frames, at, &MemoryConfig::default()).expect("transient");
    let mut mem = new_memory();
    let mut out = fused();
    let mut target_c = Vec::new();
    let mut transient = Vec::new();
    let mut transient_id = None;
    let mut gone = false;
    for (t, f) in frames.iter().enumerate() {
        mem.update(&f.map, &mut out).expect("valid frame");
        target_c.push(tracked_near(&out, f.target, 3.0).map_or(0.0, |x| x.1));
        if t == at {
            transient_id = tracked_near(&out, world, 3.0).map(|x| x.0);
            assert!(
                transient_id.is_some(),
                "the transient is tracked when it appears"
            );
        }
        let found = out.tracked[..out.n_tracked as usize]
            .iter()
            .find(|p| Some(p.id) == transient_id);
        match found {
            Some(tp) if !gone => transient.push(tp.cumulative),
            None if t > at => gone = true,
            _ => {}
        }
    }
    (target_c, transient)
}

#[test]
fn the_true_targets_cumulative_similarity_grows_while_a_transients_decays() {
    // Without background noise the dynamics are exact: growth, then decay until dropped.
    let at = 20;
    let scene = SceneConfig {
        frames: 40,
        noise_amplitude: 0.0,
        ..SceneConfig::clean(3)
    };
    let (target_c, transient) = target_and_transient(scene, at);
    assert!(target_c[0] > 0.0);
    for w in target_c[..6].windows(2) {
        assert!(
            w[1] > w[0],
            "target cumulative must grow: {:?}",
            &target_c[..6]
        );
    }
    let settled = target_c[10..].iter().cloned().fold(f32::MAX, f32::min);
    assert!(settled > 2.0 * target_c[0], "{target_c:?}");
    assert!(transient[1] > transient[0], "seen twice: {transient:?}");
    assert!(transient.len() > 3, "{transient:?}");
    for w in transient[1..].windows(2) {
        assert!(
            w[1] < w[0],
            "transient cumulative must decay: {transient:?}"
        );
    }
    assert!(
        transient.len() < scene.frames - at,
        "the transient is eventually dropped"
    );
    let peak = transient.iter().cloned().fold(0.0, f32::max);
    assert!(
        peak < 0.5 * target_c[at + 1],
        "transient {peak} vs target {}",
        target_c[at + 1]
    );
}

#[test]
fn with_background_noise_a_transient_still_fades_below_the_target() {
    // Noise peaks may continue the transient's track for a while ("sustained at lower
    // levels", Fig. 6a), but it stays far below the target and falls after it is gone.
    for seed in 0..SEEDS {
        let at = 20;
        let scene = SceneConfig {
            frames: 40,
            ..SceneConfig::clean(seed)
        };
        let (target_c, transient) = target_and_transient(scene, at);
        let last_seen = transient[1];
        let later = transient.get(5).copied().unwrap_or(0.0);
        assert!(later < last_seen, "seed {seed}: {transient:?}");
        let peak = transient.iter().cloned().fold(0.0, f32::max);
        let target_min = target_c[at..at + 6]
            .iter()
            .cloned()
            .fold(f32::MAX, f32::min);
        assert!(
            peak < target_min,
            "seed {seed}: transient {transient:?} target {target_c:?}"
        );
    }
}

fn run(mem: &mut SequentialMemory, out: &mut FusedState, frames: &[SyntheticFrame]) {
    for f in frames {
        mem.update(&f.map, out).expect("valid frame");
    }
}

#[test]
fn a_new_episode_resets_the_history_tracks_and_landmark() {
    let frames = generate(&SceneConfig {
        frames: 30,
        ..SceneConfig::clean(1)
    });
    let mut mem = new_memory();
    let mut out = fused();
    run(&mut mem, &mut out, &frames[..20]);
    assert_eq!(out.history_len as usize, HISTORY);
    assert_eq!(out.landmark.valid, 1, "a clean target becomes the landmark");
    let mut next = frames[20].map;
    next.header.episode += 1;
    next.header.frame_id = 0;
    let st = mem.update(&next, &mut out).expect("valid frame");
    assert_eq!(st.reset, Some(ResetReason::NewEpisode));
    assert_eq!(out.history_len, 1, "only the current step");
    assert!(out.tracked[..out.n_tracked as usize]
        .iter()
        .all(|t| t.age == 1));
    assert_eq!(out.landmark.valid, 0);
    assert_eq!(out.fused, out.raw, "nothing fused across episodes");
    let mut other_run = frames[21].map;
    other_run.header.run_id += 1;
    let st = mem.update(&other_run, &mut out).expect("valid frame");
    assert_eq!(st.reset, Some(ResetReason::NewRun));
    assert_eq!(mem.stats().resets, 2);
    assert_eq!(
        (mem.stats().resets_new_episode, mem.stats().resets_new_run),
        (1, 1)
    );
}

#[test]
fn a_frame_id_that_goes_backwards_or_repeats_resets_the_history() {
    let frames = generate(&SceneConfig {
        frames: 12,
        ..SceneConfig::clean(2)
    });
    let mut mem = new_memory();
    let mut out = fused();
    run(&mut mem, &mut out, &frames[..10]);
    let st = mem.update(&frames[4].map, &mut out).expect("valid frame");
    assert_eq!(st.reset, Some(ResetReason::FrameIdNotIncreasing));
    assert_eq!(out.history_len, 1);
    let st = mem.update(&frames[4].map, &mut out).expect("valid frame");
    assert_eq!(
        st.reset,
        Some(ResetReason::FrameIdNotIncreasing),
        "a repeat too"
    );
    let st = mem.update(&frames[5].map, &mut out).expect("valid frame");
    assert_eq!(st.reset, None);
    assert_eq!(out.history_len, 2);
    assert_eq!(mem.stats().resets_frame_id, 2);
}

/// E_i of the raw peak nearest the target's grid position.
fn target_evidence(mem: &SequentialMemory, f: &SyntheticFrame) -> f32 {
    let (peaks, evidence) = mem.evidence();
    let g = f.target_grid.expect("target in view");
    (0..peaks.n as usize)
        .min_by(|&a, &b| {
            let da = (peaks.peaks[a].x - g[0]).hypot(peaks.peaks[a].y - g[1]);
            let db = (peaks.peaks[b].x - g[0]).hypot(peaks.peaks[b].y - g[1]);
            da.total_cmp(&db)
        })
        .map_or(0.0, |i| evidence[i])
}

#[test]
fn a_gap_is_counted_and_older_entries_are_weighted_by_their_real_age() {
    let frames = generate(&SceneConfig {
        frames: 20,
        ..SceneConfig::clean(4)
    });
    let mut steady = new_memory();
    let mut gapped = new_memory();
    let mut out = fused();
    run(&mut steady, &mut out, &frames[..14]);
    run(&mut gapped, &mut out, &frames[..10]);
    let st = gapped
        .update(&frames[13].map, &mut out)
        .expect("valid frame");
    assert_eq!(st.gap_frames, 3);
    assert_eq!(st.reset, None, "a short gap keeps the history");
    assert_eq!(out.history_len as usize, HISTORY);
    assert_eq!(
        out.history_maps[1], frames[9].map.values,
        "the entry before the gap"
    );
    assert_eq!((gapped.stats().gaps, gapped.stats().gap_frames), (1, 3));
    let v = {
        let mut p = PeakSet::default();
        peak_cognition(
            &frames[13].map.values,
            &MemoryConfig::default().peaks,
            &mut p,
        );
        p.peaks[0].value
    };
    let (e_steady, e_gapped) = (
        target_evidence(&steady, &frames[13]),
        target_evidence(&gapped, &frames[13]),
    );
    let eta = MemoryConfig::default().novelty_weight;
    assert!(
        e_gapped < e_steady,
        "stale history counts less: {e_gapped} vs {e_steady}"
    );
    assert!(
        e_gapped > eta * v + 1e-3,
        "but it still counts: {e_gapped} vs {}",
        eta * v
    );
}

#[test]
fn a_gap_longer_than_the_limit_resets_the_history_but_keeps_the_landmark() {
    let cfg = MemoryConfig::default();
    let frames = generate(&SceneConfig {
        frames: 60,
        ..SceneConfig::clean(5)
    });
    let mut mem = new_memory();
    let mut out = fused();
    run(&mut mem, &mut out, &frames[..20]);
    assert_eq!(out.landmark.valid, 1);
    let landmark = out.landmark;
    let jump = 20 + cfg.max_gap_frames as usize + 1;
    let st = mem
        .update(&frames[jump].map, &mut out)
        .expect("valid frame");
    assert_eq!(st.reset, Some(ResetReason::GapTooLong));
    assert_eq!(st.gap_frames, cfg.max_gap_frames + 1);
    assert_eq!(out.history_len, 1);
    assert_eq!(out.landmark, landmark, "same episode: the landmark stays");
}

#[test]
fn a_memory_started_mid_episode_marks_its_history_as_restarted_until_the_next_episode() {
    let frames = generate(&SceneConfig {
        frames: 80,
        ..SceneConfig::clean(5)
    });
    // From the start of the episode: not restarted.
    let mut mem = new_memory();
    let mut out = fused();
    run(&mut mem, &mut out, &frames[..10]);
    assert_eq!(out.history_restarted, 0);
    // A fresh memory (a restarted process) whose first map is 40 frames into the episode.
    let mut mem = new_memory();
    run(&mut mem, &mut out, &frames[40..50]);
    assert_eq!(
        out.history_restarted, 1,
        "the episode's first 40 steps are gone"
    );
    assert_eq!(
        out.history_len as usize, HISTORY,
        "the history itself refills"
    );
    // A gap longer than the limit loses the history in a memory that ran from the start.
    let mut mem = new_memory();
    run(&mut mem, &mut out, &frames[..10]);
    let jump = 10 + MemoryConfig::default().max_gap_frames as usize + 1;
    mem.update(&frames[jump].map, &mut out)
        .expect("valid frame");
    assert_eq!(out.history_restarted, 1);
    // The next episode starts whole.
    let mut next = frames[0].map;
    next.header.episode += 1;
    mem.update(&next, &mut out).expect("valid frame");
    assert_eq!(out.history_restarted, 0);
}

#[test]
fn passthrough_publishes_the_raw_map_without_history() {
    let frames = generate(&SceneConfig {
        frames: 10,
        ..SceneConfig::interference(6)
    });
    let cfg = MemoryConfig {
        passthrough: true,
        ..MemoryConfig::default()
    };
    let mut mem = SequentialMemory::new(cfg).expect("valid config");
    let mut out = fused();
    for f in &frames {
        mem.update(&f.map, &mut out).expect("valid frame");
        assert_eq!(out.fused, f.map.values);
        assert_eq!(out.raw, f.map.values);
        assert_eq!(out.passthrough, 1);
        assert_eq!(
            (out.history_len, out.n_tracked, out.landmark.valid),
            (0, 0, 0)
        );
        let mut p = PeakSet::default();
        peak_cognition(&f.map.values, &cfg.peaks, &mut p);
        assert_eq!(out.peaks, p);
        assert_eq!(out.pose, f.map.pose);
    }
    let m = evaluate_sequence(
        &cfg,
        &EvalConfig::default(),
        frames.iter().map(|f| (&f.map, Some(f.target))),
    )
    .expect("valid config");
    assert_eq!(
        (m.raw_hits, m.raw_pseudo_peaks),
        (m.fused_hits, m.fused_pseudo_peaks)
    );
}

#[test]
fn the_history_is_newest_first_with_the_current_step_at_entry_zero() {
    let frames = generate(&SceneConfig {
        frames: 7,
        ..SceneConfig::clean(7)
    });
    let mut mem = new_memory();
    let mut out = fused();
    for (t, f) in frames.iter().enumerate() {
        mem.update(&f.map, &mut out).expect("valid frame");
        assert_eq!(out.history_len as usize, (t + 1).min(HISTORY));
    }
    let cfg = MemoryConfig::default();
    for k in 0..HISTORY {
        let f = &frames[6 - k];
        assert_eq!(out.history_maps[k], f.map.values);
        assert_eq!(out.history_poses[k], f.map.pose);
        let mut p = PeakSet::default();
        peak_cognition(&f.map.values, &cfg.peaks, &mut p);
        assert_eq!(out.history_peaks[k], p);
    }
    let mut p = PeakSet::default();
    peak_cognition(&out.fused, &cfg.peaks, &mut p);
    assert_eq!(out.peaks, p, "m_t is the peaks of the fused map");
    assert_eq!(out.header, frames[6].map.header);
    assert_eq!(out.camera, frames[6].map.camera);
}

#[test]
fn the_landmark_is_the_true_target_on_the_ground_with_the_uav_pose_of_that_time() {
    for scene in [SceneConfig::clean(8), SceneConfig::interference(8)] {
        let frames = generate(&SceneConfig {
            frames: 80,
            ..scene
        });
        let mut mem = new_memory();
        let mut out = fused();
        let mut recorded = 0;
        for f in &frames {
            let st = mem.update(&f.map, &mut out).expect("valid frame");
            if st.landmark_updated {
                recorded += 1;
                let l = out.landmark;
                assert_eq!((l.valid, l.frame_id), (1, f.map.header.frame_id));
                assert_eq!(l.uav, f.map.pose);
                let err = (l.x - f.target[0]).hypot(l.y - f.target[1]);
                // Peaks sit at block centres: a block is ~2.5 m on the ground here.
                assert!(err < 3.0, "landmark {err} m from the target");
                assert!(l.confidence >= MemoryConfig::default().landmark_min_confidence);
            }
        }
        assert!(
            recorded > 40,
            "the target is confidently seen most of the time: {recorded}"
        );
    }
}

#[test]
fn non_finite_and_out_of_range_values_are_guarded() {
    let frames = generate(&SceneConfig {
        frames: 2,
        ..SceneConfig::clean(9)
    });
    let mut map = frames[0].map;
    map.values[0] = f32::NAN;
    map.values[1] = f32::INFINITY;
    map.values[2] = -0.5;
    map.values[3] = 1.5;
    let mut mem = new_memory();
    let mut out = fused();
    let st = mem.update(&map, &mut out).expect("valid frame");
    assert_eq!(st.guarded_values, 4);
    assert_eq!(&out.raw[..4], &[0.0, 0.0, 0.0, 1.0]);
    assert!(out
        .raw
        .iter()
        .chain(out.fused.iter())
        .all(|v| (0.0..=1.0).contains(v)));
    assert_eq!(mem.stats().guarded_values, 4);
}

#[test]
fn an_unusable_camera_is_reported_and_the_raw_map_passed_through_unstored() {
    let frames = generate(&SceneConfig {
        frames: 8,
        ..SceneConfig::clean(10)
    });
    let mut mem = new_memory();
    let mut out = fused();
    run(&mut mem, &mut out, &frames[..5]);
    let mut bad = frames[5].map;
    bad.camera.fx = 0.0;
    let r = mem.update(&bad, &mut out);
    assert!(matches!(r, Err(MemoryError::InvalidGeometry(_))), "{r:?}");
    assert_eq!(out.fused, out.raw);
    assert_eq!((out.history_len, out.passthrough), (0, 0));
    assert_eq!(mem.stats().invalid_geometry, 1);
    let st = mem.update(&frames[6].map, &mut out).expect("valid frame");
    assert_eq!(st.reset, None);
    assert_eq!(
        out.history_maps[1], frames[4].map.values,
        "the bad map was not stored"
    );
}

fn same_state(a: &FusedState, b: &FusedState) {
    let bits = |s: &[f32]| s.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(a.header, b.header);
    assert_eq!((a.pose, a.camera), (b.pose, b.camera));
    assert_eq!(bits(&a.raw), bits(&b.raw));
    assert_eq!(bits(&a.fused), bits(&b.fused));
    assert_eq!(a.peaks, b.peaks);
    assert_eq!(
        (a.history_len, a.passthrough, a.n_tracked),
        (b.history_len, b.passthrough, b.n_tracked)
    );
    for k in 0..HISTORY {
        assert_eq!(bits(&a.history_maps[k]), bits(&b.history_maps[k]));
    }
    assert_eq!(a.history_poses, b.history_poses);
    assert_eq!(a.history_peaks, b.history_peaks);
    assert_eq!(a.tracked, b.tracked);
    assert_eq!(a.landmark, b.landmark);
}

#[test]
fn every_field_is_written_whatever_the_output_held_before() {
    let frames = generate(&SceneConfig {
        frames: 12,
        ..SceneConfig::interference(11)
    });
    for passthrough in [false, true] {
        let cfg = MemoryConfig {
            passthrough,
            ..MemoryConfig::default()
        };
        let mut a = SequentialMemory::new(cfg).expect("valid config");
        let mut b = SequentialMemory::new(cfg).expect("valid config");
        let mut clean = fused();
        let mut dirty = fused();
        for f in &frames {
            // A reused slot full of garbage (all bits set: NaNs and u32::MAX).
            for v in dirty.raw.iter_mut().chain(dirty.fused.iter_mut()) {
                *v = f32::from_bits(u32::MAX);
            }
            dirty.history_maps = [[f32::NAN; GRID_CELLS]; HISTORY];
            dirty.history_len = u32::MAX;
            dirty.n_tracked = u32::MAX;
            dirty.passthrough = u32::MAX;
            dirty.landmark.valid = u32::MAX;
            dirty.tracked[7].id = u32::MAX;
            dirty.history_peaks[4].n = u32::MAX;
            *clean = FusedState::zeroed();
            a.update(&f.map, &mut clean).expect("valid frame");
            b.update(&f.map, &mut dirty).expect("valid frame");
            same_state(&clean, &dirty);
        }
    }
}

#[test]
fn the_configuration_reads_from_toml_and_refuses_unknown_or_bad_fields() {
    let cfg: MemoryConfig =
        toml::from_str("passthrough = true\n[peaks]\nmin_value = 0.3\n").expect("valid toml");
    assert!(cfg.passthrough);
    assert_eq!(cfg.peaks.min_value, 0.3);
    assert_eq!(cfg.recency_decay, MemoryConfig::default().recency_decay);
    assert!(toml::from_str::<MemoryConfig>("pass_through = true").is_err());
    let bad = MemoryConfig {
        cumulative_decay: 1.0,
        ..MemoryConfig::default()
    };
    assert!(SequentialMemory::new(bad).is_err());
    let bad = MemoryConfig {
        enhancement_gain: 0.1,
        ..MemoryConfig::default()
    };
    assert!(bad.validate().is_err());
}

/// An empty map seen from a fixed pose: 20 m up, the 480x480 camera pitched 50 degrees.
fn static_view() -> Box<SimilarityMap> {
    use shared_types::geometry::intrinsics_for;
    let mut map = Box::new(SimilarityMap::zeroed());
    map.pose = shared_types::UavPose {
        x: 0.0,
        y: 0.0,
        z: 20.0,
        yaw: 0.4,
    };
    map.camera = intrinsics_for(480, 480, 70f32.to_radians(), 50f32.to_radians());
    map
}

/// A static view; a target blob of `target` at grid (7, 7) from frame 0 and a persistent
/// look-alike of `look_alike` at grid (11, 4) from frame `appears`. The frame at which the
/// fused arg-max first leaves the target, if it does within `frames`, and whether the raw
/// arg-max was the look-alike on every frame it was there.
fn look_alike_takeover(
    cfg: MemoryConfig,
    target: f32,
    look_alike: f32,
    appears: u64,
    frames: u64,
) -> (Option<u64>, bool) {
    use shared_types::{Header, GRID};
    let mut mem = SequentialMemory::new(cfg).expect("valid config");
    let mut out = fused();
    let mut map = static_view();
    let target_idx = 7 * GRID + 7;
    let mut raw_always_look_alike = true;
    for frame in 0..frames {
        map.header = Header {
            run_id: 1,
            frame_id: frame,
            ..Header::default()
        };
        let mut values = [0.0f32; GRID_CELLS];
        add_blob(&mut values, [7.5, 7.5], target, 0.6);
        if frame >= appears {
            add_blob(&mut values, [11.5, 4.5], look_alike, 0.6);
        }
        map.values = values;
        mem.update(&map, &mut out).expect("valid frame");
        if frame >= appears {
            raw_always_look_alike &= cel_memory::arg_max(&out.raw) == Some(4 * GRID + 11);
        }
        if cel_memory::arg_max(&out.fused) != Some(target_idx) {
            return (Some(frame), raw_always_look_alike);
        }
    }
    (None, raw_always_look_alike)
}

#[test]
fn a_persistent_look_alike_that_scores_higher_does_not_take_over_the_fused_map_at_once() {
    // The target has been tracked for 60 frames when a look-alike that scores higher (0.95
    // against 0.85) appears and stays: the raw arg-max jumps to it, the fused one stays on
    // the target while the look-alike's persistence is far below the target's.
    let (takeover, raw_jumped) = look_alike_takeover(MemoryConfig::default(), 0.85, 0.95, 60, 90);
    assert!(raw_jumped, "the raw arg-max must be the look-alike");
    assert_eq!(
        takeover, None,
        "the fused arg-max left the target at frame {takeover:?}"
    );
    // Without the dominance term the look-alike wins as soon as its track is consistent.
    let off = MemoryConfig {
        dominance_exponent: 0.0,
        ..MemoryConfig::default()
    };
    let (takeover, _) = look_alike_takeover(off, 0.85, 0.95, 60, 90);
    assert!(
        takeover.is_some_and(|f| f <= 70),
        "without dominance: {takeover:?}"
    );
}

#[test]
fn a_look_alike_that_stays_higher_for_long_takes_over_in_the_end() {
    // The memory eliminates inconsistent peaks, not consistent ones: a look-alike that scores
    // higher for long enough becomes the most persistent track (docs/memory.md, "Limits").
    let (takeover, _) = look_alike_takeover(MemoryConfig::default(), 0.85, 0.95, 60, 600);
    let f = takeover.expect("a consistently higher look-alike must win in the end");
    eprintln!("the look-alike (from frame 60) took over the fused arg-max at frame {f}");
    assert!(f > 90, "took over at frame {f}");
}

/// The published dominance of the target's and a look-alike's track, `frames_after` frames
/// after the look-alike (scoring as high as the target) appeared beside it.
fn published_dominance(cfg: MemoryConfig, frames_after: u64) -> (f32, f32) {
    use shared_types::Header;
    let mut mem = SequentialMemory::new(cfg).expect("valid config");
    let mut out = fused();
    let mut map = static_view();
    let appears = 60;
    for frame in 0..appears + frames_after {
        map.header = Header {
            run_id: 1,
            frame_id: frame,
            ..Header::default()
        };
        let mut values = [0.0f32; GRID_CELLS];
        add_blob(&mut values, [7.5, 7.5], 0.9, 0.6);
        if frame >= appears {
            add_blob(&mut values, [11.5, 4.5], 0.9, 0.6);
        }
        map.values = values;
        mem.update(&map, &mut out).expect("valid frame");
    }
    let n = out.n_tracked as usize;
    assert!(n >= 2, "both must be tracked, got {n}");
    // The target's track is the older one.
    let mut tracks: Vec<_> = out.tracked[..n].to_vec();
    tracks.sort_by_key(|t| std::cmp::Reverse(t.age));
    (tracks[0].dominance, tracks[1].dominance)
}

#[test]
fn the_published_dominance_trusts_the_longest_followed_track_over_a_newcomer() {
    let (target, newcomer) = published_dominance(MemoryConfig::default(), 15);
    assert_eq!(target, 1.0);
    assert!(newcomer < 0.5, "newcomer dominance {newcomer}");
    // With the term off every track is trusted alike.
    let off = MemoryConfig {
        dominance_exponent: 0.0,
        ..MemoryConfig::default()
    };
    assert_eq!(published_dominance(off, 15), (1.0, 1.0));
}
