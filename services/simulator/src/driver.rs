//! The episode driver of the simulator role, free of transport: an episode from the
//! supervisor's start command to its end, in realtime (the 30 fps clock applies the action taken
//! for the frame, or holds and counts a deadline miss) or lockstep (the next frame once the
//! action arrives, or a timeout counted as a miss), and what it publishes: the truth of every
//! frame (with the previous action's outcome), then the frame, and the last truth with the
//! episode's status (DESIGN.md, Time).
//!
//! The world it steps is an [`EpisodeWorld`] (the simulation: [`SimulatedEpisode`]; the test
//! stand-in of `tests/src/bin/cel-test-source.rs` has its own), and its messages go to an
//! [`EpisodeOutput`]: `main.rs` wires that to iceoryx2 and calls the driver on the stage's wakes.

use crate::episode::{judge_action, Rejection, Verdict};
use crate::oracle::reference_action;
use crate::scenario::Scenario;
use crate::sim::Simulation;
use shared_types::*;

/// What the driver steps through an episode.
pub trait EpisodeWorld {
    /// Applies the action of one step (None = hold) and advances the world by one step.
    fn apply(&mut self, action: Option<FlightAction>);
    /// The episode's status after the last step (one of `episode_status`).
    fn status(&self) -> u32;
    /// Fills the world's fields of the truth of the current frame, published with episode
    /// status `status`. The driver fills `episode_status` and the action accounting
    /// (`last_action`, `deadline_misses`, `rejected_actions`).
    fn truth(&self, status: u32, out: &mut Truth);
    /// Fills the current frame; `out` holds its slot's previous contents, so every field sent is
    /// set.
    fn frame(&mut self, out: &mut Frame);
}

/// Where the driver's messages go.
pub trait EpisodeOutput {
    type Error;
    /// Publishes a truth message with `header`, filled by `write`.
    fn truth(
        &mut self,
        header: Header,
        write: &mut dyn FnMut(&mut Truth),
    ) -> Result<(), Self::Error>;
    /// Publishes a frame with `header` (captured at `header.capture_ns`), filled by `write`.
    fn frame(
        &mut self,
        header: Header,
        write: &mut dyn FnMut(&mut Frame),
    ) -> Result<(), Self::Error>;
}

/// What an explicit hold (`NO_ACTION`) for the current frame does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnNoAction {
    /// The UAV hovers for the step: a valid answer (the simulator).
    Hold,
    /// Rejected as a bad index and counted, like any index outside the twelve actions; the frame
    /// still waits for an action (the test stand-in).
    Reject,
}

/// How the driver behaves where the simulator and the test stand-in differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriverOptions {
    pub no_action: OnNoAction,
    /// Whether stopping an episode publishes a last truth with `episode_status::ABORTED`.
    pub truth_on_stop: bool,
    /// Realtime: the frame clock does not end a frame captured less than this long ago, ns.
    /// Frames are captured on the clock's ticks, a period apart, except an episode's first,
    /// captured when the start command arrives, anywhere in the clock's period: without it
    /// the first tick could come a moment after that capture and count a deadline miss the
    /// pipeline never had the time to avoid (one per episode in `cel bench`,
    /// docs/benchmarks.md).
    pub min_frame_ns: u64,
}

impl DriverOptions {
    /// The simulator's: an explicit hold hovers; a stopped episode reports ABORTED.
    pub const SIMULATOR: DriverOptions = DriverOptions {
        no_action: OnNoAction::Hold,
        truth_on_stop: true,
        min_frame_ns: shared_types::FRAME_PERIOD_NS / 2,
    };
}

/// What a call did to the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Nothing to do yet.
    Idle,
    /// The action was not applied (counted in `rejected_actions`).
    Rejected(Rejection),
    /// Realtime: the action is taken for the current frame; the clock applies it.
    Taken,
    /// The step ended and the next frame is published.
    Next,
    /// The step ended the episode with this status; its last truth is published.
    Ended(u32),
}

/// One episode in flight.
pub struct EpisodeDriver<W> {
    world: W,
    header: Header,
    mode: u32,
    timeout_ns: u64,
    /// Realtime: the action taken for the current frame before the next capture.
    pending: Option<(Verdict, ActionOutcome)>,
    answered: bool,
    last: ActionOutcome,
    misses: u32,
    rejected: u32,
    options: DriverOptions,
}

impl<W: EpisodeWorld> EpisodeDriver<W> {
    /// The episode of the start command `start` (its run, episode, time mode and lockstep
    /// timeout) on `world`. Nothing is published yet: `header()` is the episode's first header
    /// (frame 0, stamped now), for messages sent before the first frame; `start` publishes
    /// that frame.
    pub fn new(world: W, start: &Control, options: DriverOptions) -> Self {
        EpisodeDriver {
            world,
            header: Header {
                run_id: start.header.run_id,
                episode: start.header.episode,
                frame_id: 0,
                capture_ns: monotonic_ns(),
                ..Header::default()
            },
            mode: start.time_mode,
            timeout_ns: start.lockstep_timeout_ms.max(1) as u64 * 1_000_000,
            pending: None,
            answered: false,
            last: ActionOutcome {
                outcome: action_outcome::NONE,
                ..ActionOutcome::default()
            },
            misses: 0,
            rejected: 0,
            options,
        }
    }

    /// The header of the current frame.
    pub fn header(&self) -> &Header {
        &self.header
    }

    pub fn world(&self) -> &W {
        &self.world
    }

    pub fn world_mut(&mut self) -> &mut W {
        &mut self.world
    }

    /// Publishes the episode's first frame.
    pub fn start<O: EpisodeOutput>(&mut self, out: &mut O) -> Result<(), O::Error> {
        self.capture(out)
    }

    /// An action arrived (taken at `received_ns`): applied to the current frame if it answers
    /// it (`judge_action`, and `DriverOptions::no_action`), at once in lockstep, at the clock's
    /// next tick in realtime; otherwise rejected and counted.
    pub fn on_action<O: EpisodeOutput>(
        &mut self,
        action: &Action,
        received_ns: u64,
        out: &mut O,
    ) -> Result<Progress, O::Error> {
        let verdict = match judge_action(action, &self.header, self.answered) {
            Verdict::Hold if self.options.no_action == OnNoAction::Reject => {
                Verdict::Reject(Rejection::BadIndex(action.action))
            }
            v => v,
        };
        if let Verdict::Reject(why) = verdict {
            self.rejected += 1;
            return Ok(Progress::Rejected(why));
        }
        self.answered = true;
        let outcome = ActionOutcome {
            frame_id: action.header.frame_id,
            received_ns,
            capture_ns: action.header.capture_ns,
            outcome: action_outcome::APPLIED,
            action: action.action,
            source: action.source,
            trace: action.header.trace,
            ..ActionOutcome::default()
        };
        if self.mode == time_mode::LOCKSTEP {
            self.advance(verdict, outcome, out)
        } else {
            self.pending = Some((verdict, outcome));
            Ok(Progress::Taken)
        }
    }

    /// The frame clock (30 fps): in realtime, ends the step with the action taken for the
    /// frame, or holds and counts a deadline miss.
    pub fn on_frame_clock<O: EpisodeOutput>(&mut self, out: &mut O) -> Result<Progress, O::Error> {
        if self.mode != time_mode::REALTIME
            || monotonic_ns().saturating_sub(self.header.capture_ns) < self.options.min_frame_ns
        {
            return Ok(Progress::Idle);
        }
        let (verdict, outcome) = self
            .pending
            .take()
            .unwrap_or_else(|| (Verdict::Hold, missed(&self.header)));
        self.advance(verdict, outcome, out)
    }

    /// The runtime's periodic tick: in lockstep, a frame unanswered for longer than the timeout
    /// ends its step with a hold and a deadline miss.
    pub fn on_tick<O: EpisodeOutput>(&mut self, out: &mut O) -> Result<Progress, O::Error> {
        if self.mode == time_mode::LOCKSTEP
            && monotonic_ns().saturating_sub(self.header.capture_ns) > self.timeout_ns
        {
            let outcome = missed(&self.header);
            return self.advance(Verdict::Hold, outcome, out);
        }
        Ok(Progress::Idle)
    }

    /// Ends the episode on the supervisor's stop command: a last truth with ABORTED if
    /// `DriverOptions::truth_on_stop`.
    pub fn stop<O: EpisodeOutput>(self, out: &mut O) -> Result<(), O::Error> {
        if self.options.truth_on_stop {
            self.publish_truth(out, episode_status::ABORTED)?;
        }
        Ok(())
    }

    /// Captures the current frame: truth (with the previous action's outcome), then the image.
    fn capture<O: EpisodeOutput>(&mut self, out: &mut O) -> Result<(), O::Error> {
        self.header.capture_ns = monotonic_ns();
        self.header.trace = Trace::default();
        self.answered = false;
        self.publish_truth(out, episode_status::RUNNING)?;
        let header = self.header;
        let world = &mut self.world;
        out.frame(header, &mut |f| world.frame(f))
    }

    /// Ends the current frame's step with `verdict`; captures the next frame or ends the episode.
    fn advance<O: EpisodeOutput>(
        &mut self,
        verdict: Verdict,
        outcome: ActionOutcome,
        out: &mut O,
    ) -> Result<Progress, O::Error> {
        let action = match verdict {
            Verdict::Apply(a) => Some(a),
            _ => None,
        };
        if outcome.outcome == action_outcome::MISSED {
            self.misses += 1;
        }
        self.last = outcome;
        self.world.apply(action);
        self.header.frame_id += 1;
        let status = self.world.status();
        if status != episode_status::RUNNING {
            self.header.capture_ns = monotonic_ns();
            self.publish_truth(out, status)?;
            return Ok(Progress::Ended(status));
        }
        self.capture(out)?;
        Ok(Progress::Next)
    }

    fn publish_truth<O: EpisodeOutput>(&self, out: &mut O, status: u32) -> Result<(), O::Error> {
        let (world, last, misses, rejected) = (&self.world, self.last, self.misses, self.rejected);
        out.truth(self.header, &mut |m| {
            world.truth(status, m);
            m.episode_status = status;
            m.deadline_misses = misses;
            m.rejected_actions = rejected;
            m.last_action = last;
        })
    }
}

/// The outcome of a frame that got no action in time.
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

/// The scenario of the episode `start` starts: the run's scenarios in turn by episode index,
/// with the command's step limit when it gives one.
pub fn scenario_for(scenarios: &[Scenario], start: &Control) -> Scenario {
    let mut sc = scenarios[start.header.episode as usize % scenarios.len()].clone();
    if start.max_steps > 0 {
        sc.episode.max_steps = start.max_steps;
    }
    sc
}

/// The simulation as the driver's world.
pub struct SimulatedEpisode {
    pub sim: Simulation,
    /// Compute the look-ahead reference action every frame and publish it in
    /// `Truth::reference_action` (training's guided exploration); otherwise it is `NO_ACTION`.
    pub reference_actions: bool,
}

impl EpisodeWorld for SimulatedEpisode {
    fn apply(&mut self, action: Option<FlightAction>) {
        self.sim.apply(action);
    }

    fn status(&self) -> u32 {
        self.sim.status
    }

    fn truth(&self, _status: u32, m: &mut Truth) {
        let sim = &self.sim;
        let t = sim.truth();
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
        m.step = sim.step;
        m.path_length = sim.path_length;
        m.straight_line = sim.straight_line();
        m.anomaly_truth = t.anomaly as u32;
        m.tracking = t.tracking as u32;
        m.reference_action = self
            .reference_actions
            .then(|| reference_action(sim))
            .flatten()
            .map_or(NO_ACTION as u32, |a| a.index() as u32);
    }

    fn frame(&mut self, f: &mut Frame) {
        let (width, height) = (
            self.sim.scenario.uav.image_width,
            self.sim.scenario.uav.image_height,
        );
        f.width = width;
        f.height = height;
        f.stride = width * 3;
        f.encoding = encoding::RGB8;
        f.pose = self.sim.uav;
        f.camera = self.sim.camera;
        self.sim.render(&mut f.pixels, (width * 3) as usize);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A world that ends after `steps` steps and records the actions it got.
    struct Counter {
        steps: u32,
        limit: u32,
        applied: Vec<Option<FlightAction>>,
    }

    impl EpisodeWorld for Counter {
        fn apply(&mut self, action: Option<FlightAction>) {
            self.steps += 1;
            self.applied.push(action);
        }
        fn status(&self) -> u32 {
            if self.steps >= self.limit {
                episode_status::SUCCESS
            } else {
                episode_status::RUNNING
            }
        }
        fn truth(&self, _status: u32, out: &mut Truth) {
            out.step = self.steps;
        }
        fn frame(&mut self, out: &mut Frame) {
            out.width = 1;
        }
    }

    /// Keeps what was published: (frame id, status, misses, rejected) per truth, frame ids.
    #[derive(Default)]
    struct Log {
        truths: Vec<(u64, u32, u32, u32)>,
        frames: Vec<u64>,
    }

    impl EpisodeOutput for Log {
        type Error = ();
        fn truth(&mut self, h: Header, write: &mut dyn FnMut(&mut Truth)) -> Result<(), ()> {
            let mut t = Truth::zeroed();
            write(&mut t);
            self.truths.push((
                h.frame_id,
                t.episode_status,
                t.deadline_misses,
                t.rejected_actions,
            ));
            Ok(())
        }
        fn frame(&mut self, h: Header, write: &mut dyn FnMut(&mut Frame)) -> Result<(), ()> {
            let mut f = Frame::boxed_zeroed();
            write(&mut f);
            self.frames.push(h.frame_id);
            Ok(())
        }
    }

    fn start(mode: u32) -> Control {
        let mut c = Control::zeroed();
        c.header.run_id = 3;
        c.header.episode = 1;
        c.time_mode = mode;
        c.lockstep_timeout_ms = 1;
        c
    }

    fn driver(mode: u32, no_action: OnNoAction) -> (EpisodeDriver<Counter>, Log) {
        let world = Counter {
            steps: 0,
            limit: 2,
            applied: Vec::new(),
        };
        let options = DriverOptions {
            no_action,
            truth_on_stop: false,
            min_frame_ns: 0,
        };
        let mut d = EpisodeDriver::new(world, &start(mode), options);
        let mut log = Log::default();
        d.start(&mut log).unwrap();
        (d, log)
    }

    fn answer(d: &EpisodeDriver<Counter>, index: u8) -> Action {
        let mut a = Action::zeroed();
        a.header = *d.header();
        a.action = index;
        a
    }

    #[test]
    fn lockstep_applies_each_answer_at_once_and_ends_with_the_worlds_status() {
        let (mut d, mut log) = driver(time_mode::LOCKSTEP, OnNoAction::Hold);
        let a = answer(&d, 4);
        assert_eq!(d.on_action(&a, 0, &mut log), Ok(Progress::Next));
        assert!(matches!(
            d.on_action(&a, 0, &mut log),
            Ok(Progress::Rejected(Rejection::NotForLatestFrame { .. }))
        ));
        let hold = answer(&d, NO_ACTION);
        let end = Progress::Ended(episode_status::SUCCESS);
        assert_eq!(d.on_action(&hold, 0, &mut log), Ok(end));
        assert_eq!(d.world().applied, vec![FlightAction::from_index(4), None]);
        assert_eq!(log.frames, vec![0, 1]);
        let last = log.truths.last().copied();
        assert_eq!(last, Some((2, episode_status::SUCCESS, 0, 1)));
    }

    #[test]
    fn an_explicit_hold_is_rejected_when_the_options_say_so() {
        let (mut d, mut log) = driver(time_mode::LOCKSTEP, OnNoAction::Reject);
        let hold = answer(&d, NO_ACTION);
        let rejected = Progress::Rejected(Rejection::BadIndex(NO_ACTION));
        assert_eq!(d.on_action(&hold, 0, &mut log), Ok(rejected));
        assert_eq!(d.on_action(&answer(&d, 1), 0, &mut log), Ok(Progress::Next));
        assert_eq!(log.truths.last().map(|t| t.3), Some(1));
    }

    #[test]
    fn realtime_applies_the_taken_action_on_the_clock_and_counts_a_missed_frame() {
        let (mut d, mut log) = driver(time_mode::REALTIME, OnNoAction::Hold);
        let a = answer(&d, 2);
        assert_eq!(d.on_action(&a, 0, &mut log), Ok(Progress::Taken));
        let duplicate = Progress::Rejected(Rejection::Duplicate);
        assert_eq!(d.on_action(&a, 0, &mut log), Ok(duplicate));
        assert_eq!(d.on_tick(&mut log), Ok(Progress::Idle));
        assert_eq!(d.on_frame_clock(&mut log), Ok(Progress::Next));
        let end = Progress::Ended(episode_status::SUCCESS);
        assert_eq!(d.on_frame_clock(&mut log), Ok(end));
        assert_eq!(d.world().applied, vec![FlightAction::from_index(2), None]);
        assert_eq!(log.truths.last().map(|t| (t.2, t.3)), Some((1, 1)));
    }

    #[test]
    fn realtime_the_clock_gives_a_frame_captured_off_its_phase_the_minimum_time_first() {
        let (mut d, mut log) = driver(time_mode::REALTIME, OnNoAction::Hold);
        d.options.min_frame_ns = 20_000_000;
        // The episode's first frame was captured just now: a tick at once does not end it.
        assert_eq!(d.on_frame_clock(&mut log), Ok(Progress::Idle));
        assert_eq!(log.truths.len(), 1);
        assert_eq!(
            d.on_action(&answer(&d, 3), 0, &mut log),
            Ok(Progress::Taken)
        );
        std::thread::sleep(std::time::Duration::from_millis(21));
        // Past the minimum the tick applies the action taken, and no miss is counted.
        assert_eq!(d.on_frame_clock(&mut log), Ok(Progress::Next));
        assert_eq!(d.world().applied, vec![FlightAction::from_index(3)]);
        assert_eq!(log.truths.last().map(|t| t.2), Some(0));
    }

    #[test]
    fn lockstep_holds_and_counts_a_miss_after_the_timeout() {
        let (mut d, mut log) = driver(time_mode::LOCKSTEP, OnNoAction::Hold);
        assert_eq!(d.on_frame_clock(&mut log), Ok(Progress::Idle));
        std::thread::sleep(std::time::Duration::from_millis(3));
        assert_eq!(d.on_tick(&mut log), Ok(Progress::Next));
        assert_eq!(log.truths.last().map(|t| (t.0, t.2)), Some((1, 1)));
    }
}
