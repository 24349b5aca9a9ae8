//! The memory stage process: subscribes `similarity`, runs the SCM, publishes `fused`.

use cel_memory::{MemoryConfig, MemoryStats, SequentialMemory};
use cel_stage::{exit_with, CommonArgs, Flow, Input, Output, Stage, StageError, Wake};
use clap::Parser;
use shared_types::{FusedState, SimilarityMap, StageId};

#[derive(Parser)]
#[command(about = "CEL memory stage: sequential cognitive memory (SCM)")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
}

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn log_stats(s: &MemoryStats) {
    cel_stage::info!(
        "stats: updates {} resets {} (run {}, episode {}, frame id {}, gap {}) gaps {} ({} frames) \
         guarded values {} unprojected peaks {} invalid geometry {}",
        s.updates,
        s.resets,
        s.resets_new_run,
        s.resets_new_episode,
        s.resets_frame_id,
        s.resets_gap_too_long,
        s.gaps,
        s.gap_frames,
        s.guarded_values,
        s.unprojected_peaks,
        s.invalid_geometry
    );
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(StageId::Memory, StageId::Memory.name(), &args.common)?;
    let cfg: MemoryConfig = stage.config_section("stage")?;
    let mut memory = SequentialMemory::new(cfg).map_err(|e| StageError::Config {
        path: "[stage]".into(),
        detail: e.to_string(),
    })?;
    cel_stage::info!("passthrough = {}", cfg.passthrough);
    let input: Input<SimilarityMap> = stage.input()?;
    let output: Output<FusedState> = stage.output()?;
    let result = stage.run(&[&input], None, |wake| {
        if wake != Wake::Input(0) {
            return Ok(Flow::Continue);
        }
        if let Some(map) = input.take_latest()? {
            stage.note_run(map.header.run_id);
            let mut outcome = None;
            output.publish_derived(&map, |out| outcome = Some(memory.update(&map, out)))?;
            match outcome {
                Some(Ok(st)) => {
                    if let Some(reason) = st.reset {
                        cel_stage::info!(
                            "frame {}: history reset ({reason:?})",
                            map.header.frame_id
                        );
                    } else if st.gap_frames > 0 {
                        cel_stage::debug!(
                            "frame {}: gap of {} frames",
                            map.header.frame_id,
                            st.gap_frames
                        );
                    }
                    if st.guarded_values > 0 {
                        cel_stage::warn!(
                            "frame {}: {} map values guarded",
                            map.header.frame_id,
                            st.guarded_values
                        );
                    }
                }
                // The safe state (raw passed through, no history) was published; count it.
                Some(Err(e)) => {
                    let c = &stage.counters().errors;
                    c.set(c.get() + 1);
                    cel_stage::warn!("frame {}: {e}", map.header.frame_id);
                }
                None => {}
            }
        }
        Ok(Flow::Continue)
    });
    log_stats(memory.stats());
    result
}
