//! The copying transport under [`crate::Input`] and [`crate::Output`]: the data services over
//! Unix domain sockets (docs/benchmarks.md, "The whole pipeline over sockets").
//!
//! - One stream socket per service, `<socket dir>/<service>.sock` ([`Domain::socket_path`]):
//!   the publisher listens there, every subscriber connects.
//! - On connecting, each side writes a hello (magic, version, flags, the message's contract
//!   type name and size); a publisher refuses a subscriber of another type, and a subscriber
//!   that reads another type from its publisher fails with [`StageError::SocketContract`].
//! - Each message is serialised, as a middleware that is not zero-copy does (issue 15's
//!   "serialisation and copies"), the cheapest honest way: a byte copy of the `#[repr(C)]`
//!   message (a frame's header, pose and used pixels only) into the publisher's wire buffer,
//!   sent behind a 4-byte little-endian length with one `sendmsg`. The subscriber reads it
//!   into its own wire buffer and deserialises it (a byte copy) into an owned, typed message
//!   (a pooled `Box<T>`). Four copies a message: into the wire buffer, into the kernel, out
//!   of it, into the message (docs/benchmarks.md).
//! - Latest wins as over iceoryx2: a subscriber keeps at most its buffer's worth of messages,
//!   the oldest overwritten; `take_latest` hands out the newest and counts the rest skipped.
//! - A stage's subscriber never makes its publisher skip a message: the publisher blocks on it
//!   (up to [`WRITE_TIMEOUT`], then drops it as hung). An observer (the supervisor, the
//!   recorder) is written last, and a message it has no room for is skipped, so it never holds
//!   the pipeline up; the supervisor asks for frame headers only.
//! - Wake-ups: each subscriber owns an epoll descriptor that holds its socket (and, while it
//!   is disconnected, a 5 ms timer, so whoever waits on it comes back to reconnect). That one
//!   descriptor is what a wait set attaches ([`crate::Wakeable::listener`]): it stays the same
//!   across reconnections.

use crate::StageError;
use iceoryx2::prelude::{FileDescriptor, FileDescriptorBased, SynchronousMultiplexing};
use shared_types::{Frame, Header, Message, MAX_FRAME_BYTES};
use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::io::{ErrorKind, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::fs::DirBuilderExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::{Duration, Instant};

/// How long a publisher waits on a stage subscriber that reads nothing before it drops it.
pub const WRITE_TIMEOUT: Duration = Duration::from_millis(250);
/// How long a stage's inputs may take to connect, and a lost publisher to come back, unless
/// the `[run]` section says otherwise (`connect_timeout_ms`).
pub const DEFAULT_CONNECT_TIMEOUT: Duration = Duration::from_secs(10);
/// While disconnected, a subscriber tries again at most this often, and its timer wakes
/// whoever waits on it this often (short, so that an observer that connects while the stages
/// start, as the supervisor's do, is there before the first message).
const RETRY: Duration = Duration::from_millis(5);

const MAGIC: u32 = 0x5545_4c43; // "CLEU"
const VERSION: u16 = 1;
/// The subscriber is an observer: skip it rather than wait for it.
pub const FLAG_OBSERVER: u16 = 1;
/// The subscriber reads only the message's header.
pub const FLAG_HEADERS_ONLY: u16 = 2;
const NAME_LEN: usize = 64;
const HELLO_LEN: usize = 16 + NAME_LEN;

/// The hello each side writes first: magic, version, flags, size and type name of `T`.
fn hello<T: Message>(flags: u16) -> [u8; HELLO_LEN] {
    let mut h = [0u8; HELLO_LEN];
    let name = T::contract_type_name().as_bytes();
    let n = name.len().min(NAME_LEN);
    h[0..4].copy_from_slice(&MAGIC.to_le_bytes());
    h[4..6].copy_from_slice(&VERSION.to_le_bytes());
    h[6..8].copy_from_slice(&flags.to_le_bytes());
    h[8..12].copy_from_slice(&(core::mem::size_of::<T>() as u32).to_le_bytes());
    h[12..16].copy_from_slice(&(n as u32).to_le_bytes());
    h[16..16 + n].copy_from_slice(&name[..n]);
    h
}

/// A peer's hello: its flags, or what is wrong with it (for an error message).
fn check_hello<T: Message>(h: &[u8; HELLO_LEN]) -> Result<u16, String> {
    let u32_at = |i: usize| u32::from_le_bytes([h[i], h[i + 1], h[i + 2], h[i + 3]]);
    if u32_at(0) != MAGIC {
        return Err("the peer does not speak the cel socket protocol".into());
    }
    let version = u16::from_le_bytes([h[4], h[5]]);
    if version != VERSION {
        return Err(format!(
            "the peer speaks protocol version {version}, this process {VERSION}"
        ));
    }
    let size = u32_at(8) as usize;
    let n = (u32_at(12) as usize).min(NAME_LEN);
    let name = String::from_utf8_lossy(&h[16..16 + n]);
    if name != T::contract_type_name() || size != core::mem::size_of::<T>() {
        return Err(format!(
            "the peer carries '{name}' ({size} bytes), this process expects '{}' ({} bytes)",
            T::contract_type_name(),
            core::mem::size_of::<T>()
        ));
    }
    Ok(u16::from_le_bytes([h[6], h[7]]))
}

/// The bytes of `m` that carry information: all of it, or a frame's header, geometry and
/// used pixels (`stride * height`, at most the buffer).
pub fn wire_len<T: Message>(m: &T) -> usize {
    if core::any::TypeId::of::<T>() == core::any::TypeId::of::<Frame>() {
        // SAFETY: T is Frame (same TypeId), so the reference is a valid &Frame.
        let f = unsafe { &*(m as *const T).cast::<Frame>() };
        let used = (f.stride as usize)
            .saturating_mul(f.height as usize)
            .min(MAX_FRAME_BYTES);
        core::mem::offset_of!(Frame, pixels) + used
    } else {
        core::mem::size_of::<T>()
    }
}

/// `m` as bytes (its whole `size_of`).
fn bytes_of<T: Message>(m: &T) -> &[u8] {
    // SAFETY: `m` is a whole `T`; messages are plain integers, floats and arrays of them
    // (the `Message` contract) built from zeroed memory, so every byte is initialised.
    unsafe { core::slice::from_raw_parts((m as *const T).cast::<u8>(), core::mem::size_of::<T>()) }
}

/// `m` as writable bytes.
fn bytes_of_mut<T: Message>(m: &mut T) -> &mut [u8] {
    // SAFETY: as `bytes_of`; and every bit pattern is a valid `T` (the `Message` contract), so
    // any bytes written through the slice leave a valid `T`.
    unsafe {
        core::slice::from_raw_parts_mut((m as *mut T).cast::<u8>(), core::mem::size_of::<T>())
    }
}

fn socket_error(path: &Path, detail: impl Into<String>) -> StageError {
    StageError::Socket {
        path: path.display().to_string(),
        detail: detail.into(),
    }
}

/// `recv(2)` into `buf` with `flags`.
fn recv(fd: RawFd, buf: &mut [u8], flags: i32) -> std::io::Result<usize> {
    loop {
        // SAFETY: `buf` is valid for writes of `buf.len()` bytes for the call.
        let n = unsafe { libc::recv(fd, buf.as_mut_ptr().cast(), buf.len(), flags) };
        if n >= 0 {
            return Ok(n as usize);
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

/// Writes `prefix` then `body` with `sendmsg(2)`, finishing a partial write. With
/// `skip_if_full`, a message the socket has no room for at all is skipped (`Ok(false)`);
/// otherwise the call blocks up to the socket's send timeout.
fn send_message(
    fd: RawFd,
    prefix: &[u8; 4],
    body: &[u8],
    skip_if_full: bool,
) -> std::io::Result<bool> {
    let total = prefix.len() + body.len();
    let mut done = 0usize;
    while done < total {
        let (p, b) = if done < prefix.len() {
            (&prefix[done..], body)
        } else {
            (&prefix[..0], &body[done - prefix.len()..])
        };
        let mut iov = [
            libc::iovec {
                iov_base: p.as_ptr() as *mut libc::c_void,
                iov_len: p.len(),
            },
            libc::iovec {
                iov_base: b.as_ptr() as *mut libc::c_void,
                iov_len: b.len(),
            },
        ];
        let (iov_ptr, iov_n) = if p.is_empty() {
            (iov[1..].as_mut_ptr(), 1)
        } else {
            (iov.as_mut_ptr(), 2)
        };
        // SAFETY: a zeroed msghdr is valid; it points at `iov`, which points at live slices.
        let mut msg: libc::msghdr = unsafe { core::mem::zeroed() };
        msg.msg_iov = iov_ptr;
        msg.msg_iovlen = iov_n;
        let mut flags = libc::MSG_NOSIGNAL;
        if skip_if_full && done == 0 {
            flags |= libc::MSG_DONTWAIT;
        }
        // SAFETY: `msg` is valid for the call (see above).
        let n = unsafe { libc::sendmsg(fd, &msg, flags) };
        if n >= 0 {
            done += n as usize;
            continue;
        }
        let e = std::io::Error::last_os_error();
        match e.kind() {
            ErrorKind::Interrupted => {}
            ErrorKind::WouldBlock if skip_if_full && done == 0 => return Ok(false),
            ErrorKind::WouldBlock => {
                return Err(std::io::Error::new(
                    ErrorKind::TimedOut,
                    format!(
                        "the subscriber read nothing for {} ms",
                        WRITE_TIMEOUT.as_millis()
                    ),
                ))
            }
            _ => return Err(e),
        }
    }
    Ok(true)
}

/// Creates the socket's directory (owner only) and binds a listener at `path`; a socket file
/// whose publisher is gone (nobody accepts on it) is replaced, a live one is an error.
fn bind(path: &Path) -> Result<UnixListener, StageError> {
    if path.as_os_str().len() >= 108 {
        return Err(socket_error(
            path,
            "the path is longer than a Unix socket address allows (107 bytes); set XDG_RUNTIME_DIR to a shorter directory",
        ));
    }
    let dir = path.parent().unwrap_or(Path::new("/"));
    let mut attempts = 0;
    loop {
        attempts += 1;
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .map_err(|e| socket_error(dir, format!("cannot create the socket directory: {e}")))?;
        match UnixListener::bind(path) {
            Ok(l) => return Ok(l),
            Err(e) if e.kind() == ErrorKind::AddrInUse && attempts < 3 => {
                match UnixStream::connect(path) {
                    Err(c) if c.kind() == ErrorKind::ConnectionRefused => {
                        // A dead publisher's file: replace it.
                        let _ = std::fs::remove_file(path);
                    }
                    _ => {
                        return Err(socket_error(
                            path,
                            "another publisher already listens on this socket",
                        ))
                    }
                }
            }
            // The directory went away in between (the last publisher of another run left).
            Err(e) if e.kind() == ErrorKind::NotFound && attempts < 3 => {}
            Err(e) => return Err(socket_error(path, format!("cannot listen: {e}"))),
        }
    }
}

/// A subscriber the publisher writes to.
struct Peer {
    stream: UnixStream,
    flags: u16,
    /// The socket's send buffer as the kernel set it (it doubles what is asked).
    sndbuf: usize,
}

/// A connection whose hello has not fully come yet.
struct Pending {
    stream: UnixStream,
    hello: [u8; HELLO_LEN],
    got: usize,
}

/// The publishing side of one service.
pub struct Publisher<T: Message> {
    path: PathBuf,
    listener: UnixListener,
    /// Stage subscribers (written first, waited for), then observers (skipped when full).
    peers: RefCell<Vec<Peer>>,
    pending: RefCell<Vec<Pending>>,
    /// Socket send buffer asked for: two whole messages, and no less than 256 KiB (about the
    /// kernel's default), so that an observer's buffer holds many small messages.
    sndbuf: usize,
    /// Messages an observer had no room for.
    skipped_for_observers: Cell<u64>,
    /// The serialised message (allocated once, to the message's size).
    wire: RefCell<Vec<u8>>,
    _t: core::marker::PhantomData<fn(T)>,
}

impl<T: Message> Publisher<T> {
    /// Listens on `path`.
    pub fn bind(path: PathBuf) -> Result<Self, StageError> {
        let listener = bind(&path)?;
        listener
            .set_nonblocking(true)
            .map_err(|e| socket_error(&path, format!("cannot listen: {e}")))?;
        Ok(Publisher {
            path,
            listener,
            peers: RefCell::new(Vec::new()),
            pending: RefCell::new(Vec::new()),
            sndbuf: (2 * core::mem::size_of::<T>() + 4096).max(256 * 1024),
            skipped_for_observers: Cell::new(0),
            wire: RefCell::new(Vec::with_capacity(core::mem::size_of::<T>())),
            _t: core::marker::PhantomData,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Connected subscribers (hello read).
    pub fn subscribers(&self) -> usize {
        self.peers.borrow().len()
    }

    /// Accepts the subscribers that connected since the last call and reads their hellos.
    pub fn accept_new(&self) {
        let mut pending = self.pending.borrow_mut();
        loop {
            match self.listener.accept() {
                Ok((stream, _)) => {
                    // Our hello first, so that a subscriber of another type can say why it is
                    // refused; the socket is fresh, so the 80 bytes go at once.
                    let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
                    set_sndbuf(stream.as_raw_fd(), self.sndbuf);
                    if (&stream).write_all(&hello::<T>(0)).is_ok() {
                        pending.push(Pending {
                            stream,
                            hello: [0; HELLO_LEN],
                            got: 0,
                        });
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(_) => break,
            }
        }
        let mut peers = self.peers.borrow_mut();
        let mut waiting = Vec::new();
        'next: for mut p in pending.drain(..) {
            while p.got < HELLO_LEN {
                match recv(
                    p.stream.as_raw_fd(),
                    &mut p.hello[p.got..],
                    libc::MSG_DONTWAIT,
                ) {
                    Ok(0) => continue 'next,
                    Ok(n) => p.got += n,
                    Err(e) if e.kind() == ErrorKind::WouldBlock => {
                        waiting.push(p);
                        continue 'next;
                    }
                    Err(_) => continue 'next,
                }
            }
            match check_hello::<T>(&p.hello) {
                Ok(flags) => {
                    let sndbuf = get_sndbuf(p.stream.as_raw_fd()).unwrap_or(self.sndbuf);
                    let peer = Peer {
                        stream: p.stream,
                        flags,
                        sndbuf,
                    };
                    // Stage subscribers before observers.
                    if flags & FLAG_OBSERVER == 0 {
                        let at = peers
                            .iter()
                            .position(|q| q.flags & FLAG_OBSERVER != 0)
                            .unwrap_or(peers.len());
                        peers.insert(at, peer);
                    } else {
                        peers.push(peer);
                    }
                }
                Err(why) => {
                    crate::error!("{}: refused a subscriber: {why}", self.path.display());
                }
            }
        }
        *pending = waiting;
    }

    /// Sends `m` to every subscriber; a subscriber that fails (gone, or hung past
    /// [`WRITE_TIMEOUT`]) is dropped and said.
    pub fn send(&self, m: &T) {
        self.accept_new();
        // Serialise: the message's bytes that carry information, copied into the wire buffer.
        let bytes = bytes_of(m);
        let mut wire = self.wire.borrow_mut();
        wire.clear();
        wire.extend_from_slice(&bytes[..wire_len(m).min(bytes.len())]);
        let full = &wire[..];
        let header = &wire[..core::mem::size_of::<Header>().min(full.len())];
        let mut peers = self.peers.borrow_mut();
        peers.retain(|p| {
            let body = if p.flags & FLAG_HEADERS_ONLY != 0 {
                header
            } else {
                full
            };
            let prefix = (body.len() as u32).to_le_bytes();
            let observer = p.flags & FLAG_OBSERVER != 0;
            // An observer whose socket still holds unread bytes and has no room for the whole
            // message is skipped before a byte is written: a partial write would have to be
            // finished, waiting on it. One whose socket is empty is written to even if the
            // message is larger than its buffer (where the kernel caps `SO_SNDBUF` below two
            // frames): it is reading, and finishing the write waits at most for one copy.
            if observer && !has_room(p.stream.as_raw_fd(), p.sndbuf, prefix.len() + body.len()) {
                self.skipped_for_observers
                    .set(self.skipped_for_observers.get() + 1);
                return true;
            }
            match send_message(p.stream.as_raw_fd(), &prefix, body, observer) {
                Ok(true) => true,
                Ok(false) => {
                    self.skipped_for_observers
                        .set(self.skipped_for_observers.get() + 1);
                    true
                }
                Err(e) => {
                    let level = if observer {
                        crate::log::Level::Debug
                    } else {
                        crate::log::Level::Warn
                    };
                    crate::log::write(
                        level,
                        format_args!("{}: dropped a subscriber: {e}", self.path.display()),
                    );
                    false
                }
            }
        });
    }
}

impl<T: Message> Drop for Publisher<T> {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        // The last publisher of the domain removes the directory (it fails while others remain).
        if let Some(dir) = self.path.parent() {
            let _ = std::fs::remove_dir(dir);
        }
        let skipped = self.skipped_for_observers.get();
        if skipped > 0 {
            crate::debug!(
                "{}: {skipped} messages skipped for observers without room",
                self.path.display()
            );
        }
    }
}

/// Slack for the kernel's per-buffer bookkeeping when judging an observer's room.
const ROOM_MARGIN: usize = 64 * 1024;

/// Whether a socket with send buffer `sndbuf` can take `len` more bytes without blocking:
/// yes if it holds nothing unread (or its fill cannot be read), else if they fit with
/// [`ROOM_MARGIN`] to spare.
fn has_room(fd: RawFd, sndbuf: usize, len: usize) -> bool {
    match queued(fd) {
        None | Some(0) => true,
        Some(q) => q + len + ROOM_MARGIN <= sndbuf,
    }
}

/// Bytes the socket holds unsent (`ioctl(TIOCOUTQ)`, for a Unix socket its send allocation).
fn queued(fd: RawFd) -> Option<usize> {
    let mut n: libc::c_int = 0;
    // SAFETY: TIOCOUTQ writes one c_int into `n`.
    let r = unsafe { libc::ioctl(fd, libc::TIOCOUTQ, &mut n as *mut libc::c_int) };
    (r == 0 && n >= 0).then_some(n as usize)
}

/// The socket's send buffer size (`SO_SNDBUF`).
fn get_sndbuf(fd: RawFd) -> Option<usize> {
    let mut v: libc::c_int = 0;
    let mut len = core::mem::size_of::<libc::c_int>() as libc::socklen_t;
    // SAFETY: getsockopt writes at most `len` bytes into `v` and the length into `len`.
    let r = unsafe {
        libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_SNDBUF,
            (&mut v as *mut libc::c_int).cast(),
            &mut len,
        )
    };
    (r == 0 && v > 0).then_some(v as usize)
}

fn set_sndbuf(fd: RawFd, bytes: usize) {
    let v = bytes.min(i32::MAX as usize) as libc::c_int;
    // SAFETY: setsockopt reads one c_int from `&v`.
    unsafe {
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_SNDBUF,
            (&v as *const libc::c_int).cast(),
            core::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
    }
}

/// A descriptor a wait set can attach (non-owning: the subscriber owns it).
#[derive(Debug)]
pub struct WaitFd(FileDescriptor);

impl FileDescriptorBased for WaitFd {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.0
    }
}
impl SynchronousMultiplexing for WaitFd {}

/// What the stage runtime asks of any subscriber, whatever its type: connect before the stage
/// reports ready, and say whether it lost its publisher for too long.
pub trait Link {
    /// Tries to connect if not connected; `Ok(true)` once connected.
    fn try_connect(&self) -> Result<bool, StageError>;
    /// An error if the subscriber failed, or has been without a publisher longer than its
    /// timeout.
    fn check(&self) -> Result<(), StageError>;
    fn path(&self) -> &Path;
}

/// A received message in a pooled box; the box goes back to its subscriber's pool on drop.
pub struct Owned<T: Message> {
    /// Taken out only in `drop`, which gives it back to the pool.
    boxed: core::mem::ManuallyDrop<Box<T>>,
    pool: Rc<RefCell<Vec<Box<T>>>>,
}

impl<T: Message> core::ops::Deref for Owned<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.boxed
    }
}

impl<T: Message> Drop for Owned<T> {
    fn drop(&mut self) {
        // SAFETY: `boxed` is never used again after this (the value is being dropped), and
        // this is the only place it is taken.
        let b = unsafe { core::mem::ManuallyDrop::take(&mut self.boxed) };
        {
            let mut pool = self.pool.borrow_mut();
            if pool.len() < 4 {
                pool.push(b);
            }
        }
    }
}

/// The read side of one connection: the publisher's hello, then length-prefixed messages.
struct Rx<T: Message> {
    hello: [u8; HELLO_LEN],
    hello_got: usize,
    prefix: [u8; 4],
    prefix_got: usize,
    /// The serialised message as it arrives (allocated once, to the message's size).
    wire: Vec<u8>,
    body_len: usize,
    body_got: usize,
    _t: core::marker::PhantomData<fn(T)>,
}

enum Conn<T: Message> {
    Down {
        since: Instant,
        last_try: Option<Instant>,
        last_error: String,
    },
    Up {
        stream: UnixStream,
        rx: Rx<T>,
    },
}

/// The subscribing side of one service.
pub struct Subscriber<T: Message> {
    path: PathBuf,
    flags: Cell<u16>,
    timeout: Duration,
    epoll: OwnedFd,
    timer: OwnedFd,
    wait_fd: WaitFd,
    conn: RefCell<Conn<T>>,
    queue: RefCell<VecDeque<Box<T>>>,
    capacity: usize,
    pool: Rc<RefCell<Vec<Box<T>>>>,
    /// A failure that ends the subscription (another type on the socket, a broken stream).
    failed: RefCell<Option<StageError>>,
    /// Messages overwritten in the buffer before anyone took them.
    overwritten: Cell<u64>,
    /// Whether it was ever connected (a first connection is not a reconnection).
    ever_up: Cell<bool>,
}

fn os_error(path: &Path, what: &str) -> StageError {
    socket_error(path, format!("{what}: {}", std::io::Error::last_os_error()))
}

impl<T: Message> Subscriber<T> {
    /// A subscriber of the socket at `path`, not connected yet, keeping up to `capacity`
    /// messages; `flags` are [`FLAG_OBSERVER`] and [`FLAG_HEADERS_ONLY`].
    pub fn new(
        path: PathBuf,
        capacity: usize,
        flags: u16,
        timeout: Duration,
    ) -> Result<Self, StageError> {
        // SAFETY: plain system calls; the descriptors are checked and owned right after.
        let (epoll, timer) = unsafe {
            let e = libc::epoll_create1(libc::EPOLL_CLOEXEC);
            if e < 0 {
                return Err(os_error(&path, "epoll_create1"));
            }
            let epoll = OwnedFd::from_raw_fd(e);
            let t = libc::timerfd_create(
                libc::CLOCK_MONOTONIC,
                libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
            );
            if t < 0 {
                return Err(os_error(&path, "timerfd_create"));
            }
            (epoll, OwnedFd::from_raw_fd(t))
        };
        let wait_fd = FileDescriptor::non_owning_new(epoll.as_raw_fd())
            .map(WaitFd)
            .ok_or_else(|| os_error(&path, "epoll descriptor"))?;
        let s = Subscriber {
            path,
            flags: Cell::new(flags),
            timeout,
            epoll,
            timer,
            wait_fd,
            conn: RefCell::new(Conn::Down {
                since: Instant::now(),
                last_try: None,
                last_error: "not connected yet".into(),
            }),
            queue: RefCell::new(VecDeque::with_capacity(capacity.max(1))),
            capacity: capacity.max(1),
            pool: Rc::new(RefCell::new(Vec::new())),
            failed: RefCell::new(None),
            overwritten: Cell::new(0),
            ever_up: Cell::new(false),
        };
        s.epoll_ctl(libc::EPOLL_CTL_ADD, s.timer.as_raw_fd())?;
        s.arm_timer(true);
        Ok(s)
    }

    /// Asks for headers only (before the first connection).
    pub fn set_headers_only(&self) {
        self.flags.set(self.flags.get() | FLAG_HEADERS_ONLY);
    }

    pub fn wait_fd(&self) -> &WaitFd {
        &self.wait_fd
    }

    fn epoll_ctl(&self, op: i32, fd: RawFd) -> Result<(), StageError> {
        let mut ev = libc::epoll_event {
            events: libc::EPOLLIN as u32,
            u64: fd as u64,
        };
        // SAFETY: `ev` is a valid epoll_event for the call; both descriptors are open.
        if unsafe { libc::epoll_ctl(self.epoll.as_raw_fd(), op, fd, &mut ev) } != 0 {
            return Err(os_error(&self.path, "epoll_ctl"));
        }
        Ok(())
    }

    /// Arms (every [`RETRY`]) or disarms the reconnection timer.
    fn arm_timer(&self, on: bool) {
        let t = if on {
            libc::timespec {
                tv_sec: 0,
                tv_nsec: RETRY.as_nanos() as libc::c_long,
            }
        } else {
            libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            }
        };
        let spec = libc::itimerspec {
            it_interval: t,
            it_value: t,
        };
        // SAFETY: `spec` is a valid itimerspec; the old value is not asked for.
        unsafe {
            libc::timerfd_settime(self.timer.as_raw_fd(), 0, &spec, core::ptr::null_mut());
        }
        if !on {
            self.clear_timer();
        }
    }

    fn clear_timer(&self) {
        let mut n = 0u64;
        // SAFETY: reads at most 8 bytes into `n`; the descriptor is non-blocking.
        unsafe {
            libc::read(
                self.timer.as_raw_fd(),
                (&mut n as *mut u64).cast(),
                core::mem::size_of::<u64>(),
            );
        }
    }

    fn is_up(&self) -> bool {
        matches!(*self.conn.borrow(), Conn::Up { .. })
    }

    /// Loses the connection: closes it and starts the reconnection timer.
    fn go_down(&self, why: String) {
        self.close(&why, true);
    }

    fn close(&self, why: &str, say: bool) {
        let mut conn = self.conn.borrow_mut();
        if let Conn::Up { stream, .. } = &*conn {
            let _ = self.epoll_ctl(libc::EPOLL_CTL_DEL, stream.as_raw_fd());
        }
        let observer = self.flags.get() & FLAG_OBSERVER != 0;
        let level = if observer {
            crate::log::Level::Debug
        } else {
            crate::log::Level::Info
        };
        if say {
            crate::log::write(
                level,
                format_args!("{}: {why}; reconnecting", self.path.display()),
            );
        }
        *conn = Conn::Down {
            since: Instant::now(),
            last_try: None,
            last_error: why.to_string(),
        };
        drop(conn);
        self.arm_timer(true);
    }

    /// One connection attempt (at most every [`RETRY`] unless `now`).
    fn connect(&self, force: bool) -> Result<bool, StageError> {
        let mut conn = self.conn.borrow_mut();
        let Conn::Down {
            last_try,
            last_error,
            ..
        } = &mut *conn
        else {
            return Ok(true);
        };
        if !force && last_try.is_some_and(|t| t.elapsed() < RETRY) {
            return Ok(false);
        }
        *last_try = Some(Instant::now());
        let stream = match UnixStream::connect(&self.path) {
            Ok(s) => s,
            Err(e) => {
                *last_error = match e.kind() {
                    ErrorKind::NotFound => "no socket: its publisher has not started".into(),
                    ErrorKind::ConnectionRefused => "nobody listens: its publisher is gone".into(),
                    _ => format!("cannot connect: {e}"),
                };
                return Ok(false);
            }
        };
        let hello = hello::<T>(self.flags.get());
        if let Err(e) = (&stream).write_all(&hello) {
            *last_error = format!("cannot write the hello: {e}");
            return Ok(false);
        }
        stream
            .set_nonblocking(true)
            .map_err(|e| socket_error(&self.path, format!("set_nonblocking: {e}")))?;
        self.epoll_ctl(libc::EPOLL_CTL_ADD, stream.as_raw_fd())?;
        *conn = Conn::Up {
            stream,
            rx: Rx {
                hello: [0; HELLO_LEN],
                hello_got: 0,
                prefix: [0; 4],
                prefix_got: 0,
                wire: vec![0; core::mem::size_of::<T>()],
                body_len: 0,
                body_got: 0,
                _t: core::marker::PhantomData,
            },
        };
        drop(conn);
        self.arm_timer(false);
        if self.ever_up.replace(true) {
            crate::debug!("{}: reconnected", self.path.display());
        }
        Ok(true)
    }

    /// Reads what the socket holds into the buffer (reconnecting first if down).
    pub fn pump(&self) -> Result<(), StageError> {
        if let Some(e) = self.failed.borrow().as_ref() {
            return Err(clone_error(e));
        }
        if !self.is_up() {
            self.clear_timer();
            if !self.connect(false)? {
                return Ok(());
            }
        }
        match self.read_available() {
            Ok(None) => Ok(()),
            Ok(Some(why)) => {
                self.go_down(why);
                Ok(())
            }
            Err(e) => {
                self.close(&e.to_string(), false);
                *self.failed.borrow_mut() = Some(clone_error(&e));
                Err(e)
            }
        }
    }

    /// Reads until the socket is empty. `Ok(Some(why))`: the connection ended (publisher
    /// gone); `Err`: the stream cannot be this subscriber's (a contract or protocol error).
    fn read_available(&self) -> Result<Option<String>, StageError> {
        let mut conn = self.conn.borrow_mut();
        let Conn::Up { stream, rx } = &mut *conn else {
            return Ok(None);
        };
        let fd = stream.as_raw_fd();
        loop {
            let target: &mut [u8] = if rx.hello_got < HELLO_LEN {
                &mut rx.hello[rx.hello_got..]
            } else if rx.prefix_got < 4 {
                &mut rx.prefix[rx.prefix_got..]
            } else {
                &mut rx.wire[rx.body_got..rx.body_len]
            };
            let n = match recv(fd, target, libc::MSG_DONTWAIT) {
                Ok(0) => return Ok(Some("the publisher closed the socket".into())),
                Ok(n) => n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(None),
                Err(e) => return Ok(Some(format!("read: {e}"))),
            };
            if rx.hello_got < HELLO_LEN {
                rx.hello_got += n;
                if rx.hello_got == HELLO_LEN {
                    check_hello::<T>(&rx.hello).map_err(|detail| StageError::SocketContract {
                        path: self.path.display().to_string(),
                        detail,
                    })?;
                }
            } else if rx.prefix_got < 4 {
                rx.prefix_got += n;
                if rx.prefix_got == 4 {
                    let len = u32::from_le_bytes(rx.prefix) as usize;
                    if len < core::mem::size_of::<Header>() || len > core::mem::size_of::<T>() {
                        return Err(socket_error(
                            &self.path,
                            format!(
                                "a message of {len} bytes, {} holds {} to {}",
                                T::contract_type_name(),
                                core::mem::size_of::<Header>(),
                                core::mem::size_of::<T>()
                            ),
                        ));
                    }
                    rx.body_len = len;
                    rx.body_got = 0;
                }
            } else {
                rx.body_got += n;
                if rx.body_got == rx.body_len {
                    // Deserialise: the wire bytes copied into a typed message (the bytes past
                    // them, a frame's unused pixels or a headers-only reader's body, are not
                    // part of the message and are left as they are, as before).
                    let mut body = self.pool.borrow_mut().pop().unwrap_or_else(T::boxed_zeroed);
                    bytes_of_mut(&mut *body)[..rx.body_len]
                        .copy_from_slice(&rx.wire[..rx.body_len]);
                    rx.prefix_got = 0;
                    let mut q = self.queue.borrow_mut();
                    if q.len() == self.capacity {
                        if let Some(old) = q.pop_front() {
                            self.overwritten.set(self.overwritten.get() + 1);
                            self.recycle(old);
                        }
                    }
                    q.push_back(body);
                }
            }
        }
    }

    fn recycle(&self, b: Box<T>) {
        let mut pool = self.pool.borrow_mut();
        if pool.len() < 4 {
            pool.push(b);
        }
    }

    /// The oldest buffered message, in a box that returns to the pool.
    pub fn pop(&self) -> Option<Owned<T>> {
        self.queue.borrow_mut().pop_front().map(|b| Owned {
            boxed: core::mem::ManuallyDrop::new(b),
            pool: self.pool.clone(),
        })
    }

    /// Whether a message is buffered or the socket has bytes (one `recv` with `MSG_PEEK`).
    pub fn has_samples(&self) -> bool {
        if !self.queue.borrow().is_empty() {
            return true;
        }
        match &*self.conn.borrow() {
            Conn::Up { stream, .. } => {
                let mut b = [0u8; 1];
                matches!(
                    recv(
                        stream.as_raw_fd(),
                        &mut b,
                        libc::MSG_PEEK | libc::MSG_DONTWAIT
                    ),
                    Ok(n) if n > 0
                )
            }
            Conn::Down { .. } => false,
        }
    }

    /// Waits up to `timeout` for bytes (or a reconnection attempt), then reads them.
    pub fn wait(&self, timeout: Duration) -> Result<(), StageError> {
        let mut p = libc::pollfd {
            fd: self.epoll.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd.
        unsafe { libc::poll(&mut p, 1, ms) };
        self.pump()
    }

    /// Messages overwritten in the buffer before they were taken.
    pub fn overwritten(&self) -> u64 {
        self.overwritten.get()
    }
}

impl<T: Message> Link for Subscriber<T> {
    fn try_connect(&self) -> Result<bool, StageError> {
        if let Some(e) = self.failed.borrow().as_ref() {
            return Err(clone_error(e));
        }
        self.connect(true)
    }

    fn check(&self) -> Result<(), StageError> {
        if let Some(e) = self.failed.borrow().as_ref() {
            return Err(clone_error(e));
        }
        if let Conn::Down {
            since, last_error, ..
        } = &*self.conn.borrow()
        {
            if since.elapsed() > self.timeout {
                return Err(socket_error(
                    &self.path,
                    format!(
                        "no publisher for {:.1} s ({last_error})",
                        since.elapsed().as_secs_f64()
                    ),
                ));
            }
        }
        Ok(())
    }

    fn path(&self) -> &Path {
        &self.path
    }
}

/// A copy of a socket error (the subscriber keeps the original to return again).
fn clone_error(e: &StageError) -> StageError {
    match e {
        StageError::SocketContract { path, detail } => StageError::SocketContract {
            path: path.clone(),
            detail: detail.clone(),
        },
        StageError::Socket { path, detail } => StageError::Socket {
            path: path.clone(),
            detail: detail.clone(),
        },
        other => StageError::Socket {
            path: String::new(),
            detail: other.to_string(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::{SimilarityMap, Trace};

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cel-uds-unit-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d.join("s.sock")
    }

    fn map(k: u64) -> Box<SimilarityMap> {
        let mut m = SimilarityMap::boxed_zeroed();
        m.header.frame_id = k;
        m.values[0] = k as f32;
        m
    }

    fn pump_until<T: Message>(s: &Subscriber<T>, n: usize) {
        for _ in 0..200 {
            s.wait(Duration::from_millis(5)).expect("pump");
            if s.queue.borrow().len() >= n {
                return;
            }
        }
        panic!("{} messages never came", n);
    }

    #[test]
    fn messages_arrive_whole_in_order_and_the_buffer_keeps_the_newest() {
        let path = scratch("order");
        let p = Publisher::<SimilarityMap>::bind(path.clone()).expect("bind");
        let s = Subscriber::<SimilarityMap>::new(path.clone(), 2, 0, DEFAULT_CONNECT_TIMEOUT)
            .expect("subscriber");
        assert!(s.try_connect().expect("connect"));
        p.send(&map(1));
        assert_eq!(p.subscribers(), 1);
        pump_until(&s, 1);
        let got = s.pop().expect("one");
        assert_eq!((got.header.frame_id, got.values[0]), (1, 1.0));
        drop(got);
        for k in 2..=5 {
            p.send(&map(k));
        }
        pump_until(&s, 2);
        assert_eq!(s.overwritten(), 2, "a buffer of 2 keeps frames 4 and 5");
        let ids: Vec<u64> = std::iter::from_fn(|| s.pop().map(|m| m.header.frame_id)).collect();
        assert_eq!(ids, [4, 5]);
        drop(p);
        assert!(!path.exists(), "the publisher removes its socket");
        assert!(!path.parent().unwrap().exists(), "and the empty directory");
    }

    #[test]
    fn a_frame_travels_with_its_used_pixels_only_and_an_observer_can_take_headers() {
        let path = scratch("frame");
        let p = Publisher::<Frame>::bind(path.clone()).expect("bind");
        let full = Subscriber::<Frame>::new(path.clone(), 2, 0, DEFAULT_CONNECT_TIMEOUT).unwrap();
        let heads = Subscriber::<Frame>::new(
            path.clone(),
            2,
            FLAG_OBSERVER | FLAG_HEADERS_ONLY,
            DEFAULT_CONNECT_TIMEOUT,
        )
        .unwrap();
        assert!(full.try_connect().unwrap() && heads.try_connect().unwrap());
        let mut f = Frame::boxed_zeroed();
        f.header.frame_id = 7;
        f.header.trace = Trace::default();
        (f.width, f.height, f.stride) = (4, 2, 12);
        f.pixels[..24].fill(9);
        f.pixels[24] = 1; // past the used pixels: not sent
        assert_eq!(wire_len(&*f), core::mem::offset_of!(Frame, pixels) + 24);
        p.send(&f);
        pump_until(&full, 1);
        pump_until(&heads, 1);
        let g = full.pop().unwrap();
        assert_eq!((g.header.frame_id, g.width, g.height), (7, 4, 2));
        assert!(g.pixels[..24].iter().all(|&b| b == 9));
        assert_eq!(g.pixels[24], 0);
        let h = heads.pop().unwrap();
        assert_eq!((h.header.frame_id, h.width), (7, 0), "the header only");
    }

    #[test]
    fn a_subscriber_of_another_type_is_refused_with_both_names() {
        let path = scratch("type");
        let p = Publisher::<SimilarityMap>::bind(path.clone()).expect("bind");
        let s = Subscriber::<Frame>::new(path.clone(), 2, 0, DEFAULT_CONNECT_TIMEOUT).unwrap();
        assert!(s.try_connect().unwrap());
        p.send(&map(1));
        let mut err = None;
        for _ in 0..100 {
            if let Err(e) = s.wait(Duration::from_millis(5)) {
                err = Some(e);
                break;
            }
        }
        let e = err.expect("a contract error");
        let text = e.to_string();
        assert!(matches!(e, StageError::SocketContract { .. }), "{text}");
        assert!(text.contains("s.sock"), "{text}");
        assert!(
            text.contains("cel::SimilarityMap") && text.contains("cel::Frame"),
            "{text}"
        );
        assert_eq!(p.subscribers(), 0, "the publisher refused it too");
    }

    #[test]
    fn a_lost_publisher_is_reconnected_and_a_missing_one_times_out_naming_the_socket() {
        let path = scratch("lost");
        let s = Subscriber::<SimilarityMap>::new(path.clone(), 2, 0, Duration::from_millis(100))
            .unwrap();
        assert!(!s.try_connect().unwrap());
        assert!(s.check().is_ok(), "within the timeout");
        std::thread::sleep(Duration::from_millis(150));
        let e = s.check().unwrap_err().to_string();
        assert!(e.contains("s.sock") && e.contains("no publisher"), "{e}");

        let s =
            Subscriber::<SimilarityMap>::new(path.clone(), 2, 0, DEFAULT_CONNECT_TIMEOUT).unwrap();
        let p = Publisher::<SimilarityMap>::bind(path.clone()).expect("bind");
        assert!(s.try_connect().unwrap());
        p.send(&map(1));
        pump_until(&s, 1);
        drop(p);
        for _ in 0..50 {
            let _ = s.wait(Duration::from_millis(5));
            if !s.is_up() {
                break;
            }
        }
        assert!(!s.is_up(), "it saw the publisher go");
        let p = Publisher::<SimilarityMap>::bind(path.clone()).expect("bind again");
        for _ in 0..100 {
            let _ = s.wait(Duration::from_millis(5));
            if s.is_up() {
                break;
            }
        }
        assert!(
            s.is_up(),
            "it came back by itself (the timer woke its waiter)"
        );
        p.send(&map(2));
        pump_until(&s, 2);
        let ids: Vec<u64> = std::iter::from_fn(|| s.pop().map(|m| m.header.frame_id)).collect();
        assert_eq!(ids, [1, 2]);
    }

    #[test]
    fn a_stage_subscriber_that_reads_nothing_is_dropped_in_time_and_an_observer_never_waits() {
        let path = scratch("hung");
        let p = Publisher::<Frame>::bind(path.clone()).expect("bind");
        let stage = Subscriber::<Frame>::new(path.clone(), 2, 0, DEFAULT_CONNECT_TIMEOUT).unwrap();
        let watcher =
            Subscriber::<Frame>::new(path.clone(), 2, FLAG_OBSERVER, DEFAULT_CONNECT_TIMEOUT)
                .unwrap();
        assert!(stage.try_connect().unwrap() && watcher.try_connect().unwrap());
        // 480x480 frames where the kernel lets a socket buffer two of them (this machine's
        // wmem_max is 4 MiB); 160x120 where it caps the buffer lower (a stock 416 KiB), where
        // a 691 KB frame to an empty observer socket is written and waited for by design.
        let cap = {
            let (a, _b) = UnixStream::pair().expect("a socket pair");
            set_sndbuf(a.as_raw_fd(), p.sndbuf);
            get_sndbuf(a.as_raw_fd()).unwrap_or(0)
        };
        let mut f = Frame::boxed_zeroed();
        (f.width, f.height, f.stride) = (480, 480, 1440);
        if cap < 2 * wire_len(&*f) + ROOM_MARGIN {
            (f.width, f.height, f.stride) = (160, 120, 480);
        }
        // Neither reads: the stage subscriber holds the publisher up to WRITE_TIMEOUT once
        // its buffer is full, then it is dropped.
        let t0 = Instant::now();
        p.send(&f);
        assert_eq!(p.subscribers(), 2);
        while p.subscribers() == 2 {
            assert!(t0.elapsed() < Duration::from_secs(5), "never dropped");
            p.send(&f);
        }
        let took = t0.elapsed();
        assert!(
            took >= WRITE_TIMEOUT && took < WRITE_TIMEOUT * 4,
            "dropped after {took:?}"
        );
        // The observer stays, and sending past its full buffer skips it without waiting.
        let t1 = Instant::now();
        for _ in 0..20 {
            p.send(&f);
        }
        assert!(
            t1.elapsed() < Duration::from_millis(100),
            "{:?}",
            t1.elapsed()
        );
        assert_eq!(p.subscribers(), 1);
        assert!(p.skipped_for_observers.get() >= 20);
        drop(stage);
        pump_until(&watcher, 1);
    }

    #[test]
    fn a_stale_socket_file_is_replaced_and_a_live_one_refused() {
        let path = scratch("stale");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        // A publisher that died without cleaning up: its file stays, nobody listens on it.
        drop(UnixListener::bind(&path).expect("a listener"));
        assert!(path.exists());
        let p = Publisher::<SimilarityMap>::bind(path.clone()).expect("replaces the stale file");
        let e = Publisher::<SimilarityMap>::bind(path.clone())
            .err()
            .expect("a second live publisher is refused")
            .to_string();
        assert!(e.contains("s.sock") && e.contains("already listens"), "{e}");
        drop(p);
        assert!(!path.exists());
    }
}
