//! TEST-ONLY STAND-IN for the memory role that breaks the stage contract on purpose, for the
//! conformance tests: built on raw ports rather than the stage runtime (which would heartbeat
//! and stamp correctly whatever the stage does). `--fault no-heartbeat` answers every map
//! correctly but never publishes a heartbeat; `--fault wrong-frame-id` heartbeats and answers,
//! but with the next frame's id. Never part of a pipeline users run.

use cel_stage::{Input, Output, Wakeable};
use clap::{Parser, ValueEnum};
use iceoryx2::prelude::*;
use shared_types::*;
use std::time::Duration;

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Fault {
    /// Answers correctly, never heartbeats.
    NoHeartbeat,
    /// Heartbeats, answers frame k with frame id k + 1.
    WrongFrameId,
}

#[derive(Parser)]
#[command(about = "Test-only memory stand-in that breaks the contract on purpose")]
struct Args {
    #[arg(long, env = "CEL_DOMAIN", default_value = "default")]
    domain: String,
    /// Accepted and ignored (the supervisor passes them).
    #[arg(long)]
    config: Option<String>,
    #[arg(long)]
    log_level: Option<String>,
    #[arg(long, value_enum)]
    fault: Fault,
}

fn main() {
    let args = Args::parse();
    if let Err(e) = run(&args) {
        eprintln!("ERROR rogue: {e}");
        std::process::exit(1);
    }
}

fn run(args: &Args) -> Result<(), String> {
    let domain = Domain::new(&args.domain).map_err(|e| e.to_string())?;
    let config = domain.iceoryx_config().map_err(|e| e.to_string())?;
    let node = NodeBuilder::new()
        .name(&"memory".try_into().map_err(|e| format!("{e:?}"))?)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| format!("{e:?}"))?;
    let heartbeat: Output<Heartbeat> =
        Output::open(&node, &domain, StageId::Memory).map_err(|e| e.to_string())?;
    let input: Input<SimilarityMap> =
        Input::open_standalone(&node, &domain).map_err(|e| e.to_string())?;
    let output: Output<FusedState> =
        Output::open(&node, &domain, StageId::Memory).map_err(|e| e.to_string())?;
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| format!("{e:?}"))?;
    let g_in = waitset
        .attach_notification(input.listener())
        .map_err(|e| format!("{e:?}"))?;
    let tick = waitset
        .attach_interval(Duration::from_millis(100))
        .map_err(|e| format!("{e:?}"))?;
    let mut seq = 0u64;
    let beat = |seq: u64| {
        let _ = heartbeat.publish(Header::default(), None, |hb| {
            hb.stage = StageId::Memory as u32;
            hb.pid = std::process::id();
            hb.seq = seq;
            hb.time_ns = monotonic_ns();
            hb.state = stage_state::READY;
        });
    };
    let name = match args.fault {
        Fault::NoHeartbeat => "no-heartbeat",
        Fault::WrongFrameId => "wrong-frame-id",
    };
    eprintln!("INFO rogue: breaking the contract as asked (--fault {name})");
    let mut failed: Option<String> = None;
    let result = waitset.wait_and_process(|id| {
        if id.has_event_from(&tick) {
            if args.fault != Fault::NoHeartbeat {
                seq += 1;
                beat(seq);
            }
        } else if id.has_event_from(&g_in) {
            input.drain_events();
            match input.take_latest() {
                Ok(Some(map)) => {
                    let mut header = *map.header();
                    if args.fault == Fault::WrongFrameId {
                        header.frame_id += 1;
                    }
                    if let Err(e) = output.publish(header, Some(map.recv_ns), |f| {
                        f.pose = map.pose;
                        f.camera = map.camera;
                        f.raw = map.values;
                        f.fused = map.values;
                    }) {
                        failed = Some(e.to_string());
                        return CallbackProgression::Stop;
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    failed = Some(e.to_string());
                    return CallbackProgression::Stop;
                }
            }
        }
        CallbackProgression::Continue
    });
    if let Some(e) = failed {
        return Err(e);
    }
    result.map(|_| ()).map_err(|e| format!("{e:?}"))
}
