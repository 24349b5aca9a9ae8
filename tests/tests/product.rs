//! The product pipeline end to end: the real simulator, perception, memory, cognition and
//! policy processes under `cel`, with the shipped weights.

use cel_integration_tests::*;
use std::time::Duration;

fn run_agent(
    tag: &str,
    scratch: &Scratch,
    pipeline: &str,
    extra: &[&str],
) -> (serde_json::Value, String) {
    let domain = unique_domain(tag);
    let out = scratch.path(&format!("run-{tag}"));
    let pipeline = workspace().join(pipeline);
    let scenario = workspace().join("scenarios/test-1.toml");
    let mut args = cel_run_args(
        &pipeline,
        scenario.to_str().unwrap(),
        &domain,
        &out,
        &["--quiet"],
    );
    args.extend(extra.iter().map(|a| a.to_string()));
    let (status, stdout, stderr) = run_cel(&args, scratch, tag, Duration::from_secs(240));
    assert!(
        status.success(),
        "cel run failed: {status}\n{stdout}\n{stderr}"
    );
    assert_clean(&domain);
    let trajectory = std::fs::read_to_string(out.join("trajectory.csv")).expect("trajectory.csv");
    (read_json(&out.join("summary.json")), trajectory)
}

#[test]
fn the_default_agent_flies_an_episode_through_all_five_processes() {
    let scratch = Scratch::new("cel-rules");
    let (s, trajectory) = run_agent(
        "cel-rules",
        &scratch,
        "orchestrator/pipelines/cel-rules.toml",
        &["--episodes", "1", "--max-steps", "120", "--seed", "5"],
    );
    assert_eq!(s["episodes"], 1);
    let frames = s["frames"].as_u64().unwrap();
    assert!(frames > 0 && frames <= 120, "{s:#}");
    assert_eq!(s["rejected_actions"], 0);
    assert_eq!(
        s["deadline_misses"], 0,
        "lockstep with a 1 s timeout should not miss: {s:#}"
    );
    let hops: Vec<String> = s["hops"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| {
            format!(
                "{}>{}",
                h["from"].as_str().unwrap(),
                h["to"].as_str().unwrap()
            )
        })
        .collect();
    assert_eq!(
        hops,
        [
            "simulator>perception",
            "perception>memory",
            "memory>cognition",
            "cognition>policy",
            "policy>simulator"
        ]
    );
    // One line per frame with the UAV's pose and the action applied.
    assert_eq!(
        trajectory.lines().count() as u64,
        frames + 1 + 1,
        "header + frames + the final truth"
    );
}

#[test]
fn lockstep_runs_with_the_same_seeds_give_the_same_trajectory() {
    let scratch = Scratch::new("determinism");
    let args = ["--episodes", "2", "--max-steps", "90", "--seed", "11"];
    let (_, a) = run_agent(
        "det-a",
        &scratch,
        "orchestrator/pipelines/cel-rules.toml",
        &args,
    );
    let (_, b) = run_agent(
        "det-b",
        &scratch,
        "orchestrator/pipelines/cel-rules.toml",
        &args,
    );
    assert!(a.lines().count() > 100, "too short to prove anything:\n{a}");
    assert_eq!(
        a, b,
        "two lockstep runs with the same seeds flew different trajectories"
    );
    let (_, c) = run_agent(
        "det-c",
        &scratch,
        "orchestrator/pipelines/cel-rules.toml",
        &["--episodes", "2", "--max-steps", "90", "--seed", "12"],
    );
    assert_ne!(a, c, "another seed should give another trajectory");
}

#[test]
fn cel_bench_reports_the_real_pipeline_pinned_to_one_cpu() {
    let scratch = Scratch::new("bench");
    let domain = unique_domain("bench");
    let out = scratch.path("bench");
    let json = scratch.path("bench.json");
    let args = cel_bench_args(90, &domain, &out, &json, &["--cpus", "0"]);
    let (status, stdout, stderr) = run_cel(&args, &scratch, "bench", Duration::from_secs(120));
    assert!(
        status.success(),
        "cel bench failed: {status}\n{stdout}\n{stderr}"
    );
    assert_clean(&domain);
    let r = read_json(&json);
    let frames = r["frames"].as_u64().unwrap();
    assert!((90..200).contains(&frames), "{r:#}");
    assert_eq!(r["cpus"], serde_json::json!([0]));
    let e2e = &r["e2e_ms"];
    let (p50, p99, max) = (
        e2e["p50"].as_f64().unwrap(),
        e2e["p99"].as_f64().unwrap(),
        e2e["max"].as_f64().unwrap(),
    );
    assert!(p50 > 0.0 && p50 <= p99 && p99 <= max, "{e2e:#}");
    assert_eq!(r["stages"].as_array().unwrap().len(), 5, "{r:#}");
    assert_eq!(r["transport_us"].as_array().unwrap().len(), 5, "{r:#}");
    // Every applied frame is in the histogram.
    let binned: u64 = r["e2e_histogram"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .sum();
    let misses = r["deadline_misses"].as_u64().unwrap();
    assert!(binned + misses <= frames && binned > 0, "{r:#}");
    assert!(out.join("bench.md").is_file() && out.join("bench-histogram.svg").is_file());
    assert!(stdout.contains("| end to end"), "{stdout}");
}

/// The CPUs a process may run on, from `/proc/PID/status` (`Cpus_allowed_list`).
fn cpus_allowed(pid: u32) -> Option<String> {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()?
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .map(|l| l.trim().to_string())
}

#[test]
fn cel_bench_pin_stages_puts_each_stage_process_on_its_cpu_in_turn() {
    let scratch = Scratch::new("bench-pin");
    let domain = unique_domain("bench-pin");
    let out = scratch.path("bench");
    let json = scratch.path("bench.json");
    let args = cel_bench_args(240, &domain, &out, &json, &["--pin-stages"]);
    let mut cel = Proc::spawn(&bin("cel"), &args, &scratch, "bench");
    // The stages' CPUs, read from outside while they run, in data-flow order.
    let roles = ["simulator", "perception", "memory", "cognition", "policy"];
    let mut seen: Vec<Option<String>> = vec![None; roles.len()];
    let end = std::time::Instant::now() + Duration::from_secs(60);
    while seen.iter().any(Option::is_none) && std::time::Instant::now() < end {
        for pid in children_of(cel.pid()) {
            let cmdline =
                std::fs::read_to_string(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            let program = cmdline.split('\0').next().unwrap_or_default();
            if let Some(i) = roles
                .iter()
                .position(|r| program.ends_with(&format!("cel-{r}")))
            {
                seen[i] = seen[i].take().or_else(|| cpus_allowed(pid));
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = cel.wait_timeout(Duration::from_secs(120));
    assert!(
        status.is_some_and(|s| s.success()),
        "cel bench failed: {status:?}\n{}",
        cel.stderr_text()
    );
    assert_clean(&domain);
    // The CPUs this test may use, as the bench found them: stage i on the i-th in turn.
    let mine = cpus_allowed(std::process::id()).expect("own status");
    let allowed: Vec<usize> = cel_orchestrator::bench::parse_cpu_list(&mine).expect("a CPU list");
    let expected: Vec<Option<String>> = (0..roles.len())
        .map(|i| Some(allowed[i % allowed.len()].to_string()))
        .collect();
    assert_eq!(seen, expected, "per stage, in data-flow order: {roles:?}");
    let r = read_json(&json);
    assert!(
        r["stage_cpus"]
            .as_str()
            .is_some_and(|s| s.starts_with("simulator=")),
        "{r:#}"
    );
}

/// Reads a CSV file of a run directory as rows of (header -> field).
fn csv_rows(path: &std::path::Path) -> Vec<std::collections::HashMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap_or_default()
        .split(',')
        .map(str::to_string)
        .collect();
    lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(str::to_string))
                .collect()
        })
        .collect()
}

#[test]
fn the_perfect_perception_bound_shows_the_memory_the_seen_target_alone() {
    let scratch = Scratch::new("perfect-perception");
    let (s, _) = run_agent(
        "pp",
        &scratch,
        "orchestrator/pipelines/cel-rules-perfect-perception.toml",
        &["--episodes", "1", "--max-steps", "120", "--seed", "5"],
    );
    assert_eq!(s["episodes"], 1);
    let out = scratch.path("run-pp");
    let truth: std::collections::HashMap<String, _> = csv_rows(&out.join("trajectory.csv"))
        .into_iter()
        .map(|r| (r["frame"].clone(), r))
        .collect();
    let (mut seen, mut unseen) = (0, 0);
    for d in csv_rows(&out.join("decisions.csv")) {
        let Some(t) = truth.get(&d["frame"]) else {
            continue;
        };
        let peaks: u32 = d["peaks"].parse().unwrap();
        assert!(peaks <= 1, "more than the target on the map: {d:?}");
        let visible: f32 = t["visible"].parse().unwrap();
        if visible >= 0.4 && t["in_image"] == "1" {
            seen += 1;
            let col: f32 = d["lead_col"].parse().unwrap();
            let row: f32 = d["lead_row"].parse().unwrap();
            let bx: f32 = t["block_x"].parse().unwrap();
            let by: f32 = t["block_y"].parse().unwrap();
            assert!(
                (col - 0.5 - bx).abs() <= 1.0 && (row - 0.5 - by).abs() <= 1.0,
                "the memory's lead is not on the target's block: {d:?} against {t:?}"
            );
        } else {
            unseen += 1;
        }
    }
    assert!(
        seen > 60,
        "too few frames with the target seen: {seen} ({unseen} without)"
    );
}
