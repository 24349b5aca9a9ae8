//! The Python perception (examples/python-perception) as a drop-in stage: it passes
//! `cel conformance perception`, flies a whole lockstep episode in place of ours, and a Python
//! stage whose types drift from the contract is refused (exit 3, not restarted).
//!
//! Needs python3 with the iceoryx2 0.10.0 and numpy modules (`.ci/run` installs them). Where
//! they are missing locally the tests say so and pass without running.

use cel_integration_tests::*;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

fn script() -> PathBuf {
    workspace().join("examples/python-perception/perception.py")
}

/// Whether python3 with iceoryx2 0.10.0 and numpy is here; says why not on stderr.
fn python_ready(test: &str) -> bool {
    let out = Command::new("python3")
        .args([
            "-c",
            "import importlib.metadata as m, numpy, iceoryx2; print(m.version('iceoryx2'))",
        ])
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let v = String::from_utf8_lossy(&o.stdout).trim().to_string();
            if v == "0.10.0" {
                return true;
            }
            eprintln!("SKIPPED {test}: python3 has iceoryx2 {v}, not 0.10.0 (pip install iceoryx2==0.10.0 numpy)");
            false
        }
        Ok(o) => {
            eprintln!(
                "SKIPPED {test}: python3 lacks iceoryx2 or numpy (pip install iceoryx2==0.10.0 numpy): {}",
                String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")
            );
            false
        }
        Err(e) => {
            eprintln!("SKIPPED {test}: no python3 ({e})");
            false
        }
    }
}

/// `cel run` of one lockstep CEL(Rules) episode on test-1 of at most `max_steps`, with
/// perception replaced by `stage` (`perception=COMMAND`).
fn one_episode_args(
    domain: &str,
    out: &std::path::Path,
    max_steps: &str,
    stage: &str,
) -> Vec<String> {
    let ws = workspace();
    cel_run_args(
        &ws.join("orchestrator/pipelines/cel-rules.toml"),
        &ws.join("scenarios/test-1.toml").display().to_string(),
        domain,
        out,
        &[
            "--episodes",
            "1",
            "--max-steps",
            max_steps,
            "--quiet",
            "--stage",
            stage,
        ],
    )
}

#[test]
fn the_python_perception_passes_conformance() {
    if !python_ready("the_python_perception_passes_conformance") {
        return;
    }
    let domain = unique_domain("pyconf");
    let scratch = Scratch::new("pyconf");
    let script = script().display().to_string();
    let (args, json) = conformance_args(
        "perception",
        &domain,
        &scratch,
        &["--frames", "30"],
        &["python3", &script],
    );
    let (status, stdout, stderr) = run_cel(&args, &scratch, "cel", Duration::from_secs(120));
    let out = format!("{stdout}\n{stderr}");
    assert_eq!(status.code(), Some(0), "{out}");
    let report = read_json(&json);
    assert_eq!(report["passed"], true, "{report:#}");
    assert_eq!(report["answers"].as_u64().map(|n| n >= 30), Some(true));
    let log = std::fs::read_to_string(scratch.path("out/logs/perception.log")).unwrap_or_default();
    assert!(log.contains("templates generation 1: 8 in use"), "{log}");
    assert_clean(&domain);
}

#[test]
fn the_python_perception_flies_a_lockstep_episode_in_place_of_ours() {
    if !python_ready("the_python_perception_flies_a_lockstep_episode_in_place_of_ours") {
        return;
    }
    let domain = unique_domain("pyrun");
    let scratch = Scratch::new("pyrun");
    let out = scratch.path("run");
    let command = format!("perception=python3 {}", script().display());
    let args = one_episode_args(&domain, &out, "90", &command);
    let (status, stdout, stderr) = run_cel(&args, &scratch, "cel", Duration::from_secs(120));
    let text = format!("{stdout}\n{stderr}");
    assert_eq!(status.code(), Some(0), "{text}");
    let s = read_json(&out.join("summary.json"));
    assert_eq!(s["episodes"], 1, "{s:#}");
    assert!(s["failure"].is_null(), "{s:#}");
    let perception = s["stages"]
        .as_array()
        .and_then(|st| st.iter().find(|x| x["stage"] == "perception"))
        .expect("perception in summary");
    assert!(
        perception["command"]
            .as_str()
            .unwrap()
            .contains("perception.py"),
        "{perception:#}"
    );
    assert_eq!(perception["restarts"], 0, "{perception:#}");
    // Every applied action went through the Python stage: the trace timed it on each frame.
    let frames = s["frames"].as_u64().unwrap();
    assert!(frames >= 30, "{s:#}");
    assert_eq!(s["deadline_misses"], 0, "{s:#}");
    let timed = perception["latency_us"]["count"].as_u64().unwrap_or(0);
    assert!(
        timed + 1 >= frames,
        "{timed} of {frames} frames timed: {perception:#}"
    );
    assert_clean(&domain);
}

#[test]
fn a_python_stage_whose_types_drift_from_the_contract_is_refused_and_not_restarted() {
    if !python_ready(
        "a_python_stage_whose_types_drift_from_the_contract_is_refused_and_not_restarted",
    ) {
        return;
    }
    // The contract as `cel contract --json` gives it, with the similarity map one field
    // longer: the Python structs no longer match it.
    let scratch = Scratch::new("pydrift");
    let contract = Command::new(bin("cel"))
        .args(["contract", "--json"])
        .output()
        .expect("cel contract");
    let mut v: serde_json::Value = serde_json::from_slice(&contract.stdout).expect("json");
    for t in v["types"].as_array_mut().unwrap() {
        if t["name"] == "SimilarityMap" {
            t["size"] = serde_json::json!(1416);
        }
    }
    let doctored = scratch.path("contract.json");
    std::fs::write(&doctored, v.to_string()).expect("write");
    let domain = unique_domain("pydrift");
    let out = scratch.path("run");
    let command = format!(
        "perception=python3 {} --contract {}",
        script().display(),
        doctored.display()
    );
    let args = one_episode_args(&domain, &out, "10", &command);
    let (status, stdout, stderr) = run_cel(&args, &scratch, "cel", Duration::from_secs(90));
    let text = format!("{stdout}\n{stderr}");
    assert_eq!(status.code(), Some(1), "{text}");
    let s = read_json(&out.join("summary.json"));
    let failure = s["failure"].as_str().unwrap_or_default();
    for needle in [
        "perception",
        "contract mismatch",
        "contract drift",
        "SimilarityMap: 1408 B align 8 here, 1416 B",
    ] {
        assert!(
            failure.contains(needle),
            "'{needle}' missing from: {failure}"
        );
    }
    let perception = s["stages"]
        .as_array()
        .and_then(|st| st.iter().find(|x| x["stage"] == "perception"))
        .expect("perception in summary");
    assert_eq!(
        perception["starts"], 1,
        "a contract mismatch is not retried"
    );
    assert_clean(&domain);
}
