//! `cel chaos`: faults sent to the stages of a live realtime run, and the report of what the
//! supervisor made of each (docs/faults.md).
//!
//! The injector runs beside the supervisor in the same process. It finds a stage's current
//! process among the supervisor's children by its command line (`--domain D --config
//! <run>/config/<stage>.toml`), sends it SIGKILL or SIGSTOP, and records when (CLOCK_MONOTONIC).
//! After the run, each fault is matched by pid to the supervisor's exit record of that process:
//! the time to detect is the exit's time minus the fault's, the time to recover is the time
//! from the exit to the replacement's ready heartbeat.

use crate::run::{FrameControl, RunSummary};
use shared_types::StageId;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// A signal `cel chaos` sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultSignal {
    /// SIGKILL: the process dies at once.
    Kill,
    /// SIGSTOP: the process hangs (the supervisor must notice by its heartbeat).
    Stop,
}

impl FaultSignal {
    pub fn parse(s: &str) -> Option<FaultSignal> {
        match s.trim() {
            "kill" => Some(FaultSignal::Kill),
            "stop" => Some(FaultSignal::Stop),
            _ => None,
        }
    }
    fn raw(self) -> libc::c_int {
        match self {
            FaultSignal::Kill => libc::SIGKILL,
            FaultSignal::Stop => libc::SIGSTOP,
        }
    }
}

/// What to inject.
#[derive(Debug, Clone)]
pub struct ChaosPlan {
    /// Stages to hit, in turn (`--kill`), or drawn at random from all five (`--random`).
    pub targets: Vec<StageId>,
    pub random: bool,
    /// How many faults at most.
    pub count: usize,
    pub every: Duration,
    /// The first fault comes after this (the stages must be up).
    pub first_after: Duration,
    /// A process is hit only once it has lived this long (it is ready by then).
    pub settle: Duration,
    pub signals: Vec<FaultSignal>,
    pub seed: u64,
}

/// One fault sent.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Fault {
    pub stage: String,
    pub signal: FaultSignal,
    pub pid: u32,
    /// CLOCK_MONOTONIC ns when it was sent.
    pub sent_ns: u64,
}

/// The pid of `role`'s current process among this process's children in `domain`.
pub fn stage_pid(domain: &str, role: StageId) -> Option<u32> {
    let me = std::process::id();
    let config_tail = format!("/config/{}.toml", role.name());
    children_of(me).into_iter().find(|&pid| {
        let Ok(raw) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            return false;
        };
        let args: Vec<&[u8]> = raw.split(|b| *b == 0).collect();
        let has = |flag: &str, pred: &dyn Fn(&str) -> bool| {
            args.windows(2)
                .any(|w| w[0] == flag.as_bytes() && pred(&String::from_utf8_lossy(w[1])))
        };
        has("--domain", &|d| d == domain)
            && has("--config", &|c| c.ends_with(&config_tail))
            && !is_zombie(pid)
    })
}

/// How long process `pid` has been running (from /proc: its start time against the uptime).
fn process_age(pid: u32) -> Option<Duration> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &stat[stat.rfind(')')? + 1..];
    // Fields after the command: state is field 3, starttime field 22.
    let start_ticks: f64 = after.split_whitespace().nth(19)?.parse().ok()?;
    let uptime: f64 = std::fs::read_to_string("/proc/uptime")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    Some(Duration::from_secs_f64(
        (uptime - start_ticks / hz).max(0.0),
    ))
}

fn is_zombie(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            s.rfind(')')
                .and_then(|i| s[i + 1..].split_whitespace().next().map(|x| x == "Z"))
        })
        .unwrap_or(true)
}

/// The direct children of a process (every thread's).
pub fn children_of(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
        for t in tasks.flatten() {
            if let Ok(text) = std::fs::read_to_string(t.path().join("children")) {
                out.extend(
                    text.split_whitespace()
                        .filter_map(|s| s.parse::<u32>().ok()),
                );
            }
        }
    }
    out
}

/// Processes anywhere on the machine still running with `--domain <domain>`: orphans once the
/// run is over.
pub fn processes_in_domain(domain: &str) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|&pid| pid != std::process::id() && !is_zombie(pid))
        .filter(|&pid| {
            std::fs::read(format!("/proc/{pid}/cmdline")).is_ok_and(|raw| {
                let args: Vec<&[u8]> = raw.split(|b| *b == 0).collect();
                args.windows(2)
                    .any(|w| w[0] == b"--domain" && w[1] == domain.as_bytes())
            })
        })
        .collect()
}

/// Sends the plan's faults until `count` are sent or `done` is set. Runs on its own thread
/// beside `run()`.
pub fn inject(domain: &str, plan: &ChaosPlan, done: &AtomicBool, faults: &Mutex<Vec<Fault>>) {
    let mut rng = shared_types::rng::SplitMix64::new(plan.seed);
    let wait = |d: Duration| {
        let until = std::time::Instant::now() + d;
        while std::time::Instant::now() < until {
            if done.load(Ordering::SeqCst) {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        true
    };
    if !wait(plan.first_after) {
        return;
    }
    let mut hit: Vec<u32> = Vec::new();
    for k in 0..plan.count {
        let role = if plan.random || plan.targets.is_empty() {
            StageId::PIPELINE[rng.below(StageId::PIPELINE.len())]
        } else {
            plan.targets[k % plan.targets.len()]
        };
        let signal = if plan.signals.len() > 1 {
            plan.signals[rng.below(plan.signals.len())]
        } else {
            plan.signals.first().copied().unwrap_or(FaultSignal::Kill)
        };
        // The stage may be down from the last fault: wait (up to 20 s) for a process not hit
        // before that has lived `settle` (a fault on a stage still starting up tests the
        // startup timeout, not recovery).
        let mut pid = None;
        for _ in 0..2000 {
            pid = stage_pid(domain, role)
                .filter(|p| !hit.contains(p) && process_age(*p).is_some_and(|a| a >= plan.settle));
            if pid.is_some() || done.load(Ordering::SeqCst) {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let Some(pid) = pid else { break };
        hit.push(pid);
        let sent_ns = shared_types::monotonic_ns();
        // SAFETY: kill(2) on a pid of our own child with a valid signal number.
        let ok = unsafe { libc::kill(pid as libc::pid_t, signal.raw()) } == 0;
        if ok {
            if let Ok(mut f) = faults.lock() {
                f.push(Fault {
                    stage: role.name().to_string(),
                    signal,
                    pid,
                    sent_ns,
                });
            }
        }
        if k + 1 < plan.count && !wait(plan.every) {
            break;
        }
    }
}

/// What became of one fault.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FaultOutcome {
    pub stage: String,
    pub signal: FaultSignal,
    pub pid: u32,
    /// Seconds into the run.
    pub at_s: f64,
    /// Fault to the supervisor seeing the process gone (an exit; a stopped process is killed
    /// when its heartbeat times out), ms.
    pub detect_ms: Option<f64>,
    /// The exit to the replacement's ready heartbeat, ms.
    pub ready_ms: Option<f64>,
    /// The exit to the replacement's first output, ms.
    pub first_output_ms: Option<f64>,
    /// The fault to the first applied action of a frame captured after it, ms: how long the
    /// UAV flew without control (it holds).
    pub control_back_ms: Option<f64>,
    /// Frame periods from the fault to the first frame captured after it whose action was
    /// applied: the frames the fault cost (a killed simulator's included, when none were
    /// captured).
    pub frames_lost: Option<u64>,
    /// The episode in flight when the fault came, and how it ended.
    pub episode: Option<u32>,
    pub episode_outcome: Option<String>,
    /// The supervisor's reason for the exit.
    pub reason: Option<String>,
    pub recovered: bool,
}

/// The frame period of a run: the median gap between consecutive frames of an episode.
fn frame_period_ns(frames: &[FrameControl]) -> Option<u64> {
    let mut gaps: Vec<u64> = frames
        .windows(2)
        .filter(|w| w[0].episode == w[1].episode && w[1].frame == w[0].frame + 1)
        .map(|w| w[1].capture_ns.saturating_sub(w[0].capture_ns))
        .collect();
    if gaps.is_empty() {
        return None;
    }
    gaps.sort_unstable();
    Some(gaps[gaps.len() / 2].max(1))
}

/// Capture time of every frame of a run, by (episode, frame).
type CaptureTimes = std::collections::HashMap<(u32, u64), u64>;

fn capture_times(frames: &[FrameControl]) -> CaptureTimes {
    frames
        .iter()
        .map(|f| ((f.episode, f.frame), f.capture_ns))
        .collect()
}

/// When control came back after a fault sent at `sent_ns`: the first truth that reports an
/// applied action for a frame captured at or after `sent_ns`. Returns (that truth's capture
/// time, that frame's capture time).
fn control_back(
    frames: &[FrameControl],
    captured: &CaptureTimes,
    sent_ns: u64,
) -> Option<(u64, u64)> {
    frames
        .iter()
        .filter(|f| f.capture_ns >= sent_ns)
        .find_map(|f| {
            let acted = *captured.get(&(f.episode, f.applied_for?))?;
            (acted >= sent_ns).then_some((f.capture_ns, acted))
        })
}

/// The episode in flight at `at_ns`: that of the last frame captured before it, or the
/// first after.
fn episode_at(frames: &[FrameControl], at_ns: u64) -> Option<u32> {
    frames
        .iter()
        .rev()
        .find(|f| f.capture_ns <= at_ns)
        .or_else(|| frames.first())
        .map(|f| f.episode)
}

/// The `cel chaos` report.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ChaosReport {
    pub pipeline: String,
    pub scenario: String,
    pub faults: Vec<FaultOutcome>,
    pub faults_sent: usize,
    pub recovered: usize,
    pub detect_ms_p50: Option<f64>,
    pub detect_ms_p99: Option<f64>,
    pub ready_ms_p50: Option<f64>,
    pub ready_ms_p99: Option<f64>,
    /// Detection by signal: a kill is seen as an exit, a stop by the input deadline or the
    /// heartbeat.
    pub kill_detect_ms_p99: Option<f64>,
    pub stop_detect_ms_p99: Option<f64>,
    pub first_output_ms_p50: Option<f64>,
    pub first_output_ms_p99: Option<f64>,
    pub frames_lost_p50: Option<f64>,
    pub frames_lost_p99: Option<f64>,
    /// The run ended on its own terms (no stage gave up, not interrupted).
    pub run_completed: bool,
    pub run_failure: Option<String>,
    pub episodes: usize,
    /// Episodes that ended because the simulator was killed (failed by fault, not by the
    /// agent).
    pub episodes_failed_by_fault: usize,
    pub frames: u64,
    /// Frames without an action in time (the UAV held), over the whole run.
    pub deadline_misses: u64,
    /// Actions the simulator refused as not for the latest frame: stale actions are never
    /// applied.
    pub stale_actions_refused: u64,
    pub leaked_files: usize,
    pub orphan_processes: usize,
    /// Stage exits that no fault caused while the run went on (a false hang verdict, a crash
    /// of its own), by "stage: reason".
    pub unplanned_exits: Vec<String>,
    pub run_dir: String,
}

fn quantile(mut v: Vec<f64>, q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    Some(v[rank - 1])
}

/// What became of fault `f`: its detection, the replacement's readiness and first output,
/// control back and the frames lost, the episode it hit and how that ended.
fn fault_outcome(
    summary: &RunSummary,
    f: &Fault,
    period: Option<u64>,
    captured: &CaptureTimes,
    run_started_ns: u64,
) -> FaultOutcome {
    let exit = summary
        .stages
        .iter()
        .filter(|s| s.stage == f.stage)
        .flat_map(|s| s.exits.iter())
        .find(|e| e.pid == f.pid);
    let back = control_back(&summary.frame_control, captured, f.sent_ns);
    let episode = episode_at(&summary.frame_control, f.sent_ns);
    FaultOutcome {
        stage: f.stage.clone(),
        signal: f.signal,
        pid: f.pid,
        at_s: f.sent_ns.saturating_sub(run_started_ns) as f64 / 1e9,
        detect_ms: exit.map(|e| e.at_ns.saturating_sub(f.sent_ns) as f64 / 1e6),
        ready_ms: exit.and_then(|e| e.ready_again_ms),
        first_output_ms: exit.and_then(|e| e.first_output_ms),
        control_back_ms: back.map(|(applied, _)| applied.saturating_sub(f.sent_ns) as f64 / 1e6),
        frames_lost: back
            .zip(period)
            .map(|((_, acted), p)| acted.saturating_sub(f.sent_ns) / p),
        episode,
        episode_outcome: episode.and_then(|e| {
            summary
                .episode_results
                .iter()
                .find(|r| r.episode == e)
                .map(|r| r.status.clone())
        }),
        reason: exit.map(|e| e.reason.clone()),
        recovered: exit.is_some_and(|e| e.ready_again_ms.is_some()),
    }
}

impl ChaosReport {
    pub fn new(
        summary: &RunSummary,
        faults: &[Fault],
        run_started_ns: u64,
        orphans: usize,
    ) -> ChaosReport {
        let period = frame_period_ns(&summary.frame_control);
        let captured = capture_times(&summary.frame_control);
        let outcomes: Vec<FaultOutcome> = faults
            .iter()
            .map(|f| fault_outcome(summary, f, period, &captured, run_started_ns))
            .collect();
        let detect: Vec<f64> = outcomes.iter().filter_map(|o| o.detect_ms).collect();
        let ready: Vec<f64> = outcomes.iter().filter_map(|o| o.ready_ms).collect();
        let first_output: Vec<f64> = outcomes.iter().filter_map(|o| o.first_output_ms).collect();
        let lost: Vec<f64> = outcomes
            .iter()
            .filter_map(|o| o.frames_lost.map(|n| n as f64))
            .collect();
        let by_signal = |signal: FaultSignal| -> Vec<f64> {
            outcomes
                .iter()
                .filter(|o| o.signal == signal)
                .filter_map(|o| o.detect_ms)
                .collect()
        };
        ChaosReport {
            pipeline: summary.pipeline.clone(),
            scenario: summary.scenario.clone(),
            faults_sent: outcomes.len(),
            recovered: outcomes.iter().filter(|o| o.recovered).count(),
            detect_ms_p50: quantile(detect.clone(), 0.5),
            detect_ms_p99: quantile(detect, 0.99),
            ready_ms_p50: quantile(ready.clone(), 0.5),
            ready_ms_p99: quantile(ready, 0.99),
            kill_detect_ms_p99: quantile(by_signal(FaultSignal::Kill), 0.99),
            stop_detect_ms_p99: quantile(by_signal(FaultSignal::Stop), 0.99),
            first_output_ms_p50: quantile(first_output.clone(), 0.5),
            first_output_ms_p99: quantile(first_output, 0.99),
            frames_lost_p50: quantile(lost.clone(), 0.5),
            frames_lost_p99: quantile(lost, 0.99),
            faults: outcomes,
            run_completed: summary.failure.is_none() && !summary.interrupted,
            run_failure: summary.failure.clone(),
            episodes: summary.episodes,
            episodes_failed_by_fault: summary
                .episode_results
                .iter()
                .filter(|e| e.status.contains("simulator ended"))
                .count(),
            frames: summary.frames,
            deadline_misses: summary.deadline_misses,
            stale_actions_refused: summary.rejected_actions,
            leaked_files: summary.cleanup.files_left,
            unplanned_exits: summary
                .stages
                .iter()
                .flat_map(|s| s.exits.iter().map(move |e| (s.stage.as_str(), e)))
                .filter(|(_, e)| e.reason != "exited" && !faults.iter().any(|f| f.pid == e.pid))
                .map(|(stage, e)| format!("{stage}: {}", e.reason))
                .collect(),
            orphan_processes: orphans,
            run_dir: summary.run_dir.clone(),
        }
    }

    /// Every fault recovered, the run completed, nothing leaked, no orphan.
    pub fn all_recovered(&self) -> bool {
        self.recovered == self.faults_sent
            && self.unplanned_exits.is_empty()
            && self.run_completed
            && self.leaked_files == 0
            && self.orphan_processes == 0
    }

    pub fn render_markdown(&self) -> String {
        let mut out = String::new();
        let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.0}"));
        let _ = writeln!(
            out,
            "# cel chaos: {} on {}\n\n| # | at (s) | stage | signal | detected after (ms) | ready again after (ms) | first output after (ms) | control back after (ms) | frames lost | episode | supervisor's reason |\n|---:|---:|---|---|---:|---:|---:|---:|---:|---|---|",
            self.pipeline, self.scenario
        );
        for (i, o) in self.faults.iter().enumerate() {
            let _ = writeln!(
                out,
                "| {} | {:.1} | {} | {:?} | {} | {} | {} | {} | {} | {} | {} |",
                i + 1,
                o.at_s,
                o.stage,
                o.signal,
                f(o.detect_ms),
                f(o.ready_ms),
                f(o.first_output_ms),
                f(o.control_back_ms),
                o.frames_lost.map_or("-".to_string(), |n| n.to_string()),
                match (o.episode, &o.episode_outcome) {
                    (Some(e), Some(r)) => format!("{e}: {r}"),
                    (Some(e), None) => e.to_string(),
                    _ => "-".to_string(),
                },
                o.reason.as_deref().unwrap_or("not seen")
            );
        }
        let _ = writeln!(
            out,
            "\nFaults {}, recovered {}; detection p50 {} ms, p99 {} ms (kill p99 {} ms, stop p99 {} ms); ready again p50 {} ms, p99 {} ms; first output p50 {} ms, p99 {} ms; frames lost per fault p50 {}, p99 {}.\nRun completed: {}{}; episodes {} ({} ended by a simulator fault); frames {}, deadline misses {} ({:.1} per fault); stale actions refused {}, applied 0 (the simulator applies only the latest frame's action); leaked files {}; orphan processes {}; exits no fault caused: {}.",
            self.faults_sent,
            self.recovered,
            f(self.detect_ms_p50),
            f(self.detect_ms_p99),
            f(self.kill_detect_ms_p99),
            f(self.stop_detect_ms_p99),
            f(self.ready_ms_p50),
            f(self.ready_ms_p99),
            f(self.first_output_ms_p50),
            f(self.first_output_ms_p99),
            f(self.frames_lost_p50),
            f(self.frames_lost_p99),
            if self.run_completed { "yes" } else { "no" },
            self.run_failure
                .as_ref()
                .map(|e| format!(" ({e})"))
                .unwrap_or_default(),
            self.episodes,
            self.episodes_failed_by_fault,
            self.frames,
            self.deadline_misses,
            self.deadline_misses as f64 / self.faults_sent.max(1) as f64,
            self.stale_actions_refused,
            self.leaked_files,
            self.orphan_processes,
            if self.unplanned_exits.is_empty() {
                "none".to_string()
            } else {
                self.unplanned_exits.join("; ")
            }
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signals_parse_by_name() {
        assert_eq!(FaultSignal::parse("kill"), Some(FaultSignal::Kill));
        assert_eq!(FaultSignal::parse(" stop"), Some(FaultSignal::Stop));
        assert_eq!(FaultSignal::parse("term"), None);
    }

    #[test]
    fn quantiles_use_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(v.clone(), 0.5), Some(50.0));
        assert_eq!(quantile(v, 0.99), Some(99.0));
        assert_eq!(quantile(Vec::new(), 0.5), None);
    }
}
