//! The hand-made feature that stands in for the paper's CNN extractors (paper, Methods,
//! "Semantic similarity map": "we consider the output of the feature extraction network as a
//! d-dimensional feature vector").
//!
//! Each pixel votes into a raw histogram: a colour part (soft hue x saturation bins plus
//! value bins for achromatic pixels, or a joint RGB histogram) and, for
//! [`FeatureKind::HsGradient`], a gradient part (magnitude-weighted soft orientation bins and
//! one "flat" bin that takes the rest of the pixel's vote). Raw histograms of a frame are kept
//! per cell and turned into an integral histogram, so the raw histogram of any window of
//! cells costs four look-ups per entry. A window's raw histogram becomes its feature by
//! [`FeatureTransform::feature`]: powered histogram entries (Hellinger), and for the gradient
//! the flat share, the edge share and the DFT magnitudes of the orientation histogram, which
//! do not change when the target rotates (a rotation shifts the histogram circularly). Both
//! parts are unit-normalised and weighted so that the cosine of two features is
//! `w * cos_colour + (1 - w) * cos_gradient`.

use crate::config::{FeatureKind, PerceptionConfig};

/// The votes of one pixel: two colour bins and two orientation bins with weights, and the
/// flat weight. Indices are into the raw histogram.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PixelVotes {
    pub c0: usize,
    pub cw0: f32,
    pub c1: usize,
    pub cw1: f32,
    pub o0: usize,
    pub ow0: f32,
    pub o1: usize,
    pub ow1: f32,
    pub flat: f32,
}

/// One entry of the colour lookup table: two bins and the upper one's share.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct ColourVote {
    lower: u16,
    upper: u16,
    upper_weight: f32,
}

/// Maps pixels to histogram votes and raw histograms to features.
#[derive(Debug, Clone)]
pub(crate) struct FeatureTransform {
    kind: FeatureKind,
    hue_bins: usize,
    hue_bins_f: f32,
    saturation_bins_f: f32,
    saturation_bins: usize,
    gray_bins: usize,
    gray_bins_f: f32,
    min_saturation: f32,
    min_value_255: f32,
    rgb_bins: usize,
    orientation_bins: usize,
    inv_gradient_clip: f32,
    /// A quarter turn in orientation units (1/256 of a bin): `orientation_bins * 64`.
    quarter: i32,
    /// Orientation in the first quadrant, in orientation units, per (|gy|, |gx|) up to 255.
    angle_lut: Vec<u16>,
    colour_scale: f32,
    gradient_scale: f32,
    power: f32,
    /// Entries of the colour histogram.
    pub colour_bins: usize,
    /// Entries of a raw histogram: colour, then orientation bins and the flat bin.
    pub raw_dims: usize,
    /// Entries of a feature: colour (centre, then surround with centre-surround), then flat,
    /// edge and the orientation DFT magnitudes.
    pub dims: usize,
    /// Colour parts: 2 with centre-surround, else 1.
    pub colour_parts: usize,
    /// cos(2 pi j k / n) and sin(...) for k = 1..=n/2, j = 0..n, k-major.
    dft_cos: Vec<f32>,
    dft_sin: Vec<f32>,
    /// Colour votes per RGB colour quantised to 5 bits per channel.
    colour_lut: Vec<ColourVote>,
}

/// Circular soft binning: `shifted` is the position in bins plus one half (so >= 0), bin
/// centres at j + 0.5. Returns the lower bin, the upper bin (wrapping) and the upper share.
/// Truncation replaces `floor`, which is a library call on baseline x86-64.
#[inline(always)]
fn soft_bin(shifted: f32, bins: usize) -> (usize, usize, f32) {
    // shifted - 1 is the position relative to bin centres; its floor is trunc(shifted) - 1.
    let t = (shifted.max(0.0) as usize).min(bins);
    let frac = (shifted - t as f32).clamp(0.0, 1.0);
    let lower = if t == 0 { bins - 1 } else { t - 1 };
    let upper = if t == bins { 0 } else { t };
    (lower, upper, frac)
}

impl FeatureTransform {
    /// The transform for a validated configuration.
    pub fn new(config: &PerceptionConfig) -> Self {
        let colour_bins = config.colour_bins();
        let gradient = config.uses_gradient();
        let ob = if gradient { config.orientation_bins } else { 0 };
        let raw_dims = colour_bins + if gradient { ob + 1 } else { 0 };
        let colour_parts = if config.centre_surround { 2 } else { 1 };
        let dims = colour_bins * colour_parts + if gradient { 2 + ob / 2 } else { 0 };
        let half = ob / 2;
        let mut dft_cos = Vec::with_capacity(half * ob);
        let mut dft_sin = Vec::with_capacity(half * ob);
        for k in 1..=half {
            for j in 0..ob {
                let phase = std::f64::consts::TAU * (j * k) as f64 / ob as f64;
                dft_cos.push(phase.cos() as f32);
                dft_sin.push(phase.sin() as f32);
            }
        }
        let w = if gradient { config.colour_weight } else { 1.0 };
        let mut transform = FeatureTransform {
            kind: config.feature,
            hue_bins: config.hue_bins,
            hue_bins_f: config.hue_bins as f32,
            saturation_bins: config.saturation_bins,
            saturation_bins_f: config.saturation_bins as f32,
            gray_bins: config.gray_bins,
            gray_bins_f: config.gray_bins as f32,
            min_saturation: config.min_saturation,
            min_value_255: config.min_value * 255.0,
            rgb_bins: config.rgb_bins,
            orientation_bins: ob,
            inv_gradient_clip: 1.0 / config.gradient_clip,
            quarter: (ob * 64) as i32,
            angle_lut: Vec::new(),
            colour_scale: (w / colour_parts as f32).sqrt(),
            gradient_scale: (1.0 - w).sqrt(),
            power: config.histogram_power,
            colour_bins,
            raw_dims,
            dims,
            colour_parts,
            dft_cos,
            dft_sin,
            colour_lut: Vec::new(),
        };
        transform.colour_lut = transform.build_colour_lut();
        if ob > 0 {
            let quarter = (ob * 64) as f64;
            transform.angle_lut = (0..256 * 256)
                .map(|i| {
                    let (ay, ax) = ((i >> 8) as f64, (i & 255) as f64);
                    let theta = ay.atan2(ax) / std::f64::consts::FRAC_PI_2 * quarter;
                    theta.round().clamp(0.0, quarter) as u16
                })
                .collect();
        }
        transform
    }

    /// Whether pixels need a luma gradient.
    #[inline(always)]
    pub fn uses_gradient(&self) -> bool {
        self.orientation_bins > 0
    }

    /// Luma of one RGB pixel (BT.601 weights, integer), 0..255.
    #[inline(always)]
    pub fn luma(r: u8, g: u8, b: u8) -> u8 {
        ((77 * r as u32 + 150 * g as u32 + 29 * b as u32 + 128) >> 8) as u8
    }

    /// Colour votes of a pixel: two bins and their weights, from the lookup table (RGB
    /// quantised to 5 bits per channel, each entry computed at its cell's centre).
    #[inline(always)]
    pub fn colour_votes(&self, r: u8, g: u8, b: u8) -> (usize, f32, usize, f32) {
        let index = ((r as usize >> 3) << 10) | ((g as usize >> 3) << 5) | (b as usize >> 3);
        let e = self.colour_lut.get(index).copied().unwrap_or_default();
        (
            e.lower as usize,
            1.0 - e.upper_weight,
            e.upper as usize,
            e.upper_weight,
        )
    }

    /// Colour votes computed exactly (the lookup table is built from these).
    fn colour_votes_exact(&self, r: u8, g: u8, b: u8) -> (usize, f32, usize, f32) {
        match self.kind {
            FeatureKind::Rgb => {
                let q = self.rgb_bins;
                let level = |v: u8| (v as usize * q) >> 8;
                ((level(r) * q + level(g)) * q + level(b), 1.0, 0, 0.0)
            }
            FeatureKind::HsGradient | FeatureKind::Hs => self.hs_bins(r, g, b),
        }
    }

    fn build_colour_lut(&self) -> Vec<ColourVote> {
        let mut lut = Vec::with_capacity(1 << 15);
        let centre = |q: usize| (q * 8 + 4) as u8;
        for r in 0..32 {
            for g in 0..32 {
                for b in 0..32 {
                    let (c0, _, c1, w1) = self.colour_votes_exact(centre(r), centre(g), centre(b));
                    lut.push(ColourVote {
                        lower: c0 as u16,
                        upper: if w1 > 0.0 { c1 as u16 } else { c0 as u16 },
                        upper_weight: w1,
                    });
                }
            }
        }
        lut
    }

    /// The votes of a pixel with colour (r, g, b) and luma gradient (gx, gy) (image axes: x
    /// right, y down).
    #[inline(always)]
    pub fn votes(&self, r: u8, g: u8, b: u8, gx: i32, gy: i32) -> PixelVotes {
        let (c0, cw0, c1, cw1) = self.colour_votes(r, g, b);
        let mut v = PixelVotes {
            c0,
            cw0,
            c1,
            cw1,
            o0: 0,
            ow0: 0.0,
            o1: 0,
            ow1: 0.0,
            flat: 0.0,
        };
        if self.orientation_bins > 0 {
            let magnitude = ((gx * gx + gy * gy) as f32).sqrt();
            let m = (magnitude * self.inv_gradient_clip).min(1.0);
            let base = self.colour_bins;
            v.flat = 1.0 - m;
            // Soft orientation bins over 360 degrees, centres at (j + 0.5) * 360 / n, in fixed
            // point (1/256 of a bin) and without branches: the quadrant tests of atan2 are coin
            // flips on texture. A zero gradient votes nothing (m = 0).
            let (ax, ay) = (gx.unsigned_abs().min(255), gy.unsigned_abs().min(255));
            let q = self.quarter;
            let first = self
                .angle_lut
                .get(((ay << 8) | ax) as usize)
                .copied()
                .unwrap_or(0) as i32;
            let half = if gx < 0 { 2 * q - first } else { first };
            let theta = if gy < 0 { 4 * q - half } else { half };
            // Shift by half a turn (atan2 + pi, as bins run over [0, 2 pi)) and half a bin.
            let mut p = theta + 2 * q + 128;
            if p >= 4 * q {
                p -= 4 * q;
            }
            if p >= 4 * q {
                p -= 4 * q;
            }
            let t = (p >> 8) as usize;
            let frac = (p & 255) as f32 * (1.0 / 256.0);
            let ob = self.orientation_bins;
            let i1 = t.min(ob - 1);
            let i0 = if i1 == 0 { ob - 1 } else { i1 - 1 };
            v.o0 = base + i0;
            v.ow0 = m * (1.0 - frac);
            v.o1 = base + i1;
            v.ow1 = m * frac;
        }
        v
    }

    /// Index of the flat bin in a raw histogram (gradient features only).
    #[inline(always)]
    pub fn flat_index(&self) -> usize {
        self.colour_bins + self.orientation_bins
    }

    /// Hue/saturation bins: soft in hue (linear between the two nearest bin centres), hard in
    /// saturation; achromatic pixels (low saturation or value) go to value bins after the
    /// chromatic ones.
    #[inline(always)]
    fn hs_bins(&self, r: u8, g: u8, b: u8) -> (usize, f32, usize, f32) {
        let (rf, gf, bf) = (r as f32, g as f32, b as f32);
        let max = rf.max(gf).max(bf);
        let min = rf.min(gf).min(bf);
        let delta = max - min;
        if max < self.min_value_255 || delta < self.min_saturation * max {
            let level = ((max * (1.0 / 256.0)) * self.gray_bins_f) as usize;
            let i = self.hue_bins * self.saturation_bins + level.min(self.gray_bins - 1);
            return (i, 1.0, i, 0.0);
        }
        let saturation = delta / max;
        let inv = 1.0 / delta;
        // Hue in sextants, 0..6.
        let h6 = if max == rf {
            let h = (gf - bf) * inv;
            if h < 0.0 {
                h + 6.0
            } else {
                h
            }
        } else if max == gf {
            (bf - rf) * inv + 2.0
        } else {
            (rf - gf) * inv + 4.0
        };
        let (h0, h1, frac) = soft_bin(h6 * (self.hue_bins_f / 6.0) + 0.5, self.hue_bins);
        let s = (saturation - self.min_saturation) / (1.0 - self.min_saturation);
        let sb = ((s * self.saturation_bins_f) as usize).min(self.saturation_bins - 1);
        let row = sb * self.hue_bins;
        (row + h0, 1.0 - frac, row + h1, frac)
    }

    #[inline(always)]
    fn powered(&self, x: f32) -> f32 {
        // Integral-histogram differences can come out a hair below zero.
        let x = x.max(0.0);
        if self.power == 0.5 {
            x.sqrt()
        } else if self.power == 1.0 {
            x
        } else {
            x.powf(self.power)
        }
    }

    /// `powered` over a slice, in place (one loop per power, so it vectorises).
    #[inline(always)]
    fn power_in_place(&self, v: &mut [f32]) {
        for x in v.iter_mut() {
            *x = x.max(0.0);
        }
        if self.power == 0.5 {
            for x in v.iter_mut() {
                *x = x.sqrt();
            }
        } else if self.power != 1.0 {
            for x in v.iter_mut() {
                *x = x.powf(self.power);
            }
        }
    }

    /// Writes the feature of a window (or template) into `out` (`dims` entries), the colour
    /// entries multiplied by `colour_weights` (the background weighting). Returns false (and
    /// leaves `out` unspecified) when a part has zero norm or anything is not finite: such a
    /// feature must not reach the map.
    pub fn feature(
        &self,
        parts: &FeatureParts<'_>,
        colour_weights: &[f32],
        out: &mut [f32],
    ) -> bool {
        let cb = self.colour_bins;
        // NaN would slip through the clamps below (f32::max ignores NaN): refuse it here.
        let finite = |v: &[f32]| v.iter().sum::<f32>().is_finite();
        if !(finite(parts.inner) && parts.outer.is_none_or(finite) && finite(parts.gradient)) {
            return false;
        }
        let (colour_out, gradient_out) = out.split_at_mut(cb * self.colour_parts);
        let (inner_out, outer_out) = colour_out.split_at_mut(cb);
        if !self.colour_part(parts.inner, colour_weights, inner_out) {
            return false;
        }
        if self.colour_parts == 2 {
            match parts.outer {
                Some(outer) => {
                    if !self.colour_part(outer, colour_weights, outer_out) {
                        return false;
                    }
                }
                // A window too small to split: its surround looks like its centre.
                None => outer_out.copy_from_slice(inner_out),
            }
        }
        if self.orientation_bins == 0 {
            return out.iter().all(|v| v.is_finite());
        }
        let ob = self.orientation_bins;
        let orient = &parts.gradient[..ob];
        let flat = parts.gradient[ob];
        let edge: f32 = orient.iter().map(|v| v.max(0.0)).sum();
        gradient_out[0] = self.powered(flat);
        gradient_out[1] = self.powered(edge);
        for (k, o) in gradient_out[2..2 + ob / 2].iter_mut().enumerate() {
            let cos = &self.dft_cos[k * ob..(k + 1) * ob];
            let sin = &self.dft_sin[k * ob..(k + 1) * ob];
            let mut re = 0.0f32;
            let mut im = 0.0f32;
            for j in 0..ob {
                let v = orient[j].max(0.0);
                re += v * cos[j];
                im += v * sin[j];
            }
            *o = self.powered((re * re + im * im).sqrt());
        }
        let gnorm: f32 = gradient_out.iter().map(|v| v * v).sum();
        if !(gnorm.is_finite() && gnorm > 1e-12) {
            return false;
        }
        let gscale = self.gradient_scale / gnorm.sqrt();
        for o in gradient_out.iter_mut() {
            *o *= gscale;
        }
        out.iter().all(|v| v.is_finite())
    }

    /// One colour part: powered, background-weighted, unit-normalised, scaled by its weight.
    #[inline(always)]
    fn colour_part(&self, hist: &[f32], colour_weights: &[f32], out: &mut [f32]) -> bool {
        let n = out.len().min(hist.len()).min(colour_weights.len());
        let (out, hist, weights) = (&mut out[..n], &hist[..n], &colour_weights[..n]);
        out.copy_from_slice(hist);
        self.power_in_place(out);
        let mut norm = 0.0f32;
        for (o, &w) in out.iter_mut().zip(weights) {
            *o *= w;
            norm += *o * *o;
        }
        if !(norm.is_finite() && norm > 1e-12) {
            return false;
        }
        let scale = self.colour_scale / norm.sqrt();
        for o in out.iter_mut() {
            *o *= scale;
        }
        true
    }
}

/// The raw histograms a feature is made of.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FeatureParts<'a> {
    /// Colour histogram of the centre (the whole window without centre-surround).
    pub inner: &'a [f32],
    /// Colour histogram of the surround; `None` when the window is too small to split.
    pub outer: Option<&'a [f32]>,
    /// Orientation bins and the flat bin (empty without the gradient part).
    pub gradient: &'a [f32],
}

/// Adds a pixel's votes with weight `w` to a raw histogram.
#[inline(always)]
pub(crate) fn add_votes(hist: &mut [f32], v: &PixelVotes, flat_index: Option<usize>, w: f32) {
    hist[v.c0] += v.cw0 * w;
    hist[v.c1] += v.cw1 * w;
    if let Some(fi) = flat_index {
        hist[v.o0] += v.ow0 * w;
        hist[v.o1] += v.ow1 * w;
        hist[fi] += v.flat * w;
    }
}

/// Luma gradient at column `x` by central differences with clamped borders, from the rows
/// above, at and below the pixel (all `w` wide).
#[inline(always)]
pub(crate) fn gradient(up: &[u8], row: &[u8], down: &[u8], x: usize) -> (i32, i32) {
    let w = row.len();
    let xl = x.saturating_sub(1);
    let xr = if x + 1 < w { x + 1 } else { x };
    let gx = row[xr] as i32 - row[xl] as i32;
    let gy = down[x] as i32 - up[x] as i32;
    (gx, gy)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default configuration with the gradient part on.
    fn gradient_config() -> PerceptionConfig {
        PerceptionConfig {
            feature: crate::config::FeatureKind::HsGradient,
            ..PerceptionConfig::default()
        }
    }

    fn transform() -> FeatureTransform {
        FeatureTransform::new(&gradient_config())
    }

    /// A whole-window raw histogram as feature parts (no centre-surround split).
    fn parts<'a>(t: &FeatureTransform, raw: &'a [f32]) -> FeatureParts<'a> {
        FeatureParts {
            inner: &raw[..t.colour_bins],
            outer: None,
            gradient: &raw[t.colour_bins..],
        }
    }

    #[test]
    fn soft_binning_matches_floor_based_interpolation() {
        for bins in [4usize, 12] {
            for i in 0..=4000 {
                let pos = bins as f32 * i as f32 / 4000.0;
                let p = pos - 0.5;
                let fl = p.floor();
                let want_lower = (fl as isize).rem_euclid(bins as isize) as usize;
                let want_upper = (want_lower + 1) % bins;
                let (lower, upper, frac) = soft_bin(pos + 0.5, bins);
                assert_eq!((lower, upper), (want_lower, want_upper), "pos {pos}");
                assert!((frac - (p - fl)).abs() < 1e-4, "pos {pos}: {frac}");
            }
        }
    }

    #[test]
    fn orientation_votes_follow_atan2_of_the_gradient() {
        let config = gradient_config();
        let t = FeatureTransform::new(&config);
        let (cb, ob) = (t.colour_bins, config.orientation_bins);
        for i in 0..72 {
            let a = (i as f64 * 5.0 + 1.0).to_radians();
            let (gx, gy) = (
                (200.0 * a.cos()).round() as i32,
                (200.0 * a.sin()).round() as i32,
            );
            let v = t.votes(0, 0, 0, gx, gy);
            // Expected soft position: (atan2 + pi) in bins, centres at j + 0.5.
            let turn = (gy as f64).atan2(gx as f64) + std::f64::consts::PI;
            let p = turn / std::f64::consts::TAU * ob as f64 - 0.5;
            let lower = (p.floor() as i64).rem_euclid(ob as i64) as usize;
            let frac = (p - p.floor()) as f32;
            assert_eq!(v.o0 - cb, lower, "angle {a}");
            assert_eq!(v.o1 - cb, (lower + 1) % ob, "angle {a}");
            assert!(
                (v.ow1 - frac).abs() < 0.01,
                "angle {a}: {} vs {frac}",
                v.ow1
            );
            assert!((v.ow0 + v.ow1 - 1.0).abs() < 1e-5 && v.flat.abs() < 1e-5);
        }
        // A weak gradient is partly flat; no gradient is all flat.
        let weak = t.votes(0, 0, 0, (config.gradient_clip / 4.0) as i32, 0);
        assert!((weak.flat - 0.75).abs() < 0.01);
        assert_eq!(t.votes(0, 0, 0, 0, 0).flat, 1.0);
    }

    #[test]
    fn hue_votes_split_between_the_two_nearest_bins() {
        let config = PerceptionConfig::default();
        let t = FeatureTransform::new(&config);
        let hb = config.hue_bins;
        // Pure red sits at hue 0, half-way between the centres of the last bin and bin 0 of
        // one saturation row.
        let v = t.votes(252, 4, 4, 0, 0);
        let mut hues = [v.c0 % hb, v.c1 % hb];
        hues.sort_unstable();
        assert_eq!(hues, [0, hb - 1]);
        assert_eq!(v.c0 / hb, v.c1 / hb, "same saturation row");
        assert!((v.cw0 - 0.5).abs() < 0.01 && (v.cw1 - 0.5).abs() < 0.01);
        // Grey is achromatic: one value bin after the chromatic ones.
        let g = t.votes(128, 128, 128, 0, 0);
        assert!(g.c0 >= hb * config.saturation_bins && g.cw0 == 1.0 && g.cw1 == 0.0);
    }

    #[test]
    fn the_gradient_descriptor_ignores_rotation_by_whole_bins() {
        let config = gradient_config();
        let t = FeatureTransform::new(&config);
        let (cb, ob) = (t.colour_bins, config.orientation_bins);
        let mut a = vec![0.0f32; t.raw_dims];
        a[0] = 10.0;
        let pattern: Vec<f32> = (0..ob).map(|j| ((j * 7) % 5) as f32).collect();
        a[cb..cb + ob].copy_from_slice(&pattern);
        a[cb + ob] = 7.0;
        let mut b = a.clone();
        for j in 0..ob {
            b[cb + (j + 3) % ob] = pattern[j];
        }
        let (mut fa, mut fb) = (vec![0.0; t.dims], vec![0.0; t.dims]);
        let ones = vec![1.0; t.colour_bins];
        assert!(t.feature(&parts(&t, &a), &ones, &mut fa));
        assert!(t.feature(&parts(&t, &b), &ones, &mut fb));
        for (x, y) in fa.iter().zip(&fb) {
            assert!((x - y).abs() < 1e-5, "{fa:?} vs {fb:?}");
        }
        // ... while a different pattern gives a different descriptor.
        let mut c = a.clone();
        c[cb..cb + ob].fill(1.0);
        let mut fc = vec![0.0; t.dims];
        assert!(t.feature(&parts(&t, &c), &ones, &mut fc));
        assert!(fa.iter().zip(&fc).any(|(x, y)| (x - y).abs() > 1e-3));
    }

    #[test]
    fn a_zero_or_non_finite_histogram_gives_no_feature() {
        let t = transform();
        let mut out = vec![0.0; t.dims];
        let ones = vec![1.0; t.colour_bins];
        assert!(!t.feature(&parts(&t, &vec![0.0; t.raw_dims]), &ones, &mut out));
        let mut nan = vec![1.0; t.raw_dims];
        nan[3] = f32::NAN;
        assert!(!t.feature(&parts(&t, &nan), &ones, &mut out));
        let mut inf = vec![1.0; t.raw_dims];
        inf[t.raw_dims - 2] = f32::INFINITY;
        assert!(!t.feature(&parts(&t, &inf), &ones, &mut out));
    }
}
