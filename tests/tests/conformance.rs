//! `cel conformance` on our five stages (all pass) and on purpose-built faulty candidates
//! (each fails the check it breaks, by name), through the real binaries.

use cel_integration_tests::*;
use cel_orchestrator::conformance::CHECKS;
use std::time::Duration;

/// Runs `cel conformance STAGE ... -- CMD` in a fresh domain; returns (exit code, report, output).
fn conformance(
    tag: &str,
    stage: &str,
    extra: &[&str],
    command: &[&str],
) -> (Option<i32>, serde_json::Value, String) {
    let domain = unique_domain(tag);
    let scratch = Scratch::new(tag);
    let (args, json) = conformance_args(stage, &domain, &scratch, extra, command);
    let (status, stdout, stderr) = run_cel(&args, &scratch, "cel", Duration::from_secs(120));
    let report = if json.is_file() {
        read_json(&json)
    } else {
        serde_json::Value::Null
    };
    assert_clean(&domain);
    (status.code(), report, format!("{stdout}\n{stderr}"))
}

fn check<'a>(report: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    report["checks"]
        .as_array()
        .and_then(|c| c.iter().find(|c| c["name"] == name))
        .unwrap_or_else(|| panic!("no check '{name}' in {report:#}"))
}

#[test]
fn all_five_of_our_stages_pass_conformance() {
    for stage in ["simulator", "perception", "memory", "cognition", "policy"] {
        // The budget is the frame period by default; here the tests of this binary share two
        // cores (and CI builds beside them), so a slower answer is not the contract's failure.
        let (code, report, out) = conformance(
            &format!("ok-{stage}"),
            stage,
            &["--frames", "20", "--budget-ms", "100"],
            &[],
        );
        assert_eq!(code, Some(0), "{stage}: {out}");
        assert_eq!(report["passed"], true, "{stage}: {report:#}");
        for name in CHECKS {
            assert_eq!(
                check(&report, name)["status"],
                "pass",
                "{stage} {name}: {out}"
            );
        }
        assert!(report["inputs_sent"].as_u64().unwrap() >= 20, "{report:#}");
        assert!(report["heartbeats"].as_u64().unwrap() >= 3, "{report:#}");
        assert!(out.contains("conformant: all 12 checks pass"), "{out}");
    }
}

#[test]
fn a_candidate_that_never_heartbeats_fails_the_heartbeat_check() {
    let rogue = bin("cel-test-rogue").display().to_string();
    let (code, report, out) = conformance(
        "nohb",
        "memory",
        &["--frames", "10", "--startup-timeout-s", "2"],
        &[&rogue, "--fault", "no-heartbeat"],
    );
    assert_eq!(code, Some(1), "{out}");
    let hb = check(&report, "heartbeat");
    assert_eq!(hb["status"], "fail", "{report:#}");
    assert!(
        hb["detail"].as_str().unwrap().contains("no heartbeat"),
        "{hb:#}"
    );
    // It answers correctly: only the heartbeat is named.
    assert_eq!(check(&report, "answers")["status"], "pass", "{out}");
    assert_eq!(check(&report, "header")["status"], "pass", "{out}");
    assert!(out.contains("FAIL  heartbeat"), "{out}");
    assert!(out.contains("NOT conformant"), "{out}");
}

#[test]
fn a_candidate_answering_with_wrong_frame_ids_fails_the_answers_check() {
    let rogue = bin("cel-test-rogue").display().to_string();
    let (code, report, out) = conformance(
        "wrongid",
        "memory",
        &["--frames", "10"],
        &[&rogue, "--fault", "wrong-frame-id"],
    );
    assert_eq!(code, Some(1), "{out}");
    let answers = check(&report, "answers");
    assert_eq!(answers["status"], "fail", "{report:#}");
    let detail = answers["detail"].as_str().unwrap();
    assert!(
        detail.contains("frame ids no input had") && detail.contains("got no answer"),
        "{detail}"
    );
    assert_eq!(check(&report, "heartbeat")["status"], "pass", "{out}");
    assert!(out.contains("FAIL  answers"), "{out}");
}

#[test]
fn a_candidate_with_a_mismatched_type_fails_the_types_check_naming_both() {
    let relay = bin("cel-test-relay").display().to_string();
    for (kind, needles) in [
        (
            "version",
            vec![
                "'cel::SimilarityMap/v0' (1408 B, align 8)",
                "'cel::SimilarityMap/v1' (1408 B, align 8)",
            ],
        ),
        (
            "size",
            vec![
                "'cel::SimilarityMap/v1' (1008 B, align 8)",
                "'cel::SimilarityMap/v1' (1408 B, align 8)",
            ],
        ),
        (
            "align",
            vec![
                "'cel::SimilarityMap/v1' (1408 B, align 16)",
                "'cel::SimilarityMap/v1' (1408 B, align 8)",
            ],
        ),
    ] {
        let (code, report, out) = conformance(
            &format!("type-{kind}"),
            "perception",
            // The stand-in never opens templates: do not wait long for it.
            &["--frames", "5", "--startup-timeout-s", "3"],
            &[&relay, "--role", "perception", "--wrong-type", kind],
        );
        assert_eq!(code, Some(1), "{kind}: {out}");
        let types = check(&report, "types");
        assert_eq!(types["status"], "fail", "{kind}: {report:#}");
        let detail = types["detail"].as_str().unwrap();
        assert!(
            detail.contains("/similarity: the candidate's type is"),
            "{detail}"
        );
        for n in needles {
            assert!(detail.contains(n), "{kind}: '{n}' missing from: {detail}");
        }
        // The harness cannot join a service of another type: the rest is not checked.
        assert_eq!(check(&report, "answers")["status"], "skipped", "{kind}");
        assert_eq!(check(&report, "sigterm")["status"], "pass", "{kind}: {out}");
    }
}

#[test]
fn bad_input_exits_2_with_a_clear_error() {
    let (code, _, out) = conformance("bad1", "planner", &[], &[]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("'planner' is not a stage"), "{out}");
    let (code, _, out) = conformance("bad2", "perception", &[], &["no-such-program-cel"]);
    assert_eq!(code, Some(2), "{out}");
    assert!(
        out.contains("command 'no-such-program-cel' not found"),
        "{out}"
    );
    let (code, _, out) = conformance("bad3", "memory", &["--frames", "0"], &[]);
    assert_eq!(code, Some(2), "{out}");
    assert!(!out.contains("panicked"), "{out}");
}
