//! The `cel` command line on bad input: clear messages, exit code 2, nothing spawned.

use std::path::{Path, PathBuf};
use std::process::Command;

fn cel() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cel"))
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cel-cli-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A pipeline whose five stages all run /bin/true.
fn valid_pipeline() -> String {
    ["simulator", "perception", "memory", "cognition", "policy"]
        .iter()
        .map(|s| format!("[stages.{s}]\ncommand = \"/bin/true\"\n"))
        .collect()
}

/// Runs `cel run` on a pipeline with `text`; returns (code, stderr, run dir existed).
fn run_with_pipeline(tag: &str, text: &str) -> (Option<i32>, String, bool) {
    let dir = scratch(tag);
    let pipeline = dir.join("bad.toml");
    std::fs::write(&pipeline, text).unwrap();
    let out = dir.join("run");
    let o = cel()
        .args(["run", "--pipeline"])
        .arg(&pipeline)
        .args(["--scenario"])
        .arg(workspace().join("tests/scenarios/stand-in.toml"))
        .args([
            "--domain",
            &format!("cli-{tag}-{}", std::process::id()),
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let existed = out.exists();
    let _ = std::fs::remove_dir_all(&dir);
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
        existed,
    )
}

#[test]
fn a_pipeline_with_a_syntax_error_exits_2_naming_file_and_line() {
    let (code, err, spawned) =
        run_with_pipeline("syntax", &format!("{}[stages.policy\n", valid_pipeline()));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("bad.toml:11:"), "{err}");
    assert!(!spawned, "nothing may be started");
}

#[test]
fn a_pipeline_with_an_unknown_key_exits_2_naming_the_field() {
    let text = valid_pipeline().replace("[stages.memory]\ncommand", "[stages.memory]\ncomand");
    let (code, err, spawned) = run_with_pipeline("key", &text);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("bad.toml:6:1: stages.memory.comand: unknown field"),
        "{err}"
    );
    assert!(!spawned);
}

#[test]
fn a_pipeline_with_an_unknown_stage_exits_2() {
    let text = format!(
        "{}[stages.tracker]\ncommand = \"/bin/true\"\n",
        valid_pipeline()
    );
    let (code, err, spawned) = run_with_pipeline("stage", &text);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("bad.toml:11:") && err.contains("stages.tracker: unknown stage 'tracker'"),
        "{err}"
    );
    assert!(!spawned);
}

#[test]
fn a_pipeline_with_a_missing_command_exits_2() {
    let text = valid_pipeline().replace(
        "[stages.policy]\ncommand = \"/bin/true\"",
        "[stages.policy]\nargs = [\"-v\"]",
    );
    let (code, err, spawned) = run_with_pipeline("command", &text);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("stages.policy.command: missing command"),
        "{err}"
    );
    assert!(!spawned);
}

#[test]
fn a_missing_scenario_file_exits_2() {
    let o = cel()
        .args(["run", "--pipeline"])
        .arg(workspace().join("tests/pipelines/loop.toml"))
        .args(["--scenario", "/no/such/scenario.toml"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("/no/such/scenario.toml: scenario file not found"));
}

#[test]
fn eval_checks_every_scenario_before_the_first_run() {
    let out = scratch("eval-bad-scenario");
    let o = cel()
        .args(["eval", "--pipeline"])
        .arg(workspace().join("tests/pipelines/loop.toml"))
        .arg("--scenario")
        .arg(workspace().join("tests/scenarios/stand-in.toml"))
        .args(["--scenario", "/no/such/test-9.toml", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("/no/such/test-9.toml: scenario file not found"));
    // Nothing ran: no run directory was made.
    assert!(!out.exists() || std::fs::read_dir(&out).unwrap().next().is_none());
}

#[test]
fn eval_refuses_two_pipelines_of_one_name_before_the_first_run() {
    // A copy of a pipeline keeps its `name`: its rows and run directories would collide.
    let out = scratch("eval-same-name");
    let copy = out.join("copy-of-loop.toml");
    std::fs::copy(workspace().join("tests/pipelines/loop.toml"), &copy).unwrap();
    let runs = out.join("runs");
    let o = cel()
        .args(["eval", "--pipeline"])
        .arg(workspace().join("tests/pipelines/loop.toml"))
        .arg("--pipeline")
        .arg(&copy)
        .arg("--scenario")
        .arg(workspace().join("tests/scenarios/stand-in.toml"))
        .arg("--out")
        .arg(&runs)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("copy-of-loop.toml") && err.contains("both named"),
        "{err}"
    );
    assert!(!runs.exists() || std::fs::read_dir(&runs).unwrap().next().is_none());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn eval_checks_every_sweep_value_against_every_scenario_before_the_first_run() {
    for (sweep, says) in [
        ("occlusion_ratio=0.4,9", "--sweep occlusion_ratio=9:"),
        ("bogus=1", "unknown field `bogus`"),
        ("distractors", "expected KEY=V1,V2,..."),
    ] {
        let out = scratch("eval-bad-sweep");
        let o = cel()
            .args(["eval", "--pipeline"])
            .arg(workspace().join("tests/pipelines/loop.toml"))
            .arg("--scenario")
            .arg(workspace().join("tests/scenarios/stand-in.toml"))
            .args(["--sweep", sweep, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{sweep}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{sweep}: {err}");
        assert!(!out.exists() || std::fs::read_dir(&out).unwrap().next().is_none());
    }
}

#[test]
fn a_malformed_training_setting_exits_2_before_anything_runs() {
    for (setting, says) in [
        ("guide_start", "expected KEY=VALUE"),
        ("bad key=1", "is not a setting name"),
    ] {
        let dir = scratch("train-bad-setting");
        let out = dir.join("run");
        let o = cel()
            .args(["train", "--pipeline"])
            .arg(workspace().join("orchestrator/pipelines/cel-rules.toml"))
            .arg("--scenario")
            .arg(workspace().join("tests/scenarios/stand-in.toml"))
            .args(["--train-set", setting, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{setting}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains(&format!("--train-set {setting}:")) && err.contains(says),
            "{setting}: {err}"
        );
        // Refused before the run directory was made.
        assert!(!out.exists(), "{setting}: {} was created", out.display());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn a_bad_domain_name_exits_2() {
    let o = cel().args(["status", "--domain", "a_b"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("may hold only ASCII letters, digits and '-'")
    );
}

#[test]
fn status_of_an_empty_domain_says_so() {
    let o = cel()
        .args([
            "status",
            "--domain",
            &format!("empty-{}", std::process::id()),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&o.stdout).contains("no stages and no services"));
}

#[test]
fn cel_bench_refuses_a_cpu_that_does_not_exist_and_a_bad_quota_before_starting() {
    for (args, needle) in [
        (vec!["bench", "--cpus", "4096"], "--cpus 4096"),
        (vec!["bench", "--cpus", "1-0"], "--cpus 1-0"),
        (vec!["bench", "--cpu-quota", "0"], "--cpu-quota 0"),
        (vec!["bench", "--frames", "0"], "--frames"),
    ] {
        let o = cel().current_dir(workspace()).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn cel_bench_compare_reads_two_reports_and_names_a_bad_one() {
    let dir = scratch("bench-compare");
    let bad = dir.join("bad.json");
    std::fs::write(&bad, "{\"not\": \"a report\"}").unwrap();
    let o = cel()
        .args(["bench", "--compare"])
        .arg(&bad)
        .arg(&bad)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("not a cel bench report"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn docs_stages_md_matches_the_contract() {
    let doc = std::fs::read_to_string(workspace().join("docs/stages.md")).unwrap();
    let marker = "<!-- generated by `cel contract --markdown`: do not edit below this line -->\n";
    let generated = doc
        .split_once(marker)
        .map(|(_, g)| g)
        .expect("docs/stages.md has the marker line");
    let o = cel().args(["contract"]).output().unwrap();
    assert_eq!(o.status.code(), Some(0));
    assert_eq!(
        generated,
        String::from_utf8_lossy(&o.stdout),
        "docs/stages.md is stale: regenerate it below the marker with `cel contract --markdown`"
    );
    let json = cel().args(["contract", "--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(v["services"].as_array().unwrap().len(), 10);
    assert!(v["types"]
        .as_array()
        .unwrap()
        .iter()
        .any(|t| t["name"] == "Frame"));
}

/// Files the domain `name` left in /dev/shm.
fn domain_leftovers(name: &str) -> Vec<PathBuf> {
    let d = shared_types::Domain::new(name).unwrap();
    let config = d.iceoryx_config().unwrap();
    cel_orchestrator::cleanup::domain_files(&d, &config)
}

/// Files the eval's domains (`eval<k>x<pid>`, one per planned cell) left in /dev/shm.
fn eval_leftovers(pid: u32, cells: usize) -> Vec<PathBuf> {
    (1..=cells)
        .flat_map(|k| {
            let d = shared_types::Domain::new(&format!("eval{k}x{pid}")).unwrap();
            let config = d.iceoryx_config().unwrap();
            cel_orchestrator::cleanup::domain_files(&d, &config)
        })
        .collect()
}

/// `cel eval` on one agent and training-4 at the step limits given, 1 episode per run, 2 runs.
fn tiny_eval(out: &Path, max_steps: &str, resume: bool) -> (std::process::Output, u32) {
    let mut cmd = cel();
    cmd.current_dir(workspace())
        .args([
            "eval",
            "--pipeline",
            "orchestrator/pipelines/cel-rules.toml",
        ])
        .args(["--scenario", "scenarios/training-4.toml", "--episodes", "1"])
        .args(["--runs", "2", "--jobs", "1", "--max-steps", max_steps]);
    cmd.arg(if resume { "--resume" } else { "--out" }).arg(out);
    let child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    (child.wait_with_output().unwrap(), pid)
}

#[test]
fn eval_resume_skips_the_cells_already_done_and_keeps_their_rows() {
    let dir = scratch("eval-resume");
    let out = dir.join("eval");
    let (first, pid) = tiny_eval(&out, "30,40", false);
    let err = String::from_utf8_lossy(&first.stderr);
    assert_eq!(first.status.code(), Some(0), "{err}");
    assert!(eval_leftovers(pid, 2).is_empty());
    let rows = |out: &Path| -> Vec<serde_json::Value> {
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap()
    };
    let before = rows(&out);
    assert_eq!(before.len(), 2);
    assert_eq!(before[0]["runs"], 2);
    assert_eq!(before[0]["per_run"][1]["seed"], 2);
    // A done cell is not run again: its run directories stay gone.
    let done_dir = PathBuf::from(before[0]["run_dir"].as_str().unwrap());
    std::fs::remove_dir_all(&done_dir).unwrap();

    let (second, pid) = tiny_eval(&out, "30,40,50", true);
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(0), "{err}");
    assert!(
        err.contains("2 of 3 cells already done; running 1"),
        "{err}"
    );
    assert!(!done_dir.exists(), "a done cell was run again");
    assert!(eval_leftovers(pid, 3).is_empty());
    let after = rows(&out);
    assert_eq!(after.len(), 3);
    assert_eq!(after[0], before[0]);
    assert_eq!(after[1], before[1]);
    assert_eq!(after[2]["max_steps"], 50);
    let md = std::fs::read_to_string(out.join("eval.md")).unwrap();
    assert!(
        md.contains("| agent | training-4 max_steps=30 | training-4 max_steps=40 | training-4 max_steps=50 |"),
        "{md}"
    );

    // Another seed is another experiment: the cell would run again.
    let o = cel()
        .current_dir(workspace())
        .args([
            "eval",
            "--pipeline",
            "orchestrator/pipelines/cel-rules.toml",
        ])
        .args(["--scenario", "scenarios/training-4.toml", "--episodes", "1"])
        .args([
            "--runs",
            "2",
            "--max-steps",
            "30",
            "--seed",
            "7",
            "--dry-run",
        ])
        .arg("--resume")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(
        err.contains("0 of 1 cells already done; running 1"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_paper_dry_run_prints_the_whole_plan_and_runs_nothing() {
    let dir = scratch("eval-paper");
    let out = dir.join("eval");
    let o = cel()
        .current_dir(workspace())
        .args(["eval", "--paper", "--dry-run", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Nine agents x 19 columns, 10 runs of 10 episodes each.
    assert!(
        text.contains("171 cells, 171 to run: 17100 episodes (10 runs of 10 per cell)"),
        "{text}"
    );
    assert!(
        text.contains(
            "[1/171] CEL(Rules) on test-1 max_steps=1000: 10 x 10 episodes, seeds 1..100"
        ),
        "{text}"
    );
    assert!(
        text.contains("EL(EA) on test-5 occlusion_ratio=0.7"),
        "{text}"
    );
    assert!(
        text.contains("[115/171] EL(SI) on test-1 max_steps=1000"),
        "{text}"
    );
    assert!(
        text.contains("[134/171] EL(STF) on test-1 max_steps=1000"),
        "{text}"
    );
    assert!(
        text.contains("[171/171] NBV on test-5 occlusion_ratio=0.7"),
        "{text}"
    );
    assert!(!text.contains("tracker"), "{text}");
    assert!(!out.exists(), "a dry run made {}", out.display());
    // The paper's plan has its own scenarios, sweeps and step limits.
    let o = cel()
        .current_dir(workspace())
        .args(["eval", "--paper", "--dry-run", "--sweep", "distractors=1"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_resume_needs_an_eval_json() {
    let dir = scratch("eval-resume-missing");
    let o = cel()
        .args(["eval", "--pipeline"])
        .arg(workspace().join("tests/pipelines/loop.toml"))
        .arg("--scenario")
        .arg(workspace().join("tests/scenarios/stand-in.toml"))
        .arg("--resume")
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--resume ") && err.contains("eval.json"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_training_run_records_every_episode_it_ran() {
    // The supervisor stops the stages as soon as it reads the last episode's final truth;
    // the policy must still write that episode's row. Before the policy read its truths
    // once more after the stop, a 50-episode training lost its last row (2026-12-18); this
    // short run did not show the race in six tries, so it guards the behaviour rather than
    // reproducing the loss.
    let dir = scratch("train-rows");
    let out = dir.join("train");
    let domain = format!("clitrain{}", std::process::id());
    let o = cel()
        .current_dir(workspace())
        .args([
            "train",
            "--pipeline",
            "orchestrator/pipelines/cel-rules.toml",
        ])
        .args(["--scenario", "scenarios/training-4.toml", "--episodes", "4"])
        .args(["--max-steps", "25", "--quiet", "--domain", &domain, "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    let csv = std::fs::read_to_string(out.join("training/training.csv")).unwrap();
    let episodes: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(episodes, ["0", "1", "2", "3"], "{csv}");
    assert!(out.join("training/policy.celq").exists());
    assert!(domain_leftovers(&domain).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `cel train` with the given arguments on training-1 and -2 (short episodes, learning from
/// the 100th transition on, a replay buffer that wraps); exit status and stderr.
fn short_training(domain: &str, args: &[&str]) -> (Option<i32>, String) {
    let o = cel()
        .current_dir(workspace())
        .arg("train")
        .args(args)
        .args(["--quiet", "--domain", domain])
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn a_training_run_that_stops_and_goes_on_ends_as_one_that_never_stopped() {
    let dir = scratch("train-continue");
    let (straight, stopped) = (dir.join("straight"), dir.join("stopped"));
    let domain = format!("clicont{}", std::process::id());
    let common = [
        "--scenario",
        "scenarios/training-1.toml",
        "--scenario",
        "scenarios/training-2.toml",
        "--max-steps",
        "120",
        "--train-set",
        "learn_start=100",
        "--train-set",
        "replay_capacity=200",
    ];
    let run = |out: &std::path::Path, episodes: &str| {
        let mut a: Vec<&str> = common.to_vec();
        a.extend(["--episodes", episodes, "--out", out.to_str().unwrap()]);
        short_training(&domain, &a)
    };
    let (code, err) = run(&straight, "4");
    assert_eq!(code, Some(0), "{err}");
    let (code, err) = run(&stopped, "2");
    assert_eq!(code, Some(0), "{err}");
    let stopped_s = stopped.to_str().unwrap();
    let (code, err) = short_training(&domain, &["--continue", stopped_s, "--episodes", "4"]);
    assert_eq!(code, Some(0), "{err}");
    let read = |d: &std::path::Path, f: &str| std::fs::read(d.join("training").join(f)).unwrap();
    // Both networks, Adam, the replay buffer, the generator and the schedules went on: the
    // weights are the same bit for bit, and so is every row of the record.
    assert!(read(&straight, "policy.celq") == read(&stopped, "policy.celq"));
    let csv = String::from_utf8(read(&stopped, "training.csv")).unwrap();
    assert_eq!(
        String::from_utf8(read(&straight, "training.csv")).unwrap(),
        csv
    );
    let last: Vec<&str> = csv.lines().last().unwrap().split(',').collect();
    assert_eq!(last[0], "3", "{csv}");
    assert!(
        last[9].parse::<u64>().unwrap() > 0,
        "gradient steps were taken: {csv}"
    );
    assert!(stopped.join("continued-from-2/summary.json").exists());
    // Nothing left to do, or no run at all: exit 2, saying why.
    let (code, err) = short_training(&domain, &["--continue", stopped_s]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("4 episodes done of 4"), "{err}");
    let (code, err) = short_training(&domain, &["--continue", dir.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("train.json"), "{err}");
    let (code, err) = short_training(
        &domain,
        &[
            "--continue",
            stopped_s,
            "--pipeline",
            "orchestrator/pipelines/cel-rules.toml",
        ],
    );
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--pipeline"), "{err}");
    assert!(domain_leftovers(&domain).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_negative_td_weight_stops_the_training_naming_the_setting() {
    let dir = scratch("train-td");
    let out = dir.join("train");
    let domain = format!("clitd{}", std::process::id());
    let o = cel()
        .current_dir(workspace())
        .args(["train", "--scenario", "scenarios/training-4.toml"])
        .args(["--episodes", "1", "--max-steps", "20", "--quiet"])
        .args([
            "--train-set",
            "td_weight=-1.0",
            "--domain",
            &domain,
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("td_weight = -1: must be a finite number >= 0"),
        "{err}"
    );
    assert!(domain_leftovers(&domain).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `cel check P | head -1`: a reader that goes away ends the printing commands quietly, as any
/// Unix tool, never with a panic trace.
#[test]
fn a_printing_command_whose_reader_went_away_ends_without_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let pipeline = workspace().join("orchestrator/pipelines/cel-rules.toml");
    for args in [
        vec!["check".to_string(), pipeline.display().to_string()],
        vec!["contract".to_string()],
    ] {
        let mut child = cel()
            .args(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // The only reader closes before the first line is written.
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(
            o.status.code() == Some(0) || o.status.signal() == Some(libc::SIGPIPE),
            "{args:?}: {:?}",
            o.status
        );
    }
}
