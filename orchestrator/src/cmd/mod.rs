//! The `cel` commands: each takes its parsed arguments and returns the process's exit code.
//! `main.rs` parses the command line and calls one of them.

pub mod bench;
pub mod chaos;
pub mod eval;
pub mod harness;
pub mod run;
pub mod tools;
pub mod train;

use crate::pipeline::Pipeline;
use crate::run::{RunOptions, RunSummary};
use shared_types::Domain;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Where a realtime command's report goes (`cel bench`, `cel chaos`).
#[derive(clap::Args)]
pub struct ReportArgs {
    /// Write the report as JSON here too (the run directory always holds it, as
    /// `<command>.json`).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Run directory; default: runs/<time>-<command>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Domain (isolates this run's services); default: a fresh one.
    #[arg(long)]
    pub domain: Option<String>,
}

/// Exit codes of `cel`.
pub mod code {
    pub const OK: u8 = 0;
    /// The run started but failed (a stage gave up, a contract mismatch, ...).
    pub const RUN_FAILED: u8 = 1;
    /// Bad input: pipeline file, scenario, flags.
    pub const BAD_INPUT: u8 = 2;
    /// Interrupted by Ctrl-C or SIGTERM (128 + SIGINT).
    pub const INTERRUPTED: u8 = 130;
}

/// Says `message` on stderr; exit 2.
pub fn bad_input(message: impl std::fmt::Display) -> ExitCode {
    eprintln!("cel: {message}");
    ExitCode::from(code::BAD_INPUT)
}

/// Says why a run could not be made; exit 1.
fn run_failed(message: impl std::fmt::Display) -> ExitCode {
    eprintln!("cel: {message}");
    ExitCode::from(code::RUN_FAILED)
}

/// Runs `opts` to its summary and the summary's JSON; where the run cannot be made, says why
/// (exit 1).
fn run_to_summary(opts: &RunOptions) -> Result<(RunSummary, String), ExitCode> {
    let summary = crate::run::run(opts).map_err(run_failed)?;
    let json = serde_json::to_string_pretty(&summary).unwrap_or_default();
    Ok((summary, json))
}

/// The pipeline file, or exit 2.
fn load_pipeline(path: &Path) -> Result<Pipeline, ExitCode> {
    Pipeline::load(path).map_err(bad_input)
}

/// The `--domain` given, or a fresh one per process (`<tag><pid>`).
fn choose_domain(given: Option<&str>, tag: &str) -> Result<Domain, ExitCode> {
    match given {
        Some(d) => parse_domain(d),
        None => Domain::new(&format!("{tag}{}", std::process::id())).map_err(bad_input),
    }
}

fn parse_domain(name: &str) -> Result<Domain, ExitCode> {
    Domain::new(name).map_err(|e| bad_input(format!("--domain: {e}")))
}

/// Exit code of a finished run: interrupted, failed or ok.
fn summary_exit_code(summary: &RunSummary) -> ExitCode {
    if summary.interrupted {
        ExitCode::from(code::INTERRUPTED)
    } else if summary.failure.is_some() {
        ExitCode::from(code::RUN_FAILED)
    } else {
        ExitCode::from(code::OK)
    }
}

/// Writes every (path, text), and `json` to `json_path` if given; each failure is reported.
/// Returns whether all were written.
/// A realtime run's report (bench, chaos): prints its markdown and writes `NAME.json`,
/// `NAME.md`, the `extra` files, the run's summary.json and `--json`; whether every file was
/// written.
fn write_run_report(
    run_dir: &Path,
    name: &str,
    (json, md): (String, String),
    extra: Vec<(PathBuf, String)>,
    summary: &RunSummary,
    json_path: Option<&Path>,
) -> bool {
    let mut files = vec![
        (run_dir.join(format!("{name}.json")), json.clone()),
        (run_dir.join(format!("{name}.md")), md.clone()),
    ];
    files.extend(extra);
    files.push((
        run_dir.join("summary.json"),
        serde_json::to_string_pretty(summary).unwrap_or_default(),
    ));
    let written = write_all(files, json_path, &json);
    print!("{md}");
    written
}

fn write_all(files: Vec<(PathBuf, String)>, json_path: Option<&Path>, json: &str) -> bool {
    let mut ok = true;
    for (path, text) in files
        .into_iter()
        .chain(json_path.map(|p| (p.to_path_buf(), json.to_string())))
    {
        if let Err(e) = std::fs::write(&path, text) {
            eprintln!("cel: cannot write {}: {e}", path.display());
            ok = false;
        }
    }
    ok
}

/// Every scenario file exists and at least one episode is asked for (exit 2 otherwise).
fn check_scenarios_and_episodes(scenarios: &[PathBuf], episodes: u32) -> Result<(), ExitCode> {
    if let Some(s) = scenarios.iter().find(|s| !s.is_file()) {
        return Err(bad_input(format!(
            "{}: scenario file not found",
            s.display()
        )));
    }
    if episodes == 0 {
        return Err(bad_input("--episodes must be at least 1"));
    }
    Ok(())
}

/// `KEY=VALUE` with a TOML value; a bare word that is no TOML value is taken as a string.
/// With `dotted`, KEY may name a nested table's key (`rule_one.route`).
fn parse_setting(kv: &str, dotted: bool) -> Result<(String, toml::Value), String> {
    let (key, value) = kv
        .split_once('=')
        .ok_or_else(|| "expected KEY=VALUE".to_string())?;
    let key = key.trim();
    let name_char = |c: char| c.is_ascii_alphanumeric() || c == '_' || (dotted && c == '.');
    if key.is_empty()
        || !key.chars().all(name_char)
        || key.starts_with('.')
        || key.ends_with('.')
        || key.contains("..")
    {
        return Err(format!("`{key}` is not a setting name"));
    }
    let parsed: Result<toml::Table, _> = toml::from_str(&format!("v = {}", value.trim()));
    let value = match parsed.ok().and_then(|mut t| t.remove("v")) {
        Some(v) => v,
        None => toml::Value::String(value.trim().to_string()),
    };
    Ok((key.to_string(), value))
}

/// A name for paths: ASCII letters and digits in lower case, everything else '-', none at the
/// ends (`CEL(Rules)` -> `cel-rules`).
fn slug(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    s.trim_matches('-').to_string()
}

/// runs/<UTC time>-<slug of `name`>-<pid>.
fn default_run_dir(name: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let slug = slug(name);
    Path::new("runs").join(format!(
        "{}-{}-{}",
        utc_stamp(secs),
        slug.trim_matches('-'),
        std::process::id()
    ))
}

/// YYYYMMDD-HHMMSS in UTC, without a date crate.
fn utc_stamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_name_becomes_a_path_slug() {
        assert_eq!(slug("CEL(Rules)"), "cel-rules");
        assert_eq!(slug("train-EL-EA-SI"), "train-el-ea-si");
    }

    #[test]
    fn utc_stamps_are_civil_dates() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        // 2024-02-29 12:34:56 UTC, a leap day.
        assert_eq!(utc_stamp(1_709_210_096), "20240229-123456");
    }

    #[test]
    fn a_setting_is_a_toml_value_or_a_bare_string() {
        assert_eq!(
            parse_setting("guide_start=0.9", false),
            Ok(("guide_start".into(), toml::Value::Float(0.9)))
        );
        assert_eq!(
            parse_setting("route = over", true),
            Ok(("route".into(), toml::Value::String("over".into())))
        );
        assert_eq!(
            parse_setting("rule_one.route=\"watch\"", true).map(|(k, _)| k),
            Ok("rule_one.route".into())
        );
        assert!(parse_setting("rule_one.route=1", false).is_err());
        assert!(parse_setting("novalue", false).is_err());
        assert!(parse_setting(".a=1", true).is_err());
        assert!(parse_setting("a..b=1", true).is_err());
    }
}
