//! One `Cognition::decide` on a realistic fused state (15x15 maps, five history steps, three
//! tracked peaks, a 24-obstacle world, the default configuration: a 300-frame occlusion
//! window and a 15-frame interference window):
//! - `rule_one_planning`: the frame whose all-zero map completes the occlusion window, so
//!   the ACM switches to Rule 1 and the plan (occluder, viewpoint, over/around) is made;
//! - `rule_one_following`: the next frame, following the plan;
//! - `normal`: normal tracking.
//!
//! Each iteration decides on a fresh clone of the prepared state (cloned outside the timing).
//! Run: `cargo bench -p cel-benches --bench cognition`.

use cel_cognition::{Cognition, CognitionConfig, Transition};
use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use shared_types::geometry::intrinsics_for;
use shared_types::*;
use std::hint::black_box;

fn world() -> WorldMap {
    let mut m = WorldMap::zeroed();
    m.steps = shared_types::geometry::ActionSteps::default();
    m.bounds = Bounds {
        x_min: -100.0,
        x_max: 100.0,
        y_min: -100.0,
        y_max: 100.0,
        z_min: 0.0,
        z_max: 50.0,
    };
    let mut n = 0;
    for i in 0..6 {
        for j in 0..4 {
            m.obstacles[n] = Obstacle {
                id: n as u32,
                kind: if (i + j) % 3 == 0 {
                    obstacle_kind::TREE
                } else {
                    obstacle_kind::BUILDING
                },
                cx: -60.0 + 25.0 * i as f32,
                cy: -45.0 + 30.0 * j as f32,
                radius: 3.0 + ((i * 7 + j * 3) % 5) as f32,
                height: 8.0 + ((i * 5 + j * 11) % 17) as f32,
            };
            n += 1;
        }
    }
    m.n_obstacles = n as u32;
    m
}

/// A fused state with the target at `target` (or nothing matching when `occluded`), three
/// tracked peaks and a full history.
fn fused_state(frame: u64, pose: UavPose, target: (f32, f32), occluded: bool) -> Box<FusedState> {
    let mut f = Box::new(FusedState::zeroed());
    f.header.run_id = 1;
    f.header.frame_id = frame;
    f.pose = pose;
    f.camera = intrinsics_for(480, 480, 70f32.to_radians(), 45f32.to_radians());
    let peaks: [(u32, f32, (f32, f32)); 3] = [
        (1, 0.82, target),
        (4, 0.41, (target.0 + 6.0, target.1 - 4.0)),
        (7, 0.2, (target.0 - 5.0, target.1 + 7.0)),
    ];
    for k in 0..GRID_CELLS {
        f.fused[k] = 0.02 * ((k * 37 % 11) as f32);
    }
    if !occluded {
        for k in 0..GRID_CELLS {
            f.raw[k] = 0.05 * ((k * 13 % 7) as f32);
        }
        f.n_tracked = peaks.len() as u32;
        f.peaks.n = peaks.len() as u32;
        for (i, &(id, c, (x, y))) in peaks.iter().enumerate() {
            f.raw[7 * GRID + 7 + 2 * i] = 0.9 - 0.2 * i as f32;
            f.tracked[i] = TrackedPeak {
                id,
                age: 40,
                world_x: x,
                world_y: y,
                cumulative: c,
                dominance: 1.0,
            };
            f.peaks.peaks[i] = Peak {
                value: c,
                x: 7.5 + 2.0 * i as f32,
                y: 7.5,
            };
        }
    }
    f.history_len = HISTORY as u32;
    for h in 0..HISTORY {
        f.history_maps[h] = f.raw;
        f.history_poses[h] = pose;
        f.history_peaks[h] = f.peaks;
    }
    f.landmark = Landmark {
        valid: 1,
        confidence: 0.82,
        x: target.0,
        y: target.1,
        uav: UavPose {
            x: target.0 - 14.0,
            ..pose
        },
        frame_id: frame.min(59),
    };
    f
}

struct Prepared {
    /// The state just before the frame that switches to Rule 1.
    before_switch: Cognition,
    switch_frame: Box<FusedState>,
    /// The state just after the switch.
    after_switch: Cognition,
    next_frame: Box<FusedState>,
    /// Normal tracking.
    normal: Cognition,
    normal_frame: Box<FusedState>,
}

/// CEL(Rules)' cognition as `orchestrator/pipelines/cel-rules.toml` sets its watch, gate and
/// search beliefs (docs/cognition.md, "The search belief").
fn with_beliefs() -> CognitionConfig {
    let mut cfg = CognitionConfig::default();
    cfg.acm.occlusion_window_frames = 30;
    cfg.acm.target_gate_m = 3.0;
    cfg.acm.target_gate_max_m = 30.0;
    cfg.acm.target_gate_belief_particles = 256;
    cfg.acm.target_gate_belief_density = 0.05;
    cfg.rule_one.route = cel_cognition::config::RouteChoice::Watch;
    cfg.rule_one.watch_altitude_m = 36.0;
    cfg.rule_one.watch_follow_cover = true;
    cfg.rule_one.watch_belief_particles = 256;
    cfg
}

/// [`with_beliefs`] with the watch choosing views by their sight lines past the buildings.
fn with_sightlines() -> CognitionConfig {
    let mut cfg = with_beliefs();
    cfg.rule_one.watch_belief_sightlines = true;
    cfg
}

fn prepare(cfg: CognitionConfig) -> Prepared {
    let window = cfg.acm.occlusion_window_frames as u64;
    let mut cog = Cognition::new(cfg).expect("default config is valid");
    cog.set_world(&world()).expect("valid world");
    let mut out = Box::new(Decision::zeroed());
    // The UAV south-west of a building, the target just behind it.
    let pose = UavPose {
        x: -30.0,
        y: -20.0,
        z: 12.0,
        yaw: 0.4,
    };
    let target = (-6.0, -12.0);
    let mut frame = 0u64;
    for _ in 0..60 {
        cog.decide(&fused_state(frame, pose, target, false), &mut out)
            .expect("decides");
        frame += 1;
    }
    let normal = cog.clone();
    let normal_frame = fused_state(frame, pose, target, false);
    for _ in 0..window - 1 {
        let s = cog
            .decide(&fused_state(frame, pose, target, true), &mut out)
            .expect("decides");
        assert_eq!(s.transition, Transition::None);
        frame += 1;
    }
    let before_switch = cog.clone();
    let switch_frame = fused_state(frame, pose, target, true);
    let s = cog.decide(&switch_frame, &mut out).expect("decides");
    assert!(matches!(s.transition, Transition::Entered(_)), "{s:?}");
    frame += 1;
    Prepared {
        before_switch,
        switch_frame,
        after_switch: cog,
        next_frame: fused_state(frame, pose, target, true),
        normal,
        normal_frame,
    }
}

/// Times `decide` on `frame` from a fresh clone of `state` (cloned outside the timing).
fn bench_decide(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    state: &Cognition,
    frame: &FusedState,
) {
    let mut out = Box::new(Decision::zeroed());
    g.bench_function(name, |b| {
        b.iter_batched(
            || state.clone(),
            |mut cog| {
                let s = cog.decide(black_box(frame), &mut out);
                black_box((out.mode, out.rule_action));
                (cog, s)
            },
            BatchSize::SmallInput,
        )
    });
}

fn bench(c: &mut Criterion) {
    let p = prepare(CognitionConfig::default());
    let beliefs = prepare(with_beliefs());
    let sightlines = prepare(with_sightlines());
    let mut g = c.benchmark_group("cognition");
    bench_decide(
        &mut g,
        "rule_one_planning",
        &p.before_switch,
        &p.switch_frame,
    );
    bench_decide(&mut g, "rule_one_following", &p.after_switch, &p.next_frame);
    // A frame of Rule 1's watch with both search beliefs walking and thinning 256 particles.
    bench_decide(
        &mut g,
        "rule_one_watch_with_beliefs",
        &beliefs.after_switch,
        &beliefs.next_frame,
    );
    // The same frame with the particles' sight lines past the buildings checked.
    bench_decide(
        &mut g,
        "rule_one_watch_with_sightlines",
        &sightlines.after_switch,
        &sightlines.next_frame,
    );
    bench_decide(&mut g, "normal", &p.normal, &p.normal_frame);
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
