//! What a run reports: the summary `cel run` prints and writes as JSON.

use super::{RunOptions, TimeMode};
use crate::metrics::{mean_sd, percentiles, stage_name, EpisodeResult, LatencyStats, Percentiles};
use crate::supervisor::Supervisor;
use shared_types::StageId;

/// Per-stage lines of the summary.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageSummary {
    pub stage: String,
    pub command: String,
    pub starts: u32,
    pub restarts: u32,
    pub cpu_seconds: f64,
    /// CPU time over the run's wall time, in % of one core.
    pub cpu_percent: f64,
    pub latency_us: Percentiles,
    pub exits: Vec<crate::supervisor::ExitRecord>,
    pub recovery_ms: Vec<f64>,
    pub gave_up: Option<String>,
    pub log: String,
    /// Inputs the stage skipped (latest wins: it processed a newer one instead).
    pub skipped: u64,
}

/// One hop's latency.
#[derive(Debug, Clone, serde::Serialize)]
pub struct HopSummary {
    pub from: String,
    pub to: String,
    pub latency_us: Percentiles,
}

/// Width of one bin of `RunSummary::e2e_histogram`, ms.
pub const E2E_BIN_MS: f64 = 0.25;
/// Bins of `RunSummary::e2e_histogram` (the last holds everything from 39.75 ms up).
pub const E2E_BINS: usize = 160;

/// The summary `cel run` prints and writes as JSON.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub pipeline: String,
    pub pipeline_file: String,
    pub scenario: String,
    pub mode: TimeMode,
    pub domain: String,
    pub run_id: u64,
    pub run_dir: String,
    pub episodes: usize,
    pub episodes_requested: u32,
    pub successes: usize,
    pub success_rate: f64,
    pub rpl_mean: Option<f64>,
    pub rpl_sd: Option<f64>,
    pub frames: u64,
    pub e2e_ms_p50: f64,
    pub e2e_ms_p99: f64,
    pub e2e_ms: Percentiles,
    /// End-to-end latency histogram: `E2E_BIN_MS`-wide bins from 0, the last one open.
    pub e2e_histogram: Vec<u64>,
    pub deadline_misses: u64,
    pub rejected_actions: u64,
    pub restarts: u32,
    pub wall_s: f64,
    pub interrupted: bool,
    /// Set when the run could not go on (a stage gave up, a contract mismatch, ...).
    pub failure: Option<String>,
    pub hops: Vec<HopSummary>,
    pub stages: Vec<StageSummary>,
    pub episode_results: Vec<EpisodeResult>,
    pub cleanup: CleanupSummary,
    /// Mode-switch timing medians (details in switches.json in the run directory).
    pub mode_switches: crate::switches::SwitchSummary,
    /// Frames in which the target was not tracked, by cause (`crate::lost`).
    pub lost_causes: crate::lost::LostCauses,
    /// The same, over the frames from the onset of an anomaly after which the target was never
    /// tracked again to the end of its episode.
    pub lost_causes_unrecovered: crate::lost::LostCauses,
    /// Every frame's capture time and whether its action was applied, in the order the frames
    /// came (`cel chaos` counts the frames each fault cost). Not in the JSON summary.
    #[serde(skip)]
    pub frame_control: Vec<FrameControl>,
    /// The MCAP recording, if the run made one: its path and the recorder's counts.
    pub recording: Option<RecordingSummary>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordingSummary {
    pub path: String,
    /// The recorder's counts (messages, bytes, images, images_skipped, images_capped,
    /// dropped), or null if it wrote none.
    pub stats: Option<serde_json::Value>,
    /// The recorder's CPU time over the run, and as a share of one core.
    pub cpu_seconds: Option<f64>,
    pub cpu_percent: Option<f64>,
}

/// One frame of a run, for the frames-lost count of `cel chaos`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameControl {
    /// CLOCK_MONOTONIC ns of the frame's capture.
    pub capture_ns: u64,
    pub episode: u32,
    pub frame: u64,
    /// The frame whose action this frame's truth reports applied, if one was.
    pub applied_for: Option<u64>,
}

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct CleanupSummary {
    pub killed_after_grace: usize,
    pub dead_nodes_removed: usize,
    pub files_removed: usize,
    pub files_left: usize,
}

#[allow(clippy::too_many_arguments)]
pub(super) fn summarize(
    opts: &RunOptions,
    run_id: u64,
    wall_s: f64,
    sup: &Supervisor,
    stats: &LatencyStats,
    results: Vec<EpisodeResult>,
    interrupted: bool,
    failure: Option<String>,
    cleanup: CleanupSummary,
) -> RunSummary {
    let successes = results.iter().filter(|r| r.success).count();
    let rpls: Vec<f64> = results.iter().filter_map(|r| r.rpl).collect();
    let (rpl_mean, rpl_sd) = mean_sd(&rpls);
    let e2e = percentiles(&stats.e2e_ns, 1e6);
    RunSummary {
        pipeline: opts.pipeline.name.clone(),
        pipeline_file: opts.pipeline.path.display().to_string(),
        scenario: opts.scenario.display().to_string(),
        mode: opts.mode,
        domain: opts.domain.to_string(),
        run_id,
        run_dir: opts.run_dir.display().to_string(),
        episodes: results.len(),
        episodes_requested: opts.episodes,
        successes,
        success_rate: if results.is_empty() {
            0.0
        } else {
            successes as f64 / results.len() as f64
        },
        rpl_mean,
        rpl_sd,
        frames: stats.applied + stats.missed + stats.rejected,
        e2e_ms_p50: e2e.p50,
        e2e_ms_p99: e2e.p99,
        e2e_ms: e2e,
        e2e_histogram: crate::metrics::histogram(&stats.e2e_ns, E2E_BIN_MS * 1e6, E2E_BINS),
        deadline_misses: stats.missed,
        rejected_actions: results.iter().map(|r| r.rejected_actions as u64).sum(),
        restarts: sup.stages.iter().map(|s| s.restarts).sum(),
        wall_s,
        interrupted,
        failure,
        hops: hop_summaries(stats),
        stages: stage_summaries(sup, stats, wall_s),
        episode_results: results,
        cleanup,
        mode_switches: Default::default(),
        lost_causes: Default::default(),
        lost_causes_unrecovered: Default::default(),
        frame_control: Vec::new(),
        recording: None,
    }
}

/// Every hop's latency, in data-flow order.
fn hop_summaries(stats: &LatencyStats) -> Vec<HopSummary> {
    let order = |id: u32| {
        StageId::from_u32(id)
            .and_then(|s| StageId::PIPELINE.iter().position(|p| *p == s))
            .unwrap_or(99)
    };
    let mut hops: Vec<_> = stats.hops.iter().collect();
    hops.sort_by_key(|((from, to), _)| (order(*from), order(*to)));
    hops.into_iter()
        .map(|((from, to), v)| HopSummary {
            from: stage_name(*from),
            to: stage_name(*to),
            latency_us: percentiles(v, 1e3),
        })
        .collect()
}

/// Every stage's starts, CPU, processing time, exits and recoveries.
fn stage_summaries(sup: &Supervisor, stats: &LatencyStats, wall_s: f64) -> Vec<StageSummary> {
    sup.stages
        .iter()
        .enumerate()
        .map(|(i, s)| StageSummary {
            stage: s.spec.role.name().to_string(),
            command: s.spec.command_text.clone(),
            starts: s.starts,
            restarts: s.restarts,
            cpu_seconds: sup.cpu_seconds(i),
            cpu_percent: if wall_s > 0.0 {
                100.0 * sup.cpu_seconds(i) / wall_s
            } else {
                0.0
            },
            latency_us: stats
                .stage_ns
                .get(&(s.spec.role as u32))
                .map(|v| percentiles(v, 1e3))
                .unwrap_or_default(),
            exits: s.exits.clone(),
            recovery_ms: s.recovery_ms(),
            gave_up: s.gave_up.clone(),
            log: s.log_path.display().to_string(),
            skipped: s.skipped_by_pid.values().sum(),
        })
        .collect()
}

/// The human-readable summary.
pub fn render_summary(s: &RunSummary) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "CEL run: {} on {} ({:?}, domain {})",
        s.pipeline, s.scenario, s.mode, s.domain
    );
    let _ = writeln!(
        out,
        "  episodes {} of {}   success rate {:.3}   RPL {}",
        s.episodes,
        s.episodes_requested,
        s.success_rate,
        match (s.rpl_mean, s.rpl_sd) {
            (Some(m), Some(sd)) => format!("{m:.2} ± {sd:.2}"),
            _ => "n/a (no successful episode)".into(),
        }
    );
    let _ = writeln!(
        out,
        "  frames {}   end-to-end latency p50 {:.3} ms  p99 {:.3} ms   deadline misses {}   rejected actions {}   restarts {}",
        s.frames, s.e2e_ms_p50, s.e2e_ms_p99, s.deadline_misses, s.rejected_actions, s.restarts
    );
    render_hops_and_stages(&mut out, s);
    render_anomalies(&mut out, s);
    if let Some(f) = &s.failure {
        let _ = writeln!(out, "  run failed: {f}");
    }
    if s.interrupted {
        let _ = writeln!(out, "  interrupted");
    }
    if let Some(r) = &s.recording {
        render_recording(&mut out, r);
    }
    let _ = writeln!(out, "  run directory: {}", s.run_dir);
    out
}

/// The summary's latency per hop and processing time, CPU and restarts per stage.
fn render_hops_and_stages(out: &mut String, s: &RunSummary) {
    use std::fmt::Write;
    if !s.hops.is_empty() {
        let _ = writeln!(out, "  per hop (p50 / p99 us):");
        for h in &s.hops {
            let _ = writeln!(
                out,
                "    {:>10} -> {:<10} {:>9.1} / {:>9.1}",
                h.from, h.to, h.latency_us.p50, h.latency_us.p99
            );
        }
    }
    let _ = writeln!(
        out,
        "  per stage (processing p50 us, CPU % of a core, restarts):"
    );
    for st in &s.stages {
        let _ = writeln!(
            out,
            "    {:<11} {:>9.1} us  {:>6.2} %  {}{}",
            st.stage,
            st.latency_us.p50,
            st.cpu_percent,
            st.restarts,
            st.gave_up
                .as_ref()
                .map(|g| format!("  FAILED: {g}"))
                .unwrap_or_default()
        );
    }
}

/// The summary's mode-switch timing and why the target was not tracked.
fn render_anomalies(out: &mut String, s: &RunSummary) {
    use std::fmt::Write;
    let m = &s.mode_switches;
    if m.anomalies > 0 {
        let f = |v: Option<f64>| v.map(|x| format!("{x:.0}")).unwrap_or_else(|| "-".into());
        let _ = writeln!(
            out,
            "  anomalies {} ({} began during anomaly handling; of the others: recognised {}, recovered {}): onset to recognition p50 {} frames ({} ms), to first rule action {} frames, to recovery {} frames ({} ms)",
            m.anomalies, m.already_in_anomaly_mode, m.recognised, m.recovered,
            f(m.recognition_frames_p50), f(m.recognition_ms_p50), f(m.first_rule_action_frames_p50),
            f(m.recovery_frames_p50), f(m.recovery_ms_p50)
        );
        let _ = writeln!(
            out,
            "  target tracked again (truth) after {} of {} anomalies",
            m.reacquired, m.anomalies
        );
    }
    if s.lost_causes.total() > 0 {
        let _ = writeln!(out, "  target not tracked: {}", s.lost_causes.shares());
        let _ = writeln!(
            out,
            "  after the anomalies never recovered: {}",
            s.lost_causes_unrecovered.shares()
        );
    }
}

/// The summary's line on the recording.
fn render_recording(out: &mut String, r: &RecordingSummary) {
    use std::fmt::Write;
    let n = |k: &str| {
        r.stats
            .as_ref()
            .and_then(|v| v.get(k))
            .and_then(|v| v.as_u64())
            .map_or("?".to_string(), |v| v.to_string())
    };
    let _ = writeln!(
        out,
        "  recording: {} ({} messages, {} images, {} images past the cap, {} samples missed; recorder CPU {})",
        r.path,
        n("messages"),
        n("images"),
        n("images_capped"),
        n("dropped"),
        r.cpu_percent
            .map_or("?".to_string(), |p| format!("{p:.1} % of a core"))
    );
}
