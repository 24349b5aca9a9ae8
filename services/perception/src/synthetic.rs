//! Synthetic scenes for tests, benchmarks and calibration: a textured, distractor-free ground
//! (grass, soil, concrete, roads, roofs, trees) and a target sprite pasted at any scale and
//! rotation, with the share of every block it covers as truth. Deterministic from a seed.

use shared_types::rng::SplitMix64;
use shared_types::{GRID, GRID_CELLS};

/// The synthetic scenes' generator: the workspace's SplitMix64 with this crate's own salt
/// (the scenes the tests were calibrated on), and every method of it through `Deref`.
#[derive(Debug, Clone)]
pub struct Rng(SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(SplitMix64::salted(seed, 0x5DEE_CE66_D1CE_4E5B))
    }
}

impl std::ops::Deref for Rng {
    type Target = SplitMix64;
    fn deref(&self) -> &SplitMix64 {
        &self.0
    }
}

impl std::ops::DerefMut for Rng {
    fn deref_mut(&mut self) -> &mut SplitMix64 {
        &mut self.0
    }
}

/// An RGB8 image, `width * 3` bytes per row.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Image {
    pub fn new(width: usize, height: usize) -> Self {
        Image {
            width,
            height,
            rgb: vec![0; width * height * 3],
        }
    }

    pub fn stride(&self) -> usize {
        self.width * 3
    }

    /// This image as a template for [`crate::SimilarityEngine::set_template_images`].
    pub fn template_view(&self) -> crate::TemplateView<'_> {
        crate::TemplateView {
            width: self.width,
            height: self.height,
            rgb: &self.rgb,
        }
    }

    pub fn get(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    pub fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        let i = (y * self.width + x) * 3;
        self.rgb[i..i + 3].copy_from_slice(&c);
    }

    /// The `w` x `h` window at (x0, y0) (clipped to the image).
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Image {
        let w = w.min(self.width.saturating_sub(x0));
        let h = h.min(self.height.saturating_sub(y0));
        let mut out = Image::new(w, h);
        for y in 0..h {
            let src = ((y0 + y) * self.width + x0) * 3;
            out.rgb[y * w * 3..(y + 1) * w * 3].copy_from_slice(&self.rgb[src..src + w * 3]);
        }
        out
    }
}

/// HSV (h in degrees, s and v in 0..1) to RGB8.
pub fn hsv(h: f32, s: f32, v: f32) -> [u8; 3] {
    let h = h.rem_euclid(360.0) / 60.0;
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    let q = |f: f32| ((f + m) * 255.0).round().clamp(0.0, 255.0) as u8;
    [q(r), q(g), q(b)]
}

/// RGB8 to HSV (h in degrees, s and v in 0..1).
pub fn to_hsv(c: [u8; 3]) -> (f32, f32, f32) {
    let (r, g, b) = (c[0] as f32, c[1] as f32, c[2] as f32);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let v = max / 255.0;
    let s = if max > 0.0 { d / max } else { 0.0 };
    let h = if d == 0.0 {
        0.0
    } else if max == r {
        60.0 * ((g - b) / d).rem_euclid(6.0)
    } else if max == g {
        60.0 * ((b - r) / d + 2.0)
    } else {
        60.0 * ((r - g) / d + 4.0)
    };
    (h, s, v)
}

/// Smooth value noise in 0..1 with lattice spacing `cell` pixels.
struct ValueNoise {
    lattice: Vec<f32>,
    cols: usize,
    cell: f32,
}

impl ValueNoise {
    fn new(width: usize, height: usize, cell: f32, rng: &mut Rng) -> Self {
        let cols = (width as f32 / cell) as usize + 2;
        let rows = (height as f32 / cell) as usize + 2;
        ValueNoise {
            lattice: (0..cols * rows).map(|_| rng.unit()).collect(),
            cols,
            cell,
        }
    }

    fn at(&self, x: f32, y: f32) -> f32 {
        let (fx, fy) = (x / self.cell, y / self.cell);
        let (ix, iy) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - ix as f32, fy - iy as f32);
        let s = |t: f32| t * t * (3.0 - 2.0 * t);
        let (sx, sy) = (s(tx), s(ty));
        let l = |c: usize, r: usize| self.lattice[r * self.cols + c];
        let top = l(ix, iy) * (1.0 - sx) + l(ix + 1, iy) * sx;
        let bottom = l(ix, iy + 1) * (1.0 - sx) + l(ix + 1, iy + 1) * sx;
        top * (1.0 - sy) + bottom * sy
    }
}

/// A textured ground seen from above, free of target-like colours: patches of grass, soil and
/// concrete, roads, roofs and tree crowns, with pixel noise.
pub fn terrain(width: usize, height: usize, rng: &mut Rng) -> Image {
    let mut img = Image::new(width, height);
    let region = ValueNoise::new(width, height, 90.0, rng);
    let detail = ValueNoise::new(width, height, 7.0, rng);
    let grass_h = rng.range(85.0, 125.0);
    let soil_h = rng.range(28.0, 42.0);
    for y in 0..height {
        for x in 0..width {
            let r = region.at(x as f32, y as f32);
            let d = detail.at(x as f32, y as f32);
            let c = if r < 0.45 {
                hsv(grass_h + 10.0 * d, 0.35 + 0.25 * d, 0.30 + 0.30 * d)
            } else if r < 0.70 {
                hsv(soil_h + 6.0 * d, 0.25 + 0.2 * d, 0.28 + 0.25 * d)
            } else {
                hsv(40.0, 0.06 * d, 0.45 + 0.25 * d)
            };
            img.set(x, y, c);
        }
    }
    // Roads: straight grey bands.
    for _ in 0..1 + rng.below(3) {
        let horizontal = rng.unit() < 0.5;
        let at = rng.below(if horizontal { height } else { width });
        let half = 4 + rng.below(8);
        let grey = rng.range(0.35, 0.6);
        for y in 0..height {
            for x in 0..width {
                let p = if horizontal { y } else { x };
                if p + half >= at && p < at + half {
                    let n = rng.range(-0.03, 0.03);
                    img.set(x, y, hsv(0.0, 0.0, grey + n));
                }
            }
        }
    }
    // Roofs: rectangles in greys, dull beige and dark slate.
    for _ in 0..rng.below(6) {
        let (w, h) = (12 + rng.below(50), 12 + rng.below(50));
        let (x0, y0) = (rng.below(width), rng.below(height));
        let c = match rng.below(3) {
            0 => hsv(0.0, 0.0, rng.range(0.3, 0.8)),
            1 => hsv(rng.range(30.0, 45.0), 0.2, rng.range(0.5, 0.7)),
            _ => hsv(rng.range(190.0, 220.0), 0.12, rng.range(0.25, 0.4)),
        };
        for y in y0..(y0 + h).min(height) {
            for x in x0..(x0 + w).min(width) {
                img.set(x, y, c);
            }
        }
    }
    // Tree crowns: dark green discs.
    for _ in 0..rng.below(12) {
        let r = 5.0 + rng.range(0.0, 12.0);
        let (cx, cy) = (rng.range(0.0, width as f32), rng.range(0.0, height as f32));
        let c = hsv(
            rng.range(95.0, 130.0),
            rng.range(0.4, 0.6),
            rng.range(0.2, 0.35),
        );
        fill_disc(&mut img, cx, cy, r, c);
    }
    // Sensor noise.
    for v in img.rgb.iter_mut() {
        *v = (*v as f32 + rng.range(-6.0, 6.0)).clamp(0.0, 255.0) as u8;
    }
    img
}

fn fill_disc(img: &mut Image, cx: f32, cy: f32, r: f32, c: [u8; 3]) {
    let (x0, x1) = (
        (cx - r).max(0.0) as usize,
        ((cx + r) as usize + 1).min(img.width),
    );
    let (y0, y1) = (
        (cy - r).max(0.0) as usize,
        ((cy + r) as usize + 1).min(img.height),
    );
    for y in y0..y1 {
        for x in x0..x1 {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            if dx * dx + dy * dy <= r * r {
                img.set(x, y, c);
            }
        }
    }
}

/// An image with a mask of the pixels that belong to the object.
#[derive(Debug, Clone, PartialEq)]
pub struct Sprite {
    pub image: Image,
    pub mask: Vec<bool>,
}

impl Sprite {
    /// The whole image as the object (a rectangular cut).
    pub fn opaque(image: Image) -> Self {
        let mask = vec![true; image.width * image.height];
        Sprite { image, mask }
    }

    /// The same object with every pixel's HSV colour mapped by `f` (a look-alike).
    pub fn recoloured(&self, f: impl Fn(f32, f32, f32) -> (f32, f32, f32)) -> Sprite {
        let mut out = self.clone();
        for i in 0..self.mask.len() {
            let p = [
                self.image.rgb[i * 3],
                self.image.rgb[i * 3 + 1],
                self.image.rgb[i * 3 + 2],
            ];
            let (h, s, v) = to_hsv(p);
            let (h, s, v) = f(h, s, v);
            out.image.rgb[i * 3..i * 3 + 3].copy_from_slice(&hsv(
                h,
                s.clamp(0.0, 1.0),
                v.clamp(0.0, 1.0),
            ));
        }
        out
    }

    /// The same object with every hue turned by `degrees` (a colour-shifted look-alike).
    pub fn hue_shifted(&self, degrees: f32) -> Sprite {
        self.recoloured(|h, s, v| (h + degrees, s, v))
    }

    /// The same colours in another texture: the object's pixels shuffled within its mask
    /// (identical colour histogram and outline, salt-and-pepper texture).
    pub fn scrambled(&self, seed: u64) -> Sprite {
        let mut out = self.clone();
        let idx: Vec<usize> = (0..self.mask.len()).filter(|&i| self.mask[i]).collect();
        let mut order = idx.clone();
        let mut rng = Rng::new(seed);
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i + 1));
        }
        for (&dst, &src) in idx.iter().zip(&order) {
            let c = self
                .image
                .get(src % self.image.width, src / self.image.width);
            out.image
                .set(dst % self.image.width, dst / self.image.width, c);
        }
        out
    }

    /// The same colours in another shape: the object's pixels sorted by hue and laid out
    /// row by row in a rectangle of about the same area and aspect ratio (identical colour
    /// histogram, different layout).
    pub fn rearranged(&self) -> Sprite {
        let mut colours: Vec<[u8; 3]> = (0..self.mask.len())
            .filter(|&i| self.mask[i])
            .map(|i| {
                [
                    self.image.rgb[i * 3],
                    self.image.rgb[i * 3 + 1],
                    self.image.rgb[i * 3 + 2],
                ]
            })
            .collect();
        colours.sort_by(|a, b| to_hsv(*a).0.total_cmp(&to_hsv(*b).0));
        let aspect = self.image.width as f32 / self.image.height.max(1) as f32;
        let h = ((colours.len() as f32 / aspect).sqrt().ceil() as usize).max(1);
        let w = colours.len().div_ceil(h).max(1);
        let mut image = Image::new(w, h);
        let mut mask = vec![false; w * h];
        for (i, c) in colours.iter().enumerate() {
            image.set(i % w, i / w, *c);
            mask[i] = true;
        }
        Sprite { image, mask }
    }
}

/// The target of the synthetic tests, seen from above: a red jacket (ellipse), a dark blue
/// backpack, a skin-tone head and a white stripe, `side` pixels tall.
pub fn target_sprite(side: usize) -> Sprite {
    let (w, h) = ((side * 2).div_ceil(3), side);
    let mut image = Image::new(w, h);
    let mut mask = vec![false; w * h];
    let (fw, fh) = (w as f32, h as f32);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = ((x as f32 + 0.5) / fw, (y as f32 + 0.5) / fh);
            let body = ((u - 0.5) / 0.48).powi(2) + ((v - 0.58) / 0.40).powi(2) <= 1.0;
            let head = ((u - 0.5) / 0.20).powi(2) + ((v - 0.15) / 0.14).powi(2) <= 1.0;
            let c = if head {
                Some([224, 172, 130])
            } else if body {
                if (0.30..0.70).contains(&u) && (0.45..0.80).contains(&v) {
                    Some([35, 52, 150])
                } else if (0.86..0.92).contains(&v) {
                    Some([235, 235, 230])
                } else {
                    Some([205, 32, 38])
                }
            } else {
                None
            };
            if let Some(c) = c {
                image.set(x, y, c);
                mask[y * w + x] = true;
            }
        }
    }
    Sprite { image, mask }
}

/// Where a sprite landed: its centre in pixels and the share of each block (row-major) that
/// it covers.
#[derive(Debug, Clone, PartialEq)]
pub struct Placement {
    pub cx: f32,
    pub cy: f32,
    pub coverage: [f32; GRID_CELLS],
}

impl Placement {
    /// Block (col, row) holding the sprite's centre.
    pub fn centre_block(&self, width: usize, height: usize) -> (usize, usize) {
        shared_types::geometry::pixel_to_block(self.cx, self.cy, width as u32, height as u32)
            .unwrap_or((0, 0))
    }

    /// Whether block (col, row) holds the target: it holds the target's centre, or the target
    /// covers at least half as much of it as of the block it covers most.
    pub fn holds(&self, col: usize, row: usize, width: usize, height: usize) -> bool {
        let most = self.coverage.iter().copied().fold(0.0f32, f32::max);
        let here = self.coverage[row * GRID + col];
        self.centre_block(width, height) == (col, row) || (here > 0.0 && here >= 0.5 * most)
    }
}

/// Pastes `sprite` scaled by `scale` and rotated by `angle` (radians, counter-clockwise on
/// screen) with its centre at (cx, cy); bilinear colours, masked.
pub fn paste(
    frame: &mut Image,
    sprite: &Sprite,
    cx: f32,
    cy: f32,
    scale: f32,
    angle: f32,
) -> Placement {
    let (sw, sh) = (sprite.image.width as f32, sprite.image.height as f32);
    let half_diag = 0.5 * (sw * sw + sh * sh).sqrt() * scale + 2.0;
    let (sa, ca) = angle.sin_cos();
    let x0 = (cx - half_diag).max(0.0) as usize;
    let y0 = (cy - half_diag).max(0.0) as usize;
    let x1 = ((cx + half_diag) as usize + 1).min(frame.width);
    let y1 = ((cy + half_diag) as usize + 1).min(frame.height);
    let mut covered = [0u32; GRID_CELLS];
    for y in y0..y1 {
        for x in x0..x1 {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            // Inverse rotation (screen y points down: counter-clockwise on screen is -angle).
            let u = (ca * dx - sa * dy) / scale + sw / 2.0;
            let v = (sa * dx + ca * dy) / scale + sh / 2.0;
            if u < 0.0 || v < 0.0 || u >= sw || v >= sh {
                continue;
            }
            let (iu, iv) = (u as usize, v as usize);
            if !sprite.mask[iv * sprite.image.width + iu] {
                continue;
            }
            frame.set(x, y, bilinear(sprite, u - 0.5, v - 0.5));
            if let Some((c, r)) = shared_types::geometry::pixel_to_block(
                x as f32,
                y as f32,
                frame.width as u32,
                frame.height as u32,
            ) {
                covered[r * GRID + c] += 1;
            }
        }
    }
    let mut coverage = [0.0f32; GRID_CELLS];
    for (b, c) in coverage.iter_mut().enumerate() {
        let (col, row) = (b % GRID, b / GRID);
        let bw = (col + 1) * frame.width / GRID - col * frame.width / GRID;
        let bh = (row + 1) * frame.height / GRID - row * frame.height / GRID;
        *c = covered[b] as f32 / (bw * bh).max(1) as f32;
    }
    Placement { cx, cy, coverage }
}

/// Bilinear sample of a sprite at (u, v) in pixel-centre coordinates, using only masked
/// neighbours.
fn bilinear(sprite: &Sprite, u: f32, v: f32) -> [u8; 3] {
    let (w, h) = (sprite.image.width, sprite.image.height);
    let (u, v) = (u.clamp(0.0, (w - 1) as f32), v.clamp(0.0, (h - 1) as f32));
    let (x0, y0) = (u as usize, v as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (tx, ty) = (u - x0 as f32, v - y0 as f32);
    let mut acc = [0.0f32; 3];
    let mut total = 0.0f32;
    for (x, y, wgt) in [
        (x0, y0, (1.0 - tx) * (1.0 - ty)),
        (x1, y0, tx * (1.0 - ty)),
        (x0, y1, (1.0 - tx) * ty),
        (x1, y1, tx * ty),
    ] {
        if sprite.mask[y * w + x] && wgt > 0.0 {
            let p = sprite.image.get(x, y);
            for k in 0..3 {
                acc[k] += wgt * p[k] as f32;
            }
            total += wgt;
        }
    }
    if total <= 0.0 {
        return sprite.image.get(x0, y0);
    }
    [
        (acc[0] / total).round() as u8,
        (acc[1] / total).round() as u8,
        (acc[2] / total).round() as u8,
    ]
}

/// A template image as the simulator would render it: the sprite at `scale`, turned by
/// `angle`, centred on a `side` x `side` crop of ground from `rng`.
pub fn template_image(
    sprite: &Sprite,
    side: usize,
    scale: f32,
    angle: f32,
    rng: &mut Rng,
) -> Image {
    let mut img = terrain(side, side, rng);
    paste(
        &mut img,
        sprite,
        side as f32 / 2.0,
        side as f32 / 2.0,
        scale,
        angle,
    );
    img
}
