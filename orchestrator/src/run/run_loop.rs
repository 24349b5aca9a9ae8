//! The run as an object with named steps. [`RunLoop::start`] spawns the stages; every wake-up
//! of the wait set goes to [`RunLoop::on_wake`], which hands what came to `on_outputs`,
//! `on_decisions`, `on_heartbeats`, `on_truth` and `on_tick` in that order; [`RunLoop::stop`]
//! ends the stages and the recorder, and [`Stopped::finish`] cleans the domain and reports.

use super::logs::{lead_peak, RunLogs};
use super::ports::{Ports, Wakeups, Woke};
use super::recorder::{RecorderOutcome, RecorderProcess};
use super::summary::summarize;
use super::{
    CleanupSummary, FrameControl, RecordingSummary, RunError, RunOptions, RunSummary, TimeMode,
};
use crate::cleanup;
use crate::metrics::{EpisodeResult, LatencyStats};
use crate::supervisor::{StageEvent, Supervisor};
use crate::switches::SwitchLog;
use cel_stage::Wakeable;
use iceoryx2::config::Config;
use iceoryx2::waitset::{WaitSetRunError, WaitSetRunResult};
use shared_types::*;
use std::ops::ControlFlow::{self, Break, Continue};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Frames kept for `RunSummary::frame_control`: 18 hours at 30 fps, 40 bytes each.
const FRAME_CONTROL_CAP: usize = 2_000_000;

/// Set once any run of this process has seen SIGINT or SIGTERM: iceoryx2 reports a signal to
/// one wait set only, and `cel eval --jobs N` runs N at once, so every run checks this too and
/// all of them stop (within the 20 ms tick), not only the one that saw it.
static STOP_REQUESTED: AtomicBool = AtomicBool::new(false);

#[derive(Debug, Clone, Copy)]
enum Phase {
    WaitingForStages { since: Instant },
    Episode { index: u32, started: Instant },
    Done,
}

/// Episode `index`, starting now, or the end of the run past the last one.
fn next_episode(index: u32, total: u32) -> Phase {
    if index < total {
        Phase::Episode {
            index,
            started: Instant::now(),
        }
    } else {
        Phase::Done
    }
}

/// A run in progress: its stages, where it is, and what it has counted so far.
pub(super) struct RunLoop<'o, 'p> {
    opts: &'o RunOptions,
    ports: &'p Ports,
    run_id: u64,
    run_started: Instant,
    sup: Supervisor,
    recorder: Option<RecorderProcess>,
    logs: RunLogs,
    phase: Phase,
    last_cpu_sample: Instant,
    gathered: Gathered,
}

/// What a run has gathered for its summary, handed on whole from [`RunLoop`] to [`Stopped`]:
/// the frame records of the mode switches, the episodes' results, the latency statistics, why
/// the run failed, whether it was interrupted, and the frame-control samples.
#[derive(Default)]
struct Gathered {
    switch_log: SwitchLog,
    results: Vec<EpisodeResult>,
    stats: LatencyStats,
    failure: Option<String>,
    interrupted: bool,
    frame_control: Vec<FrameControl>,
}

/// What the stages' `[run]` section and their configuration's `${...}` placeholders say.
fn stage_settings(opts: &RunOptions, run_id: u64) -> (RunSection, Vec<(String, String)>) {
    let scenario = opts
        .scenario
        .canonicalize()
        .unwrap_or_else(|_| opts.scenario.clone());
    // Stages resolve relative paths in their configuration (weights, ...) against this.
    let pipeline_dir = opts
        .pipeline
        .path
        .canonicalize()
        .ok()
        .and_then(|p| p.parent().map(std::path::Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."));
    let run_section = RunSection {
        run_id: Some(run_id.to_string()),
        scenario: Some(scenario.clone()),
        mode: Some(format!("{:?}", opts.mode).to_lowercase()),
        seed: Some(opts.seed as i64),
        pipeline: Some(opts.pipeline.name.clone()),
        pipeline_dir: Some(pipeline_dir),
        scenarios: (opts.scenarios.len() > 1).then(|| {
            opts.scenarios
                .iter()
                .map(|p| p.canonicalize().unwrap_or_else(|_| p.clone()))
                .collect()
        }),
        wait: None,
        transport: Some(opts.domain.transport().to_string()),
        connect_timeout_ms: None,
    };
    let subs = vec![
        ("scenario".to_string(), scenario.display().to_string()),
        ("run_dir".to_string(), opts.run_dir.display().to_string()),
        ("domain".to_string(), opts.domain.to_string()),
    ];
    (run_section, subs)
}

impl<'o, 'p> RunLoop<'o, 'p> {
    /// Writes the stages' configurations, starts the recorder and spawns the stages; opens
    /// trajectory.csv and decisions.csv. The first episode starts once the stages are ready.
    pub(super) fn start(
        opts: &'o RunOptions,
        ports: &'p Ports,
        run_id: u64,
        run_started: Instant,
    ) -> Result<Self, RunError> {
        let (run_section, subs) = stage_settings(opts, run_id);
        let mut sup = Supervisor::new(
            &opts.pipeline.stages,
            opts.domain.as_str(),
            &opts.run_dir,
            &opts.log_level,
            &run_section,
            subs,
        )?;
        let recorder = match &opts.record {
            Some(spec) => Some(RecorderProcess::start(
                spec,
                &opts.domain,
                &opts.run_dir,
                &sup.stages,
            )?),
            None => None,
        };
        sup.startup_timeout = opts.timeouts.startup;
        sup.realtime = opts.mode == TimeMode::Realtime;
        sup.spawn_all()?;
        let logs = RunLogs::create(&opts.run_dir);
        let now = Instant::now();
        Ok(RunLoop {
            opts,
            ports,
            run_id,
            run_started,
            sup,
            recorder,
            logs,
            phase: Phase::WaitingForStages { since: now },
            last_cpu_sample: now,
            gathered: Gathered::default(),
        })
    }

    /// Takes wake-ups until the last episode has ended or the run cannot go on.
    pub(super) fn drive(&mut self, wakeups: &Wakeups) {
        while !matches!(self.phase, Phase::Done) {
            if self.on_wake(wakeups.wait()).is_break() {
                break;
            }
        }
    }

    /// One wake-up: a signal or a failed wait ends the run; then what came is taken in this
    /// order. `Break` ends the run.
    fn on_wake(&mut self, woke: Woke) -> ControlFlow<()> {
        self.on_wait_result(woke.result)?;
        self.on_outputs();
        if woke.decision {
            self.on_decisions();
        }
        // On every tick too: a lost wake-up must not starve the hang check of the heartbeats
        // already waiting in the queue (one eval run once declared all five stages hung at
        // once; docs/architecture.md).
        if woke.heartbeat || woke.tick {
            self.on_heartbeats();
        }
        if woke.truth {
            self.on_truth()?;
        }
        if woke.tick {
            self.on_tick()?;
        }
        Continue(())
    }

    fn on_wait_result(
        &mut self,
        waited: Result<WaitSetRunResult, WaitSetRunError>,
    ) -> ControlFlow<()> {
        let signalled = matches!(
            waited,
            Ok(WaitSetRunResult::TerminationRequest) | Ok(WaitSetRunResult::Interrupt)
        );
        if signalled {
            STOP_REQUESTED.store(true, Ordering::SeqCst);
        }
        if signalled || STOP_REQUESTED.load(Ordering::SeqCst) {
            self.gathered.interrupted = true;
            self.abort_episode("interrupted");
            return Break(());
        }
        if let Err(e) = waited {
            self.gathered.failure = Some(format!("wait set failed: {e:?}"));
            return Break(());
        }
        Continue(())
    }

    /// Who answered what (the input deadline).
    fn on_outputs(&mut self) {
        self.ports.report_outputs(self.run_id, &mut self.sup);
    }

    fn on_decisions(&mut self) {
        let ports = self.ports;
        let decisions = &ports.decisions;
        decisions.drain_events();
        let _ = decisions.take_all(|d| {
            if d.header.run_id == self.run_id {
                self.record_decision(&d);
            }
        });
    }

    fn record_decision(&mut self, d: &Decision) {
        let (episode, frame) = (d.header.episode, d.header.frame_id);
        self.sup.on_output(StageId::Cognition, episode, frame);
        self.gathered
            .switch_log
            .record_decision(episode, frame, d.mode, d.aem);
        let lead = lead_peak(d);
        self.gathered.switch_log.record_lead(episode, frame, lead);
        self.logs.decision(d, lead);
    }

    fn on_heartbeats(&mut self) {
        let ports = self.ports;
        let heartbeats = &ports.heartbeats;
        heartbeats.drain_events();
        let mut beats = Vec::new();
        let _ = heartbeats.take_all(|hb| beats.push(*hb));
        for hb in beats {
            if let Some(role) = self.sup.on_heartbeat(&hb) {
                if self.opts.progress {
                    eprintln!("cel: {} ready (pid {})", role.name(), hb.pid);
                }
            }
        }
    }

    /// This run's truths: counted and written; the episode's final truth ends it, and the
    /// frame budget (`cel bench`) can end the run.
    fn on_truth(&mut self) -> ControlFlow<()> {
        let ports = self.ports;
        let truth = &ports.truth;
        truth.drain_events();
        let mut finals = Vec::new();
        let _ = truth.take_all(|t| {
            if t.header.run_id == self.run_id && self.record_truth(&t) {
                finals.push(*t);
            }
        });
        let captured = self.captured();
        if let (Some(limit), Phase::Episode { .. }) = (self.opts.stop_after_frames, self.phase) {
            if captured >= limit && finals.is_empty() {
                self.end_episode_in_flight("frame budget reached");
                self.phase = Phase::Done;
                return Break(());
            }
        }
        match finals.first() {
            Some(t) => self.on_final_truth(t, captured),
            None => Continue(()),
        }
    }

    /// Accounts one truth of this run; says whether it is the final truth of the episode in
    /// flight.
    fn record_truth(&mut self, t: &Truth) -> bool {
        let (episode, frame) = (t.header.episode, t.header.frame_id);
        self.sup
            .on_truth(episode, frame, t.episode_status == episode_status::RUNNING);
        self.gathered.stats.record(t);
        let applied = t.last_action.outcome == action_outcome::APPLIED;
        if self.gathered.frame_control.len() < FRAME_CONTROL_CAP {
            self.gathered.frame_control.push(FrameControl {
                capture_ns: t.header.capture_ns,
                episode,
                frame,
                applied_for: applied.then_some(t.last_action.frame_id),
            });
        }
        self.gathered.switch_log.record_truth(
            episode,
            frame,
            t.header.capture_ns,
            crate::lost::TruthView {
                tracking: t.tracking != 0,
                anomaly: t.anomaly_truth as u8,
                in_image: t.in_image != 0,
                block: (t.block_x >= 0 && t.block_y >= 0).then_some((t.block_x, t.block_y)),
                distractors_in_view: t.distractors_in_view,
            },
        );
        if applied {
            self.gathered.switch_log.record_applied(
                episode,
                t.last_action.frame_id,
                t.last_action.source,
            );
        }
        self.logs.truth(t);
        matches!(self.phase, Phase::Episode { index, .. } if index == episode)
            && t.episode_status != episode_status::RUNNING
    }

    /// The episode in flight ended with truth `t`: its result, then the next episode (or the
    /// end, past the last one or the frame budget).
    fn on_final_truth(&mut self, t: &Truth, captured: u64) -> ControlFlow<()> {
        let Phase::Episode { index, started } = self.phase else {
            return Continue(());
        };
        let result = EpisodeResult::from_final_truth(
            t,
            self.opts.seed_of(index),
            started.elapsed().as_secs_f64(),
        );
        if self.opts.progress {
            self.print_progress(index, &result);
        }
        self.gathered.results.push(result);
        if let Some(hook) = &self.opts.on_episode {
            (hook.0)();
        }
        if self
            .opts
            .stop_after_frames
            .is_some_and(|limit| captured >= limit)
        {
            self.phase = Phase::Done;
            return Continue(());
        }
        self.begin_episode(index + 1)
    }

    fn print_progress(&self, index: u32, result: &EpisodeResult) {
        eprintln!(
            "cel: episode {}/{}: {}, {} steps{} ({:.1} s; {:.0} steps/s overall)",
            index + 1,
            self.opts.episodes,
            result.status,
            result.steps,
            result
                .rpl
                .map(|r| format!(", RPL {r:.2}"))
                .unwrap_or_default(),
            result.wall_s,
            self.captured() as f64 / self.run_started.elapsed().as_secs_f64().max(1e-9)
        );
    }

    /// The supervisor's tick: a stop from another thread, the CPU sample, the stages' exits,
    /// hangs and restarts, the start of an episode once the stages are ready, the episode
    /// timeout.
    fn on_tick(&mut self) -> ControlFlow<()> {
        let stop = self.opts.control.as_ref();
        if stop.is_some_and(|c| c.stop.load(Ordering::SeqCst)) {
            self.end_episode_in_flight("run stopped");
            return Break(());
        }
        if self.last_cpu_sample.elapsed() >= Duration::from_millis(500) {
            self.sup.sample_cpu();
            self.last_cpu_sample = Instant::now();
        }
        for event in self.sup.poll() {
            self.on_stage_event(&event);
        }
        if self.gathered.failure.is_some() {
            return Break(());
        }
        match self.phase {
            Phase::WaitingForStages { since } => self.on_waiting(since),
            Phase::Episode { index, started } if started.elapsed() > self.opts.timeouts.episode => {
                self.end_episode_in_flight("episode timeout");
                self.begin_episode(index + 1)
            }
            _ => Continue(()),
        }
    }

    fn on_stage_event(&mut self, event: &StageEvent) {
        match event {
            StageEvent::GaveUp { role, reason } => {
                self.gathered.failure = Some(format!("stage {} failed: {reason}", role.name()));
            }
            StageEvent::Exited {
                role,
                record_index,
                restarting,
            } => self.on_stage_exited(*role, *record_index, *restarting),
            StageEvent::Hung { role } => {
                eprintln!("cel: {} hung; killing it", role.name());
            }
            StageEvent::Restarted { role, pid } => {
                eprintln!("cel: {} restarted (pid {pid})", role.name());
            }
            StageEvent::Ready { .. } => {}
        }
    }

    fn on_stage_exited(&mut self, role: StageId, record_index: usize, restarting: bool) {
        let stage = self.sup.stages.iter().find(|s| s.spec.role == role);
        if let Some(rec) = stage.and_then(|s| s.exits.get(record_index)) {
            eprintln!(
                "cel: {} (pid {}) {}{}{}",
                role.name(),
                rec.pid,
                rec.reason,
                if rec.last_log_line.is_empty() {
                    String::new()
                } else {
                    format!(": {}", rec.last_log_line)
                },
                if restarting { "; restarting" } else { "" }
            );
        }
        // The episode in flight dies with the simulator; the next one starts once a new
        // simulator is ready.
        if role == StageId::Simulator {
            if let Phase::Episode { index, .. } = self.phase {
                self.sup.on_episode_ended(index);
                self.abort_episode("simulator ended");
                self.phase = Phase::WaitingForStages {
                    since: Instant::now(),
                };
            }
        }
    }

    /// Between episodes: the next one starts once the stages (after a restart, the simulator)
    /// and the recorder are ready; the run fails if they are not in time.
    fn on_waiting(&mut self, since: Instant) -> ControlFlow<()> {
        // The recorder's subscriptions open before the first episode (it would miss the start
        // otherwise); it is given 10 s, then the run goes on without.
        let recorder_ready = self
            .recorder
            .as_mut()
            .is_none_or(|r| r.ready() || since.elapsed() > Duration::from_secs(10));
        if recorder_ready
            && (self.sup.all_ready()
                || (!self.gathered.results.is_empty() && self.sup.is_ready(StageId::Simulator)))
        {
            return self.begin_episode(self.gathered.results.len() as u32);
        }
        if since.elapsed() > self.opts.timeouts.startup + Duration::from_secs(5) {
            let missing: Vec<_> = self
                .sup
                .stages
                .iter()
                .filter(|s| !s.ready)
                .map(|s| s.spec.role.name())
                .collect();
            self.gathered.failure = Some(format!("stages not ready: {}", missing.join(", ")));
            return Break(());
        }
        Continue(())
    }

    /// Moves on to episode `index` (past the last one: the end of the run) and tells the
    /// simulator to start it; `Break` if it cannot be told.
    fn begin_episode(&mut self, index: u32) -> ControlFlow<()> {
        self.phase = next_episode(index, self.opts.episodes);
        if let Phase::Episode { index, .. } = self.phase {
            self.sup.on_episode_started(index);
            if let Err(e) = self.ports.start_episode(self.opts, self.run_id, index) {
                self.gathered.failure = Some(format!("cannot send control: {e}"));
                return Break(());
            }
        }
        Continue(())
    }

    /// Reports the episode in flight, if there is one, as aborted for `reason`; returns its
    /// index.
    fn abort_episode(&mut self, reason: &str) -> Option<u32> {
        let Phase::Episode { index, started } = self.phase else {
            return None;
        };
        self.gathered.results.push(EpisodeResult::aborted(
            index,
            self.opts.seed_of(index),
            reason,
            started.elapsed().as_secs_f64(),
        ));
        Some(index)
    }

    /// As [`Self::abort_episode`], and tells the simulator to end it.
    fn end_episode_in_flight(&mut self, reason: &str) {
        if let Some(index) = self.abort_episode(reason) {
            self.ports.stop_episode(self.run_id, index);
        }
    }

    /// Frames captured so far (their actions applied, missed or rejected).
    fn captured(&self) -> u64 {
        self.gathered.stats.applied + self.gathered.stats.missed + self.gathered.stats.rejected
    }

    /// Closes the files, stops the stages (SIGTERM, then SIGKILL after the grace) and the
    /// recorder. What is left is for [`Stopped::finish`], once the ports are closed.
    pub(super) fn stop(self) -> Stopped<'o> {
        let RunLoop {
            opts,
            run_id,
            run_started,
            mut sup,
            recorder,
            logs,
            gathered,
            ..
        } = self;
        logs.close();
        let wall_s = run_started.elapsed().as_secs_f64();
        if let Some(c) = &opts.control {
            c.stopping.store(true, Ordering::SeqCst);
        }
        let killed = sup.stop_all(opts.timeouts.stop_grace).len();
        let recording = recorder.map(|r| r.stop(Duration::from_secs(10)));
        Stopped {
            opts,
            run_id,
            wall_s,
            sup,
            gathered,
            killed_after_grace: killed,
            recording,
        }
    }
}

/// A run whose stages and recorder are stopped.
pub(super) struct Stopped<'o> {
    opts: &'o RunOptions,
    run_id: u64,
    wall_s: f64,
    sup: Supervisor,
    gathered: Gathered,
    killed_after_grace: usize,
    recording: Option<RecorderOutcome>,
}

impl Stopped<'_> {
    /// Leaves the shared memory as it was found (the ports must be closed by now), writes
    /// switches.json and makes the summary.
    pub(super) fn finish(self, config: &Config) -> RunSummary {
        let opts = self.opts;
        let done = cleanup::clean_domain_patiently(&opts.domain, config, Duration::from_secs(1));
        let (report, files_left) = (done.report, done.left.len());
        let switches = self.gathered.switch_log.switches();
        if let Err(e) = std::fs::write(
            opts.run_dir.join("switches.json"),
            serde_json::to_string_pretty(&switches).unwrap_or_default(),
        ) {
            eprintln!("cel: cannot write switches.json: {e}");
        }
        let mut summary = summarize(
            opts,
            self.run_id,
            self.wall_s,
            &self.sup,
            &self.gathered.stats,
            self.gathered.results,
            self.gathered.interrupted,
            self.gathered.failure,
            CleanupSummary {
                killed_after_grace: self.killed_after_grace,
                dead_nodes_removed: report.dead_nodes,
                files_removed: report.files,
                files_left,
            },
        );
        summary.mode_switches = crate::switches::summarize(&switches);
        let (by_episode, unrecovered) = self.gathered.switch_log.lost_causes(&switches);
        for r in summary.episode_results.iter_mut() {
            r.lost_causes = by_episode.get(&r.episode).copied().unwrap_or_default();
            summary.lost_causes.merge(&r.lost_causes);
        }
        summary.lost_causes_unrecovered = unrecovered;
        summary.frame_control = self.gathered.frame_control;
        summary.recording = self.recording.map(|r| recording_summary(opts, r));
        summary
    }
}

fn recording_summary(opts: &RunOptions, r: RecorderOutcome) -> RecordingSummary {
    RecordingSummary {
        path: opts
            .record
            .as_ref()
            .map(|r| r.path.display().to_string())
            .unwrap_or_default(),
        stats: r.stats,
        cpu_seconds: r.cpu_seconds,
        cpu_percent: r.cpu_seconds.map(|c| 100.0 * c / r.wall_seconds.max(1e-9)),
    }
}
