//! `cel chaos` on the real pipeline: every stage killed once mid-run, a stage hung, and the
//! report says each was detected and replaced, the run completed and nothing was left behind.

use cel_integration_tests::*;
use std::time::Duration;

fn chaos(tag: &str, extra: &[&str]) -> (std::process::ExitStatus, serde_json::Value, String) {
    let scratch = Scratch::new(tag);
    let domain = unique_domain(tag);
    let out = scratch.path("run");
    let json = scratch.path("chaos.json");
    let pipeline = workspace().join("orchestrator/pipelines/cel-rules.toml");
    let scenario = workspace().join("scenarios/test-1.toml");
    let mut args: Vec<String> = [
        "chaos",
        "--pipeline",
        pipeline.to_str().unwrap(),
        "--scenario",
        scenario.to_str().unwrap(),
        "--domain",
        &domain,
        "--out",
        out.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    let (status, stdout, stderr) = run_cel(&args, &scratch, tag, Duration::from_secs(240));
    assert_clean(&domain);
    let report = read_json(&json);
    (status, report, format!("{stdout}\n{stderr}"))
}

#[test]
fn every_stage_killed_mid_run_is_detected_and_replaced_and_the_run_completes() {
    let (status, r, out) = chaos(
        "chaos-kill",
        &[
            "--kill",
            "perception,memory,cognition,policy,simulator",
            "--every",
            "1.5",
        ],
    );
    assert!(status.success(), "{out}");
    let faults = r["faults"].as_array().unwrap();
    let stages: Vec<&str> = faults
        .iter()
        .map(|f| f["stage"].as_str().unwrap())
        .collect();
    for s in ["simulator", "perception", "memory", "cognition", "policy"] {
        assert!(stages.contains(&s), "{s} was not hit: {r:#}");
    }
    for f in faults {
        assert_eq!(f["recovered"], true, "{f:#}");
        assert!(f["detect_ms"].as_f64().unwrap() < 1000.0, "{f:#}");
        // The replacement works, not only starts: it published, and an action computed
        // after the fault was applied (a perception restarted mid-episode gets the
        // episode's templates; a memory's or cognition's gets the world map).
        assert!(f["first_output_ms"].is_number(), "{f:#}");
        assert!(f["control_back_ms"].is_number(), "{f:#}");
        assert!(f["frames_lost"].is_number(), "{f:#}");
    }
    assert_eq!(r["run_completed"], true, "{r:#}");
    assert_eq!(r["leaked_files"], 0);
    assert_eq!(r["orphan_processes"], 0);
}

#[test]
fn a_stopped_stage_holding_an_input_is_declared_hung_by_the_input_deadline_and_replaced() {
    let (status, r, out) = chaos(
        "chaos-deadline",
        &[
            "--kill",
            "perception,cognition",
            "--signals",
            "stop",
            "--every",
            "2",
        ],
    );
    assert!(status.success(), "{out}");
    let faults = r["faults"].as_array().unwrap();
    assert_eq!(faults.len(), 2, "{r:#}");
    for f in faults {
        assert_eq!(f["recovered"], true, "{f:#}");
        assert!(
            f["reason"].as_str().unwrap().contains("held an input"),
            "{f:#}"
        );
        // The 250 ms deadline, well before the 500 ms heartbeat timeout would fire.
        let detect = f["detect_ms"].as_f64().unwrap();
        assert!((200.0..3000.0).contains(&detect), "{f:#}");
        assert!(f["control_back_ms"].is_number(), "{f:#}");
    }
    assert_eq!(r["run_completed"], true, "{r:#}");
}

#[test]
fn a_stopped_stage_is_declared_hung_by_its_heartbeat_and_replaced() {
    // The input deadline far off: the heartbeat must find the hang on its own.
    let (status, r, out) = chaos(
        "chaos-stop",
        &[
            "--kill",
            "memory",
            "--signals",
            "stop",
            "--rounds",
            "2",
            "--every",
            "2",
            "--input-deadline-ms",
            "60000",
        ],
    );
    assert!(status.success(), "{out}");
    let faults = r["faults"].as_array().unwrap();
    assert_eq!(faults.len(), 2, "{r:#}");
    for f in faults {
        assert_eq!(f["signal"], "stop", "{r:#}");
        assert_eq!(f["recovered"], true, "{f:#}");
        assert!(
            f["reason"].as_str().unwrap().contains("no heartbeat"),
            "{f:#}"
        );
        // Declared hung after the 500 ms timeout, not much later.
        let detect = f["detect_ms"].as_f64().unwrap();
        assert!((400.0..3000.0).contains(&detect), "{f:#}");
    }
    assert_eq!(r["run_completed"], true, "{r:#}");
}
