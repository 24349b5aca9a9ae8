//! Pictures for people: PNG files of camera frames and a top-down map of an episode (UAV path,
//! target route, occluders, distractors).

use crate::sim::Simulation;
use crate::world::TEXELS_PER_M;
use std::path::Path;

/// Why an image could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: PNG encoding failed: {detail}")]
    Encode { path: String, detail: String },
}

/// Writes an RGB8 image as PNG.
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), ImageError> {
    let p = path.display().to_string();
    let file = std::fs::File::create(path).map_err(|source| ImageError::Io {
        path: p.clone(),
        source,
    })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(|e| ImageError::Encode {
        path: p.clone(),
        detail: e.to_string(),
    })?;
    writer
        .write_image_data(&rgb[..(width * height * 3) as usize])
        .map_err(|e| ImageError::Encode {
            path: p,
            detail: e.to_string(),
        })
}

fn put(rgb: &mut [u8], w: usize, h: usize, x: isize, y: isize, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
        let i = (y as usize * w + x as usize) * 3;
        rgb[i..i + 3].copy_from_slice(&c);
    }
}

fn line(
    rgb: &mut [u8],
    w: usize,
    h: usize,
    a: (f32, f32),
    b: (f32, f32),
    c: [u8; 3],
    thick: isize,
) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) as usize).max(1);
    for i in 0..=n {
        let t = i as f32 / n as f32;
        let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        for dy in -thick..=thick {
            for dx in -thick..=thick {
                put(rgb, w, h, x as isize + dx, y as isize + dy, c);
            }
        }
    }
}

fn disc(rgb: &mut [u8], w: usize, h: usize, c0: (f32, f32), r: f32, c: [u8; 3], ring: bool) {
    let ri = r.ceil() as isize + 1;
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let d = ((dx * dx + dy * dy) as f32).sqrt();
            if (ring && (d - r).abs() < 1.0) || (!ring && d <= r) {
                put(rgb, w, h, c0.0 as isize + dx, c0.1 as isize + dy, c);
            }
        }
    }
}

/// A top-down map of the episode at `px_per_m`: ground, buildings, canopies (rings),
/// the route (yellow; occluded stretches red), distractors (magenta), the UAV path (cyan,
/// start as a white disc) and the target (red disc). North (+y) is up.
pub fn top_down_map(sim: &Simulation, uav_path: &[[f32; 2]], px_per_m: f32) -> (u32, u32, Vec<u8>) {
    let world = &sim.world;
    let w = (world.bounds.x_max * px_per_m) as usize;
    let h = (world.bounds.y_max * px_per_m) as usize;
    let mut rgb = vec![0u8; w * h * 3];
    let to_px = |x: f32, y: f32| (x * px_per_m, (world.bounds.y_max - y) * px_per_m);
    for py in 0..h {
        for px in 0..w {
            let x = (px as f32 + 0.5) / px_per_m;
            let y = world.bounds.y_max - (py as f32 + 0.5) / px_per_m;
            let c = world
                .ground
                .sample(x.min(world.ground.width as f32 / TEXELS_PER_M - 0.01), y);
            let i = (py * w + px) * 3;
            rgb[i..i + 3].copy_from_slice(&c);
        }
    }
    for b in &world.buildings {
        let (x0, y0) = to_px(b.cx - b.hx, b.cy + b.hy);
        let (x1, y1) = to_px(b.cx + b.hx, b.cy - b.hy);
        for py in y0 as isize..y1 as isize {
            for px in x0 as isize..x1 as isize {
                put(
                    &mut rgb,
                    w,
                    h,
                    px,
                    py,
                    if b.passage { [150, 60, 60] } else { b.roof },
                );
            }
        }
    }
    for t in &world.trees {
        disc(
            &mut rgb,
            w,
            h,
            to_px(t.x, t.y),
            t.canopy_r * px_per_m,
            [20, 70, 20],
            true,
        );
    }
    let pts = &world.route.points;
    for wnd in pts.windows(2) {
        line(
            &mut rgb,
            w,
            h,
            to_px(wnd[0][0], wnd[0][1]),
            to_px(wnd[1][0], wnd[1][1]),
            [240, 220, 40],
            1,
        );
    }
    for &(a, b) in &world.occluded_stretches {
        let mut s = a;
        while s < b {
            let (p, _) = world.route.at(s);
            let (q, _) = world.route.at((s + 0.5).min(b));
            line(
                &mut rgb,
                w,
                h,
                to_px(p[0], p[1]),
                to_px(q[0], q[1]),
                [230, 30, 30],
                1,
            );
            s += 0.5;
        }
    }
    for d in &sim.distractors {
        disc(&mut rgb, w, h, to_px(d.x, d.y), 2.5, [230, 40, 230], false);
    }
    for wnd in uav_path.windows(2) {
        line(
            &mut rgb,
            w,
            h,
            to_px(wnd[0][0], wnd[0][1]),
            to_px(wnd[1][0], wnd[1][1]),
            [40, 230, 240],
            0,
        );
    }
    if let Some(s) = uav_path.first() {
        disc(
            &mut rgb,
            w,
            h,
            to_px(s[0], s[1]),
            4.0,
            [255, 255, 255],
            false,
        );
    }
    if let Some(end) = pts.last() {
        disc(
            &mut rgb,
            w,
            h,
            to_px(end[0], end[1]),
            5.0,
            [240, 220, 40],
            true,
        );
    }
    disc(
        &mut rgb,
        w,
        h,
        to_px(sim.target.x, sim.target.y),
        3.5,
        [255, 30, 30],
        false,
    );
    (w as u32, h as u32, rgb)
}
