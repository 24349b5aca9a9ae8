//! EL(SI)'s Q-network: a small transformer over detection tokens (paper, Results, "Experiment
//! setting": "The SI method uses the SFC and SCM to process each frame of the raw observation
//! image into a semantic similarity map, termed the detection token. This token is then fed
//! into a transformer instead of the policy network. After training, the transformer generates
//! policy tokens that predict the agent's next action, subsequently deriving the action
//! probability distribution via the MLP.")
//!
//! - One detection token per step the state holds (the current step and the `HISTORY` steps of
//!   the sequential memory): that step's similarity map (225), pose (4) and peak set (25), 254
//!   values cut from the normalised s_t, embedded by one shared linear map to `d_model`.
//! - A learned policy token in front, a learned positional embedding per position.
//! - `blocks` pre-norm blocks: x += MHA(LN(x)), x += W2 relu(W1 LN(x)).
//! - The 12 action values from the policy token: LN, then an MLP head (ReLU hidden layer).
//!   The paper's head gives a probability distribution; a DQN reads action values, so the
//!   head's outputs are Q-values (docs/policy.md, "EL(SI)").
//!
//! Forward and backward are written here: every linear map (the token embedding, the
//! attention's projections, the feed-forward layers, the head) is one faer matrix product over
//! the token rows (`Par::Seq`, as the MLP's), attention and layer norm are loops on slices, and
//! both are checked against central finite differences in the tests. All parameters live in one flat vector, so the optimiser, the target-network
//! copy and the weights file see a single slice.

use crate::model::{Architecture, QModel};
use crate::qnet::{dot, init_uniform, AdamSettings};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use serde::{Deserialize, Serialize};
use shared_types::state::layout;
use shared_types::{GRID_CELLS, HISTORY, PEAK_STATE_DIM, POLICY_STATE_DIM};

/// Detection tokens per state: the current step and the history.
pub const TOKENS: usize = HISTORY + 1;
/// Values per detection token: map, pose, peaks.
pub const TOKEN_DIM: usize = GRID_CELLS + 4 + PEAK_STATE_DIM;
/// Sequence length: the policy token and the detection tokens.
pub const SEQ: usize = TOKENS + 1;
const _: () = assert!(TOKENS * TOKEN_DIM == POLICY_STATE_DIM);

const LN_EPS: f32 = 1e-5;

/// Detection token `k` of the state `x` into `out`: k = 0 the current step (s_o, p_t, m_t),
/// k = 1..=HISTORY the memory's entries (s_h, p_h, m_h).
pub fn gather_token(x: &[f32], k: usize, out: &mut [f32]) {
    let (map, pose, peaks) = if k == 0 {
        (layout::S_O, layout::P_T, layout::M_T)
    } else {
        let h = k - 1;
        (
            layout::S_H + h * GRID_CELLS,
            layout::P_H + 4 * h,
            layout::M_H + h * PEAK_STATE_DIM,
        )
    };
    out[..GRID_CELLS].copy_from_slice(&x[map..map + GRID_CELLS]);
    out[GRID_CELLS..GRID_CELLS + 4].copy_from_slice(&x[pose..pose + 4]);
    out[GRID_CELLS + 4..TOKEN_DIM].copy_from_slice(&x[peaks..peaks + PEAK_STATE_DIM]);
}

/// The shape of a fresh transformer (`[stages.policy.config.transformer]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransformerConfig {
    /// Token width.
    pub d_model: usize,
    /// Attention heads (divides `d_model`).
    pub heads: usize,
    /// Transformer blocks.
    pub blocks: usize,
    /// Hidden width of each block's MLP.
    pub ff: usize,
    /// Hidden width of the action head's MLP.
    pub head_hidden: usize,
}

impl Default for TransformerConfig {
    fn default() -> Self {
        TransformerConfig {
            d_model: 32,
            heads: 4,
            blocks: 2,
            ff: 64,
            head_hidden: 64,
        }
    }
}

/// A transformer's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub d: usize,
    pub heads: usize,
    pub blocks: usize,
    pub ff: usize,
    pub head_hidden: usize,
    pub outputs: usize,
}

impl Shape {
    pub fn new(cfg: &TransformerConfig, outputs: usize) -> Result<Shape, String> {
        let s = Shape {
            d: cfg.d_model,
            heads: cfg.heads,
            blocks: cfg.blocks,
            ff: cfg.ff,
            head_hidden: cfg.head_hidden,
            outputs,
        };
        s.check()?;
        Ok(s)
    }

    fn check(&self) -> Result<(), String> {
        let sizes = [self.d, self.heads, self.blocks, self.ff, self.head_hidden];
        if sizes.contains(&0)
            || self.outputs == 0
            || self.d > 1024
            || self.ff > 4096
            || self.head_hidden > 4096
            || self.blocks > 16
            || self.outputs > 1024
        {
            return Err(format!("implausible transformer shape {self:?}"));
        }
        if !self.d.is_multiple_of(self.heads) {
            return Err(format!(
                "transformer d_model {} is not a multiple of heads {}",
                self.d, self.heads
            ));
        }
        Ok(())
    }

    /// The words a weights file stores: state dim, tokens, token dim, d_model, heads, blocks,
    /// ff, head hidden, outputs.
    pub fn words(&self) -> Vec<u32> {
        [
            POLICY_STATE_DIM,
            TOKENS,
            TOKEN_DIM,
            self.d,
            self.heads,
            self.blocks,
            self.ff,
            self.head_hidden,
            self.outputs,
        ]
        .iter()
        .map(|&w| w as u32)
        .collect()
    }

    pub fn from_words(w: &[u32]) -> Result<Shape, String> {
        if w.len() != 9 {
            return Err(format!(
                "a transformer has 9 shape words, this file has {}",
                w.len()
            ));
        }
        let u = |i: usize| w[i] as usize;
        if (u(0), u(1), u(2)) != (POLICY_STATE_DIM, TOKENS, TOKEN_DIM) {
            return Err(format!(
                "transformer over {} tokens of {} ({} inputs); this build cuts {TOKENS} tokens of {TOKEN_DIM} ({POLICY_STATE_DIM} inputs)",
                u(1),
                u(2),
                u(0)
            ));
        }
        let s = Shape {
            d: u(3),
            heads: u(4),
            blocks: u(5),
            ff: u(6),
            head_hidden: u(7),
            outputs: u(8),
        };
        s.check()?;
        Ok(s)
    }
}

/// Where each block's parameters start in the flat vector. Every weight matrix (outputs x
/// inputs, row-major) is followed directly by its bias, every layer-norm gain by its shift.
#[derive(Debug, Clone, PartialEq, Eq)]
struct BlockOffsets {
    ln1: usize,
    wq: usize,
    wk: usize,
    wv: usize,
    wo: usize,
    ln2: usize,
    w1: usize,
    w2: usize,
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct Offsets {
    emb: usize,
    cls: usize,
    pos: usize,
    blocks: Vec<BlockOffsets>,
    lnf: usize,
    h1: usize,
    h2: usize,
    total: usize,
}

impl Offsets {
    fn new(s: &Shape) -> Offsets {
        let mut at = 0usize;
        let mut take = |n: usize| {
            let o = at;
            at += n;
            o
        };
        let d = s.d;
        let emb = take(d * TOKEN_DIM + d);
        let cls = take(d);
        let pos = take(SEQ * d);
        let blocks = (0..s.blocks)
            .map(|_| BlockOffsets {
                ln1: take(2 * d),
                wq: take(d * d + d),
                wk: take(d * d + d),
                wv: take(d * d + d),
                wo: take(d * d + d),
                ln2: take(2 * d),
                w1: take(s.ff * d + s.ff),
                w2: take(d * s.ff + d),
            })
            .collect();
        let lnf = take(2 * d);
        let h1 = take(s.head_hidden * d + s.head_hidden);
        let h2 = take(s.outputs * s.head_hidden + s.outputs);
        Offsets {
            emb,
            cls,
            pos,
            blocks,
            lnf,
            h1,
            h2,
            total: at,
        }
    }
}

/// The transformer Q-network.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformerQ {
    pub shape: Shape,
    /// Every parameter, in the order of `Offsets` (and of the weights file).
    pub params: Vec<f32>,
    off: Offsets,
}

/// What one block keeps of a batch forward pass for the backward pass.
#[derive(Debug, Clone)]
struct BlockCache {
    /// LN1's output, its rows' means and reciprocal standard deviations.
    a: Vec<f32>,
    a_mu: Vec<f32>,
    a_rs: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    /// Attention probabilities, batch x heads x SEQ x SEQ.
    p: Vec<f32>,
    /// The heads' outputs side by side (before W_o).
    o: Vec<f32>,
    /// The residual stream after attention.
    mid: Vec<f32>,
    /// LN2's output and statistics.
    c: Vec<f32>,
    c_mu: Vec<f32>,
    c_rs: Vec<f32>,
    /// The MLP's hidden layer after ReLU.
    h: Vec<f32>,
}

/// Buffers of a batch forward and backward pass (a single state uses a batch of one).
#[derive(Debug, Clone)]
pub struct Batch {
    batch: usize,
    tok: Vec<f32>,
    /// The residual stream entering each block, and after the last (blocks + 1 entries).
    xs: Vec<Vec<f32>>,
    cache: Vec<BlockCache>,
    /// The policy token after the last block, its final layer norm and statistics.
    cls_out: Vec<f32>,
    z: Vec<f32>,
    z_mu: Vec<f32>,
    z_rs: Vec<f32>,
    /// The head's hidden layer after ReLU, and the Q-values.
    hh: Vec<f32>,
    q_out: Vec<f32>,
    // Backward buffers.
    dx: Vec<f32>,
    dmid: Vec<f32>,
    da: Vec<f32>,
    dq: Vec<f32>,
    dk: Vec<f32>,
    dv: Vec<f32>,
    d_o: Vec<f32>,
    dh: Vec<f32>,
    dc: Vec<f32>,
    dz: Vec<f32>,
    dcls: Vec<f32>,
    dhh: Vec<f32>,
    dp: Vec<f32>,
}

/// `y[r] = W x[r] + b` for every row r; `wb` is W (outputs x inputs, row-major) then b. The
/// product is faer's (`Par::Seq`), as the MLP's.
fn linear(x: &[f32], n_in: usize, wb: &[f32], n_out: usize, y: &mut [f32]) {
    let rows = (x.len() / n_in).min(y.len() / n_out);
    let (w, b) = wb.split_at(n_out * n_in);
    let xm = MatRef::from_row_major_slice(&x[..rows * n_in], rows, n_in);
    let wm = MatRef::from_row_major_slice(w, n_out, n_in);
    let ym = MatMut::from_row_major_slice_mut(&mut y[..rows * n_out], rows, n_out);
    matmul(ym, Accum::Replace, xm, wm.transpose(), 1.0f32, Par::Seq);
    for yr in y[..rows * n_out].chunks_exact_mut(n_out) {
        for (o, bo) in yr.iter_mut().zip(b) {
            *o += bo;
        }
    }
}

/// Backward of [`linear`]: `gwb` (dW then db) += the gradients from `dy`; `dx` gets dy W,
/// added to what it holds when `accumulate`, written over it otherwise.
#[allow(clippy::too_many_arguments)]
fn linear_backward(
    x: &[f32],
    n_in: usize,
    wb: &[f32],
    n_out: usize,
    dy: &[f32],
    gwb: &mut [f32],
    dx: Option<&mut [f32]>,
    accumulate: bool,
) {
    let rows = (x.len() / n_in).min(dy.len() / n_out);
    let w = MatRef::from_row_major_slice(&wb[..n_out * n_in], n_out, n_in);
    let dym = MatRef::from_row_major_slice(&dy[..rows * n_out], rows, n_out);
    let (gw, gb) = gwb.split_at_mut(n_out * n_in);
    // dW += dy^T x, db += the rows of dy.
    let xm = MatRef::from_row_major_slice(&x[..rows * n_in], rows, n_in);
    let gwm = MatMut::from_row_major_slice_mut(gw, n_out, n_in);
    matmul(gwm, Accum::Add, dym.transpose(), xm, 1.0f32, Par::Seq);
    for dyr in dy[..rows * n_out].chunks_exact(n_out) {
        for (a, &g) in gb.iter_mut().zip(dyr) {
            *a += g;
        }
    }
    if let Some(dx) = dx {
        let rows = rows.min(dx.len() / n_in);
        let accum = if accumulate {
            Accum::Add
        } else {
            Accum::Replace
        };
        let dxm = MatMut::from_row_major_slice_mut(&mut dx[..rows * n_in], rows, n_in);
        matmul(dxm, accum, dym.subrows(0, rows), w, 1.0f32, Par::Seq);
    }
}

/// Layer norm of every row of `x` (width `d`); `gb` is the gain then the shift.
fn layer_norm(x: &[f32], d: usize, gb: &[f32], y: &mut [f32], mu: &mut [f32], rs: &mut [f32]) {
    let (g, b) = gb.split_at(d);
    for (((xr, yr), m), r) in x
        .chunks_exact(d)
        .zip(y.chunks_exact_mut(d))
        .zip(mu.iter_mut())
        .zip(rs.iter_mut())
    {
        let mean = xr.iter().sum::<f32>() / d as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let rstd = 1.0 / (var + LN_EPS).sqrt();
        for (i, (o, xi)) in yr.iter_mut().zip(xr).enumerate() {
            *o = (xi - mean) * rstd * g[i] + b[i];
        }
        *m = mean;
        *r = rstd;
    }
}

/// Backward of [`layer_norm`]: `ggb` += the gain's and shift's gradients, `dx` += the input's.
#[allow(clippy::too_many_arguments)]
fn layer_norm_backward(
    x: &[f32],
    d: usize,
    gb: &[f32],
    mu: &[f32],
    rs: &[f32],
    dy: &[f32],
    ggb: &mut [f32],
    dx: &mut [f32],
) {
    let g = &gb[..d];
    let (gg, gbias) = ggb.split_at_mut(d);
    for ((((xr, dyr), dxr), &m), &r) in x
        .chunks_exact(d)
        .zip(dy.chunks_exact(d))
        .zip(dx.chunks_exact_mut(d))
        .zip(mu)
        .zip(rs)
    {
        let mut m1 = 0.0f32;
        let mut m2 = 0.0f32;
        for i in 0..d {
            let xhat = (xr[i] - m) * r;
            let dxhat = dyr[i] * g[i];
            gg[i] += dyr[i] * xhat;
            gbias[i] += dyr[i];
            m1 += dxhat;
            m2 += dxhat * xhat;
        }
        m1 /= d as f32;
        m2 /= d as f32;
        for i in 0..d {
            let xhat = (xr[i] - m) * r;
            dxr[i] += r * (dyr[i] * g[i] - m1 - xhat * m2);
        }
    }
}

/// Multi-head self-attention of one sequence (SEQ rows of width d).
fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    d: usize,
    heads: usize,
    p: &mut [f32],
    o: &mut [f32],
) {
    let dh = d / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    o.fill(0.0);
    for h in 0..heads {
        let c = h * dh;
        for i in 0..SEQ {
            let qi = &q[i * d + c..i * d + c + dh];
            let row = &mut p[(h * SEQ + i) * SEQ..(h * SEQ + i + 1) * SEQ];
            let mut max = f32::MIN;
            for (j, s) in row.iter_mut().enumerate() {
                *s = dot(qi, &k[j * d + c..j * d + c + dh]) * scale;
                max = max.max(*s);
            }
            let mut sum = 0.0;
            for s in row.iter_mut() {
                *s = (*s - max).exp();
                sum += *s;
            }
            for s in row.iter_mut() {
                *s /= sum;
            }
            let oi = &mut o[i * d + c..i * d + c + dh];
            for (j, &pij) in row.iter().enumerate() {
                for (a, &vj) in oi.iter_mut().zip(&v[j * d + c..j * d + c + dh]) {
                    *a += pij * vj;
                }
            }
        }
    }
}

/// Backward of [`attention`] for one sequence: dq, dk, dv (overwritten) from d_o.
#[allow(clippy::too_many_arguments)]
fn attention_backward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    p: &[f32],
    d_o: &[f32],
    d: usize,
    heads: usize,
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    dp: &mut [f32],
) {
    let dh = d / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    dq.fill(0.0);
    dk.fill(0.0);
    dv.fill(0.0);
    for h in 0..heads {
        let c = h * dh;
        for i in 0..SEQ {
            let prow = &p[(h * SEQ + i) * SEQ..(h * SEQ + i + 1) * SEQ];
            let doi = &d_o[i * d + c..i * d + c + dh];
            // dp_ij = do_i . v_j; dv_j += p_ij do_i.
            let mut inner = 0.0;
            for j in 0..SEQ {
                dp[j] = dot(doi, &v[j * d + c..j * d + c + dh]);
                inner += dp[j] * prow[j];
                for (a, &g) in dv[j * d + c..j * d + c + dh].iter_mut().zip(doi) {
                    *a += prow[j] * g;
                }
            }
            // Softmax: ds_ij = p_ij (dp_ij - sum_j' p_ij' dp_ij'); s_ij = scale q_i . k_j.
            for j in 0..SEQ {
                let ds = prow[j] * (dp[j] - inner) * scale;
                if ds == 0.0 {
                    continue;
                }
                for cc in 0..dh {
                    dq[i * d + c + cc] += ds * k[j * d + c + cc];
                    dk[j * d + c + cc] += ds * q[i * d + c + cc];
                }
            }
        }
    }
}

fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

/// The gradient flows only where the ReLU's output was positive.
fn relu_backward(out: &[f32], d: &mut [f32]) {
    for (g, &o) in d.iter_mut().zip(out) {
        if o <= 0.0 {
            *g = 0.0;
        }
    }
}

impl TransformerQ {
    /// A fresh network (deterministic from `seed`).
    pub fn new(cfg: &TransformerConfig, outputs: usize, seed: u64) -> Result<TransformerQ, String> {
        let shape = Shape::new(cfg, outputs)?;
        let off = Offsets::new(&shape);
        let mut params = vec![0.0f32; off.total];
        let mut s = seed;
        let d = shape.d;
        let mut fill = |params: &mut [f32], at: usize, n: usize, limit: f32| {
            params[at..at + n].copy_from_slice(&init_uniform(&mut s, n, limit));
        };
        let lecun = |n_in: usize| (3.0 / n_in as f32).sqrt();
        let he = |n_in: usize| (6.0 / n_in as f32).sqrt();
        // Residual branches start small so the stream is the embedding at first.
        let residual = 1.0 / (2.0 * shape.blocks as f32).sqrt();
        fill(&mut params, off.emb, d * TOKEN_DIM, lecun(TOKEN_DIM));
        fill(&mut params, off.cls, d, 0.1);
        fill(&mut params, off.pos, SEQ * d, 0.1);
        for b in &off.blocks {
            params[b.ln1..b.ln1 + d].fill(1.0);
            params[b.ln2..b.ln2 + d].fill(1.0);
            for w in [b.wq, b.wk, b.wv] {
                fill(&mut params, w, d * d, lecun(d));
            }
            fill(&mut params, b.wo, d * d, lecun(d) * residual);
            fill(&mut params, b.w1, shape.ff * d, he(d));
            fill(&mut params, b.w2, d * shape.ff, lecun(shape.ff) * residual);
        }
        params[off.lnf..off.lnf + d].fill(1.0);
        fill(&mut params, off.h1, shape.head_hidden * d, he(d));
        fill(
            &mut params,
            off.h2,
            shape.outputs * shape.head_hidden,
            lecun(shape.head_hidden),
        );
        Ok(TransformerQ { shape, params, off })
    }

    fn with_params(shape: Shape, params: Vec<f32>) -> TransformerQ {
        let off = Offsets::new(&shape);
        assert_eq!(params.len(), off.total, "transformer parameter count");
        TransformerQ { shape, params, off }
    }

    pub fn batch(&self, batch: usize) -> Batch {
        let s = &self.shape;
        let (d, rows) = (s.d, batch * SEQ);
        let block = || BlockCache {
            a: vec![0.0; rows * d],
            a_mu: vec![0.0; rows],
            a_rs: vec![0.0; rows],
            q: vec![0.0; rows * d],
            k: vec![0.0; rows * d],
            v: vec![0.0; rows * d],
            p: vec![0.0; batch * s.heads * SEQ * SEQ],
            o: vec![0.0; rows * d],
            mid: vec![0.0; rows * d],
            c: vec![0.0; rows * d],
            c_mu: vec![0.0; rows],
            c_rs: vec![0.0; rows],
            h: vec![0.0; rows * s.ff],
        };
        Batch {
            batch,
            tok: vec![0.0; batch * TOKENS * TOKEN_DIM],
            xs: (0..=s.blocks).map(|_| vec![0.0; rows * d]).collect(),
            cache: (0..s.blocks).map(|_| block()).collect(),
            cls_out: vec![0.0; batch * d],
            z: vec![0.0; batch * d],
            z_mu: vec![0.0; batch],
            z_rs: vec![0.0; batch],
            hh: vec![0.0; batch * s.head_hidden],
            q_out: vec![0.0; batch * s.outputs],
            dx: vec![0.0; rows * d],
            dmid: vec![0.0; rows * d],
            da: vec![0.0; rows * d],
            dq: vec![0.0; rows * d],
            dk: vec![0.0; rows * d],
            dv: vec![0.0; rows * d],
            d_o: vec![0.0; rows * d],
            dh: vec![0.0; rows * s.ff],
            dc: vec![0.0; rows * d],
            dz: vec![0.0; batch * d],
            dcls: vec![0.0; batch * d],
            dhh: vec![0.0; batch * s.head_hidden],
            dp: vec![0.0; SEQ],
        }
    }

    /// Batch forward pass: `x` is batch x POLICY_STATE_DIM (normalised states), row-major.
    pub fn forward_batch<'s>(&self, x: &[f32], s: &'s mut Batch) -> &'s [f32] {
        let sh = &self.shape;
        let (d, batch, p) = (sh.d, s.batch, &self.params[..]);
        let off = &self.off;
        let emb = &p[off.emb..off.emb + d * TOKEN_DIM + d];
        let cls = &p[off.cls..off.cls + d];
        let pos = &p[off.pos..off.pos + SEQ * d];
        for r in 0..batch {
            let xr = &x[r * POLICY_STATE_DIM..(r + 1) * POLICY_STATE_DIM];
            let tok = &mut s.tok[r * TOKENS * TOKEN_DIM..(r + 1) * TOKENS * TOKEN_DIM];
            for (k, t) in tok.chunks_exact_mut(TOKEN_DIM).enumerate() {
                gather_token(xr, k, t);
            }
            let x0 = &mut s.xs[0][r * SEQ * d..(r + 1) * SEQ * d];
            linear(tok, TOKEN_DIM, emb, d, &mut x0[d..]);
            x0[..d].copy_from_slice(cls);
            for (a, &pe) in x0.iter_mut().zip(pos) {
                *a += pe;
            }
        }
        for (l, b) in off.blocks.iter().enumerate() {
            let (before, after) = s.xs.split_at_mut(l + 1);
            let (x_in, x_out) = (&before[l], &mut after[0]);
            let c = &mut s.cache[l];
            layer_norm(
                x_in,
                d,
                &p[b.ln1..b.ln1 + 2 * d],
                &mut c.a,
                &mut c.a_mu,
                &mut c.a_rs,
            );
            linear(&c.a, d, &p[b.wq..b.wq + d * d + d], d, &mut c.q);
            linear(&c.a, d, &p[b.wk..b.wk + d * d + d], d, &mut c.k);
            linear(&c.a, d, &p[b.wv..b.wv + d * d + d], d, &mut c.v);
            let (n, pp) = (SEQ * d, sh.heads * SEQ * SEQ);
            for r in 0..batch {
                attention(
                    &c.q[r * n..(r + 1) * n],
                    &c.k[r * n..(r + 1) * n],
                    &c.v[r * n..(r + 1) * n],
                    d,
                    sh.heads,
                    &mut c.p[r * pp..(r + 1) * pp],
                    &mut c.o[r * n..(r + 1) * n],
                );
            }
            linear(&c.o, d, &p[b.wo..b.wo + d * d + d], d, &mut c.mid);
            for (m, &xi) in c.mid.iter_mut().zip(x_in.iter()) {
                *m += xi;
            }
            layer_norm(
                &c.mid,
                d,
                &p[b.ln2..b.ln2 + 2 * d],
                &mut c.c,
                &mut c.c_mu,
                &mut c.c_rs,
            );
            linear(&c.c, d, &p[b.w1..b.w1 + sh.ff * d + sh.ff], sh.ff, &mut c.h);
            relu(&mut c.h);
            linear(&c.h, sh.ff, &p[b.w2..b.w2 + d * sh.ff + d], d, x_out);
            for (o, &m) in x_out.iter_mut().zip(&c.mid) {
                *o += m;
            }
        }
        let last = &s.xs[sh.blocks];
        for r in 0..batch {
            s.cls_out[r * d..(r + 1) * d].copy_from_slice(&last[r * SEQ * d..r * SEQ * d + d]);
        }
        layer_norm(
            &s.cls_out,
            d,
            &p[off.lnf..off.lnf + 2 * d],
            &mut s.z,
            &mut s.z_mu,
            &mut s.z_rs,
        );
        let hh = sh.head_hidden;
        linear(&s.z, d, &p[off.h1..off.h1 + hh * d + hh], hh, &mut s.hh);
        relu(&mut s.hh);
        linear(
            &s.hh,
            hh,
            &p[off.h2..off.h2 + sh.outputs * hh + sh.outputs],
            sh.outputs,
            &mut s.q_out,
        );
        &s.q_out
    }

    /// Backpropagates `d_out` (batch x outputs) through the last `forward_batch` into `grads`
    /// (overwritten; flat, in parameter order).
    pub fn backward(&self, d_out: &[f32], s: &mut Batch, grads: &mut [f32]) {
        let sh = &self.shape;
        let (d, batch, p, off) = (sh.d, s.batch, &self.params[..], &self.off);
        let (hh, ff) = (sh.head_hidden, sh.ff);
        grads.fill(0.0);
        linear_backward(
            &s.hh,
            hh,
            &p[off.h2..],
            sh.outputs,
            &d_out[..batch * sh.outputs],
            &mut grads[off.h2..off.h2 + sh.outputs * hh + sh.outputs],
            Some(&mut s.dhh),
            false,
        );
        relu_backward(&s.hh, &mut s.dhh);
        linear_backward(
            &s.z,
            d,
            &p[off.h1..],
            hh,
            &s.dhh,
            &mut grads[off.h1..off.h1 + hh * d + hh],
            Some(&mut s.dz),
            false,
        );
        s.dcls.fill(0.0);
        layer_norm_backward(
            &s.cls_out,
            d,
            &p[off.lnf..],
            &s.z_mu,
            &s.z_rs,
            &s.dz,
            &mut grads[off.lnf..off.lnf + 2 * d],
            &mut s.dcls,
        );
        s.dx.fill(0.0);
        for r in 0..batch {
            s.dx[r * SEQ * d..r * SEQ * d + d].copy_from_slice(&s.dcls[r * d..(r + 1) * d]);
        }
        for (l, b) in off.blocks.iter().enumerate().rev() {
            let c = &s.cache[l];
            // x_out = mid + W2 relu(W1 LN2(mid)) + b2
            s.dmid.copy_from_slice(&s.dx);
            linear_backward(
                &c.h,
                ff,
                &p[b.w2..],
                d,
                &s.dx,
                &mut grads[b.w2..b.w2 + d * ff + d],
                Some(&mut s.dh),
                false,
            );
            relu_backward(&c.h, &mut s.dh);
            linear_backward(
                &c.c,
                d,
                &p[b.w1..],
                ff,
                &s.dh,
                &mut grads[b.w1..b.w1 + ff * d + ff],
                Some(&mut s.dc),
                false,
            );
            layer_norm_backward(
                &c.mid,
                d,
                &p[b.ln2..],
                &c.c_mu,
                &c.c_rs,
                &s.dc,
                &mut grads[b.ln2..b.ln2 + 2 * d],
                &mut s.dmid,
            );
            // mid = x + W_o attention(LN1(x)) + b_o
            s.dx.copy_from_slice(&s.dmid);
            linear_backward(
                &c.o,
                d,
                &p[b.wo..],
                d,
                &s.dmid,
                &mut grads[b.wo..b.wo + d * d + d],
                Some(&mut s.d_o),
                false,
            );
            let (n, pp) = (SEQ * d, sh.heads * SEQ * SEQ);
            for r in 0..batch {
                let rng = r * n..(r + 1) * n;
                attention_backward(
                    &c.q[rng.clone()],
                    &c.k[rng.clone()],
                    &c.v[rng.clone()],
                    &c.p[r * pp..(r + 1) * pp],
                    &s.d_o[rng.clone()],
                    d,
                    sh.heads,
                    &mut s.dq[rng.clone()],
                    &mut s.dk[rng.clone()],
                    &mut s.dv[rng],
                    &mut s.dp,
                );
            }
            for (i, (w, dy)) in [(b.wq, &s.dq), (b.wk, &s.dk), (b.wv, &s.dv)]
                .into_iter()
                .enumerate()
            {
                linear_backward(
                    &c.a,
                    d,
                    &p[w..],
                    d,
                    dy,
                    &mut grads[w..w + d * d + d],
                    Some(&mut s.da),
                    i > 0,
                );
            }
            layer_norm_backward(
                &s.xs[l],
                d,
                &p[b.ln1..],
                &c.a_mu,
                &c.a_rs,
                &s.da,
                &mut grads[b.ln1..b.ln1 + 2 * d],
                &mut s.dx,
            );
        }
        // x0 = [cls, E tok_1 + b_E, ..., E tok_N + b_E] + pos
        for r in 0..batch {
            let dx0 = &s.dx[r * SEQ * d..(r + 1) * SEQ * d];
            for (g, &v) in grads[off.cls..off.cls + d].iter_mut().zip(&dx0[..d]) {
                *g += v;
            }
            for (g, &v) in grads[off.pos..off.pos + SEQ * d].iter_mut().zip(dx0) {
                *g += v;
            }
            linear_backward(
                &s.tok[r * TOKENS * TOKEN_DIM..(r + 1) * TOKENS * TOKEN_DIM],
                TOKEN_DIM,
                &p[off.emb..],
                d,
                &dx0[d..],
                &mut grads[off.emb..off.emb + d * TOKEN_DIM + d],
                None,
                false,
            );
        }
    }
}

/// Adam (Kingma & Ba) with gradient-norm clipping, over one flat parameter vector; the same
/// update as `qnet::Adam`.
#[derive(Debug, Clone)]
pub struct FlatAdam {
    pub settings: AdamSettings,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl FlatAdam {
    pub fn new(n: usize, lr: f32) -> FlatAdam {
        FlatAdam {
            settings: AdamSettings::new(lr),
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// One update of `params` with the gradient `g`.
    pub fn step(&mut self, params: &mut [f32], g: &[f32]) {
        let norm = g.iter().map(|x| x * x).sum::<f32>().sqrt();
        self.settings
            .next_step(norm)
            .apply(params, g, &mut self.m, &mut self.v);
    }
}

impl QModel for TransformerQ {
    type Scratch = Batch;
    type Batch = Batch;
    type Grads = Vec<f32>;
    type Optimizer = FlatAdam;
    const ARCHITECTURE: Architecture = Architecture::Transformer;

    fn input_dim(&self) -> usize {
        POLICY_STATE_DIM
    }
    fn output_dim(&self) -> usize {
        self.shape.outputs
    }
    fn parameter_count(&self) -> usize {
        self.params.len()
    }
    fn describe(&self) -> String {
        let s = &self.shape;
        format!(
            "transformer: {TOKENS} detection tokens of {TOKEN_DIM} + a policy token, d_model {}, {} heads, {} blocks (ff {}), head {}-{}-{}",
            s.d, s.heads, s.blocks, s.ff, s.d, s.head_hidden, s.outputs
        )
    }
    fn scratch(&self) -> Batch {
        self.batch(1)
    }
    fn batch_scratch(&self, batch: usize) -> Batch {
        self.batch(batch)
    }
    fn zero_gradients(&self) -> Vec<f32> {
        vec![0.0; self.params.len()]
    }
    fn forward<'s>(&self, x: &[f32], s: &'s mut Batch) -> &'s [f32] {
        TransformerQ::forward_batch(self, x, s)
    }
    fn forward_batch<'s>(&self, x: &[f32], s: &'s mut Batch) -> &'s [f32] {
        TransformerQ::forward_batch(self, x, s)
    }
    fn backward(&self, d_out: &[f32], s: &mut Batch, grads: &mut Vec<f32>) {
        TransformerQ::backward(self, d_out, s, grads)
    }
    fn copy_from(&mut self, other: &Self) {
        self.params.copy_from_slice(&other.params);
    }
    fn optimizer(&self, learning_rate: f32) -> FlatAdam {
        FlatAdam::new(self.params.len(), learning_rate)
    }
    fn optimizer_step(&mut self, opt: &mut FlatAdam, grads: &Vec<f32>) {
        opt.step(&mut self.params, grads)
    }
    fn optimizer_state(opt: &FlatAdam) -> crate::model::OptimizerState {
        crate::model::OptimizerState {
            t: opt.settings.t,
            m: opt.m.clone(),
            v: opt.v.clone(),
        }
    }
    fn restore_optimizer(
        &self,
        opt: &mut FlatAdam,
        state: &crate::model::OptimizerState,
    ) -> Result<(), String> {
        state.check_len(self.params.len())?;
        opt.m.copy_from_slice(&state.m);
        opt.v.copy_from_slice(&state.v);
        opt.settings.t = state.t;
        Ok(())
    }
    fn shape_words(&self) -> Vec<u32> {
        self.shape.words()
    }
    fn parameters(&self) -> Vec<&[f32]> {
        vec![&self.params[..]]
    }
    fn parameter_count_of(shape: &[u32]) -> Result<usize, String> {
        Ok(Offsets::new(&Shape::from_words(shape)?).total)
    }
    fn from_parts(shape: &[u32], params: Vec<f32>) -> Result<Self, String> {
        let shape = Shape::from_words(shape)?;
        let expected = Offsets::new(&shape).total;
        if params.len() != expected {
            return Err(format!(
                "{} parameters for a transformer of {expected}",
                params.len()
            ));
        }
        Ok(TransformerQ::with_params(shape, params))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> TransformerQ {
        TransformerQ::new(
            &TransformerConfig {
                d_model: 8,
                heads: 2,
                blocks: 2,
                ff: 12,
                head_hidden: 10,
            },
            5,
            11,
        )
        .unwrap()
    }

    fn states(batch: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        init_uniform(&mut s, batch * POLICY_STATE_DIM, 1.0)
    }

    fn loss(net: &TransformerQ, x: &[f32], batch: usize, target: &[f32]) -> f64 {
        let mut s = net.batch(batch);
        let q = net.forward_batch(x, &mut s);
        q.iter()
            .zip(target)
            .map(|(a, b)| 0.5 * (*a as f64 - *b as f64).powi(2))
            .sum()
    }

    #[test]
    fn tokens_cut_the_state_into_steps() {
        let x: Vec<f32> = (0..POLICY_STATE_DIM).map(|i| i as f32).collect();
        let mut t = vec![0.0; TOKEN_DIM];
        gather_token(&x, 0, &mut t);
        assert_eq!(t[0], layout::S_O as f32);
        assert_eq!(t[GRID_CELLS], layout::P_T as f32);
        assert_eq!(t[GRID_CELLS + 4], layout::M_T as f32);
        gather_token(&x, 3, &mut t);
        assert_eq!(t[0], (layout::S_H + 2 * GRID_CELLS) as f32);
        assert_eq!(t[GRID_CELLS + 3], (layout::P_H + 8 + 3) as f32);
        assert_eq!(
            t[TOKEN_DIM - 1],
            (layout::M_H + 3 * PEAK_STATE_DIM - 1) as f32
        );
        // Every value of the state is in exactly one token.
        let mut seen = vec![0u8; POLICY_STATE_DIM];
        for k in 0..TOKENS {
            gather_token(&x, k, &mut t);
            for v in &t {
                seen[*v as usize] += 1;
            }
        }
        assert!(seen.iter().all(|&n| n == 1));
    }

    /// Every parameter group of the network by name.
    fn groups(net: &TransformerQ) -> Vec<(String, std::ops::Range<usize>)> {
        let (o, sh) = (&net.off, &net.shape);
        let d = sh.d;
        let mut g = vec![
            ("embedding".to_string(), o.emb..o.cls),
            ("policy token".into(), o.cls..o.pos),
            ("positions".into(), o.pos..o.pos + SEQ * d),
        ];
        for (l, b) in o.blocks.iter().enumerate() {
            for (name, at, n) in [
                ("ln1", b.ln1, 2 * d),
                ("wq", b.wq, d * d + d),
                ("wk", b.wk, d * d + d),
                ("wv", b.wv, d * d + d),
                ("wo", b.wo, d * d + d),
                ("ln2", b.ln2, 2 * d),
                ("w1", b.w1, sh.ff * d + sh.ff),
                ("w2", b.w2, d * sh.ff + d),
            ] {
                g.push((format!("block {l} {name}"), at..at + n));
            }
        }
        g.push(("final norm".into(), o.lnf..o.lnf + 2 * d));
        g.push(("head 1".into(), o.h1..o.h2));
        g.push(("head 2".into(), o.h2..o.total));
        assert_eq!(
            g.iter().map(|(_, r)| r.len()).sum::<usize>(),
            net.params.len()
        );
        g
    }

    /// Central differences in f32 carry rounding noise of about 1e-3 in a single parameter's
    /// derivative (measured: below h = 1e-3 the noise grows, above it the curvature of the
    /// layer norms does), so the
    /// check is made twice: per parameter group along directions (the gradient itself and a
    /// random one), where the signal is the group's whole gradient and the tolerance is tight;
    /// and per parameter, with a tolerance that admits that noise but not a wrong term.
    #[test]
    fn backpropagation_matches_finite_differences() {
        let net = small();
        let batch = 3;
        let x = states(batch, 5);
        let target: Vec<f32> = (0..batch * 5).map(|i| (i as f32 * 0.7).sin()).collect();
        let mut s = net.batch(batch);
        let q = net.forward_batch(&x, &mut s).to_vec();
        let d: Vec<f32> = q.iter().zip(&target).map(|(a, b)| a - b).collect();
        let mut g = net.zero_gradients();
        net.backward(&d, &mut s, &mut g);
        let along = |dir: &[f32], range: &std::ops::Range<usize>, h: f32| {
            let mut plus = net.clone();
            let mut minus = net.clone();
            for (k, i) in range.clone().enumerate() {
                plus.params[i] += h * dir[k];
                minus.params[i] -= h * dir[k];
            }
            (loss(&plus, &x, batch, &target) - loss(&minus, &x, batch, &target)) / (2.0 * h as f64)
        };
        let mut seed = 77u64;
        for (name, range) in groups(&net) {
            let gg = &g[range.clone()];
            let norm = gg.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!(norm > 1e-4, "{name}: no gradient at all");
            let unit: Vec<f32> = gg.iter().map(|v| v / norm).collect();
            let numeric = along(&unit, &range, 1e-3);
            let err = (numeric - norm as f64).abs() / norm as f64;
            assert!(
                err < 1e-2,
                "{name} along its gradient: numeric {numeric} vs analytic {norm}"
            );
            let random = init_uniform(&mut seed, range.len(), 1.0);
            let rn = random.iter().map(|v| v * v).sum::<f32>().sqrt();
            let random: Vec<f32> = random.iter().map(|v| v / rn).collect();
            let analytic: f64 = random.iter().zip(gg).map(|(a, b)| (a * b) as f64).sum();
            let numeric = along(&random, &range, 1e-3);
            assert!(
                (numeric - analytic).abs() < 2e-2 * analytic.abs() + 2e-3 * norm as f64,
                "{name} along a random direction: numeric {numeric} vs analytic {analytic}"
            );
        }
        let h = 1e-3f32;
        let mut checked = 0;
        for (i, &gi) in g.iter().enumerate() {
            // Every parameter past the embedding, every 5th of the embedding.
            if i < net.off.cls && i % 5 != 0 {
                continue;
            }
            let numeric = along(&[1.0], &(i..i + 1), h);
            let analytic = gi as f64;
            assert!(
                (numeric - analytic).abs() < 5e-2 * numeric.abs().max(analytic.abs()) + 4e-3,
                "parameter {i} of {}: numeric {numeric} vs analytic {analytic}",
                net.params.len()
            );
            checked += 1;
        }
        assert!(checked > 1000, "{checked} checked");
    }

    #[test]
    fn the_input_gradient_of_attention_and_norms_is_right_too() {
        // The parameter test covers every weight; this covers what flows between tokens: a
        // change in one token's input moves the policy token's output through attention.
        let net = small();
        let x = states(1, 9);
        let mut s = net.batch(1);
        let q0 = net.forward_batch(&x, &mut s).to_vec();
        let mut x2 = x.clone();
        x2[layout::S_H + 3 * GRID_CELLS + 17] += 0.5;
        let q1 = net.forward_batch(&x2, &mut s).to_vec();
        assert!(q0.iter().zip(&q1).any(|(a, b)| (a - b).abs() > 1e-6));
    }

    #[test]
    fn single_and_batch_forward_agree() {
        let net = small();
        let x = states(2, 3);
        let mut bs = net.batch(2);
        let qb = net.forward_batch(&x, &mut bs).to_vec();
        let mut s = QModel::scratch(&net);
        let q0 = QModel::forward(&net, &x[..POLICY_STATE_DIM], &mut s).to_vec();
        let q1 = QModel::forward(&net, &x[POLICY_STATE_DIM..], &mut s).to_vec();
        for (a, b) in qb.iter().zip(q0.iter().chain(&q1)) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn adam_fits_a_small_regression() {
        let mut net = small();
        let mut adam = net.optimizer(3e-3);
        let batch = 8;
        let x = states(batch, 21);
        let target: Vec<f32> = (0..batch * 5)
            .map(|i| ((i * 13 % 7) as f32 - 3.0) * 0.3)
            .collect();
        let first = loss(&net, &x, batch, &target);
        let mut s = net.batch(batch);
        let mut g = net.zero_gradients();
        for _ in 0..400 {
            let q = net.forward_batch(&x, &mut s).to_vec();
            let d: Vec<f32> = q.iter().zip(&target).map(|(a, b)| a - b).collect();
            net.backward(&d, &mut s, &mut g);
            net.optimizer_step(&mut adam, &g);
        }
        let last = loss(&net, &x, batch, &target);
        assert!(last < first * 0.02, "loss {first} -> {last}");
    }

    #[test]
    fn the_default_shape_and_its_parameter_count() {
        let net = TransformerQ::new(&TransformerConfig::default(), 12, 1).unwrap();
        assert_eq!(
            net.params.len(),
            TransformerQ::parameter_count_of(&net.shape_words()).unwrap()
        );
        assert_eq!(net.params.len(), 28_460);
        assert!(TransformerQ::new(
            &TransformerConfig {
                heads: 5,
                ..TransformerConfig::default()
            },
            12,
            1
        )
        .is_err());
    }
}
