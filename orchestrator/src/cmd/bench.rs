//! `cel bench`: the pipeline in realtime on constrained CPUs, and its latency report.

use super::{
    bad_input, choose_domain, code, default_run_dir, load_pipeline, run_failed, summary_exit_code,
    write_run_report,
};
use crate::bench::{self, BenchReport};
use crate::run::{run, RecordSpec, RunOptions, TimeMode};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args)]
pub struct BenchArgs {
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
    #[command(flatten)]
    report: super::ReportArgs,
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
    /// domain sockets, every message serialised and copied: the baseline; docs/benchmarks.md,
    /// "The whole pipeline over sockets").
    #[arg(long, default_value = "iceoryx2", value_name = "iceoryx2|uds")]
    transport: shared_types::Transport,
    /// Pin each stage to one CPU, in data-flow order round robin over the bench's CPUs
    /// (`--cpus`, default all this process may use), overriding the pipeline file's `cpus`:
    /// on two CPUs the simulator, memory and policy on the first, perception and cognition on
    /// the second, so every hop but policy -> simulator crosses to a core where its receiver
    /// polls alone (docs/benchmarks.md, "Stages pinned to cores").
    #[arg(long)]
    pin_stages: bool,
}

/// `cel bench`.
pub fn command(args: BenchArgs) -> ExitCode {
    if let Some(files) = &args.compare {
        return compare(files);
    }
    match bench_run(&args) {
        Ok(code) | Err(code) => code,
    }
}

/// `--compare A.json B.json`: two reports side by side.
fn compare(files: &[PathBuf]) -> ExitCode {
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
    ExitCode::SUCCESS
}

/// The bench itself: inputs checked, CPUs pinned and the quota joined, then the run and its
/// report.
fn bench_run(args: &BenchArgs) -> Result<ExitCode, ExitCode> {
    let mut pipeline = load_pipeline(&args.pipeline)?;
    if let Some(w) = args.wait {
        pipeline.set_wait(w);
    }
    if !args.scenario.is_file() {
        return Err(bad_input(format!(
            "{}: scenario file not found",
            args.scenario.display()
        )));
    }
    if args.frames == 0 {
        return Err(bad_input("--frames must be at least 1"));
    }
    let cpus = args
        .cpus
        .as_deref()
        .map(bench::parse_cpu_list)
        .transpose()
        .map_err(bad_input)?;
    if args.pin_stages {
        let set = match &cpus {
            Some(c) => c.clone(),
            None => bench::allowed_cpus().map_err(bad_input)?,
        };
        bench::pin_stages_round_robin(&mut pipeline, &set);
    }
    if let (Some(c), Some(list)) = (&cpus, args.cpus.as_deref()) {
        // A stage's own mask replaces the one it inherits: one outside the bench's CPUs
        // would escape the restriction the report states.
        for s in &pipeline.stages {
            if let Some(own) = s
                .cpus
                .as_ref()
                .filter(|own| own.iter().any(|x| !c.contains(x)))
            {
                return Err(bad_input(format!(
                    "{}: stages.{}.cpus = \"{}\" is outside --cpus {list}",
                    args.pipeline.display(),
                    s.role.name(),
                    bench::cpu_list_text(own)
                )));
            }
        }
        bench::pin_to_cpus(c, list).map_err(bad_input)?;
    }
    let group = args
        .cpu_quota
        .map(bench::QuotaGroup::join)
        .transpose()
        .map_err(bad_input)?;
    let domain =
        choose_domain(args.report.domain.as_deref(), "bench")?.with_transport(args.transport);
    let run_dir = args
        .report
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir("bench"));
    let wait = bench::describe_wait(&pipeline);
    let stage_cpus = bench::describe_stage_cpus(&pipeline);
    let opts = RunOptions {
        episodes: 1000,
        seed: args.seed,
        stop_after_frames: Some(args.frames),
        record: args.record.clone().map(RecordSpec::bench),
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
    let summary = result.map_err(run_failed)?;
    let mut report = BenchReport::from_summary(&summary, cpus, args.cpu_quota);
    report.wait = wait;
    report.stage_cpus = stage_cpus;
    report.transport = args.transport.to_string();
    if !write_report(&report, &summary, &run_dir, args) {
        return Ok(ExitCode::from(code::RUN_FAILED));
    }
    Ok(summary_exit_code(&summary))
}

/// Prints the report and writes it (bench.json, bench.md, the histogram, summary.json, and
/// `--json`); whether every file was written.
fn write_report(
    report: &BenchReport,
    summary: &crate::run::RunSummary,
    run_dir: &std::path::Path,
    args: &BenchArgs,
) -> bool {
    let json = serde_json::to_string_pretty(report).unwrap_or_default();
    let written = write_run_report(
        run_dir,
        "bench",
        (json, report.render_markdown()),
        vec![(run_dir.join("bench-histogram.svg"), report.histogram_svg())],
        summary,
        args.report.json.as_deref(),
    );
    println!(
        "\nreport: {} (and bench.json, bench-histogram.svg)",
        run_dir.join("bench.md").display()
    );
    written
}
