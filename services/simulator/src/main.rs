//! The simulator stage: the camera of the pipeline. Publishes `frame`, `truth`, `templates`
//! and `world`; applies `action`; runs the episodes the supervisor starts on `control`, in
//! realtime (30 fps, late action = hold + deadline miss) or lockstep (next frame once the
//! action arrives, or a timeout counted as a miss). The episodes are the library's
//! (`cel_simulator::driver`); this file only wires them to the stage runtime (iceoryx2).

use cel_simulator::driver::{
    scenario_for, DriverOptions, EpisodeDriver, EpisodeOutput, Progress, SimulatedEpisode,
};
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
    let (width, height) = (scenario.uav.image_width, scenario.uav.image_height);
    if scenarios
        .iter()
        .any(|s| (s.uav.image_width, s.uav.image_height) != (width, height))
    {
        return Err(StageError::Usage(
            "all scenarios of a run must have the same image size".into(),
        ));
    }

    let mut out = Wire {
        frames: &frames,
        truth: &truth,
    };
    let mut running: Option<EpisodeDriver<SimulatedEpisode>> = None;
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
                            let sc = scenario_for(&scenarios, &c);
                            stage.note_run(c.header.run_id);
                            let mut sim = Simulation::new(&sc, c.seed);
                            sim.set_render_threads(render_threads);
                            let episode = SimulatedEpisode {
                                sim,
                                reference_actions: cfg.reference_actions,
                            };
                            let mut r = EpisodeDriver::new(episode, &c, DriverOptions::SIMULATOR);
                            let header = *r.header();
                            let sim = &mut r.world_mut().sim;
                            world.publish(header, None, |w| sim.world_map(w))?;
                            let side = cfg.template_side;
                            templates.publish(header, None, |t| {
                                t.generation = c.header.episode + 1;
                                sim.templates(t, side);
                            })?;
                            r.start(&mut out)?;
                            running = Some(r);
                        } else if c.command == command::STOP_EPISODE {
                            if let Some(r) = running.take() {
                                let _ = r.stop(&mut out);
                            }
                        }
                    }
                }
                Wake::Input(_) => {
                    let mut taken = Vec::new();
                    actions.take_all(|a| taken.push((*a, a.recv_ns)))?;
                    for (a, recv_ns) in taken {
                        let Some(r) = running.as_mut() else { continue };
                        let progress = r.on_action(&a, recv_ns, &mut out)?;
                        if let Progress::Rejected(why) = progress {
                            cel_stage::debug!(
                                "rejected action {} for frame {}: {why:?}",
                                a.action,
                                a.header.frame_id
                            );
                        }
                        ended(&mut running, progress);
                    }
                }
                Wake::Timer => {
                    if let Some(r) = running.as_mut() {
                        let progress = r.on_frame_clock(&mut out)?;
                        ended(&mut running, progress);
                    }
                }
                Wake::Tick => {
                    // A stage restarted mid-episode gets this episode's templates and world
                    // map within one tick, not at the next episode (docs/faults.md).
                    templates.update_connections()?;
                    world.update_connections()?;
                    if let Some(r) = running.as_mut() {
                        let progress = r.on_tick(&mut out)?;
                        ended(&mut running, progress);
                    }
                }
            }
            Ok(Flow::Continue)
        },
    )
}

/// Logs the end of the episode in flight and drops it when `progress` ended it.
fn ended(running: &mut Option<EpisodeDriver<SimulatedEpisode>>, progress: Progress) {
    let Progress::Ended(status) = progress else {
        return;
    };
    if let Some(r) = running.take() {
        cel_stage::info!(
            "episode {} ended: {} after {} steps",
            r.header().episode,
            episode_status::name(status),
            r.world().sim.step
        );
    }
}

/// The driver's messages on the stage's outputs.
struct Wire<'a> {
    frames: &'a Output<Frame>,
    truth: &'a Output<Truth>,
}

impl EpisodeOutput for Wire<'_> {
    type Error = StageError;

    fn truth(
        &mut self,
        header: Header,
        write: &mut dyn FnMut(&mut Truth),
    ) -> Result<(), StageError> {
        self.truth.publish(header, None, |m| write(m)).map(|_| ())
    }

    fn frame(
        &mut self,
        header: Header,
        write: &mut dyn FnMut(&mut Frame),
    ) -> Result<(), StageError> {
        let capture_ns = Some(header.capture_ns);
        self.frames
            .publish(header, capture_ns, |f| write(f))
            .map(|_| ())
    }
}
