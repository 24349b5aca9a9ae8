//! The cel-recorder binary: `--help` explains it; bad input exits 2 naming the flag and leaves
//! no file behind. (Also makes `cargo test` build the binary that `cel run` starts beside the
//! stages: cargo builds a package's binaries for its integration tests only, so without this
//! file a fresh clone's `cargo test --workspace` had no `cel-recorder` and every recorded run
//! failed to start.)

use std::path::Path;
use std::process::Command;

fn recorder() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cel-recorder"))
}

#[test]
fn the_binary_explains_itself() {
    let out = recorder()
        .arg("--help")
        .output()
        .expect("cel-recorder runs");
    assert!(out.status.success(), "{out:?}");
    let help = String::from_utf8_lossy(&out.stdout);
    for flag in [
        "--domain",
        "--out",
        "--every",
        "--contract",
        "--attach",
        "--ready-file",
    ] {
        assert!(help.contains(flag), "--help lists {flag}: {help}");
    }
}

#[test]
fn bad_input_exits_2_naming_the_flag_and_writes_no_file() {
    let dir = std::env::temp_dir().join(format!("cel-recorder-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch");
    let out_file = dir.join("r.mcap");
    let missing = dir.join("missing.toml");
    let cases: [(&[&str], &str); 4] = [
        (&["--every", "0"], "--every must be at least 1"),
        (&["--domain", "bad_domain"], "--domain"),
        (&["--attach", "no-equals-sign"], "want NAME=PATH"),
        (
            &["--attach", &format!("config/x.toml={}", missing.display())],
            "missing.toml",
        ),
    ];
    for (extra, says) in cases {
        let mut cmd = recorder();
        cmd.args(["--out", &out_file.display().to_string()]);
        if !extra.contains(&"--domain") {
            cmd.args(["--domain", "cel-recorder-test"]);
        }
        let out = cmd.args(extra).output().expect("cel-recorder runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(says), "{extra:?} says {says:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            !Path::new(&out_file).exists(),
            "{extra:?} left {out_file:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
