//! The `cel-memory` process end to end: similarity maps in on `similarity`, fused states out
//! on `fused` with the memory's trace stamp, a clean stop on SIGTERM.

use cel_memory::synthetic::{generate, SceneConfig};
use cel_stage::log::Level;
use cel_stage::{CommonArgs, Input, Output, Stage};
use shared_types::{monotonic_ns, FusedState, SimilarityMap, StageId, HISTORY};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct Memory(Child);

impl Drop for Memory {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn reply(
    input: &Input<FusedState>,
    frame_id: u64,
    episode: u32,
    timeout: Duration,
) -> Option<Box<FusedState>> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        let _ = input.timed_wait(Duration::from_millis(20));
        while let Ok(Some(f)) = input.take_latest() {
            if f.header.frame_id == frame_id && f.header.episode == episode {
                return Some(Box::new(*f));
            }
        }
    }
    None
}

#[test]
fn the_stage_fuses_similarity_maps_into_fused_states_and_stops_on_sigterm() {
    let domain = format!(
        "t-memory-{}-{:x}",
        std::process::id(),
        monotonic_ns() & 0xffff_ffff
    );
    let dir = std::env::temp_dir().join(format!("cel-{domain}"));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let config = dir.join("memory.toml");
    std::fs::write(&config, "[stage]\npassthrough = false\n").expect("config");
    let args = CommonArgs {
        domain: domain.clone(),
        config: None,
        log_level: Level::Warn,
        heartbeat_ms: 100,
    };
    let stage = Stage::start(StageId::Supervisor, "memory-test", &args).expect("test node");
    let output: Output<SimilarityMap> = stage.output().expect("similarity publisher");
    let input: Input<FusedState> = stage.input().expect("fused subscriber");
    let mut child = Memory(
        Command::new(env!("CARGO_BIN_EXE_cel-memory"))
            .args(["--domain", &domain, "--log-level", "warn", "--config"])
            .arg(&config)
            .stdin(Stdio::null())
            .spawn()
            .expect("spawn cel-memory"),
    );

    let mut frames = generate(&SceneConfig {
        frames: 30,
        ..SceneConfig::interference(13)
    });
    // Warm up in a throw-away episode until the stage answers (its subscriber may not exist
    // before the first maps are sent).
    let mut warm = frames[0].map;
    warm.header.episode = 99;
    let mut answered = false;
    for id in 0..100 {
        warm.header.frame_id = id;
        output
            .publish(warm.header, None, |m| *m = warm)
            .expect("publish");
        if reply(&input, id, 99, Duration::from_millis(100)).is_some() {
            answered = true;
            break;
        }
    }
    assert!(answered, "cel-memory never answered");

    let mut last = None;
    for f in frames.iter_mut() {
        let sent = monotonic_ns();
        output
            .publish(f.map.header, Some(sent), |m| *m = f.map)
            .expect("publish");
        let fused = reply(
            &input,
            f.map.header.frame_id,
            f.map.header.episode,
            Duration::from_secs(3),
        )
        .unwrap_or_else(|| panic!("no fused state for frame {}", f.map.header.frame_id));
        assert_eq!(fused.raw, f.map.values);
        assert_eq!(fused.pose, f.map.pose);
        let stamps = fused.header.trace.stamps();
        let memory = stamps.last().expect("a trace stamp");
        assert_eq!(memory.stage, StageId::Memory as u32);
        assert!(memory.recv_ns >= sent && memory.send_ns >= memory.recv_ns);
        last = Some(fused);
    }
    let last = last.expect("frames were sent");
    assert_eq!(
        last.history_len as usize, HISTORY,
        "the episode change reset the warm-up"
    );
    assert_eq!(last.passthrough, 0);
    assert_ne!(last.fused, last.raw, "fake peak elimination ran");
    assert_eq!(last.landmark.valid, 1);

    // SAFETY: kill has no memory-safety preconditions; the pid is our live child.
    unsafe { libc::kill(child.0.id() as i32, libc::SIGTERM) };
    let end = Instant::now() + Duration::from_secs(5);
    let status = loop {
        if let Some(s) = child.0.try_wait().expect("wait") {
            break s;
        }
        assert!(Instant::now() < end, "cel-memory did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "exit status {status}");
    drop((input, output, stage));
    let _ = std::fs::remove_dir_all(&dir);
    // A clean exit still leaves iceoryx2's per-prefix management file: remove this domain's.
    let d = shared_types::Domain::new(&domain).expect("domain");
    let root = d
        .iceoryx_config()
        .expect("config")
        .global
        .root_path()
        .to_string();
    let mut left = Vec::new();
    remove_prefixed(
        std::path::Path::new("/dev/shm"),
        &d.file_prefix(),
        &mut left,
    );
    remove_prefixed(std::path::Path::new(&root), &d.file_prefix(), &mut left);
    assert!(left.is_empty(), "could not remove {left:?}");
}

/// Removes the files named `prefix*` under `dir` (recursively); collects those that resist.
fn remove_prefixed(dir: &std::path::Path, prefix: &str, left: &mut Vec<std::path::PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            remove_prefixed(&path, prefix, left);
        } else if entry.file_name().to_string_lossy().starts_with(prefix)
            && std::fs::remove_file(&path).is_err()
        {
            left.push(path);
        }
    }
}
