//! End-to-end latency harness: the 5-process loop at 30 fps through the real supervisor, and
//! the CPU an idle stage costs. Prints a Markdown report (docs/benchmarks.md keeps one).
//!
//!     cargo build --release --workspace
//!     target/release/cel-bench-loop --frames 900 --idle-seconds 10
//!
//! The loop is the transport with test stand-ins in each role (a 480x480 RGB frame, a 15x15
//! map, and the small messages after it): it measures iceoryx2, the stage runtime and the
//! supervisor, not the CEL algorithms.

use cel_benches::hop::bin;
use clap::Parser;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

#[derive(Parser)]
#[command(about = "5-process loop latency and idle-stage CPU")]
struct Args {
    /// Frames in the realtime run (30 per second).
    #[arg(long, default_value_t = 900)]
    frames: u32,
    /// Seconds to watch an idle stage.
    #[arg(long, default_value_t = 10)]
    idle_seconds: u64,
    /// Also write the run's summary JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn cpu_ticks(pid: u32) -> u64 {
    cel_orchestrator::supervisor::proc_cpu_ticks(pid).unwrap_or(0)
}

fn idle_stage_cpu(seconds: u64) -> f64 {
    let domain = format!("bench-idle-{}", std::process::id());
    let mut child = Command::new(bin("cel-test-relay"))
        .args([
            "--role",
            "memory",
            "--domain",
            &domain,
            "--log-level",
            "warn",
        ])
        .stdin(Stdio::null())
        .spawn()
        .expect("cel-test-relay (cargo build --release --workspace)");
    std::thread::sleep(Duration::from_secs(1));
    let t0 = cpu_ticks(child.id());
    std::thread::sleep(Duration::from_secs(seconds));
    let t1 = cpu_ticks(child.id());
    // SAFETY: kill has no memory-safety preconditions.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
    if let Ok(d) = shared_types::Domain::new(&domain) {
        if let Ok(c) = d.iceoryx_config() {
            cel_orchestrator::cleanup::clean_domain(&d, &c);
        }
    }
    100.0 * (t1 - t0) as f64
        / cel_orchestrator::supervisor::clock_ticks_per_second()
        / seconds as f64
}

fn main() {
    let args = Args::parse();
    let pct = |v: &[u64]| cel_orchestrator::metrics::percentiles(v, 1e3);
    println!("One hop, two processes, one message in flight (one-way, from trace stamps)\n");
    println!("| hop | pacing | p50 us | p99 us |");
    println!("|---|---|---:|---:|");
    for (payload, back_label) in [
        (
            cel_benches::hop::HopPayload::Frame {
                width: 480,
                height: 480,
            },
            "SimilarityMap 15x15 f32 (reply)",
        ),
        (cel_benches::hop::HopPayload::Map, "FusedState (reply)"),
    ] {
        for (gap, pacing) in [(0u64, "back to back"), (33_333, "30 Hz")] {
            let n = if gap == 0 { 5000 } else { 300 };
            let hops = cel_benches::hop::iceoryx(payload, n, gap).expect("one hop");
            let (o, b) = (pct(&hops.out_ns), pct(&hops.back_ns));
            println!(
                "| {} | {pacing} | {:.1} | {:.1} |",
                payload.label(),
                o.p50,
                o.p99
            );
            println!("| {back_label} | {pacing} | {:.1} | {:.1} |", b.p50, b.p99);
        }
    }
    println!();
    let idle = idle_stage_cpu(args.idle_seconds);

    let scratch = std::env::temp_dir().join(format!("cel-bench-loop-{}", std::process::id()));
    let json = scratch.join("summary.json");
    let frames = args.frames.to_string();
    let status = Command::new(bin("cel"))
        .args([
            "run",
            "--mode",
            "realtime",
            "--episodes",
            "1",
            "--quiet",
            "--max-steps",
            &frames,
        ])
        .arg("--pipeline")
        .arg(workspace().join("tests/pipelines/loop.toml"))
        .arg("--scenario")
        .arg(workspace().join("tests/scenarios/stand-in.toml"))
        .arg("--out")
        .arg(scratch.join("run"))
        .arg("--json")
        .arg(&json)
        .stdout(Stdio::null())
        .status()
        .expect("cel (cargo build --release --workspace)");
    assert!(status.success(), "cel run failed");
    let text = std::fs::read_to_string(&json).unwrap();
    if let Some(p) = &args.json {
        std::fs::write(p, &text).unwrap();
    }
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    let _ = std::fs::remove_dir_all(&scratch);

    println!("5-process loop, realtime 30 fps, {} frames (480x480 RGB frame = 691,200 bytes, then a 15x15 f32 map and the small messages)\n", s["frames"]);
    println!("| hop | payload | p50 us | p99 us |");
    println!("|---|---|---:|---:|");
    for h in s["hops"].as_array().unwrap() {
        let payload = match h["from"].as_str().unwrap() {
            "simulator" => "Frame 921,912 B (691,200 used)",
            "perception" => "SimilarityMap 1,408 B",
            "memory" => "FusedState",
            "cognition" => "Decision",
            _ => "Action 240 B",
        };
        println!(
            "| {} -> {} | {payload} | {:.1} | {:.1} |",
            h["from"].as_str().unwrap(),
            h["to"].as_str().unwrap(),
            h["latency_us"]["p50"].as_f64().unwrap(),
            h["latency_us"]["p99"].as_f64().unwrap()
        );
    }
    println!(
        "\nloop (capture to action applied): p50 {:.3} ms, p99 {:.3} ms; deadline misses {} of {}\n",
        s["e2e_ms"]["p50"].as_f64().unwrap(),
        s["e2e_ms"]["p99"].as_f64().unwrap(),
        s["deadline_misses"],
        s["frames"]
    );
    println!("| process | CPU % of one core | work p50 us |");
    println!("|---|---:|---:|");
    for st in s["stages"].as_array().unwrap() {
        println!(
            "| {} | {:.2} | {:.1} |",
            st["stage"].as_str().unwrap(),
            st["cpu_percent"].as_f64().unwrap(),
            st["latency_us"]["p50"].as_f64().unwrap()
        );
    }
    println!(
        "\nidle stage (no traffic, 10 Hz heartbeat) over {} s: {:.2} % of one core",
        args.idle_seconds, idle
    );
}
