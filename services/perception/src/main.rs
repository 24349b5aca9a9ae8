//! The perception stage (SFC): subscribes `frame` and `templates`, publishes `similarity`, the
//! raw semantic similarity map S_t^raw of every frame (paper, Methods, "Semantic similarity
//! map"). The algorithm is `cel_perception::SimilarityEngine`; this file only wires it.

use cel_perception::wiring::{TemplateTracker, Throttle};
use cel_perception::{PerceptionConfig, PerceptionError, SimilarityEngine};
use cel_stage::{exit_with, info, warn, CommonArgs, Flow, Input, Output, Stage, StageError, Wake};
use clap::Parser;
use shared_types::{Frame, SimilarityMap, StageId, Templates, GRID_CELLS};

#[derive(Parser)]
#[command(about = "CEL perception stage: semantic similarity map of each frame (SFC)")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
}

/// Repeated bad-input warnings: the first, then one in this many (10 s at 30 fps).
const WARN_EVERY: u64 = 300;

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(
        StageId::Perception,
        StageId::Perception.name(),
        &args.common,
    )?;
    let config: PerceptionConfig = stage.config_section("stage")?;
    let mut engine =
        SimilarityEngine::new(config).map_err(|e| stage.config_error(format!("[stage]: {e}")))?;
    let frames: Input<Frame> = stage.input()?;
    let templates: Input<Templates> = stage.input()?;
    let output: Output<SimilarityMap> = stage.output()?;
    let mut tracker = TemplateTracker::default();
    let mut said_no_templates = false;
    let (mut bad_frames, mut failures) = (Throttle::new(WARN_EVERY), Throttle::new(WARN_EVERY));
    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    let count_error = || {
        let e = &stage.counters().errors;
        e.set(e.get() + 1);
    };
    stage.run(&[&frames, &templates], None, |wake| {
        // On every wake-up, not only on the templates' own event: a perception restarted
        // mid-episode is handed the episode's templates as history without an event
        // (docs/faults.md), and a receive that finds nothing costs next to nothing.
        if let Some(t) = templates.take_latest()? {
            if tracker.take(&t) {
                match engine.set_templates(&t) {
                    Ok(s) => {
                        said_no_templates = false;
                        info!(
                            "templates generation {}: {} in use, {} left out",
                            t.generation, s.used, s.guarded
                        );
                    }
                    Err(e) => warn!("templates generation {}: {e}", t.generation),
                }
            }
        }
        if wake != Wake::Input(0) {
            return Ok(Flow::Continue);
        }
        let Some(frame) = frames.take_latest()? else {
            return Ok(Flow::Continue);
        };
        stage.note_run(frame.header.run_id);
        let rgb = match frame.rgb() {
            Ok(rgb) => rgb,
            Err(e) => {
                count_error();
                if bad_frames.hit() {
                    warn!(
                        "frame {} rejected: {e} ({} so far)",
                        frame.header.frame_id,
                        bad_frames.count()
                    );
                }
                return Ok(Flow::Continue);
            }
        };
        let (w, h, stride) = (
            frame.width as usize,
            frame.height as usize,
            frame.stride as usize,
        );
        match engine.compute(rgb, w, h, stride, &mut values, &mut best) {
            Ok(stats) => {
                output.publish_derived(&frame, |m| {
                    m.pose = frame.pose;
                    m.camera = frame.camera;
                    m.values = values;
                    m.best_template = best;
                    m.guarded_features = stats.guarded_features;
                })?;
            }
            Err(PerceptionError::NoTemplates) => {
                if !said_no_templates {
                    info!("no templates yet: publishing no similarity map until they arrive");
                    said_no_templates = true;
                }
            }
            Err(e) => {
                count_error();
                if failures.hit() {
                    warn!(
                        "frame {} rejected: {e} ({} so far)",
                        frame.header.frame_id,
                        failures.count()
                    );
                }
            }
        }
        Ok(Flow::Continue)
    })
}
