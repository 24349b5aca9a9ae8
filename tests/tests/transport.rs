//! The transport and the supervisor, end to end: real `cel`, real stage processes (the
//! test-only stand-ins), one unique domain per test.

use cel_integration_tests::*;
use std::time::Duration;

const MIN: Duration = Duration::from_secs(60);

/// Starts `cel run` on the stand-in loop with many realtime episodes (ended by the test).
fn spawn_endless_loop(domain: &str, scratch: &Scratch, out: &std::path::Path) -> Proc {
    let pipeline = workspace().join("tests/pipelines/loop.toml");
    let scenario = stand_in_scenario();
    Proc::spawn(
        &bin("cel"),
        &cel_run_args(
            &pipeline,
            &scenario,
            domain,
            out,
            &["--episodes", "1000", "--mode", "realtime"],
        ),
        scratch,
        "cel",
    )
}

fn run_loop(domain: &str, scratch: &Scratch, extra: &[&str]) -> serde_json::Value {
    let json = scratch.path("summary.json");
    let out = scratch.path("run");
    let pipeline = workspace().join("tests/pipelines/loop.toml");
    let scenario = stand_in_scenario();
    let mut args = cel_run_args(
        &pipeline,
        &scenario,
        domain,
        &out,
        &["--json", json.to_str().unwrap()],
    );
    args.extend(extra.iter().map(|a| a.to_string()));
    let (status, stdout, stderr) = run_cel(&args, scratch, "cel", MIN);
    assert!(status.success(), "cel failed: {status}\n{stdout}\n{stderr}");
    read_json(&json)
}

#[test]
fn frames_flow_in_order_through_five_processes() {
    let domain = unique_domain("order");
    let scratch = Scratch::new("order");
    // An observer outside the pipeline records every action it sees.
    let record = scratch.path("actions.txt");
    let mut sink = Proc::spawn(
        &bin("cel-test-sink"),
        &["--domain", &domain, "--out", record.to_str().unwrap()],
        &scratch,
        "sink",
    );
    assert!(
        sink.wait_for_stderr("ready", MIN),
        "sink never ready: {}",
        sink.stderr_text()
    );

    let s = run_loop(
        &domain,
        &scratch,
        &["--episodes", "3", "--max-steps", "40", "--mode", "lockstep"],
    );
    assert_eq!(s["episodes"], 3);
    assert_eq!(s["frames"], 120, "{s:#}");
    assert_eq!(s["deadline_misses"], 0);
    assert_eq!(s["rejected_actions"], 0);

    sink.signal(libc::SIGTERM);
    assert!(
        sink.wait_timeout(Duration::from_secs(10)).is_some(),
        "sink ignored SIGTERM"
    );
    let lines: Vec<(u64, u32, u64, u32)> = std::fs::read_to_string(&record)
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].parse().unwrap(),
            )
        })
        .collect();
    assert_eq!(lines.len(), 120, "the observer saw {} actions", lines.len());
    let expected: Vec<(u32, u64)> = (0..3).flat_map(|e| (0..40).map(move |f| (e, f))).collect();
    let seen: Vec<(u32, u64)> = lines.iter().map(|l| (l.1, l.2)).collect();
    assert_eq!(seen, expected, "actions out of order");
    // Each action went through simulator, perception, memory, cognition and policy.
    assert!(
        lines.iter().all(|l| l.3 == 5),
        "trace lengths: {:?}",
        lines.iter().map(|l| l.3).collect::<Vec<_>>()
    );
    assert!(lines.iter().all(|l| l.0 == s["run_id"].as_u64().unwrap()));

    // The observer is gone: cel clean removes what remains of the domain.
    let (status, _, stderr) = run_cel(&["clean", "--domain", &domain], &scratch, "clean", MIN);
    assert!(status.success(), "{stderr}");
    assert_clean(&domain);
}

#[test]
fn the_trace_yields_each_hops_latency() {
    let domain = unique_domain("trace");
    let scratch = Scratch::new("trace");
    let s = run_loop(&domain, &scratch, &["--episodes", "2", "--max-steps", "25"]);
    let hops: Vec<(String, String, u64, f64)> = s["hops"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| {
            (
                h["from"].as_str().unwrap().to_string(),
                h["to"].as_str().unwrap().to_string(),
                h["latency_us"]["count"].as_u64().unwrap(),
                h["latency_us"]["p50"].as_f64().unwrap(),
            )
        })
        .collect();
    let pairs: Vec<(&str, &str)> = hops.iter().map(|h| (h.0.as_str(), h.1.as_str())).collect();
    assert_eq!(
        pairs,
        vec![
            ("simulator", "perception"),
            ("perception", "memory"),
            ("memory", "cognition"),
            ("cognition", "policy"),
            ("policy", "simulator"),
        ]
    );
    for h in &hops {
        assert_eq!(h.2, 50, "hop {}->{} has {} samples", h.0, h.1, h.2);
        assert!(h.3 > 0.0, "hop {}->{} p50 is zero", h.0, h.1);
    }
    // The end-to-end latency is the sum of the hops and the stages' work, so at least the
    // largest hop.
    let largest = hops.iter().map(|h| h.3).fold(0.0, f64::max);
    assert!(s["e2e_ms_p50"].as_f64().unwrap() * 1e3 >= largest, "{s:#}");
    for st in s["stages"].as_array().unwrap() {
        assert_eq!(st["latency_us"]["count"].as_u64().unwrap(), 50, "{st:#}");
    }
    assert_clean(&domain);
}

#[test]
fn realtime_mode_paces_frames_at_thirty_per_second() {
    let domain = unique_domain("rt");
    let scratch = Scratch::new("rt");
    let s = run_loop(
        &domain,
        &scratch,
        &["--episodes", "1", "--max-steps", "30", "--mode", "realtime"],
    );
    let frames = s["frames"].as_u64().unwrap();
    assert_eq!(frames, 30, "{s:#}");
    // 30 frames at 30 fps take about a second; the stand-ins answer well within a period.
    let wall = s["episode_results"][0]["wall_s"].as_f64().unwrap();
    assert!(wall >= 0.9, "30 realtime frames took {wall} s");
    assert_clean(&domain);
}

#[test]
fn the_spin_wait_strategy_reaches_every_stage_and_polls_in_realtime() {
    let domain = unique_domain("spin");
    let scratch = Scratch::new("spin");
    let s = run_loop(
        &domain,
        &scratch,
        &[
            "--episodes",
            "1",
            "--max-steps",
            "90",
            "--mode",
            "realtime",
            "--wait",
            "spin:2000",
        ],
    );
    assert_eq!(s["frames"].as_u64(), Some(90), "{s:#}");
    let out = scratch.path("run");
    let mut polled = 0u64;
    for stage in ["simulator", "perception", "memory", "cognition", "policy"] {
        let config = std::fs::read_to_string(out.join(format!("config/{stage}.toml")))
            .expect("stage config");
        assert!(config.contains("wait = \"spin:2000\""), "{stage}: {config}");
        let log = std::fs::read_to_string(out.join(format!("logs/{stage}.log"))).expect("log");
        let line = log
            .lines()
            .find(|l| l.contains("spin wait (window +-2000 us)"))
            .unwrap_or_else(|| panic!("{stage} did not wait by spinning: {log}"));
        polled += line
            .split("us): ")
            .nth(1)
            .and_then(|rest| rest.split_whitespace().next())
            .and_then(|n| n.parse::<u64>().ok())
            .unwrap_or_else(|| panic!("{stage}: {line}"));
    }
    assert!(
        polled > 0,
        "no input of 90 frames x 5 stages was taken while polling"
    );
    assert_clean(&domain);
}

/// A `cel run`'s children: its five stages and the MCAP recorder (docs/recording.md).
fn assert_five_stages_and_the_recorder(children: &[u32]) {
    let recorders = children
        .iter()
        .filter(|&&pid| {
            std::fs::read_to_string(format!("/proc/{pid}/comm"))
                .is_ok_and(|c| c.trim() == "cel-recorder")
        })
        .count();
    assert_eq!(
        (children.len() - recorders, recorders),
        (5, 1),
        "cel should have five stages and a recorder: {children:?}"
    );
}

#[test]
fn ctrl_c_stops_every_stage_and_leaves_nothing_behind() {
    let domain = unique_domain("sigint");
    let scratch = Scratch::new("sigint");
    let out = scratch.path("run");
    let mut cel = spawn_endless_loop(&domain, &scratch, &out);
    assert!(
        cel.wait_for_stderr("episode 1/1000", MIN),
        "no episode finished: {}",
        cel.stderr_text()
    );
    let children = children_of(cel.pid());
    assert_five_stages_and_the_recorder(&children);
    cel.signal(libc::SIGINT);
    let status = cel
        .wait_timeout(Duration::from_secs(20))
        .expect("cel ignored Ctrl-C");
    assert_eq!(status.code(), Some(130), "{}", cel.stderr_text());
    for pid in children {
        assert!(!pid_alive(pid), "stage {pid} survived Ctrl-C");
    }
    let s = read_json(&out.join("summary.json"));
    assert_eq!(s["interrupted"], true);
    assert_eq!(s["cleanup"]["files_left"], 0, "{s:#}");
    assert_clean(&domain);
}

#[test]
fn a_supervisor_killed_with_sigkill_takes_every_child_with_it() {
    let domain = unique_domain("sigkill");
    let scratch = Scratch::new("sigkill");
    let out = scratch.path("run");
    let mut cel = spawn_endless_loop(&domain, &scratch, &out);
    assert!(
        cel.wait_for_stderr("episode 1/1000", MIN),
        "no episode finished: {}",
        cel.stderr_text()
    );
    let children = children_of(cel.pid());
    assert_five_stages_and_the_recorder(&children);
    cel.signal(libc::SIGKILL);
    cel.wait_timeout(Duration::from_secs(10))
        .expect("SIGKILL did not end cel");
    assert_stages_end_with_their_supervisor(&children);
    // Killed processes leave their files: `cel clean --domain` removes them (unless the start
    // of another test's `cel run` already swept this dead domain: that is the next test).
    let (status, stdout, stderr) = run_cel(&["clean", "--domain", &domain], &scratch, "clean", MIN);
    assert!(status.success(), "{stdout}{stderr}");
    assert_clean(&domain);
}

#[test]
fn the_next_run_removes_what_a_killed_supervisor_left_whatever_its_domain() {
    let domain = unique_domain("sigkill2");
    let scratch = Scratch::new("sigkill2");
    let out = scratch.path("run");
    let mut cel = spawn_endless_loop(&domain, &scratch, &out);
    assert!(
        cel.wait_for_stderr("episode 1/1000", MIN),
        "no episode finished: {}",
        cel.stderr_text()
    );
    // The stages are listed before the kill: once cel is gone they belong to init, and a
    // sweep that starts while one of them still lives rightly leaves the domain alone.
    let children = children_of(cel.pid());
    assert_five_stages_and_the_recorder(&children);
    cel.signal(libc::SIGKILL);
    cel.wait_timeout(Duration::from_secs(10))
        .expect("SIGKILL did not end cel");
    assert_stages_end_with_their_supervisor(&children);
    // A run in another domain sweeps it at its start.
    let other = unique_domain("sweeper");
    let pipeline = workspace().join("tests/pipelines/loop.toml");
    let args = cel_run_args(
        &pipeline,
        &stand_in_scenario(),
        &other,
        &scratch.path("other"),
        &["--episodes", "1", "--quiet"],
    );
    let (status, stdout, stderr) = run_cel(&args, &scratch, "sweeper", MIN);
    assert!(status.success(), "{stdout}{stderr}");
    assert_clean(&domain);
    assert_clean(&other);
    // And `cel clean --dead` finds nothing of it left.
    let (status, stdout, _) = run_cel(&["clean", "--dead"], &scratch, "dead", MIN);
    assert!(status.success());
    assert!(!stdout.contains(&format!("'{domain}'")), "{stdout}");
}

#[test]
fn two_domains_side_by_side_never_see_each_others_messages() {
    let a = unique_domain("iso-a");
    let b = unique_domain("iso-b");
    let scratch = Scratch::new("iso");
    let record = scratch.path("a-actions.txt");
    let mut sink = Proc::spawn(
        &bin("cel-test-sink"),
        &["--domain", &a, "--out", record.to_str().unwrap()],
        &scratch,
        "sink",
    );
    assert!(sink.wait_for_stderr("ready", MIN));
    let pipeline = workspace().join("tests/pipelines/loop.toml");
    let scenario = stand_in_scenario();
    let start = |domain: &str, steps: &str, tag: &str| {
        let out = scratch.path(&format!("run-{tag}"));
        let json = scratch.path(&format!("{tag}.json"));
        let p = Proc::spawn(
            &bin("cel"),
            &cel_run_args(
                &pipeline,
                &scenario,
                domain,
                &out,
                &[
                    "--json",
                    json.to_str().unwrap(),
                    "--episodes",
                    "3",
                    "--max-steps",
                    steps,
                ],
            ),
            &scratch,
            tag,
        );
        (p, json)
    };
    let (mut pa, ja) = start(&a, "50", "a");
    let (mut pb, jb) = start(&b, "70", "b");
    assert!(
        pa.wait_timeout(MIN).is_some_and(|s| s.success()),
        "{}",
        pa.stderr_text()
    );
    assert!(
        pb.wait_timeout(MIN).is_some_and(|s| s.success()),
        "{}",
        pb.stderr_text()
    );
    let (sa, sb) = (read_json(&ja), read_json(&jb));
    assert_eq!(
        (sa["frames"].as_u64(), sb["frames"].as_u64()),
        (Some(150), Some(210))
    );
    assert_eq!(
        (
            sa["rejected_actions"].as_u64(),
            sb["rejected_actions"].as_u64()
        ),
        (Some(0), Some(0))
    );
    sink.signal(libc::SIGTERM);
    sink.wait_timeout(Duration::from_secs(10))
        .expect("sink ended");
    let text = std::fs::read_to_string(&record).unwrap();
    let run_a = sa["run_id"].as_u64().unwrap().to_string();
    // Every line is one of A's 150 actions. The observer reads with the action service's
    // buffer (2, safe overflow), so when the machine deschedules it a few may be missed
    // (seen once in CI: 140 of 150); what it must never see is B's.
    let lines = text.lines().count();
    assert!(
        (1..=150).contains(&lines),
        "observer of A saw {lines} actions; A sent 150"
    );
    assert!(
        text.lines().all(|l| l.starts_with(&format!("{run_a} "))),
        "observer of A saw another run's actions"
    );
    let (status, _, _) = run_cel(&["clean", "--domain", &a], &scratch, "clean", MIN);
    assert!(status.success());
    assert_clean(&a);
    assert_clean(&b);
}

#[test]
fn status_lists_the_live_stages_and_services_of_a_domain() {
    let domain = unique_domain("status");
    let scratch = Scratch::new("status");
    let out = scratch.path("run");
    let mut cel = spawn_endless_loop(&domain, &scratch, &out);
    assert!(
        cel.wait_for_stderr("episode 1/1000", MIN),
        "{}",
        cel.stderr_text()
    );
    let (status, stdout, stderr) = run_cel(
        &["status", "--domain", &domain, "--json"],
        &scratch,
        "status",
        MIN,
    );
    assert!(status.success(), "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).expect("status json");
    let mut names: Vec<String> = v["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|n| n["state"] == "alive")
        .map(|n| n["name"].as_str().unwrap().to_string())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "cel-recorder",
            "cel-supervisor",
            "cognition",
            "memory",
            "perception",
            "policy",
            "simulator"
        ]
    );
    let frame = v["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == format!("cel/{domain}/frame") && s["pattern"] == "publish-subscribe")
        .expect("frame service listed");
    assert_eq!(frame["payload_type"], "cel::Frame/v1");
    cel.signal(libc::SIGINT);
    cel.wait_timeout(Duration::from_secs(20))
        .expect("cel stopped");
    assert_clean(&domain);
}

#[test]
fn success_rate_and_rpl_are_computed_from_the_reported_episodes() {
    let domain = unique_domain("sr");
    let scratch = Scratch::new("sr");
    let pipeline = loop_pipeline(&scratch, "p.toml", |t| {
        t.replace(
            "args = [\"--steps\", \"30\"]",
            "args = [\"--steps\", \"30\", \"--fail-every\", \"2\"]",
        )
    });
    let json = scratch.path("s.json");
    let out = scratch.path("run");
    let scenario = stand_in_scenario();
    let (status, _, stderr) = run_cel(
        &cel_run_args(
            &pipeline,
            &scenario,
            &domain,
            &out,
            &["--json", json.to_str().unwrap(), "--episodes", "4"],
        ),
        &scratch,
        "cel",
        MIN,
    );
    assert!(status.success(), "{stderr}");
    let s = read_json(&json);
    // The stand-in fails every second episode and reports path = steps, straight = steps / 2.
    assert_eq!(s["successes"], 2);
    assert_eq!(s["success_rate"], 0.5);
    assert_eq!(s["rpl_mean"], 2.0);
    assert_eq!(s["rpl_sd"], 0.0);
    let statuses: Vec<&str> = s["episode_results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["status"].as_str().unwrap())
        .collect();
    assert_eq!(
        statuses,
        [
            "success",
            "failed: target lost",
            "success",
            "failed: target lost"
        ]
    );
    assert!(out.join("summary.txt").is_file() && out.join("logs/simulator.log").is_file());
    assert_clean(&domain);
}
