//! TEST-ONLY observer: subscribes to `action` in a domain and writes one line per action it
//! sees (`run_id episode frame_id stamps`), so tests can check order and isolation from
//! outside the pipeline. Never part of a pipeline users run.

use cel_stage::{exit_with, CommonArgs, Flow, Stage, StageError, Wake};
use clap::Parser;
use shared_types::*;
use std::io::Write;

#[derive(Parser)]
#[command(about = "Test-only observer of the action service")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// File to write the observed actions to.
    #[arg(long)]
    out: std::path::PathBuf,
}

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(StageId::Supervisor, "test-sink", &args.common)?;
    let actions = stage.observer_input::<Action>()?;
    let mut out = std::fs::File::create(&args.out).map_err(|e| StageError::Config {
        path: args.out.display().to_string(),
        detail: e.to_string(),
    })?;
    stage.run(&[&actions], None, |wake| {
        if wake == Wake::Input(0) {
            actions.take_all(|a| {
                let h = a.header();
                let _ = writeln!(
                    out,
                    "{} {} {} {}",
                    h.run_id, h.episode, h.frame_id, h.trace.len
                );
            })?;
            let _ = out.flush();
        }
        Ok(Flow::Continue)
    })
}
