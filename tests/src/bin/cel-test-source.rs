//! TEST-ONLY STAND-IN for the simulator role: publishes frames of a fixed size and the truth
//! the supervisor accounts episodes with, and takes actions back. It has no world: an episode
//! "succeeds" after its steps unless `--fail-every` says otherwise, and its path length is a
//! made-up function of the step count. It exists to test the transport, the runtime and the
//! supervisor; it is never part of a pipeline users run. Its episodes are the simulator's
//! driver (`cel_simulator::driver`) on a stand-in world.

use cel_simulator::driver::{DriverOptions, EpisodeDriver, EpisodeWorld, OnNoAction, Progress};
use cel_simulator::wire::Wire;
use cel_stage::{exit_with, CommonArgs, Flow, Stage, StageError, Wake};
use clap::Parser;
use shared_types::*;
use std::time::Duration;

#[derive(Parser)]
#[command(about = "Test-only stand-in for the simulator role")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// Image width in pixels.
    #[arg(long, default_value_t = 480)]
    width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// Steps per episode when the supervisor asks for 0.
    #[arg(long, default_value_t = 30)]
    steps: u32,
    /// Every Nth episode (1-based) fails with "target lost"; 0 = never.
    #[arg(long, default_value_t = 0)]
    fail_every: u32,
}

/// The stand-in's world: no world, only a step count; the episode ends after `max_steps`
/// steps, failed ("target lost") when `fails`.
struct StandIn {
    steps: u32,
    max_steps: u32,
    fails: bool,
    width: u32,
    height: u32,
}

impl EpisodeWorld for StandIn {
    fn apply(&mut self, _action: Option<FlightAction>) {
        self.steps += 1;
    }

    fn status(&self) -> u32 {
        if self.steps < self.max_steps {
            episode_status::RUNNING
        } else if self.fails {
            episode_status::FAILED_TARGET_LOST
        } else {
            episode_status::SUCCESS
        }
    }

    fn truth(&self, status: u32, t: &mut Truth) {
        t.step = self.steps;
        t.reference_action = NO_ACTION as u32;
        if status != episode_status::RUNNING {
            // Stand-in geometry: one metre per step, half of it "straight".
            t.path_length = self.steps as f32;
            t.straight_line = self.steps as f32 * 0.5;
        }
    }

    fn frame(&mut self, f: &mut Frame) {
        let (w, h) = (self.width, self.height);
        f.width = w;
        f.height = h;
        f.stride = w * 3;
        f.encoding = encoding::RGB8;
        f.pose = UavPose::default();
        f.camera = CameraIntrinsics::default();
        let n = (w * h * 3) as usize;
        f.pixels[..n].fill(self.steps as u8);
    }
}

/// Unlike the simulator, an explicit hold (NO_ACTION) is rejected (the frame waits for one of
/// the twelve actions), and a stopped episode publishes nothing.
const OPTIONS: DriverOptions = DriverOptions {
    no_action: OnNoAction::Reject,
    truth_on_stop: false,
    // The clock ends any frame: the tests that drive this source time their frames themselves.
    min_frame_ns: 0,
};

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(StageId::Simulator, "simulator", &args.common)?;
    let control = stage.input::<Control>()?;
    let actions = stage.input::<Action>()?;
    let frames = stage.output::<Frame>()?;
    let truth = stage.output::<Truth>()?;
    let mut out = Wire {
        frames: &frames,
        truth: &truth,
    };
    let mut episode: Option<EpisodeDriver<StandIn>> = None;

    let inputs: [&dyn cel_stage::Wakeable; 2] = [&control, &actions];
    let period = Duration::from_nanos(FRAME_PERIOD_NS);
    stage.run(&inputs, Some(period), |wake| {
        match wake {
            Wake::Input(0) => {
                let mut commands = Vec::new();
                control.take_all(|c| commands.push((c.command, *c)))?;
                for (command, c) in commands {
                    if command == command::START_EPISODE {
                        stage.note_run(c.header.run_id);
                        let world = StandIn {
                            steps: 0,
                            max_steps: if c.max_steps == 0 {
                                args.steps
                            } else {
                                c.max_steps
                            },
                            fails: args.fail_every > 0
                                && (c.header.episode + 1).is_multiple_of(args.fail_every),
                            width: args.width,
                            height: args.height,
                        };
                        let mut ep = EpisodeDriver::new(world, &c, OPTIONS);
                        ep.start(&mut out)?;
                        episode = Some(ep);
                    } else if command == command::STOP_EPISODE {
                        if let Some(ep) = episode.take() {
                            ep.stop(&mut out)?;
                        }
                    }
                }
            }
            Wake::Input(_) => {
                let now = monotonic_ns();
                let mut taken = Vec::new();
                actions.take_all(|a| taken.push((*a, a.recv_ns)))?;
                for (a, recv_ns) in taken {
                    let Some(ep) = episode.as_mut() else { continue };
                    if let Progress::Ended(_) = ep.on_action(&a, recv_ns.min(now), &mut out)? {
                        episode = None;
                    }
                }
            }
            Wake::Timer => {
                if let Some(ep) = episode.as_mut() {
                    if let Progress::Ended(_) = ep.on_frame_clock(&mut out)? {
                        episode = None;
                    }
                }
            }
            Wake::Tick => {
                if let Some(ep) = episode.as_mut() {
                    if let Progress::Ended(_) = ep.on_tick(&mut out)? {
                        episode = None;
                    }
                }
            }
        }
        Ok(Flow::Continue)
    })
}
