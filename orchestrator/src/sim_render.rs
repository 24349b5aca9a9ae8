//! `cel sim render`: pictures of what the camera sees in a scenario, and a top-down map of the
//! episode. The UAV is flown by the truth-steered reference controller (`oracle_action`), so
//! the pictures show the scenario, not an agent.

use cel_simulator::image::{top_down_map, write_png};
use cel_simulator::oracle::oracle_action;
use cel_simulator::{Scenario, Simulation};
use shared_types::episode_status;
use std::path::Path;

/// What a render produced.
#[derive(Debug)]
pub struct RenderReport {
    pub frames_written: usize,
    pub steps: u32,
    pub status: &'static str,
    pub map: std::path::PathBuf,
}

/// Renders `frames` camera images, one every `every` steps, and the map.
pub fn render(
    scenario_path: &Path,
    overrides: &[String],
    seed: u64,
    frames: usize,
    every: usize,
    out: &Path,
) -> Result<RenderReport, String> {
    let scenario = Scenario::load(scenario_path, overrides).map_err(|e| e.to_string())?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut sim = Simulation::new(&scenario, seed);
    let (w, h) = (scenario.uav.image_width, scenario.uav.image_height);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let mut path = vec![[sim.uav.x, sim.uav.y]];
    let mut written = 0;
    let every = every.max(1);
    while written < frames {
        if (sim.step as usize).is_multiple_of(every) {
            sim.render(&mut buf, (w * 3) as usize);
            let file = out.join(format!("frame_{:05}.png", sim.step));
            write_png(&file, w, h, &buf).map_err(|e| e.to_string())?;
            written += 1;
        }
        if sim.status != episode_status::RUNNING {
            break;
        }
        let a = oracle_action(&sim);
        sim.apply(a);
        path.push([sim.uav.x, sim.uav.y]);
    }
    // Fly on (without pictures) to the end of the episode for the map.
    while sim.status == episode_status::RUNNING {
        let a = oracle_action(&sim);
        sim.apply(a);
        path.push([sim.uav.x, sim.uav.y]);
    }
    let (mw, mh, map) = top_down_map(&sim, &path, 6.0);
    let map_path = out.join("map.png");
    write_png(&map_path, mw, mh, &map).map_err(|e| e.to_string())?;
    Ok(RenderReport {
        frames_written: written,
        steps: sim.step,
        status: episode_status::name(sim.status),
        map: map_path,
    })
}
