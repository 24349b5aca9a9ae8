//! MCAP recording (docs/recording.md): what `cel run --record` writes, read back with the
//! Python `mcap` package (PyPI; `.ci/run` installs it with `mcap-protobuf-support`), and a
//! recorder killed with SIGKILL leaving a file that reads up to its last chunk. Where python3
//! lacks the packages the tests say so and pass without running.

use cel_integration_tests::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn python_mcap_ready(test: &str) -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import mcap, mcap_protobuf"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("SKIPPED {test}: python3 lacks mcap or mcap_protobuf (pip install mcap mcap-protobuf-support)");
    }
    ok
}

/// What tests/scripts/read_mcap.py found in `path`.
fn read_back(path: &Path) -> serde_json::Value {
    let o = Command::new("python3")
        .arg(workspace().join("tests/scripts/read_mcap.py"))
        .arg(path)
        .output()
        .expect("python3");
    assert!(
        o.status.success(),
        "read_mcap.py failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("read_mcap.py prints JSON")
}

/// One recorded `cel run` episode of CEL(Rules) on test-1 in a scratch directory of its own:
/// the scratch, the domain, the run directory, the recording and `cel run`'s arguments.
struct RecordedRun {
    scratch: Scratch,
    domain: String,
    out: PathBuf,
    mcap: PathBuf,
    args: Vec<String>,
}

impl RecordedRun {
    fn new(tag: &str, extra: &[&str]) -> RecordedRun {
        let scratch = Scratch::new(tag);
        let domain = unique_domain(tag);
        let out = scratch.path("run");
        let mcap = scratch.path("run.mcap");
        let ws = workspace();
        let rec = mcap.display().to_string();
        let mut a: Vec<&str> = vec!["--episodes", "1", "--quiet", "--record", &rec];
        a.extend_from_slice(extra);
        let args = cel_run_args(
            &ws.join("orchestrator/pipelines/cel-rules.toml"),
            &ws.join("scenarios/test-1.toml").display().to_string(),
            &domain,
            &out,
            &a,
        );
        RecordedRun {
            scratch,
            domain,
            out,
            mcap,
            args,
        }
    }
}

#[test]
fn a_recorded_run_has_every_channel_with_its_foxglove_schema_and_a_decoded_image() {
    let test = "a_recorded_run_has_every_channel_with_its_foxglove_schema_and_a_decoded_image";
    if !python_mcap_ready(test) {
        return;
    }
    let RecordedRun {
        scratch,
        domain,
        out,
        mcap,
        args,
    } = RecordedRun::new("rec-full", &["--max-steps", "150", "--record-every", "10"]);
    let (status, stdout, stderr) = run_cel(&args, &scratch, "rec-full", Duration::from_secs(120));
    assert!(status.code().is_some(), "{stdout}\n{stderr}");
    assert_clean(&domain);
    let r = read_back(&mcap);
    assert_eq!(r["complete"], true, "{r:#}");
    let topics = &r["topics"];
    for (topic, schema) in [
        ("/camera/image", "foxglove.RawImage"),
        ("/perception/similarity", "foxglove.Grid"),
        ("/memory/fused", "foxglove.Grid"),
        ("/tf", "foxglove.FrameTransform"),
        ("/world", "foxglove.SceneUpdate"),
        ("/events", "foxglove.Log"),
        ("/cognition/decision", "cel.Decision"),
        ("/policy/action", "cel.Action"),
        ("/truth/episode", "cel.EpisodeState"),
        ("/latency", "cel.Latency"),
    ] {
        assert_eq!(topics[topic]["schema"], schema, "{topic}: {r:#}");
        assert!(
            topics[topic]["messages"].as_u64().unwrap() > 0,
            "{topic}: {r:#}"
        );
    }
    // With --record, every sample of the small services byte for byte, for `cel replay`,
    // and the stages' configuration files.
    for (service, type_name) in [
        ("similarity", "cel::SimilarityMap/v1"),
        ("fused", "cel::FusedState/v2"),
        ("decision", "cel::Decision/v1"),
        ("action", "cel::Action/v1"),
        ("world", "cel::WorldMap/v2"),
    ] {
        let t = &topics[format!("/cel/contract/{service}")];
        assert_eq!(
            (&t["schema"], &t["encoding"]),
            (&type_name.into(), &"cel-repr-c".into()),
            "{service}: {r:#}"
        );
    }
    for stage in ["simulator", "perception", "memory", "cognition", "policy"] {
        let name = serde_json::Value::from(format!("config/{stage}.toml"));
        assert!(
            r["attachments"].as_array().unwrap().contains(&name),
            "{name}: {r:#}"
        );
    }
    // Lockstep: every frame's truth and map arrive; every 10th image is written.
    let steps = topics["/truth/episode"]["messages"].as_u64().unwrap();
    assert!((140..=152).contains(&steps), "{r:#}");
    let images = topics["/camera/image"]["messages"].as_u64().unwrap();
    assert!(
        (steps / 10).abs_diff(images) <= 1,
        "{images} images of {steps} frames"
    );
    assert_eq!(topics["/tf"]["messages"].as_u64().unwrap(), 2 * steps);
    assert_eq!(
        topics["/cel/contract/fused"]["messages"].as_u64().unwrap(),
        topics["/memory/fused"]["messages"].as_u64().unwrap()
    );
    let img = &r["first_image"];
    assert_eq!(
        (&img["width"], &img["height"], &img["encoding"]),
        (&480.into(), &480.into(), &"rgb8".into())
    );
    assert_eq!(img["bytes"], 480 * 480 * 3);
    assert!(img["nonzero"].as_u64().unwrap() > 0, "a picture, not zeros");
    // The run's summary counts the same messages.
    let summary = read_json(&out.join("summary.json"));
    let total: u64 = topics
        .as_object()
        .unwrap()
        .values()
        .map(|t| t["messages"].as_u64().unwrap())
        .sum();
    assert_eq!(
        summary["recording"]["stats"]["messages"], total,
        "{summary:#}"
    );
}

#[test]
fn a_recorder_killed_with_sigkill_leaves_a_file_that_reads_up_to_its_last_chunk() {
    let test = "a_recorder_killed_with_sigkill_leaves_a_file_that_reads_up_to_its_last_chunk";
    if !python_mcap_ready(test) {
        return;
    }
    let RecordedRun {
        scratch,
        domain,
        mcap,
        args,
        ..
    } = RecordedRun::new("rec-kill", &["--mode", "realtime", "--max-steps", "240"]);
    let mut cel = Proc::spawn(&bin("cel"), &args, &scratch, "rec-kill");
    // Once the recording has flushed a few chunks, kill the recorder.
    let deadline = Instant::now() + Duration::from_secs(60);
    let recorder = loop {
        let found = children_of(cel.pid()).into_iter().find(|&pid| {
            std::fs::read_to_string(format!("/proc/{pid}/comm"))
                .is_ok_and(|c| c.trim() == "cel-recorder")
        });
        let big = std::fs::metadata(&mcap).is_ok_and(|m| m.len() > 3_000_000);
        if let (Some(pid), true) = (found, big) {
            break pid;
        }
        assert!(Instant::now() < deadline, "no recording under way");
        std::thread::sleep(Duration::from_millis(50));
    };
    // SAFETY: kill(2) on a child of the cel process this test started.
    unsafe {
        libc::kill(recorder as libc::pid_t, libc::SIGKILL);
    }
    let status = cel
        .wait_timeout(Duration::from_secs(60))
        .expect("the run goes on without its recorder and ends");
    assert!(status.code().is_some(), "{}", cel.stderr_text());
    assert!(
        cel.stderr_text().contains("recorder"),
        "the run says the recording was cut: {}",
        cel.stderr_text()
    );
    assert_clean(&domain);
    let r = read_back(&mcap);
    assert_eq!(r["complete"], false, "{r:#}");
    let topics = &r["topics"];
    for topic in ["/camera/image", "/truth/episode", "/memory/fused"] {
        assert!(
            topics[topic]["messages"].as_u64().unwrap_or(0) > 0,
            "{topic} reads back: {r:#}"
        );
    }
}

/// `cel replay REC --stage STAGE [extra]` in a fresh domain of its own: exit code, report.
fn replay(
    scratch: &Scratch,
    rec: &Path,
    stage: &str,
    tag: &str,
    extra: &[&str],
) -> (Option<i32>, serde_json::Value, String) {
    let domain = unique_domain(tag);
    let json = scratch.path(&format!("{tag}.json"));
    let mut args: Vec<String> = vec![
        "replay".into(),
        rec.display().to_string(),
        "--stage".into(),
        stage.into(),
        "--domain".into(),
        domain.clone(),
        "--out".into(),
        scratch.path(tag).display().to_string(),
        "--json".into(),
        json.display().to_string(),
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    let (status, stdout, stderr) = run_cel(&args, scratch, tag, Duration::from_secs(120));
    assert_clean(&domain);
    let report = std::fs::read_to_string(&json)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    (status.code(), report, format!("{stdout}\n{stderr}"))
}

#[test]
fn a_recorded_episode_replays_into_memory_cognition_and_policy_exactly_and_a_changed_memory_is_caught(
) {
    let RecordedRun {
        scratch,
        domain,
        mcap,
        args,
        ..
    } = RecordedRun::new(
        "rec-replay",
        &["--max-steps", "200", "--record-every", "50"],
    );
    let (status, stdout, stderr) = run_cel(&args, &scratch, "rec-replay", Duration::from_secs(120));
    assert!(status.code().is_some(), "{stdout}\n{stderr}");
    assert_clean(&domain);
    for stage in ["memory", "cognition", "policy"] {
        let (code, report, out) = replay(&scratch, &mcap, stage, &format!("rp-{stage}"), &[]);
        assert_eq!(code, Some(0), "{stage}: {out}");
        assert_eq!(report["passed"], true, "{report:#}");
        let answers = report["answers"].as_u64().unwrap();
        assert!((190..=202).contains(&answers), "{stage}: {report:#}");
        assert_eq!(report["answers_equal"].as_u64().unwrap(), answers);
    }
    // The same recording against a memory configured otherwise: every difference counted,
    // the first one named.
    let (code, report, out) = replay(
        &scratch,
        &mcap,
        "memory",
        "rp-changed",
        &["--set", "passthrough=true"],
    );
    assert_eq!(code, Some(1), "{out}");
    assert_eq!(report["passed"], false);
    assert!(
        report["answers_differing"].as_u64().unwrap() > 0,
        "{report:#}"
    );
    assert_eq!(report["first_difference"]["frame_id"], 0, "{report:#}");
    assert!(out.contains("first difference"), "{out}");
    // Perception's frames are not recorded whole: refused, with the reason, before anything runs.
    let (code, _, out) = replay(&scratch, &mcap, "perception", "rp-perception", &[]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("memory, cognition or policy"), "{out}");
    // A file that is no recording.
    let bogus = scratch.path("bogus.mcap");
    std::fs::write(&bogus, b"not an mcap file").unwrap();
    let (code, _, out) = replay(&scratch, &bogus, "memory", "rp-bogus", &[]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("not an MCAP file"), "{out}");
}
