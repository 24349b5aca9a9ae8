//! Transitions of the cognition stage on crafted fused states, with the UAV flown in closed
//! loop: a rule action is applied to the pose with `FlightAction::apply`; in normal mode the
//! stand-in policy hovers (or the test moves the UAV itself).

use super::*;
use crate::config::{RouteChoice, RuleSet};
use shared_types::geometry::intrinsics_for;
use shared_types::state::layout;
use shared_types::{anomaly, Bounds, FlightAction, Message, Obstacle, TrackedPeak, UavPose, GRID};

const TARGET_CELL: usize = 7 * GRID + 7;

/// Small windows so a test runs in a few hundred frames; everything else at its default.
fn test_config(rules: RuleSet) -> CognitionConfig {
    let mut c = CognitionConfig {
        rules,
        ..CognitionConfig::default()
    };
    c.acm.occlusion_window_frames = 30;
    c.acm.interference_window_frames = 10;
    c
}

fn bounds() -> Bounds {
    Bounds {
        x_min: -100.0,
        x_max: 100.0,
        y_min: -100.0,
        y_max: 100.0,
        z_min: 0.0,
        z_max: 50.0,
    }
}

pub(crate) fn world(obstacles: &[Obstacle]) -> WorldMap {
    let mut m = WorldMap::zeroed();
    m.bounds = bounds();
    m.steps = shared_types::geometry::ActionSteps::default();
    m.frame_rate_hz = 30.0;
    m.n_obstacles = obstacles.len() as u32;
    m.obstacles[..obstacles.len()].copy_from_slice(obstacles);
    m
}

pub(crate) fn building(cx: f32, cy: f32, radius: f32, height: f32) -> Obstacle {
    Obstacle {
        id: 1,
        kind: shared_types::obstacle_kind::BUILDING,
        cx,
        cy,
        radius,
        height,
    }
}

/// A fused state stream and the UAV it steers.
struct Scene {
    cog: Cognition,
    fused: Box<FusedState>,
    out: Box<Decision>,
    frame: u64,
    /// Every pose the UAV took, in order.
    trail: Vec<UavPose>,
    stats: Vec<DecisionStats>,
}

impl Scene {
    fn new(cfg: CognitionConfig, map: Option<WorldMap>, pose: UavPose) -> Scene {
        let mut cog = Cognition::new(cfg).expect("valid config");
        if let Some(m) = map {
            cog.set_world(&m).expect("valid world");
        }
        let mut fused = Box::new(FusedState::zeroed());
        fused.header.run_id = 7;
        fused.pose = pose;
        fused.camera = intrinsics_for(480, 480, 70f32.to_radians(), 45f32.to_radians());
        Scene {
            cog,
            fused,
            out: Box::new(Decision::zeroed()),
            frame: 0,
            trail: vec![pose],
            stats: Vec::new(),
        }
    }

    fn pose(&self) -> UavPose {
        self.fused.pose
    }

    /// The target in view: one peak in the raw and fused maps, tracked with `cumulative`,
    /// and the memory's landmark recorded there from the current pose.
    fn see_target(&mut self, at: (f32, f32), cumulative: f32) {
        self.set_peaks(&[(1, cumulative, at)]);
        self.fused.landmark = Landmark {
            valid: 1,
            confidence: cumulative,
            x: at.0,
            y: at.1,
            uav: self.fused.pose,
            frame_id: self.frame,
        };
    }

    /// Tracked peaks (id, cumulative, world position), strongest anywhere.
    fn set_peaks(&mut self, peaks: &[(u32, f32, (f32, f32))]) {
        let f = &mut *self.fused;
        f.raw = [0.0; shared_types::GRID_CELLS];
        f.fused = [0.0; shared_types::GRID_CELLS];
        f.n_tracked = peaks.len() as u32;
        f.peaks.n = peaks.len() as u32;
        for (i, &(id, cumulative, (x, y))) in peaks.iter().enumerate() {
            f.raw[TARGET_CELL + i] = 0.9;
            f.fused[TARGET_CELL + i] = cumulative;
            f.tracked[i] = TrackedPeak {
                id,
                age: 10,
                world_x: x,
                world_y: y,
                cumulative,
                dominance: 1.0,
            };
            f.peaks.peaks[i] = shared_types::Peak {
                value: cumulative,
                x: 7.5 + i as f32,
                y: 7.5,
            };
        }
    }

    /// Nothing matches the template: an all-zero map (the landmark stays as it was).
    fn occlude(&mut self) {
        self.set_peaks(&[]);
    }

    /// Decides the next frame and flies the rule action, if any.
    fn step(&mut self) -> DecisionStats {
        self.fused.header.frame_id = self.frame;
        let stats = self
            .cog
            .decide(&self.fused, &mut self.out)
            .expect("decides");
        if let Some(a) = FlightAction::from_index(self.out.rule_action) {
            self.fused.pose = a.apply(&self.fused.pose, &self.cog.steps());
            self.trail.push(self.fused.pose);
        }
        self.frame += 1;
        self.stats.push(stats);
        stats
    }
}

fn start_pose() -> UavPose {
    UavPose {
        x: 0.0,
        y: 0.0,
        z: 10.0,
        yaw: 0.0,
    }
}

/// Normal tracking for `frames` frames with the target at `at`.
fn track(scene: &mut Scene, at: (f32, f32), frames: usize) {
    for _ in 0..frames {
        scene.see_target(at, 0.8);
        let s = scene.step();
        assert_eq!(s.class, AnomalyClass::Normal);
        assert_eq!(scene.out.mode, mode::NORMAL);
    }
}

#[test]
fn occlusion_for_the_window_hands_that_frame_to_rule_one_and_recovery_hands_it_back() {
    let cfg = test_config(RuleSet::Both);
    let window = cfg.acm.occlusion_window_frames as usize;
    let theta = cfg.aem.theta;
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, (27.0, 0.0), 20);
    assert_eq!(scene.out.aem, aem_status::IDLE);

    // The map goes all zero: normal until the run reaches the window.
    for k in 0..window {
        scene.occlude();
        let s = scene.step();
        if k + 1 < window {
            assert_eq!(
                (scene.out.mode, scene.out.anomaly),
                (mode::NORMAL, anomaly::NONE),
                "zero frame {k}"
            );
            assert_eq!(scene.out.rule_action, NO_ACTION);
        } else {
            // Frame k of the switch carries frame k's rule action.
            assert_eq!(s.transition, Transition::Entered(RuleId::One));
            assert_eq!(scene.out.mode, mode::ANOMALY);
            assert_eq!(scene.out.anomaly, anomaly::PROLONGED_OCCLUSION);
            assert_eq!(scene.out.rule, rule::RULE_ONE);
            assert_eq!(scene.out.aem, aem_status::HANDLING);
            assert!(FlightAction::from_index(scene.out.rule_action).is_some());
        }
    }
    // Rule 1 keeps acting while the map stays empty.
    for _ in 0..25 {
        scene.occlude();
        scene.step();
        assert_eq!(
            (scene.out.mode, scene.out.rule),
            (mode::ANOMALY, rule::RULE_ONE)
        );
        assert!(FlightAction::from_index(scene.out.rule_action).is_some());
    }
    // The target shows again with a cumulative similarity above theta: back to normal on
    // that very frame, and the policy acts (no rule action).
    let back = theta + 0.2;
    scene.set_peaks(&[(2, back, (27.0, 0.0))]);
    let s = scene.step();
    assert_eq!(s.transition, Transition::Recovered);
    assert_eq!(
        (scene.out.mode, scene.out.rule, scene.out.rule_action),
        (mode::NORMAL, rule::NONE, NO_ACTION)
    );
    assert_eq!(scene.out.aem, aem_status::RECOVERED);
    assert_eq!(scene.out.anomaly, anomaly::NONE);
    // R_ocl includes R_r on recovery; C_t is the time since the first zero frame.
    let c = &scene.cog.config().cof;
    assert!(scene.out.cof.recovery_reward >= c.recovery_reward);
    let expected_c_t = (window + 25) as f32 / scene.cog.config().frame_rate_hz;
    assert!(
        (scene.out.cof.c_t - expected_c_t).abs() < 1e-4,
        "{}",
        scene.out.cof.c_t
    );
    assert_eq!(scene.out.cof.c_res, 1.0);
}

#[test]
fn a_weaker_reacquisition_below_theta_does_not_end_rule_one() {
    let cfg = test_config(RuleSet::RuleOne);
    let window = cfg.acm.occlusion_window_frames as usize;
    let theta = cfg.aem.theta;
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, (27.0, 0.0), 20);
    for _ in 0..window + 5 {
        scene.occlude();
        scene.step();
    }
    for _ in 0..10 {
        scene.set_peaks(&[(2, theta - 0.1, (27.0, 0.0))]);
        scene.step();
        assert_eq!(
            (scene.out.mode, scene.out.aem),
            (mode::ANOMALY, aem_status::HANDLING)
        );
    }
}

/// Runs Rule 1 in closed loop until its travel is done, returning the scene.
fn rule_one_run(route: RouteChoice) -> (Scene, Obstacle, (f32, f32)) {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.rule_one.route = route;
    cfg.aem.rule_one_max_frames = 2000;
    cfg.aem.give_up_frames = 2000;
    let obstacle = building(20.0, 0.0, 5.0, 15.0);
    let target = (27.0, 0.0);
    let mut scene = Scene::new(cfg, Some(world(&[obstacle])), start_pose());
    track(&mut scene, target, 20);
    for _ in 0..2000 {
        scene.occlude();
        scene.step();
        if scene.cog.plan().is_some_and(|p| p.phase == Phase::Search) {
            break;
        }
    }
    assert!(
        scene.cog.plan().is_some_and(|p| p.phase == Phase::Search),
        "rule 1 never arrived"
    );
    (scene, obstacle, target)
}

fn assert_far_side_and_facing(scene: &Scene, o: &Obstacle, target: (f32, f32)) {
    let start = scene.trail[0];
    let end = scene.pose();
    let far = (end.x - o.cx) * (start.x - o.cx) + (end.y - o.cy) * (start.y - o.cy);
    assert!(
        far < 0.0,
        "ends at {end:?}, not beyond the obstacle from {start:?}"
    );
    let bearing = (target.1 - end.y).atan2(target.0 - end.x);
    let half_turn = scene.cog.steps().yaw_deg.to_radians() / 2.0;
    // The search starts where the face phase ended: on the first search frame the UAV looks
    // at the target to within one turn step.
    assert!(
        path::wrap_angle(bearing - end.yaw).abs() <= 3.0 * half_turn,
        "yaw {} bearing {bearing}",
        end.yaw
    );
}

#[test]
fn rule_one_around_clears_the_obstacle_circle_and_ends_on_its_far_side() {
    let (scene, o, target) = rule_one_run(RouteChoice::Around);
    assert_eq!(scene.cog.plan().map(|p| p.route), Some(Route::Around));
    let clearance = o.radius + scene.cog.config().safety.obstacle_margin_m;
    for p in &scene.trail {
        let d = (p.x - o.cx).hypot(p.y - o.cy);
        assert!(
            d >= clearance,
            "pose {p:?} is {d} m from the centre, inside r + margin = {clearance}"
        );
        assert!(
            (p.z - 10.0).abs() < 1e-4,
            "the route around keeps the altitude"
        );
    }
    assert_far_side_and_facing(&scene, &o, target);
}

#[test]
fn rule_one_over_climbs_above_the_obstacle_before_crossing_it() {
    let (scene, o, target) = rule_one_run(RouteChoice::Over);
    assert_eq!(scene.cog.plan().map(|p| p.route), Some(Route::Over));
    let top = o.height + scene.cog.config().safety.obstacle_margin_m;
    let mut crossed = false;
    for p in &scene.trail {
        if (p.x - o.cx).hypot(p.y - o.cy) < o.radius + scene.cog.config().safety.obstacle_margin_m {
            crossed = true;
            assert!(
                p.z >= top,
                "pose {p:?} is over the obstacle below its top {top}"
            );
        }
    }
    assert!(crossed, "the route over passes above the obstacle");
    assert!(scene.pose().z >= o.height + scene.cog.config().rule_one.over_margin_m - 0.25);
    assert_far_side_and_facing(&scene, &o, target);
}

#[test]
fn rule_one_auto_takes_the_route_with_fewer_actions() {
    // A low, wide obstacle: climbing 3 m is far cheaper than going round a 12 m radius.
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.acm.occlusion_window_frames = 5;
    let low = building(25.0, 0.0, 12.0, 6.0);
    let mut scene = Scene::new(cfg.clone(), Some(world(&[low])), start_pose());
    track(&mut scene, (38.0, 0.0), 12);
    for _ in 0..5 {
        scene.occlude();
        scene.step();
    }
    assert_eq!(scene.cog.plan().map(|p| p.route), Some(Route::Over));
    // A thin, tall one (a mast, under the ceiling): going round a 1 m radius is cheaper than
    // climbing 33 m.
    let mast = building(20.0, 0.0, 1.0, 40.0);
    let mut scene = Scene::new(cfg, Some(world(&[mast])), start_pose());
    track(&mut scene, (23.0, 0.0), 12);
    for _ in 0..5 {
        scene.occlude();
        scene.step();
    }
    assert_eq!(scene.cog.plan().map(|p| p.route), Some(Route::Around));
}

/// Normal tracking while the UAV flies north, then a distractor as strong as the target
/// while the policy drifts east: Rule 2 must fly back to where the target was last seen.
/// Normal tracking of the target at `target` for 20 frames while the UAV flies 0.5 m a frame
/// sideways; the pose the memory's landmark was recorded from.
fn track_flying_sideways(scene: &mut Scene, target: (f32, f32)) -> UavPose {
    for _ in 0..20 {
        scene.see_target(target, 0.8);
        scene.fused.pose.y += 0.5;
        scene.step();
        assert_eq!(scene.out.mode, mode::NORMAL);
    }
    scene.fused.landmark.uav
}

#[test]
fn interference_hands_over_to_rule_two_which_returns_to_the_landmark_and_recovers() {
    let cfg = test_config(RuleSet::Both);
    let window = cfg.acm.interference_window_frames as usize;
    let reach = cfg.rule_one.waypoint_reach_m;
    let mut scene = Scene::new(cfg, Some(world(&[])), start_pose());
    let target = (15.0, 10.0);
    let landmark_uav = track_flying_sideways(&mut scene, target);
    // The distractor appears; the memory (wrongly) moves its landmark to the distractor.
    let distractor = (30.0, -5.0);
    let mut entered = None;
    for k in 0..3 * window {
        scene.set_peaks(&[(1, 0.5, target), (2, 0.55, distractor)]);
        scene.fused.landmark.x = distractor.0;
        scene.fused.landmark.y = distractor.1;
        scene.fused.landmark.frame_id = scene.frame;
        scene.fused.landmark.uav = scene.fused.pose;
        if entered.is_none() {
            scene.fused.pose.x += 0.6; // the policy drifts towards the distractor
        }
        let s = scene.step();
        if s.transition == Transition::Entered(RuleId::Two) {
            entered = Some(k);
            assert_eq!(scene.out.anomaly, anomaly::INTENSE_INTERFERENCE);
            assert_eq!(
                (scene.out.mode, scene.out.rule),
                (mode::ANOMALY, rule::RULE_TWO)
            );
            break;
        }
        assert_eq!(scene.out.mode, mode::NORMAL, "ambiguous frame {k}");
    }
    let entered = entered.expect("interference recognised");
    assert!(entered < 2 * window, "recognised after {entered} frames");
    // Rule 2 goes back to the confirmed landmark, not to the distractor's.
    let goal = scene.cog.plan().and_then(|p| p.goal()).expect("plan");
    assert!(
        (goal.x - landmark_uav.x).abs() < 1e-4 && (goal.y - landmark_uav.y).abs() < 1e-4,
        "{goal:?}"
    );
    let dist_to_landmark = |p: &UavPose| (p.x - landmark_uav.x).hypot(p.y - landmark_uav.y);
    let mut prev = dist_to_landmark(&scene.pose());
    for _ in 0..200 {
        scene.set_peaks(&[(1, 0.5, target), (2, 0.55, distractor)]);
        scene.step();
        assert_eq!(scene.out.rule, rule::RULE_TWO);
        let d = dist_to_landmark(&scene.pose());
        if scene.cog.plan().is_some_and(|p| p.phase != Phase::Travel) {
            break;
        }
        assert!(
            d < prev,
            "rule 2 moved away from the landmark: {prev} -> {d}"
        );
        prev = d;
    }
    assert!(dist_to_landmark(&scene.pose()) <= reach + 1e-3);
    // The target is reacquired: back to normal within one window, and not before the window
    // shows its dominance.
    let mut recovered = None;
    for k in 0..window {
        scene.set_peaks(&[(3, 0.7, target)]);
        let s = scene.step();
        if s.transition == Transition::Recovered {
            recovered = Some(k);
            assert_eq!(
                (scene.out.mode, scene.out.rule_action, scene.out.aem),
                (mode::NORMAL, NO_ACTION, aem_status::RECOVERED)
            );
            break;
        }
        assert_eq!(scene.out.mode, mode::ANOMALY);
    }
    assert!(recovered.is_some(), "not recovered within a window");
    // J_int counts the interference instance and the loss (C_res = i + l = 2), and R^c got
    // delta = s_new - s > 0.
    assert_eq!(scene.out.cof.c_res, 2.0);
    let c = scene.cog.config().cof.clone();
    assert!(
        scene.out.cof.recovery_reward > c.recovery_reward,
        "{}",
        scene.out.cof.recovery_reward
    );
}

#[test]
fn rule_one_gives_up_after_its_limit_and_the_policy_gets_a_cooldown() {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.aem.rule_one_max_frames = 40;
    cfg.aem.cooldown_frames = 20;
    let (limit, cooldown, window) = (40u64, 20u64, cfg.acm.occlusion_window_frames as usize);
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, (27.0, 0.0), 20);
    let mut start = None;
    let mut gave_up = None;
    for _ in 0..window + 200 {
        scene.occlude();
        let s = scene.step();
        let f = scene.frame - 1;
        match s.transition {
            Transition::Entered(RuleId::One) if start.is_none() => start = Some(f),
            Transition::Entered(RuleId::One) => {
                assert_eq!(
                    Some(f),
                    gave_up.map(|g| g + cooldown),
                    "re-entered only after the cooldown"
                );
                break;
            }
            Transition::GaveUp => {
                gave_up = Some(f);
                assert_eq!(
                    (scene.out.mode, scene.out.aem, scene.out.rule_action),
                    (mode::NORMAL, aem_status::GAVE_UP, NO_ACTION)
                );
            }
            _ => {
                if gave_up.is_some() {
                    // Cooling down: recognised and reported, not handled.
                    assert_eq!(
                        (scene.out.mode, scene.out.anomaly),
                        (mode::NORMAL, anomaly::PROLONGED_OCCLUSION)
                    );
                    assert_eq!(scene.out.aem, aem_status::GAVE_UP);
                    // The same occlusion going on is not a second loss instance.
                    assert_eq!(scene.out.cof.c_res, 1.0);
                }
            }
        }
    }
    let start = start.expect("rule 1 started");
    assert_eq!(gave_up, Some(start + limit));
}

#[test]
fn rule_one_escalates_to_rule_two_then_gives_up_at_the_total_limit() {
    let mut cfg = test_config(RuleSet::Both);
    cfg.aem.rule_one_max_frames = 40;
    cfg.aem.rule_two_max_frames = 100;
    cfg.aem.give_up_frames = 70;
    let window = cfg.acm.occlusion_window_frames as usize;
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, (27.0, 0.0), 20);
    let (mut start, mut switched, mut gave_up) = (None, None, None);
    for _ in 0..window + 150 {
        scene.occlude();
        let s = scene.step();
        let f = scene.frame - 1;
        match s.transition {
            Transition::Entered(_) => start = start.or(Some(f)),
            Transition::Switched {
                from: RuleId::One,
                to: RuleId::Two,
            } => {
                switched = Some(f);
                assert_eq!(
                    (scene.out.rule, scene.out.anomaly),
                    (rule::RULE_TWO, anomaly::PROLONGED_OCCLUSION)
                );
            }
            Transition::GaveUp => {
                gave_up = Some(f);
                break;
            }
            t => assert!(matches!(t, Transition::None), "unexpected {t:?}"),
        }
    }
    let start = start.expect("started");
    assert_eq!(switched, Some(start + 40));
    assert_eq!(gave_up, Some(start + 70));
}

#[test]
fn without_rules_the_acm_reports_anomalies_but_the_mode_stays_normal() {
    let cfg = test_config(RuleSet::None);
    let occl = cfg.acm.occlusion_window_frames as usize;
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, (27.0, 0.0), 20);
    for k in 0..occl + 20 {
        scene.occlude();
        let s = scene.step();
        assert_eq!(
            (scene.out.mode, scene.out.rule, scene.out.rule_action),
            (mode::NORMAL, rule::NONE, NO_ACTION)
        );
        let expected = if k + 1 >= occl {
            anomaly::PROLONGED_OCCLUSION
        } else {
            anomaly::NONE
        };
        assert_eq!(scene.out.anomaly, expected, "zero frame {k}");
        assert_eq!(s.transition, Transition::None);
    }
    // The COF still accounts for the unhandled occlusion: C_t grows from its onset.
    assert!(
        (scene.out.cof.c_t - (occl + 19) as f32 / 30.0).abs() < 1e-4,
        "{}",
        scene.out.cof.c_t
    );
    for _ in 0..40 {
        scene.set_peaks(&[(1, 0.5, (27.0, 0.0)), (2, 0.55, (30.0, 5.0))]);
        scene.step();
        assert_eq!(scene.out.mode, mode::NORMAL);
    }
    assert_eq!(scene.out.anomaly, anomaly::INTENSE_INTERFERENCE);
    assert_eq!(scene.out.aem, aem_status::IDLE);
}

/// Frames of ACM classes while a look-alike walks next to the target, the target's
/// cumulative similarity `target` and the look-alike's `look_alike`; the memory trusts the
/// look-alike's track with `dominance` (the target's: 1).
fn classes_beside_a_look_alike(
    acm: impl Fn(&mut crate::config::AcmConfig),
    target: f32,
    look_alike: f32,
    dominance: f32,
) -> Vec<AnomalyClass> {
    let mut cfg = test_config(RuleSet::Both);
    acm(&mut cfg.acm);
    let mut scene = Scene::new(cfg, Some(world(&[])), start_pose());
    track(&mut scene, (10.0, 0.0), 20);
    (0..40)
        .map(|_| {
            scene.set_peaks(&[(1, target, (10.0, 0.0)), (2, look_alike, (12.0, 1.0))]);
            scene.fused.tracked[1].dominance = dominance;
            scene.step().class
        })
        .collect()
}

#[test]
fn a_target_that_keeps_its_lead_in_a_contested_window_is_not_lost_to_interference() {
    // The look-alike scores within 90 % of the target (no dominance) but the target, locked
    // before, still leads: tracked, not lost.
    let kept = classes_beside_a_look_alike(|_| {}, 0.62, 0.6, 1.0);
    assert!(kept.iter().all(|&c| c == AnomalyClass::Normal), "{kept:?}");
    // Without the lead-change condition the contest alone is interference.
    let contest = classes_beside_a_look_alike(
        |a| a.interference_requires_lead_change = false,
        0.62,
        0.6,
        1.0,
    );
    assert!(
        contest.contains(&AnomalyClass::IntenseInterference),
        "{contest:?}"
    );
}

#[test]
fn a_look_alike_the_memory_does_not_trust_is_no_interference_when_weighted_by_dominance() {
    // A look-alike slightly stronger than the target. Weighted: a newcomer (dominance 0.3)
    // does not contest the target's track.
    let weighted = classes_beside_a_look_alike(|_| {}, 0.6, 0.62, 0.3);
    assert!(
        weighted.iter().all(|&c| c == AnomalyClass::Normal),
        "{weighted:?}"
    );
    // Unweighted, or a look-alike the memory trusts as much: it takes the lead and no peak
    // dominates.
    for classes in [
        classes_beside_a_look_alike(|a| a.weight_by_dominance = false, 0.6, 0.62, 0.3),
        classes_beside_a_look_alike(|_| {}, 0.6, 0.62, 1.0),
    ] {
        assert!(
            classes.contains(&AnomalyClass::IntenseInterference),
            "{classes:?}"
        );
    }
}

#[test]
fn rule_one_alone_recognises_interference_without_handling_it() {
    assert_interference_is_left_to_the_policy(test_config(RuleSet::RuleOne));
}

/// With `cfg`, interference beside a tracked target is recognised and reported, and the mode
/// stays normal throughout.
fn assert_interference_is_left_to_the_policy(cfg: CognitionConfig) {
    let mut scene = Scene::new(cfg, Some(world(&[])), start_pose());
    track(&mut scene, (10.0, 0.0), 20);
    let mut seen = false;
    for _ in 0..40 {
        scene.set_peaks(&[(1, 0.5, (10.0, 0.0)), (2, 0.55, (14.0, 3.0))]);
        scene.step();
        assert_eq!((scene.out.mode, scene.out.rule), (mode::NORMAL, rule::NONE));
        seen |= scene.out.anomaly == anomaly::INTENSE_INTERFERENCE;
    }
    assert!(seen, "interference recognised");
}

#[test]
fn an_empty_obstacle_map_makes_rule_one_climb_to_the_safe_height_and_say_so() {
    let mut cfg = test_config(RuleSet::RuleOne);
    // 20 m at 0.1 m per action: more than the default budget of Rule 1.
    cfg.aem.rule_one_max_frames = 600;
    let safe = cfg.rule_one.safe_height_m;
    let vstep = shared_types::geometry::ActionSteps::default().vertical_m;
    let window = cfg.acm.occlusion_window_frames as usize;
    let mut scene = Scene::new(cfg, Some(world(&[])), start_pose());
    track(&mut scene, (12.0, 0.0), 20);
    let mut notice = None;
    for _ in 0..window {
        scene.occlude();
        let s = scene.step();
        notice = notice.or(s.notice);
    }
    assert_eq!(notice, Some(Notice::RuleOneNoObstacles));
    assert_eq!(scene.cog.plan().map(|p| p.route), Some(Route::SafeHeight));
    let climbs = ((safe - start_pose().z) / vstep).ceil() as usize;
    // The entry frame already climbed once.
    for _ in 1..climbs {
        scene.occlude();
        scene.step();
        assert_eq!(
            FlightAction::from_index(scene.out.rule_action),
            Some(FlightAction::Up)
        );
    }
    assert!(
        (scene.pose().z - safe).abs() <= vstep / 2.0,
        "z = {}",
        scene.pose().z
    );
    // Then it moves horizontally, never above the ceiling.
    scene.occlude();
    scene.step();
    assert_ne!(
        FlightAction::from_index(scene.out.rule_action),
        Some(FlightAction::Up)
    );
    assert!(scene.trail.iter().all(|p| p.z <= bounds().z_max - 1.0));
}

#[test]
fn without_any_world_map_rule_one_only_climbs_and_turns() {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.aem.rule_one_max_frames = 600;
    let window = cfg.acm.occlusion_window_frames as usize;
    let safe = cfg.rule_one.safe_height_m;
    let mut scene = Scene::new(cfg, None, start_pose());
    track(&mut scene, (12.0, 5.0), 20);
    let mut notice = None;
    // 20 m of climb at the default 0.1 m per action, and some turning.
    for _ in 0..window + 260 {
        scene.occlude();
        notice = notice.or(scene.step().notice);
    }
    assert_eq!(notice, Some(Notice::RuleOneNoWorldMap));
    let start = scene.trail[0];
    assert!(
        scene.trail.iter().all(|p| p.x == start.x && p.y == start.y),
        "no horizontal motion without bounds"
    );
    assert!((scene.pose().z - safe).abs() <= 0.25);
}

#[test]
fn a_rule_two_path_through_a_new_obstacle_is_corrected_by_the_safety_check() {
    // The recorded way back crosses a vehicle that has parked on it since.
    let mut cfg = test_config(RuleSet::RuleTwo);
    cfg.rule_two.shortcut = false;
    let safety_cfg = cfg.safety.clone();
    let mut scene = Scene::new(cfg, Some(world(&[])), start_pose());
    let target = (10.0, 0.0);
    for _ in 0..10 {
        scene.see_target(target, 0.8);
        scene.step();
    }
    for _ in 0..30 {
        scene.set_peaks(&[(1, 0.5, target), (2, 0.55, (10.0, 20.0))]);
        scene.fused.pose.y += 2.0; // the policy flies off north
        scene.step();
        if scene.out.mode == mode::ANOMALY {
            break;
        }
    }
    assert_eq!(scene.out.rule, rule::RULE_TWO);
    assert!(
        scene.pose().y > 10.0,
        "far enough from the landmark to park a vehicle between"
    );
    let vehicle = Obstacle {
        id: 9,
        kind: shared_types::obstacle_kind::VEHICLE,
        cx: 0.0,
        cy: scene.pose().y / 2.0,
        radius: 1.5,
        height: 30.0,
    };
    scene
        .cog
        .set_world(&world(&[vehicle]))
        .expect("valid world");
    let view = scene.cog.world().cloned().expect("world");
    let mut corrected = 0;
    for _ in 0..150 {
        scene.set_peaks(&[(1, 0.5, target), (2, 0.55, (10.0, 20.0))]);
        let s = scene.step();
        corrected += usize::from(!matches!(s.safety, SafetyOutcome::Clear));
        assert_eq!(
            safety::violation(&scene.pose(), Some(&view), &safety_cfg),
            0.0,
            "{:?}",
            scene.pose()
        );
    }
    assert!(
        corrected > 0,
        "the naive retrace would have flown into the vehicle"
    );
}

#[test]
fn a_rule_goal_beyond_the_bounds_margin_stops_at_the_margin() {
    // The landmark was recorded from a pose inside the margin (the policy flew there).
    let mut cfg = test_config(RuleSet::RuleTwo);
    cfg.aem.rule_two_max_frames = 2000;
    cfg.aem.give_up_frames = 2000;
    let margin = cfg.safety.bounds_margin_m;
    let b = bounds();
    let edge = UavPose {
        x: b.x_max - margin / 4.0,
        y: 0.0,
        z: 10.0,
        yaw: 0.0,
    };
    let mut scene = Scene::new(cfg, Some(world(&[])), edge);
    for _ in 0..10 {
        scene.see_target((b.x_max - 10.0, 5.0), 0.8);
        scene.step();
    }
    for _ in 0..40 {
        scene.set_peaks(&[(1, 0.5, (90.0, 5.0)), (2, 0.55, (80.0, -5.0))]);
        scene.fused.pose.x -= 0.6;
        scene.step();
        if scene.out.mode == mode::ANOMALY {
            break;
        }
    }
    assert_eq!(scene.out.rule, rule::RULE_TWO);
    for _ in 0..80 {
        scene.set_peaks(&[(1, 0.5, (90.0, 5.0)), (2, 0.55, (80.0, -5.0))]);
        scene.step();
    }
    let max_x = scene
        .trail
        .iter()
        .skip(1)
        .map(|p| p.x)
        .fold(f32::MIN, f32::max);
    assert!(
        max_x <= b.x_max - margin,
        "flew to x = {max_x}, beyond {}",
        b.x_max - margin
    );
    assert!(scene
        .stats
        .iter()
        .any(|s| !matches!(s.safety, SafetyOutcome::Clear)));
}

#[test]
fn the_safety_check_replaces_a_move_out_of_bounds_with_the_closest_safe_one_or_holds() {
    let cfg = SafetyConfig::default();
    let steps = shared_types::geometry::ActionSteps::default();
    let (view, _) = WorldView::from_map(&world(&[])).expect("valid");
    let b = bounds();
    let pose = UavPose {
        x: b.x_max - cfg.bounds_margin_m - 0.1,
        y: 0.0,
        z: 10.0,
        yaw: 0.0,
    };
    // Forward-left (0.106 m forward) would cross x_max - margin; pure left keeps the left component.
    let (a, o) = safety::filter(&pose, FlightAction::UpLeft, Some(&view), &cfg, &steps);
    assert_eq!(a, Some(FlightAction::Left));
    assert_eq!(
        o,
        SafetyOutcome::Replaced {
            wanted: FlightAction::UpLeft,
            chosen: FlightAction::Left
        }
    );
    // Straight at the wall: nothing safe keeps any of its direction.
    let (a, o) = safety::filter(&pose, FlightAction::Forward, Some(&view), &cfg, &steps);
    assert_eq!(a, None);
    assert_eq!(
        o,
        SafetyOutcome::Held {
            wanted: FlightAction::Forward
        }
    );
    // Rotations are always allowed.
    let (a, _) = safety::filter(&pose, FlightAction::RotateLeft, Some(&view), &cfg, &steps);
    assert_eq!(a, Some(FlightAction::RotateLeft));
    // Into an obstacle from the side.
    let (view, _) = WorldView::from_map(&world(&[building(5.0, 0.0, 2.0, 20.0)])).expect("valid");
    let near = UavPose {
        x: 5.0 - 2.0 - cfg.obstacle_margin_m - 0.1,
        y: 0.0,
        z: 10.0,
        yaw: 0.0,
    };
    let (a, _) = safety::filter(&near, FlightAction::Forward, Some(&view), &cfg, &steps);
    assert_eq!(a, None);
    let (a, _) = safety::filter(&near, FlightAction::UpRight, Some(&view), &cfg, &steps);
    assert_eq!(a, Some(FlightAction::Right));
}

#[test]
fn a_new_episode_or_an_earlier_frame_resets_the_state() {
    let cfg = test_config(RuleSet::Both);
    let window = cfg.acm.occlusion_window_frames as usize;
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, (27.0, 0.0), 20);
    for _ in 0..window + 2 {
        scene.occlude();
        scene.step();
    }
    assert_eq!(scene.out.mode, mode::ANOMALY);
    // Next episode: normal again, and the zero-map run starts from scratch.
    scene.fused.header.episode += 1;
    scene.frame = 0;
    scene.occlude();
    let s = scene.step();
    assert!(s.reset);
    assert_eq!(
        (scene.out.mode, scene.out.aem, scene.out.anomaly),
        (mode::NORMAL, aem_status::IDLE, anomaly::NONE)
    );
    assert_eq!(scene.out.cof.j_n, 0.0);
    let s = scene.step();
    assert!(!s.reset, "frame 1 follows frame 0");
    // A frame id going back within the episode also resets.
    scene.frame = 0;
    let s = scene.step();
    assert!(s.reset);
}

#[test]
fn a_non_finite_pose_gives_a_hold_and_bad_values_are_guarded() {
    let cfg = test_config(RuleSet::Both);
    let mut scene = Scene::new(cfg, None, start_pose());
    scene.see_target((5.0, 0.0), 0.8);
    scene.fused.pose.x = f32::NAN;
    scene.fused.header.frame_id = 0;
    let r = scene.cog.decide(&scene.fused, &mut scene.out);
    assert!(matches!(
        r,
        Err(CognitionError::NonFinitePose { frame_id: 0, .. })
    ));
    assert_eq!(
        (
            scene.out.mode,
            scene.out.rule,
            scene.out.rule_action,
            scene.out.policy_state_len
        ),
        (mode::ANOMALY, rule::HOLD, NO_ACTION, 0)
    );
    scene.fused.pose = start_pose();
    scene.fused.raw[3] = f32::NAN;
    scene.fused.tracked[0].cumulative = f32::INFINITY;
    scene.fused.n_tracked = 99;
    scene.fused.landmark.x = f32::NAN;
    let s = scene.step();
    // One NaN cell, the bad tracked peak, the impossible count and the bad landmark.
    assert_eq!(s.guarded, 4);
    assert_eq!(scene.out.mode, mode::NORMAL);
}

#[test]
fn a_memory_restarted_mid_episode_makes_cognition_hold_until_its_history_is_full() {
    let cfg = test_config(RuleSet::Both);
    let mut scene = Scene::new(cfg, None, start_pose());
    scene.fused.history_len = shared_types::HISTORY as u32;
    track(&mut scene, (5.0, 0.0), 20);
    // The memory comes back empty-handed: the UAV holds while its history refills.
    scene.fused.history_restarted = 1;
    for len in 1..shared_types::HISTORY as u32 {
        scene.fused.history_len = len;
        scene.see_target((5.0, 0.0), 0.8);
        let s = scene.step();
        assert!(s.held_for_history, "history of {len}");
        assert_eq!(
            (scene.out.mode, scene.out.rule, scene.out.rule_action),
            (mode::ANOMALY, rule::HOLD, NO_ACTION)
        );
    }
    scene.fused.history_len = shared_types::HISTORY as u32;
    let s = scene.step();
    assert!(!s.held_for_history);
    assert_eq!((scene.out.mode, scene.out.rule), (mode::NORMAL, rule::NONE));
    // A memory without history (EL(EA)'s passthrough) is never held for it.
    scene.fused.passthrough = 1;
    scene.fused.history_len = 0;
    assert!(!scene.step().held_for_history);
}

#[test]
fn the_decision_carries_the_pose_and_the_policy_state() {
    let cfg = test_config(RuleSet::Both);
    let pose = UavPose {
        x: 1.5,
        y: -2.0,
        z: 12.0,
        yaw: 0.3,
    };
    let mut scene = Scene::new(cfg, None, pose);
    scene.see_target((5.0, 0.0), 0.8);
    scene.fused.header.episode = 3;
    scene.step();
    assert_eq!(scene.out.pose, pose);
    assert_eq!(scene.out.header.episode, 3);
    assert_eq!(scene.out.policy_state_len as usize, POLICY_STATE_DIM);
    assert_eq!(
        &scene.out.policy_state[layout::P_T..layout::P_H],
        &[1.5, -2.0, 12.0, 0.3]
    );
    assert_eq!(scene.out.policy_state[layout::S_O + TARGET_CELL], 0.8);
    // J_n: one normal frame with a single peak of 0.8, r_m = v1.
    assert!((scene.out.cof.j_n - 0.8).abs() < 1e-6);
}

#[test]
fn the_config_reads_the_rule_set_by_its_names_and_refuses_unknown_keys() {
    for (name, rules) in [
        ("none", RuleSet::None),
        ("rule1", RuleSet::RuleOne),
        ("rule2", RuleSet::RuleTwo),
        ("both", RuleSet::Both),
    ] {
        let c: CognitionConfig = toml::from_str(&format!(
            "rules = \"{name}\"\n[acm]\nocclusion_window_frames = 90\n"
        ))
        .expect("parses");
        assert_eq!(c.rules, rules);
        assert_eq!(c.acm.occlusion_window_frames, 90);
        assert_eq!(
            c.acm.interference_window_frames,
            AcmConfig::default().interference_window_frames
        );
    }
    assert!(toml::from_str::<CognitionConfig>("rules = \"rule3\"").is_err());
    assert!(toml::from_str::<CognitionConfig>("[aem]\ntheta = 0.5\nthetta = 1.0\n").is_err());
    let bad = CognitionConfig {
        acm: AcmConfig {
            intense_similarity_ratio: 1.5,
            ..AcmConfig::default()
        },
        ..CognitionConfig::default()
    };
    let e = Cognition::new(bad).expect_err("refused");
    assert_eq!(e.field, "acm.intense_similarity_ratio");
    assert_eq!(
        CognitionConfig::default().acm.occlusion_window_frames,
        300,
        "the paper's 10 s at 30 fps"
    );
}

use crate::config::{AcmConfig, SafetyConfig};

/// Counts heap allocations made by the current thread (the test binary's allocator).
struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

// SAFETY: every call is forwarded unchanged to the system allocator; the counter is a
// const-initialised thread-local Cell, which never allocates.
unsafe impl std::alloc::GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's layout contract is passed on as is.
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static COUNTING: CountingAllocator = CountingAllocator;

fn allocations() -> usize {
    ALLOCATIONS.with(|c| c.get())
}

/// A building between the UAV and where the target will hide, and room reserved in the
/// scene's own records so that only `decide` can allocate.
fn scene_for_counting(cfg: CognitionConfig) -> Scene {
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    scene.trail.reserve(1000);
    scene.stats.reserve(1000);
    scene
}

#[test]
fn deciding_a_frame_never_allocates_not_even_when_a_rule_plans() {
    let cfg = test_config(RuleSet::Both);
    let window = cfg.acm.occlusion_window_frames as usize;
    let mut scene = scene_for_counting(cfg);
    let probe = allocations();
    drop(std::hint::black_box(Vec::<u8>::with_capacity(16)));
    assert_eq!(allocations(), probe + 1, "the counter sees allocations");
    let before = allocations();
    for _ in 0..20 {
        scene.see_target((27.0, 0.0), 0.8);
        scene.step();
    }
    for _ in 0..window + 30 {
        scene.occlude();
        scene.step();
    }
    assert_eq!(scene.out.rule, rule::RULE_ONE);
    scene.set_peaks(&[(2, 0.8, (27.0, 0.0))]);
    scene.step();
    for _ in 0..40 {
        scene.set_peaks(&[(2, 0.5, (27.0, 0.0)), (3, 0.55, (30.0, 4.0))]);
        scene.step();
    }
    assert_eq!(scene.out.rule, rule::RULE_TWO);
    assert_eq!(allocations(), before, "decide allocated");
}

/// The step sizes in force come with the world map (`cel::WorldMap/v2`): the same low, wide
/// obstacle is crossed over when climbing is cheap and gone round when the simulator's
/// vertical step is tiny (a scenario's `[steps]`), because Rule 1 counts each route in the
/// actions it takes.
#[test]
fn the_world_maps_step_sizes_change_what_rule_one_plans() {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.acm.occlusion_window_frames = 5;
    // Over it means climbing 1 m from the start altitude of 10 m (8 m + 3 m margin): 10
    // actions at 0.1 m, 500 at 0.002 m, against about 300 more for the way round.
    let low = building(25.0, 0.0, 12.0, 8.0);
    let plan_with = |vertical_m: f32| {
        let mut map = world(&[low]);
        map.steps.vertical_m = vertical_m;
        let mut scene = Scene::new(cfg.clone(), Some(map), start_pose());
        assert_eq!(scene.cog.steps().vertical_m, vertical_m);
        track(&mut scene, (38.0, 0.0), 12);
        for _ in 0..5 {
            scene.occlude();
            scene.step();
        }
        scene.cog.plan().map(|p| p.route)
    };
    assert_eq!(plan_with(0.1), Some(Route::Over));
    assert_eq!(plan_with(0.002), Some(Route::Around));
}

/// Route "watch": Rule 1 climbs towards the watch altitude while it keeps the target's last
/// position at the image centre.
#[test]
fn rule_one_watch_climbs_and_keeps_the_predicted_target_in_view() {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.acm.occlusion_window_frames = 5;
    cfg.rule_one.route = RouteChoice::Watch;
    cfg.rule_one.watch_altitude_m = 20.0;
    cfg.aem.rule_one_max_frames = 600;
    let tree = building(25.0, 0.0, 3.0, 6.0);
    let mut scene = Scene::new(cfg, Some(world(&[tree])), start_pose());
    track(&mut scene, (22.0, 0.0), 12);
    for _ in 0..250 {
        scene.occlude();
        scene.step();
    }
    let plan = scene.cog.plan().expect("rule 1 in force");
    assert_eq!(plan.route, Route::Watch);
    let p = scene.pose();
    assert!(p.z > 19.0, "climbed towards the watch altitude: {p:?}");
    let estimate = plan.target_estimate.expect("estimate");
    let cam = scene.fused.camera;
    let (u, v) = shared_types::geometry::world_to_pixel(&p, &cam, [estimate.0, estimate.1, 1.1])
        .expect("in front of the camera");
    assert!(
        (u - cam.cx).abs() < 0.2 * cam.cx * 2.0 && (v - cam.cy).abs() < 0.2 * cam.cy * 2.0,
        "the estimate at pixel ({u}, {v})"
    );
}

/// Route "watch" with `watch_rearm_s`: a target seen again (the watch comes down towards it)
/// and then lost again sends the watch back up; without it the watch stays down.
#[test]
fn rule_one_watch_climbs_again_when_the_target_it_came_down_for_is_lost_again() {
    let run = |rearm_s: f32| {
        let mut cfg = test_config(RuleSet::RuleOne);
        cfg.acm.occlusion_window_frames = 5;
        cfg.rule_one.route = RouteChoice::Watch;
        cfg.rule_one.watch_altitude_m = 20.0;
        cfg.rule_one.watch_rearm_s = rearm_s;
        cfg.aem.rule_one_max_frames = 900;
        cfg.aem.give_up_frames = 900;
        let tree = building(25.0, 0.0, 3.0, 6.0);
        let mut scene = Scene::new(cfg, Some(world(&[tree])), start_pose());
        track(&mut scene, (22.0, 0.0), 12);
        for _ in 0..150 {
            scene.occlude();
            scene.step();
        }
        let high = scene.pose().z;
        // Seen for a moment (the watch turns back down), then hidden again.
        for _ in 0..30 {
            scene.see_target((24.0, 1.0), 0.9);
            scene.step();
        }
        let after_sighting = scene.pose().z;
        for _ in 0..150 {
            scene.occlude();
            scene.step();
        }
        assert_eq!(scene.out.rule, rule::RULE_ONE, "still handling");
        (high, after_sighting, scene.pose().z)
    };
    let (high, down, stays) = run(0.0);
    assert!(
        down < high,
        "the sighting brings the watch down: {high} -> {down}"
    );
    assert!(
        stays <= down + 0.01,
        "without re-arming it stays down: {down} -> {stays}"
    );
    let (_, down, climbs) = run(1.0);
    assert!(
        climbs > down + 2.0 && climbs > 19.0,
        "re-armed it climbs again: {down} -> {climbs}"
    );
}

/// Route "watch": when the target shows again, Rule 1 keeps control, follows it and brings the
/// UAV back down to the altitude it took over at; only then does the AEM hand back.
#[test]
fn rule_one_watch_hands_back_only_after_bringing_the_uav_back_down() {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.acm.occlusion_window_frames = 5;
    cfg.rule_one.route = RouteChoice::Watch;
    cfg.rule_one.watch_altitude_m = 20.0;
    cfg.aem.rule_one_max_frames = 900;
    let tree = building(25.0, 0.0, 3.0, 6.0);
    let mut scene = Scene::new(cfg, Some(world(&[tree])), start_pose());
    let start_z = scene.pose().z;
    track(&mut scene, (22.0, 0.0), 12);
    for _ in 0..150 {
        scene.occlude();
        scene.step();
    }
    assert!(
        scene.pose().z > start_z + 5.0,
        "climbed: {:?}",
        scene.pose()
    );
    // The target is back in view: the rule stays in force while the UAV is high.
    let mut handed_back_at = None;
    for i in 0..400 {
        scene.see_target((24.0, 1.0), 0.9);
        scene.step();
        if scene.out.mode == mode::NORMAL {
            handed_back_at = Some(i);
            break;
        }
        assert_eq!(scene.out.rule, rule::RULE_ONE);
    }
    assert!(handed_back_at.is_some_and(|i| i > 10), "{handed_back_at:?}");
    assert!(
        scene.pose().z <= start_z + 1.0 + 1e-3,
        "handed back at {:?}",
        scene.pose()
    );
}

/// Rule 1's watch (from 20 m) with budgets of 150 frames, configured further by `configure`,
/// over a world with one tree the tracked target walks towards; the scene and its start
/// altitude.
fn budgeted_watch_scene(configure: impl FnOnce(&mut CognitionConfig)) -> (Scene, f32) {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.acm.occlusion_window_frames = 5;
    cfg.rule_one.route = RouteChoice::Watch;
    cfg.rule_one.watch_altitude_m = 20.0;
    cfg.aem.rule_one_max_frames = 150;
    cfg.aem.give_up_frames = 150;
    configure(&mut cfg);
    let tree = building(25.0, 0.0, 3.0, 6.0);
    let mut scene = Scene::new(cfg, Some(world(&[tree])), start_pose());
    let start_z = scene.pose().z;
    track(&mut scene, (22.0, 0.0), 12);
    (scene, start_z)
}

/// `aem.return_grace_frames`: a target found again just before Rule 1's budgets run out is
/// given up high up without the grace, and handed back once the watch has brought the UAV back
/// down with it.
#[test]
fn a_watch_bringing_a_target_found_late_back_down_hands_it_back_within_its_grace() {
    let run = |grace: u32| {
        let (mut scene, start_z) = budgeted_watch_scene(|c| c.aem.return_grace_frames = grace);
        for _ in 0..145 {
            scene.occlude();
            let s = scene.step();
            assert_ne!(s.transition, Transition::GaveUp, "gave up while hidden");
        }
        assert!(
            scene.pose().z > start_z + 5.0,
            "climbed: {:?}",
            scene.pose()
        );
        let mut end = None;
        for _ in 0..400 {
            scene.see_target((24.0, 1.0), 0.9);
            let s = scene.step();
            if matches!(s.transition, Transition::Recovered | Transition::GaveUp) {
                end = Some(s.transition);
                break;
            }
        }
        (end, scene.pose().z - start_z)
    };
    let (without, height) = run(0);
    assert_eq!(without, Some(Transition::GaveUp));
    assert!(height > 1.0, "given up {height} m above the start");
    let (with, height) = run(300);
    assert_eq!(with, Some(Transition::Recovered));
    assert!(
        height <= 1.0 + 1e-3,
        "handed back {height} m above the start"
    );
}

/// `aem.descend_after_give_up_frames`: a target seen after Rule 1 gave up high up is left to
/// the policy up there without it; with it, Rule 1's watch takes over, keeps the target in view
/// and brings the UAV back down to the altitude it took over at, then hands back.
#[test]
fn a_target_seen_after_a_give_up_high_up_is_brought_back_down_before_the_hand_back() {
    let run = |descend: u32| {
        let (mut scene, start_z) =
            budgeted_watch_scene(|c| c.aem.descend_after_give_up_frames = descend);
        let mut gave_up = false;
        for _ in 0..200 {
            scene.occlude();
            gave_up |= scene.step().transition == Transition::GaveUp;
        }
        assert!(gave_up, "the AEM gave up while the target was hidden");
        let high = scene.pose().z - start_z;
        assert!(high > 5.0, "given up {high} m above the start");
        let mut transitions = Vec::new();
        for _ in 0..400 {
            scene.see_target((24.0, 1.0), 0.9);
            let s = scene.step();
            if s.transition != Transition::None {
                transitions.push(s.transition);
            }
            if s.transition == Transition::Recovered {
                break;
            }
        }
        (transitions, scene.out.mode, scene.pose().z - start_z)
    };
    let (transitions, mode_now, height) = run(0);
    assert!(transitions.is_empty(), "{transitions:?}");
    assert_eq!(mode_now, mode::NORMAL);
    assert!(
        height > 5.0,
        "left to the policy {height} m above the start"
    );
    let (transitions, mode_now, height) = run(300);
    assert_eq!(
        transitions,
        [Transition::Entered(RuleId::One), Transition::Recovered]
    );
    assert_eq!(mode_now, mode::NORMAL);
    assert!(
        height <= 1.0 + 1e-3,
        "handed back {height} m above the start"
    );
    // Too few frames to come down: one descent, given up high, and no second one after it.
    let (transitions, mode_now, height) = run(20);
    assert_eq!(
        transitions,
        [Transition::Entered(RuleId::One), Transition::GaveUp]
    );
    assert_eq!(mode_now, mode::NORMAL);
    assert!(
        height > 3.0,
        "left to the policy {height} m above the start"
    );
}

/// A world with one building at (20, 0), the target tracked at (14, 0) for 20 frames.
fn tracked_beside_a_building(cfg: CognitionConfig) -> Scene {
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, (14.0, 0.0), 20);
    scene
}

/// The target gate: the target goes under cover while a look-alike far from it stays in view.
/// Without the gate the look-alike takes the lead and the state stays normal; with it, the
/// empty gate is prolonged occlusion and Rule 1 takes over.
#[test]
fn a_look_alike_far_from_the_target_does_not_hide_its_occlusion_from_the_gated_acm() {
    let run = |gate_m: f32| {
        let mut cfg = test_config(RuleSet::Both);
        cfg.acm.target_gate_m = gate_m;
        let window = cfg.acm.occlusion_window_frames as usize;
        let mut scene = tracked_beside_a_building(cfg);
        // The target is hidden; a look-alike 8 m to the side is the only peak.
        let mut classes = Vec::new();
        for _ in 0..window + 5 {
            scene.set_peaks(&[(2, 0.8, (14.0, 8.0))]);
            scene.fused.landmark.x = 14.0;
            scene.fused.landmark.y = 8.0;
            classes.push(scene.step().class);
        }
        (scene, classes)
    };
    let (_, ungated) = run(0.0);
    assert!(
        ungated.iter().all(|&c| c == AnomalyClass::Normal),
        "{ungated:?}"
    );
    let (scene, gated) = run(3.0);
    assert_eq!(gated.last(), Some(&AnomalyClass::ProlongedOcclusion));
    assert_eq!(
        (scene.out.mode, scene.out.rule),
        (mode::ANOMALY, rule::RULE_ONE)
    );
    // The gate also widens while the target stays unseen, but never past its limit.
    assert!(
        gated[..scene.cog.config().acm.occlusion_window_frames as usize - 1]
            .iter()
            .all(|&c| c == AnomalyClass::Normal)
    );
}

/// `rule_two.lost_among_look_alikes_share`: the target tracked at (14, 0) is gone from the
/// gate for the occlusion window while `look_alike` says whether a look-alike 8 m to the side
/// is the only peak (else the map is empty).
fn gone_from_the_gate(rules: RuleSet, share: f32, look_alike: bool) -> Scene {
    let mut cfg = test_config(rules);
    cfg.acm.target_gate_m = 3.0;
    cfg.rule_two.on_interference = false;
    cfg.rule_two.lost_among_look_alikes_share = share;
    let window = cfg.acm.occlusion_window_frames as usize;
    let mut scene = tracked_beside_a_building(cfg);
    for _ in 0..window + 5 {
        if look_alike {
            scene.set_peaks(&[(2, 0.8, (14.0, 8.0))]);
        } else {
            scene.occlude();
        }
        scene.step();
    }
    scene
}

/// Rule 2 for a target lost among look-alikes (docs/cognition.md): an absence of the target
/// with only look-alikes on the map is Rule 2's, one with an empty map stays Rule 1's, and
/// with the share at 0 every absence is Rule 1's, as before. Once the map has been empty for
/// most of the absence, Rule 2 hands over to Rule 1.
#[test]
fn a_target_lost_among_look_alikes_is_rule_twos_and_one_lost_from_an_empty_map_rule_ones() {
    let handled_by = |rules, share, look_alike| {
        let scene = gone_from_the_gate(rules, share, look_alike);
        (scene.out.mode, scene.out.rule)
    };
    let one = (mode::ANOMALY, rule::RULE_ONE);
    let two = (mode::ANOMALY, rule::RULE_TWO);
    assert_eq!(handled_by(RuleSet::Both, 0.5, true), two);
    assert_eq!(handled_by(RuleSet::Both, 0.5, false), one);
    assert_eq!(handled_by(RuleSet::Both, 0.0, true), one);
    assert_eq!(handled_by(RuleSet::RuleTwo, 0.5, true), two);
    // Without Rule 1, an absence from an empty map is left to the policy.
    assert_eq!(
        handled_by(RuleSet::RuleTwo, 0.5, false),
        (mode::NORMAL, rule::NONE)
    );

    let mut scene = gone_from_the_gate(RuleSet::Both, 0.5, true);
    let mut transitions = Vec::new();
    for _ in 0..60 {
        scene.occlude();
        transitions.push(scene.step().transition);
    }
    let switched = Transition::Switched {
        from: RuleId::Two,
        to: RuleId::One,
    };
    let at = transitions.iter().position(|t| *t == switched);
    // 35 frames among look-alikes, then the share falls below a half after 36 empty ones.
    assert_eq!(at, Some(35), "{transitions:?}");
    assert_eq!(scene.out.rule, rule::RULE_ONE);
}

/// Rule 1 with the target gate (3 m) over a world with one building, configured further by
/// `configure`.
fn gated_scene(configure: impl FnOnce(&mut CognitionConfig)) -> Scene {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.acm.target_gate_m = 3.0;
    configure(&mut cfg);
    Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    )
}

/// Known distractors: a look-alike tracked beside the target is remembered, so when the target
/// goes under cover and the look-alike, inside the widened gate, is the only peak, it is not
/// taken for the target: the empty gate is prolonged occlusion. A track that appears only
/// later (the target coming out) is still accepted.
#[test]
fn a_look_alike_seen_beside_the_target_is_never_taken_for_it_once_the_target_is_hidden() {
    let run = |separation_m: f32| {
        let mut scene = gated_scene(|c| c.acm.distractor_separation_m = separation_m);
        let window = scene.cog.config().acm.occlusion_window_frames as usize;
        // The target (id 1) leads; a weaker look-alike (id 2) walks 2.5 m beside it.
        for _ in 0..20 {
            scene.set_peaks(&[(1, 0.8, (14.0, 0.0)), (2, 0.3, (14.0, 2.5))]);
            scene.fused.landmark.x = 14.0;
            scene.fused.landmark.y = 0.0;
            scene.fused.landmark.valid = 1;
            scene.step();
            assert_eq!(scene.out.mode, mode::NORMAL);
        }
        // The target is hidden; the look-alike, inside the gate, is the only peak.
        let mut classes = Vec::new();
        for _ in 0..window + 5 {
            scene.set_peaks(&[(2, 0.8, (14.0, 2.5))]);
            classes.push(scene.step().class);
        }
        (scene, classes)
    };
    let (_, off) = run(0.0);
    assert!(
        !off.contains(&AnomalyClass::ProlongedOcclusion)
            && off.last() == Some(&AnomalyClass::Normal),
        "{off:?}"
    );
    let (mut scene, on) = run(2.0);
    assert_eq!(on.last(), Some(&AnomalyClass::ProlongedOcclusion), "{on:?}");
    assert_eq!(scene.out.rule, rule::RULE_ONE);
    assert_eq!(scene.cog.acm().known_distractors(), &[2]);
    // A new track near the prediction is the target coming out: Rule 1 hands back.
    let mut handed_back = false;
    for _ in 0..60 {
        scene.set_peaks(&[(3, 0.9, (14.5, 0.5)), (2, 0.3, (14.0, 2.5))]);
        scene.step();
        if scene.out.mode == mode::NORMAL {
            handed_back = true;
            break;
        }
    }
    assert!(handed_back, "the new track was not taken for the target");
}

/// Refused distractors: a look-alike the gate refuses frame after frame while the target is
/// hidden is remembered, so the widening gate does not take it for the target once it reaches
/// it. Without the option it does. Numbered anew by the memory after a fade, where it was, it
/// is still remembered. A track that appears only later, near the prediction, is still the
/// target.
#[test]
fn a_look_alike_the_gate_refused_frame_after_frame_is_not_taken_for_the_target_when_the_gate_reaches_it(
) {
    let run = |refused_frames: u32| {
        let mut scene = gated_scene(|c| {
            c.acm.target_gate_max_m = 15.0;
            c.acm.distractor_refused_frames = refused_frames;
        });
        for _ in 0..20 {
            scene.see_target((14.0, 0.0), 0.8);
            scene.step();
            assert_eq!(scene.out.mode, mode::NORMAL);
        }
        // The target is hidden; a look-alike 10 m off is the only peak. The gate (3 m, widening
        // 1.5 m/s) reaches it after about 4.7 s.
        scene.fused.landmark.valid = 0;
        let mut classes = Vec::new();
        for _ in 0..300 {
            scene.set_peaks(&[(2, 0.8, (14.0, 10.0))]);
            classes.push(scene.step().class);
        }
        (scene, classes)
    };
    let (_, off) = run(0);
    assert_eq!(off.last(), Some(&AnomalyClass::Normal), "{off:?}");
    let (mut scene, on) = run(30);
    assert!(
        on[200..]
            .iter()
            .all(|&c| c == AnomalyClass::ProlongedOcclusion),
        "{on:?}"
    );
    assert_eq!(scene.cog.acm().known_distractors(), &[2]);
    // Its peak fades for a moment and the memory numbers it anew: still the distractor.
    for _ in 0..5 {
        scene.occlude();
        scene.step();
    }
    for _ in 0..60 {
        scene.set_peaks(&[(4, 0.8, (14.3, 10.4))]);
        assert_eq!(scene.step().class, AnomalyClass::ProlongedOcclusion);
    }
    assert_eq!(scene.cog.acm().known_distractors(), &[2, 4]);
    let mut found = false;
    for _ in 0..60 {
        scene.set_peaks(&[(3, 0.9, (14.5, 0.5)), (4, 0.8, (14.3, 10.4))]);
        if scene.step().class == AnomalyClass::Normal {
            found = true;
            break;
        }
    }
    assert!(
        found,
        "the new track near the prediction was not taken for the target"
    );
}

/// The gate's lead (`acm.target_gate_lead`): on, the circle moves on along the target's
/// heading, so a target that turned back under cover is refused where it comes out behind its
/// last sighting; off, the circle stays on the last sighting and takes it.
#[test]
fn without_the_lead_the_gate_takes_a_target_that_turned_back_under_cover() {
    let run = |lead: bool| {
        let mut scene = gated_scene(|c| c.acm.target_gate_lead = lead);
        // The target walks along +x at 1.2 m/s.
        for k in 0..60 {
            scene.see_target((14.0 + 0.04 * k as f32, 0.0), 0.8);
            scene.step();
        }
        // Hidden for 2 s; then a new track 4.4 m behind the last sighting.
        scene.fused.landmark.valid = 0;
        for _ in 0..60 {
            scene.occlude();
            scene.step();
        }
        let mut taken = false;
        for _ in 0..15 {
            scene.set_peaks(&[(3, 0.9, (12.0, 0.0))]);
            if scene.step().class == AnomalyClass::Normal {
                taken = true;
            }
        }
        taken
    };
    assert!(!run(true), "the led gate took a track behind the target");
    assert!(
        run(false),
        "the gate without lead refused the target that turned back"
    );
}

/// With the gate, Rule 1 hands back only when a peak inside the gate leads again: a look-alike
/// far off does not end the handling, the target reappearing near its predicted position does.
#[test]
fn with_the_gate_only_the_target_reappearing_near_its_prediction_ends_rule_one() {
    let mut scene = rule_one_in_force(RuleSet::RuleOne, (14.0, 0.0), |c| {
        c.acm.target_gate_m = 3.0;
        c.acm.target_gate_max_m = 5.0;
    });
    for _ in 0..60 {
        scene.set_peaks(&[(2, 0.9, (14.0, 12.0))]);
        let s = scene.step();
        assert_ne!(s.transition, Transition::Recovered);
        assert_eq!(
            scene.out.rule,
            rule::RULE_ONE,
            "a far look-alike ended rule 1"
        );
    }
    let mut recovered = false;
    for _ in 0..60 {
        scene.set_peaks(&[(3, 0.9, (15.0, 1.0))]);
        if scene.step().transition == Transition::Recovered {
            recovered = true;
            break;
        }
    }
    assert!(recovered, "the target inside the gate ended rule 1");
}

/// Rule 2's watch (`rule_two.route = "watch"`): in interference it stays with the peak the
/// target gate holds, walking on, instead of flying back to the landmark, and hands back once
/// that peak dominates again.
#[test]
fn rule_two_watch_keeps_the_gated_peak_centred_instead_of_flying_back() {
    let mut cfg = test_config(RuleSet::Both);
    cfg.acm.target_gate_m = 3.0;
    cfg.rule_two.route = crate::config::RuleTwoRoute::Watch;
    let window = cfg.acm.interference_window_frames as usize;
    let mut scene = Scene::new(cfg, Some(world(&[])), start_pose());
    let mut target = (15.0f32, 10.0f32);
    let landmark_uav = track_flying_sideways(&mut scene, target);
    // A look-alike 15 m away takes the lead; the target walks on, slowly, inside its gate.
    let distractor = (30.0, -5.0);
    let mut entered = false;
    for _ in 0..3 * window {
        scene.set_peaks(&[(1, 0.5, target), (2, 0.55, distractor)]);
        scene.fused.pose.x += 0.6; // the policy drifts towards the look-alike
        if scene.step().transition == Transition::Entered(RuleId::Two) {
            entered = true;
            break;
        }
    }
    assert!(entered, "interference recognised");
    let plan = scene.cog.plan().expect("a plan");
    assert_eq!((plan.rule, plan.route), (RuleId::Two, Route::Watch));
    for _ in 0..150 {
        target.0 += 0.02;
        scene.set_peaks(&[(1, 0.5, target), (2, 0.55, distractor)]);
        scene.step();
        assert_eq!(scene.out.rule, rule::RULE_TWO);
    }
    let p = scene.pose();
    let centre =
        shared_types::geometry::pixel_to_ground(&p, &scene.fused.camera, 240.0, 240.0, 0.0)
            .expect("the image centre sees the ground");
    let off = (centre.0 - target.0).hypot(centre.1 - target.1);
    assert!(off < 1.5, "the gated peak is {off} m from the image centre");
    let back = (p.x - landmark_uav.x).hypot(p.y - landmark_uav.y);
    assert!(
        back > 3.0,
        "flew back to the landmark's pose ({back} m from it)"
    );
    assert!(
        (p.z - start_pose().z).abs() < 0.2,
        "no climb by default: {}",
        p.z
    );
    // The target dominates again: back to the policy within a window.
    let recovered = (0..window).any(|_| {
        scene.set_peaks(&[(1, 0.7, target)]);
        scene.step().transition == Transition::Recovered
    });
    assert!(recovered, "not handed back");
    assert_eq!(scene.out.mode, mode::NORMAL);
}

/// Interference beside the target at (10, 0) for 40 frames: the transitions.
fn interference_for_40_frames(scene: &mut Scene) -> Vec<Transition> {
    (0..40)
        .map(|_| {
            scene.set_peaks(&[(1, 0.5, (10.0, 0.0)), (2, 0.55, (14.0, 3.0))]);
            scene.step().transition
        })
        .collect()
}

/// Rule 1 in force (with `rules`) after the target, tracked at `target`, went under cover for
/// the occlusion window and ten frames more.
fn rule_one_in_force(
    rules: RuleSet,
    target: (f32, f32),
    adjust: impl Fn(&mut CognitionConfig),
) -> Scene {
    let mut cfg = test_config(rules);
    adjust(&mut cfg);
    let window = cfg.acm.occlusion_window_frames as usize;
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(20.0, 0.0, 5.0, 15.0)])),
        start_pose(),
    );
    track(&mut scene, target, 20);
    for _ in 0..window + 10 {
        scene.occlude();
        scene.step();
    }
    assert_eq!(scene.out.rule, rule::RULE_ONE);
    scene
}

#[test]
fn without_rule_two_on_interference_only_rule_ones_escalation_hands_interference_to_it() {
    let off = |c: &mut CognitionConfig| c.rule_two.on_interference = false;
    // In a normal state interference is recognised and left to the policy, as without Rule 2.
    let mut cfg = test_config(RuleSet::Both);
    off(&mut cfg);
    assert_interference_is_left_to_the_policy(cfg);
    // While Rule 1 acts, the same interference still escalates to Rule 2.
    let mut scene = rule_one_in_force(RuleSet::Both, (10.0, 0.0), off);
    let switched = Transition::Switched {
        from: RuleId::One,
        to: RuleId::Two,
    };
    assert!(interference_for_40_frames(&mut scene).contains(&switched));
    assert_eq!(scene.out.rule, rule::RULE_TWO);
}

#[test]
fn without_escalation_on_interference_rule_one_keeps_acting_through_it() {
    let mut scene = rule_one_in_force(RuleSet::Both, (10.0, 0.0), |c| {
        c.aem.escalate_on_interference = false
    });
    let transitions = interference_for_40_frames(&mut scene);
    assert!(
        transitions.iter().all(|t| matches!(t, Transition::None)),
        "{transitions:?}"
    );
    assert_eq!(scene.out.rule, rule::RULE_ONE);
    // By default the same frames hand over to Rule 2.
    let mut scene = rule_one_in_force(RuleSet::Both, (10.0, 0.0), |_| {});
    assert!(interference_for_40_frames(&mut scene)
        .iter()
        .any(|t| matches!(
            t,
            Transition::Switched {
                from: RuleId::One,
                to: RuleId::Two
            }
        )));
}

/// The target tracked standing at (10, 0), half a metre from a building, then gone for 1.5 s:
/// the map stays empty while the camera watches the open ground around its last spot (and the
/// building beside it). The gate's belief has `particles` particles (0: off).
fn vanished_beside_a_building(particles: u32) -> Scene {
    let mut cfg = test_config(RuleSet::RuleOne);
    cfg.acm.target_gate_m = 3.0;
    cfg.acm.target_gate_belief_particles = particles;
    let mut scene = Scene::new(
        cfg,
        Some(world(&[building(10.0, -2.5, 2.0, 8.0)])),
        start_pose(),
    );
    track(&mut scene, (10.0, 0.0), 40);
    for _ in 0..45 {
        scene.occlude();
        scene.step();
    }
    scene
}

/// The gate's search belief (docs/cognition.md, "The search belief"): a look-alike that
/// turns up inside the gate's circle, on open ground the camera has watched stay empty since
/// the target vanished, is not the target; the building half a metre from the target's last
/// spot is where it may be.
#[test]
fn a_look_alike_on_ground_the_camera_watched_empty_is_not_taken_for_the_vanished_target() {
    let run = |particles: u32| {
        let mut scene = vanished_beside_a_building(particles);
        let window = scene.cog.config().acm.occlusion_window_frames as usize;
        // A look-alike 3 m off, inside the circle, where nothing was found all along.
        let mut classes = Vec::new();
        for _ in 0..window + 5 {
            scene.set_peaks(&[(2, 0.8, (10.0, 3.0))]);
            classes.push(scene.step().class);
        }
        (scene, classes)
    };
    let (_, without) = run(0);
    assert_eq!(without.last(), Some(&AnomalyClass::Normal), "{without:?}");
    let (scene, with) = run(256);
    assert_eq!(
        with.last(),
        Some(&AnomalyClass::ProlongedOcclusion),
        "{with:?}"
    );
    assert_eq!(scene.out.rule, rule::RULE_ONE);
}

#[test]
fn the_target_coming_out_where_the_belief_holds_it_is_taken_for_the_target() {
    let mut scene = vanished_beside_a_building(256);
    // It comes out at the building's edge, where the belief has it.
    for _ in 0..5 {
        scene.set_peaks(&[(3, 0.8, (10.0, -1.0))]);
        let s = scene.step();
        assert_eq!(s.class, AnomalyClass::Normal);
    }
}

#[test]
fn the_gate_belief_settings_are_checked_and_named() {
    let mut cfg = CognitionConfig::default();
    cfg.acm.target_gate_belief_particles = 300;
    let err = Cognition::new(cfg)
        .expect_err("too many particles")
        .to_string();
    assert!(err.contains("acm.target_gate_belief_particles"), "{err}");
    let mut cfg = CognitionConfig::default();
    cfg.rule_one.watch_belief_detect = 1.0;
    let err = Cognition::new(cfg).expect_err("detect 1").to_string();
    assert!(err.contains("rule_one.watch_belief_detect"), "{err}");
}

#[test]
fn deciding_a_frame_with_the_search_beliefs_never_allocates() {
    let mut cfg = test_config(RuleSet::Both);
    cfg.rule_one.route = RouteChoice::Watch;
    cfg.rule_one.watch_belief_particles = 256;
    cfg.rule_one.watch_belief_sightlines = true;
    cfg.rule_one.watch_belief_keep_share = 0.5;
    cfg.acm.target_gate_m = 3.0;
    cfg.acm.target_gate_belief_particles = 256;
    cfg.acm.target_gate_belief_from_gated = true;
    let window = cfg.acm.occlusion_window_frames as usize;
    let mut scene = scene_for_counting(cfg);
    let before = allocations();
    for _ in 0..20 {
        scene.see_target((27.0, 0.0), 0.8);
        scene.step();
    }
    for _ in 0..window + 60 {
        scene.occlude();
        scene.step();
    }
    assert_eq!(scene.out.rule, rule::RULE_ONE);
    assert!(scene
        .cog
        .plan()
        .and_then(|p| p.watch())
        .is_some_and(|w| w.belief.is_some()));
    for _ in 0..40 {
        scene.set_peaks(&[(2, 0.8, (27.0, 0.0)), (3, 0.55, (30.0, 4.0))]);
        scene.step();
    }
    assert_eq!(allocations(), before, "decide allocated");
}

/// A Rule 1 watch hands back on a look-alike far from where its belief held the target; the
/// network follows it, the look-alike is lost and Rule 1 takes over again. With
/// `rule_one.watch_belief_carry_share` the new watch's belief begins with about that share of
/// its mass where the first watch's belief had the target (walked on since), and once the
/// camera has watched the look-alike's place stay empty that is where the mass is; without
/// it, the new belief knows only the look-alike.
#[test]
fn a_watch_begun_after_a_false_hand_back_draws_from_the_belief_the_last_watch_carried_on() {
    let run = |carry_share: f32| {
        let mut cfg = test_config(RuleSet::RuleOne);
        cfg.acm.occlusion_window_frames = 5;
        cfg.rule_one.route = RouteChoice::Watch;
        cfg.rule_one.watch_altitude_m = 20.0;
        cfg.rule_one.watch_belief_particles = 256;
        cfg.rule_one.watch_belief_carry_share = carry_share;
        cfg.aem.rule_one_max_frames = 900;
        let tree = building(25.0, 0.0, 3.0, 6.0);
        let mut scene = Scene::new(cfg, Some(world(&[tree])), start_pose());
        track(&mut scene, (22.0, 0.0), 12);
        for _ in 0..90 {
            scene.occlude();
            scene.step();
        }
        assert_eq!(scene.out.rule, rule::RULE_ONE);
        // A look-alike 25 m from the tree, followed until the watch hands back.
        let fake = (2.0, 14.0);
        let mut handed_back = false;
        for _ in 0..400 {
            scene.see_target(fake, 0.9);
            scene.step();
            if scene.out.mode == mode::NORMAL {
                handed_back = true;
                break;
            }
        }
        assert!(handed_back, "the watch handed back on the look-alike");
        track(&mut scene, fake, 30);
        // The look-alike is lost too: Rule 1 again, its belief begun from the look-alike.
        fn watch_belief(scene: &Scene) -> Option<&crate::rules::Belief> {
            scene
                .cog
                .plan()
                .and_then(|p| p.watch())
                .and_then(|w| w.belief.as_ref())
        }
        let supports = |scene: &Scene| {
            let b = watch_belief(scene).expect("the new watch's belief");
            (b.support((22.0, 0.0), 12.0), b.support(fake, 8.0))
        };
        let mut frames = 0;
        while watch_belief(&scene).is_none() {
            assert!(frames < 60, "Rule 1 took over again and began a belief");
            scene.occlude();
            scene.step();
            frames += 1;
        }
        let at_start = supports(&scene);
        for _ in 0..30 {
            scene.occlude();
            scene.step();
        }
        (at_start, supports(&scene))
    };
    let ((tree0, fake0), (tree30, _)) = run(0.0);
    assert!(
        tree0 < 0.05 && fake0 > 0.9 && tree30 < 0.05,
        "without carrying: {tree0} near the tree, {fake0} near the look-alike; {tree30} later"
    );
    let ((tree0, fake0), (tree30, fake30)) = run(0.5);
    assert!(
        (0.35..0.65).contains(&tree0) && (0.35..0.65).contains(&fake0),
        "carrying half: {tree0} near the tree, {fake0} near the look-alike"
    );
    assert!(
        tree30 > 0.8 && fake30 < 0.1,
        "the look-alike's place watched empty: {tree30} near the tree, {fake30} near it"
    );
}
