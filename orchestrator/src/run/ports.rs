//! The supervisor's own node and ports on the domain's services, and the wait set that wakes
//! the run.

use super::{RunError, RunOptions};
use crate::supervisor::Supervisor;
use cel_stage::{Input, Output, Wakeable};
use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::waitset::{WaitSetGuard, WaitSetRunError, WaitSetRunResult};
use shared_types::*;
use std::time::Duration;

/// How often the supervisor checks its children for exits and hangs: a killed stage is seen
/// within this (docs/faults.md).
const SUPERVISOR_TICK: Duration = Duration::from_millis(20);

/// An iceoryx2 error of the supervisor's own setup, kept with its type.
fn iceoryx2<E: std::error::Error + Send + Sync + 'static>(
    what: &'static str,
) -> impl Fn(E) -> RunError + Copy {
    move |e| RunError::Iceoryx2 {
        what,
        source: Box::new(e),
    }
}

fn port(service: &'static str) -> impl Fn(cel_stage::StageError) -> RunError {
    move |source| RunError::Port { service, source }
}

/// The supervisor's subscriber on `T`'s service (named by the contract in an error).
fn observe<T: Message>(node: &Node<ipc::Service>, domain: &Domain) -> Result<Input<T>, RunError> {
    Input::open_standalone(node, domain).map_err(port(T::SERVICE))
}

/// The supervisor's node and ports, open for the whole run. The fields drop in the order they
/// are declared: the observers first, the services and the node last.
pub(super) struct Ports {
    /// Decisions, for the mode-switch timing (observer: every sample, not the latest).
    pub(super) decisions: Input<Decision>,
    // The other stages' outputs, for the input deadline (Supervisor::on_output): read on
    // every wake-up, never waited on.
    similarity: Input<SimilarityMap>,
    fused: Input<FusedState>,
    actions: Input<Action>,
    /// Frames: only their headers are read, and each sample is released at once.
    frames: Input<Frame>,
    control: Output<Control>,
    pub(super) truth: Input<Truth>,
    pub(super) heartbeats: Input<Heartbeat>,
    _services: ServiceHandles,
    _node: Node<ipc::Service>,
}

impl Ports {
    /// The supervisor's node and ports. Creating every service first fixes its QoS to the
    /// contract's before any stage (or a replacement) opens it.
    pub(super) fn open(config: &Config, domain: &Domain) -> Result<Ports, RunError> {
        let node = NodeBuilder::new()
            .name(
                &"cel-supervisor"
                    .try_into()
                    .map_err(iceoryx2("the supervisor's node name"))?,
            )
            .config(config)
            .create::<ipc::Service>()
            .map_err(iceoryx2("cannot create the supervisor node"))?;
        let services = open_all_services(&node, domain)?;
        let control: Output<Control> =
            Output::open(&node, domain, StageId::Supervisor).map_err(port(Control::SERVICE))?;
        let truth = observe(&node, domain)?;
        let heartbeats = observe(&node, domain)?;
        let decisions = observe(&node, domain)?;
        let similarity = observe(&node, domain)?;
        let fused = observe(&node, domain)?;
        let actions = observe(&node, domain)?;
        // Frames: only their headers are read (over sockets only the header is sent).
        let frames = observe(&node, domain)?.headers_only();
        Ok(Ports {
            decisions,
            similarity,
            fused,
            actions,
            frames,
            control,
            truth,
            heartbeats,
            _services: services,
            _node: node,
        })
    }

    /// Who answered what (the input deadline): the frames and the perception, memory and
    /// policy outputs of run `run_id`, to the supervisor.
    pub(super) fn report_outputs(&self, run_id: u64, sup: &mut Supervisor) {
        self.frames
            .seen(run_id, &mut |episode, frame| sup.on_frame(episode, frame));
        for (role, input) in [
            (StageId::Perception, &self.similarity as &dyn OutputSeen),
            (StageId::Memory, &self.fused),
            (StageId::Policy, &self.actions),
        ] {
            input.seen(run_id, &mut |episode, frame| {
                sup.on_output(role, episode, frame)
            });
        }
    }

    /// Tells the simulator to start episode `index` of run `run_id`.
    pub(super) fn start_episode(
        &self,
        opts: &RunOptions,
        run_id: u64,
        index: u32,
    ) -> Result<(), String> {
        let header = Header {
            run_id,
            episode: index,
            capture_ns: monotonic_ns(),
            ..Header::default()
        };
        self.control
            .publish(header, None, |c| {
                c.command = command::START_EPISODE;
                c.time_mode = opts.mode.wire();
                c.seed = opts.seed_of(index);
                c.max_steps = opts.max_steps;
                c.lockstep_timeout_ms = opts.timeouts.lockstep_ms;
            })
            .map(|_| ())
            .map_err(|e| e.to_string())
    }

    /// Tells the simulator to end episode `episode` of run `run_id` (it reports it as aborted).
    pub(super) fn stop_episode(&self, run_id: u64, episode: u32) {
        let header = Header {
            run_id,
            episode,
            ..Header::default()
        };
        let _ = self
            .control
            .publish(header, None, |c| c.command = command::STOP_EPISODE);
    }
}

/// An output service the supervisor observes for the input deadline: it reports the
/// (episode, frame) of each sample of this run.
trait OutputSeen {
    fn seen(&self, run_id: u64, f: &mut dyn FnMut(u32, u64));
}

impl<T: Message> OutputSeen for Input<T> {
    fn seen(&self, run_id: u64, f: &mut dyn FnMut(u32, u64)) {
        self.drain_events();
        let _ = self.take_all(|m| {
            let h = m.header();
            if h.run_id == run_id {
                f(h.episode, h.frame_id);
            }
        });
    }
}

/// Keeps every service of the domain open (and so created with the contract's QoS) for the
/// whole run, so a restarted stage finds it as it was.
struct ServiceHandles(#[allow(dead_code)] Vec<Box<dyn std::any::Any>>);

fn open_all_services(
    node: &Node<ipc::Service>,
    domain: &Domain,
) -> Result<ServiceHandles, RunError> {
    fn both<T: Message>(
        node: &Node<ipc::Service>,
        domain: &Domain,
        out: &mut Vec<Box<dyn std::any::Any>>,
    ) -> Result<(), RunError> {
        let ps = open_publish_subscribe::<T>(node, domain)?;
        let ev = open_event::<T>(node, domain)?;
        out.push(Box::new(ps));
        out.push(Box::new(ev));
        Ok(())
    }
    let mut v = Vec::new();
    both::<Frame>(node, domain, &mut v)?;
    both::<Templates>(node, domain, &mut v)?;
    both::<SimilarityMap>(node, domain, &mut v)?;
    both::<FusedState>(node, domain, &mut v)?;
    both::<Decision>(node, domain, &mut v)?;
    both::<Action>(node, domain, &mut v)?;
    both::<Truth>(node, domain, &mut v)?;
    both::<WorldMap>(node, domain, &mut v)?;
    both::<Heartbeat>(node, domain, &mut v)?;
    both::<Control>(node, domain, &mut v)?;
    Ok(ServiceHandles(v))
}

/// What one wake-up of the wait set brought.
pub(super) struct Woke {
    pub(super) truth: bool,
    pub(super) heartbeat: bool,
    pub(super) decision: bool,
    pub(super) tick: bool,
    pub(super) result: Result<WaitSetRunResult, WaitSetRunError>,
}

/// The run's wait set: truths, heartbeats and decisions wake it, and the supervisor's tick.
pub(super) struct Wakeups<'w, 'p> {
    waitset: &'w WaitSet<ipc::Service>,
    truth: WaitSetGuard<'w, 'p, ipc::Service>,
    heartbeat: WaitSetGuard<'w, 'p, ipc::Service>,
    decision: WaitSetGuard<'w, 'p, ipc::Service>,
    tick: WaitSetGuard<'w, 'static, ipc::Service>,
}

/// The wait set the run's [`Wakeups`] attach to.
pub(super) fn new_waitset() -> Result<WaitSet<ipc::Service>, RunError> {
    WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(iceoryx2("wait set"))
}

impl<'w, 'p> Wakeups<'w, 'p> {
    pub(super) fn attach(
        waitset: &'w WaitSet<ipc::Service>,
        ports: &'p Ports,
    ) -> Result<Wakeups<'w, 'p>, RunError> {
        let failed = iceoryx2("wait set");
        Ok(Wakeups {
            waitset,
            truth: waitset
                .attach_notification(ports.truth.listener())
                .map_err(failed)?,
            heartbeat: waitset
                .attach_notification(ports.heartbeats.listener())
                .map_err(failed)?,
            decision: waitset
                .attach_notification(ports.decisions.listener())
                .map_err(failed)?,
            tick: waitset.attach_interval(SUPERVISOR_TICK).map_err(failed)?,
        })
    }

    /// Waits for the next wake-up (a sample's event, the tick or a signal).
    pub(super) fn wait(&self) -> Woke {
        let (mut truth, mut heartbeat, mut tick, mut decision) = (false, false, false, false);
        let result = self.waitset.wait_and_process_once(|id| {
            truth |= id.has_event_from(&self.truth);
            decision |= id.has_event_from(&self.decision);
            heartbeat |= id.has_event_from(&self.heartbeat);
            tick |= id.has_event_from(&self.tick);
            CallbackProgression::Continue
        });
        Woke {
            truth,
            heartbeat,
            decision,
            tick,
            result,
        }
    }
}
