//! Fault tolerance through the real supervisor, with purpose-built faulty stages: crash at
//! start, crash mid-run, hang, ignore SIGTERM, and a stage built against another contract.

use cel_integration_tests::*;
use std::path::Path;
use std::time::Duration;

/// Runs `cel run` on `pipeline`; returns (exit code, summary, stderr).
fn run(
    domain: &str,
    scratch: &Scratch,
    pipeline: &Path,
    extra: &[&str],
) -> (Option<i32>, serde_json::Value, String) {
    let out = scratch.path("run");
    let scenario = stand_in_scenario();
    let mut args = cel_run_args(pipeline, &scenario, domain, &out, &["--quiet"]);
    args.extend(extra.iter().map(|a| a.to_string()));
    let (status, stdout, stderr) = run_cel(&args, scratch, "cel", Duration::from_secs(90));
    let output = format!("{stdout}\n{stderr}");
    let summary = read_output_json(&out.join("summary.json"), &status, &output);
    (status.code(), summary, output)
}

fn stage<'a>(s: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    s["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["stage"] == name)
        .expect("stage in summary")
}

#[test]
fn a_stage_that_crashes_at_start_is_retried_then_reported() {
    let domain = unique_domain("crash0");
    let scratch = Scratch::new("crash0");
    let p = loop_pipeline(&scratch, "p.toml", |t| {
        t.replace(
            "args = [\"--role\", \"perception\"]",
            "args = [\"--role\", \"perception\", \"--crash-at-start\"]\nmax_restarts = 2",
        )
    });
    let (code, s, out) = run(
        &domain,
        &scratch,
        &p,
        &["--episodes", "1", "--max-steps", "5"],
    );
    assert_eq!(code, Some(1), "{out}");
    let perception = stage(&s, "perception");
    assert_eq!(perception["starts"], 3, "{perception:#}");
    let failure = s["failure"].as_str().unwrap();
    assert!(
        failure.contains("perception") && failure.contains("gave up after 2 restarts within 60 s"),
        "{failure}"
    );
    assert!(
        out.contains("crashing at start"),
        "the stage's last words are reported: {out}"
    );
    assert_clean(&domain);
}

#[test]
fn a_stage_that_crashes_mid_run_is_restarted_and_the_run_completes() {
    let domain = unique_domain("crash1");
    let scratch = Scratch::new("crash1");
    let p = loop_pipeline(&scratch, "p.toml", |t| {
        t.replace(
            "args = [\"--role\", \"memory\"]",
            "args = [\"--role\", \"memory\", \"--crash-after\", \"50\"]",
        )
    });
    let (code, s, out) = run(
        &domain,
        &scratch,
        &p,
        &[
            "--episodes",
            "3",
            "--max-steps",
            "30",
            "--lockstep-timeout-ms",
            "150",
        ],
    );
    assert_eq!(code, Some(0), "{out}");
    assert_eq!(s["episodes"], 3);
    assert_eq!(s["restarts"], 1, "{out}");
    let memory = stage(&s, "memory");
    assert_eq!(memory["exits"][0]["reason"], "failed with exit code 1");
    assert_eq!(
        memory["recovery_ms"].as_array().unwrap().len(),
        1,
        "{memory:#}"
    );
    // The frames in flight while memory was down timed out and were held, never lost silently.
    let misses = s["deadline_misses"].as_u64().unwrap();
    assert!(misses >= 1, "a crash must cost at least one frame: {s:#}");
    assert_eq!(s["frames"], 90);
    assert_clean(&domain);
}

#[test]
fn a_hung_stage_is_detected_by_its_heartbeat_and_replaced() {
    let domain = unique_domain("hang");
    let scratch = Scratch::new("hang");
    let p = loop_pipeline(&scratch, "p.toml", |t| {
        t.replace(
            "args = [\"--role\", \"cognition\"]",
            "args = [\"--role\", \"cognition\", \"--hang-after\", \"40\"]\nheartbeat_timeout_ms = 500",
        )
    });
    let (code, s, out) = run(
        &domain,
        &scratch,
        &p,
        &[
            "--episodes",
            "2",
            "--max-steps",
            "30",
            "--lockstep-timeout-ms",
            "100",
        ],
    );
    assert_eq!(code, Some(0), "{out}");
    let cognition = stage(&s, "cognition");
    assert_eq!(cognition["restarts"], 1, "{cognition:#}");
    let reason = cognition["exits"][0]["reason"].as_str().unwrap();
    assert!(reason.contains("no heartbeat for 500 ms"), "{reason}");
    assert_eq!(s["episodes"], 2);
    assert_clean(&domain);
}

#[test]
fn a_stage_that_ignores_sigterm_is_killed_after_the_grace_period() {
    let domain = unique_domain("noterm");
    let scratch = Scratch::new("noterm");
    let p = loop_pipeline(&scratch, "p.toml", |t| {
        t.replace(
            "args = [\"--role\", \"policy\"]",
            "args = [\"--role\", \"policy\", \"--ignore-sigterm\"]",
        )
    });
    let (code, s, out) = run(
        &domain,
        &scratch,
        &p,
        &[
            "--episodes",
            "1",
            "--max-steps",
            "10",
            "--stop-grace-ms",
            "400",
        ],
    );
    assert_eq!(code, Some(0), "{out}");
    assert_eq!(s["cleanup"]["killed_after_grace"], 1, "{s:#}");
    let policy = stage(&s, "policy");
    let reason = policy["exits"][0]["reason"].as_str().unwrap();
    assert!(reason.contains("ignored SIGTERM"), "{reason}");
    assert_clean(&domain);
}

#[test]
fn a_stage_built_against_another_contract_is_reported_by_service_and_type() {
    let domain = unique_domain("contract");
    let scratch = Scratch::new("contract");
    let p = loop_pipeline(&scratch, "p.toml", |t| {
        t.replace(
            "args = [\"--role\", \"perception\"]",
            "args = [\"--role\", \"perception\", \"--wrong-type\"]",
        )
    });
    let (code, s, out) = run(
        &domain,
        &scratch,
        &p,
        &["--episodes", "1", "--max-steps", "5"],
    );
    assert_eq!(code, Some(1), "{out}");
    let perception = stage(&s, "perception");
    assert_eq!(
        perception["starts"], 1,
        "a contract mismatch is not retried"
    );
    let failure = s["failure"].as_str().unwrap();
    for needle in [
        "perception",
        &format!("cel/{domain}/similarity"),
        "cel::SimilarityMap/v1",
        "cel::SimilarityMap/v0",
    ] {
        assert!(
            failure.contains(needle),
            "'{needle}' missing from: {failure}"
        );
        assert!(
            out.contains(needle),
            "'{needle}' missing from cel's output: {out}"
        );
    }
    assert_clean(&domain);
}

#[test]
fn a_stage_whose_type_differs_in_size_or_alignment_only_is_refused_and_not_restarted() {
    // Same type name as the contract's: only the size, or only the alignment, differs.
    for (kind, mine) in [
        ("size", "'cel::SimilarityMap/v1' (1008 bytes, align 8)"),
        ("align", "'cel::SimilarityMap/v1' (1408 bytes, align 16)"),
    ] {
        let domain = unique_domain(&format!("contract-{kind}"));
        let scratch = Scratch::new("contract");
        let p = loop_pipeline(&scratch, "p.toml", |t| {
            t.replace(
                "args = [\"--role\", \"perception\"]",
                &format!("args = [\"--role\", \"perception\", \"--wrong-type\", \"{kind}\"]"),
            )
        });
        let (code, s, out) = run(
            &domain,
            &scratch,
            &p,
            &["--episodes", "1", "--max-steps", "5"],
        );
        assert_eq!(code, Some(1), "{kind}: {out}");
        assert_eq!(stage(&s, "perception")["starts"], 1, "{kind}: not retried");
        let failure = s["failure"].as_str().unwrap();
        for needle in [
            "contract mismatch",
            &format!("cel/{domain}/similarity"),
            "'cel::SimilarityMap/v1' (1408 bytes, align 8)",
            mine,
        ] {
            assert!(
                failure.contains(needle),
                "{kind}: '{needle}' missing from: {failure}"
            );
        }
        assert_clean(&domain);
    }
}

#[test]
fn every_relay_hanging_at_once_is_replaced_and_the_run_completes() {
    // All four stages behind the simulator pass frame 40 on and then stop, within microseconds
    // of each other: the supervisor must see four silent heartbeats, replace all four at once,
    // and the replacements must come up and finish the run (an eval run once failed this way,
    // with all stages restarted at once and the new ones never ready: weights/README.md).
    let domain = unique_domain("hangall");
    let scratch = Scratch::new("hangall");
    let p = loop_pipeline(&scratch, "p.toml", |t| {
        let mut t = t.to_string();
        for role in ["perception", "memory", "cognition", "policy"] {
            t = t.replace(
                &format!("args = [\"--role\", \"{role}\"]"),
                &format!(
                    "args = [\"--role\", \"{role}\", \"--hang-after-publishing\", \"40\"]\nheartbeat_timeout_ms = 500"
                ),
            );
        }
        t
    });
    let (code, s, out) = run(
        &domain,
        &scratch,
        &p,
        &[
            "--episodes",
            "2",
            "--max-steps",
            "30",
            "--lockstep-timeout-ms",
            "100",
        ],
    );
    assert_eq!(code, Some(0), "{out}");
    for role in ["perception", "memory", "cognition", "policy"] {
        let st = stage(&s, role);
        assert_eq!(st["restarts"], 1, "{role}: {st:#}");
        let reason = st["exits"][0]["reason"].as_str().unwrap();
        assert!(
            reason.contains("no heartbeat for 500 ms"),
            "{role}: {reason}"
        );
        // The replacement came up: its recovery time was measured.
        assert_eq!(
            st["recovery_ms"].as_array().map(|a| a.len()),
            Some(1),
            "{role}: {st:#}"
        );
    }
    assert_eq!(s["restarts"], 4, "{out}");
    assert_eq!(s["episodes"], 2);
    assert_eq!(s["frames"], 60);
    assert_clean(&domain);
}
