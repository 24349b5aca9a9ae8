//! The cel-policy binary on bad input: a clear message and exit code 2, nothing left running.
//! (Also makes `cargo test` build the binary the end-to-end tests spawn.)

use std::process::Command;

#[test]
fn the_binary_explains_itself() {
    let o = Command::new(env!("CARGO_BIN_EXE_cel-policy"))
        .arg("--help")
        .output()
        .expect("runs");
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("--domain"));
}

#[test]
fn a_config_with_an_unknown_key_exits_2_naming_it() {
    let dir = std::env::temp_dir().join(format!("cel-policy-badcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, "[stage]\nno_such_key = 1\n").unwrap();
    let domain = format!("badcfg-policy-{}", std::process::id());
    let o = Command::new(env!("CARGO_BIN_EXE_cel-policy"))
        .args(["--domain", &domain, "--config"])
        .arg(&cfg)
        .output()
        .expect("runs");
    let _ = std::fs::remove_dir_all(&dir);
    // Leave nothing of the domain behind (a stage that exits early still leaves iceoryx2's
    // global management file).
    for entry in std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
    {
        if entry
            .file_name()
            .to_string_lossy()
            .starts_with(&format!("cel_{domain}_"))
        {
            let _ = std::fs::remove_file(entry.path());
        }
    }
    assert_eq!(
        o.status.code(),
        Some(2),
        "stderr: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no_such_key"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
