//! TEST-ONLY STAND-IN for the perception, memory, cognition or policy role: takes the role's
//! input, publishes the role's output with the same header plus its trace stamp, and computes
//! nothing else (the policy role answers frame k with action k mod 12). With fault flags it
//! crashes, hangs or ignores SIGTERM on purpose, for the supervisor's fault tests. Never part
//! of a pipeline users run.

use cel_stage::{exit_with, CommonArgs, Flow, Input, Output, Received, Stage, StageError, Wake};
use clap::{Parser, ValueEnum};
use iceoryx2::prelude::ZeroCopySend;
use shared_types::*;

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    Perception,
    Memory,
    Cognition,
    Policy,
}

#[derive(Parser)]
#[command(about = "Test-only stand-in for a middle pipeline role")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    #[arg(long, value_enum)]
    role: Role,
    /// Busy work per message, microseconds (a stand-in for an algorithm's cost).
    #[arg(long, default_value_t = 0)]
    work_us: u64,
    /// Exit with code 1 after this many messages (a crash).
    #[arg(long)]
    crash_after: Option<u64>,
    /// Stop doing anything (no output, no heartbeat) after this many messages (a hang).
    #[arg(long)]
    hang_after: Option<u64>,
    /// Hang right after publishing the output of this many messages: every relay given the
    /// same N hangs on the same frame, one after the other within microseconds.
    #[arg(long)]
    hang_after_publishing: Option<u64>,
    /// Ignore SIGTERM (the supervisor must escalate to SIGKILL).
    #[arg(long)]
    ignore_sigterm: bool,
    /// Exit with code 1 before creating anything (a crash at start).
    #[arg(long)]
    crash_at_start: bool,
    /// Publish the role's output as another type than the contract's, on the same service
    /// (a stage built against another contract): `version` (same layout, type name
    /// `cel::SimilarityMap/v0`), `size` (the contract's name, 400 bytes fewer) or `align` (the
    /// contract's name and size, aligned to 16 instead of 8).
    #[arg(long, value_enum, num_args = 0..=1, default_missing_value = "version")]
    wrong_type: Option<WrongType>,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum WrongType {
    Version,
    Size,
    Align,
}

/// A made-up earlier version of the similarity map: same layout, another type name.
#[derive(Debug, ZeroCopySend)]
#[type_name("cel::SimilarityMap/v0")]
#[repr(C)]
struct SimilarityMapV0 {
    header: Header,
    rest: [u8; 1408 - 232],
}

/// The contract's name on a smaller type.
#[derive(Debug, ZeroCopySend)]
#[type_name("cel::SimilarityMap/v1")]
#[repr(C)]
struct SimilarityMapSmall {
    header: Header,
    rest: [u8; 1408 - 232 - 400],
}

/// The contract's name and size, aligned to 16.
#[derive(Debug, ZeroCopySend)]
#[type_name("cel::SimilarityMap/v1")]
#[repr(C)]
#[repr(align(16))]
struct SimilarityMapAlign16 {
    header: Header,
    rest: [u8; 1408 - 232],
}

const _: () = assert!(core::mem::size_of::<SimilarityMapV0>() == 1408);
const _: () = assert!(core::mem::size_of::<SimilarityMapAlign16>() == 1408);
const _: () = assert!(core::mem::align_of::<SimilarityMapAlign16>() == 16);

macro_rules! wrong_message {
    ($t:ty) => {
        // SAFETY: only integers and arrays of them.
        unsafe impl Message for $t {
            const SERVICE: &'static str = SimilarityMap::SERVICE;
            const QOS: Qos = SimilarityMap::QOS;
            const ZERO_ON_LOAN: bool = true;
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
        }
    };
}
wrong_message!(SimilarityMapV0);
wrong_message!(SimilarityMapSmall);
wrong_message!(SimilarityMapAlign16);

fn main() {
    let args = Args::parse();
    if args.crash_at_start {
        eprintln!("ERROR relay: crashing at start as asked (--crash-at-start)");
        std::process::exit(1);
    }
    exit_with(run(&args));
}

fn busy(us: u64) {
    if us == 0 {
        return;
    }
    let end = monotonic_ns() + us * 1000;
    while monotonic_ns() < end {
        std::hint::spin_loop();
    }
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let id = match args.role {
        Role::Perception => StageId::Perception,
        Role::Memory => StageId::Memory,
        Role::Cognition => StageId::Cognition,
        Role::Policy => StageId::Policy,
    };
    let stage = Stage::start(id, id.name(), &args.common)?;
    match args.wrong_type {
        Some(WrongType::Version) => {
            return relay::<Frame, SimilarityMapV0>(&stage, args, |_, _| {})
        }
        Some(WrongType::Size) => {
            return relay::<Frame, SimilarityMapSmall>(&stage, args, |_, _| {})
        }
        Some(WrongType::Align) => {
            return relay::<Frame, SimilarityMapAlign16>(&stage, args, |_, _| {})
        }
        None => {}
    }
    match args.role {
        Role::Perception => relay::<Frame, SimilarityMap>(&stage, args, |f, m| {
            // Touch the frame like a real consumer would: checksum a sparse sample of it.
            let sum = f
                .rgb()
                .map(|px| px.iter().step_by(4096).map(|&b| b as u32).sum::<u32>());
            m.values[0] = sum.unwrap_or(0) as f32;
        }),
        Role::Memory => relay::<SimilarityMap, FusedState>(&stage, args, |s, m| {
            m.raw = s.values;
        }),
        Role::Cognition => relay::<FusedState, Decision>(&stage, args, |_, d| {
            d.mode = mode::NORMAL;
            d.rule_action = NO_ACTION;
        }),
        Role::Policy => relay::<Decision, Action>(&stage, args, |d, a| {
            a.action = (d.header.frame_id % NUM_ACTIONS as u64) as u8;
            a.source = action_source::POLICY;
        }),
    }
}

fn relay<I: Message, O: Message>(
    stage: &Stage,
    args: &Args,
    map: impl Fn(&Received<I>, &mut O),
) -> Result<cel_stage::StopReason, StageError> {
    let input: Input<I> = stage.input()?;
    let output: Output<O> = stage.output()?;
    let mut count = 0u64;
    stage.run(&[&input], None, |wake| {
        if args.ignore_sigterm {
            // iceoryx2 installs its SIGTERM handler at the first wait; replace it afterwards.
            // SAFETY: installing SIG_IGN has no preconditions.
            unsafe { libc::signal(libc::SIGTERM, libc::SIG_IGN) };
        }
        if wake != Wake::Input(0) {
            return Ok(Flow::Continue);
        }
        if let Some(msg) = input.take_latest()? {
            count += 1;
            if args.hang_after.is_some_and(|n| count > n) {
                cel_stage::warn!("hanging as asked (--hang-after)");
                loop {
                    std::thread::sleep(std::time::Duration::from_secs(3600));
                }
            }
            if args.crash_after.is_some_and(|n| count > n) {
                cel_stage::error!("crashing as asked (--crash-after)");
                std::process::exit(1);
            }
            stage.note_run(msg.header().run_id);
            busy(args.work_us);
            output.publish_derived(&msg, |o| map(&msg, o))?;
            if args.hang_after_publishing.is_some_and(|n| count >= n) {
                cel_stage::warn!("hanging as asked (--hang-after-publishing)");
                loop {
                    std::thread::sleep(std::time::Duration::from_secs(3600));
                }
            }
        }
        Ok(Flow::Continue)
    })
}
