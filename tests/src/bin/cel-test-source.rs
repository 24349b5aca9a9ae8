//! TEST-ONLY STAND-IN for the simulator role: publishes frames of a fixed size and the truth
//! the supervisor accounts episodes with, and takes actions back. It has no world: an episode
//! "succeeds" after its steps unless `--fail-every` says otherwise, and its path length is a
//! made-up function of the step count. It exists to test the transport, the runtime and the
//! supervisor; it is never part of a pipeline users run.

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

struct Episode {
    id: u32,
    mode: u32,
    max_steps: u32,
    timeout_ns: u64,
    frame_id: u64,
    capture_ns: u64,
    /// Realtime: the action for the current frame, taken before the next capture.
    pending: Option<ActionOutcome>,
    last: ActionOutcome,
    misses: u32,
    rejected: u32,
}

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
    let mut episode: Option<Episode> = None;
    let mut run_id: u64 = 0;

    let capture = |ep: &mut Episode, run_id: u64| -> Result<(), StageError> {
        ep.capture_ns = monotonic_ns();
        let header = Header {
            run_id,
            episode: ep.id,
            frame_id: ep.frame_id,
            capture_ns: ep.capture_ns,
            ..Header::default()
        };
        let (w, h) = (args.width, args.height);
        truth.publish(header, None, |t| {
            t.episode_status = episode_status::RUNNING;
            t.step = ep.frame_id as u32;
            t.last_action = ep.last;
            t.reference_action = NO_ACTION as u32;
            t.deadline_misses = ep.misses;
            t.rejected_actions = ep.rejected;
        })?;
        let fill = ep.frame_id as u8;
        frames.publish(header, Some(ep.capture_ns), |f| {
            f.width = w;
            f.height = h;
            f.stride = w * 3;
            f.encoding = encoding::RGB8;
            f.pose = UavPose::default();
            f.camera = CameraIntrinsics::default();
            let n = (w * h * 3) as usize;
            f.pixels[..n].fill(fill);
        })?;
        Ok(())
    };

    // Ends the step of the current frame with `outcome`; captures the next frame or ends the
    // episode. Returns false when the episode is over.
    let advance =
        |ep: &mut Episode, outcome: ActionOutcome, run_id: u64| -> Result<bool, StageError> {
            if outcome.outcome == action_outcome::MISSED {
                ep.misses += 1;
            }
            ep.last = outcome;
            ep.frame_id += 1;
            if ep.frame_id as u32 >= ep.max_steps {
                let failed = args.fail_every > 0 && (ep.id + 1).is_multiple_of(args.fail_every);
                let header = Header {
                    run_id,
                    episode: ep.id,
                    frame_id: ep.frame_id,
                    capture_ns: monotonic_ns(),
                    ..Header::default()
                };
                truth.publish(header, None, |t| {
                    t.episode_status = if failed {
                        episode_status::FAILED_TARGET_LOST
                    } else {
                        episode_status::SUCCESS
                    };
                    t.step = ep.frame_id as u32;
                    t.last_action = ep.last;
                    t.reference_action = NO_ACTION as u32;
                    t.deadline_misses = ep.misses;
                    t.rejected_actions = ep.rejected;
                    // Stand-in geometry: one metre per step, half of it "straight".
                    t.path_length = ep.frame_id as f32;
                    t.straight_line = ep.frame_id as f32 * 0.5;
                })?;
                return Ok(false);
            }
            capture(ep, run_id)?;
            Ok(true)
        };

    let missed = |ep: &Episode| ActionOutcome {
        frame_id: ep.frame_id,
        capture_ns: ep.capture_ns,
        received_ns: monotonic_ns(),
        outcome: action_outcome::MISSED,
        action: NO_ACTION,
        ..ActionOutcome::default()
    };

    let inputs: [&dyn cel_stage::Wakeable; 2] = [&control, &actions];
    let period = Duration::from_nanos(FRAME_PERIOD_NS);
    stage.run(&inputs, Some(period), |wake| {
        match wake {
            Wake::Input(0) => {
                let mut commands = Vec::new();
                control.take_all(|c| commands.push((c.command, *c)))?;
                for (command, c) in commands {
                    if command == command::START_EPISODE {
                        run_id = c.header.run_id;
                        stage.note_run(run_id);
                        let mut ep = Episode {
                            id: c.header.episode,
                            mode: c.time_mode,
                            max_steps: if c.max_steps == 0 {
                                args.steps
                            } else {
                                c.max_steps
                            },
                            timeout_ns: c.lockstep_timeout_ms.max(1) as u64 * 1_000_000,
                            frame_id: 0,
                            capture_ns: 0,
                            pending: None,
                            last: ActionOutcome {
                                outcome: action_outcome::NONE,
                                ..ActionOutcome::default()
                            },
                            misses: 0,
                            rejected: 0,
                        };
                        capture(&mut ep, run_id)?;
                        episode = Some(ep);
                    } else if command == command::STOP_EPISODE {
                        episode = None;
                    }
                }
            }
            Wake::Input(_) => {
                let now = monotonic_ns();
                let mut taken = Vec::new();
                actions.take_all(|a| taken.push((*a, a.recv_ns)))?;
                for (a, recv_ns) in taken {
                    let Some(ep) = episode.as_mut() else { continue };
                    let current = a.header.episode == ep.id
                        && a.header.run_id == run_id
                        && a.header.frame_id == ep.frame_id
                        && FlightAction::from_index(a.action).is_some();
                    if !current || ep.pending.is_some() {
                        ep.rejected += 1;
                        continue;
                    }
                    let outcome = ActionOutcome {
                        frame_id: a.header.frame_id,
                        received_ns: recv_ns.min(now),
                        capture_ns: a.header.capture_ns,
                        outcome: action_outcome::APPLIED,
                        action: a.action,
                        source: a.source,
                        trace: a.header.trace,
                        ..ActionOutcome::default()
                    };
                    if ep.mode == time_mode::LOCKSTEP {
                        if !advance(ep, outcome, run_id)? {
                            episode = None;
                        }
                    } else {
                        ep.pending = Some(outcome);
                    }
                }
            }
            Wake::Timer => {
                if let Some(ep) = episode.as_mut() {
                    if ep.mode == time_mode::REALTIME {
                        let outcome = ep.pending.take().unwrap_or_else(|| missed(ep));
                        if !advance(ep, outcome, run_id)? {
                            episode = None;
                        }
                    }
                }
            }
            Wake::Tick => {
                if let Some(ep) = episode.as_mut() {
                    if ep.mode == time_mode::LOCKSTEP
                        && monotonic_ns().saturating_sub(ep.capture_ns) > ep.timeout_ns
                    {
                        let outcome = missed(ep);
                        if !advance(ep, outcome, run_id)? {
                            episode = None;
                        }
                    }
                }
            }
        }
        Ok(Flow::Continue)
    })
}
