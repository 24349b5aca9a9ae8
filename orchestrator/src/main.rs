//! `cel`: the CEL pipeline's command line and supervisor.

use cel_orchestrator::pipeline::Pipeline;
use cel_orchestrator::run::{render_summary, run, RunOptions, TimeMode};
use cel_orchestrator::{cleanup, status};
use clap::{Parser, Subcommand};
use shared_types::{Domain, StageId};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

/// Exit codes of `cel`.
mod code {
    pub const OK: u8 = 0;
    /// The run started but failed (a stage gave up, a contract mismatch, ...).
    pub const RUN_FAILED: u8 = 1;
    /// Bad input: pipeline file, scenario, flags.
    pub const BAD_INPUT: u8 = 2;
    /// Interrupted by Ctrl-C or SIGTERM (128 + SIGINT).
    pub const INTERRUPTED: u8 = 130;
}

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
    Render {
        /// Scenario file.
        #[arg(long, default_value = "scenarios/test-1.toml")]
        scenario: PathBuf,
        /// Override a scenario parameter: KEY=VALUE (repeatable).
        #[arg(long = "set")]
        set: Vec<String>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Number of camera images to write.
        #[arg(long, default_value_t = 4)]
        frames: usize,
        /// Steps between two images.
        #[arg(long, default_value_t = 90)]
        every: usize,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Pipeline files of the agents (rows of the table); default: cel-rules, el-ea-si and
    /// el-ea in orchestrator/pipelines (with --paper: the paper's seven built so far, NBV included, all but tracker-rules).
    #[arg(long = "pipeline")]
    pipelines: Vec<PathBuf>,
    /// Scenario files (columns of the table); default: scenarios/test-1.toml .. test-5.toml.
    #[arg(long = "scenario", conflicts_with = "paper")]
    scenarios: Vec<PathBuf>,
    /// Episodes per run of each agent and scenario; every agent sees the same seeds.
    #[arg(long, default_value_t = 10)]
    episodes: u32,
    /// Runs per agent and scenario, each with its own seeds (run r: seed + r * episodes, ...);
    /// SR and RPL are then reported as mean ± SD over the runs, as the paper's error bars. Each
    /// run costs --episodes episodes: --runs 10 --episodes 10 is 100 episodes per cell.
    /// Default 1 (what cel eval did before it had runs; the commands in docs/ reproduce with
    /// it); with --paper 10.
    #[arg(long)]
    runs: Option<u32>,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Step limits per episode, comma-separated (a column each, as the paper's Fig. 5a-b:
    /// `--max-steps 1000,2000,3000`); 0 uses the scenario's.
    #[arg(long, value_delimiter = ',', default_values_t = [0u32], conflicts_with = "paper")]
    max_steps: Vec<u32>,
    /// Sweep one scenario key, a column per value: KEY=V1,V2,... with the keys of `--set`
    /// (`--sweep occlusion_ratio=0.4,0.5,0.6,0.7`, `--sweep distractors=1,2,4,6,8,10`).
    #[arg(long, value_name = "KEY=V1,V2,...", conflicts_with = "paper")]
    sweep: Option<String>,
    /// The paper's experiments as one plan, for every agent: test-1 at --max-steps
    /// 1000,2000,3000 (Fig. 5a-b), test-2 at occlusion_ratio 0.4-0.7 (Fig. 5c-d), test-3 at
    /// 1, 2, 4, 6, 8, 10 distractors (Fig. 5e-f), test-4 at 2, 6, 10 distractors (Table 1),
    /// test-5 at occlusion_ratio 0.5, 0.6, 0.7 (Table 2): 19 columns (the distractors near
    /// the route follow the count: N on test-3, min(4, N) on test-4); with the seven agents,
    /// --runs 10 and --episodes 10, 13,300 episodes (hours; see --dry-run).
    #[arg(long)]
    paper: bool,
    /// Print the plan (every cell, its seeds, what --resume keeps) and the episodes it costs;
    /// run nothing.
    #[arg(long)]
    dry_run: bool,
    /// Directory for the runs and the tables (eval.md, eval.json); default: runs/<time>-eval
    /// (with --resume: the resumed directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Go on with the eval in DIR: cells whose result is in DIR/eval.json (same agent, pipeline
    /// file, scenario file, sweep value, max steps and seeds, every run finished) are not run
    /// again and their rows are kept; the tables are rewritten with the old and the new rows.
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Run nothing; plot training curves as the paper's Fig. 4: the average episode reward over
    /// the last 1000 episodes against episodes, a line per CSV (`cel train`'s training.csv, e.g.
    /// weights/*-training.csv), into --out as training-curves.svg and .png.
    #[arg(long, num_args = 1.., value_name = "CSV")]
    training_curves: Vec<PathBuf>,
    /// Runs side by side, each pipeline in its own domain (lockstep results do not depend on
    /// it); default: the number of cores.
    #[arg(long)]
    jobs: Option<usize>,
}

#[derive(clap::Args)]
struct ConformanceArgs {
    /// The stage the candidate replaces: simulator, perception, memory, cognition or policy.
    stage: String,
    /// Inputs sent one by one (each waits for its answer); then 4 more back to back.
    #[arg(long, default_value_t = 60)]
    frames: u64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Pipeline whose `[stages.NAME]` gives the candidate its `[stage]` configuration (and
    /// its command when none is given).
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Scenario the inputs come from (frames, templates, world, poses, the target's block).
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Latency budget per input, ms: 95 % of the answers must come within it.
    #[arg(long, default_value_t = 33.3)]
    budget_ms: f64,
    /// Milliseconds the candidate may take to exit after SIGTERM.
    #[arg(long, default_value_t = 3000)]
    stop_grace_ms: u64,
    #[command(flatten)]
    candidate: CandidateArgs,
}

/// How `cel conformance` and `cel replay` start their candidate.
#[derive(clap::Args)]
struct CandidateArgs {
    /// Seconds the candidate may take to open its services and report ready.
    #[arg(long, default_value_t = 20)]
    startup_timeout_s: u64,
    /// Domain; default: a fresh one. It must have no live node.
    #[arg(long)]
    domain: Option<String>,
    /// Directory for the candidate's config and log and the report (conformance or replay,
    /// .txt and .json); default: runs/<time>-conformance-STAGE or runs/<time>-replay-STAGE.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Log level passed to the candidate.
    #[arg(long, default_value = "info")]
    log_level: String,
    /// The candidate: program and arguments, after `--` (default: the pipeline's command for
    /// conformance, the stage's own binary, cel-memory, cel-cognition or cel-policy, for
    /// replay).
    #[arg(last = true, value_name = "CMD")]
    command: Vec<String>,
}

#[derive(clap::Args)]
struct ReplayArgs {
    /// The recording (made with `cel run --record PATH`, or with --record-contract).
    recording: PathBuf,
    /// The stage whose inputs are fed: memory, cognition or policy.
    #[arg(long)]
    stage: String,
    /// Largest absolute difference of a float that still counts as equal (0: exactly).
    #[arg(long, default_value_t = 0.0)]
    tolerance: f64,
    /// Only this episode of the recording (default: all).
    #[arg(long)]
    episode: Option<u32>,
    /// Stop after this many answers.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Change the candidate's recorded `[stage]` configuration, KEY=VALUE (a TOML value;
    /// dotted keys reach nested tables, e.g. `rule_one.route=over`); repeatable. Shows
    /// what a parameter changes, answer by answer.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Seconds the candidate may take for one answer.
    #[arg(long, default_value_t = 5.0)]
    answer_timeout_s: f64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    #[command(flatten)]
    candidate: CandidateArgs,
}

#[derive(clap::Args)]
struct BenchArgs {
    /// Pipeline file.
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Scenario file.
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    /// Frames to capture (episodes follow each other until then).
    #[arg(long, default_value_t = 1800)]
    frames: u64,
    /// CPUs every process of the pipeline may run on, e.g. `0` or `0,1` or `0-3`
    /// (sched_setaffinity); default: all.
    #[arg(long, value_name = "LIST")]
    cpus: Option<String>,
    /// CPU quota for the whole pipeline, in % of one core (cgroup v2 cpu.max, or cgroup v1
    /// cpu.cfs_quota_us where only v1 is mounted); needs root. Exit 2 where neither works.
    #[arg(long, value_name = "PCT")]
    cpu_quota: Option<f64>,
    /// Seed of the first episode.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write the report as JSON here (also bench.json in the run directory).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Run directory; default: runs/<time>-bench.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Domain (isolates this run's services); default: a fresh one.
    #[arg(long)]
    domain: Option<String>,
    /// Compare two reports (`--json` files of earlier benches) side by side; runs nothing.
    #[arg(long, num_args = 2, value_names = ["A.json", "B.json"])]
    compare: Option<Vec<PathBuf>>,
    /// Record the bench into this MCAP file (every 3rd frame; docs/recording.md), to measure
    /// what recording costs against a bench without it.
    #[arg(long, value_name = "PATH.mcap")]
    record: Option<PathBuf>,
    /// How every stage waits for its inputs, overriding the pipeline file's `wait`: `block`
    /// (sleep on the event) or `spin:US` (poll the subscriber from US microseconds before the
    /// input's expected arrival to US after it; docs/benchmarks.md, "Wait strategies").
    #[arg(long, value_name = "block|spin:US")]
    wait: Option<cel_stage::WaitStrategy>,
    /// How the data services travel: `iceoryx2` (zero-copy shared memory) or `uds` (Unix
    /// domain sockets, every message copied: the baseline; docs/benchmarks.md, "The whole
    /// pipeline over sockets").
    #[arg(long, default_value = "iceoryx2", value_name = "iceoryx2|uds")]
    transport: shared_types::Transport,
}

#[derive(clap::Args)]
struct ChaosArgs {
    /// Pipeline file.
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Scenario file.
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    /// Episodes at most (realtime); the run ends when the faults are all sent and the last
    /// replacement had 5 s to come up, or after this many episodes, whichever comes first.
    #[arg(long, default_value_t = 100)]
    episodes: u32,
    /// Stages to hit, in turn (e.g. `perception,memory`).
    #[arg(long, value_delimiter = ',', conflicts_with = "random")]
    kill: Vec<String>,
    /// This many faults on stages drawn at random (the simulator included).
    #[arg(long, value_name = "N")]
    random: Option<usize>,
    /// With --kill: how many times each listed stage is hit, in turn.
    #[arg(long, default_value_t = 1)]
    rounds: u32,
    /// Time between faults, seconds (`3` or `3s`).
    #[arg(long, default_value = "3s")]
    every: String,
    /// Signals to send, drawn at random per fault: kill (SIGKILL), stop (SIGSTOP).
    #[arg(long, value_delimiter = ',', default_value = "kill")]
    signals: Vec<String>,
    /// Seed of the first episode and of the fault draws.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Restarts allowed per stage within `--restart-window-s` for this run (raised above the
    /// pipeline's so the faults themselves do not end it).
    #[arg(long, default_value_t = 1000)]
    max_restarts: u32,
    #[arg(long, default_value_t = 60.0)]
    restart_window_s: f64,
    /// Heartbeat timeout for this run, ms: a stopped stage is declared hung this long after
    /// its last heartbeat (stages beat every 100 ms).
    #[arg(long, default_value_t = 500)]
    hang_timeout_ms: u64,
    /// Input deadline for this run, ms: a stage that holds an input this long without
    /// publishing its output is declared hung (the supervisor observes every service), however
    /// its heartbeat goes.
    #[arg(long, default_value_t = 250)]
    input_deadline_ms: u64,
    /// Write the report as JSON here (also chaos.json in the run directory).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Run directory; default: runs/<time>-chaos.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Domain (isolates this run's services); default: a fresh one.
    #[arg(long)]
    domain: Option<String>,
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Pipeline file of the agent to train.
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Training scenarios; episode i runs the (i mod n)-th.
    #[arg(long = "scenario", default_values = ["scenarios/training-1.toml", "scenarios/training-2.toml", "scenarios/training-3.toml", "scenarios/training-4.toml"])]
    scenarios: Vec<PathBuf>,
    #[arg(long, default_value_t = 200)]
    episodes: u32,
    /// Start from these weights (resume); default: a fresh network.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Store every transition in the replay buffer, rule-decided ones too (no COF): reproduces
    /// the divergence the paper reports for agents without it.
    #[arg(long)]
    store_all: bool,
    /// A training setting of the policy (`[stages.policy.config.train]`), as KEY=VALUE with a
    /// TOML value, e.g. `--train-set guide_start=0.9 --train-set epsilon_decay_steps=50000`.
    /// The keys are in docs/policy.md; an unknown key stops the policy with exit 2.
    #[arg(long = "train-set", value_name = "KEY=VALUE")]
    train_set: Vec<String>,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Step limit per episode; 0 uses the scenario's.
    #[arg(long, default_value_t = 0)]
    max_steps: u32,
    /// Run directory; default: runs/<time>-train-<pipeline>.
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    domain: Option<String>,
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct RunArgs {
    /// Pipeline file (which program runs each stage).
    #[arg(long, default_value = "orchestrator/pipelines/cel-rules.toml")]
    pipeline: PathBuf,
    /// Scenario file.
    #[arg(long, default_value = "scenarios/test-1.toml")]
    scenario: PathBuf,
    /// Number of episodes.
    #[arg(long, default_value_t = 10)]
    episodes: u32,
    /// realtime: 30 fps camera, late actions are deadline misses; lockstep: as fast as the
    /// pipeline goes, deterministic.
    #[arg(long, value_enum, default_value = "lockstep")]
    mode: TimeMode,
    /// Write the summary as JSON here (it is also in the run directory).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Step limit per episode; 0 uses the scenario's.
    #[arg(long, default_value_t = 0)]
    max_steps: u32,
    /// Lockstep: how long the simulator waits for an action before counting a miss.
    #[arg(long, default_value_t = 1000)]
    lockstep_timeout_ms: u32,
    /// Domain (isolates this run's services); default: a fresh one per run.
    #[arg(long)]
    domain: Option<String>,
    /// Run directory (summary, logs, stage configs); default: runs/<time>-<pipeline>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Replace one stage's command: NAME=COMMAND [ARGS...]. Repeatable.
    #[arg(long = "stage", value_name = "NAME=COMMAND")]
    stage_overrides: Vec<String>,
    /// Log level passed to every stage.
    #[arg(long, default_value = "info")]
    log_level: String,
    /// Seconds a stage may take to report ready.
    #[arg(long, default_value_t = 20)]
    startup_timeout_s: u64,
    /// Seconds one episode may take before it is aborted.
    #[arg(long, default_value_t = 600)]
    episode_timeout_s: u64,
    /// Milliseconds between SIGTERM and SIGKILL when stopping.
    #[arg(long, default_value_t = 3000)]
    stop_grace_ms: u64,
    /// No per-episode progress lines.
    #[arg(long)]
    quiet: bool,
    /// Record the run into this MCAP file (Foxglove opens it; docs/recording.md): every
    /// `--record-every`-th camera frame, the maps, decisions, actions, poses, latency and the
    /// stages' events, and every sample of the small services byte for byte with the stages'
    /// configurations, so that `cel replay` can feed a stage from it. Without it the run
    /// directory gets run.mcap with every 30th frame, at most 32 MB of images and no raw
    /// samples (`--record-contract` adds them).
    #[arg(long, value_name = "PATH.mcap", conflicts_with = "no_record")]
    record: Option<PathBuf>,
    /// Every n-th camera frame is recorded (default 3 with --record, 30 otherwise).
    #[arg(long, value_name = "N")]
    record_every: Option<u64>,
    /// Images stop past this many MB of recording; the small channels go on (default 2048
    /// with --record, 32 otherwise).
    #[arg(long, value_name = "MB")]
    record_cap_mb: Option<u64>,
    /// Record every sample of the small services byte for byte (for `cel replay`) also in the
    /// run directory's run.mcap (about 15 kB a frame; on by default with --record).
    #[arg(long, conflicts_with = "no_record")]
    record_contract: bool,
    /// No recording at all.
    #[arg(long)]
    no_record: bool,
    /// How every stage waits for its inputs, overriding the pipeline file's `wait`: `block` or
    /// `spin:US` (docs/benchmarks.md, "Wait strategies"; pays off in realtime only).
    #[arg(long, value_name = "block|spin:US")]
    wait: Option<cel_stage::WaitStrategy>,
    /// How the data services travel: `iceoryx2` (zero-copy) or `uds` (Unix domain sockets with
    /// copies; the same trajectory in lockstep; docs/benchmarks.md).
    #[arg(long, default_value = "iceoryx2", value_name = "iceoryx2|uds")]
    transport: shared_types::Transport,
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
    match command {
        Command::Run(args) => cmd_run(args),
        Command::Train(args) => cmd_train(args),
        Command::Eval(args) => cmd_eval(args),
        Command::Bench(args) => cmd_bench(args),
        Command::Chaos(args) => cmd_chaos(args),
        Command::Conformance(args) => cmd_conformance(args),
        Command::Replay(args) => cmd_replay(args),
        Command::Contract { json } => {
            if json {
                let v = serde_json::json!({
                    "services": shared_types::contract::services(),
                    "types": shared_types::contract::types(),
                });
                println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
            } else {
                print!("{}", shared_types::contract::markdown());
            }
            ExitCode::SUCCESS
        }
        Command::Status { domain, json } => cmd_status(&domain, json),
        Command::Clean { domain, dead } => match domain {
            Some(d) if !dead => cmd_clean(&d),
            _ => {
                let removed = cleanup::remove_dead_domains(None);
                for d in &removed {
                    println!(
                        "domain '{}': no live node; removed {} dead nodes and {} files",
                        d.domain, d.dead_nodes, d.files
                    );
                }
                if removed.is_empty() {
                    println!("no dead domain left files behind");
                }
                ExitCode::from(code::OK)
            }
        },
        Command::Sim {
            command:
                SimCommand::Render {
                    scenario,
                    set,
                    seed,
                    frames,
                    every,
                    out,
                },
        } => match cel_orchestrator::sim_render::render(&scenario, &set, seed, frames, every, &out)
        {
            Ok(r) => {
                println!(
                    "{} frames and {} written to {} (episode {} after {} steps)",
                    r.frames_written,
                    r.map.display(),
                    out.display(),
                    r.status,
                    r.steps
                );
                ExitCode::from(code::OK)
            }
            Err(e) => bad_input(e),
        },
        Command::Check { pipeline } => match Pipeline::load(&pipeline) {
            Ok(p) => {
                println!("{}: pipeline '{}' is valid", pipeline.display(), p.name);
                for s in &p.stages {
                    println!("  {:<11} {}", s.role.name(), s.program.display());
                }
                ExitCode::from(code::OK)
            }
            Err(e) => {
                eprintln!("cel: {e}");
                ExitCode::from(code::BAD_INPUT)
            }
        },
    }
}

fn bad_input(message: impl std::fmt::Display) -> ExitCode {
    eprintln!("cel: {message}");
    ExitCode::from(code::BAD_INPUT)
}

/// The `--domain` given, or a fresh one per process (`<tag><pid>`).
fn choose_domain(given: Option<&str>, tag: &str) -> Result<Domain, ExitCode> {
    match given {
        Some(d) => parse_domain(d),
        None => Domain::new(&format!("{tag}{}", std::process::id())).map_err(bad_input),
    }
}

/// Exit code of a finished run: interrupted, failed or ok.
fn summary_exit_code(summary: &cel_orchestrator::run::RunSummary) -> ExitCode {
    if summary.interrupted {
        ExitCode::from(code::INTERRUPTED)
    } else if summary.failure.is_some() {
        ExitCode::from(code::RUN_FAILED)
    } else {
        ExitCode::from(code::OK)
    }
}

fn parse_domain(name: &str) -> Result<Domain, ExitCode> {
    Domain::new(name).map_err(|e| bad_input(format!("--domain: {e}")))
}

fn cmd_run(args: RunArgs) -> ExitCode {
    let mut pipeline = match Pipeline::load(&args.pipeline) {
        Ok(p) => p,
        Err(e) => return bad_input(e),
    };
    for spec in &args.stage_overrides {
        if let Err(e) = pipeline.override_stage(spec) {
            return bad_input(e);
        }
    }
    if let Some(w) = args.wait {
        pipeline.set_wait(w);
    }
    if !args.scenario.is_file() {
        return bad_input(format!(
            "{}: scenario file not found",
            args.scenario.display()
        ));
    }
    if args.episodes == 0 {
        return bad_input("--episodes must be at least 1");
    }
    let domain = match choose_domain(args.domain.as_deref(), "run") {
        Ok(d) => d.with_transport(args.transport),
        Err(code) => return code,
    };
    let run_dir = args
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&pipeline.name));
    if args.record_every == Some(0) {
        return bad_input("--record-every must be at least 1");
    }
    let record = if args.no_record {
        None
    } else {
        let explicit = args.record.is_some();
        Some(cel_orchestrator::run::RecordSpec {
            path: args
                .record
                .clone()
                .unwrap_or_else(|| run_dir.join("run.mcap")),
            every: args.record_every.unwrap_or(if explicit { 3 } else { 30 }),
            cap_mb: args
                .record_cap_mb
                .unwrap_or(if explicit { 2048 } else { 32 }),
            contract: explicit || args.record_contract,
        })
    };
    if let Some(dir) = record
        .as_ref()
        .and_then(|r| r.path.parent())
        .filter(|d| !d.as_os_str().is_empty() && *d != run_dir.as_path())
    {
        if !dir.is_dir() {
            return bad_input(format!("--record: no directory {}", dir.display()));
        }
    }
    let opts = RunOptions {
        record,
        episodes: args.episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        lockstep_timeout_ms: args.lockstep_timeout_ms,
        log_level: args.log_level.clone(),
        startup_timeout: Duration::from_secs(args.startup_timeout_s),
        episode_timeout: Duration::from_secs(args.episode_timeout_s),
        stop_grace: Duration::from_millis(args.stop_grace_ms),
        progress: !args.quiet,
        ..RunOptions::new(
            pipeline,
            args.scenario.clone(),
            args.mode,
            domain,
            run_dir.clone(),
        )
    };
    let summary = match run(&opts) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    let json = serde_json::to_string_pretty(&summary).unwrap_or_default();
    let text = render_summary(&summary);
    // The summary is printed whatever happens; a file that cannot be written is said and
    // fails the command (a full disk must not pass for a finished run).
    let written = write_all(
        vec![
            (run_dir.join("summary.json"), json.clone()),
            (run_dir.join("summary.txt"), text.clone()),
        ],
        args.json.as_deref(),
        &json,
    );
    print!("{text}");
    if !written {
        return ExitCode::from(code::RUN_FAILED);
    }
    summary_exit_code(&summary)
}

/// Writes every (path, text), and `json` to `json_path` if given; each failure is reported.
/// Returns whether all were written.
fn write_all(files: Vec<(PathBuf, String)>, json_path: Option<&Path>, json: &str) -> bool {
    let mut ok = true;
    for (path, text) in files
        .into_iter()
        .chain(json_path.map(|p| (p.to_path_buf(), json.to_string())))
    {
        if let Err(e) = std::fs::write(&path, text) {
            eprintln!("cel: cannot write {}: {e}", path.display());
            ok = false;
        }
    }
    ok
}

fn cmd_bench(args: BenchArgs) -> ExitCode {
    use cel_orchestrator::bench::{self, BenchReport};
    if let Some(files) = &args.compare {
        let mut reports = Vec::new();
        for f in files {
            let text = match std::fs::read_to_string(f) {
                Ok(t) => t,
                Err(e) => return bad_input(format!("{}: {e}", f.display())),
            };
            match serde_json::from_str::<BenchReport>(&text) {
                Ok(r) => reports.push(r),
                Err(e) => {
                    return bad_input(format!(
                        "{}: not a cel bench report (line {}, column {}): {e}",
                        f.display(),
                        e.line(),
                        e.column()
                    ))
                }
            }
        }
        print!(
            "{}",
            bench::render_comparison(
                &reports[0],
                &reports[1],
                &files[0].display().to_string(),
                &files[1].display().to_string()
            )
        );
        return ExitCode::SUCCESS;
    }
    let mut pipeline = match Pipeline::load(&args.pipeline) {
        Ok(p) => p,
        Err(e) => return bad_input(e),
    };
    if let Some(w) = args.wait {
        pipeline.set_wait(w);
    }
    if !args.scenario.is_file() {
        return bad_input(format!(
            "{}: scenario file not found",
            args.scenario.display()
        ));
    }
    if args.frames == 0 {
        return bad_input("--frames must be at least 1");
    }
    let cpus = match args.cpus.as_deref().map(bench::parse_cpu_list).transpose() {
        Ok(c) => c,
        Err(e) => return bad_input(e),
    };
    if let (Some(c), Some(list)) = (&cpus, args.cpus.as_deref()) {
        if let Err(e) = bench::pin_to_cpus(c, list) {
            return bad_input(e);
        }
    }
    let group = match args.cpu_quota.map(bench::QuotaGroup::join).transpose() {
        Ok(g) => g,
        Err(e) => return bad_input(e),
    };
    let domain = match choose_domain(args.domain.as_deref(), "bench") {
        Ok(d) => d.with_transport(args.transport),
        Err(code) => return code,
    };
    let run_dir = args.out.clone().unwrap_or_else(|| default_run_dir("bench"));
    let wait = bench::describe_wait(&pipeline);
    let opts = RunOptions {
        episodes: 1000,
        seed: args.seed,
        stop_after_frames: Some(args.frames),
        record: args
            .record
            .clone()
            .map(|path| cel_orchestrator::run::RecordSpec {
                path,
                every: 3,
                cap_mb: 4096,
                contract: true,
            }),
        ..RunOptions::new(
            pipeline,
            args.scenario.clone(),
            TimeMode::Realtime,
            domain,
            run_dir.clone(),
        )
    };
    eprintln!(
        "cel bench: {} frames in realtime ({:.0} s){}{}",
        args.frames,
        args.frames as f64 / 30.0,
        args.cpus
            .as_deref()
            .map(|c| format!(", CPUs {c}"))
            .unwrap_or_default(),
        group
            .as_ref()
            .map(|g| format!(
                ", quota {} % of a core ({})",
                args.cpu_quota.unwrap_or(0.0),
                g.kind
            ))
            .unwrap_or_default()
    );
    let result = run(&opts);
    drop(group);
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    let mut report = BenchReport::from_summary(&summary, cpus, args.cpu_quota);
    report.wait = wait;
    report.transport = args.transport.to_string();
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    let md = report.render_markdown();
    let failed = !write_all(
        vec![
            (run_dir.join("bench.json"), json.clone()),
            (run_dir.join("bench.md"), md.clone()),
            (run_dir.join("bench-histogram.svg"), report.histogram_svg()),
            (
                run_dir.join("summary.json"),
                serde_json::to_string_pretty(&summary).unwrap_or_default(),
            ),
        ],
        args.json.as_deref(),
        &json,
    );
    print!("{md}");
    println!(
        "\nreport: {} (and bench.json, bench-histogram.svg)",
        run_dir.join("bench.md").display()
    );
    if failed {
        return ExitCode::from(code::RUN_FAILED);
    }
    summary_exit_code(&summary)
}

fn cmd_chaos(args: ChaosArgs) -> ExitCode {
    use cel_orchestrator::chaos::{self, ChaosPlan, ChaosReport, FaultSignal};
    let mut pipeline = match Pipeline::load(&args.pipeline) {
        Ok(p) => p,
        Err(e) => return bad_input(e),
    };
    if let Err(code) =
        check_scenarios_and_episodes(std::slice::from_ref(&args.scenario), args.episodes)
    {
        return code;
    }
    let mut targets = Vec::new();
    for name in &args.kill {
        match shared_types::StageId::PIPELINE
            .iter()
            .find(|s| s.name() == name.trim())
        {
            Some(s) => targets.push(*s),
            None => {
                return bad_input(format!(
                    "--kill {name}: not a stage (simulator, perception, memory, cognition, policy)"
                ))
            }
        }
    }
    if targets.is_empty() && args.random.is_none() {
        return bad_input("say what to hit: --kill STAGE[,STAGE...] or --random N");
    }
    let mut signals = Vec::new();
    for s in &args.signals {
        match FaultSignal::parse(s) {
            Some(sig) => signals.push(sig),
            None => return bad_input(format!("--signals {s}: expected kill or stop")),
        }
    }
    let every_s: f64 = match args.every.trim().trim_end_matches('s').parse() {
        Ok(v) if v > 0.0 && f64::is_finite(v) => v,
        _ => {
            return bad_input(format!(
                "--every {}: expected seconds, e.g. 3 or 0.5s",
                args.every
            ))
        }
    };
    if !(args.restart_window_s.is_finite() && args.restart_window_s > 0.0) {
        return bad_input("--restart-window-s must be above 0");
    }
    for st in pipeline.stages.iter_mut() {
        st.max_restarts = args.max_restarts;
        st.restart_window = Duration::from_secs_f64(args.restart_window_s);
        st.heartbeat_timeout_ms = args.hang_timeout_ms.max(150);
        st.input_deadline_ms = args.input_deadline_ms.max(50);
    }
    let domain = match choose_domain(args.domain.as_deref(), "chaos") {
        Ok(d) => d,
        Err(code) => return code,
    };
    let run_dir = args.out.clone().unwrap_or_else(|| default_run_dir("chaos"));
    let plan = ChaosPlan {
        count: args
            .random
            .unwrap_or(targets.len() * args.rounds.max(1) as usize),
        random: args.random.is_some(),
        targets,
        every: Duration::from_secs_f64(every_s),
        first_after: Duration::from_secs(3),
        settle: Duration::from_secs(1),
        signals,
        seed: args.seed,
    };
    let opts = RunOptions {
        episodes: args.episodes,
        seed: args.seed,
        progress: true,
        control: Some(std::sync::Arc::new(Default::default())),
        ..RunOptions::new(
            pipeline,
            args.scenario.clone(),
            TimeMode::Realtime,
            domain.clone(),
            run_dir.clone(),
        )
    };
    let faults = std::sync::Mutex::new(Vec::new());
    let started_ns = shared_types::monotonic_ns();
    let control = opts.control.clone().unwrap_or_default();
    let result = std::thread::scope(|scope| {
        scope.spawn(|| {
            chaos::inject(domain.as_str(), &plan, &control.stopping, &faults);
            // The last replacement gets time to come up; then the run ends.
            let until = std::time::Instant::now() + Duration::from_secs(5);
            while std::time::Instant::now() < until
                && !control.stopping.load(std::sync::atomic::Ordering::SeqCst)
            {
                std::thread::sleep(Duration::from_millis(20));
            }
            control
                .stop
                .store(true, std::sync::atomic::Ordering::SeqCst);
        });
        run(&opts)
    });
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    let orphans = chaos::processes_in_domain(domain.as_str()).len();
    let faults = faults.into_inner().unwrap_or_default();
    let report = ChaosReport::new(&summary, &faults, started_ns, orphans);
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    let md = report.render_markdown();
    let failed = !write_all(
        vec![
            (run_dir.join("chaos.json"), json.clone()),
            (run_dir.join("chaos.md"), md.clone()),
            (
                run_dir.join("summary.json"),
                serde_json::to_string_pretty(&summary).unwrap_or_default(),
            ),
        ],
        args.json.as_deref(),
        &json,
    );
    print!("{md}");
    if failed || !report.all_recovered() {
        ExitCode::from(code::RUN_FAILED)
    } else {
        ExitCode::SUCCESS
    }
}

fn cmd_conformance(args: ConformanceArgs) -> ExitCode {
    use cel_orchestrator::conformance::{self, ConformanceError, ConformanceOptions};
    let pipeline = match Pipeline::load(&args.pipeline) {
        Ok(p) => p,
        Err(e) => return bad_input(e),
    };
    if !(args.budget_ms.is_finite() && args.budget_ms > 0.0) {
        return bad_input("--budget-ms must be above 0");
    }
    if args.frames == 0 {
        return bad_input("--frames must be at least 1");
    }
    let domain = match choose_domain(args.candidate.domain.as_deref(), "conf") {
        Ok(d) => d,
        Err(code) => return code,
    };
    let out = args
        .candidate
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&format!("conformance-{}", args.stage)));
    let mut opts = match ConformanceOptions::new(
        &args.stage,
        &pipeline,
        &args.candidate.command,
        args.scenario.clone(),
        domain,
        out,
    ) {
        Ok(o) => o,
        Err(e) => return bad_input(e),
    };
    opts.frames = args.frames;
    opts.seed = args.seed;
    opts.budget = Duration::from_secs_f64(args.budget_ms / 1e3);
    opts.startup_timeout = Duration::from_secs(args.candidate.startup_timeout_s.max(1));
    opts.stop_grace = Duration::from_millis(args.stop_grace_ms);
    opts.log_level = args.candidate.log_level.clone();
    let report = match conformance::run(&opts) {
        Ok(r) => r,
        Err(ConformanceError::BadInput(e)) => return bad_input(e),
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    report_and_exit(
        &report.render_text(),
        &json,
        &opts.work_dir,
        "conformance",
        args.json.as_deref(),
        report.passed,
    )
}

/// Prints a harness's report, writes it as DIR/NAME.txt and .json (and the JSON to `json_path`
/// too): exit 0 if it passed, 1 if not or if a file could not be written.
fn report_and_exit(
    text: &str,
    json: &str,
    dir: &Path,
    name: &str,
    json_path: Option<&Path>,
    passed: bool,
) -> ExitCode {
    print!("{text}");
    let written = write_all(
        vec![
            (dir.join(format!("{name}.json")), json.to_string()),
            (dir.join(format!("{name}.txt")), text.to_string()),
        ],
        json_path,
        json,
    );
    if written && passed {
        ExitCode::from(code::OK)
    } else {
        ExitCode::from(code::RUN_FAILED)
    }
}

fn cmd_replay(args: ReplayArgs) -> ExitCode {
    use cel_orchestrator::replay::{self, ReplayError, ReplayOptions};
    let Some(stage) = StageId::from_name(args.stage.trim()).filter(|s| *s != StageId::Supervisor)
    else {
        return bad_input(format!(
            "--stage {}: not a stage (memory, cognition or policy can be replayed)",
            args.stage
        ));
    };
    if !args.recording.is_file() {
        return bad_input(format!("{}: recording not found", args.recording.display()));
    }
    if !(args.answer_timeout_s.is_finite() && args.answer_timeout_s > 0.0) {
        return bad_input("--answer-timeout-s must be above 0");
    }
    let mut settings = Vec::with_capacity(args.set.len());
    for kv in &args.set {
        match parse_setting(kv, true) {
            Ok(setting) => settings.push(setting),
            Err(e) => return bad_input(format!("--set {kv}: {e}")),
        }
    }
    let domain = match choose_domain(args.candidate.domain.as_deref(), "replay") {
        Ok(d) => d,
        Err(code) => return code,
    };
    let out = args
        .candidate
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&format!("replay-{}", stage.name())));
    let opts = ReplayOptions {
        recording: args.recording.clone(),
        stage,
        command: args.candidate.command.clone(),
        tolerance: args.tolerance,
        episode: args.episode,
        max_frames: args.max_frames,
        settings,
        domain,
        work_dir: out.clone(),
        startup_timeout: Duration::from_secs(args.candidate.startup_timeout_s.max(1)),
        answer_timeout: Duration::from_secs_f64(args.answer_timeout_s),
        stop_grace: Duration::from_secs(3),
        log_level: args.candidate.log_level.clone(),
    };
    let report = match replay::run(&opts) {
        Ok(r) => r,
        Err(ReplayError::BadInput(e)) => return bad_input(e),
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    report_and_exit(
        &report.render_text(),
        &json,
        &out,
        "replay",
        args.json.as_deref(),
        report.passed,
    )
}

/// Every scenario file exists and at least one episode is asked for (exit 2 otherwise).
fn check_scenarios_and_episodes(scenarios: &[PathBuf], episodes: u32) -> Result<(), ExitCode> {
    if let Some(s) = scenarios.iter().find(|s| !s.is_file()) {
        return Err(bad_input(format!(
            "{}: scenario file not found",
            s.display()
        )));
    }
    if episodes == 0 {
        return Err(bad_input("--episodes must be at least 1"));
    }
    Ok(())
}

fn cmd_eval(args: EvalArgs) -> ExitCode {
    if !args.training_curves.is_empty() {
        return cmd_training_curves(&args.training_curves, args.out.as_deref());
    }
    // Every input is checked before the first run starts.
    let default_pipelines: &[&str] = if args.paper {
        &cel_orchestrator::eval::PAPER_PIPELINES
    } else {
        &[
            "orchestrator/pipelines/cel-rules.toml",
            "orchestrator/pipelines/el-ea-si.toml",
            "orchestrator/pipelines/el-ea.toml",
        ]
    };
    let pipeline_files: Vec<PathBuf> = if args.pipelines.is_empty() {
        default_pipelines.iter().map(PathBuf::from).collect()
    } else {
        args.pipelines.clone()
    };
    let mut pipelines = Vec::new();
    for p in &pipeline_files {
        match Pipeline::load(p) {
            Ok(pl) => pipelines.push(pl),
            Err(e) => return bad_input(e),
        }
    }
    if args.runs == Some(0) {
        return bad_input("--runs must be at least 1");
    }
    let runs = args.runs.unwrap_or(if args.paper {
        cel_orchestrator::eval::PAPER_RUNS
    } else {
        1
    });
    let args = EvalArgs {
        runs: Some(runs),
        ..args
    };
    // The plan's columns: --paper's, or every scenario at every sweep value and step limit.
    let points = if args.paper {
        cel_orchestrator::eval::paper_plan(Path::new("scenarios"))
    } else {
        let sweep = match args
            .sweep
            .as_deref()
            .map(cel_orchestrator::eval::parse_sweep)
        {
            None => None,
            Some(Err(e)) => return bad_input(e),
            Some(Ok(s)) => Some(s),
        };
        let scenarios: Vec<PathBuf> = if args.scenarios.is_empty() {
            (1..=5)
                .map(|n| PathBuf::from(format!("scenarios/test-{n}.toml")))
                .collect()
        } else {
            args.scenarios.clone()
        };
        cel_orchestrator::eval::grid(&scenarios, sweep.as_ref(), &args.max_steps)
    };
    let mut scenario_files: Vec<PathBuf> = Vec::new();
    for p in &points {
        if !scenario_files.contains(&p.scenario) {
            scenario_files.push(p.scenario.clone());
        }
    }
    if let Err(code) = check_scenarios_and_episodes(&scenario_files, args.episodes) {
        return code;
    }
    // Each sweep value checked against its scenario before anything runs.
    for p in &points {
        if let Some((key, v)) = &p.sweep {
            let mut set = vec![format!("{key}={v}")];
            set.extend(p.also.iter().cloned());
            if let Err(e) = cel_simulator::scenario::Scenario::load(&p.scenario, &set) {
                let flag = if args.paper { "--paper" } else { "--sweep" };
                return bad_input(format!("{flag} {key}={v}: {e}"));
            }
        }
    }
    let old_rows = match &args.resume {
        None => Vec::new(),
        Some(dir) => {
            if args.out.as_ref().is_some_and(|o| o != dir) {
                return bad_input(format!(
                    "--resume {}: the tables are rewritten there; leave out --out or give the same directory",
                    dir.display()
                ));
            }
            match cel_orchestrator::eval::read_rows(&dir.join("eval.json")) {
                Ok(rows) => rows,
                Err(e) => return bad_input(format!("--resume {}: {e}", dir.display())),
            }
        }
    };
    let out = args
        .out
        .clone()
        .or_else(|| args.resume.clone())
        .unwrap_or_else(|| default_run_dir("eval"));
    if !args.dry_run {
        if let Err(e) = std::fs::create_dir_all(&out) {
            return bad_input(format!("{}: {e}", out.display()));
        }
    }
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    // Every (agent, scenario, sweep value, step limit), in table order; workers take them in
    // that order.
    let mut plan = Vec::new();
    for pipeline in &pipelines {
        for point in &points {
            let k = plan.len() + 1;
            let domain = match choose_domain(None, &format!("eval{k}x")) {
                Ok(d) => d,
                Err(code) => return code,
            };
            let mut pipeline = pipeline.clone();
            if let Some((key, value)) = &point.sweep {
                pipeline.add_scenario_override(&format!("{key}={value}"));
            }
            for kv in &point.also {
                pipeline.add_scenario_override(kv);
            }
            plan.push(EvalPlanCell {
                pipeline,
                scenario: point.scenario.clone(),
                sweep: point.sweep.clone(),
                max_steps: point.max_steps,
                domain,
            });
        }
    }
    let total = plan.len();
    // --resume: the cells already done keep their rows; the others are run.
    let keys: Vec<cel_orchestrator::eval::CellKey> =
        plan.iter().map(|p| plan_key(&args, p)).collect();
    let mut kept: Vec<Option<cel_orchestrator::eval::EvalCell>> = keys
        .iter()
        .map(|k| cel_orchestrator::eval::resumed(&old_rows, k).cloned())
        .collect();
    let todo: Vec<usize> = (0..total).filter(|&i| kept[i].is_none()).collect();
    if let Some(dir) = &args.resume {
        eprintln!(
            "cel: --resume {}: {} of {total} cells already done; running {}",
            dir.display(),
            total - todo.len(),
            todo.len()
        );
    }
    let episodes_per_cell = runs as u64 * args.episodes as u64;
    if args.dry_run {
        print_plan(&args, &plan, &kept, episodes_per_cell, jobs);
        return ExitCode::SUCCESS;
    }
    let started = std::time::Instant::now();
    let bar = eval_progress_bar(todo.len() as u64 * episodes_per_cell);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let summaries_unwritten = std::sync::atomic::AtomicBool::new(false);
    let results: std::sync::Mutex<Vec<Option<cel_orchestrator::eval::EvalCell>>> =
        std::sync::Mutex::new(vec![None; total]);
    std::thread::scope(|scope| {
        for _ in 0..jobs.min(todo.len()) {
            scope.spawn(|| loop {
                use std::sync::atomic::Ordering;
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                let Some(&i) = todo.get(next.fetch_add(1, Ordering::SeqCst)) else {
                    break;
                };
                let planned = &plan[i];
                let cell = eval_cell(&args, &out, planned, (i, total), started, &bar);
                if cell.interrupted {
                    stop.store(true, Ordering::SeqCst);
                }
                if cell.unwritten {
                    summaries_unwritten.store(true, Ordering::SeqCst);
                }
                if let Ok(mut r) = results.lock() {
                    r[i] = Some(cell.cell);
                }
            });
        }
    });
    bar.finish_and_clear();
    let interrupted = stop.load(std::sync::atomic::Ordering::SeqCst);
    let ran = results.into_inner().unwrap_or_default();
    let finished = ran.iter().flatten().count();
    let mut cells: Vec<_> = ran
        .into_iter()
        .zip(kept.iter_mut())
        .filter_map(|(new, old)| new.or_else(|| old.take()))
        .collect();
    cells.extend(cel_orchestrator::eval::rows_outside(&old_rows, &keys));
    let last_seed = args.seed + episodes_per_cell - 1;
    let md = if runs > 1 {
        format!(
            "# cel eval: {} runs of {} episodes per agent and scenario (run r from seed {} + {} r), seeds {}..{}, lockstep\n\n{}",
            runs,
            args.episodes,
            args.seed,
            args.episodes,
            args.seed,
            last_seed,
            cel_orchestrator::eval::render_markdown(&cells)
        )
    } else {
        format!(
            "# cel eval: {} episodes per agent and scenario, seeds {}..{}, lockstep\n\n{}",
            args.episodes,
            args.seed,
            last_seed,
            cel_orchestrator::eval::render_markdown(&cells)
        )
    };
    let written = write_all(
        vec![
            (out.join("eval.md"), md.clone()),
            (
                out.join("eval.json"),
                serde_json::to_string_pretty(&cells).unwrap_or_default(),
            ),
        ],
        None,
        "",
    );
    print!("{md}");
    if !written {
        return ExitCode::from(code::RUN_FAILED);
    }
    println!("tables: {}  (and eval.json)", out.join("eval.md").display());
    let plots_written = write_plots(&cel_orchestrator::eval::plots(&cells), &out);
    if interrupted {
        eprintln!(
            "cel: interrupted; the tables hold the {finished} cells that were run and {} kept",
            cells.len() - finished
        );
        return ExitCode::from(code::INTERRUPTED);
    }
    // A run directory's summary or a plot that could not be written fails the command too.
    if cells.iter().any(|c| c.failure.is_some())
        || !plots_written
        || summaries_unwritten.load(std::sync::atomic::Ordering::SeqCst)
    {
        ExitCode::from(code::RUN_FAILED)
    } else {
        ExitCode::SUCCESS
    }
}

struct CellOutcome {
    cell: cel_orchestrator::eval::EvalCell,
    interrupted: bool,
    /// A run directory's summary.json or summary.txt could not be written.
    unwritten: bool,
}

/// One cell of `cel eval`: an agent on a scenario, at one sweep value and step limit.
struct EvalPlanCell {
    pipeline: Pipeline,
    scenario: PathBuf,
    sweep: Option<(String, String)>,
    max_steps: u32,
    domain: Domain,
}

/// Writes each chart as SVG and PNG into `dir`, and says where; a chart that cannot be drawn
/// is reported and the others go on.
/// Writes every plot; a plot that cannot be written is said. Returns whether all were.
fn write_plots(plots: &[(String, cel_orchestrator::plot::Chart)], dir: &Path) -> bool {
    let mut written = Vec::new();
    let mut ok = true;
    for (stem, chart) in plots {
        match cel_orchestrator::plot::write(chart, dir, stem) {
            Ok(files) => written.extend(files),
            Err(e) => {
                eprintln!("cel: plot {stem}: {e}");
                ok = false;
            }
        }
    }
    if !written.is_empty() {
        let names: Vec<String> = written
            .iter()
            .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect();
        println!("plots: {} in {}", names.join(", "), dir.display());
    }
    ok
}

/// `cel eval --training-curves CSV...`: the curves of several trainings in one chart (Fig. 4).
fn cmd_training_curves(files: &[PathBuf], out: Option<&Path>) -> ExitCode {
    let mut curves = Vec::new();
    for f in files {
        let text = match std::fs::read_to_string(f) {
            Ok(t) => t,
            Err(e) => return bad_input(format!("--training-curves {}: {e}", f.display())),
        };
        let curve = cel_orchestrator::train::read_curve(&text);
        if curve.is_empty() {
            return bad_input(format!(
                "--training-curves {}: no rows with episode, episode_reward and avg_reward_1000",
                f.display()
            ));
        }
        let stem = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let label = stem.strip_suffix("-training").unwrap_or(&stem).to_string();
        curves.push((label, curve));
    }
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| default_run_dir("training-curves"));
    if let Err(e) = std::fs::create_dir_all(&out) {
        return bad_input(format!("--out {}: {e}", out.display()));
    }
    let chart = cel_orchestrator::train::curves_chart(&curves);
    if !write_plots(&[("training-curves".to_string(), chart)], &out) {
        return ExitCode::from(code::RUN_FAILED);
    }
    ExitCode::SUCCESS
}

/// `--dry-run`: every planned cell with its seeds, and what the plan costs.
fn print_plan(
    args: &EvalArgs,
    plan: &[EvalPlanCell],
    kept: &[Option<cel_orchestrator::eval::EvalCell>],
    episodes_per_cell: u64,
    jobs: usize,
) {
    let runs = args.runs.unwrap_or(1);
    for (i, (p, k)) in plan.iter().zip(kept).enumerate() {
        let column = cel_orchestrator::eval::column_label(
            &cel_orchestrator::eval::scenario_name(&p.scenario.display().to_string()),
            p.sweep.as_ref().map(|(k, v)| (k.as_str(), v.as_str())),
            p.max_steps,
        );
        println!(
            "[{}/{}] {} on {column}: {runs} x {} episodes, seeds {}..{}{}",
            i + 1,
            plan.len(),
            p.pipeline.name,
            args.episodes,
            args.seed,
            args.seed + episodes_per_cell - 1,
            if k.is_some() { " (done: kept)" } else { "" }
        );
    }
    let to_run = kept.iter().filter(|k| k.is_none()).count();
    println!(
        "{} cells, {to_run} to run: {} episodes ({runs} runs of {} per cell), {jobs} side by side",
        plan.len(),
        to_run as u64 * episodes_per_cell,
        args.episodes
    );
}

/// What a planned cell will be, for `--resume` to find it in the old rows.
fn plan_key(args: &EvalArgs, p: &EvalPlanCell) -> cel_orchestrator::eval::CellKey {
    cel_orchestrator::eval::CellKey {
        agent: p.pipeline.name.clone(),
        pipeline_file: p.pipeline.path.display().to_string(),
        scenario_file: p.scenario.display().to_string(),
        sweep: p.sweep.clone(),
        max_steps: p.max_steps,
        seed: Some(args.seed),
        episodes: args.episodes as usize,
        runs: args.runs.unwrap_or(1).max(1) as usize,
    }
}

/// The bar over every episode of every cell, with ETA, on stderr; hidden (and `say` prints
/// plain lines) when stderr is not a terminal.
fn eval_progress_bar(episodes: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(episodes);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{wide_bar}] {pos}/{len} episodes, ETA {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// A line on stderr above the bar (or alone when there is none).
fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// One cell of `cel eval`: its `--runs` runs one after the other (run r from seed
/// `--seed + r * --episodes`), each with its run directory and summary files, and the cell
/// over them. A run that cannot start or fails is reported in the cell; the others go on.
fn eval_cell(
    args: &EvalArgs,
    out: &std::path::Path,
    planned: &EvalPlanCell,
    (index, total): (usize, usize),
    started: std::time::Instant,
    bar: &indicatif::ProgressBar,
) -> CellOutcome {
    use cel_orchestrator::eval::EvalCell;
    let (pipeline, scenario) = (&planned.pipeline, planned.scenario.as_path());
    let sweep = planned
        .sweep
        .as_ref()
        .map(|(k, v)| (k.as_str(), v.as_str()));
    let scenario_only = cel_orchestrator::eval::scenario_name(&scenario.display().to_string());
    let sname = cel_orchestrator::eval::column_label(&scenario_only, sweep, planned.max_steps);
    let cell_dir = out.join(format!("{}-{}", slug(&pipeline.name), slug(&sname)));
    let runs = args.runs.unwrap_or(1).max(1);
    say(
        bar,
        format!(
            "[{}/{total}] {} on {sname}: {} ({:.0} s so far)",
            index + 1,
            pipeline.name,
            if runs > 1 {
                format!("{runs} runs of {} episodes", args.episodes)
            } else {
                format!("{} episodes", args.episodes)
            },
            started.elapsed().as_secs_f64()
        ),
    );
    let mut parts = Vec::new();
    let mut interrupted = false;
    let mut unwritten = false;
    for r in 0..runs {
        let run_dir = if runs > 1 {
            cell_dir.join(format!("run-{:02}", r + 1))
        } else {
            cell_dir.clone()
        };
        let seed = args.seed + r as u64 * args.episodes as u64;
        let finished = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let on_episode = {
            let (bar, finished) = (bar.clone(), finished.clone());
            cel_orchestrator::run::EpisodeHook(std::sync::Arc::new(move || {
                finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                bar.inc(1);
            }))
        };
        let opts = RunOptions {
            episodes: args.episodes,
            seed,
            max_steps: planned.max_steps,
            on_episode: Some(on_episode),
            ..RunOptions::new(
                pipeline.clone(),
                scenario.to_path_buf(),
                TimeMode::Lockstep,
                planned.domain.clone(),
                run_dir.clone(),
            )
        };
        let result = run(&opts);
        // Episodes that ended without a final truth (aborted, or the run did not start).
        let ended = finished.load(std::sync::atomic::Ordering::Relaxed);
        bar.inc((args.episodes as u64).saturating_sub(ended));
        let summary = match result {
            Ok(s) => s,
            Err(e) => {
                say(bar, format!("cel: {} on {sname}: {e}", pipeline.name));
                let mut failed = EvalCell::failed(
                    &pipeline.name,
                    &pipeline.path.display().to_string(),
                    &scenario_only,
                    &run_dir.display().to_string(),
                    e.to_string(),
                );
                if let Some(p) = failed.per_run.first_mut() {
                    p.seed = seed;
                }
                parts.push(failed);
                continue;
            }
        };
        for (file, text) in [
            (
                "summary.json",
                serde_json::to_string_pretty(&summary).unwrap_or_default(),
            ),
            ("summary.txt", render_summary(&summary)),
        ] {
            if let Err(e) = std::fs::write(run_dir.join(file), text) {
                eprintln!("cel: {}: {e}", run_dir.join(file).display());
                unwritten = true;
            }
        }
        parts.push(EvalCell::from_summary(&summary));
        if summary.interrupted {
            interrupted = true;
            break;
        }
    }
    let cell = EvalCell::combine(
        parts,
        runs as usize,
        args.episodes as usize,
        args.seed,
        &cell_dir.display().to_string(),
    )
    .unwrap_or_else(|| {
        EvalCell::failed(
            &pipeline.name,
            &pipeline.path.display().to_string(),
            &scenario_only,
            &cell_dir.display().to_string(),
            "no run was made".into(),
        )
    });
    let mut cell = cell.with_variant(sweep, planned.max_steps);
    // The plan's names, so that --resume finds the cell again.
    cell.agent = pipeline.name.clone();
    cell.pipeline_file = pipeline.path.display().to_string();
    cell.scenario_file = scenario.display().to_string();
    say(
        bar,
        format!(
            "        {} on {sname}: SR {:.0} % ({}/{}){}, anomalies reacquired {}/{}",
            pipeline.name,
            100.0 * cell.success_rate,
            cell.successes,
            cell.episodes_run,
            if runs > 1 {
                format!(
                    " over {} runs, {:.0} ± {:.0} %",
                    cell.per_run.len(),
                    100.0 * cell.sr_mean,
                    100.0 * cell.sr_sd.unwrap_or(0.0)
                )
            } else {
                String::new()
            },
            cell.reacquired,
            cell.anomalies
        ),
    );
    CellOutcome {
        cell,
        interrupted,
        unwritten,
    }
}

/// `KEY=VALUE` with a TOML value; a bare word that is no TOML value is taken as a string.
fn parse_train_setting(kv: &str) -> Result<(String, toml::Value), String> {
    parse_setting(kv, false)
}

/// As [`parse_train_setting`]; with `dotted`, KEY may name a nested table's key
/// (`rule_one.route`).
fn parse_setting(kv: &str, dotted: bool) -> Result<(String, toml::Value), String> {
    let (key, value) = kv
        .split_once('=')
        .ok_or_else(|| "expected KEY=VALUE".to_string())?;
    let key = key.trim();
    let name_char = |c: char| c.is_ascii_alphanumeric() || c == '_' || (dotted && c == '.');
    if key.is_empty()
        || !key.chars().all(name_char)
        || key.starts_with('.')
        || key.ends_with('.')
        || key.contains("..")
    {
        return Err(format!("`{key}` is not a setting name"));
    }
    let parsed: Result<toml::Table, _> = toml::from_str(&format!("v = {}", value.trim()));
    let value = match parsed.ok().and_then(|mut t| t.remove("v")) {
        Some(v) => v,
        None => toml::Value::String(value.trim().to_string()),
    };
    Ok((key.to_string(), value))
}

fn cmd_train(args: TrainArgs) -> ExitCode {
    let mut pipeline = match Pipeline::load(&args.pipeline) {
        Ok(p) => p,
        Err(e) => return bad_input(e),
    };
    if let Err(code) = check_scenarios_and_episodes(&args.scenarios, args.episodes) {
        return code;
    }
    if let Some(r) = &args.resume {
        if !r.is_file() {
            return bad_input(format!("{}: weights file not found", r.display()));
        }
    }
    let mut settings = Vec::with_capacity(args.train_set.len());
    for kv in &args.train_set {
        match parse_train_setting(kv) {
            Ok(setting) => settings.push(setting),
            Err(e) => return bad_input(format!("--train-set {kv}: {e}")),
        }
    }
    let domain = match choose_domain(args.domain.as_deref(), "train") {
        Ok(d) => d,
        Err(code) => return code,
    };
    let run_dir = args
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&format!("train-{}", pipeline.name)));
    if let Err(e) = std::fs::create_dir_all(run_dir.join("training")) {
        return bad_input(format!("{}: {e}", run_dir.display()));
    }
    let training_dir = run_dir
        .join("training")
        .canonicalize()
        .unwrap_or_else(|_| run_dir.join("training"));
    // Guided exploration reads the simulator's reference action (docs/policy.md); only
    // training asks the simulator to compute it.
    if let Some(sim) = pipeline
        .stages
        .iter_mut()
        .find(|s| s.role == shared_types::StageId::Simulator)
    {
        sim.config
            .insert("reference_actions".into(), toml::Value::Boolean(true));
    }
    let Some(policy) = pipeline
        .stages
        .iter_mut()
        .find(|s| s.role == shared_types::StageId::Policy)
    else {
        return bad_input("the pipeline has no policy stage");
    };
    policy
        .config
        .insert("mode".into(), toml::Value::String("train".into()));
    policy.config.insert(
        "out_dir".into(),
        toml::Value::String(training_dir.display().to_string()),
    );
    match &args.resume {
        Some(r) => {
            let abs = r.canonicalize().unwrap_or_else(|_| r.clone());
            policy.config.insert(
                "weights".into(),
                toml::Value::String(abs.display().to_string()),
            );
        }
        None => {
            policy.config.remove("weights");
        }
    }
    let mut train = policy
        .config
        .get("train")
        .and_then(|v| v.as_table().cloned())
        .unwrap_or_default();
    if args.store_all {
        train.insert("store_all".into(), toml::Value::Boolean(true));
    }
    for (k, v) in settings {
        train.insert(k, v);
    }
    if !train.is_empty() {
        policy
            .config
            .insert("train".into(), toml::Value::Table(train));
    }
    let name = pipeline.name.clone();
    let opts = RunOptions {
        scenarios: args.scenarios.clone(),
        episodes: args.episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        lockstep_timeout_ms: 2000,
        startup_timeout: Duration::from_secs(30),
        episode_timeout: Duration::from_secs(1200),
        stop_grace: Duration::from_millis(5000),
        progress: !args.quiet,
        ..RunOptions::new(
            pipeline,
            args.scenarios[0].clone(),
            TimeMode::Lockstep,
            domain,
            run_dir.clone(),
        )
    };
    let summary = match run(&opts) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    let json = serde_json::to_string_pretty(&summary).unwrap_or_default();
    let summary_written = write_all(vec![(run_dir.join("summary.json"), json)], None, "");
    let csv = std::fs::read_to_string(training_dir.join("training.csv")).unwrap_or_default();
    let curve = cel_orchestrator::train::read_curve(&csv);
    let mut svg_written = true;
    match cel_orchestrator::train::curve_svg(&curve, &format!("Training {name}")) {
        Ok(svg) => {
            if let Err(e) = std::fs::write(training_dir.join("training.svg"), svg) {
                eprintln!("cel: cannot write training.svg: {e}");
                svg_written = false;
            }
        }
        Err(e) => {
            eprintln!("cel: training.svg: {e}");
            svg_written = false;
        }
    }
    let steps_per_s = if summary.wall_s > 0.0 {
        summary.frames as f64 / summary.wall_s
    } else {
        0.0
    };
    print!("{}", render_summary(&summary));
    println!(
        "  training: {} episodes, {} environment steps in {:.0} s ({:.0} steps/s); final average episode reward {}",
        curve.len(),
        summary.frames,
        summary.wall_s,
        steps_per_s,
        curve.last().map(|p| format!("{:.3}", p.average)).unwrap_or_else(|| "n/a".into())
    );
    println!(
        "  weights: {}   curve: {} and training.svg",
        training_dir.join("policy.celq").display(),
        training_dir.join("training.csv").display()
    );
    if !summary_written || !svg_written {
        return ExitCode::from(code::RUN_FAILED);
    }
    summary_exit_code(&summary)
}

/// A name for paths: ASCII letters and digits in lower case, everything else '-', none at the
/// ends (`CEL(Rules)` -> `cel-rules`).
fn slug(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    s.trim_matches('-').to_string()
}

fn default_run_dir(pipeline: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let slug = slug(pipeline);
    Path::new("runs").join(format!(
        "{}-{}-{}",
        utc_stamp(secs),
        slug.trim_matches('-'),
        std::process::id()
    ))
}

/// YYYYMMDD-HHMMSS in UTC, without a date crate.
fn utc_stamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

fn cmd_status(domain: &str, json: bool) -> ExitCode {
    let domain = match parse_domain(domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    let (nodes, services) = match status::collect(&domain) {
        Ok(v) => v,
        Err(e) => {
            eprintln!("cel: {e}");
            return ExitCode::from(code::RUN_FAILED);
        }
    };
    if json {
        let v =
            serde_json::json!({ "domain": domain.as_str(), "nodes": nodes, "services": services });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
        return ExitCode::from(code::OK);
    }
    if nodes.is_empty() && services.is_empty() {
        println!("domain '{domain}': no stages and no services");
        return ExitCode::from(code::OK);
    }
    println!(
        "domain '{domain}': {} nodes, {} services",
        nodes.len(),
        services.len()
    );
    println!("  {:<16} {:>8}  {:<6}  executable", "node", "pid", "state");
    for n in &nodes {
        println!(
            "  {:<16} {:>8}  {:<6}  {}",
            n.name,
            n.pid.map(|p| p.to_string()).unwrap_or_else(|| "?".into()),
            n.state,
            n.executable
        );
    }
    println!(
        "  {:<28} {:<18} {:<24} {:>8} {:>6}",
        "service", "pattern", "type", "bytes", "nodes"
    );
    for s in &services {
        println!(
            "  {:<28} {:<18} {:<24} {:>8} {:>6}",
            s.name,
            s.pattern,
            s.payload_type,
            if s.payload_size > 0 {
                s.payload_size.to_string()
            } else {
                String::new()
            },
            s.nodes.map(|n| n.to_string()).unwrap_or_default()
        );
    }
    ExitCode::from(code::OK)
}

fn cmd_clean(domain: &str) -> ExitCode {
    let domain = match parse_domain(domain) {
        Ok(d) => d,
        Err(code) => return code,
    };
    let config = match domain.iceoryx_config() {
        Ok(c) => c,
        Err(e) => return bad_input(e),
    };
    let (alive, _, _) = cleanup::node_counts(&config);
    if alive > 0 {
        eprintln!("cel: domain '{domain}' has {alive} live nodes; stop them first (cel status --domain {domain})");
        return ExitCode::from(code::RUN_FAILED);
    }
    let report = cleanup::clean_domain(&domain, &config);
    println!(
        "domain '{domain}': removed {} dead nodes and {} files",
        report.dead_nodes, report.files
    );
    ExitCode::from(code::OK)
}
