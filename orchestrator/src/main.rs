//! `cel`: the CEL pipeline's command line. It parses the arguments and calls the command in
//! `cel_orchestrator::cmd`; everything else is in the library.

use cel_orchestrator::cmd;
use cel_orchestrator::cmd::bench::BenchArgs;
use cel_orchestrator::cmd::chaos::ChaosArgs;
use cel_orchestrator::cmd::eval::EvalArgs;
use cel_orchestrator::cmd::harness::{ConformanceArgs, ReplayArgs};
use cel_orchestrator::cmd::run::RunArgs;
use cel_orchestrator::cmd::tools::{self, RenderArgs};
use cel_orchestrator::cmd::train::TrainArgs;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "cel",
    version,
    about = "Cognitive Embodied Learning pipeline: supervisor and tools",
    long_about = "Runs the CEL anomaly active target tracking pipeline: simulator, perception (SFC), \
memory (SCM), cognition (ACM/RRM/AEM) and policy as separate processes on iceoryx2 shared memory."
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run episodes of a pipeline on a scenario and report SR, RPL and latency.
    Run(RunArgs),
    /// Run every agent on every scenario (lockstep) and write the SR / RPL tables.
    Eval(EvalArgs),
    /// Train the policy through the whole pipeline in lockstep (writes weights, the training
    /// curve as CSV and SVG, and checkpoints).
    Train(TrainArgs),
    /// Latency on constrained CPUs: the pipeline in realtime at 30 fps, pinned to CPUs and
    /// optionally under a CPU quota; end-to-end and per-stage percentiles, transport per hop,
    /// deadline misses, drops, CPU per process (docs/benchmarks.md).
    Bench(BenchArgs),
    /// Fault injection: a realtime run whose stages are killed (SIGKILL) or hung (SIGSTOP) while
    /// the UAV flies; a report of every fault's detection and recovery (docs/faults.md). Exit 0
    /// only if every fault was recovered, the run completed and nothing leaked.
    Chaos(ChaosArgs),
    /// Check a candidate stage process alone against the contract: the harness plays its
    /// neighbours (inputs from a scenario), then reports pass/fail per check (services, types,
    /// qos, ports, heartbeat, answers, header, trace, order, latency, payload, sigterm).
    /// Exit 0 if all pass, 1 if any fails, 2 for bad input (docs/stages.md).
    #[command(
        after_help = "Examples:\n  cel conformance perception -- python3 examples/python-perception/perception.py\n  cel conformance memory                  (the pipeline's own memory stage)\n  cel conformance policy --frames 30 --json policy.json -- ./my-policy --fast"
    )]
    Conformance(ConformanceArgs),
    /// Feed one stage's recorded inputs (a recording of `cel run --record PATH`) to a live
    /// candidate in lockstep and compare its answers with the recorded ones, field by field:
    /// exactly, or within --tolerance. Prints the first difference. Memory, cognition and
    /// policy can be replayed. Exit 0 if every answer is as recorded, 1 if not, 2 for bad
    /// input (docs/recording.md, "Replay").
    #[command(
        after_help = "Examples:\n  cel run --episodes 1 --record run.mcap\n  cel replay run.mcap --stage memory                 (the built-in cel-memory)\n  cel replay run.mcap --stage memory -- ./my-memory --fast\n  cel replay run.mcap --stage policy --tolerance 1e-4 --episode 0"
    )]
    Replay(ReplayArgs),
    /// The message contract: every service with its type and QoS, every message field by
    /// field (name, type, offset, size), as markdown (docs/stages.md) or JSON.
    Contract {
        /// Print JSON instead of markdown.
        #[arg(long)]
        json: bool,
    },
    /// List the live stages and services of a domain.
    Status {
        /// The domain to inspect.
        #[arg(long)]
        domain: String,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Remove what a crashed run left of a domain in /dev/shm and /tmp/iceoryx2 (`--domain D`),
    /// or of every domain none of whose nodes is alive (`--dead`; `cel run` does this at start).
    Clean {
        #[arg(long, required_unless_present = "dead", conflicts_with = "dead")]
        domain: Option<String>,
        #[arg(long)]
        dead: bool,
    },
    /// Simulator tools.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// Check a pipeline file without running it.
    Check {
        /// Pipeline file.
        pipeline: PathBuf,
    },
}

#[derive(Subcommand)]
enum SimCommand {
    /// Write PNGs of what the camera sees and a top-down map of the episode (UAV path, target
    /// route, occluders, distractors). The UAV is flown by a truth-steered reference
    /// controller.
    Render(RenderArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // iceoryx2's own log: errors only, unless the stages are asked for debug output.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let command = cli.command.unwrap_or_else(|| {
        // `cel` alone runs the default agent on the default scenario.
        let Cli { command } = Cli::parse_from(["cel", "run"]);
        command.unwrap_or_else(|| unreachable!("parse_from always yields run"))
    });
    if matches!(
        command,
        Command::Contract { .. } | Command::Status { .. } | Command::Check { .. }
    ) {
        end_quietly_on_a_closed_pipe();
    }
    match command {
        Command::Run(args) => cmd::run::command(args),
        Command::Train(args) => cmd::train::command(args),
        Command::Eval(args) => cmd::eval::command(args),
        Command::Bench(args) => cmd::bench::command(args),
        Command::Chaos(args) => cmd::chaos::command(args),
        Command::Conformance(args) => cmd::harness::conformance(args),
        Command::Replay(args) => cmd::harness::replay(args),
        Command::Contract { json } => tools::contract(json),
        Command::Status { domain, json } => tools::status(&domain, json),
        Command::Clean { domain, dead } => tools::clean(domain.as_deref(), dead),
        Command::Sim {
            command: SimCommand::Render(args),
        } => tools::sim_render(&args),
        Command::Check { pipeline } => tools::check(&pipeline),
    }
}

/// The commands that only print (`cel check | head -1`) end as any Unix tool does when the
/// reader of their output goes away, instead of panicking in `println!`. Rust starts `main`
/// with SIGPIPE ignored; the supervising commands keep it so, so that a closed pipe never
/// kills a supervisor before it has ended its stages.
fn end_quietly_on_a_closed_pipe() {
    // SAFETY: called before any thread is started; restores the default action of one signal.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
