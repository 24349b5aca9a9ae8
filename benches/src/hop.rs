//! One hop between two processes, one message in flight, timed one way from CLOCK_MONOTONIC
//! stamps (comparable across processes), over three transports:
//!
//! - [`HopTransport::Iceoryx2`]: the stage runtime on iceoryx2 (zero-copy: the sender writes
//!   the message in a loaned shared-memory slot, the receiver reads it there).
//! - [`HopTransport::Uds`]: the stage runtime on its copying transport, what `cel run/bench
//!   --transport uds` flies (`cel_stage::uds`: the message is written into a buffer of the
//!   sender's, copied into the kernel with one `sendmsg`, copied out into an owned message).
//! - [`HopTransport::Socket`]: a hand-written Unix socket exchange outside the stage runtime,
//!   where the message is serialised into a separate buffer first (one copy more on each side).
//!
//! Both socket sides are given the cheapest serialisation there is, a byte copy of the
//! `#[repr(C)]` message (only the used part of a frame's pixels), so the ratio is the least
//! that zero-copy buys over a socket; a real serialiser (serde, protobuf) costs more.
//!
//! The peer is `cel-bench-echo` (a stage, for the first two) or `cel-bench-transport --peer`
//! (the third); it answers a frame with a similarity map and a map with a fused state, its
//! receive and send stamps in the reply's trace.

use cel_stage::{Input, Output, StageError};
use iceoryx2::prelude::*;
use shared_types::*;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Why a hop could not be measured.
#[derive(Debug, thiserror::Error)]
pub enum HopError {
    #[error("payload '{text}': {detail}")]
    Payload { text: String, detail: String },
    #[error("cannot start {program} (cargo build --release --workspace): {source}")]
    Spawn {
        program: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Domain(#[from] DomainError),
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error(transparent)]
    Stage(#[from] StageError),
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    #[error("{path}: {detail}")]
    File { path: PathBuf, detail: String },
    #[error("socket {path}: {detail}")]
    Socket { path: PathBuf, detail: String },
    #[error("{transport}, {payload}: {what}")]
    NoReply {
        transport: &'static str,
        payload: String,
        what: String,
    },
}

/// What travels out; the reply is a similarity map for a frame and a fused state for a map
/// (what the pipeline answers with).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HopPayload {
    /// A 15x15 similarity map.
    Map,
    /// An RGB frame of this size, every pixel written each time.
    Frame { width: u32, height: u32 },
}

impl HopPayload {
    /// The map and the three frame sizes of issue 15's table.
    pub const TABLE: [HopPayload; 4] = [
        HopPayload::Map,
        HopPayload::Frame {
            width: 160,
            height: 120,
        },
        HopPayload::Frame {
            width: 480,
            height: 480,
        },
        HopPayload::Frame {
            width: 640,
            height: 480,
        },
    ];

    /// The bytes that carry information (a frame's header and its used pixels).
    pub fn used_bytes(&self) -> usize {
        match *self {
            HopPayload::Map => core::mem::size_of::<SimilarityMap>(),
            HopPayload::Frame { width, height } => {
                core::mem::offset_of!(Frame, pixels) + (width * height * 3) as usize
            }
        }
    }

    pub fn label(&self) -> String {
        match *self {
            HopPayload::Map => format!("SimilarityMap 15x15 f32 ({} B)", self.used_bytes()),
            HopPayload::Frame { width, height } => {
                format!("Frame {width}x{height} RGB ({} B)", self.used_bytes())
            }
        }
    }

    /// The peer's command-line form (`map`, `frame:WxH`).
    pub fn arg(&self) -> String {
        match *self {
            HopPayload::Map => "map".into(),
            HopPayload::Frame { width, height } => format!("frame:{width}x{height}"),
        }
    }

    /// A short tag for domain and file names (`map`, `f640x480`).
    fn tag(&self) -> String {
        match *self {
            HopPayload::Map => "map".into(),
            HopPayload::Frame { width, height } => format!("f{width}x{height}"),
        }
    }

    pub fn parse(text: &str) -> Result<Self, HopError> {
        let bad = |detail: &str| HopError::Payload {
            text: text.to_string(),
            detail: detail.to_string(),
        };
        if text == "map" {
            return Ok(HopPayload::Map);
        }
        let size = text
            .strip_prefix("frame:")
            .ok_or_else(|| bad("expected map or frame:WxH"))?;
        let (w, h) = size
            .split_once('x')
            .ok_or_else(|| bad("expected frame:WxH"))?;
        let (width, height): (u32, u32) = (
            w.parse().map_err(|_| bad("width"))?,
            h.parse().map_err(|_| bad("height"))?,
        );
        if width == 0 || height == 0 || (width as usize * height as usize * 3) > MAX_FRAME_BYTES {
            return Err(bad(&format!("a frame holds 1 to {MAX_FRAME_BYTES} bytes")));
        }
        Ok(HopPayload::Frame { width, height })
    }
}

/// How a hop travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HopTransport {
    /// The stage runtime on iceoryx2 (zero-copy).
    Iceoryx2,
    /// The stage runtime on Unix sockets with copies (`--transport uds`).
    Uds,
    /// A hand-written Unix socket exchange with a serialisation buffer on each side.
    Socket,
}

impl HopTransport {
    pub const ALL: [HopTransport; 3] = [
        HopTransport::Iceoryx2,
        HopTransport::Uds,
        HopTransport::Socket,
    ];

    pub fn name(self) -> &'static str {
        match self {
            HopTransport::Iceoryx2 => "iceoryx2",
            HopTransport::Uds => "uds",
            HopTransport::Socket => "socket",
        }
    }
}

/// One-way latencies of `n` round trips, ns: out (sender to peer) and back.
#[derive(Debug, Default, Clone)]
pub struct Hops {
    pub out_ns: Vec<u64>,
    pub back_ns: Vec<u64>,
}

impl Hops {
    /// One round trip from the reply's trace (our send stamp, the peer's) and our receive
    /// time; `None` if the trace lacks the two stamps.
    fn trip(stamps: &[TraceStamp], recv_ns: u64) -> Option<(u64, u64)> {
        match stamps {
            [ours, peer, ..] => Some((
                peer.recv_ns.saturating_sub(ours.send_ns),
                recv_ns.saturating_sub(peer.send_ns),
            )),
            _ => None,
        }
    }
}

/// An open hop: a peer process and the ports to it, ready for round trips.
pub trait Link {
    /// One round trip with message `k` (each `k` once, increasing): the one-way latencies out
    /// and back, ns.
    fn trip(&mut self, k: u64) -> Result<(u64, u64), HopError>;
}

/// Opens a hop for `payload` over `transport`: starts the peer and waits until it answers.
pub fn open(transport: HopTransport, payload: HopPayload) -> Result<Box<dyn Link>, HopError> {
    Ok(match transport {
        HopTransport::Iceoryx2 => Box::new(StageLink::open(Transport::Iceoryx2, payload)?),
        HopTransport::Uds => Box::new(StageLink::open(Transport::Uds, payload)?),
        HopTransport::Socket => Box::new(SocketLink::open(payload)?),
    })
}

/// `n` round trips over a fresh hop, paced every `gap_us` (0: back to back).
pub fn measure(
    transport: HopTransport,
    payload: HopPayload,
    n: usize,
    gap_us: u64,
) -> Result<Hops, HopError> {
    let mut link = open(transport, payload)?;
    let mut hops = Hops::default();
    for k in 1..=n as u64 {
        let (out, back) = link.trip(k)?;
        hops.out_ns.push(out);
        hops.back_ns.push(back);
        pace(gap_us);
    }
    Ok(hops)
}

/// Over iceoryx2 through the stage runtime (what `cel-bench-loop` reports).
pub fn iceoryx(payload: HopPayload, n: usize, gap_us: u64) -> Result<Hops, HopError> {
    measure(HopTransport::Iceoryx2, payload, n, gap_us)
}

/// Waits `gap_us` (0: not at all).
pub fn pace(gap_us: u64) {
    if gap_us > 0 {
        std::thread::sleep(Duration::from_micros(gap_us));
    }
}

/// Starts `cel-bench-echo` in `domain`, answering frames (`mode` "frame") or maps ("map").
pub fn spawn_echo(domain: &Domain, mode: &str) -> Result<Child, HopError> {
    spawn_echo_with(domain, mode, None)
}

/// As [`spawn_echo`], with a stage configuration file (its `[run]` may name a transport).
pub fn spawn_echo_with(
    domain: &Domain,
    mode: &str,
    config: Option<&Path>,
) -> Result<Child, HopError> {
    let program = bin("cel-bench-echo");
    let mut cmd = Command::new(&program);
    cmd.args([
        "--domain",
        domain.as_str(),
        "--mode",
        mode,
        "--log-level",
        "warn",
    ]);
    if let Some(path) = config {
        cmd.arg("--config").arg(path);
    }
    cmd.stdin(Stdio::null())
        .spawn()
        .map_err(|source| HopError::Spawn {
            program: program.display().to_string(),
            source,
        })
}

/// The binaries next to the running one (target/release).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    if dir.ends_with("deps") {
        dir.parent().map(|p| p.join(name)).unwrap_or_default()
    } else {
        dir.join(name)
    }
}

/// Ends a peer: SIGTERM, then reap it.
fn end(mut child: Child) {
    // SAFETY: kill has no memory-safety preconditions.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
}

/// How long a peer may take to answer its first message, and any later one.
const STARTUP: Duration = Duration::from_secs(20);
const REPLY: Duration = Duration::from_secs(2);

/// The ports of a stage-runtime hop: out goes the payload, back comes the reply.
enum StagePorts {
    Frame {
        out: Output<Frame>,
        back: Input<SimilarityMap>,
    },
    Map {
        out: Output<SimilarityMap>,
        back: Input<FusedState>,
    },
}

/// A hop through the stage runtime, to `cel-bench-echo`, over iceoryx2 or `uds`.
struct StageLink {
    transport: Transport,
    payload: HopPayload,
    // Dropped (in `Drop`) before the node, and both before the domain's files are removed.
    ports: Option<StagePorts>,
    node: Option<Node<ipc::Service>>,
    child: Option<Child>,
    domain: Domain,
    config: iceoryx2::config::Config,
    /// The echo's configuration file's directory.
    scratch: PathBuf,
}

/// The domain of this process's stage-runtime hop for `payload` over `transport`.
pub fn stage_domain(transport: Transport, payload: HopPayload) -> Result<Domain, HopError> {
    Ok(Domain::new(&format!(
        "hop-{transport}-{}-{}",
        payload.tag(),
        std::process::id()
    ))?
    .with_transport(transport))
}

/// The directory of this process's hand-written socket hop for `payload`.
pub fn socket_dir(payload: HopPayload) -> PathBuf {
    std::env::temp_dir().join(format!(
        "cel-bench-socket-{}-{}",
        payload.tag(),
        std::process::id()
    ))
}

impl StageLink {
    fn open(transport: Transport, payload: HopPayload) -> Result<Self, HopError> {
        let domain = stage_domain(transport, payload)?;
        let config = domain.iceoryx_config()?;
        let scratch = std::env::temp_dir().join(format!("cel-{}", domain.as_str()));
        let mut link = StageLink {
            transport,
            payload,
            ports: None,
            node: None,
            child: None,
            domain,
            config,
            scratch,
        };
        // On an error `link` is dropped: the peer ended, the domain's files removed.
        link.start()?;
        Ok(link)
    }

    fn start(&mut self) -> Result<(), HopError> {
        let node = NodeBuilder::new()
            .config(&self.config)
            .create::<ipc::Service>()
            .map_err(|e| HopError::Iceoryx(format!("node: {e:?}")))?;
        // The outputs first: over sockets the publisher listens before the echo connects.
        let ports = match self.payload {
            HopPayload::Frame { .. } => StagePorts::Frame {
                out: Output::open(&node, &self.domain, StageId::Simulator)?,
                back: Input::open_standalone(&node, &self.domain)?,
            },
            HopPayload::Map => StagePorts::Map {
                out: Output::open(&node, &self.domain, StageId::Perception)?,
                back: Input::open_standalone(&node, &self.domain)?,
            },
        };
        self.node = Some(node);
        self.ports = Some(ports);
        std::fs::create_dir_all(&self.scratch).map_err(|e| HopError::File {
            path: self.scratch.clone(),
            detail: e.to_string(),
        })?;
        let echo_config = self.scratch.join("echo.toml");
        let text = format!("[run]\ntransport = \"{}\"\n", self.transport);
        std::fs::write(&echo_config, text).map_err(|e| HopError::File {
            path: echo_config.clone(),
            detail: e.to_string(),
        })?;
        let mode = match self.payload {
            HopPayload::Map => "map",
            HopPayload::Frame { .. } => "frame",
        };
        self.child = Some(spawn_echo_with(&self.domain, mode, Some(&echo_config))?);
        // Until the echo is up, messages go unanswered (over sockets, to nobody).
        let t0 = Instant::now();
        let mut k = 0u64;
        loop {
            k += 1;
            self.send(k)?;
            if self.reply(k, Duration::from_millis(100))?.is_some() {
                return Ok(());
            }
            if t0.elapsed() > STARTUP {
                return Err(self.no_reply(format!(
                    "cel-bench-echo never answered in {} s",
                    STARTUP.as_secs()
                )));
            }
        }
    }

    fn no_reply(&self, what: String) -> HopError {
        HopError::NoReply {
            transport: self.transport.name(),
            payload: self.payload.label(),
            what,
        }
    }

    /// Sends message `k` (startup uses 1, 2, ...; trips go on from far above).
    fn send(&self, k: u64) -> Result<(), HopError> {
        let h = Header {
            frame_id: k,
            ..Header::default()
        };
        match (&self.ports, self.payload) {
            (Some(StagePorts::Frame { out, .. }), HopPayload::Frame { width, height }) => {
                out.publish(h, Some(monotonic_ns()), |f| {
                    f.width = width;
                    f.height = height;
                    f.stride = width * 3;
                    f.encoding = encoding::RGB8;
                    f.pixels[..(width * height * 3) as usize].fill(k as u8);
                })?;
            }
            (Some(StagePorts::Map { out, .. }), _) => {
                out.publish(h, Some(monotonic_ns()), |m| {
                    m.values = [k as f32; GRID_CELLS]
                })?;
            }
            _ => return Err(self.no_reply("the ports are not open".into())),
        }
        Ok(())
    }

    /// The reply to message `k` (its trace and our receive time), waited for up to `within`;
    /// replies to earlier messages are passed over.
    fn reply(&self, k: u64, within: Duration) -> Result<Option<(Trace, u64)>, HopError> {
        let t0 = Instant::now();
        while t0.elapsed() < within {
            let left = within.saturating_sub(t0.elapsed());
            let got = match &self.ports {
                Some(StagePorts::Frame { back, .. }) => {
                    back.timed_wait(left)?;
                    back.take_latest()?
                        .map(|m| (m.header.frame_id, m.header.trace, m.recv_ns))
                }
                Some(StagePorts::Map { back, .. }) => {
                    back.timed_wait(left)?;
                    back.take_latest()?
                        .map(|m| (m.header.frame_id, m.header.trace, m.recv_ns))
                }
                None => None,
            };
            if let Some((id, trace, recv)) = got {
                if id == k {
                    return Ok(Some((trace, recv)));
                }
            }
        }
        Ok(None)
    }
}

/// Trips count from here, above any startup message.
const FIRST_TRIP: u64 = 1 << 32;

impl Link for StageLink {
    fn trip(&mut self, k: u64) -> Result<(u64, u64), HopError> {
        let k = FIRST_TRIP + k;
        self.send(k)?;
        let (trace, recv) = self
            .reply(k, REPLY)?
            .ok_or_else(|| self.no_reply(format!("no reply within {} s", REPLY.as_secs())))?;
        Hops::trip(trace.stamps(), recv)
            .ok_or_else(|| self.no_reply("a reply without the echo's stamp".into()))
    }
}

impl Drop for StageLink {
    fn drop(&mut self) {
        if let Some(child) = self.child.take() {
            end(child);
        }
        self.ports = None;
        self.node = None;
        cel_orchestrator::cleanup::clean_domain(&self.domain, &self.config);
        let _ = std::fs::remove_dir_all(&self.scratch);
    }
}

/// The bytes of a message (padding included: messages are built zeroed).
fn bytes_of<T: Message>(m: &T) -> &[u8] {
    // SAFETY: `m` is a whole `T`; messages are plain integers, floats and arrays of them,
    // built from zeroed memory here, so every byte is initialised.
    unsafe { core::slice::from_raw_parts((m as *const T).cast::<u8>(), core::mem::size_of::<T>()) }
}

/// Deserialises `bytes` into `m` (a byte copy; a short buffer leaves the rest as it was).
fn copy_into<T: Message>(m: &mut T, bytes: &[u8]) {
    let n = bytes.len().min(core::mem::size_of::<T>());
    // SAFETY: at most size_of::<T>() bytes are written into a whole `T`, and every bit
    // pattern is a valid `T` (the `Message` contract).
    unsafe {
        core::ptr::copy_nonoverlapping(bytes.as_ptr(), (m as *mut T).cast::<u8>(), n);
    }
}

/// Writes one length-prefixed message.
fn write_message(s: &mut UnixStream, buf: &[u8]) -> std::io::Result<()> {
    s.write_all(&(buf.len() as u32).to_le_bytes())?;
    s.write_all(buf)
}

/// Reads one length-prefixed message into `buf` (resized to it).
fn read_message(s: &mut UnixStream, buf: &mut Vec<u8>) -> std::io::Result<()> {
    let mut len = [0u8; 4];
    s.read_exact(&mut len)?;
    buf.resize(u32::from_le_bytes(len) as usize, 0);
    s.read_exact(buf)
}

/// The socket peer (`cel-bench-transport --peer SOCKET --payload P`): accepts one connection
/// and answers each message as `cel-bench-echo` does, with a map for a frame and a fused state
/// for a map, the receive and send stamps in the reply's trace.
pub fn uds_peer(socket: &Path, payload: HopPayload) -> Result<(), HopError> {
    let err = |detail: String| HopError::Socket {
        path: socket.to_path_buf(),
        detail,
    };
    let listener = UnixListener::bind(socket).map_err(|e| err(format!("listen: {e}")))?;
    let (mut s, _) = listener.accept().map_err(|e| err(format!("accept: {e}")))?;
    let mut buf = Vec::new();
    let mut frame = Frame::boxed_zeroed();
    let mut map = SimilarityMap::boxed_zeroed();
    let mut fused = FusedState::boxed_zeroed();
    loop {
        if read_message(&mut s, &mut buf).is_err() {
            return Ok(()); // the sender hung up: done
        }
        let header = match payload {
            HopPayload::Frame { .. } => {
                copy_into(&mut *frame, &buf);
                frame.header
            }
            HopPayload::Map => {
                copy_into(&mut *map, &buf);
                map.header
            }
        };
        let recv_ns = monotonic_ns();
        let mut h = header;
        let first = buf.last().copied().unwrap_or(0);
        let stamp = |h: &mut Header| {
            h.trace.push(TraceStamp {
                stage: StageId::Perception as u32,
                _reserved: 0,
                recv_ns,
                send_ns: monotonic_ns(),
            })
        };
        let reply: &[u8] = match payload {
            HopPayload::Frame { .. } => {
                stamp(&mut h);
                map.header = h;
                map.values[0] = first as f32;
                bytes_of(&*map)
            }
            HopPayload::Map => {
                stamp(&mut h);
                fused.header = h;
                bytes_of(&*fused)
            }
        };
        write_message(&mut s, reply).map_err(|e| err(format!("reply: {e}")))?;
    }
}

/// The sender's stamp: sent now.
fn sent_now() -> TraceStamp {
    TraceStamp {
        stage: StageId::Simulator as u32,
        _reserved: 0,
        recv_ns: 0,
        send_ns: monotonic_ns(),
    }
}

/// A hand-written socket hop to `cel-bench-transport --peer`. Out: from the sender's stamp
/// (the message written, before it is serialised into the buffer) to the peer's (deserialised
/// into a typed message); back likewise.
struct SocketLink {
    payload: HopPayload,
    stream: Option<UnixStream>,
    child: Option<Child>,
    dir: PathBuf,
    socket: PathBuf,
    frame: Box<Frame>,
    map: Box<SimilarityMap>,
    reply_map: Box<SimilarityMap>,
    reply_fused: Box<FusedState>,
    out: Vec<u8>,
    buf: Vec<u8>,
}

impl SocketLink {
    fn open(payload: HopPayload) -> Result<Self, HopError> {
        let dir = socket_dir(payload);
        let socket = dir.join("hop.sock");
        let mut link = SocketLink {
            payload,
            stream: None,
            child: None,
            dir,
            socket,
            frame: Frame::boxed_zeroed(),
            map: SimilarityMap::boxed_zeroed(),
            reply_map: SimilarityMap::boxed_zeroed(),
            reply_fused: FusedState::boxed_zeroed(),
            out: Vec::new(),
            buf: Vec::new(),
        };
        link.start()?;
        Ok(link)
    }

    fn err(&self, detail: String) -> HopError {
        HopError::Socket {
            path: self.socket.clone(),
            detail,
        }
    }

    fn start(&mut self) -> Result<(), HopError> {
        std::fs::create_dir_all(&self.dir).map_err(|e| HopError::File {
            path: self.dir.clone(),
            detail: e.to_string(),
        })?;
        let _ = std::fs::remove_file(&self.socket);
        let program = bin("cel-bench-transport");
        let child = Command::new(&program)
            .arg("--peer")
            .arg(&self.socket)
            .args(["--payload", &self.payload.arg()])
            .stdin(Stdio::null())
            .spawn()
            .map_err(|source| HopError::Spawn {
                program: program.display().to_string(),
                source,
            })?;
        self.child = Some(child);
        let t0 = Instant::now();
        while self.stream.is_none() {
            match UnixStream::connect(&self.socket) {
                Ok(c) => self.stream = Some(c),
                Err(e) if t0.elapsed() > STARTUP => {
                    return Err(self.err(format!("the peer never listened: {e}")))
                }
                Err(_) => std::thread::sleep(Duration::from_millis(10)),
            }
        }
        // One round trip to warm up.
        self.trip(0).map(|_| ())
    }
}

impl Link for SocketLink {
    fn trip(&mut self, k: u64) -> Result<(u64, u64), HopError> {
        let header = Header {
            frame_id: k,
            ..Header::default()
        };
        // The message, written as a stage writes it, then stamped and serialised.
        self.out.clear();
        match self.payload {
            HopPayload::Frame { width, height } => {
                let f = &mut self.frame;
                f.width = width;
                f.height = height;
                f.stride = width * 3;
                f.encoding = encoding::RGB8;
                f.pixels[..(width * height * 3) as usize].fill(k as u8);
                f.header = header;
                f.header.trace.push(sent_now());
                self.out
                    .extend_from_slice(&bytes_of(&**f)[..self.payload.used_bytes()]);
            }
            HopPayload::Map => {
                let m = &mut self.map;
                m.values = [k as f32; GRID_CELLS];
                m.header = header;
                m.header.trace.push(sent_now());
                self.out.extend_from_slice(bytes_of(&**m));
            }
        }
        let Some(s) = self.stream.as_mut() else {
            return Err(self.err("not connected".into()));
        };
        let sent = write_message(s, &self.out).and_then(|_| read_message(s, &mut self.buf));
        if let Err(e) = sent {
            return Err(self.err(format!("round trip: {e}")));
        }
        let trace = match self.payload {
            HopPayload::Frame { .. } => {
                copy_into(&mut *self.reply_map, &self.buf);
                self.reply_map.header.trace
            }
            HopPayload::Map => {
                copy_into(&mut *self.reply_fused, &self.buf);
                self.reply_fused.header.trace
            }
        };
        let recv = monotonic_ns();
        Hops::trip(trace.stamps(), recv).ok_or_else(|| self.err("a reply without stamps".into()))
    }
}

impl Drop for SocketLink {
    fn drop(&mut self) {
        // Hanging up ends the peer's loop; SIGTERM covers a peer that never accepted.
        self.stream = None;
        if let Some(child) = self.child.take() {
            end(child);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_read_back_and_bad_ones_are_refused() {
        for p in HopPayload::TABLE {
            assert_eq!(HopPayload::parse(&p.arg()).ok(), Some(p));
        }
        assert!(HopPayload::parse("frame:10").is_err());
        assert!(HopPayload::parse("frame:4000x4000").is_err());
        let e = HopPayload::parse("frames").unwrap_err().to_string();
        assert!(e.contains("'frames'"), "{e}");
    }

    #[test]
    fn a_frame_carries_its_header_and_its_used_pixels_only() {
        let p = HopPayload::Frame {
            width: 160,
            height: 120,
        };
        assert_eq!(
            p.used_bytes(),
            core::mem::offset_of!(Frame, pixels) + 160 * 120 * 3
        );
    }

    #[test]
    fn a_trip_is_read_from_the_two_stamps() {
        let ours = TraceStamp {
            send_ns: 100,
            ..TraceStamp::default()
        };
        let peer = TraceStamp {
            recv_ns: 130,
            send_ns: 150,
            ..TraceStamp::default()
        };
        assert_eq!(Hops::trip(&[ours, peer], 190), Some((30, 40)));
        assert_eq!(Hops::trip(&[ours], 190), None);
    }
}
