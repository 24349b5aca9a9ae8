//! Test support shared by the stage crates' binary tests (not used by stages at run time).

use std::path::Path;
use std::process::Command;

/// Checks that a stage binary prints its flags on `--help`, and that a configuration with an
/// unknown `[stage]` key makes it exit with code 2 naming the key. Cleans its domain's files.
pub fn check_stage_binary(binary: &Path, name: &str) {
    let o = Command::new(binary)
        .arg("--help")
        .output()
        .expect("the stage binary runs");
    assert!(o.status.success(), "{name} --help failed");
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("--domain"),
        "{name} --help lacks --domain"
    );

    let dir = std::env::temp_dir().join(format!("cel-{name}-badcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch dir");
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, "[stage]\nno_such_key = 1\n").expect("config file");
    let domain = format!("badcfg-{name}-{}", std::process::id());
    let o = run_with_config(binary, &domain, &cfg);
    let _ = std::fs::remove_dir_all(&dir);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{name} stderr: {stderr}");
    assert!(
        stderr.contains("no_such_key"),
        "{name} does not name the key: {stderr}"
    );
}

/// Runs a stage binary once in `domain` with the configuration file `cfg` and returns what it
/// did; removes what it left of the domain in /dev/shm (a stage that exits early still leaves
/// iceoryx2's management files).
pub fn run_with_config(binary: &Path, domain: &str, cfg: &Path) -> std::process::Output {
    let o = Command::new(binary)
        .args(["--domain", domain, "--config"])
        .arg(cfg)
        .output()
        .expect("the stage binary runs");
    let prefix = format!("cel_{domain}_");
    for entry in std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
    {
        if entry.file_name().to_string_lossy().starts_with(&prefix) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
    o
}
