//! The simulator stage: the camera of the pipeline. Publishes `frame`, `truth`, `templates`
//! and `world`; applies `action`; runs the episodes the supervisor starts on `control`, in
//! realtime (30 fps, late action = hold + deadline miss) or lockstep (next frame once the
//! action arrives, or a timeout counted as a miss).

use cel_simulator::episode::{judge_action, Verdict};
use cel_simulator::{Scenario, Simulation};
use cel_stage::{exit_with, CommonArgs, Flow, Output, Stage, StageError, Wake};
use clap::Parser;
use shared_types::*;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser)]
#[command(about = "CEL simulator stage: world, target, distractors, UAV and camera")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// Scenario file; default: the run's scenario from --config.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Override a scenario parameter (KEY=VALUE, repeatable), e.g. occlusion_ratio=0.6.
    #[arg(long = "set")]
    set: Vec<String>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
struct SimConfig {
    /// Scenario overrides, as with --set.
    set: Vec<String>,
    /// Side of each template image, pixels.
    template_side: usize,
    /// Threads that render a frame (horizontal bands); 0 = one per available core, at most 4.
    /// The image is the same whatever the count. Default 1: on a loaded machine a second
    /// band waits for a core and the frame comes later (docs/benchmarks.md).
    render_threads: usize,
    /// Compute the look-ahead reference action (12 collision checks a frame) and publish it in
    /// `Truth::reference_action`; otherwise it is `NO_ACTION`. `cel train` turns it on; no
    /// evaluated run needs it.
    reference_actions: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            set: Vec::new(),
            template_side: 48,
            render_threads: 1,
            reference_actions: false,
        }
    }
}

struct Running {
    sim: Simulation,
    header: Header,
    mode: u32,
    timeout_ns: u64,
    /// Realtime: the action taken for the current frame before the next capture.
    pending: Option<(Verdict, ActionOutcome)>,
    answered: bool,
    last: ActionOutcome,
    misses: u32,
    rejected: u32,
    /// Publish the reference action on truth (training's guided exploration).
    reference_actions: bool,
}

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(StageId::Simulator, "simulator", &args.common)?;
    let run = stage.run_section().clone();
    let cfg: SimConfig = stage.config_section("stage")?;
    let path = args
        .scenario
        .clone()
        .or(run.scenario)
        .ok_or_else(|| StageError::Config {
            path: "--scenario".into(),
            detail: "no scenario: pass --scenario or run under `cel run`".into(),
        })?;
    let render_threads = match cfg.render_threads {
        0 => std::thread::available_parallelism()
            .map(|n| n.get().min(4))
            .unwrap_or(1),
        n => n.min(16),
    };
    cel_stage::info!("rendering with {render_threads} thread(s)");
    let overrides: Vec<String> = cfg.set.iter().chain(args.set.iter()).cloned().collect();
    let paths = match (&args.scenario, run.scenarios) {
        (None, Some(list)) if !list.is_empty() => list,
        _ => vec![path],
    };
    let mut scenarios = Vec::new();
    for p in &paths {
        match Scenario::load(p, &overrides) {
            Ok(s) => {
                cel_stage::info!("scenario '{}' from {}", s.name, p.display());
                scenarios.push(s);
            }
            Err(e) => return Err(StageError::Usage(e.to_string())),
        }
    }
    let scenario = scenarios[0].clone();
    let control = stage.input::<Control>()?;
    let actions = stage.observer_input::<Action>()?;
    let frames = stage.output::<Frame>()?;
    let truth = stage.output::<Truth>()?;
    let templates = stage.output::<Templates>()?;
    let world = stage.output::<WorldMap>()?;
    let mut running: Option<Running> = None;
    let (width, height) = (scenario.uav.image_width, scenario.uav.image_height);
    if scenarios
        .iter()
        .any(|s| (s.uav.image_width, s.uav.image_height) != (width, height))
    {
        return Err(StageError::Usage(
            "all scenarios of a run must have the same image size".into(),
        ));
    }

    // Captures the current frame: truth (with the previous action's outcome), then the image.
    let capture = |r: &mut Running| -> Result<(), StageError> {
        r.header.capture_ns = monotonic_ns();
        r.header.trace = Trace::default();
        r.answered = false;
        publish_truth(&truth, r, episode_status::RUNNING)?;
        let header = r.header;
        let sim = &mut r.sim;
        frames.publish(header, Some(header.capture_ns), |f| {
            f.width = width;
            f.height = height;
            f.stride = width * 3;
            f.encoding = encoding::RGB8;
            f.pose = sim.uav;
            f.camera = sim.camera;
            sim.render(&mut f.pixels, (width * 3) as usize);
        })?;
        Ok(())
    };

    // Ends the current frame's step with `verdict`; captures the next frame or ends the episode.
    let advance =
        |r: &mut Running, verdict: Verdict, outcome: ActionOutcome| -> Result<bool, StageError> {
            let action = match verdict {
                Verdict::Apply(a) => Some(a),
                _ => None,
            };
            if outcome.outcome == action_outcome::MISSED {
                r.misses += 1;
            }
            r.last = outcome;
            r.sim.apply(action);
            r.header.frame_id += 1;
            if r.sim.status != episode_status::RUNNING {
                r.header.capture_ns = monotonic_ns();
                publish_truth(&truth, r, r.sim.status)?;
                cel_stage::info!(
                    "episode {} ended: {} after {} steps",
                    r.header.episode,
                    episode_status::name(r.sim.status),
                    r.sim.step
                );
                return Ok(false);
            }
            capture(r)?;
            Ok(true)
        };

    let inputs: [&dyn cel_stage::Wakeable; 2] = [&control, &actions];
    stage.run(
        &inputs,
        Some(Duration::from_nanos(FRAME_PERIOD_NS)),
        |wake| {
            match wake {
                Wake::Input(0) => {
                    let mut commands = Vec::new();
                    control.take_all(|c| commands.push(*c))?;
                    for c in commands {
                        if c.command == command::START_EPISODE {
                            let mut sc =
                                scenarios[c.header.episode as usize % scenarios.len()].clone();
                            if c.max_steps > 0 {
                                sc.episode.max_steps = c.max_steps;
                            }
                            stage.note_run(c.header.run_id);
                            let mut sim = Simulation::new(&sc, c.seed);
                            sim.set_render_threads(render_threads);
                            let header = Header {
                                run_id: c.header.run_id,
                                episode: c.header.episode,
                                frame_id: 0,
                                capture_ns: monotonic_ns(),
                                ..Header::default()
                            };
                            world.publish(header, None, |w| sim.world_map(w))?;
                            let side = cfg.template_side;
                            templates.publish(header, None, |t| {
                                t.generation = c.header.episode + 1;
                                sim.templates(t, side);
                            })?;
                            let mut r = Running {
                                sim,
                                header,
                                mode: c.time_mode,
                                timeout_ns: c.lockstep_timeout_ms.max(1) as u64 * 1_000_000,
                                pending: None,
                                answered: false,
                                last: ActionOutcome {
                                    outcome: action_outcome::NONE,
                                    ..ActionOutcome::default()
                                },
                                misses: 0,
                                rejected: 0,
                                reference_actions: cfg.reference_actions,
                            };
                            capture(&mut r)?;
                            running = Some(r);
                        } else if c.command == command::STOP_EPISODE {
                            if let Some(r) = running.as_mut() {
                                let _ = publish_truth(&truth, r, episode_status::ABORTED);
                            }
                            running = None;
                        }
                    }
                }
                Wake::Input(_) => {
                    let mut taken = Vec::new();
                    actions.take_all(|a| taken.push((*a, a.recv_ns)))?;
                    for (a, recv_ns) in taken {
                        let Some(r) = running.as_mut() else { continue };
                        let verdict = judge_action(&a, &r.header, r.answered);
                        if let Verdict::Reject(why) = verdict {
                            r.rejected += 1;
                            cel_stage::debug!(
                                "rejected action {} for frame {}: {why:?}",
                                a.action,
                                a.header.frame_id
                            );
                            continue;
                        }
                        r.answered = true;
                        let outcome = ActionOutcome {
                            frame_id: a.header.frame_id,
                            received_ns: recv_ns,
                            capture_ns: a.header.capture_ns,
                            outcome: action_outcome::APPLIED,
                            action: a.action,
                            source: a.source,
                            trace: a.header.trace,
                            ..ActionOutcome::default()
                        };
                        if r.mode == time_mode::LOCKSTEP {
                            if !advance(r, verdict, outcome)? {
                                running = None;
                            }
                        } else {
                            r.pending = Some((verdict, outcome));
                        }
                    }
                }
                Wake::Timer => {
                    if let Some(r) = running.as_mut() {
                        if r.mode == time_mode::REALTIME {
                            let (verdict, outcome) = r
                                .pending
                                .take()
                                .unwrap_or_else(|| (Verdict::Hold, missed(&r.header)));
                            if !advance(r, verdict, outcome)? {
                                running = None;
                            }
                        }
                    }
                }
                Wake::Tick => {
                    // A stage restarted mid-episode gets this episode's templates and world
                    // map within one tick, not at the next episode (docs/faults.md).
                    templates.update_connections()?;
                    world.update_connections()?;
                    if let Some(r) = running.as_mut() {
                        if r.mode == time_mode::LOCKSTEP
                            && monotonic_ns().saturating_sub(r.header.capture_ns) > r.timeout_ns
                        {
                            let outcome = missed(&r.header);
                            if !advance(r, Verdict::Hold, outcome)? {
                                running = None;
                            }
                        }
                    }
                }
            }
            Ok(Flow::Continue)
        },
    )
}

fn missed(h: &Header) -> ActionOutcome {
    ActionOutcome {
        frame_id: h.frame_id,
        capture_ns: h.capture_ns,
        received_ns: monotonic_ns(),
        outcome: action_outcome::MISSED,
        action: NO_ACTION,
        ..ActionOutcome::default()
    }
}

fn publish_truth(out: &Output<Truth>, r: &Running, status: u32) -> Result<u64, StageError> {
    let t = r.sim.truth();
    let sim = &r.sim;
    out.publish(r.header, None, |m| {
        m.uav = sim.uav;
        m.target_x = t.target[0];
        m.target_y = t.target[1];
        m.target_z = t.target[2];
        m.target_heading = t.target_heading;
        m.visible_fraction = t.visible_fraction;
        m.in_image = t.in_image as u32;
        m.image_u = t.image_uv.0;
        m.image_v = t.image_uv.1;
        m.block_x = t.block.map(|b| b.0 as i32).unwrap_or(-1);
        m.block_y = t.block.map(|b| b.1 as i32).unwrap_or(-1);
        m.occluder_id = t.occluder_id;
        m.distractors_in_view = t.distractors_in_view;
        m.r_g = t.r_g;
        m.r_l = t.r_l;
        m.r_b = t.r_b;
        m.episode_status = status;
        m.step = sim.step;
        m.path_length = sim.path_length;
        m.straight_line = sim.straight_line();
        m.anomaly_truth = t.anomaly as u32;
        m.deadline_misses = r.misses;
        m.rejected_actions = r.rejected;
        m.last_action = r.last;
        m.tracking = t.tracking as u32;
        m.reference_action = r
            .reference_actions
            .then(|| cel_simulator::oracle::reference_action(sim))
            .flatten()
            .map_or(NO_ACTION as u32, |a| a.index() as u32);
    })
}
