//! One hop between two processes, one message in flight, timed one way from CLOCK_MONOTONIC
//! stamps (comparable across processes): over iceoryx2 through the stage runtime (zero-copy:
//! the sender writes the message in a loaned shared-memory slot, the receiver reads it there)
//! and over a Unix domain socket (the copying baseline: the message is serialised into a
//! buffer, written, read and deserialised into a typed message again).
//!
//! The socket side is given the cheapest serialisation there is, a byte copy of the
//! `#[repr(C)]` message (only the used part of a frame's pixels), so the ratio is the least
//! that zero-copy buys over a socket; a real serialiser (serde, protobuf) costs more.

use cel_stage::{Input, Output};
use iceoryx2::prelude::*;
use shared_types::*;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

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

    pub fn parse(text: &str) -> Result<Self, String> {
        if text == "map" {
            return Ok(HopPayload::Map);
        }
        let size = text
            .strip_prefix("frame:")
            .ok_or_else(|| format!("payload '{text}': expected map or frame:WxH"))?;
        let (w, h) = size
            .split_once('x')
            .ok_or_else(|| format!("payload '{text}': expected frame:WxH"))?;
        let (width, height): (u32, u32) = (
            w.parse().map_err(|_| format!("payload '{text}': width"))?,
            h.parse().map_err(|_| format!("payload '{text}': height"))?,
        );
        if width == 0 || height == 0 || (width * height * 3) as usize > MAX_FRAME_BYTES {
            return Err(format!(
                "payload '{text}': a frame holds at most {MAX_FRAME_BYTES} bytes"
            ));
        }
        Ok(HopPayload::Frame { width, height })
    }
}

/// One-way latencies of `n` round trips, ns: out (sender to peer) and back.
#[derive(Debug, Default)]
pub struct Hops {
    pub out_ns: Vec<u64>,
    pub back_ns: Vec<u64>,
}

impl Hops {
    /// One round trip: the reply's trace (our send stamp, the peer's) and our receive time.
    fn record(&mut self, stamps: &[TraceStamp], recv_ns: u64) {
        if let [ours, peer, ..] = stamps {
            self.out_ns.push(peer.recv_ns.saturating_sub(ours.send_ns));
            self.back_ns.push(recv_ns.saturating_sub(peer.send_ns));
        }
    }
}

/// Waits `gap_us` between round trips (0: back to back).
fn pace(gap_us: u64) {
    if gap_us > 0 {
        std::thread::sleep(Duration::from_micros(gap_us));
    }
}

/// Starts `cel-bench-echo` in `domain`, answering frames (`mode` "frame") or maps ("map").
pub fn spawn_echo(domain: &Domain, mode: &str) -> Result<Child, String> {
    Command::new(bin("cel-bench-echo"))
        .args([
            "--domain",
            domain.as_str(),
            "--mode",
            mode,
            "--log-level",
            "warn",
        ])
        .stdin(Stdio::null())
        .spawn()
        .map_err(|e| format!("cel-bench-echo (cargo build --release --workspace): {e}"))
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

/// Over iceoryx2 with `cel-bench-echo` as the peer, paced every `gap_us` (0: back to back).
pub fn iceoryx(payload: HopPayload, n: usize, gap_us: u64) -> Result<Hops, String> {
    let tag = match payload {
        HopPayload::Map => "map".to_string(),
        HopPayload::Frame { width, height } => format!("f{width}x{height}"),
    };
    let domain = Domain::new(&format!("bench-hop-{tag}-{}", std::process::id()))
        .map_err(|e| e.to_string())?;
    let config = domain.iceoryx_config().map_err(|e| e.to_string())?;
    let result = iceoryx_in(&domain, &config, payload, n, gap_us);
    cel_orchestrator::cleanup::clean_domain(&domain, &config);
    result
}

fn iceoryx_in(
    domain: &Domain,
    config: &iceoryx2::config::Config,
    payload: HopPayload,
    n: usize,
    gap_us: u64,
) -> Result<Hops, String> {
    let node = NodeBuilder::new()
        .config(config)
        .create::<ipc::Service>()
        .map_err(|e| format!("node: {e:?}"))?;
    let mode = if payload == HopPayload::Map {
        "map"
    } else {
        "frame"
    };
    let child = spawn_echo(domain, mode)?;
    let io = || -> Result<Hops, String> {
        let e = |e: cel_stage::StageError| e.to_string();
        let frames: Output<Frame> = Output::open(&node, domain, StageId::Simulator).map_err(e)?;
        let maps_out: Output<SimilarityMap> =
            Output::open(&node, domain, StageId::Simulator).map_err(e)?;
        let maps_in: Input<SimilarityMap> = Input::open_standalone(&node, domain).map_err(e)?;
        let fused_in: Input<FusedState> = Input::open_standalone(&node, domain).map_err(e)?;
        let send = |k: u64| -> Result<(), String> {
            let h = Header {
                frame_id: k,
                ..Header::default()
            };
            match payload {
                HopPayload::Frame { width, height } => frames
                    .publish(h, Some(monotonic_ns()), |f| {
                        f.width = width;
                        f.height = height;
                        f.stride = width * 3;
                        f.encoding = encoding::RGB8;
                        f.pixels[..(width * height * 3) as usize].fill(k as u8);
                    })
                    .map(|_| ())
                    .map_err(e),
                HopPayload::Map => maps_out
                    .publish(h, Some(monotonic_ns()), |m| {
                        m.values = [k as f32; GRID_CELLS]
                    })
                    .map(|_| ())
                    .map_err(e),
            }
        };
        // The reply's trace and our receive time.
        let wait = || -> Option<(Trace, u64)> {
            for _ in 0..200 {
                if payload == HopPayload::Map {
                    let _ = fused_in.timed_wait(Duration::from_millis(10));
                    if let Ok(Some(f)) = fused_in.take_latest() {
                        return Some((f.header.trace, f.recv_ns));
                    }
                } else {
                    let _ = maps_in.timed_wait(Duration::from_millis(10));
                    if let Ok(Some(m)) = maps_in.take_latest() {
                        return Some((m.header.trace, m.recv_ns));
                    }
                }
            }
            None
        };
        let mut up = false;
        for _ in 0..300 {
            send(0)?;
            if wait().is_some() {
                up = true;
                break;
            }
        }
        if !up {
            return Err("cel-bench-echo never answered".into());
        }
        let mut hops = Hops::default();
        for k in 1..=n as u64 {
            send(k)?;
            let (trace, recv) = wait().ok_or("no reply within 2 s")?;
            hops.record(trace.stamps(), recv);
            pace(gap_us);
        }
        Ok(hops)
    };
    let result = io();
    end(child);
    result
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
pub fn uds_peer(socket: &Path, payload: HopPayload) -> Result<(), String> {
    let listener = UnixListener::bind(socket).map_err(|e| format!("{}: {e}", socket.display()))?;
    let (mut s, _) = listener.accept().map_err(|e| e.to_string())?;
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
        write_message(&mut s, reply).map_err(|e| e.to_string())?;
    }
}

/// Over a Unix domain socket with `cel-bench-transport --peer` as the peer, paced every
/// `gap_us` (0: back to back). Out: from the sender's stamp (the message written, before it
/// is serialised) to the peer's (deserialised into a typed message); back likewise.
pub fn uds(payload: HopPayload, n: usize, gap_us: u64) -> Result<Hops, String> {
    let dir = std::env::temp_dir().join(format!("cel-bench-uds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let socket = dir.join(format!("{}.sock", payload.arg().replace(':', "-")));
    let _ = std::fs::remove_file(&socket);
    let child = Command::new(bin("cel-bench-transport"))
        .arg("--peer")
        .arg(&socket)
        .args(["--payload", &payload.arg()])
        .stdin(Stdio::null())
        .spawn()
        .map_err(|e| format!("cel-bench-transport --peer: {e}"))?;
    let result = uds_with(&socket, payload, n, gap_us);
    end(child);
    let _ = std::fs::remove_dir_all(&dir);
    result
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

fn uds_with(socket: &Path, payload: HopPayload, n: usize, gap_us: u64) -> Result<Hops, String> {
    let mut s = None;
    for _ in 0..500 {
        match UnixStream::connect(socket) {
            Ok(c) => {
                s = Some(c);
                break;
            }
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    }
    let mut s = s.ok_or_else(|| format!("{}: the peer never listened", socket.display()))?;
    let mut frame = Frame::boxed_zeroed();
    let mut map = SimilarityMap::boxed_zeroed();
    let mut reply_map = SimilarityMap::boxed_zeroed();
    let mut reply_fused = FusedState::boxed_zeroed();
    let (mut out, mut buf) = (Vec::new(), Vec::new());
    let mut hops = Hops::default();
    for k in 0..=n as u64 {
        let header = Header {
            frame_id: k,
            ..Header::default()
        };
        // The message, written as a stage writes it, then stamped and serialised.
        out.clear();
        match payload {
            HopPayload::Frame { width, height } => {
                frame.width = width;
                frame.height = height;
                frame.stride = width * 3;
                frame.encoding = encoding::RGB8;
                frame.pixels[..(width * height * 3) as usize].fill(k as u8);
                frame.header = header;
                frame.header.trace.push(sent_now());
                out.extend_from_slice(&bytes_of(&*frame)[..payload.used_bytes()]);
            }
            HopPayload::Map => {
                map.values = [k as f32; GRID_CELLS];
                map.header = header;
                map.header.trace.push(sent_now());
                out.extend_from_slice(bytes_of(&*map));
            }
        }
        write_message(&mut s, &out).map_err(|e| format!("send: {e}"))?;
        read_message(&mut s, &mut buf).map_err(|e| format!("reply: {e}"))?;
        let trace = match payload {
            HopPayload::Frame { .. } => {
                copy_into(&mut *reply_map, &buf);
                reply_map.header.trace
            }
            HopPayload::Map => {
                copy_into(&mut *reply_fused, &buf);
                reply_fused.header.trace
            }
        };
        let recv = monotonic_ns();
        // Round 0 connects and warms up.
        if k > 0 {
            hops.record(trace.stamps(), recv);
        }
        pace(gap_us);
    }
    Ok(hops)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_read_back_and_bad_ones_are_refused() {
        for p in [
            HopPayload::Map,
            HopPayload::Frame {
                width: 160,
                height: 120,
            },
            HopPayload::Frame {
                width: 640,
                height: 480,
            },
        ] {
            assert_eq!(HopPayload::parse(&p.arg()), Ok(p));
        }
        assert!(HopPayload::parse("frame:10").is_err());
        assert!(HopPayload::parse("frame:4000x4000").is_err());
        assert!(HopPayload::parse("frames").is_err());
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
}
