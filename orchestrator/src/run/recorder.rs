//! The recorder process of a run (`cel-recorder`, docs/recording.md).

use super::{RecordSpec, RunError};
use shared_types::Domain;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The recorder process of a run: an observer beside the stages, outside the supervisor's
/// restart and heartbeat rules (a recorder that dies loses the recording, not the run).
pub(super) struct RecorderProcess {
    child: std::process::Child,
    stats: PathBuf,
    /// Made by the recorder once its subscriptions are open.
    ready_file: PathBuf,
    started: Instant,
}

/// What the recorder made, and what it cost.
pub(super) struct RecorderOutcome {
    pub(super) stats: Option<serde_json::Value>,
    pub(super) cpu_seconds: Option<f64>,
    pub(super) wall_seconds: f64,
}

impl RecorderProcess {
    pub(super) fn start(
        spec: &RecordSpec,
        domain: &Domain,
        run_dir: &std::path::Path,
        stages: &[crate::supervisor::ManagedStage],
    ) -> Result<Self, RunError> {
        let program = crate::pipeline::resolve_command("cel-recorder", std::path::Path::new("."))
            .unwrap_or_else(|| PathBuf::from("cel-recorder"));
        let stats = run_dir.join("recording.json");
        let ready_file = run_dir.join("recorder.ready");
        let _ = std::fs::remove_file(&ready_file);
        let log =
            std::fs::File::create(run_dir.join("logs").join("recorder.log")).map_err(|source| {
                RunError::Io {
                    what: "recorder log".into(),
                    source,
                }
            })?;
        let mut cmd = std::process::Command::new(&program);
        if spec.contract {
            cmd.arg("--contract");
            for stage in stages {
                let name = stage.spec.role.name();
                cmd.arg("--attach").arg(format!(
                    "{}={}",
                    cel_recorder::config_attachment(name),
                    stage.config_path.display()
                ));
            }
        }
        cmd.arg("--ready-file").arg(&ready_file);
        cmd.arg("--transport").arg(domain.transport().name());
        cmd.arg("--domain")
            .arg(domain.as_str())
            .arg("--out")
            .arg(&spec.path)
            .arg("--every")
            .arg(spec.every.to_string())
            .arg("--cap-mb")
            .arg(spec.cap_mb.to_string())
            .arg("--stats")
            .arg(&stats)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::from(log));
        crate::supervisor::die_with_supervisor(&mut cmd);
        let child = cmd.spawn().map_err(|source| RunError::Io {
            what: format!("cannot start {}", program.display()),
            source,
        })?;
        Ok(RecorderProcess {
            child,
            stats,
            ready_file,
            started: Instant::now(),
        })
    }

    /// Whether its subscriptions are open (or it has ended: nothing to wait for).
    pub(super) fn ready(&mut self) -> bool {
        self.ready_file.exists() || !matches!(self.child.try_wait(), Ok(None))
    }

    /// SIGTERM, then up to `grace` for the file's summary and footer, then SIGKILL.
    pub(super) fn stop(mut self, grace: Duration) -> RecorderOutcome {
        let wall_seconds = self.started.elapsed().as_secs_f64();
        let _ = std::fs::remove_file(&self.ready_file);
        if let Ok(Some(status)) = self.child.try_wait() {
            eprintln!(
                "cel: the recorder ended before the run ({status}); the recording reads back up to its last flush"
            );
            return RecorderOutcome {
                stats: None,
                cpu_seconds: None,
                wall_seconds,
            };
        }
        // Its CPU time so far (it is idle from here on: the stages are stopped).
        let cpu_seconds = crate::supervisor::proc_cpu_ticks(self.child.id())
            .map(|t| t as f64 / crate::supervisor::clock_ticks_per_second());
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let until = Instant::now() + grace;
        loop {
            match self.child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(10)),
                _ => {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    eprintln!("cel: the recorder did not finish in time; the recording reads back up to its last flush");
                    break;
                }
            }
        }
        RecorderOutcome {
            stats: std::fs::read_to_string(&self.stats)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok()),
            cpu_seconds,
            wall_seconds,
        }
    }
}
