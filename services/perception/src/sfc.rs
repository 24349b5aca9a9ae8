//! The semantic similarity map S_t^raw (paper, Methods, "Semantic similarity map").
//!
//! The frame is gridded into GRID x GRID blocks (shared_types::geometry conventions: block
//! (col, row) covers u in [col, col+1) * w / GRID, v in [row, row+1) * h / GRID). Each block is
//! looked at through several windows (sub-block windows that slide inside it, the block itself,
//! and larger windows centred on it), so a target smaller than a block and one spanning several
//! blocks both fill some window. Every window feature is compared with every template feature
//! by cosine similarity, S(i, T) = f_i . f_T / (|f_i| |f_T|), computed for all pairs as ONE
//! matrix product of unit vectors (windows x d times d x templates, faer, one thread).
//!
//! Per frame, the templates' colour bins are weighted against the frame's own colours (a
//! background-weighted histogram: the ground around the target in a template crop stops
//! matching every block). A block's value is its best local window against its best template,
//! raised by a larger window centred on it (`context_weight`) and lowered when a neighbour's
//! larger window matches better (`edge_suppression`), so a target spanning several blocks
//! peaks at its centre block. Below the threshold a value is 0, so a hidden target gives the
//! all-zero map (paper, Results, "The training process of CEL").
//!
//! [`SimilarityEngine::compute`] allocates nothing: every buffer is sized for the largest
//! frame when the engine is made.

use crate::config::{ConfigError, PerceptionConfig};
use crate::features::{add_votes, gradient, FeatureParts, FeatureTransform};
use crate::synthetic::Image;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use shared_types::{
    Templates, GRID, GRID_CELLS, MAX_FRAME_HEIGHT, MAX_FRAME_WIDTH, MAX_TEMPLATES,
    MAX_TEMPLATE_SIDE,
};

/// Why a frame gives no map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PerceptionError {
    #[error("no templates yet")]
    NoTemplates,
    #[error("frame is empty ({width}x{height})")]
    EmptyFrame { width: usize, height: usize },
    #[error("frame {width}x{height} exceeds the largest frame {max_width}x{max_height}")]
    FrameTooLarge {
        width: usize,
        height: usize,
        max_width: usize,
        max_height: usize,
    },
    #[error("frame stride {stride} is smaller than width {width} x 3")]
    StrideTooSmall { width: usize, stride: usize },
    #[error(
        "frame {width}x{height} with stride {stride} needs {needed} bytes, the buffer holds {len}"
    )]
    BufferTooSmall {
        width: usize,
        height: usize,
        stride: usize,
        needed: usize,
        len: usize,
    },
}

/// Why a template set cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TemplateError {
    #[error("the template set is empty")]
    Empty,
    #[error("{given} templates given, more than the {max} a set can hold")]
    TooMany { given: usize, max: usize },
    #[error("none of the {given} templates gives a usable feature ({guarded} guarded)")]
    NoUsableTemplates { given: usize, guarded: usize },
}

/// One template image as the engine reads it: row-major RGB8, `width * 3` bytes per row.
#[derive(Debug, Clone, Copy)]
pub struct TemplateView<'a> {
    pub width: usize,
    pub height: usize,
    pub rgb: &'a [u8],
}

/// What [`SimilarityEngine::set_templates`] made of a set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TemplateStats {
    /// Templates whose features entered the template matrix.
    pub used: usize,
    /// Templates left out: bad size, short buffer, or a NaN / zero-norm feature.
    pub guarded: usize,
}

/// What one [`SimilarityEngine::compute`] saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameStats {
    /// Window features (and scores) that were NaN, infinite or zero-norm; their blocks are 0.
    pub guarded_features: u32,
    /// Highest block value before the threshold.
    pub peak_value: f32,
    /// Block (col, row) of that value.
    pub peak_block: (usize, usize),
    /// Blocks at or above the threshold (non-zero in the map).
    pub blocks_above_threshold: u32,
}

/// A rectangle in histogram cells, half-open.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Rect {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

impl Rect {
    /// The middle half in each axis (rounded to cells), or `None` when that is the whole
    /// rectangle (too small to split into centre and surround).
    fn centre(&self) -> Option<Rect> {
        let ax = (self.x1 - self.x0) / 4;
        let ay = (self.y1 - self.y0) / 4;
        (ax > 0 || ay > 0).then_some(Rect {
            x0: self.x0 + ax,
            y0: self.y0 + ay,
            x1: self.x1 - ax,
            y1: self.y1 - ay,
        })
    }
}

/// A window in histogram cells with its centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Window {
    whole: Rect,
    centre: Option<Rect>,
}

/// The windows every block is looked at through, block-major: block b owns rows
/// `b * per_block .. (b + 1) * per_block`, local windows (up to one block) first, then one
/// group per larger size.
struct WindowLayout {
    windows: Vec<Window>,
    per_block: usize,
    /// Local windows per block (they come first in a block's rows).
    local: usize,
    /// Row ranges, within a block's rows, of the windows of each size larger than a block.
    context: Vec<(usize, usize)>,
}

fn window_layout(config: &PerceptionConfig) -> WindowLayout {
    let cpb = config.cells_per_block;
    let n = GRID * cpb;
    // (side, dy, dx) relative to the block's first cell.
    let mut relative: Vec<(usize, isize, isize)> = Vec::new();
    for &size in &config.window_blocks {
        let side = ((size * cpb as f32).round() as usize).clamp(1, n);
        if side <= cpb {
            for oy in 0..=(cpb - side) {
                for ox in 0..=(cpb - side) {
                    relative.push((side, oy as isize, ox as isize));
                }
            }
        } else {
            let back = ((side - cpb) / 2) as isize;
            relative.push((side, -back, -back));
        }
    }
    relative.sort_unstable();
    relative.dedup();
    let per_block = relative.len();
    let local = relative.iter().filter(|r| r.0 <= cpb).count();
    let mut context = Vec::new();
    let mut i = local;
    while i < per_block {
        let side = relative[i].0;
        let end = i + relative[i..].iter().take_while(|r| r.0 == side).count();
        context.push((i, end));
        i = end;
    }
    let mut windows = Vec::with_capacity(GRID_CELLS * per_block);
    for row in 0..GRID {
        for col in 0..GRID {
            for &(side, oy, ox) in &relative {
                let x0 = (col * cpb) as isize + ox;
                let y0 = (row * cpb) as isize + oy;
                let clip = |v: isize| v.clamp(0, n as isize) as usize;
                let whole = Rect {
                    x0: clip(x0),
                    y0: clip(y0),
                    x1: clip(x0 + side as isize),
                    y1: clip(y0 + side as isize),
                };
                windows.push(Window {
                    whole,
                    centre: whole.centre(),
                });
            }
        }
    }
    WindowLayout {
        windows,
        per_block,
        local,
        context,
    }
}

/// Computes semantic similarity maps with preallocated buffers.
pub struct SimilarityEngine {
    config: PerceptionConfig,
    transform: FeatureTransform,
    layout: WindowLayout,
    /// Histogram cells per image side (GRID * cells_per_block).
    cells: usize,
    luma: Vec<u8>,
    cell_of_x: Vec<u16>,
    cell_of_y: Vec<u16>,
    cell_hist: Vec<f32>,
    integral: Vec<f32>,
    raw_scratch: Vec<f32>,
    /// Colour histograms of a window's centre and surround.
    centre_scratch: Vec<f32>,
    surround_scratch: Vec<f32>,
    /// Window features, row-major n_windows x dims.
    window_features: Vec<f32>,
    block_ok: Vec<bool>,
    /// Scores, column-major n_windows x MAX_TEMPLATES (only the first n_templates columns).
    scores: Vec<f32>,
    /// Per template: the raw histogram of the whole image, then the colour histograms of
    /// its centre and its surround (`template_len` entries each).
    template_raw: Vec<f32>,
    template_len: usize,
    /// Template features for the current frame's background weighting, column-major
    /// dims x MAX_TEMPLATES.
    template_features: Vec<f32>,
    /// Colour-bin weights of the current frame (background weighting; all 1 when off).
    colour_weights: Vec<f32>,
    /// All ones: the weights windows get when only templates are background-weighted.
    unit_weights: Vec<f32>,
    /// Index into the template set of each used column.
    template_index: [u8; MAX_TEMPLATES],
    n_templates: usize,
    /// Per template and block (template-major): combined value and best large window.
    block_value: Vec<f32>,
    block_large: Vec<f32>,
    /// Best value per block before the threshold, from the last compute.
    raw_values: [f32; GRID_CELLS],
}

impl SimilarityEngine {
    /// An engine for `config`, with every per-frame buffer allocated for the largest frame
    /// (and the matrix product warmed up on the calling thread: see [`Self::compute`]).
    pub fn new(config: PerceptionConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let transform = FeatureTransform::new(&config);
        let layout = window_layout(&config);
        let cells = GRID * config.cells_per_block;
        let raw = transform.raw_dims;
        let dims = transform.dims;
        let n_windows = layout.windows.len();
        let mut engine = SimilarityEngine {
            luma: vec![0; MAX_FRAME_WIDTH * MAX_FRAME_HEIGHT],
            cell_of_x: vec![0; MAX_FRAME_WIDTH],
            cell_of_y: vec![0; MAX_FRAME_HEIGHT],
            cell_hist: vec![0.0; LANES * cells * cells * raw],
            integral: vec![0.0; (cells + 1) * (cells + 1) * raw],
            raw_scratch: vec![0.0; raw],
            centre_scratch: vec![0.0; transform.colour_bins],
            surround_scratch: vec![0.0; transform.colour_bins],
            window_features: vec![0.0; n_windows * dims],
            block_ok: vec![false; GRID_CELLS],
            scores: vec![0.0; n_windows * MAX_TEMPLATES],
            template_raw: vec![0.0; (raw + 2 * transform.colour_bins) * MAX_TEMPLATES],
            template_len: raw + 2 * transform.colour_bins,
            template_features: vec![0.0; dims * MAX_TEMPLATES],
            colour_weights: vec![1.0; transform.colour_bins],
            unit_weights: vec![1.0; transform.colour_bins],
            template_index: [0; MAX_TEMPLATES],
            n_templates: 0,
            raw_values: [0.0; GRID_CELLS],
            block_value: vec![0.0; MAX_TEMPLATES * GRID_CELLS],
            block_large: vec![0.0; MAX_TEMPLATES * GRID_CELLS],
            config,
            transform,
            layout,
            cells,
        };
        engine.warm_up();
        Ok(engine)
    }

    /// One product at the largest size: faer's matrix product allocates a packing buffer once
    /// per thread on first use (sized by the cache, not by the matrices), so doing it here
    /// keeps every later `compute` on this thread allocation-free.
    fn warm_up(&mut self) {
        let n_windows = self.layout.windows.len();
        let dims = self.transform.dims;
        let lhs = MatRef::from_row_major_slice(
            &self.window_features[..n_windows * dims],
            n_windows,
            dims,
        );
        let rhs = MatRef::from_column_major_slice(
            &self.template_features[..dims * MAX_TEMPLATES],
            dims,
            MAX_TEMPLATES,
        );
        let dst = MatMut::from_column_major_slice_mut(
            &mut self.scores[..n_windows * MAX_TEMPLATES],
            n_windows,
            MAX_TEMPLATES,
        );
        matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
    }

    pub fn config(&self) -> &PerceptionConfig {
        &self.config
    }

    /// Dimension d of a feature vector.
    pub fn feature_dims(&self) -> usize {
        self.transform.dims
    }

    /// Windows each block is looked at through.
    pub fn windows_per_block(&self) -> usize {
        self.layout.per_block
    }

    /// Templates in use.
    pub fn template_count(&self) -> usize {
        self.n_templates
    }

    /// Best value per block of the last frame before the threshold (row-major), for
    /// calibration and evaluation.
    pub fn raw_values(&self) -> &[f32; GRID_CELLS] {
        &self.raw_values
    }

    /// Takes up a `Templates` message (allowed to allocate). See [`Self::set_template_images`].
    pub fn set_templates(&mut self, templates: &Templates) -> Result<TemplateStats, TemplateError> {
        let count = templates.count as usize;
        if count > MAX_TEMPLATES {
            return Err(TemplateError::TooMany {
                given: count,
                max: MAX_TEMPLATES,
            });
        }
        let views: Vec<TemplateView<'_>> = templates.images[..count]
            .iter()
            .map(|t| TemplateView {
                width: t.width as usize,
                height: t.height as usize,
                rgb: &t.pixels,
            })
            .collect();
        self.set_template_images(&views)
    }

    /// Replaces the template set: one feature per template image (multi-view, multi-scale
    /// templates are simply several images). A template with a bad size, a short buffer or a
    /// NaN / zero-norm feature is left out and counted. With no usable template the engine
    /// has none, and [`Self::compute`] says so.
    pub fn set_template_images(
        &mut self,
        templates: &[TemplateView<'_>],
    ) -> Result<TemplateStats, TemplateError> {
        self.n_templates = 0;
        if templates.is_empty() {
            return Err(TemplateError::Empty);
        }
        if templates.len() > MAX_TEMPLATES {
            return Err(TemplateError::TooMany {
                given: templates.len(),
                max: MAX_TEMPLATES,
            });
        }
        let dims = self.transform.dims;
        let len = self.template_len;
        let mut feature = vec![0.0f32; dims];
        let ones = vec![1.0f32; self.transform.colour_bins];
        let mut guarded = 0;
        for (index, t) in templates.iter().enumerate() {
            let hist = self.template_histogram(t);
            match hist {
                Some(hist)
                    if self
                        .transform
                        .feature(&self.template_parts(&hist), &ones, &mut feature) =>
                {
                    let col = self.n_templates;
                    self.template_features[col * dims..(col + 1) * dims].copy_from_slice(&feature);
                    self.template_raw[col * len..(col + 1) * len].copy_from_slice(&hist);
                    self.template_index[col] = index as u8;
                    self.n_templates += 1;
                }
                _ => guarded += 1,
            }
        }
        if self.n_templates == 0 {
            return Err(TemplateError::NoUsableTemplates {
                given: templates.len(),
                guarded,
            });
        }
        Ok(TemplateStats {
            used: self.n_templates,
            guarded,
        })
    }

    /// A template's stored histograms as feature parts.
    fn template_parts<'a>(&self, hist: &'a [f32]) -> FeatureParts<'a> {
        let tr = &self.transform;
        let (cb, raw) = (tr.colour_bins, tr.raw_dims);
        if tr.colour_parts == 1 {
            return FeatureParts {
                inner: &hist[..cb],
                outer: None,
                gradient: &hist[cb..raw],
            };
        }
        let surround = &hist[raw + cb..raw + 2 * cb];
        FeatureParts {
            inner: &hist[raw..raw + cb],
            outer: (surround.iter().sum::<f32>() > 0.0).then_some(surround),
            gradient: &hist[cb..raw],
        }
    }

    /// The histograms of one template image (pixels weighted towards the centre): the raw
    /// histogram of the whole image, then the colour histograms of its centre (the middle
    /// half in each axis) and of its surround.
    fn template_histogram(&self, t: &TemplateView<'_>) -> Option<Vec<f32>> {
        let (w, h) = (t.width, t.height);
        if w == 0 || h == 0 || w > MAX_TEMPLATE_SIDE || h > MAX_TEMPLATE_SIDE {
            return None;
        }
        if t.rgb.len() < w * h * 3 {
            return None;
        }
        let tr = &self.transform;
        let mut luma = vec![0u8; w * h];
        for (l, px) in luma.iter_mut().zip(t.rgb.chunks_exact(3)) {
            *l = FeatureTransform::luma(px[0], px[1], px[2]);
        }
        let raw = tr.raw_dims;
        let cb = tr.colour_bins;
        let mut hist = vec![0.0f32; self.template_len];
        let flat = tr.uses_gradient().then(|| tr.flat_index());
        let sigma = self.config.template_sigma;
        let (sx, sy) = (sigma * w as f32, sigma * h as f32);
        let (ax, ay) = (w / 4, h / 4);
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) * 3;
                let (gx, gy) = if flat.is_some() {
                    let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
                    gradient(
                        &luma[yu * w..(yu + 1) * w],
                        &luma[y * w..(y + 1) * w],
                        &luma[yd * w..(yd + 1) * w],
                        x,
                    )
                } else {
                    (0, 0)
                };
                let v = tr.votes(t.rgb[i], t.rgb[i + 1], t.rgb[i + 2], gx, gy);
                let weight = if sigma > 0.0 {
                    let dx = (x as f32 + 0.5 - w as f32 / 2.0) / sx;
                    let dy = (y as f32 + 0.5 - h as f32 / 2.0) / sy;
                    (-0.5 * (dx * dx + dy * dy)).exp()
                } else {
                    1.0
                };
                add_votes(&mut hist[..raw], &v, flat, weight);
                let in_centre = (ax..w - ax).contains(&x) && (ay..h - ay).contains(&y);
                let part = if in_centre { raw } else { raw + cb };
                hist[part + v.c0] += v.cw0 * weight;
                hist[part + v.c1] += v.cw1 * weight;
            }
        }
        Some(hist)
    }

    /// The semantic similarity map of one RGB8 frame (`stride` bytes per row) into `values`
    /// (row-major, `values[row * GRID + col]`, 0 below the threshold) and `best_template`
    /// (index into the template set). Allocates nothing (on the thread that made the engine;
    /// on another thread, faer allocates its packing buffer once at the first call).
    pub fn compute(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        values: &mut [f32; GRID_CELLS],
        best_template: &mut [u8; GRID_CELLS],
    ) -> Result<FrameStats, PerceptionError> {
        if self.n_templates == 0 {
            return Err(PerceptionError::NoTemplates);
        }
        check_frame(rgb.len(), width, height, stride)?;
        self.accumulate_cells(rgb, width, height, stride);
        self.build_integral();
        let mut guarded = self.weigh_background();
        guarded += self.extract_window_features();
        Ok(self.score_windows(values, best_template, guarded))
    }

    /// [`SimilarityEngine::compute`] on a whole [`Image`] (its own size and stride).
    pub fn compute_image(
        &mut self,
        frame: &Image,
        values: &mut [f32; GRID_CELLS],
        best_template: &mut [u8; GRID_CELLS],
    ) -> Result<FrameStats, PerceptionError> {
        self.compute(
            &frame.rgb,
            frame.width,
            frame.height,
            frame.stride(),
            values,
            best_template,
        )
    }

    /// Raw histograms per cell of the frame.
    fn accumulate_cells(&mut self, rgb: &[u8], w: usize, h: usize, stride: usize) {
        // The sampling grid: every `step`-th pixel from `step / 2`, in x and y.
        let step = self.config.pixel_step;
        let start = step / 2;
        let (x0, y0) = (start.min(w - 1), start.min(h - 1));
        let sw = (w - x0).div_ceil(step);
        let sh = (h - y0).div_ceil(step);
        let cells = self.cells;
        for (i, c) in self.cell_of_x[..sw].iter_mut().enumerate() {
            *c = ((x0 + i * step) * cells / w) as u16;
        }
        for (j, c) in self.cell_of_y[..sh].iter_mut().enumerate() {
            *c = ((y0 + j * step) * cells / h) as u16;
        }
        self.cell_hist.fill(0.0);
        let lane_len = cells * cells * self.transform.raw_dims;
        let tr = &self.transform;
        let raw = tr.raw_dims;
        let gradient_on = tr.uses_gradient();
        let flat = gradient_on.then(|| tr.flat_index());
        if gradient_on {
            // Luma of the samples; gradients are central differences on the sampling grid.
            for j in 0..sh {
                let y = y0 + j * step;
                let row = &rgb[y * stride..y * stride + w * 3];
                let out = &mut self.luma[j * sw..(j + 1) * sw];
                for (i, l) in out.iter_mut().enumerate() {
                    let p = (x0 + i * step) * 3;
                    *l = FeatureTransform::luma(row[p], row[p + 1], row[p + 2]);
                }
            }
        }
        let luma = &self.luma[..sw * sh];
        // Neighbouring pixels mostly vote into the same bins of the same cell; alternating
        // between LANES copies of the histograms breaks that chain of dependent adds.
        let (lane0, lane1) = self.cell_hist.split_at_mut(lane_len);
        for j in 0..sh {
            let y = y0 + j * step;
            let cell_row = self.cell_of_y[j] as usize * cells;
            let row = &rgb[y * stride..y * stride + w * 3];
            if !gradient_on {
                let px = &row[x0 * 3..];
                let vote = |hist: &mut [f32], cell: u16, p: &[u8]| {
                    let (c0, w0, c1, w1) = tr.colour_votes(p[0], p[1], p[2]);
                    let base = (cell_row + cell as usize) * raw;
                    if let Some(h) = hist.get_mut(base..base + raw) {
                        h[c0] += w0;
                        h[c1] += w1;
                    }
                };
                let cells_x = &self.cell_of_x[..sw];
                if step == 1 {
                    // Pixel pairs: the first into one lane, the second into the other.
                    let pairs = cells_x.chunks_exact(2).zip(px.chunks_exact(6));
                    for (c, p) in pairs {
                        vote(lane0, c[0], &p[..3]);
                        vote(lane1, c[1], &p[3..]);
                    }
                    if sw % 2 == 1 {
                        let i = sw - 1;
                        vote(lane0, cells_x[i], &px[i * 3..i * 3 + 3]);
                    }
                } else {
                    for (i, &cell) in cells_x.iter().enumerate() {
                        let p = i * step * 3;
                        let hist = if i & 1 == 0 { &mut *lane0 } else { &mut *lane1 };
                        vote(hist, cell, &px[p..p + 3]);
                    }
                }
                continue;
            }
            let (ju, jd) = (j.saturating_sub(1), (j + 1).min(sh - 1));
            let (l_up, l_row, l_down) = (
                &luma[ju * sw..(ju + 1) * sw],
                &luma[j * sw..(j + 1) * sw],
                &luma[jd * sw..(jd + 1) * sw],
            );
            for (i, &cell) in self.cell_of_x[..sw].iter().enumerate() {
                let (gx, gy) = gradient(l_up, l_row, l_down, i);
                let p = (x0 + i * step) * 3;
                let v = tr.votes(row[p], row[p + 1], row[p + 2], gx, gy);
                let base = (cell_row + cell as usize) * raw;
                let hist = if i & 1 == 0 { &mut *lane0 } else { &mut *lane1 };
                add_votes(&mut hist[base..base + raw], &v, flat, 1.0);
            }
        }
        for (a, b) in lane0.iter_mut().zip(lane1.iter()) {
            *a += *b;
        }
    }

    /// The integral histogram: entry (y, x) holds the sum of cells above and left of it.
    fn build_integral(&mut self) {
        let n = self.cells;
        let raw = self.transform.raw_dims;
        let stride = (n + 1) * raw;
        self.integral[..stride].fill(0.0);
        let row_sum = &mut self.raw_scratch;
        for y in 0..n {
            row_sum.fill(0.0);
            let (above, rest) = self.integral.split_at_mut((y + 1) * stride);
            let above = &above[y * stride..];
            let here = &mut rest[..stride];
            here[..raw].fill(0.0);
            for x in 0..n {
                let cell = &self.cell_hist[(y * n + x) * raw..(y * n + x + 1) * raw];
                let up = &above[(x + 1) * raw..(x + 2) * raw];
                let out = &mut here[(x + 1) * raw..(x + 2) * raw];
                for k in 0..raw {
                    row_sum[k] += cell[k];
                    out[k] = up[k] + row_sum[k];
                }
            }
        }
    }

    /// Colour-bin weights from the whole frame's histogram (the integral's last entry), and
    /// the template features under them. Returns the number of template features guarded.
    fn weigh_background(&mut self) -> u32 {
        let n = self.cells;
        let raw = self.transform.raw_dims;
        let cb = self.transform.colour_bins;
        let share = self.config.background_share;
        if share > 0.0 {
            let total_at = (n * (n + 1) + n) * raw;
            let frame = &self.integral[total_at..total_at + cb];
            let sum: f32 = frame.iter().map(|v| v.max(0.0)).sum();
            let fair = share / cb as f32;
            let exponent = self.config.background_exponent;
            for (w, &count) in self.colour_weights.iter_mut().zip(frame) {
                let s = if sum > 0.0 { count.max(0.0) / sum } else { 0.0 };
                *w = if s > fair {
                    (fair / s).powf(exponent)
                } else {
                    1.0
                };
            }
        }
        let dims = self.transform.dims;
        let mut guarded = 0;
        let len = self.template_len;
        for t in 0..self.n_templates {
            let hist = &self.template_raw[t * len..(t + 1) * len];
            let parts = self.template_parts(hist);
            let out = &mut self.template_features[t * dims..(t + 1) * dims];
            if !self.transform.feature(&parts, &self.colour_weights, out) {
                out.fill(0.0);
                guarded += 1;
            }
        }
        guarded
    }

    /// Features of every window; a window whose feature is NaN, infinite or zero-norm marks its
    /// block as guarded. Returns the number of such windows.
    fn extract_window_features(&mut self) -> u32 {
        let n1 = self.cells + 1;
        let raw = self.transform.raw_dims;
        let dims = self.transform.dims;
        let per_block = self.layout.per_block;
        let window_weights = if self.config.weigh_windows {
            &self.colour_weights
        } else {
            &self.unit_weights
        };
        let cb = self.transform.colour_bins;
        let split = self.transform.colour_parts == 2;
        let integral = &self.integral;
        // Sum of entries `k0..k0 + out.len()` over a rectangle, by four integral look-ups.
        let rect_sum = |r: &Rect, k0: usize, out: &mut [f32]| {
            let n = out.len();
            let at = |y: usize, x: usize| {
                let i = (y * n1 + x) * raw + k0;
                &integral[i..i + n]
            };
            let (a, b, c, d) = (
                at(r.y1, r.x1),
                at(r.y0, r.x1),
                at(r.y1, r.x0),
                at(r.y0, r.x0),
            );
            for ((((o, a), b), c), d) in out.iter_mut().zip(a).zip(b).zip(c).zip(d) {
                *o = a - b - c + d;
            }
        };
        self.block_ok.fill(true);
        let mut guarded = 0;
        for (i, win) in self.layout.windows.iter().enumerate() {
            rect_sum(&win.whole, 0, &mut self.raw_scratch);
            let parts = match (split, &win.centre) {
                (true, Some(centre)) => {
                    rect_sum(centre, 0, &mut self.centre_scratch);
                    for ((s, &w), &c) in self
                        .surround_scratch
                        .iter_mut()
                        .zip(&self.raw_scratch[..cb])
                        .zip(&self.centre_scratch)
                    {
                        *s = w - c;
                    }
                    FeatureParts {
                        inner: &self.centre_scratch,
                        outer: Some(&self.surround_scratch),
                        gradient: &self.raw_scratch[cb..],
                    }
                }
                _ => FeatureParts {
                    inner: &self.raw_scratch[..cb],
                    outer: None,
                    gradient: &self.raw_scratch[cb..],
                },
            };
            let row = &mut self.window_features[i * dims..(i + 1) * dims];
            if !self.transform.feature(&parts, window_weights, row) {
                row.fill(0.0);
                self.block_ok[i / per_block] = false;
                guarded += 1;
            }
        }
        guarded
    }

    /// Cosine similarity of every window with every template as one matrix product, the best
    /// window and template per block, and the threshold.
    fn score_windows(
        &mut self,
        values: &mut [f32; GRID_CELLS],
        best_template: &mut [u8; GRID_CELLS],
        mut guarded: u32,
    ) -> FrameStats {
        let n_windows = self.layout.windows.len();
        let dims = self.transform.dims;
        let nt = self.n_templates;
        {
            let lhs = MatRef::from_row_major_slice(
                &self.window_features[..n_windows * dims],
                n_windows,
                dims,
            );
            let rhs =
                MatRef::from_column_major_slice(&self.template_features[..dims * nt], dims, nt);
            let dst = MatMut::from_column_major_slice_mut(
                &mut self.scores[..n_windows * nt],
                n_windows,
                nt,
            );
            matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
        }
        let per_block = self.layout.per_block;
        let local = self.layout.local;
        let lambda = self.config.context_weight;
        let mu = self.config.edge_suppression;
        let threshold = self.config.threshold;
        // Pass 1, per template and block: the block's own evidence (its best local window),
        // its best window larger than a block, and the two combined.
        for b in 0..GRID_CELLS {
            let mut nonfinite = false;
            for t in 0..nt {
                let i = t * GRID_CELLS + b;
                let col = &self.scores[t * n_windows..(t + 1) * n_windows];
                let rows = &col[b * per_block..(b + 1) * per_block];
                if !self.block_ok[b] || rows.iter().any(|v| !v.is_finite()) {
                    nonfinite |= self.block_ok[b];
                    self.block_value[i] = 0.0;
                    self.block_large[i] = 0.0;
                    continue;
                }
                let own = rows[..local].iter().copied().fold(0.0f32, f32::max);
                // A larger window centred on the block lends it a share of its extra
                // similarity: a target spanning several blocks fills the large window of its
                // centre block.
                let mut value = own;
                let mut large_best = 0.0f32;
                for &(start, end) in &self.layout.context {
                    let large = rows[start..end].iter().copied().fold(0.0f32, f32::max);
                    value = value.max((1.0 - lambda) * own + lambda * large);
                    large_best = large_best.max(large);
                }
                self.block_value[i] = value;
                self.block_large[i] = large_best;
            }
            if nonfinite {
                // Unit vectors give cosines in [0, 1]; anything else is a numerical fault
                // and stays out of the map.
                self.block_ok[b] = false;
                guarded += 1;
            }
        }
        // Pass 2: edge suppression. A block whose neighbour's large window matches better
        // than its own is the edge of a target larger than a block, not its centre: it loses
        // `edge_suppression` times the difference. An isolated small target has no such
        // neighbour (its own large window holds it as fully as any neighbour's).
        let mut stats = FrameStats {
            guarded_features: 0,
            peak_value: 0.0,
            peak_block: (0, 0),
            blocks_above_threshold: 0,
        };
        for b in 0..GRID_CELLS {
            let (col, row) = (b % GRID, b / GRID);
            let mut best = 0.0f32;
            let mut best_t = 0usize;
            if self.block_ok[b] {
                for t in 0..nt {
                    let base = t * GRID_CELLS;
                    let mut value = self.block_value[base + b];
                    if mu > 0.0 && !self.layout.context.is_empty() {
                        let mut neighbour = 0.0f32;
                        for r in row.saturating_sub(1)..(row + 2).min(GRID) {
                            for c in col.saturating_sub(1)..(col + 2).min(GRID) {
                                neighbour = neighbour.max(self.block_large[base + r * GRID + c]);
                            }
                        }
                        value -= mu * (neighbour - self.block_large[base + b]).max(0.0);
                    }
                    if value > best {
                        best = value;
                        best_t = t;
                    }
                }
            }
            let best = best.clamp(0.0, 1.0);
            self.raw_values[b] = best;
            if best > stats.peak_value {
                stats.peak_value = best;
                stats.peak_block = (col, row);
            }
            if best >= threshold && best > 0.0 {
                values[b] = best;
                stats.blocks_above_threshold += 1;
            } else {
                values[b] = 0.0;
            }
            best_template[b] = if self.block_ok[b] {
                self.template_index[best_t]
            } else {
                0
            };
        }
        stats.guarded_features = guarded;
        stats
    }
}

/// Copies of the cell histograms that alternate pixels vote into (see `accumulate_cells`).
const LANES: usize = 2;

/// Checks a frame's declared geometry against its buffer.
fn check_frame(
    len: usize,
    width: usize,
    height: usize,
    stride: usize,
) -> Result<(), PerceptionError> {
    if width == 0 || height == 0 {
        return Err(PerceptionError::EmptyFrame { width, height });
    }
    if width > MAX_FRAME_WIDTH || height > MAX_FRAME_HEIGHT {
        return Err(PerceptionError::FrameTooLarge {
            width,
            height,
            max_width: MAX_FRAME_WIDTH,
            max_height: MAX_FRAME_HEIGHT,
        });
    }
    if stride < width * 3 {
        return Err(PerceptionError::StrideTooSmall { width, stride });
    }
    let needed = stride * (height - 1) + width * 3;
    if len < needed {
        return Err(PerceptionError::BufferTooSmall {
            width,
            height,
            stride,
            needed,
            len,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{paste, target_sprite, template_image, terrain, Rng};

    fn engine_with_target() -> (SimilarityEngine, crate::synthetic::Image) {
        let sprite = target_sprite(48);
        let template = template_image(&sprite, 64, 1.0, 0.0, &mut Rng::new(1));
        let mut engine = SimilarityEngine::new(PerceptionConfig::default()).expect("config");
        engine
            .set_template_images(&[template.template_view()])
            .expect("template");
        let mut frame = terrain(240, 240, &mut Rng::new(2));
        paste(&mut frame, &sprite, 120.0, 120.0, 0.8, 0.3);
        (engine, frame)
    }

    #[test]
    fn a_nan_window_feature_never_reaches_the_map_and_is_counted() {
        let (mut e, frame) = engine_with_target();
        e.accumulate_cells(&frame.rgb, frame.width, frame.height, frame.stride());
        e.build_integral();
        let mut guarded = e.weigh_background();
        guarded += e.extract_window_features();
        assert_eq!(guarded, 0);
        // Poison one window of the block holding the target: its scores become NaN.
        let b = 7 * GRID + 7;
        let dims = e.transform.dims;
        let row = b * e.layout.per_block;
        e.window_features[row * dims] = f32::NAN;
        let mut values = [0.5f32; GRID_CELLS];
        let mut best = [9u8; GRID_CELLS];
        let stats = e.score_windows(&mut values, &mut best, guarded);
        assert_eq!(stats.guarded_features, 1);
        assert_eq!(values[b], 0.0);
        assert_eq!(best[b], 0);
        assert!(values.iter().all(|v| v.is_finite()));
        assert!(e.raw_values().iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_nan_histogram_cell_guards_the_blocks_whose_windows_see_it() {
        let (mut e, frame) = engine_with_target();
        e.accumulate_cells(&frame.rgb, frame.width, frame.height, frame.stride());
        // One cell of block (3, 4) holds a NaN (as a corrupt accumulator would).
        let cell = (4 * e.config.cells_per_block) * e.cells + 3 * e.config.cells_per_block;
        e.cell_hist[cell * e.transform.raw_dims] = f32::NAN;
        e.build_integral();
        let mut guarded = e.weigh_background();
        guarded += e.extract_window_features();
        assert!(guarded > 0);
        let mut values = [0.5f32; GRID_CELLS];
        let mut best = [9u8; GRID_CELLS];
        let stats = e.score_windows(&mut values, &mut best, guarded);
        assert_eq!(stats.guarded_features, guarded);
        assert_eq!(values[4 * GRID + 3], 0.0);
        assert!(values
            .iter()
            .all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
    }

    #[test]
    fn a_zero_norm_template_is_left_out() {
        let mut e = SimilarityEngine::new(PerceptionConfig::default()).expect("config");
        let empty = [0u8; 0];
        let r = e.set_template_images(&[TemplateView {
            width: 0,
            height: 0,
            rgb: &empty,
        }]);
        assert_eq!(
            r,
            Err(TemplateError::NoUsableTemplates {
                given: 1,
                guarded: 1
            })
        );
    }

    #[test]
    fn windows_cover_every_block_with_the_configured_sizes() {
        let config = PerceptionConfig::default();
        let layout = window_layout(&config);
        let cpb = config.cells_per_block;
        assert_eq!(layout.windows.len(), GRID_CELLS * layout.per_block);
        assert_eq!(layout.context.len(), 2, "sizes 2 and 3 blocks");
        for b in 0..GRID_CELLS {
            let (col, row) = (b % GRID, b / GRID);
            let own = &layout.windows[b * layout.per_block..b * layout.per_block + layout.local];
            // Local windows lie inside their block.
            for w in own {
                assert!(w.whole.x0 >= col * cpb && w.whole.x1 <= (col + 1) * cpb);
                assert!(w.whole.y0 >= row * cpb && w.whole.y1 <= (row + 1) * cpb);
            }
            // The block itself is one of them.
            assert!(own.iter().any(|w| w.whole
                == Rect {
                    x0: col * cpb,
                    y0: row * cpb,
                    x1: (col + 1) * cpb,
                    y1: (row + 1) * cpb
                }));
        }
    }
}
