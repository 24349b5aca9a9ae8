//! Memory (SCM) fake-peak elimination on simulator sequences, per scenario: the share of
//! frames whose arg-max block is the true target, raw map S_t^raw against fused map S_t, and
//! the pseudo-peaks per frame in each (docs/memory.md, "Measured on simulator sequences").
//!
//!     cargo run --release -p cel-evaluation --bin cel-eval-scm -- scenarios/*.toml
//!
//! Every step of an episode is rendered, run through the perception stage's engine with the
//! pipeline's perception configuration and fed, as the `SimilarityMap` the perception stage
//! would publish (values, pose, camera, header with episode and frame id), to a
//! `SequentialMemory` with the pipeline's memory configuration. The UAV is flown by the
//! truth-steered reference controller (`oracle_action`) so the target stays mostly in view; it
//! is never part of a pipeline. The true target's block is the simulator's truth (its centre,
//! projected with `world_to_pixel` and `pixel_to_block`).
//!
//! Scoring (`cel_memory::score_map`, the scoring of `evaluate_sequence`): the arg-max is on
//! the target when its block is within Chebyshev distance 1 of the true block; arg-max hits
//! count only frames whose target is in the image and truly visible (visible fraction at
//! least the scenario's `episode.visible_threshold`); a pseudo-peak is a local maximum of at
//! least 0.5 away from the target, counted over all frames.

use cel_memory::{arg_max, score_map, EvalConfig, MemoryConfig, SequentialMemory, View};
use cel_perception::{PerceptionConfig, SimilarityEngine};
use cel_simulator::oracle::oracle_action;
use cel_simulator::{FrameTruth, Scenario, Simulation};
use clap::Parser;
use shared_types::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(
    about = "Memory (SCM) on simulator sequences: arg-max on target and pseudo-peaks, raw vs fused",
    long_about = "Memory (SCM) on simulator sequences (docs/memory.md, \"Measured on simulator \
                  sequences\"): for every scenario, `--seeds` episodes of up \
                  to `--steps` steps flown by the truth-steered reference controller; every frame \
                  is rendered, turned into a similarity map by the perception engine and fused by \
                  the memory, both configured as in the pipeline file. Prints a markdown table: \
                  frames, arg-max on target (raw, fused) over frames with the target in the image \
                  and visible, pseudo-peaks per frame (raw, fused) over all frames."
)]
struct Args {
    /// Scenario files (TOML), e.g. scenarios/*.toml.
    #[arg(required = true, value_name = "SCENARIO.toml")]
    scenarios: Vec<PathBuf>,
    /// Pipeline file whose `[stages.perception.config]` and `[stages.memory.config]` configure
    /// the engine and the memory.
    #[arg(long, value_name = "PIPELINE.toml", default_value = default_pipeline())]
    pipeline: PathBuf,
    /// Override a field of the memory configuration of the pipeline file, as TOML
    /// (`--memory-set dominance_exponent=0`, `--memory-set peaks.min_value=0.4`); repeatable.
    #[arg(long = "memory-set", value_name = "KEY=VALUE")]
    memory_set: Vec<String>,
    /// Override the perception threshold of the pipeline file.
    #[arg(long)]
    threshold: Option<f32>,
    /// Episodes per scenario (seeds `--first-seed`, `--first-seed` + 1, ...).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Simulator seed of the first episode.
    #[arg(long, default_value_t = 100)]
    first_seed: u64,
    /// Step limit per episode.
    #[arg(long, default_value_t = 900)]
    steps: u32,
    /// Template side in pixels (the simulator stage's default).
    #[arg(long, default_value_t = 48)]
    template_side: usize,
    /// Write one CSV line per frame here (truth, raw and fused arg-max, every track with its
    /// position, cumulative similarity and persistence), for looking into single frames.
    #[arg(long, value_name = "FILE.csv")]
    trace: Option<PathBuf>,
}

fn default_pipeline() -> &'static str {
    concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../orchestrator/pipelines/cel-rules.toml"
    )
}

/// The perception and memory configuration of a pipeline file.
fn pipeline_configs(
    path: &Path,
    memory_set: &[String],
) -> Result<(PerceptionConfig, MemoryConfig), String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("{}: cannot read pipeline file: {e}", path.display()))?;
    let table: toml::Table =
        toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let section = |stage: &str| -> toml::Table {
        table
            .get("stages")
            .and_then(|s| s.get(stage))
            .and_then(|s| s.get("config"))
            .and_then(|c| c.as_table())
            .cloned()
            .unwrap_or_default()
    };
    let perception: PerceptionConfig = section("perception")
        .try_into()
        .map_err(|e| format!("{}: [stages.perception.config]: {e}", path.display()))?;
    let mut memory_table = section("memory");
    for kv in memory_set {
        let (key, value) = kv
            .split_once('=')
            .ok_or_else(|| format!("--memory-set {kv}: expected KEY=VALUE"))?;
        let value: toml::Table = toml::from_str(&format!("v = {value}"))
            .map_err(|e| format!("--memory-set {kv}: {e}"))?;
        let mut table = &mut memory_table;
        let mut parts: Vec<&str> = key.trim().split('.').collect();
        let last = parts.pop().unwrap_or_default();
        for part in parts {
            table = table
                .entry(part)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .ok_or_else(|| format!("--memory-set {kv}: {part} is not a table"))?;
        }
        table.insert(last.to_string(), value["v"].clone());
    }
    let memory: MemoryConfig = memory_table
        .try_into()
        .map_err(|e| format!("{}: [stages.memory.config]: {e}", path.display()))?;
    Ok((perception, memory))
}

/// Totals of one scenario.
#[derive(Default)]
struct Totals {
    frames: u64,
    /// Frames with the target in the image and truly visible (the hit denominator).
    scored: u64,
    raw_hits: u64,
    fused_hits: u64,
    /// Scored frames the fused map gets right and the raw one wrong, and the other way.
    fused_only: u64,
    raw_only: u64,
    /// Scored frames whose raw map has some value within the hit radius of the target: what a
    /// memory that reweights the raw map can reach at most.
    target_in_raw: u64,
    raw_pseudo: u64,
    fused_pseudo: u64,
    /// Frames with at least one distractor in view, and the hits among the scored ones.
    distractor_scored: u64,
    distractor_raw_hits: u64,
    distractor_fused_hits: u64,
    memory_errors: u64,
    /// Frames the perception engine refused (not fed to the memory).
    perception_errors: u64,
    memory_ns: u128,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let (mut perception, memory_cfg) = match pipeline_configs(&args.pipeline, &args.memory_set) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("cel-eval-scm: {e}");
            return ExitCode::from(2);
        }
    };
    if let Some(t) = args.threshold {
        perception.threshold = t;
    }
    // Load every scenario first: a bad path fails before any work.
    let mut scenarios = Vec::new();
    for p in &args.scenarios {
        match Scenario::load(p, &[]) {
            Ok(s) => scenarios.push(s),
            Err(e) => {
                eprintln!("cel-eval-scm: {e}");
                return ExitCode::from(2);
            }
        }
    }
    let mut engine = match SimilarityEngine::new(perception.clone()) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("cel-eval-scm: perception config: {e}");
            return ExitCode::from(2);
        }
    };
    let mut memory = match SequentialMemory::new(memory_cfg) {
        Ok(m) => Box::new(m),
        Err(e) => {
            eprintln!("cel-eval-scm: memory config: {e}");
            return ExitCode::from(2);
        }
    };
    let eval = EvalConfig::default();
    let mut trace = match args.trace.as_ref().map(std::fs::File::create).transpose() {
        Ok(f) => f.map(std::io::BufWriter::new),
        Err(e) => {
            eprintln!("cel-eval-scm: trace file: {e}");
            return ExitCode::from(2);
        }
    };
    if let Some(f) = trace.as_mut() {
        let _ = writeln!(
            f,
            "scenario,seed,step,in_image,visible,target_col,target_row,distractors_in_view,\
             raw_col,raw_row,raw_max,raw_at_target,fused_col,fused_row,fused_max,fused_at_target,\
             raw_hit,fused_hit,raw_pseudo,fused_pseudo,tracks"
        );
    }
    println!(
        "pipeline {}, perception threshold {} pixel step {}, seeds {}-{} x up to {} steps, every frame{}\n",
        std::fs::canonicalize(&args.pipeline)
            .unwrap_or_else(|_| args.pipeline.clone())
            .display(),
        perception.threshold,
        perception.pixel_step,
        args.first_seed,
        (args.first_seed + args.seeds).saturating_sub(1),
        args.steps,
        if args.memory_set.is_empty() {
            String::new()
        } else {
            format!(", memory overrides {}", args.memory_set.join(" "))
        }
    );
    println!("| scenario | frames | scored frames | arg-max on target, raw | fused | pseudo-peaks/frame, raw | fused |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    let mut templates: Box<Templates> = Message::boxed_zeroed();
    let mut map: Box<SimilarityMap> = Message::boxed_zeroed();
    let mut out: Box<FusedState> = Message::boxed_zeroed();
    let mut best = [0u8; GRID_CELLS];
    for scenario in &scenarios {
        let (w, h) = (scenario.uav.image_width, scenario.uav.image_height);
        let mut frame = vec![0u8; (w * h * 3) as usize];
        let mut t = Totals::default();
        for seed in 0..args.seeds {
            let mut sim = Simulation::new(scenario, args.first_seed + seed);
            sim.templates(&mut templates, args.template_side);
            if let Err(e) = engine.set_templates(&templates) {
                eprintln!("cel-eval-scm: {}: templates: {e}", scenario.name);
                return ExitCode::FAILURE;
            }
            while sim.status == episode_status::RUNNING && sim.step < args.steps {
                sim.render(&mut frame, (w * 3) as usize);
                let computed = engine.compute(
                    &frame,
                    w as usize,
                    h as usize,
                    (w * 3) as usize,
                    &mut map.values,
                    &mut best,
                );
                if computed.is_ok() {
                    map.header = Header {
                        run_id: 1,
                        episode: seed as u32,
                        frame_id: sim.step as u64,
                        capture_ns: sim.step as u64 * FRAME_PERIOD_NS,
                        ..Header::default()
                    };
                    map.pose = sim.uav;
                    map.camera = sim.camera;
                    map.best_template = best;
                    let start = Instant::now();
                    if memory.update(&map, &mut out).is_err() {
                        t.memory_errors += 1;
                    }
                    t.memory_ns += start.elapsed().as_nanos();
                    let truth = *sim.truth();
                    let block = truth.block.filter(|_| truth.in_image);
                    let (raw_hit, raw_pseudo) = score_map(&out.raw, block, &eval);
                    let (fused_hit, fused_pseudo) = score_map(&out.fused, block, &eval);
                    t.frames += 1;
                    t.raw_pseudo += raw_pseudo;
                    t.fused_pseudo += fused_pseudo;
                    let visible = truth.visible_fraction >= scenario.episode.visible_threshold;
                    if let Some(f) = trace.as_mut() {
                        write_trace(
                            f,
                            &scenario.name,
                            seed,
                            sim.step,
                            &truth,
                            visible,
                            &out,
                            &memory,
                            &memory_cfg,
                            [(raw_hit, raw_pseudo), (fused_hit, fused_pseudo)],
                        );
                    }
                    if block.is_some() && visible {
                        t.scored += 1;
                        t.raw_hits += raw_hit as u64;
                        t.fused_hits += fused_hit as u64;
                        t.fused_only += (fused_hit && !raw_hit) as u64;
                        t.raw_only += (raw_hit && !fused_hit) as u64;
                        t.target_in_raw += block.is_some_and(|(c, r)| {
                            let rad = eval.hit_radius_blocks as usize;
                            (0..GRID_CELLS).any(|i| {
                                out.raw[i] > 0.0
                                    && (i % GRID).abs_diff(c) <= rad
                                    && (i / GRID).abs_diff(r) <= rad
                            })
                        }) as u64;
                        if truth.distractors_in_view > 0 {
                            t.distractor_scored += 1;
                            t.distractor_raw_hits += raw_hit as u64;
                            t.distractor_fused_hits += fused_hit as u64;
                        }
                    }
                }
                if computed.is_err() {
                    t.perception_errors += 1;
                }
                let a = oracle_action(&sim);
                sim.apply(a);
            }
        }
        let pct = cel_evaluation::share;
        let per = |a: u64, b: u64| {
            if b == 0 {
                "n/a".to_string()
            } else {
                format!("{:.2}", a as f64 / b as f64)
            }
        };
        println!(
            "| {} | {} | {} | {} | {} | {} | {} |",
            scenario.name,
            t.frames,
            t.scored,
            pct(t.raw_hits, t.scored),
            pct(t.fused_hits, t.scored),
            per(t.raw_pseudo, t.frames),
            per(t.fused_pseudo, t.frames)
        );
        eprintln!(
            "{}: target in the raw map (ceiling) {}; fused-only hits {}, raw-only hits {}; scored frames with a distractor in view {} \
             (raw {}, fused {}); perception errors {}; memory errors {}; memory update mean {:.1} us",
            scenario.name,
            pct(t.target_in_raw, t.scored),
            t.fused_only,
            t.raw_only,
            t.distractor_scored,
            pct(t.distractor_raw_hits, t.distractor_scored),
            pct(t.distractor_fused_hits, t.distractor_scored),
            t.perception_errors,
            t.memory_errors,
            if t.frames == 0 {
                0.0
            } else {
                t.memory_ns as f64 / t.frames as f64 / 1000.0
            }
        );
    }
    ExitCode::SUCCESS
}

/// One CSV line of `--trace`.
#[allow(clippy::too_many_arguments)]
fn write_trace(
    f: &mut impl Write,
    scenario: &str,
    seed: u64,
    step: u32,
    truth: &FrameTruth,
    visible: bool,
    out: &FusedState,
    memory: &SequentialMemory,
    cfg: &MemoryConfig,
    scores: [(bool, u64); 2],
) {
    let (tc, tr) = truth.block.map_or((-1, -1), |(c, r)| (c as i64, r as i64));
    let am = |m: &[f32; GRID_CELLS]| match arg_max(m) {
        Some(i) => ((i % GRID) as i64, (i / GRID) as i64, m[i]),
        None => (-1, -1, 0.0),
    };
    let at = |m: &[f32; GRID_CELLS]| truth.block.map_or(0.0, |(c, r)| m[r * GRID + c]);
    let (rc, rr, rv) = am(&out.raw);
    let (fc, fr, fv) = am(&out.fused);
    let view = View::new(&out.pose, &out.camera, cfg).ok();
    let mut tracks = String::new();
    for tp in memory.tracks() {
        let g = view
            .and_then(|v| v.ground_to_grid(tp.world, cfg.ground_z))
            .unwrap_or([-1.0, -1.0]);
        tracks.push_str(&format!(
            "{}@{:.1}/{:.1}:{:.2}:{:.3} ",
            tp.id, g[0], g[1], tp.cumulative, tp.persistence
        ));
    }
    let _ = writeln!(
        f,
        "{scenario},{seed},{step},{},{},{tc},{tr},{},{rc},{rr},{rv:.3},{:.3},{fc},{fr},{fv:.3},{:.3},{},{},{},{},{}",
        truth.in_image as u8,
        visible as u8,
        truth.distractors_in_view,
        at(&out.raw),
        at(&out.fused),
        scores[0].0 as u8,
        scores[1].0 as u8,
        scores[0].1,
        scores[1].1,
        tracks.trim_end()
    );
}
