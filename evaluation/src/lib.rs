//! The accuracy tools (`src/bin`): perception (SFC) and memory (SCM) tables on simulator
//! frames (`cel-eval-sfc`, `cel-eval-scm`), on synthetic scenes (`cel-eval-sfc-synthetic`,
//! `cel-eval-scm-synthetic`) and on photographs (`cel-eval-sfc-photos`), what the SFC misses
//! (`cel-explain-sfc`), the distractors' similarity calibration (`cel-calibrate-distractors`)
//! and the scenarios' upper bounds (`cel-eval-bounds`). Each tool's `--help` says what it
//! measures and which document holds its table. The memory's scoring (`cel_memory::eval`) stays
//! in the memory crate, whose own tests score with it. Performance lives in `benches/`.

pub mod sfc;

/// `a` of `b` as a share for the evaluation tables: "12.5 %", or "n/a" when `b` is 0.
pub fn share(a: u64, b: u64) -> String {
    if b == 0 {
        "n/a".to_string()
    } else {
        format!("{:.1} %", 100.0 * a as f64 / b as f64)
    }
}

/// The `q` quantile of `v` (sorted in place): the element at index floor(len * q), or None
/// when `v` is empty. `quantile(v, 0.5)` is the upper median.
pub fn quantile(v: &mut [f32], q: f32) -> Option<f32> {
    v.sort_by(|a, b| a.total_cmp(b));
    let last = v.len().checked_sub(1)?;
    v.get(((v.len() as f32 * q) as usize).min(last)).copied()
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
