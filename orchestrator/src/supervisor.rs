//! The process side of the supervisor: spawning stages as children that die with it, watching
//! their exits and heartbeats, restarting them by policy, and stopping them in order.

use crate::pipeline::{RestartPolicy, StageSpec};
use shared_types::{stage_state, Heartbeat, StageId};
use std::io::Write;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use shared_types::exit_code::{CONTRACT as EXIT_CONTRACT, USAGE as EXIT_USAGE};

/// How one incarnation of a stage ended.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExitRecord {
    pub pid: u32,
    pub code: Option<i32>,
    pub signal: Option<i32>,
    /// Seconds since the supervisor started.
    pub at_s: f64,
    /// Why: "exited", "crashed", "killed: heartbeat timeout", ...
    pub reason: String,
    /// Last line the stage wrote to its log.
    pub last_log_line: String,
    /// CLOCK_MONOTONIC (ns) when the supervisor saw the exit: comparable with the stages'
    /// stamps and with the time a fault was sent (`cel chaos`).
    pub at_ns: u64,
    /// Its replacement reported ready this long after the exit, ms (`None`: never, or no
    /// restart).
    pub ready_again_ms: Option<f64>,
    /// Its replacement published its first output this long after the exit, ms.
    pub first_output_ms: Option<f64>,
}

impl ExitRecord {
    /// Why it ended, with the last line it logged in brackets when there is one.
    pub fn described(&self) -> String {
        if self.last_log_line.is_empty() {
            self.reason.clone()
        } else {
            format!("{} ({})", self.reason, self.last_log_line)
        }
    }
}

/// One supervised stage.
#[derive(Debug)]
pub struct ManagedStage {
    pub spec: StageSpec,
    pub log_path: PathBuf,
    pub config_path: PathBuf,
    child: Option<Child>,
    pub pid: Option<u32>,
    pub starts: u32,
    pub restarts: u32,
    pub ready: bool,
    last_heartbeat: Option<Instant>,
    spawned_at: Instant,
    next_start: Option<Instant>,
    killed_for: Option<String>,
    pub gave_up: Option<String>,
    pub exits: Vec<ExitRecord>,
    /// CPU time of ended incarnations, and the last reading of the current one (clock ticks).
    cpu_ticks_done: u64,
    cpu_ticks_current: u64,
    /// When the stage last went down, for the recovery time once it is ready again.
    down_since: Option<Instant>,
    /// Inputs skipped (latest wins), as each process's last heartbeat reported, by pid.
    pub skipped_by_pid: std::collections::BTreeMap<u32, u64>,
    /// When each restart was made, for the budget of `max_restarts` per `restart_window`.
    restart_times: std::collections::VecDeque<Instant>,
    /// Incarnations in a row that died within `CRASH_LOOP_LIFETIME` (the restart backoff).
    quick_failures: u32,
    /// The input deadline's bookkeeping (see [`Supervisor::on_output`]).
    deadline: InputDeadline,
    /// When the last incarnation ended, until the replacement's first output.
    awaiting_first_output: Option<Instant>,
}

/// What the input deadline knows of one stage: the newest (episode, frame) it answered, the
/// newest it was offered (its upstream's output), and since when an offered input has been
/// waiting for an answer.
#[derive(Debug, Default, Clone, Copy)]
struct InputDeadline {
    answered: Option<(u32, u64)>,
    offered: Option<(u32, u64)>,
    waiting_since: Option<Instant>,
    /// When the current incarnation reported ready: its clock starts no earlier.
    ready_at: Option<Instant>,
}

impl InputDeadline {
    fn offer(&mut self, key: (u32, u64), now: Instant) {
        if self.answered.is_some_and(|a| a >= key) {
            return;
        }
        self.offered = Some(self.offered.map_or(key, |o| o.max(key)));
        self.waiting_since.get_or_insert(now);
    }

    fn answer(&mut self, key: (u32, u64), now: Instant) {
        self.answered = Some(self.answered.map_or(key, |a| a.max(key)));
        // Progress restarts the clock: a stage that skips inputs (latest wins) but keeps
        // answering is not hung.
        self.waiting_since = match (self.offered, self.answered) {
            (Some(o), Some(a)) if o > a => Some(now),
            _ => None,
        };
    }

    fn clear(&mut self) {
        self.offered = None;
        self.waiting_since = None;
    }

    /// How long an input has waited for the current incarnation.
    fn waited(&self, now: Instant) -> Option<Duration> {
        let since = self.waiting_since?;
        let since = self.ready_at.map_or(since, |r| r.max(since));
        Some(now.saturating_duration_since(since))
    }
}

/// A stage that dies sooner than this after its start is in a crash loop: its restarts back
/// off.
pub const CRASH_LOOP_LIFETIME: Duration = Duration::from_secs(1);

impl ManagedStage {
    /// Down to ready again for every restart that came up, ms, in order.
    pub fn recovery_ms(&self) -> Vec<f64> {
        self.exits.iter().filter_map(|e| e.ready_again_ms).collect()
    }

    /// The process ended with `status`: its exit record, then a restart after its backoff, or
    /// the stage given up on (not while the run stops).
    fn on_exit(
        &mut self,
        status: std::process::ExitStatus,
        now: Instant,
        elapsed: f64,
        stopping: bool,
        events: &mut Vec<StageEvent>,
    ) {
        let role = self.spec.role;
        let pid = self.pid.unwrap_or(0);
        self.child = None;
        self.ready = false;
        self.cpu_ticks_done += self.cpu_ticks_current;
        self.cpu_ticks_current = 0;
        self.down_since = Some(now);
        self.awaiting_first_output = Some(now);
        let code = status.code();
        let signal = status.signal();
        let reason = self.exit_reason(code, signal);
        let success = code == Some(0) && self.killed_for.is_none();
        self.exits.push(ExitRecord {
            pid,
            code,
            signal,
            at_s: elapsed,
            reason: reason.clone(),
            last_log_line: last_log_line(&self.log_path),
            at_ns: shared_types::monotonic_ns(),
            ready_again_ms: None,
            first_output_ms: None,
        });
        let allowed = match self.spec.restart {
            RestartPolicy::Never => false,
            RestartPolicy::OnFailure => !success,
            RestartPolicy::Always => true,
        };
        // A contract mismatch or a configuration error (exit 2) would fail again.
        let contract = code == Some(EXIT_CONTRACT) || code == Some(EXIT_USAGE);
        let recent = self.recent_restarts(now);
        let restarting = !stopping && !contract && allowed && recent < self.spec.max_restarts;
        // Back off only in a crash loop: each incarnation in a row that died within
        // `CRASH_LOOP_LIFETIME` of its start doubles the delay (100 ms to 1.6 s); one that ran
        // longer resets it, so isolated faults are restarted at once.
        if now.duration_since(self.spawned_at) < CRASH_LOOP_LIFETIME {
            self.quick_failures += 1;
        } else {
            self.quick_failures = 0;
        }
        if restarting {
            let backoff =
                Duration::from_millis(100 << self.quick_failures.saturating_sub(1).min(4));
            self.next_start = Some(now + backoff);
        } else if !stopping {
            let why = self.why_given_up(&reason, contract, allowed, recent);
            self.gave_up = Some(why.clone());
            events.push(StageEvent::GaveUp { role, reason: why });
        }
        events.push(StageEvent::Exited {
            role,
            record_index: self.exits.len() - 1,
            restarting,
        });
    }

    /// How the process ended, in words.
    fn exit_reason(&self, code: Option<i32>, signal: Option<i32>) -> String {
        match (&self.killed_for, code, signal) {
            (Some(why), _, _) => format!("killed: {why}"),
            (None, Some(0), _) => "exited".to_string(),
            (None, Some(EXIT_CONTRACT), _) => "contract mismatch".to_string(),
            (None, Some(EXIT_USAGE), _) => "configuration error".to_string(),
            (None, Some(c), _) => format!("failed with exit code {c}"),
            (None, None, Some(s)) => format!("killed by signal {s}"),
            (None, None, None) => "ended".to_string(),
        }
    }

    /// The budget: restarts within the last `restart_window` (older ones forgotten).
    fn recent_restarts(&mut self, now: Instant) -> u32 {
        let window = self.spec.restart_window;
        while self
            .restart_times
            .front()
            .is_some_and(|t| now.duration_since(*t) > window)
        {
            self.restart_times.pop_front();
        }
        self.restart_times.len() as u32
    }

    /// Why a stage that ended for `reason` is not restarted.
    fn why_given_up(&self, reason: &str, contract: bool, allowed: bool, recent: u32) -> String {
        if contract {
            format!(
                "{reason}: {}",
                self.exits
                    .last()
                    .map(|e| e.last_log_line.as_str())
                    .unwrap_or("")
            )
        } else if allowed {
            format!(
                "{reason}; gave up after {recent} restarts within {:.0} s",
                self.spec.restart_window.as_secs_f64()
            )
        } else {
            format!("{reason}; restart policy {:?}", self.spec.restart)
        }
    }

    /// A hang: no heartbeat for too long, never ready, or an input held past the input
    /// deadline. A hung stage is killed (SIGKILL to its group) and its exit seen later.
    fn check_hang(
        &mut self,
        now: Instant,
        startup_timeout: Duration,
        events: &mut Vec<StageEvent>,
    ) {
        if self.child.is_none() {
            return;
        }
        let limit = Duration::from_millis(self.spec.heartbeat_timeout_ms);
        let silent = match self.last_heartbeat {
            Some(t) => self.ready && now.duration_since(t) > limit,
            None => now.duration_since(self.spawned_at) > startup_timeout,
        };
        let deadline = Duration::from_millis(self.spec.input_deadline_ms);
        let held = if self.ready {
            self.deadline.waited(now).filter(|w| *w > deadline)
        } else {
            None
        };
        if (silent || held.is_some()) && self.killed_for.is_none() {
            self.killed_for = Some(if let (false, Some(w)) = (silent, held) {
                format!("held an input for {} ms without an output", w.as_millis())
            } else if self.last_heartbeat.is_some() {
                format!("no heartbeat for {} ms", self.spec.heartbeat_timeout_ms)
            } else {
                format!("not ready after {} s", startup_timeout.as_secs())
            });
            if let Some(pid) = self.pid {
                signal_group(pid, libc::SIGKILL);
            }
            events.push(StageEvent::Hung {
                role: self.spec.role,
            });
        }
    }
}

/// Something that happened to a stage, for the run loop to act on and report.
#[derive(Debug, Clone, PartialEq)]
pub enum StageEvent {
    Exited {
        role: StageId,
        record_index: usize,
        restarting: bool,
    },
    Hung {
        role: StageId,
    },
    Restarted {
        role: StageId,
        pid: u32,
    },
    Ready {
        role: StageId,
    },
    GaveUp {
        role: StageId,
        reason: String,
    },
}

/// Why stages could not be started.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    #[error("cannot start {role} ({program}): {source}")]
    Spawn {
        role: &'static str,
        program: String,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    File {
        path: String,
        source: std::io::Error,
    },
}

/// The set of supervised stages of one run.
pub struct Supervisor {
    pub domain: String,
    pub run_dir: PathBuf,
    pub log_level: String,
    pub stages: Vec<ManagedStage>,
    started: Instant,
    stopping: bool,
    /// Startup allowance before a stage that never reported ready counts as hung.
    pub startup_timeout: Duration,
    substitutions: Vec<(String, String)>,
    /// The latest episode whose final frame was seen (the input deadline).
    episode_over: Option<u32>,
    /// Realtime runs: the simulator's clock is an input too, so a simulator that stops
    /// publishing frames is hung whether or not an action came.
    pub realtime: bool,
}

impl Supervisor {
    /// Prepares the run directory (logs/, config/) and the stages; spawns nothing yet.
    /// `run_section` is written as `[run]` into every stage's configuration file.
    pub fn new(
        stages: &[StageSpec],
        domain: &str,
        run_dir: &Path,
        log_level: &str,
        run_section: &shared_types::RunSection,
        substitutions: Vec<(String, String)>,
    ) -> Result<Self, SpawnError> {
        let logs = run_dir.join("logs");
        let configs = run_dir.join("config");
        for dir in [&logs, &configs] {
            std::fs::create_dir_all(dir).map_err(|source| SpawnError::File {
                path: dir.display().to_string(),
                source,
            })?;
        }
        let mut managed = Vec::new();
        for spec in stages {
            let name = spec.role.name();
            let config_path = configs.join(format!("{name}.toml"));
            let mut table = toml::Table::new();
            let run = shared_types::RunSection {
                wait: Some(spec.wait.to_string()),
                ..run_section.clone()
            };
            let run = toml::Table::try_from(&run).map_err(|e| SpawnError::File {
                path: config_path.display().to_string(),
                source: std::io::Error::other(e),
            })?;
            table.insert("run".into(), toml::Value::Table(run));
            table.insert("stage".into(), toml::Value::Table(spec.config.clone()));
            let text = toml::to_string(&table).unwrap_or_default();
            std::fs::write(&config_path, text).map_err(|source| SpawnError::File {
                path: config_path.display().to_string(),
                source,
            })?;
            managed.push(ManagedStage {
                spec: spec.clone(),
                log_path: logs.join(format!("{name}.log")),
                config_path,
                child: None,
                pid: None,
                starts: 0,
                restarts: 0,
                ready: false,
                last_heartbeat: None,
                spawned_at: Instant::now(),
                next_start: None,
                killed_for: None,
                gave_up: None,
                exits: Vec::new(),
                cpu_ticks_done: 0,
                cpu_ticks_current: 0,
                down_since: None,
                skipped_by_pid: Default::default(),
                restart_times: Default::default(),
                quick_failures: 0,
                deadline: InputDeadline::default(),
                awaiting_first_output: None,
            });
        }
        Ok(Supervisor {
            domain: domain.to_string(),
            run_dir: run_dir.to_path_buf(),
            log_level: log_level.to_string(),
            stages: managed,
            started: Instant::now(),
            stopping: false,
            startup_timeout: Duration::from_secs(20),
            substitutions,
            episode_over: None,
            realtime: false,
        })
    }

    /// Spawns every stage.
    pub fn spawn_all(&mut self) -> Result<(), SpawnError> {
        for i in 0..self.stages.len() {
            self.spawn(i)?;
        }
        Ok(())
    }

    fn spawn(&mut self, index: usize) -> Result<(), SpawnError> {
        let domain = self.domain.clone();
        let log_level = self.log_level.clone();
        let subs = self.substitutions.clone();
        let stage = &mut self.stages[index];
        let role = stage.spec.role.name();
        let open_log = || {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&stage.log_path)
                .map_err(|source| SpawnError::File {
                    path: stage.log_path.display().to_string(),
                    source,
                })
        };
        let mut log = open_log()?;
        let args: Vec<String> = stage
            .spec
            .args
            .iter()
            .map(|a| {
                subs.iter()
                    .fold(a.clone(), |acc, (k, v)| acc.replace(&format!("{{{k}}}"), v))
            })
            .collect();
        let _ = writeln!(
            log,
            "--- cel: start #{} of {role}: {} {}",
            stage.starts + 1,
            stage.spec.program.display(),
            args.join(" ")
        );
        let stderr_log = open_log()?;
        let mut cmd = Command::new(&stage.spec.program);
        cmd.args(&args)
            .arg("--domain")
            .arg(&domain)
            .arg("--config")
            .arg(&stage.config_path)
            .arg("--log-level")
            .arg(&log_level)
            .envs(&stage.spec.env)
            .env("CEL_DOMAIN", &domain)
            // A stage in another language finds `cel` here (e.g. for `cel contract --json`).
            .env("CEL_BIN", std::env::current_exe().unwrap_or_default())
            .stdin(Stdio::null())
            .stdout(Stdio::from(log))
            .stderr(Stdio::from(stderr_log));
        die_with_supervisor(&mut cmd);
        if let Some(cpus) = &stage.spec.cpus {
            pin_child_to(&mut cmd, cpus);
        }
        let child = cmd.spawn().map_err(|source| SpawnError::Spawn {
            role,
            program: stage.spec.program.display().to_string(),
            source,
        })?;
        stage.pid = Some(child.id());
        stage.child = Some(child);
        stage.starts += 1;
        stage.ready = false;
        stage.last_heartbeat = None;
        stage.spawned_at = Instant::now();
        stage.next_start = None;
        stage.killed_for = None;
        stage.cpu_ticks_current = 0;
        stage.deadline.ready_at = None;
        Ok(())
    }

    /// Seconds since the supervisor started.
    pub fn elapsed_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Takes a heartbeat; returns the stage that just became ready, if any.
    pub fn on_heartbeat(&mut self, hb: &Heartbeat) -> Option<StageId> {
        let stage = self
            .stages
            .iter_mut()
            .find(|s| s.spec.role as u32 == hb.stage && s.pid == Some(hb.pid))?;
        stage.last_heartbeat = Some(Instant::now());
        stage.skipped_by_pid.insert(hb.pid, hb.skipped);
        if hb.state == stage_state::READY && !stage.ready {
            stage.ready = true;
            stage.deadline.ready_at = Some(Instant::now());
            // What was offered before it was ready (before its inputs were connected) may
            // never reach it: only later inputs count against its deadline.
            stage.deadline.clear();
            if let Some(down) = stage.down_since.take() {
                if let Some(last) = stage.exits.last_mut() {
                    last.ready_again_ms
                        .get_or_insert(down.elapsed().as_secs_f64() * 1e3);
                }
            }
            return Some(stage.spec.role);
        }
        None
    }

    fn stage_mut(&mut self, role: StageId) -> Option<&mut ManagedStage> {
        self.stages.iter_mut().find(|s| s.spec.role == role)
    }

    /// Records that stage `role` answered (`episode`, `frame`), for its input deadline and
    /// its replacement's first output.
    fn answered(&mut self, role: StageId, key: (u32, u64), now: Instant) {
        let Some(stage) = self.stage_mut(role) else {
            return;
        };
        stage.deadline.answer(key, now);
        // Only the replacement's: a sample the old process left in the queue is older.
        let replacement = stage.ready;
        if let Some(down) = stage.awaiting_first_output.filter(|_| replacement) {
            stage.awaiting_first_output = None;
            if let Some(last) = stage.exits.last_mut() {
                last.first_output_ms = Some(now.duration_since(down).as_secs_f64() * 1e3);
            }
        }
    }

    fn offer(&mut self, role: StageId, key: (u32, u64), now: Instant) {
        if let Some(stage) = self.stage_mut(role) {
            stage.deadline.offer(key, now);
        }
    }

    /// Records that stage `role` (perception, memory, cognition or policy) published its
    /// output for (`episode`, `frame`) (the supervisor observes every stage's output service),
    /// and offers it to the stage downstream as its input. The input deadline
    /// (`input_deadline_ms`) declares a stage hung that holds an input that long without an
    /// output, whatever its heartbeat says. The policy's action is the simulator's input,
    /// answered by the next frame. Perception's input is the frame itself
    /// ([`Self::on_frame`]); the simulator's output is its truth ([`Self::on_truth`]).
    pub fn on_output(&mut self, role: StageId, episode: u32, frame: u64) {
        let now = Instant::now();
        self.answered(role, (episode, frame), now);
        let downstream = match role {
            StageId::Perception => (StageId::Memory, (episode, frame)),
            StageId::Memory => (StageId::Cognition, (episode, frame)),
            StageId::Cognition => (StageId::Policy, (episode, frame)),
            StageId::Policy if self.episode_over.is_none_or(|e| e < episode) => {
                (StageId::Simulator, (episode, frame + 1))
            }
            // An action for an episode that is over waits for nothing.
            _ => return,
        };
        self.offer(downstream.0, downstream.1, now);
    }

    /// The simulator published its truth for (`episode`, `frame`); `episode_running` is false
    /// on the episode's final frame. Truth comes before the image (a simulator stopped in
    /// between sent no frame to wait for), so perception is offered the frame itself.
    pub fn on_truth(&mut self, episode: u32, frame: u64, episode_running: bool) {
        let now = Instant::now();
        self.answered(StageId::Simulator, (episode, frame), now);
        if !episode_running {
            self.on_episode_ended(episode);
        } else if self.realtime {
            // The next frame is due one period from now, action or not.
            self.offer(StageId::Simulator, (episode, frame + 1), now);
        }
    }

    /// The simulator published the image of (`episode`, `frame`): perception owes its map.
    pub fn on_frame(&mut self, episode: u32, frame: u64) {
        self.offer(StageId::Perception, (episode, frame), Instant::now());
    }

    /// The supervisor asked for episode `episode`: the simulator owes its first frame.
    pub fn on_episode_started(&mut self, episode: u32) {
        self.offer(StageId::Simulator, (episode, 0), Instant::now());
    }

    /// Episode `episode` is over (its final frame came, the simulator died, or the run stopped
    /// it): the actions still coming for it wait for nothing.
    pub fn on_episode_ended(&mut self, episode: u32) {
        self.episode_over = Some(self.episode_over.map_or(episode, |e| e.max(episode)));
        if let Some(stage) = self.stage_mut(StageId::Simulator) {
            stage.deadline.clear();
        }
    }

    pub fn all_ready(&self) -> bool {
        self.stages.iter().all(|s| s.ready)
    }

    pub fn is_ready(&self, role: StageId) -> bool {
        self.stages.iter().any(|s| s.spec.role == role && s.ready)
    }

    /// Checks exits, hangs and pending restarts.
    pub fn poll(&mut self) -> Vec<StageEvent> {
        let mut events = Vec::new();
        let now = Instant::now();
        let elapsed = self.elapsed_s();
        for i in 0..self.stages.len() {
            let stage = &mut self.stages[i];
            // An exit?
            let exited = match stage.child.as_mut().map(|c| c.try_wait()) {
                Some(Ok(Some(status))) => Some(status),
                _ => None,
            };
            if let Some(status) = exited {
                stage.on_exit(status, now, elapsed, self.stopping, &mut events);
                continue;
            }
            if !self.stopping {
                stage.check_hang(now, self.startup_timeout, &mut events);
            }
            self.restart_if_due(i, now, &mut events);
        }
        events
    }

    /// A restart that is due: the stage spawned again, or given up on if it cannot be.
    fn restart_if_due(&mut self, i: usize, now: Instant, events: &mut Vec<StageEvent>) {
        let due = self.stages[i].next_start.is_some_and(|t| now >= t) && !self.stopping;
        if !due {
            return;
        }
        let role = self.stages[i].spec.role;
        self.stages[i].restarts += 1;
        self.stages[i].restart_times.push_back(now);
        match self.spawn(i) {
            Ok(()) => events.push(StageEvent::Restarted {
                role,
                pid: self.stages[i].pid.unwrap_or(0),
            }),
            Err(e) => {
                let reason = e.to_string();
                self.stages[i].gave_up = Some(reason.clone());
                self.stages[i].next_start = None;
                events.push(StageEvent::GaveUp { role, reason });
            }
        }
    }

    /// Reads each live stage's CPU time from /proc.
    pub fn sample_cpu(&mut self) {
        for stage in &mut self.stages {
            if let Some(ticks) = stage
                .pid
                .filter(|_| stage.child.is_some())
                .and_then(proc_cpu_ticks)
            {
                stage.cpu_ticks_current = ticks;
            }
        }
    }

    /// CPU seconds a stage used, over all its incarnations.
    pub fn cpu_seconds(&self, index: usize) -> f64 {
        let s = &self.stages[index];
        let hz = clock_ticks_per_second();
        (s.cpu_ticks_done + s.cpu_ticks_current) as f64 / hz
    }

    /// Stops every stage: SIGTERM, up to `grace` to exit, then SIGKILL. Returns the roles
    /// that had to be killed.
    pub fn stop_all(&mut self, grace: Duration) -> Vec<StageId> {
        self.stopping = true;
        self.sample_cpu();
        for stage in &mut self.stages {
            stage.next_start = None;
            if let (Some(pid), Some(_)) = (stage.pid, stage.child.as_ref()) {
                signal_group(pid, libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline && self.stages.iter().any(|s| s.child.is_some()) {
            self.reap();
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut killed = Vec::new();
        for stage in &mut self.stages {
            if let (Some(pid), Some(_)) = (stage.pid, stage.child.as_ref()) {
                signal_group(pid, libc::SIGKILL);
                killed.push(stage.spec.role);
                stage.killed_for = Some(format!("ignored SIGTERM for {} ms", grace.as_millis()));
            }
        }
        while self.stages.iter().any(|s| s.child.is_some()) {
            self.reap();
            std::thread::sleep(Duration::from_millis(5));
        }
        killed
    }

    fn reap(&mut self) {
        let _ = self.poll();
    }
}

/// Sends `signal` to a stage's process group (its pid: stages lead their own group).
/// Makes the child `cmd` will spawn a process group of its own (a terminal's Ctrl-C reaches
/// only the supervisor, which then stops its children in order, and signals can reach a
/// child's children) that dies with the supervisor, even when it is SIGKILLed.
pub(crate) fn die_with_supervisor(cmd: &mut Command) {
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: the closure runs in the child between fork and exec and only makes
    // async-signal-safe calls (setpgid, prctl, getppid, _exit).
    unsafe {
        cmd.pre_exec(move || {
            libc::setpgid(0, 0);
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong);
            // The supervisor died before the prctl took effect.
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
}

/// Restricts the child `cmd` will spawn to `cpus` (a pipeline's `[stages.X] cpus`), before
/// it runs any of its own code. A mask the kernel refuses (every CPU of it offline, or outside
/// a `cel bench --cpus` set the supervisor is confined to) fails the spawn with the reason.
fn pin_child_to(cmd: &mut Command, cpus: &[usize]) {
    // SAFETY: a zeroed cpu_set_t is the empty set; the pipeline's loader checked every CPU
    // against CPU_SETSIZE before CPU_SET writes it.
    let set = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus.iter().filter(|&&c| c < libc::CPU_SETSIZE as usize) {
            libc::CPU_SET(c, &mut set);
        }
        set
    };
    // SAFETY: the closure runs in the child between fork and exec and makes one
    // async-signal-safe call (sched_setaffinity) on a set copied into it.
    unsafe {
        cmd.pre_exec(move || {
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

fn signal_group(pid: u32, signal: i32) {
    // SAFETY: kill has no memory-safety preconditions.
    unsafe {
        libc::kill(-(pid as libc::pid_t), signal);
        libc::kill(pid as libc::pid_t, signal);
    }
}

/// utime + stime of a process, in clock ticks.
pub fn proc_cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name, which is in parentheses and may contain spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: u64 = fields.get(11)?.parse().ok()?;
    let stime: u64 = fields.get(12)?.parse().ok()?;
    Some(utime + stime)
}

/// The kernel's clock tick rate for /proc times.
pub fn clock_ticks_per_second() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if hz > 0 {
        hz as f64
    } else {
        100.0
    }
}

/// The last non-empty line of a log file (for reports).
pub fn last_log_line(path: &Path) -> String {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .find(|l| !l.trim().is_empty() && !l.starts_with("--- cel:"))
                .map(str::to_string)
        })
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_offered_input_waits_until_the_stage_answers_it_or_a_newer_one() {
        let t0 = Instant::now();
        let later = |ms: u64| t0 + Duration::from_millis(ms);
        let mut d = InputDeadline::default();
        assert_eq!(d.waited(t0), None, "nothing offered, nothing waits");
        d.offer((0, 1), t0);
        d.offer((0, 2), later(30));
        assert_eq!(d.waited(later(100)), Some(Duration::from_millis(100)));
        // Answering an older input than the newest offered is progress: the clock restarts.
        d.answer((0, 1), later(120));
        assert_eq!(d.waited(later(150)), Some(Duration::from_millis(30)));
        // Answering the newest (latest wins may skip some) clears it.
        d.answer((0, 2), later(160));
        assert_eq!(d.waited(later(500)), None);
        // An input it answered already is no new input.
        d.offer((0, 2), later(510));
        assert_eq!(d.waited(later(900)), None);
        // A new episode's frame 0 is newer than any frame of the last one.
        d.offer((1, 0), later(1000));
        assert!(d.waited(later(1001)).is_some());
    }

    #[test]
    fn a_replacement_gets_the_whole_deadline_from_when_it_is_ready() {
        let t0 = Instant::now();
        let mut d = InputDeadline::default();
        d.offer((0, 5), t0);
        d.ready_at = Some(t0 + Duration::from_millis(400));
        assert_eq!(
            d.waited(t0 + Duration::from_millis(450)),
            Some(Duration::from_millis(50))
        );
    }
}
