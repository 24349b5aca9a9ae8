//! Helpers for the multi-process integration tests: unique domains, the real binaries, a
//! child process that is always ended, and the shared-memory cleanliness check.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// A domain name no other test or run uses.
pub fn unique_domain(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("t-{tag}-{}-{n}-{nanos:x}", std::process::id())
}

/// Directory holding the workspace's binaries (`cel`, the stand-ins) for this test build.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    let deps = exe.parent().expect("deps dir");
    let dir = if deps.ends_with("deps") {
        deps.parent().expect("profile dir").to_path_buf()
    } else {
        deps.to_path_buf()
    };
    // `cargo test` builds a package's binaries only for that package's integration tests;
    // every binary a `cel run` starts has one (services/*/tests, recorder/tests).
    for name in [
        "cel",
        "cel-simulator",
        "cel-perception",
        "cel-memory",
        "cel-cognition",
        "cel-policy",
        "cel-recorder",
    ] {
        assert!(
            dir.join(name).is_file(),
            "{}/{name} is missing: build the workspace first (the README's test command does)",
            dir.display()
        );
    }
    dir
}

/// Path of a workspace binary.
pub fn bin(name: &str) -> PathBuf {
    bin_dir().join(name)
}

/// The workspace root (for pipelines and scenarios).
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// A scratch directory for one test, removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("cel-test-{}", unique_domain(tag)));
        std::fs::create_dir_all(&dir).expect("scratch dir");
        Scratch(dir)
    }
    pub fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A spawned process that is killed (and reaped) when dropped, so no test leaves one behind.
pub struct Proc {
    pub child: Option<Child>,
    pub stdout: PathBuf,
    pub stderr: PathBuf,
}

impl Proc {
    /// Spawns `program args` with output to files in `scratch`.
    pub fn spawn<S: AsRef<std::ffi::OsStr>>(
        program: &Path,
        args: &[S],
        scratch: &Scratch,
        tag: &str,
    ) -> Proc {
        let stdout = scratch.path(&format!("{tag}.stdout"));
        let stderr = scratch.path(&format!("{tag}.stderr"));
        let child = Command::new(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).expect("stdout file"))
            .stderr(std::fs::File::create(&stderr).expect("stderr file"))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot spawn {}: {e}", program.display()));
        Proc {
            child: Some(child),
            stdout,
            stderr,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().map(|c| c.id()).unwrap_or(0)
    }

    /// Waits up to `timeout` for the process to end.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Some(child) = self.child.as_mut() {
                if let Ok(Some(status)) = child.try_wait() {
                    self.child = None;
                    return Some(status);
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    pub fn signal(&self, signal: i32) {
        if let Some(c) = &self.child {
            // SAFETY: kill has no memory-safety preconditions.
            unsafe { libc::kill(c.id() as libc::pid_t, signal) };
        }
    }

    pub fn stdout_text(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    pub fn stderr_text(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// Waits until `stderr` contains `needle` (or the process ends, or the timeout passes).
    pub fn wait_for_stderr(&mut self, needle: &str, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if self.stderr_text().contains(needle) {
                return true;
            }
            if let Some(c) = self.child.as_mut() {
                if let Ok(Some(_)) = c.try_wait() {
                    return self.stderr_text().contains(needle);
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Runs `cel` to completion with a timeout; returns (status, stdout, stderr).
pub fn run_cel<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(
    args: &[S],
    scratch: &Scratch,
    tag: &str,
    timeout: Duration,
) -> (ExitStatus, String, String) {
    let mut p = Proc::spawn(&bin("cel"), args, scratch, tag);
    let status = p.wait_timeout(timeout).unwrap_or_else(|| {
        panic!(
            "cel {args:?} did not finish in {timeout:?}; stderr:\n{}",
            p.stderr_text()
        )
    });
    (status, p.stdout_text(), p.stderr_text())
}

/// Files of `domain` left in /dev/shm and /tmp/iceoryx2.
pub fn leftovers(domain: &str) -> Vec<PathBuf> {
    let d = shared_types::Domain::new(domain).expect("domain");
    let config = d.iceoryx_config().expect("config");
    cel_orchestrator::cleanup::domain_files(&d, &config)
}

/// Asserts that `domain` left nothing behind.
pub fn assert_clean(domain: &str) {
    let left = leftovers(domain);
    assert!(
        left.is_empty(),
        "domain {domain} left files behind: {left:#?}"
    );
}

/// Whether a process id is alive (and not a zombie).
pub fn pid_alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat
            .rfind(')')
            .and_then(|i| stat[i + 1..].split_whitespace().next())
            .is_some_and(|state| state != "Z" && state != "X"),
        Err(_) => false,
    }
}

/// Waits up to 10 s for every process in `stages` to end after their supervisor was killed,
/// and asserts that each did.
pub fn assert_stages_end_with_their_supervisor(stages: &[u32]) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while stages.iter().any(|p| pid_alive(*p)) && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    for pid in stages {
        assert!(!pid_alive(*pid), "stage {pid} outlived its supervisor");
    }
}

/// The direct children of a process.
pub fn children_of(pid: u32) -> Vec<u32> {
    cel_orchestrator::chaos::children_of(pid)
}

/// Writes a copy of the stand-in loop pipeline with `edit` applied to its text.
pub fn loop_pipeline(scratch: &Scratch, name: &str, edit: impl Fn(String) -> String) -> PathBuf {
    let text =
        std::fs::read_to_string(workspace().join("tests/pipelines/loop.toml")).expect("loop.toml");
    let path = scratch.path(name);
    std::fs::write(&path, edit(text)).expect("write pipeline");
    path
}

/// The arguments of `cel run` for `pipeline` on `scenario` in `domain`, with its run directory
/// at `out`, followed by `extra`.
pub fn cel_run_args(
    pipeline: &Path,
    scenario: &str,
    domain: &str,
    out: &Path,
    extra: &[&str],
) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "run".into(),
        "--pipeline".into(),
        pipeline.display().to_string(),
        "--scenario".into(),
        scenario.into(),
        "--domain".into(),
        domain.into(),
        "--out".into(),
        out.display().to_string(),
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    args
}

/// `words`, then the CEL(Rules) pipeline on test-1 in `domain` with its run directory at `out`
/// and its JSON report at `json`, then `extra`.
fn cel_rules_args(
    words: &[&str],
    domain: &str,
    out: &Path,
    json: &Path,
    extra: &[&str],
) -> Vec<String> {
    let ws = workspace();
    let mut args: Vec<String> = words.iter().map(|w| w.to_string()).collect();
    args.extend([
        "--pipeline".into(),
        ws.join("orchestrator/pipelines/cel-rules.toml")
            .display()
            .to_string(),
        "--scenario".into(),
        ws.join("scenarios/test-1.toml").display().to_string(),
        "--domain".into(),
        domain.into(),
        "--out".into(),
        out.display().to_string(),
        "--json".into(),
        json.display().to_string(),
    ]);
    args.extend(extra.iter().map(|a| a.to_string()));
    args
}

/// The arguments of `cel bench` on the CEL(Rules) pipeline and test-1 for `frames` frames in
/// `domain`, its run directory at `out` and its JSON report at `json`, followed by `extra`.
pub fn cel_bench_args(
    frames: u64,
    domain: &str,
    out: &Path,
    json: &Path,
    extra: &[&str],
) -> Vec<String> {
    let frames = frames.to_string();
    cel_rules_args(&["bench", "--frames", &frames], domain, out, json, extra)
}

/// The arguments of `cel conformance STAGE` on the CEL(Rules) pipeline and test-1 in `domain`,
/// its run directory and JSON report in `scratch` (the report at the returned path), followed
/// by `extra`, then `-- command` when a command is given.
pub fn conformance_args(
    stage: &str,
    domain: &str,
    scratch: &Scratch,
    extra: &[&str],
    command: &[&str],
) -> (Vec<String>, PathBuf) {
    let json = scratch.path("report.json");
    let out = scratch.path("out");
    let mut args = cel_rules_args(&["conformance", stage], domain, &out, &json, extra);
    if !command.is_empty() {
        args.push("--".into());
        args.extend(command.iter().map(|a| a.to_string()));
    }
    (args, json)
}

/// The stand-in scenario file.
pub fn stand_in_scenario() -> String {
    workspace()
        .join("tests/scenarios/stand-in.toml")
        .display()
        .to_string()
}

/// Reads the JSON file a command wrote; if it is missing or unreadable, the panic names the
/// command's exit and its output, so a failure on another machine says why.
pub fn read_output_json(path: &Path, status: &ExitStatus, output: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; the command ended with {status}; its output:\n{output}",
            path.display()
        )
    });
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Reads a summary JSON file.
pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `words`, the CEL(Rules) pipeline on test-1 in domain `d` with `out` and `json`, `extra`.
    fn want(words: &[&str], out: &Path, json: &Path, extra: &[&str]) -> Vec<String> {
        let ws = workspace();
        let pipeline = ws.join("orchestrator/pipelines/cel-rules.toml");
        let scenario = ws.join("scenarios/test-1.toml");
        let middle = [
            "--pipeline",
            pipeline.to_str().unwrap_or_default(),
            "--scenario",
            scenario.to_str().unwrap_or_default(),
            "--domain",
            "d",
            "--out",
            out.to_str().unwrap_or_default(),
            "--json",
            json.to_str().unwrap_or_default(),
        ];
        let all = words.iter().chain(&middle).chain(extra);
        all.map(|w| w.to_string()).collect()
    }

    #[test]
    fn the_bench_and_conformance_arguments_name_the_cel_rules_pipeline_on_test_1() {
        let (out, json) = (Path::new("/o"), Path::new("/j.json"));
        assert_eq!(
            cel_bench_args(60, "d", out, json, &["--cpus", "0"]),
            want(&["bench", "--frames", "60"], out, json, &["--cpus", "0"])
        );
        let scratch = Scratch::new("args");
        let (args, json) = conformance_args("memory", "d", &scratch, &["--frames", "20"], &["x"]);
        assert_eq!(json, scratch.path("report.json"));
        let extra = ["--frames", "20", "--", "x"];
        let out = scratch.path("out");
        assert_eq!(args, want(&["conformance", "memory"], &out, &json, &extra));
    }
}
