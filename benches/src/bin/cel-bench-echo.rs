//! Benchmark peer: answers every frame (or map) with a similarity map (or fused state), so a
//! benchmark can time round trips between two processes. Not a pipeline stage.

use cel_stage::{exit_with, CommonArgs, Flow, Stage, StageError, Wake};
use clap::{Parser, ValueEnum};
use shared_types::*;

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Mode {
    /// frame in, similarity out
    Frame,
    /// similarity in, fused out
    Map,
}

#[derive(Parser)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    #[arg(long, value_enum)]
    mode: Mode,
}

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(StageId::Perception, "bench-echo", &args.common)?;
    match args.mode {
        Mode::Frame => {
            let input = stage.input::<Frame>()?;
            let output = stage.output::<SimilarityMap>()?;
            stage.run(&[&input], None, |wake| {
                if wake == Wake::Input(0) {
                    if let Some(f) = input.take_latest()? {
                        let first = f.rgb().map(|p| p[0]).unwrap_or(0);
                        output.publish_derived(&f, |m| m.values[0] = first as f32)?;
                    }
                }
                Ok(Flow::Continue)
            })
        }
        Mode::Map => {
            let input = stage.input::<SimilarityMap>()?;
            let output = stage.output::<FusedState>()?;
            stage.run(&[&input], None, |wake| {
                if wake == Wake::Input(0) {
                    if let Some(m) = input.take_latest()? {
                        output.publish_derived(&m, |f| f.raw = m.values)?;
                    }
                }
                Ok(Flow::Continue)
            })
        }
    }
}
