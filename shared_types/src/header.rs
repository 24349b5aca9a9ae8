//! The common header every message starts with, and the per-stage trace.

use crate::constants::MAX_TRACE;
use iceoryx2::prelude::ZeroCopySend;

/// Which process stamped a trace entry or sent a heartbeat.
///
/// On the wire this is a `u32`; values 100 and above are free for user stages that are not one
/// of the five roles (a recorder, a monitor).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
pub enum StageId {
    Supervisor = 0,
    Simulator = 1,
    Perception = 2,
    Memory = 3,
    Cognition = 4,
    Policy = 5,
}

impl StageId {
    /// The five pipeline roles in data-flow order.
    pub const PIPELINE: [StageId; 5] = [
        StageId::Simulator,
        StageId::Perception,
        StageId::Memory,
        StageId::Cognition,
        StageId::Policy,
    ];

    /// Role name as used in pipeline files, logs and reports.
    pub fn name(self) -> &'static str {
        match self {
            StageId::Supervisor => "supervisor",
            StageId::Simulator => "simulator",
            StageId::Perception => "perception",
            StageId::Memory => "memory",
            StageId::Cognition => "cognition",
            StageId::Policy => "policy",
        }
    }

    /// Parses a role name.
    pub fn from_name(name: &str) -> Option<Self> {
        [StageId::Supervisor]
            .into_iter()
            .chain(Self::PIPELINE)
            .find(|s| s.name() == name)
    }

    /// Decodes the wire value.
    pub fn from_u32(value: u32) -> Option<Self> {
        [StageId::Supervisor]
            .into_iter()
            .chain(Self::PIPELINE)
            .find(|s| *s as u32 == value)
    }
}

/// One stage's passage of a frame: when its input arrived and when its output left.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct TraceStamp {
    /// `StageId` as `u32`.
    pub stage: u32,
    pub _reserved: u32,
    /// CLOCK_MONOTONIC ns when the input was taken.
    pub recv_ns: u64,
    /// CLOCK_MONOTONIC ns just before the output was sent.
    pub send_ns: u64,
}

/// The stamps a frame collects on its way from the simulator back to the simulator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct Trace {
    /// Number of valid entries in `stamps`.
    pub len: u32,
    /// Set when a stage could not append because the trace was full.
    pub overflowed: u32,
    pub stamps: [TraceStamp; MAX_TRACE],
}

impl Trace {
    /// Appends one stamp; a full trace keeps its entries and records the overflow.
    pub fn push(&mut self, stamp: TraceStamp) {
        let len = self.len as usize;
        if len < MAX_TRACE {
            self.stamps[len] = stamp;
            self.len += 1;
        } else {
            self.overflowed = 1;
        }
    }

    /// The valid stamps, in order of passage.
    pub fn stamps(&self) -> &[TraceStamp] {
        let len = (self.len as usize).min(MAX_TRACE);
        &self.stamps[..len]
    }

    /// Latency of every hop between consecutive stamps: `(from, to, ns)`, from the sender's
    /// send stamp to the receiver's receive stamp.
    pub fn hops(&self) -> impl Iterator<Item = (u32, u32, u64)> + '_ {
        self.stamps().windows(2).map(|w| {
            (
                w[0].stage,
                w[1].stage,
                w[1].recv_ns.saturating_sub(w[0].send_ns),
            )
        })
    }
}

/// The header every message of the contract starts with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct Header {
    /// Identifies one `cel run`; messages of another run are ignored.
    pub run_id: u64,
    /// Episode number within the run, from 0.
    pub episode: u32,
    /// Reserved for flags; 0 today.
    pub flags: u32,
    /// Frame number within the episode, from 0; every message derived from frame k carries k.
    pub frame_id: u64,
    /// CLOCK_MONOTONIC ns when frame k was captured (comparable across processes).
    pub capture_ns: u64,
    /// Per-stage receive/send stamps, filled as the frame passes.
    pub trace: Trace,
}

impl Header {
    /// The header of a message derived from `input`: same run, episode, frame and capture
    /// time, and the trace so far.
    pub fn derived_from(input: &Header) -> Self {
        *input
    }
}

/// CLOCK_MONOTONIC in nanoseconds: one clock for every process on the machine.
///
/// `std::time::Instant` is monotonic too but opaque; the header must carry a number that every
/// process, in any language, can compare.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the valid timespec we pass; CLOCK_MONOTONIC always
    // exists on Linux, so the call cannot fail.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}
