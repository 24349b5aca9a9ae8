use cel_perception::{PerceptionConfig, SimilarityEngine};
use cel_simulator::oracle::oracle_action;
use cel_simulator::{Scenario, Simulation};
use shared_types::geometry::{pixel_to_block, world_to_pixel};
use shared_types::*;
fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let sets: Vec<String> = args.iter().filter(|a| a.contains('=')).cloned().collect();
    let paths: Vec<String> = args.iter().filter(|a| !a.contains('=')).cloned().collect();
    let cfg: PerceptionConfig = toml::from_str(&sets.join("\n")).unwrap();
    let mut tot = [0usize; 4];
    let mut all_t = Vec::new();
    let mut all_d = Vec::new();
    let mut all_o = Vec::new();
    for path in &paths {
        let scenario = Scenario::load(std::path::Path::new(path), &[]).unwrap();
        let mut engine = SimilarityEngine::new(cfg.clone()).unwrap();
        let (w, h) = (
            scenario.uav.image_width as usize,
            scenario.uav.image_height as usize,
        );
        let mut frame = vec![0u8; w * h * 3];
        let layout = std::alloc::Layout::new::<Templates>();
        let mut templates: Box<Templates> =
            unsafe { Box::from_raw(std::alloc::alloc_zeroed(layout) as *mut Templates) };
        let (mut values, mut best) = ([0.0f32; GRID_CELLS], [0u8; GRID_CELLS]);
        let (mut clear, mut hit, mut occ, mut zero) = (0, 0, 0, 0);
        for seed in 0..3u64 {
            let mut sim = Simulation::new(&scenario, 100 + seed);
            sim.templates(&mut templates, 48);
            engine.set_templates(&templates).unwrap();
            while sim.status == episode_status::RUNNING && sim.step < 900 {
                if sim.step.is_multiple_of(3) {
                    sim.render(&mut frame, w * 3);
                    let s = engine
                        .compute(&frame, w, h, w * 3, &mut values, &mut best)
                        .unwrap();
                    let raw = engine.raw_values();
                    let t = *sim.truth();
                    let dblocks: Vec<(usize, usize)> = sim
                        .distractors
                        .iter()
                        .filter_map(|d| world_to_pixel(&sim.uav, &sim.camera, [d.x, d.y, 1.1]))
                        .filter_map(|(u, v)| pixel_to_block(u, v, w as u32, h as u32))
                        .collect();
                    for &(c, r) in &dblocks {
                        all_d.push(raw[r * GRID + c]);
                    }
                    if let Some((tc, tr)) = t.block {
                        if t.visible_fraction >= 0.99 {
                            all_t.push(raw[tr * GRID + tc]);
                            if !dblocks
                                .iter()
                                .any(|&(c, r)| c.abs_diff(tc) <= 4 && r.abs_diff(tr) <= 4)
                            {
                                clear += 1;
                                let (ac, ar) = s.peak_block;
                                if s.blocks_above_threshold > 0
                                    && ac.abs_diff(tc) <= 1
                                    && ar.abs_diff(tr) <= 1
                                {
                                    hit += 1;
                                }
                            }
                        }
                    }
                    if t.in_image && t.visible_fraction == 0.0 {
                        occ += 1;
                        if s.blocks_above_threshold == 0 {
                            zero += 1;
                        }
                        if t.distractors_in_view == 0 {
                            all_o.push(s.peak_value);
                        }
                    }
                }
                let a = oracle_action(&sim);
                sim.apply(a);
            }
        }
        println!(
            "{:<24} clear hit {:5.1}% ({hit}/{clear})  occluded zero {:5.1}% ({zero}/{occ})",
            path.rsplit('/').next().unwrap(),
            100.0 * hit as f32 / clear.max(1) as f32,
            100.0 * zero as f32 / occ.max(1) as f32
        );
        tot[0] += hit;
        tot[1] += clear;
        tot[2] += zero;
        tot[3] += occ;
    }
    let q = |v: &mut Vec<f32>, p: f32| {
        v.sort_by(|a, b| a.total_cmp(b));
        v.get(((v.len().max(1) - 1) as f32 * p) as usize)
            .copied()
            .unwrap_or(f32::NAN)
    };
    println!("TOTAL {:?}: clear hit {:.1}% occluded zero {:.1}% | target raw p10 {:.3} p50 {:.3} | distractor raw p50 {:.3} p90 {:.3} | occluded (no distractor in view) raw max p50 {:.3} p90 {:.3} p99 {:.3}",
        sets, 100.0 * tot[0] as f32 / tot[1] as f32, 100.0 * tot[2] as f32 / tot[3] as f32,
        q(&mut all_t, 0.1), q(&mut all_t, 0.5), q(&mut all_d, 0.5), q(&mut all_d, 0.9), q(&mut all_o, 0.5), q(&mut all_o, 0.9), q(&mut all_o, 0.99));
}
