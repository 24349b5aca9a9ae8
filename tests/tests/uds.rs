//! The copying baseline (`--transport uds`): the product pipeline with its data services over
//! Unix domain sockets flies the same lockstep trajectory as over iceoryx2, leaves no socket
//! behind, `cel bench` over it reports the transport and its five hops, and a stage whose
//! publisher never comes says which socket it waited for.

use cel_integration_tests::*;
use std::time::Duration;

/// `cel run` of the default agent in lockstep with `transport`; the trajectory's columns that
/// lockstep fixes (episode .. status: no wall-clock time) and the summary.
fn run_with(transport: &str, scratch: &Scratch) -> (String, serde_json::Value, String) {
    let tag = format!("uds-{transport}");
    let domain = unique_domain(&tag);
    let out = scratch.path(&format!("run-{transport}"));
    let pipeline = workspace().join("orchestrator/pipelines/cel-rules.toml");
    let scenario = workspace().join("scenarios/test-1.toml");
    let args = cel_run_args(
        &pipeline,
        scenario.to_str().unwrap(),
        &domain,
        &out,
        &[
            "--quiet",
            "--episodes",
            "2",
            "--max-steps",
            "60",
            "--seed",
            "11",
            "--transport",
            transport,
        ],
    );
    let (status, stdout, stderr) = run_cel(&args, scratch, &tag, Duration::from_secs(300));
    assert!(
        status.success(),
        "cel run --transport {transport} failed: {status}\n{stdout}\n{stderr}"
    );
    assert_clean(&domain);
    let sockets = shared_types::Domain::new(&domain).unwrap().socket_dir();
    assert!(
        !sockets.exists(),
        "{} is left behind: {:?}",
        sockets.display(),
        std::fs::read_dir(&sockets).map(|d| d.flatten().map(|e| e.path()).collect::<Vec<_>>())
    );
    let trajectory = std::fs::read_to_string(out.join("trajectory.csv")).expect("trajectory.csv");
    let columns: String = trajectory
        .lines()
        .map(|l| l.split(',').take(13).collect::<Vec<_>>().join(","))
        .collect::<Vec<_>>()
        .join("\n");
    let logs = std::fs::read_to_string(out.join("logs/perception.log")).unwrap_or_default();
    (columns, read_json(&out.join("summary.json")), logs)
}

#[test]
fn the_pipeline_over_sockets_flies_the_iceoryx2_trajectory_and_leaves_nothing() {
    let scratch = Scratch::new("uds-lockstep");
    let (zero_copy, s0, _) = run_with("iceoryx2", &scratch);
    let (copied, s1, perception_log) = run_with("uds", &scratch);
    assert!(
        perception_log.contains("data services over uds"),
        "the stages ran over sockets: {perception_log}"
    );
    assert!(zero_copy.lines().count() > 60, "{zero_copy}");
    assert_eq!(
        zero_copy, copied,
        "lockstep is deterministic: the transport must not change the trajectory"
    );
    for s in [&s0, &s1] {
        assert_eq!(s["episodes"], 2, "{s:#}");
        assert_eq!(s["deadline_misses"], 0, "{s:#}");
        assert_eq!(s["rejected_actions"], 0, "{s:#}");
        assert_eq!(s["hops"].as_array().map(Vec::len), Some(5), "{s:#}");
    }
    assert_eq!(s0["frames"], s1["frames"]);
    assert_eq!(s0["success_rate"], s1["success_rate"]);
}

#[test]
fn a_stage_whose_publisher_never_comes_names_the_socket_and_exits_with_the_runtime_code() {
    let scratch = Scratch::new("uds-nopub");
    let domain = unique_domain("uds-nopub");
    let config = scratch.path("memory.toml");
    std::fs::write(
        &config,
        "[run]\ntransport = \"uds\"\nconnect_timeout_ms = 400\n",
    )
    .expect("config");
    let mut p = Proc::spawn(
        &bin("cel-memory"),
        &[
            "--domain",
            domain.as_str(),
            "--config",
            config.to_str().unwrap(),
        ],
        &scratch,
        "memory",
    );
    let status = p.wait_timeout(Duration::from_secs(20));
    let stderr = p.stderr_text();
    let d = shared_types::Domain::new(&domain).unwrap();
    cel_orchestrator::cleanup::clean_domain(&d, &d.iceoryx_config().unwrap());
    let status = status.unwrap_or_else(|| panic!("cel-memory never gave up: {stderr}"));
    assert_eq!(
        status.code(),
        Some(shared_types::exit_code::RUNTIME),
        "{stderr}"
    );
    let socket = d.socket_path("similarity");
    assert!(
        stderr.contains(&socket.display().to_string()) && stderr.contains("no publisher"),
        "the error names the socket it waited for: {stderr}"
    );
    assert_clean(&domain);
}

#[test]
fn cel_bench_over_sockets_reports_its_transport_and_five_hops_and_compares_with_iceoryx2() {
    let scratch = Scratch::new("uds-bench");
    let bench = |transport: &str| {
        let domain = unique_domain(&format!("uds-bench-{transport}"));
        let json = scratch.path(&format!("{transport}.json"));
        let out = scratch.path(&format!("bench-{transport}"));
        let args = cel_bench_args(60, &domain, &out, &json, &["--transport", transport]);
        let tag = format!("bench-{transport}");
        let (status, stdout, stderr) = run_cel(&args, &scratch, &tag, Duration::from_secs(120));
        assert!(
            status.success(),
            "cel bench --transport {transport} failed: {status}\n{stdout}\n{stderr}"
        );
        assert_clean(&domain);
        assert!(
            !shared_types::Domain::new(&domain)
                .unwrap()
                .socket_dir()
                .exists(),
            "the socket directory is left behind"
        );
        assert!(
            stdout.contains(&format!("transport {transport}")),
            "{stdout}"
        );
        let report = read_json(&json);
        (json, report)
    };
    let (a, ra) = bench("iceoryx2");
    let (b, rb) = bench("uds");
    for (r, t) in [(&ra, "iceoryx2"), (&rb, "uds")] {
        assert_eq!(r["transport"], t, "{r:#}");
        assert_eq!(r["transport_us"].as_array().unwrap().len(), 5, "{r:#}");
        assert!(r["frames"].as_u64().unwrap() >= 60, "{r:#}");
    }
    let args: Vec<String> = [
        "bench",
        "--compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let (status, stdout, stderr) = run_cel(&args, &scratch, "compare", Duration::from_secs(30));
    assert!(status.success(), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("transport iceoryx2") && stdout.contains("transport uds"),
        "{stdout}"
    );
    assert!(
        stdout.contains("simulator -> perception p99 (us)"),
        "{stdout}"
    );
}
