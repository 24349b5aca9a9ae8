//! The cognition stage process: `fused` + `world` -> `decision`. The algorithm is in lib.rs.

use cel_cognition::{Cognition, CognitionConfig, Notice, Transition};
use cel_stage::{exit_with, CommonArgs, Flow, Input, Stage, StageError, StopReason, Wake};
use clap::Parser;
use shared_types::{Decision, FusedState, StageId, WorldMap};
use std::io::Write;

/// A diagnostic, off unless set: the directory the stage writes both search beliefs to, every
/// particle every frame, one CSV per process (docs/cognition.md, "Looking at the beliefs").
const BELIEF_DUMP_ENV: &str = "CEL_BELIEF_DUMP";

/// The belief dump's file, opened when `CEL_BELIEF_DUMP` names a directory.
fn open_belief_dump() -> Result<Option<std::io::BufWriter<std::fs::File>>, StageError> {
    let Some(dir) = std::env::var_os(BELIEF_DUMP_ENV) else {
        return Ok(None);
    };
    let path = std::path::Path::new(&dir).join(format!("beliefs-{}.csv", std::process::id()));
    let io = |e: std::io::Error| {
        StageError::Usage(format!("{BELIEF_DUMP_ENV}: {}: {e}", path.display()))
    };
    std::fs::create_dir_all(&dir).map_err(io)?;
    let mut out = std::io::BufWriter::new(std::fs::File::create(&path).map_err(io)?);
    writeln!(out, "run_id,episode,frame,belief,x,y,w,state,class").map_err(io)?;
    cel_stage::info!("writing the beliefs to {}", path.display());
    Ok(Some(out))
}

/// One frame's beliefs into the dump.
fn dump_beliefs(
    out: &mut impl Write,
    cognition: &Cognition,
    fused: &FusedState,
) -> std::io::Result<()> {
    let (watch, gate) = cognition.beliefs();
    for (name, belief) in [("watch", watch), ("gate", gate)] {
        let Some(b) = belief else { continue };
        for q in b.particles(&fused.pose, &fused.camera, cognition.world()) {
            writeln!(
                out,
                "{},{},{},{name},{:.3},{:.3},{:.6},{},{}",
                fused.header.run_id,
                fused.header.episode,
                fused.header.frame_id,
                q.x,
                q.y,
                q.w,
                q.state,
                q.class
            )?;
        }
    }
    Ok(())
}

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
    let mut cognition = Cognition::new(config).map_err(|e| stage.config_error(e.to_string()))?;
    cel_stage::info!("rules: {:?}", cognition.config().rules);
    let fused_in: Input<FusedState> = stage.input()?;
    let world_in: Input<WorldMap> = stage.input()?;
    let decision_out = stage.output::<Decision>()?;
    let mut noticed: Vec<Notice> = Vec::new();
    let mut belief_dump = open_belief_dump()?;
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
                if let Some(out) = belief_dump.as_mut() {
                    if let Err(e) = dump_beliefs(out, &cognition, &fused) {
                        cel_stage::warn!("{BELIEF_DUMP_ENV}: {e}; the dump stops here");
                        belief_dump = None;
                    }
                }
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
