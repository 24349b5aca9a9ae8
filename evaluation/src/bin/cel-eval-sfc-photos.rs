//! Perception (SFC) on the real-photograph set of `services/perception/tools/make_photo_set.py`:
//! how often the arg-max block holds the pasted copy of the template, and the similarity of the
//! copy, of the rest of the photograph and of photographs without a copy. docs/perception.md,
//! "Measurements" ("The feature and its alternatives", "Design choices"), holds its tables.
//!
//!     cargo run --release -p cel-evaluation --bin cel-eval-sfc-photos -- DIR [--set KEY=VALUE ...]
//!
//! `--set KEY=VALUE` overrides a field of the `[stage]` configuration (TOML syntax), e.g.
//! `--set 'feature="hs"'`. PPM files are read by `cel_perception::ppm` (no image crate).

use cel_perception::{ppm, PerceptionConfig, SimilarityEngine};
use clap::Parser;
use shared_types::{GRID, GRID_CELLS};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    about = "Perception (SFC) on photographs: arg-max on the pasted copy, similarity of the copy, the background and frames without a copy",
    long_about = "Perception (SFC) on the photograph set written by \
                  services/perception/tools/make_photo_set.py (docs/perception.md, \
                  \"Measurements\"): every frame is matched against the set's templates. Prints \
                  how often the map's arg-max holds the pasted copy (overall, per template, per \
                  background), the values of the copy, of the far background and of frames \
                  without a copy, and how many of those give the all-zero map."
)]
struct Args {
    /// Directory written by make_photo_set.py.
    dir: PathBuf,
    /// Configuration overrides, KEY=VALUE in TOML syntax.
    #[arg(long = "set")]
    set: Vec<String>,
    /// Print every frame whose arg-max misses the copy.
    #[arg(long)]
    misses: bool,
}

struct Row {
    file: String,
    template: usize,
    cx: f32,
    cy: f32,
    background: String,
}

fn read_csv(path: &Path) -> Result<Vec<Vec<String>>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(text
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split(',').map(|f| f.trim().to_string()).collect())
        .collect())
}

fn parse<T: std::str::FromStr>(field: Option<&String>, what: &str) -> Result<T, String> {
    field
        .and_then(|f| f.parse().ok())
        .ok_or_else(|| format!("bad {what}: {field:?}"))
}

/// Per frame file: the share of each block covered by the pasted copy.
type Coverage = BTreeMap<String, [f32; GRID_CELLS]>;

fn load(dir: &Path) -> Result<(Vec<Row>, Coverage), String> {
    let mut rows = Vec::new();
    for f in read_csv(&dir.join("truth.csv"))? {
        rows.push(Row {
            file: f.first().cloned().unwrap_or_default(),
            template: parse(f.get(1), "template")?,
            cx: parse(f.get(2), "cx")?,
            cy: parse(f.get(3), "cy")?,
            background: f.get(8).cloned().unwrap_or_default(),
        });
    }
    let mut coverage = BTreeMap::new();
    for f in read_csv(&dir.join("coverage.csv"))? {
        let mut c = [0.0f32; GRID_CELLS];
        for (i, v) in c.iter_mut().enumerate() {
            *v = parse(f.get(i + 1), "coverage")?;
        }
        coverage.insert(f.first().cloned().unwrap_or_default(), c);
    }
    Ok((rows, coverage))
}

#[derive(Default)]
struct Tally {
    frames: usize,
    centre: usize,
    holds: usize,
    quarter: usize,
}

impl Tally {
    fn pct(&self, n: usize) -> f32 {
        100.0 * n as f32 / self.frames.max(1) as f32
    }
}

fn stats(v: &mut [f32]) -> String {
    if v.is_empty() {
        return "-".into();
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f32| v[((v.len() - 1) as f32 * p).round() as usize];
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    format!(
        "mean {:.3}  p5 {:.3}  median {:.3}  p95 {:.3}  max {:.3}",
        mean,
        q(0.05),
        q(0.5),
        q(0.95),
        v[v.len() - 1]
    )
}

fn run(args: &Args) -> Result<(), String> {
    let config: PerceptionConfig =
        toml::from_str(&args.set.join("\n")).map_err(|e| format!("--set: {e}"))?;
    let threshold = config.threshold;
    let mut engine = SimilarityEngine::new(config).map_err(|e| format!("config: {e}"))?;
    let (rows, coverage) = load(&args.dir)?;
    let mut templates = Vec::new();
    for k in 0.. {
        let path = args.dir.join(format!("template_{k}.ppm"));
        if !path.exists() {
            break;
        }
        templates.push(ppm::read(&path).map_err(|e| e.to_string())?);
    }
    if templates.is_empty() {
        return Err(format!("no template_0.ppm in {}", args.dir.display()));
    }
    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    let mut overall = Tally::default();
    let mut per_template: BTreeMap<usize, Tally> = BTreeMap::new();
    let mut per_background: BTreeMap<String, Tally> = BTreeMap::new();
    let (mut target_v, mut far_v, mut hidden_v) = (Vec::new(), Vec::new(), Vec::new());
    let mut hidden_zero = 0usize;
    let mut loaded = usize::MAX;
    for row in &rows {
        let t = templates
            .get(row.template)
            .ok_or_else(|| format!("{}: no template {}", row.file, row.template))?;
        if loaded != row.template {
            engine
                .set_template_images(&[t.template_view()])
                .map_err(|e| format!("template {}: {e}", row.template))?;
            loaded = row.template;
        }
        let frame = ppm::read(&args.dir.join(&row.file)).map_err(|e| e.to_string())?;
        let s = engine
            .compute_image(&frame, &mut values, &mut best)
            .map_err(|e| format!("{}: {e}", row.file))?;
        let raw = *engine.raw_values();
        if row.cx < 0.0 {
            hidden_v.push(s.peak_value);
            if s.blocks_above_threshold == 0 {
                hidden_zero += 1;
            }
            continue;
        }
        let cov = coverage
            .get(&row.file)
            .ok_or_else(|| format!("{}: no coverage row", row.file))?;
        let most = cov.iter().copied().fold(0.0f32, f32::max);
        let centre = shared_types::geometry::pixel_to_block(
            row.cx,
            row.cy,
            frame.width as u32,
            frame.height as u32,
        )
        .map(|(c, r)| r * GRID + c);
        let holds = |b: usize| Some(b) == centre || (cov[b] > 0.0 && cov[b] >= 0.5 * most);
        let (col, r) = s.peak_block;
        let top = r * GRID + col;
        let hit = [
            Some(top) == centre,
            holds(top),
            Some(top) == centre || cov[top] >= 0.25,
        ];
        for tally in [
            &mut overall,
            per_template.entry(row.template).or_default(),
            per_background.entry(row.background.clone()).or_default(),
        ] {
            tally.frames += 1;
            tally.centre += hit[0] as usize;
            tally.holds += hit[1] as usize;
            tally.quarter += hit[2] as usize;
        }
        if !hit[1] && args.misses {
            println!(
                "miss {} (template {}, {}): arg-max ({col},{r}) {:.3} cov {:.2}, best on copy {:.3}",
                row.file,
                row.template,
                row.background,
                s.peak_value,
                cov[top],
                (0..GRID_CELLS)
                    .filter(|&b| holds(b))
                    .map(|b| raw[b])
                    .fold(0.0, f32::max)
            );
        }
        target_v.push(
            (0..GRID_CELLS)
                .filter(|&b| holds(b))
                .map(|b| raw[b])
                .fold(0.0f32, f32::max),
        );
        // Far background: blocks with no part of the copy in their 3x3 neighbourhood (no
        // window of theirs up to three blocks sees it).
        let far = (0..GRID_CELLS).filter(|&b| {
            let (c, r) = ((b % GRID) as isize, (b / GRID) as isize);
            (-1..=1).all(|dy| {
                (-1..=1).all(|dx| {
                    let (x, y) = (c + dx, r + dy);
                    x < 0
                        || y < 0
                        || x >= GRID as isize
                        || y >= GRID as isize
                        || cov[y as usize * GRID + x as usize] == 0.0
                })
            })
        });
        far_v.push(far.map(|b| raw[b]).fold(0.0f32, f32::max));
    }
    println!(
        "photo set {}: {} frames with a copy, {} without; templates {}",
        args.dir.display(),
        overall.frames,
        hidden_v.len(),
        templates.len()
    );
    println!(
        "  arg-max holds the copy: {:.1}%   is its centre block: {:.1}%   >= 25% covered or centre: {:.1}%",
        overall.pct(overall.holds),
        overall.pct(overall.centre),
        overall.pct(overall.quarter)
    );
    for (k, t) in &per_template {
        println!(
            "    template {k}: holds {:.1}% of {}",
            t.pct(t.holds),
            t.frames
        );
    }
    for (b, t) in &per_background {
        println!("    {b:<22} holds {:.1}% of {}", t.pct(t.holds), t.frames);
    }
    println!("  copy (best block on it)      {}", stats(&mut target_v));
    println!("  far background (max/frame)   {}", stats(&mut far_v));
    println!("  frames without copy (max)    {}", stats(&mut hidden_v));
    println!(
        "  frames without copy giving the all-zero map at threshold {threshold}: {}/{}",
        hidden_zero,
        hidden_v.len()
    );
    Ok(())
}

fn main() {
    let args = Args::parse();
    if let Err(e) = run(&args) {
        eprintln!("cel-eval-sfc-photos: {e}");
        std::process::exit(1);
    }
}
