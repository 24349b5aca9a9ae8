//! The cognition stage process: `fused` + `world` -> `decision`. The algorithm is in lib.rs.

use cel_cognition::{Cognition, CognitionConfig, Notice, Transition};
use cel_stage::{exit_with, CommonArgs, Flow, Input, Stage, StageError, StopReason, Wake};
use clap::Parser;
use shared_types::{Decision, FusedState, StageId, WorldMap};

#[derive(Parser)]
#[command(about = "CEL cognition stage: ACM, RRM (Rule 1, Rule 2), AEM and the COF terms")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
}

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn take_world(world_in: &Input<WorldMap>, cognition: &mut Cognition) -> Result<(), StageError> {
    if let Some(map) = world_in.take_latest()? {
        match cognition.set_world(&map) {
            Ok(s) => cel_stage::info!(
                "world map: {} obstacles ({} rejected{})",
                s.obstacles,
                s.rejected,
                if s.truncated { ", count truncated" } else { "" }
            ),
            Err(e) => cel_stage::warn!("world map refused, keeping the previous one: {e}"),
        }
    }
    Ok(())
}

fn run(args: &Args) -> Result<StopReason, StageError> {
    let stage = Stage::start(StageId::Cognition, StageId::Cognition.name(), &args.common)?;
    let config: CognitionConfig = stage.config_section("stage")?;
    let mut cognition = Cognition::new(config).map_err(|e| StageError::Config {
        path: args
            .common
            .config
            .as_ref()
            .map_or("<no config>".into(), |p| p.display().to_string()),
        detail: e.to_string(),
    })?;
    cel_stage::info!("rules: {:?}", cognition.config().rules);
    let fused_in: Input<FusedState> = stage.input()?;
    let world_in: Input<WorldMap> = stage.input()?;
    let decision_out = stage.output::<Decision>()?;
    let mut noticed: Vec<Notice> = Vec::new();
    stage.run(&[&fused_in, &world_in], None, |wake| {
        if !matches!(wake, Wake::Input(_)) {
            return Ok(Flow::Continue);
        }
        // The newest world first, so a frame never plans on a map older than what arrived.
        take_world(&world_in, &mut cognition)?;
        let Some(fused) = fused_in.take_latest()? else {
            return Ok(Flow::Continue);
        };
        stage.note_run(fused.header.run_id);
        let mut result = None;
        decision_out.publish_derived(&fused, |d| result = Some(cognition.decide(&fused, d)))?;
        match result {
            Some(Ok(stats)) => {
                if let Some(n) = stats.notice.filter(|n| !noticed.contains(n)) {
                    cel_stage::info!("{}", n.message());
                    noticed.push(n);
                }
                if stats.transition != Transition::None {
                    cel_stage::debug!(
                        "frame {}: {:?} ({:?}, route {:?})",
                        fused.header.frame_id,
                        stats.transition,
                        stats.class,
                        stats.route
                    );
                }
            }
            Some(Err(e)) => {
                stage
                    .counters()
                    .errors
                    .set(stage.counters().errors.get() + 1);
                cel_stage::warn!("{e}; published a hold");
            }
            None => {}
        }
        Ok(Flow::Continue)
    })
}
