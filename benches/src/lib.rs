//! Shared helpers of the benchmark and evaluation binaries.

pub mod sfc;

/// `a` of `b` as a share for the evaluation tables: "12.5 %", or "n/a" when `b` is 0.
pub fn share(a: u64, b: u64) -> String {
    if b == 0 {
        "n/a".to_string()
    } else {
        format!("{:.1} %", 100.0 * a as f64 / b as f64)
    }
}

/// The exit of an evaluation binary: success, or its error on stderr (prefixed by `tool`) and
/// exit code 2.
pub fn finish(tool: &str, result: Result<(), String>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{tool}: {e}");
            std::process::ExitCode::from(2)
        }
    }
}
