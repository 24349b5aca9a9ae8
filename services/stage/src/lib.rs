//! The runtime every CEL stage process shares.
//!
//! A stage binary parses [`CommonArgs`], creates a [`Stage`], opens its [`Input`]s and
//! [`Output`]s, and hands a handler to [`Stage::run`]: a WaitSet loop woken only by events on
//! its inputs and by the heartbeat tick (nothing busy-polls, unless the stage's wait strategy
//! is `spin:US`: then it polls in a window around each input's expected arrival, [`wait`]),
//! that returns on SIGTERM or SIGINT. Inputs are latest-wins: a stage that falls behind takes only the newest sample and
//! counts what it skipped. Outputs stamp the frame's trace. The algorithm itself lives in the
//! stage's `lib.rs`; `main.rs` only wires it here.

pub mod log;
pub mod testing;
pub mod toml_location;
pub mod uds;
pub mod wait;

pub use wait::WaitStrategy;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::{WaitSet, WaitSetAttachmentId, WaitSetRunResult};
use shared_types::{
    monotonic_ns, open_event, open_publish_subscribe, stage_state, Domain, Header, Heartbeat,
    Message, ServiceError, StageId, TraceStamp, Transport,
};
use std::cell::{Cell, RefCell};
use std::path::PathBuf;
use std::rc::Rc;
use std::time::Duration;

/// The stage exit codes (defined with the contract).
pub use shared_types::exit_code;

/// The flags every stage takes.
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// Domain whose services this stage joins (isolates runs on one machine).
    #[arg(long, env = "CEL_DOMAIN", default_value = "default")]
    pub domain: String,
    /// Stage configuration file (TOML); the supervisor writes one per stage.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Log level.
    #[arg(long, value_enum, default_value = "info", env = "CEL_LOG_LEVEL")]
    pub log_level: log::Level,
    /// Heartbeat period in milliseconds.
    #[arg(long, default_value_t = 100)]
    pub heartbeat_ms: u64,
}

/// An error of iceoryx2 (node, port, wait set, loan, send, receive), kept with its type: a
/// caller can downcast it, and the chain prints it.
pub type Iceoryx2Error = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why a stage could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error(transparent)]
    Domain(#[from] shared_types::DomainError),
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error("cannot create iceoryx2 node '{name}': {source}")]
    Node {
        name: String,
        #[source]
        source: Iceoryx2Error,
    },
    #[error("cannot create a {port} on service '{service}': {source}")]
    Port {
        port: &'static str,
        service: String,
        #[source]
        source: Iceoryx2Error,
    },
    /// `step`: what failed (loan, send, notify, update connections).
    #[error("cannot send on '{service}': {step}: {source}")]
    Send {
        service: String,
        step: &'static str,
        #[source]
        source: Iceoryx2Error,
    },
    /// A recorded sample that is not a whole message of the service's type (`cel replay`).
    #[error("cannot send on '{service}': {detail}")]
    Recorded { service: String, detail: String },
    #[error("cannot receive on '{service}': {source}")]
    Receive {
        service: String,
        #[source]
        source: Iceoryx2Error,
    },
    #[error("wait set: {0}")]
    WaitSet(#[source] Iceoryx2Error),
    /// The copying transport ([`uds`]): a socket that cannot be bound, connected or read.
    #[error("socket {path}: {detail}")]
    Socket { path: String, detail: String },
    /// The copying transport: the peer on the socket carries another message type.
    #[error("socket {path}: {detail}")]
    SocketContract { path: String, detail: String },
    #[error("{path}: {detail}")]
    Config { path: String, detail: String },
    /// A stage's own configuration or inputs cannot be used (a bad scenario, missing weights);
    /// the message says what and where.
    #[error("{0}")]
    Usage(String),
    /// A file the stage writes (a table, weights) could not be written.
    #[error("{path}: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

impl StageError {
    /// The process exit code this error maps to.
    pub fn exit_code(&self) -> i32 {
        match self {
            StageError::Service(ServiceError::TypeMismatch { .. })
            | StageError::Service(ServiceError::QosMismatch { .. })
            | StageError::SocketContract { .. } => exit_code::CONTRACT,
            StageError::Domain(_) | StageError::Config { .. } | StageError::Usage(_) => {
                exit_code::USAGE
            }
            _ => exit_code::RUNTIME,
        }
    }
}

/// Counters a stage reports in its heartbeat.
#[derive(Debug, Default)]
pub struct Counters {
    pub processed: Cell<u64>,
    pub skipped: Cell<u64>,
    pub errors: Cell<u64>,
    pub last_frame_id: Cell<u64>,
}

impl Counters {
    fn add(cell: &Cell<u64>, n: u64) {
        cell.set(cell.get().wrapping_add(n));
    }
}

/// One stage process: its node, domain, configuration and heartbeat.
pub struct Stage {
    id: StageId,
    name: String,
    domain: Domain,
    node: Node<ipc::Service>,
    config: toml::Table,
    config_path: Option<PathBuf>,
    heartbeat: Output<Heartbeat>,
    heartbeat_period: Duration,
    heartbeat_seq: Cell<u64>,
    run_id: Cell<u64>,
    counters: Rc<Counters>,
    /// The supervisor's `[run]` section, read once at start.
    run: shared_types::RunSection,
    /// How [`Stage::run`] waits for inputs: the configuration's `[run] wait` (the pipeline
    /// file's `wait`, or `cel run/bench --wait`); default block.
    wait: WaitStrategy,
    /// The stage's inputs on the copying transport: connected before it reports ready.
    links: RefCell<Vec<Rc<dyn uds::Link>>>,
    /// How long they may take to connect (`[run] connect_timeout_ms`).
    connect_timeout: Duration,
}

/// What woke the handler.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Input number `n` (in the order passed to [`Stage::run`]) has new samples.
    Input(usize),
    /// The stage's periodic tick (the heartbeat period); useful for timeouts.
    Tick,
    /// The stage's own timer (see [`Stage::run`]), e.g. a 30 fps capture clock.
    Timer,
}

/// What the handler wants next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// Leave the loop and exit cleanly.
    Stop,
}

/// Why [`Stage::run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    Terminated,
    Interrupted,
    Requested,
}

impl Stage {
    /// Creates the stage's node in `args.domain`, loads its configuration and opens its
    /// heartbeat. `name` is the node name (a user stage may pick its own).
    pub fn start(id: StageId, name: &str, args: &CommonArgs) -> Result<Self, StageError> {
        log::init(name, args.log_level);
        let domain = Domain::new(&args.domain)?;
        let (config, config_path) = match &args.config {
            Some(path) => (load_config(path)?, Some(path.clone())),
            None => (toml::Table::new(), None),
        };
        let run: shared_types::RunSection = section(&config, config_path.as_ref(), "run")?;
        let wait = match &run.wait {
            None => WaitStrategy::Block,
            Some(text) => text
                .parse::<WaitStrategy>()
                .map_err(|e| StageError::Config {
                    path: config_path_text(config_path.as_ref()),
                    detail: format!("[run] wait: {e}"),
                })?,
        };
        let transport = match &run.transport {
            None => Transport::Iceoryx2,
            Some(text) => text.parse::<Transport>().map_err(|e| StageError::Config {
                path: config_path_text(config_path.as_ref()),
                detail: format!("[run] {e}"),
            })?,
        };
        let domain = domain.with_transport(transport);
        let connect_timeout = run
            .connect_timeout_ms
            .map_or(uds::DEFAULT_CONNECT_TIMEOUT, Duration::from_millis);
        let iox_config = domain.iceoryx_config()?;
        let node_name: NodeName = name.try_into().map_err(|e| StageError::Node {
            name: name.to_string(),
            source: Box::new(e),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&iox_config)
            .create::<ipc::Service>()
            .map_err(|e| StageError::Node {
                name: name.to_string(),
                source: Box::new(e),
            })?;
        let counters = Rc::new(Counters::default());
        let heartbeat = Output::open(&node, &domain, id)?;
        let stage = Stage {
            id,
            name: name.to_string(),
            domain,
            node,
            config,
            config_path,
            heartbeat,
            heartbeat_period: Duration::from_millis(args.heartbeat_ms.max(1)),
            heartbeat_seq: Cell::new(0),
            run_id: Cell::new(0),
            counters,
            run,
            wait,
            links: RefCell::new(Vec::new()),
            connect_timeout,
        };
        stage.send_heartbeat(stage_state::STARTING)?;
        Ok(stage)
    }

    pub fn id(&self) -> StageId {
        self.id
    }
    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn domain(&self) -> &Domain {
        &self.domain
    }
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The stage's configuration table (empty without `--config`).
    pub fn config(&self) -> &toml::Table {
        &self.config
    }

    /// The `[section]` of the configuration as `C`; a missing section gives `C::default()`.
    /// Unknown keys are the caller's to refuse (`#[serde(deny_unknown_fields)]`).
    pub fn config_section<C: serde::de::DeserializeOwned + Default>(
        &self,
        section: &str,
    ) -> Result<C, StageError> {
        self::section(&self.config, self.config_path.as_ref(), section)
    }

    /// A configuration error of this stage's config file (its path, or `<no config>`), for
    /// what the stage itself finds wrong with a section it has read.
    pub fn config_error(&self, detail: impl Into<String>) -> StageError {
        StageError::Config {
            path: config_path_text(self.config_path.as_ref()),
            detail: detail.into(),
        }
    }

    /// The supervisor's `[run]` section (all keys empty for a stage started by hand).
    pub fn run_section(&self) -> &shared_types::RunSection {
        &self.run
    }

    /// Opens a latest-wins input on `T`'s service.
    pub fn input<T: Message>(&self) -> Result<Input<T>, StageError> {
        self.stage_input(T::QOS.subscriber_buffer)
    }

    /// Opens an input with the deepest buffer the service allows, for observers (recorders,
    /// monitors) that should see every sample rather than the latest.
    pub fn observer_input<T: Message>(&self) -> Result<Input<T>, StageError> {
        self.stage_input(T::QOS.subscriber_max_buffer)
    }

    /// The data transport the stage's domain uses (`[run] transport`).
    pub fn transport(&self) -> Transport {
        self.domain.transport()
    }

    fn stage_input<T: Message>(&self, buffer: usize) -> Result<Input<T>, StageError> {
        let input = Input::open(
            &self.node,
            &self.domain,
            self.counters.clone(),
            buffer,
            0,
            self.connect_timeout,
        )?;
        if let InPort::Uds(sub) = &input.port {
            self.links
                .borrow_mut()
                .push(sub.clone() as Rc<dyn uds::Link>);
        }
        Ok(input)
    }

    /// Connects the stage's socket inputs before it reports ready (every publisher listens
    /// from its start, so none waits for another), honouring SIGTERM and SIGINT meanwhile.
    /// `Some(reason)`: a signal came first.
    fn connect_inputs(
        &self,
        waitset: &WaitSet<ipc::Service>,
    ) -> Result<Option<StopReason>, StageError> {
        loop {
            let mut all = true;
            for link in self.links.borrow().iter() {
                if !link.try_connect()? {
                    all = false;
                    link.check()?;
                }
            }
            if all {
                return Ok(None);
            }
            match waitset.wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_millis(5),
            ) {
                Ok(WaitSetRunResult::TerminationRequest) => {
                    return Ok(Some(StopReason::Terminated))
                }
                Ok(WaitSetRunResult::Interrupt) => return Ok(Some(StopReason::Interrupted)),
                Ok(_) => {}
                Err(e) => return Err(StageError::WaitSet(Box::new(e))),
            }
        }
    }

    /// Opens an output on `T`'s service that stamps this stage into the trace.
    pub fn output<T: Message>(&self) -> Result<Output<T>, StageError> {
        Output::open(&self.node, &self.domain, self.id)
    }

    /// Remembers the run id seen on inputs, for the heartbeat.
    pub fn note_run(&self, run_id: u64) {
        self.run_id.set(run_id);
    }

    fn send_heartbeat(&self, state: u32) -> Result<(), StageError> {
        let seq = self.heartbeat_seq.get() + 1;
        self.heartbeat_seq.set(seq);
        let c = &self.counters;
        let header = Header {
            run_id: self.run_id.get(),
            ..Header::default()
        };
        self.heartbeat.publish(header, None, |hb| {
            hb.stage = self.id as u32;
            hb.pid = std::process::id();
            hb.seq = seq;
            hb.time_ns = monotonic_ns();
            hb.state = state;
            hb.processed = c.processed.get();
            hb.skipped = c.skipped.get();
            hb.errors = c.errors.get();
            hb.last_frame_id = c.last_frame_id.get();
        })?;
        Ok(())
    }

    /// Runs the event loop until SIGTERM, SIGINT or [`Flow::Stop`].
    ///
    /// `inputs` are the inputs whose samples wake the loop; `handler` is called with
    /// [`Wake::Input`] for each one that has news and with
    /// [`Wake::Tick`] once per heartbeat period, and with [`Wake::Timer`] every `timer` period
    /// when one is given. A `Wake::Input` may find no sample (with the spin wait, one follows
    /// every sample taken while polling, for its event): handlers take what is there and
    /// treat none as nothing to do. A handler error is logged and counted; the
    /// loop goes on, since one bad message must not stop a stage. Errors of the loop itself end
    /// it.
    pub fn run<F>(
        &self,
        inputs: &[&dyn Wakeable],
        timer: Option<Duration>,
        mut handler: F,
    ) -> Result<StopReason, StageError>
    where
        F: FnMut(Wake) -> Result<Flow, StageError>,
    {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| StageError::WaitSet(Box::new(e)))?;
        let mut guards = Vec::with_capacity(inputs.len());
        for input in inputs {
            guards.push(
                waitset
                    .attach_notification(input.listener())
                    .map_err(|e| StageError::WaitSet(Box::new(e)))?,
            );
        }
        let tick = waitset
            .attach_interval(self.heartbeat_period)
            .map_err(|e| StageError::WaitSet(Box::new(e)))?;
        let timer_guard = match timer {
            Some(period) => Some(
                waitset
                    .attach_interval(period)
                    .map_err(|e| StageError::WaitSet(Box::new(e)))?,
            ),
            None => None,
        };
        if !self.links.borrow().is_empty() {
            if let Some(reason) = self.connect_inputs(&waitset)? {
                let _ = self.send_heartbeat(stage_state::STOPPING);
                return Ok(reason);
            }
        }
        self.send_heartbeat(stage_state::READY)?;
        if self.domain.transport() == Transport::Iceoryx2 {
            crate::info!("ready in domain '{}'", self.domain);
        } else {
            crate::info!(
                "ready in domain '{}' (data services over {}, {})",
                self.domain,
                self.domain.transport(),
                self.domain.socket_dir().display()
            );
        }

        let mut stop = false;
        let mut fatal: Option<StageError> = None;
        // One wake-up handled: the handler's verdict, its error counted (fatal for a service).
        let mut dispatch = |wake: Wake| -> bool {
            // A socket input that failed, or lost its publisher for too long, ends the stage.
            if wake == Wake::Tick {
                if let Some(e) = self.links.borrow().iter().find_map(|l| l.check().err()) {
                    fatal = Some(e);
                    stop = true;
                    return stop;
                }
            }
            match handler(wake) {
                Ok(Flow::Continue) => {}
                Ok(Flow::Stop) => stop = true,
                Err(e) => {
                    Counters::add(&self.counters.errors, 1);
                    if matches!(
                        e,
                        StageError::Service(_)
                            | StageError::Socket { .. }
                            | StageError::SocketContract { .. }
                    ) {
                        fatal = Some(e);
                        stop = true;
                    } else {
                        crate::warn!("{e}");
                    }
                }
            }
            stop
        };
        // What an attachment's event means; an input's pending events are drained here.
        let classify = |id: &WaitSetAttachmentId<ipc::Service>| {
            if id.has_event_from(&tick) {
                if let Err(e) = self.send_heartbeat(stage_state::READY) {
                    crate::warn!("heartbeat: {e}");
                }
                Some(Wake::Tick)
            } else if timer_guard.as_ref().is_some_and(|t| id.has_event_from(t)) {
                Some(Wake::Timer)
            } else {
                guards.iter().position(|g| id.has_event_from(g)).map(|i| {
                    inputs[i].drain_events();
                    Wake::Input(i)
                })
            }
        };
        let result = match self.wait {
            WaitStrategy::Block => waitset.wait_and_process(|id| {
                if classify(&id).is_some_and(&mut dispatch) {
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            }),
            WaitStrategy::Spin { window_us } => spin_loop(
                &waitset,
                inputs,
                u64::from(window_us) * 1_000,
                classify,
                &mut dispatch,
            ),
        };
        let _ = self.send_heartbeat(stage_state::STOPPING);
        if let Some(e) = fatal {
            return Err(e);
        }
        match result {
            Ok(WaitSetRunResult::TerminationRequest) => Ok(StopReason::Terminated),
            Ok(WaitSetRunResult::Interrupt) => Ok(StopReason::Interrupted),
            Ok(_) => Ok(StopReason::Requested),
            Err(e) => Err(StageError::WaitSet(Box::new(e))),
        }
    }
}

/// [`Stage::run`]'s loop with [`WaitStrategy::Spin`]: blocks until the window before the
/// next expected input, polls the subscribers through the window, blocks again.
fn spin_loop(
    waitset: &WaitSet<ipc::Service>,
    inputs: &[&dyn Wakeable],
    half_ns: u64,
    classify: impl Fn(&WaitSetAttachmentId<ipc::Service>) -> Option<Wake>,
    dispatch: &mut dyn FnMut(Wake) -> bool,
) -> Result<WaitSetRunResult, iceoryx2::waitset::WaitSetRunError> {
    let mut clocks = vec![wait::ArrivalClock::default(); inputs.len()];
    // Inputs taken while polling, and by a wake-up (reported when the loop ends).
    let (mut caught, mut woken) = (0u64, 0u64);
    let result = loop {
        let now = monotonic_ns();
        // Windows that passed while the stage was busy or asleep are spent; of the others, the
        // earliest start, and the latest end of those open now.
        let (mut next_start, mut open_end) = (None::<u64>, None::<u64>);
        for c in clocks.iter_mut() {
            match c.window(half_ns) {
                Some((_, end)) if end <= now => c.spend(),
                Some((start, end)) => {
                    next_start = Some(next_start.map_or(start, |s| s.min(start)));
                    if start <= now {
                        open_end = Some(open_end.map_or(end, |e| e.max(end)));
                    }
                }
                None => {}
            }
        }
        if let Some(end) = open_end {
            // Poll through the open windows: the first input with a sample is handled at once.
            let mut found = None;
            while found.is_none() && monotonic_ns() < end {
                found = inputs.iter().position(|i| i.has_samples());
                // Leave the core to whoever else is runnable after every poll: on one core the
                // stage producing the sample needs it, and on two the other spinning stages do
                // (measured: yielding after every poll gave the lowest hops, never yielding the
                // highest; docs/benchmarks.md).
                std::thread::yield_now();
            }
            if let Some(i) = found {
                // The sample's wake-up event is not read here: that costs a system call
                // between the sample's arrival and its handling, on every hop's path. It is
                // left pending, so the next wait returns at once, after this stage has sent
                // its output, finds no sample and is not counted as an arrival (below); an
                // event of a sample that came during the handling wakes that wait as usual.
                clocks[i].arrived(monotonic_ns());
                caught += 1;
                let stop = dispatch(Wake::Input(i));
                clocks[i].captured(inputs[i].last_capture_ns());
                if stop {
                    break Ok(WaitSetRunResult::StopRequest);
                }
            }
            // Polled through: those windows have ended and are spent on the next pass.
            continue;
        }
        // Block until an event, or until the next window opens (every start is ahead now).
        let timeout = next_start.map_or(Duration::MAX, |start| Duration::from_nanos(start - now));
        let mut stop = false;
        let result = waitset.wait_and_process_once_with_timeout(
            |id| {
                let wake = classify(&id);
                // A wake for a sample the spin already took finds none: not an arrival.
                let mut arrival = None;
                if let Some(Wake::Input(i)) = wake {
                    if inputs[i].has_samples() {
                        clocks[i].arrived(monotonic_ns());
                        woken += 1;
                        arrival = Some(i);
                    }
                }
                let stopped = wake.is_some_and(&mut *dispatch);
                if let Some(i) = arrival {
                    clocks[i].captured(inputs[i].last_capture_ns());
                }
                if stopped {
                    stop = true;
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            },
            timeout,
        );
        match result {
            _ if stop => break Ok(WaitSetRunResult::StopRequest),
            Ok(WaitSetRunResult::AllEventsHandled) => {}
            other => break other,
        }
    };
    crate::info!(
        "spin wait (window +-{} us): {caught} inputs taken while polling, {woken} by a wake-up",
        half_ns / 1_000
    );
    result
}

/// `[name]` of `config` as `C`; a missing section gives `C::default()`.
fn section<C: serde::de::DeserializeOwned + Default>(
    config: &toml::Table,
    path: Option<&PathBuf>,
    name: &str,
) -> Result<C, StageError> {
    match config.get(name) {
        None => Ok(C::default()),
        Some(value) => value
            .clone()
            .try_into()
            .map_err(|e: toml::de::Error| StageError::Config {
                path: config_path_text(path),
                detail: format!("[{name}]: {e}"),
            }),
    }
}

/// The configuration file's path for an error message.
fn config_path_text(path: Option<&PathBuf>) -> String {
    path.map(|p| p.display().to_string())
        .unwrap_or_else(|| "<no config>".into())
}

fn load_config(path: &std::path::Path) -> Result<toml::Table, StageError> {
    let text = std::fs::read_to_string(path).map_err(|e| StageError::Config {
        path: path.display().to_string(),
        detail: e.to_string(),
    })?;
    text.parse::<toml::Table>().map_err(|e| StageError::Config {
        path: path.display().to_string(),
        detail: e.to_string(),
    })
}

/// What a wait set can attach: an iceoryx2 listener, or a socket input's descriptor.
pub trait WaitAttachment: SynchronousMultiplexing + core::fmt::Debug {}
impl<T: SynchronousMultiplexing + core::fmt::Debug> WaitAttachment for T {}

/// Something whose events wake a stage.
pub trait Wakeable {
    /// What a wait set attaches to be woken by this input: its iceoryx2 listener, or (over
    /// the copying transport) a descriptor that is readable while its socket holds bytes, and
    /// every 5 ms while it reconnects.
    fn listener(&self) -> &dyn WaitAttachment;
    /// Consumes pending wake-up events so the wait set does not fire again for them (over
    /// sockets: reads the socket's bytes into the input's buffer).
    fn drain_events(&self);
    /// Whether a sample is waiting, read from shared memory without a system call (the spin
    /// wait strategy polls this). Default: never, so such an input only wakes by its event.
    fn has_samples(&self) -> bool {
        false
    }
    /// When the frame of the newest sample taken was captured (`Header::capture_ns`), if known.
    fn last_capture_ns(&self) -> Option<u64> {
        None
    }
}

/// A received sample and when this stage took it.
pub struct Received<T: Message> {
    held: Held<T>,
    /// CLOCK_MONOTONIC ns when the sample was taken.
    pub recv_ns: u64,
}

/// Where a received message lives: in iceoryx2's shared memory, or (copied) in this process.
enum Held<T: Message> {
    Sample(Sample<ipc::Service, T, ()>),
    Owned(uds::Owned<T>),
}

impl<T: Message> Received<T> {
    /// The sample's bytes as the contract lays them out, padding included (for recording).
    pub fn bytes(&self) -> &[u8] {
        let payload: &T = self;
        // SAFETY: the payload lives in iceoryx2's data segment, whose bytes are always
        // initialised (zero-filled by the kernel, then only overwritten by whole samples), or
        // in a box that was allocated zeroed and then only overwritten with received bytes; so
        // all `size_of::<T>()` bytes behind it, padding included, may be read as `u8`; the
        // slice borrows `self`, so the message outlives it.
        unsafe {
            core::slice::from_raw_parts(
                (payload as *const T).cast::<u8>(),
                core::mem::size_of::<T>(),
            )
        }
    }
}

impl<T: Message> core::ops::Deref for Received<T> {
    type Target = T;
    fn deref(&self) -> &T {
        match &self.held {
            Held::Sample(sample) => sample.payload(),
            Held::Owned(owned) => owned,
        }
    }
}

/// A latest-wins subscription with its wake-up listener.
pub struct Input<T: Message> {
    service: String,
    port: InPort<T>,
    counters: Rc<Counters>,
    received: Cell<u64>,
    skipped: Cell<u64>,
    /// `capture_ns` of the newest sample taken (0: none yet): the spin wait anchors its window
    /// on the simulator's capture clock.
    last_capture_ns: Cell<u64>,
}

/// How an input receives: from iceoryx2, or from its publisher's socket ([`uds`]).
// One per port, never in bulk: boxing the common iceoryx2 ports would only add a pointer hop.
#[allow(clippy::large_enum_variant)]
enum InPort<T: Message> {
    Iceoryx {
        subscriber: Subscriber<ipc::Service, T, ()>,
        listener: Listener<ipc::Service>,
    },
    Uds(Rc<uds::Subscriber<T>>),
}

impl<T: Message> Input<T> {
    /// Opens an input outside a [`Stage`] (the supervisor's own ports). Over the copying
    /// transport it is an observer: its publisher skips a message it has no room for rather
    /// than wait for it.
    pub fn open_standalone(node: &Node<ipc::Service>, domain: &Domain) -> Result<Self, StageError> {
        Self::open(
            node,
            domain,
            Rc::new(Counters::default()),
            T::QOS.subscriber_max_buffer,
            uds::FLAG_OBSERVER,
            uds::DEFAULT_CONNECT_TIMEOUT,
        )
    }

    fn open(
        node: &Node<ipc::Service>,
        domain: &Domain,
        counters: Rc<Counters>,
        buffer: usize,
        uds_flags: u16,
        connect_timeout: Duration,
    ) -> Result<Self, StageError> {
        let service = domain.service_name(T::SERVICE);
        let port = match domain.transport_of::<T>() {
            Transport::Uds => InPort::Uds(Rc::new(uds::Subscriber::new(
                domain.socket_path(T::SERVICE),
                buffer,
                uds_flags,
                connect_timeout,
            )?)),
            Transport::Iceoryx2 => {
                let ps = open_publish_subscribe::<T>(node, domain)?;
                let ev = open_event::<T>(node, domain)?;
                let subscriber = ps
                    .subscriber_builder()
                    .buffer_size(buffer)
                    .create()
                    .map_err(|e| StageError::Port {
                        port: "subscriber",
                        service: service.clone(),
                        source: Box::new(e),
                    })?;
                let listener = ev
                    .listener_builder()
                    .create()
                    .map_err(|e| StageError::Port {
                        port: "listener",
                        service: service.clone(),
                        source: Box::new(e),
                    })?;
                InPort::Iceoryx {
                    subscriber,
                    listener,
                }
            }
        };
        Ok(Input {
            service,
            port,
            counters,
            received: Cell::new(0),
            skipped: Cell::new(0),
            last_capture_ns: Cell::new(0),
        })
    }

    /// Asks for the messages' headers only, for an observer that reads nothing else (the
    /// supervisor's frames): over the copying transport the publisher then sends the header
    /// alone, and the rest of each message this input hands out is zero. Over iceoryx2 the
    /// whole message is there anyway (nothing is copied). Call it right after opening.
    pub fn headers_only(self) -> Self {
        if let InPort::Uds(sub) = &self.port {
            sub.set_headers_only();
        }
        self
    }

    /// The transport this input receives over.
    pub fn transport(&self) -> Transport {
        match self.port {
            InPort::Iceoryx { .. } => Transport::Iceoryx2,
            InPort::Uds(_) => Transport::Uds,
        }
    }

    /// Waits up to `timeout` for news on this input (for loops that wait on one input without
    /// a wait set; the samples are then taken with [`Self::take_latest`] or [`Self::take_all`]).
    pub fn timed_wait(&self, timeout: Duration) -> Result<(), StageError> {
        match &self.port {
            InPort::Iceoryx { listener, .. } => listener
                .timed_wait(|_| {}, timeout)
                .map(|_| ())
                .map_err(|e| StageError::Receive {
                    service: self.service.clone(),
                    source: Box::new(e),
                }),
            InPort::Uds(sub) => sub.wait(timeout),
        }
    }

    fn counted(&self, held: Held<T>, latest: bool) -> Received<T> {
        Counters::add(&self.received, 1);
        let r = Received {
            held,
            recv_ns: monotonic_ns(),
        };
        self.last_capture_ns.set(r.header().capture_ns);
        if latest {
            Counters::add(&self.counters.processed, 1);
            self.counters.last_frame_id.set(r.header().frame_id);
        }
        r
    }

    fn skip(&self) {
        Counters::add(&self.skipped, 1);
        Counters::add(&self.counters.skipped, 1);
    }

    /// The newest sample waiting, if any; older ones are released and counted as skipped.
    pub fn take_latest(&self) -> Result<Option<Received<T>>, StageError> {
        let latest = match &self.port {
            InPort::Iceoryx { subscriber, .. } => {
                let mut latest: Option<Sample<ipc::Service, T, ()>> = None;
                loop {
                    match subscriber.receive() {
                        Ok(Some(sample)) => {
                            if latest.replace(sample).is_some() {
                                self.skip();
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            return Err(StageError::Receive {
                                service: self.service.clone(),
                                source: Box::new(e),
                            })
                        }
                    }
                }
                latest.map(Held::Sample)
            }
            InPort::Uds(sub) => {
                sub.pump()?;
                let mut latest = None;
                while let Some(m) = sub.pop() {
                    if latest.replace(m).is_some() {
                        self.skip();
                    }
                }
                latest.map(Held::Owned)
            }
        };
        Ok(latest.map(|held| self.counted(held, true)))
    }

    /// Every sample waiting, oldest first (for inputs where nothing may be skipped).
    pub fn take_all(&self, mut f: impl FnMut(Received<T>)) -> Result<usize, StageError> {
        let mut n = 0;
        match &self.port {
            InPort::Iceoryx { subscriber, .. } => loop {
                match subscriber.receive() {
                    Ok(Some(sample)) => {
                        n += 1;
                        f(self.counted(Held::Sample(sample), false));
                    }
                    Ok(None) => return Ok(n),
                    Err(e) => {
                        return Err(StageError::Receive {
                            service: self.service.clone(),
                            source: Box::new(e),
                        })
                    }
                }
            },
            InPort::Uds(sub) => {
                sub.pump()?;
                while let Some(m) = sub.pop() {
                    n += 1;
                    f(self.counted(Held::Owned(m), false));
                }
                Ok(n)
            }
        }
    }

    /// Samples taken so far, and samples skipped because a newer one was waiting.
    pub fn stats(&self) -> (u64, u64) {
        (self.received.get(), self.skipped.get())
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

impl<T: Message> Wakeable for Input<T> {
    fn last_capture_ns(&self) -> Option<u64> {
        Some(self.last_capture_ns.get()).filter(|&c| c > 0)
    }
    fn listener(&self) -> &dyn WaitAttachment {
        match &self.port {
            InPort::Iceoryx { listener, .. } => listener,
            InPort::Uds(sub) => sub.wait_fd(),
        }
    }
    fn drain_events(&self) {
        match &self.port {
            InPort::Iceoryx { listener, .. } => {
                let _ = listener.try_wait(|_| {});
            }
            // An error stays with the subscriber: the next take returns it.
            InPort::Uds(sub) => {
                let _ = sub.pump();
            }
        }
    }
    /// Over iceoryx2: read from shared memory without a system call. Over a socket: the
    /// buffer, or one `recv` with `MSG_PEEK`.
    fn has_samples(&self) -> bool {
        match &self.port {
            InPort::Iceoryx { subscriber, .. } => subscriber.has_samples().unwrap_or(false),
            InPort::Uds(sub) => sub.has_samples(),
        }
    }
}

/// A publisher with its wake-up notifier.
pub struct Output<T: Message> {
    service: String,
    stage: StageId,
    port: OutPort<T>,
    sent: Cell<u64>,
}

/// How an output sends: through iceoryx2, or over a socket ([`uds`]) from a message built in
/// this process.
#[allow(clippy::large_enum_variant)]
enum OutPort<T: Message> {
    Iceoryx {
        publisher: Publisher<ipc::Service, T, ()>,
        notifier: Notifier<ipc::Service>,
    },
    Uds {
        publisher: uds::Publisher<T>,
        /// The message being written (the stage writes it here, then it is copied out).
        scratch: RefCell<Box<T>>,
    },
}

impl<T: Message> Output<T> {
    /// Opens an output for `stage` without a [`Stage`] (the supervisor's own ports).
    pub fn open(
        node: &Node<ipc::Service>,
        domain: &Domain,
        stage: StageId,
    ) -> Result<Self, StageError> {
        let service = domain.service_name(T::SERVICE);
        let port = match domain.transport_of::<T>() {
            Transport::Uds => OutPort::Uds {
                publisher: uds::Publisher::bind(domain.socket_path(T::SERVICE))?,
                scratch: RefCell::new(T::boxed_zeroed()),
            },
            Transport::Iceoryx2 => {
                let ps = open_publish_subscribe::<T>(node, domain)?;
                let ev = open_event::<T>(node, domain)?;
                let publisher = ps
                    .publisher_builder()
                    .create()
                    .map_err(|e| StageError::Port {
                        port: "publisher",
                        service: service.clone(),
                        source: Box::new(e),
                    })?;
                let notifier = ev
                    .notifier_builder()
                    .create()
                    .map_err(|e| StageError::Port {
                        port: "notifier",
                        service: service.clone(),
                        source: Box::new(e),
                    })?;
                OutPort::Iceoryx {
                    publisher,
                    notifier,
                }
            }
        };
        Ok(Output {
            service,
            stage,
            port,
            sent: Cell::new(0),
        })
    }

    /// The transport this output sends over.
    pub fn transport(&self) -> Transport {
        match self.port {
            OutPort::Iceoryx { .. } => Transport::Iceoryx2,
            OutPort::Uds { .. } => Transport::Uds,
        }
    }

    /// Connects subscribers that came since the last send and hands them the service's
    /// history. iceoryx2 does this only on a send otherwise, so a stage restarted between two
    /// sends of a rarely sent message (the templates and the world map, once per episode)
    /// would wait for the next episode; a publisher of such a message calls this on its tick.
    pub fn update_connections(&self) -> Result<(), StageError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        match &self.port {
            OutPort::Iceoryx { publisher, .. } => {
                publisher
                    .update_connections()
                    .map_err(|e| StageError::Send {
                        service: self.service.clone(),
                        step: "update connections",
                        source: Box::new(e),
                    })
            }
            OutPort::Uds { publisher, .. } => {
                publisher.accept_new();
                Ok(())
            }
        }
    }

    /// Sets `header` and appends this stage's trace stamp (when `recv_ns` is given); returns
    /// the send time stamped.
    fn stamp(&self, message: &mut T, header: Header, recv_ns: Option<u64>) -> u64 {
        let send_ns = monotonic_ns();
        let h = message.header_mut();
        *h = header;
        if let Some(recv_ns) = recv_ns {
            h.trace.push(TraceStamp {
                stage: self.stage as u32,
                _reserved: 0,
                recv_ns,
                send_ns,
            });
        }
        send_ns
    }

    /// Loans a sample, lets `write` fill it in place, sets `header`, appends this stage's trace
    /// stamp (when `recv_ns` is given: the time the input was taken), sends and notifies.
    /// Returns the send time stamped.
    ///
    /// `write` sees a zero-filled message for small types ([`Message::ZERO_ON_LOAN`]); for the
    /// image types it sees the slot's previous contents and must set every field it sends.
    /// Over the copying transport the slot is this output's own message, serialised and
    /// written to every subscriber's socket after the stamp (so the hop includes the copies).
    pub fn publish(
        &self,
        header: Header,
        recv_ns: Option<u64>,
        write: impl FnOnce(&mut T),
    ) -> Result<u64, StageError> {
        let (publisher, notifier) = match &self.port {
            OutPort::Iceoryx {
                publisher,
                notifier,
            } => (publisher, notifier),
            OutPort::Uds { publisher, scratch } => {
                let mut message = scratch.borrow_mut();
                if T::ZERO_ON_LOAN {
                    // SAFETY: the box holds one whole `T`, and all-zero bytes are a valid `T`
                    // (the `Message` contract).
                    unsafe { core::ptr::write_bytes(&mut **message as *mut T, 0, 1) };
                }
                write(&mut message);
                let send_ns = self.stamp(&mut message, header, recv_ns);
                publisher.send(&message);
                self.sent.set(self.sent.get() + 1);
                return Ok(send_ns);
            }
        };
        let mut sample = publisher.loan_uninit().map_err(|e| StageError::Send {
            service: self.service.clone(),
            step: "loan",
            source: Box::new(e),
        })?;
        let ptr = sample.payload_mut().as_mut_ptr();
        // SAFETY: `ptr` points to a loaned, properly aligned slot of `size_of::<T>()` bytes in
        // the data segment. `T: Message` guarantees every bit pattern is a valid `T`, and the
        // segment's bytes are always initialised (zero-filled by the kernel, then overwritten
        // by earlier samples), so viewing the slot as `&mut T` is sound. Zero-filling first
        // gives small messages a clean default.
        let message = unsafe {
            if T::ZERO_ON_LOAN {
                core::ptr::write_bytes(ptr, 0, 1);
            }
            &mut *ptr
        };
        write(message);
        let send_ns = self.stamp(message, header, recv_ns);
        // SAFETY: the payload was initialised above (see the comment on `message`).
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| StageError::Send {
            service: self.service.clone(),
            step: "send",
            source: Box::new(e),
        })?;
        self.sent.set(self.sent.get() + 1);
        notifier.notify().map_err(|e| StageError::Send {
            service: self.service.clone(),
            step: "notify",
            source: Box::new(e),
        })?;
        Ok(send_ns)
    }

    /// Publishes a recorded message as it was recorded (`cel replay`): `bytes` must be a whole
    /// `T` (its `size_of` bytes); header and trace are the recorded ones.
    pub fn publish_bytes(&self, bytes: &[u8]) -> Result<u64, StageError> {
        if bytes.len() != core::mem::size_of::<T>() {
            return Err(StageError::Recorded {
                service: self.service.clone(),
                detail: format!(
                    "a recorded sample of {} bytes, the contract's {} has {}",
                    bytes.len(),
                    T::contract_type_name(),
                    core::mem::size_of::<T>()
                ),
            });
        }
        // SAFETY: every message of the contract begins with its `Header` (a contract test
        // checks it), `bytes` holds a whole message, and `Header` is made of integers only, so
        // any bytes are a valid value; read unaligned, as `bytes` may sit anywhere.
        let header: Header = unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<Header>()) };
        self.publish(header, None, |m| {
            // SAFETY: `m` is a whole, aligned `T` in a loaned slot and `bytes` has exactly its
            // size; every bit pattern is a valid `T` (the `Message` contract).
            unsafe {
                core::ptr::copy_nonoverlapping(
                    bytes.as_ptr(),
                    (m as *mut T).cast::<u8>(),
                    bytes.len(),
                );
            }
        })
    }

    /// Publishes a message derived from `input`: same header and trace, plus this stage's
    /// stamp.
    pub fn publish_derived<I: Message>(
        &self,
        input: &Received<I>,
        write: impl FnOnce(&mut T),
    ) -> Result<u64, StageError> {
        self.publish(*input.header(), Some(input.recv_ns), write)
    }

    /// Messages sent so far.
    pub fn sent(&self) -> u64 {
        self.sent.get()
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

/// Runs a stage's `main`: prints the error of a failed start or run and exits with its code.
pub fn exit_with(result: Result<StopReason, StageError>) -> ! {
    match result {
        Ok(reason) => {
            crate::info!("stopped ({reason:?})");
            std::process::exit(exit_code::OK)
        }
        Err(e) => {
            crate::error!("{e}");
            std::process::exit(e.exit_code())
        }
    }
}
