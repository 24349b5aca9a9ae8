//! `cel-perception-truth`: a **diagnostic stand-in for perception, never an agent's stage**. It
//! subscribes `frame`, `templates` and the simulator's `truth`, and publishes `similarity` made
//! from the truth of the same frame (`cel_perception::truth_map`): the target's block alone, or
//! SFC's own map with its misses filled. Pipelines that use it measure how far the rest of the
//! agent gets with perfect perception (docs/perception-eval.md, "Perfect perception, as a
//! bound"). Configuration: `[stages.perception.config]` as for `cel-perception`, plus a
//! `[stages.perception.config.truth]` table (`TruthMapConfig`).

use cel_perception::truth_map::{truth_map, TargetInImage, TruthMapConfig, TruthMapMode};
use cel_perception::wiring::{TemplateTracker, Throttle};
use cel_perception::{PerceptionConfig, PerceptionError, SimilarityEngine};
use cel_stage::{exit_with, warn, CommonArgs, Flow, Input, Output, Stage, StageError, Wake};
use clap::Parser;
use shared_types::{Frame, SimilarityMap, StageId, Templates, Truth, GRID_CELLS};
use std::collections::VecDeque;

#[derive(Parser)]
#[command(
    about = "Diagnostic stand-in for perception: a similarity map made from the simulator's truth (a bound, never an agent)"
)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
}

/// Truths kept to find the one of each frame (the simulator publishes a frame's truth before
/// the frame itself).
const RECENT_TRUTHS: usize = 8;

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

/// `[stage]` split into SFC's own configuration and the `truth` table.
fn configs(stage: &Stage) -> Result<(PerceptionConfig, TruthMapConfig), StageError> {
    let mut table = match stage.config().get("stage") {
        Some(toml::Value::Table(t)) => t.clone(),
        Some(_) => return Err(stage.config_error("[stage] is not a table")),
        None => toml::Table::new(),
    };
    let truth: TruthMapConfig = match table.remove("truth") {
        Some(v) => v
            .try_into()
            .map_err(|e: toml::de::Error| stage.config_error(format!("[stage.truth]: {e}")))?,
        None => TruthMapConfig::default(),
    };
    let sfc: PerceptionConfig = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| stage.config_error(format!("[stage]: {e}")))?;
    Ok((sfc, truth))
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(
        StageId::Perception,
        StageId::Perception.name(),
        &args.common,
    )?;
    let (sfc_config, truth_config) = configs(&stage)?;
    let mut engine = SimilarityEngine::new(sfc_config)
        .map_err(|e| stage.config_error(format!("[stage]: {e}")))?;
    let frames: Input<Frame> = stage.input()?;
    let templates: Input<Templates> = stage.input()?;
    let truths: Input<Truth> = stage.observer_input()?;
    let output: Output<SimilarityMap> = stage.output()?;
    let mut tracker = TemplateTracker::default();
    // (run, episode, frame) -> the target as truth saw it.
    let mut recent: VecDeque<((u64, u32, u64), TargetInImage)> =
        VecDeque::with_capacity(RECENT_TRUTHS);
    let mut own = [0.0f32; GRID_CELLS];
    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    let mut missing_truths = Throttle::new(300);
    stage.run(&[&frames, &templates, &truths], None, |wake| {
        if let Some(t) = templates.take_latest()? {
            if tracker.take(&t) {
                if let Err(e) = engine.set_templates(&t) {
                    warn!("templates generation {}: {e}", t.generation);
                }
            }
        }
        truths.take_all(|t| {
            if recent.len() == RECENT_TRUTHS {
                recent.pop_front();
            }
            let h = t.header;
            recent.push_back((
                (h.run_id, h.episode, h.frame_id),
                TargetInImage {
                    visible_fraction: t.visible_fraction,
                    in_image: t.in_image != 0,
                    block_x: t.block_x,
                    block_y: t.block_y,
                },
            ));
        })?;
        if wake != Wake::Input(0) {
            return Ok(Flow::Continue);
        }
        let Some(frame) = frames.take_latest()? else {
            return Ok(Flow::Continue);
        };
        stage.note_run(frame.header.run_id);
        let h = frame.header;
        let Some(target) = recent
            .iter()
            .rev()
            .find(|(k, _)| *k == (h.run_id, h.episode, h.frame_id))
            .map(|(_, t)| *t)
        else {
            if missing_truths.hit() {
                warn!(
                    "frame {}: no truth of this frame ({} so far); no map",
                    h.frame_id,
                    missing_truths.count()
                );
            }
            return Ok(Flow::Continue);
        };
        best.fill(0);
        let sfc = if truth_config.mode == TruthMapMode::FillMisses {
            let (w, hgt, stride) = (
                frame.width as usize,
                frame.height as usize,
                frame.stride as usize,
            );
            match frame.rgb() {
                Ok(rgb) => match engine.compute(rgb, w, hgt, stride, &mut own, &mut best) {
                    Ok(_) => Some(&own),
                    Err(PerceptionError::NoTemplates) => None,
                    Err(e) => {
                        warn!("frame {}: {e}", h.frame_id);
                        None
                    }
                },
                Err(e) => {
                    warn!("frame {} rejected: {e}", h.frame_id);
                    None
                }
            }
        } else {
            None
        };
        truth_map(&truth_config, &target, sfc, &mut values);
        output.publish_derived(&frame, |m| {
            m.pose = frame.pose;
            m.camera = frame.camera;
            m.values = values;
            m.best_template = best;
            m.guarded_features = 0;
        })?;
        Ok(Flow::Continue)
    })
}
