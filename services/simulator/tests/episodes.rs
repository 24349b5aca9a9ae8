//! Episode logic on crafted trajectories: success, each failure, path length, determinism.

use cel_simulator::oracle::{oracle_action, reference_action};
use cel_simulator::{LabelledPixels, PixelShows, Scenario, Simulation};
use shared_types::{episode_status, FlightAction};

fn scenario(extra: &str) -> Scenario {
    Scenario::parse("test.toml", extra, &[]).expect("scenario")
}

fn run(sim: &mut Simulation, mut policy: impl FnMut(&Simulation) -> Option<FlightAction>) -> u32 {
    while sim.status == episode_status::RUNNING {
        let a = policy(sim);
        sim.apply(a);
    }
    sim.status
}

#[test]
fn an_agent_that_keeps_the_target_centred_succeeds_when_the_route_ends() {
    let s = scenario("[target]\nroute_length_m = 12.0\npause_probability = 0.0\n[buildings]\ncount = 0\n[trees]\ncount = 0\n");
    let mut sim = Simulation::new(&s, 11);
    assert!(
        sim.truth().tracking,
        "the UAV starts with the target in view: {:?}",
        sim.truth()
    );
    let status = run(&mut sim, oracle_action);
    assert_eq!(
        status,
        episode_status::SUCCESS,
        "after {} steps, truth {:?}",
        sim.step,
        sim.truth()
    );
    assert!(sim.route_done());
    // RPL's parts: the path flown and the straight line from the start to the route's end.
    assert!(sim.path_length > 0.0 && sim.straight_line() > 0.0);
}

#[test]
fn leaving_the_boundary_fails_the_episode() {
    let s = scenario("[area]\nwidth_m = 40.0\nheight_m = 40.0\n[buildings]\ncount = 0\n[trees]\ncount = 0\n[episode]\nloss_limit_steps = 100000\n");
    let mut sim = Simulation::new(&s, 3);
    assert_eq!(
        run(&mut sim, |_| Some(FlightAction::Forward)),
        episode_status::FAILED_OUT_OF_BOUNDS
    );
}

#[test]
fn losing_the_target_longer_than_the_limit_fails_the_episode() {
    let s = scenario("[episode]\nloss_limit_steps = 40\n");
    let mut sim = Simulation::new(&s, 5);
    assert_eq!(
        run(&mut sim, |_| Some(FlightAction::RotateLeft)),
        episode_status::FAILED_TARGET_LOST
    );
    assert_eq!(sim.lost_steps, 41);
}

#[test]
fn the_step_limit_fails_the_episode() {
    let s = scenario("[episode]\nmax_steps = 50\nloss_limit_steps = 100000\n[target]\nroute_length_m = 200.0\n[area]\nwidth_m = 300.0\nheight_m = 300.0\n");
    let mut sim = Simulation::new(&s, 5);
    assert_eq!(run(&mut sim, |_| None), episode_status::FAILED_STEP_LIMIT);
    assert_eq!(sim.step, 50);
}

#[test]
fn the_path_length_adds_up_the_moves_flown() {
    let s = scenario("[buildings]\ncount = 0\n[trees]\ncount = 0\n[episode]\nloss_limit_steps = 100000\n[area]\nwidth_m = 300.0\nheight_m = 300.0\n[target]\nroute_length_m = 100.0\n");
    let mut sim = Simulation::new(&s, 8);
    for _ in 0..20 {
        sim.apply(Some(FlightAction::Up));
    }
    for _ in 0..10 {
        sim.apply(Some(FlightAction::RotateLeft));
    }
    let expected = 20.0 * s.steps.vertical_m;
    assert!(
        (sim.path_length - expected).abs() < 1e-3,
        "{} vs {expected}",
        sim.path_length
    );
}

#[test]
fn a_blocked_move_holds_the_uav_and_is_counted() {
    let s = scenario("[buildings]\ncount = 0\n[trees]\ncount = 0\n[occlusion]\nratio = 0.5\nkind = \"buildings\"\nrandom_placement = false\n[episode]\nloss_limit_steps = 100000\n");
    let mut sim = Simulation::new(&s, 2);
    // Fly down into whatever is below until blocked or at the lowest altitude.
    for _ in 0..400 {
        let before = sim.uav;
        let applied = sim.apply(Some(FlightAction::Forward));
        if applied == cel_simulator::Applied::Blocked {
            assert_eq!(sim.uav, before, "a blocked move must not move the UAV");
            assert!(sim.collisions >= 1);
            return;
        }
        if sim.status != episode_status::RUNNING {
            break;
        }
    }
    // No building in the way on this seed: the collision check itself is tested directly.
    let b = &sim.world.buildings[0];
    assert!(sim.world.collides([b.cx, b.cy, b.height * 0.5], 0.5));
}

#[test]
fn the_same_seed_gives_the_same_frames_bit_for_bit() {
    let s = scenario("[occlusion]\nratio = 0.4\n[distractors]\ncount = 4\nnear_route = 2\n[vehicles]\ncount = 2\n");
    let frames = |seed: u64| {
        let mut sim = Simulation::new(&s, seed);
        let mut buf = vec![0u8; 480 * 480 * 3];
        let mut hashes = Vec::new();
        for _ in 0..60 {
            sim.render(&mut buf, 480 * 3);
            hashes.push(fnv(&buf));
            let a = oracle_action(&sim);
            sim.apply(a);
        }
        (hashes, sim.uav, sim.path_length)
    };
    let (a, b, c) = (frames(21), frames(21), frames(22));
    assert_eq!(a.0, b.0, "same seed, different frames");
    assert_eq!((a.1, a.2), (b.1, b.2));
    assert_ne!(a.0, c.0, "another seed should give another world");
}

#[test]
fn rendering_in_bands_on_several_threads_gives_the_same_image() {
    let s = scenario("[occlusion]\nratio = 0.4\n[distractors]\ncount = 4\nnear_route = 2\n[vehicles]\ncount = 2\n");
    let frames = |threads: usize| {
        let mut sim = Simulation::new(&s, 5);
        sim.set_render_threads(threads);
        let mut buf = vec![0u8; 480 * 480 * 3];
        let mut hashes = Vec::new();
        for _ in 0..40 {
            sim.render(&mut buf, 480 * 3);
            hashes.push(fnv(&buf));
            let a = oracle_action(&sim);
            sim.apply(a);
        }
        hashes
    };
    let one = frames(1);
    for threads in [2, 3, 7] {
        assert_eq!(frames(threads), one, "{threads} threads");
    }
}

#[test]
fn the_labelled_render_draws_the_same_image_and_labels_the_walkers_it_shows() {
    let s = scenario("[occlusion]\nratio = 0.4\n[distractors]\ncount = 4\nnear_route = 2\n[vehicles]\ncount = 2\n");
    let mut sim = Simulation::new(&s, 5);
    let (mut plain, mut labelled) = (vec![0u8; 480 * 480 * 3], vec![0u8; 480 * 480 * 3]);
    let mut labels = LabelledPixels::new();
    let mut checked = 0;
    for step in 0..90 {
        if step % 3 == 0 {
            sim.render(&mut plain, 480 * 3);
            sim.render_labelled(&mut labelled, 480 * 3, &mut labels);
            assert!(plain == labelled, "step {step}: the images differ");
            sim.set_render_threads(3);
            let mut banded = LabelledPixels::new();
            sim.render_labelled(&mut labelled, 480 * 3, &mut banded);
            sim.set_render_threads(1);
            assert!(banded == labels, "step {step}: labels differ on 3 threads");
            let target = labels.target_pixels();
            let footprint = sim.target_footprint_pixels();
            assert!(
                target <= footprint,
                "step {step}: {target} target pixels, footprint {footprint}"
            );
            let t = *sim.truth();
            if t.visible_fraction >= 0.99 && t.in_image {
                checked += 1;
                // A fully visible target shows most of its footprint.
                assert!(
                    target as f32 >= 0.5 * footprint as f32 && footprint > 0,
                    "step {step}: visible target shows {target} of {footprint} pixels"
                );
            }
            if t.in_image && t.visible_fraction == 0.0 {
                // Hidden by the 9 body points: at most a sliver shows.
                assert!(
                    (target as f32) < 0.5 * footprint.max(1) as f32,
                    "step {step}: a hidden target shows {target} of {footprint} pixels"
                );
            }
            for v in (0..480).step_by(7) {
                for u in (0..480).step_by(7) {
                    if labels.at(u, v) == PixelShows::Sky {
                        let i = (v * 480 + u) * 3;
                        assert_eq!(&plain[i..i + 3], &[150, 185, 220], "sky at ({u}, {v})");
                    }
                }
            }
        }
        let a = oracle_action(&sim);
        sim.apply(a);
    }
    assert!(
        checked > 10,
        "only {checked} frames with the target fully visible"
    );
    assert!(matches!(labels.at(480, 0), PixelShows::Sky));
}

fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

#[test]
fn occluders_cover_about_the_asked_share_of_the_route() {
    for ratio in [0.4f32, 0.7] {
        let s = scenario(&format!("[occlusion]\nratio = {ratio}\n"));
        let sim = Simulation::new(&s, 4);
        let covered: f32 = sim
            .world
            .occluded_stretches
            .iter()
            .map(|(a, b)| b - a)
            .sum();
        let share = covered / sim.world.route.length();
        assert!(
            (share - ratio).abs() < 0.05,
            "asked {ratio}, placed {share}"
        );
        // The route's end is in the open, so a tracker can finish the episode there.
        let end = sim.world.route.length();
        let last = sim
            .world
            .occluded_stretches
            .iter()
            .map(|&(_, b)| b)
            .fold(0.0f32, f32::max);
        assert!(
            end - last >= cel_simulator::world::ROUTE_CLEAR_TAIL_M - 1e-3,
            "ratio {ratio}: last occluded stretch ends {:.1} m before the route's end",
            end - last
        );
    }
}

#[test]
fn the_target_under_a_canopy_is_hidden_from_the_camera() {
    let s = scenario("[occlusion]\nratio = 0.6\nkind = \"trees\"\nrandom_placement = false\n[target]\npause_probability = 0.0\n");
    let mut sim = Simulation::new(&s, 9);
    let (a, b) = sim.world.occluded_stretches[0];
    let mut hidden = 0;
    let mut inside = 0;
    while sim.status == episode_status::RUNNING && sim.step < 3000 {
        let a_ = oracle_action(&sim);
        sim.apply(a_);
        let walked = sim.step as f32 * s.target.speed_mps / 30.0;
        if walked > a + 1.5 && walked < b - 1.5 {
            inside += 1;
            if sim.truth().visible_fraction < s.episode.visible_threshold {
                hidden += 1;
            }
        }
    }
    assert!(inside > 30, "the target never walked the occluded stretch");
    assert!(
        hidden as f32 > 0.8 * inside as f32,
        "hidden {hidden} of {inside} steps under the canopies"
    );
}

#[test]
fn distractor_levels_map_into_their_calibrated_hue_shifts() {
    use cel_simulator::looks::{hue_shift_for, CALIBRATION_DOWN, CALIBRATION_UP};
    for (direction, curve) in [(1.0f32, &CALIBRATION_UP[..]), (-1.0, &CALIBRATION_DOWN[..])] {
        // The more similar the level, the smaller the shift, in the asked direction.
        let mut prev = f32::MAX;
        for k in 0..=100 {
            let d = hue_shift_for(k as f32 / 100.0, direction);
            assert!(d * direction >= 0.0, "{direction}: {d} at {k}");
            assert!(d.abs() <= prev + 1e-6, "{direction}: not decreasing at {k}");
            prev = d.abs();
        }
        assert_eq!(hue_shift_for(1.0, direction), 0.0);
        // Measured at distinct, increasing shifts.
        for w in curve.windows(2) {
            assert!(
                w[1].0 > w[0].0,
                "{direction}: shifts {} then {}",
                w[0].0,
                w[1].0
            );
        }
        // Each of the paper's bands lands where the calibration puts it.
        let band = |lo: f32, hi: f32| {
            (
                hue_shift_for(hi, direction).abs(),
                hue_shift_for(lo, direction).abs(),
            )
        };
        let (intense, moderate, normal) = (band(0.9, 0.99), band(0.75, 0.9), band(0.55, 0.75));
        assert!(
            intense.0 > 0.0 && intense.1 < 15.0,
            "{direction}: {intense:?}"
        );
        assert!(
            moderate.0 > 10.0 && moderate.1 < 35.0,
            "{direction}: {moderate:?}"
        );
        assert!(
            normal.0 > 15.0 && normal.1 <= 47.5,
            "{direction}: {normal:?}"
        );
        // The measured points come back (on a plateau of equal scores, its first shift).
        for w in curve.windows(2) {
            let ((_, s0), (d, s)) = (w[0], w[1]);
            if s < s0 {
                let back = hue_shift_for(s, direction).abs();
                assert!((back - d).abs() < 1e-3, "{direction}: {d} -> {s} -> {back}");
            }
        }
    }
}

#[test]
fn turning_the_hue_keeps_saturation_and_value_and_a_full_turn_is_the_same_colour() {
    use cel_simulator::looks::hue_rotated;
    let hsv = |c: [u8; 3]| {
        let max = *c.iter().max().unwrap_or(&0) as i32;
        let min = *c.iter().min().unwrap_or(&0) as i32;
        (max, max - min)
    };
    for c in [
        [220u8, 40, 40],
        [145, 235, 235],
        [30, 200, 90],
        [90, 90, 90],
    ] {
        assert_eq!(hue_rotated(c, 360.0), c);
        assert_eq!(hue_rotated(c, 0.0), c);
        for d in [-30.0f32, 10.0, 120.0] {
            let (v0, s0) = hsv(c);
            let (v1, s1) = hsv(hue_rotated(c, d));
            assert!((v0 - v1).abs() <= 1 && (s0 - s1).abs() <= 2, "{c:?} by {d}");
        }
    }
    // Red turned by +120 degrees is green.
    let g = hue_rotated([220, 40, 40], 120.0);
    assert!(g[1] > g[0] && g[1] > g[2], "{g:?}");
    // Grey has no hue to turn.
    assert_eq!(hue_rotated([90, 90, 90], 45.0), [90, 90, 90]);
}

#[test]
fn the_look_ahead_reference_keeps_an_unhidden_target_tracked() {
    // No occlusion and no look-alikes: the one-step look-ahead on truth must keep the target
    // tracked almost all the time, and it always names an action.
    let s = scenario(
        "[occlusion]\nratio = 0.0\n[distractors]\ncount = 0\n[episode]\nmax_steps = 600\n",
    );
    let mut sim = Simulation::new(&s, 3);
    let (mut tracked, mut steps) = (0, 0);
    while sim.status == episode_status::RUNNING {
        let a = reference_action(&sim);
        assert!(a.is_some(), "step {}", sim.step);
        sim.apply(a);
        steps += 1;
        tracked += sim.truth().tracking as u32;
    }
    assert!(
        tracked as f32 >= 0.95 * steps as f32,
        "tracked {tracked} of {steps} steps, ended {}",
        episode_status::name(sim.status)
    );
}

#[test]
fn the_loss_count_holds_while_an_obstacle_hides_the_target_in_view() {
    // A long canopy stretch and a short loss limit: a tracker that keeps the spot in view never
    // "loses" the target while the trees hide it, though it is hidden longer than the limit.
    let s = scenario("[occlusion]\nratio = 0.6\nkind = \"trees\"\nrandom_placement = false\n[target]\npause_probability = 0.0\n[episode]\nloss_limit_steps = 20\n");
    let mut sim = Simulation::new(&s, 9);
    let mut longest_hidden = 0u32;
    let mut run = 0u32;
    while sim.status == episode_status::RUNNING && sim.step < 3000 {
        let a = oracle_action(&sim);
        sim.apply(a);
        let hidden = sim.truth().anomaly == shared_types::anomaly::PROLONGED_OCCLUSION;
        run = if hidden { run + 1 } else { 0 };
        longest_hidden = longest_hidden.max(run);
        if hidden {
            assert!(
                sim.lost_steps <= 20,
                "lost count {} while hidden",
                sim.lost_steps
            );
        }
    }
    assert!(
        longest_hidden > 20,
        "the target was never hidden longer than the limit ({longest_hidden})"
    );
    assert_ne!(sim.status, episode_status::FAILED_TARGET_LOST);
}
