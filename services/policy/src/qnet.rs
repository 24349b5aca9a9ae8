//! The Q-network: a multilayer perceptron with ReLU hidden layers and one linear output per
//! action (paper, Results, "The training process of CEL": the policy network maps the state
//! s_t to the values of the 12 actions). Written here on faer's matrix product, with its own
//! backpropagation (checked against finite differences in the tests) and Adam.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// One dense layer: `out = W x + b`, W row-major (outputs x inputs).
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    pub inputs: usize,
    pub outputs: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

/// The network: layers, ReLU between them, none after the last.
#[derive(Debug, Clone, PartialEq)]
pub struct QNetwork {
    pub layers: Vec<Layer>,
}

/// Preallocated buffers for single-state inference (no allocation per call).
#[derive(Debug, Clone)]
pub struct Scratch {
    acts: Vec<Vec<f32>>,
}

/// Gradients of every parameter, shaped like the network.
#[derive(Debug, Clone)]
pub struct Gradients {
    pub w: Vec<Vec<f32>>,
    pub b: Vec<Vec<f32>>,
}

/// Buffers for a batch forward and backward pass.
#[derive(Debug, Clone)]
pub struct BatchScratch {
    batch: usize,
    /// Activations per layer (input first), row-major batch x width.
    acts: Vec<Vec<f32>>,
    /// Gradient w.r.t. each layer's output.
    deltas: Vec<Vec<f32>>,
}

/// Deterministic parameter initialisation (He-uniform from a SplitMix64 stream).
pub(crate) fn init_uniform(seed: &mut u64, n: usize, limit: f32) -> Vec<f32> {
    (0..n)
        .map(|_| {
            *seed = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = *seed;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            let u = (z >> 40) as f32 / (1u64 << 24) as f32;
            (2.0 * u - 1.0) * limit
        })
        .collect()
}

impl QNetwork {
    /// A network with the given layer widths (input first, outputs last).
    pub fn new(widths: &[usize], seed: u64) -> QNetwork {
        let mut s = seed;
        let layers = widths
            .windows(2)
            .map(|w| {
                let limit = (6.0 / w[0] as f32).sqrt();
                Layer {
                    inputs: w[0],
                    outputs: w[1],
                    w: init_uniform(&mut s, w[0] * w[1], limit),
                    b: vec![0.0; w[1]],
                }
            })
            .collect();
        QNetwork { layers }
    }

    pub fn input_dim(&self) -> usize {
        self.layers.first().map(|l| l.inputs).unwrap_or(0)
    }
    pub fn output_dim(&self) -> usize {
        self.layers.last().map(|l| l.outputs).unwrap_or(0)
    }
    pub fn widths(&self) -> Vec<usize> {
        let mut v: Vec<usize> = self.layers.iter().map(|l| l.inputs).collect();
        v.push(self.output_dim());
        v
    }
    pub fn parameter_count(&self) -> usize {
        self.layers.iter().map(|l| l.w.len() + l.b.len()).sum()
    }

    pub fn scratch(&self) -> Scratch {
        Scratch {
            acts: self.layers.iter().map(|l| vec![0.0; l.outputs]).collect(),
        }
    }

    pub fn batch_scratch(&self, batch: usize) -> BatchScratch {
        let mut acts = vec![vec![0.0; batch * self.input_dim()]];
        acts.extend(self.layers.iter().map(|l| vec![0.0; batch * l.outputs]));
        BatchScratch {
            batch,
            deltas: self
                .layers
                .iter()
                .map(|l| vec![0.0; batch * l.outputs])
                .collect(),
            acts,
        }
    }

    pub fn zero_gradients(&self) -> Gradients {
        Gradients {
            w: self.layers.iter().map(|l| vec![0.0; l.w.len()]).collect(),
            b: self.layers.iter().map(|l| vec![0.0; l.b.len()]).collect(),
        }
    }

    /// Q-values of one state into `q`; allocation-free. `x` has `input_dim()` values.
    pub fn forward<'s>(&self, x: &[f32], scratch: &'s mut Scratch) -> &'s [f32] {
        let n = self.layers.len();
        for i in 0..n {
            let layer = &self.layers[i];
            let (before, rest) = scratch.acts.split_at_mut(i);
            let input: &[f32] = if i == 0 { x } else { &before[i - 1] };
            let out = &mut rest[0];
            for (o, (row, b)) in out
                .iter_mut()
                .zip(layer.w.chunks_exact(layer.inputs).zip(&layer.b))
            {
                let acc = *b + dot(row, input);
                *o = if i + 1 < n { acc.max(0.0) } else { acc };
            }
        }
        &scratch.acts[n - 1]
    }

    /// Batch forward pass: `x` is batch x input_dim row-major; returns the Q-values (batch x
    /// outputs) and keeps the activations for `backward`.
    pub fn forward_batch<'s>(&self, x: &[f32], s: &'s mut BatchScratch) -> &'s [f32] {
        let batch = s.batch;
        s.acts[0][..batch * self.input_dim()].copy_from_slice(&x[..batch * self.input_dim()]);
        let n = self.layers.len();
        for (i, layer) in self.layers.iter().enumerate() {
            let (inp, out) = s.acts.split_at_mut(i + 1);
            let input = MatRef::from_row_major_slice(&inp[i][..], batch, layer.inputs);
            let w = MatRef::from_row_major_slice(&layer.w[..], layer.outputs, layer.inputs);
            let z = MatMut::from_row_major_slice_mut(&mut out[0][..], batch, layer.outputs);
            matmul(z, Accum::Replace, input, w.transpose(), 1.0f32, Par::Seq);
            for row in out[0].chunks_exact_mut(layer.outputs) {
                for (v, b) in row.iter_mut().zip(&layer.b) {
                    *v += b;
                    if i + 1 < n {
                        *v = v.max(0.0);
                    }
                }
            }
        }
        &s.acts[n]
    }

    /// Backpropagates `d_out` (batch x outputs, the loss gradient w.r.t. the Q-values of the
    /// last `forward_batch`) into `grads` (overwritten).
    pub fn backward(&self, d_out: &[f32], s: &mut BatchScratch, grads: &mut Gradients) {
        let batch = s.batch;
        let n = self.layers.len();
        s.deltas[n - 1][..batch * self.output_dim()]
            .copy_from_slice(&d_out[..batch * self.output_dim()]);
        for i in (0..n).rev() {
            let layer = &self.layers[i];
            // ReLU: the delta only flows where the layer's output was positive.
            if i + 1 < n {
                for (d, a) in s.deltas[i].iter_mut().zip(&s.acts[i + 1]) {
                    if *a <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
            let delta = MatRef::from_row_major_slice(&s.deltas[i][..], batch, layer.outputs);
            let input = MatRef::from_row_major_slice(&s.acts[i][..], batch, layer.inputs);
            // dW = delta^T x input
            let dw =
                MatMut::from_row_major_slice_mut(&mut grads.w[i][..], layer.outputs, layer.inputs);
            matmul(
                dw,
                Accum::Replace,
                delta.transpose(),
                input,
                1.0f32,
                Par::Seq,
            );
            for (k, db) in grads.b[i].iter_mut().enumerate() {
                *db = (0..batch).map(|r| s.deltas[i][r * layer.outputs + k]).sum();
            }
            if i > 0 {
                let (lower, upper) = s.deltas.split_at_mut(i);
                let delta = MatRef::from_row_major_slice(&upper[0][..], batch, layer.outputs);
                let w = MatRef::from_row_major_slice(&layer.w[..], layer.outputs, layer.inputs);
                let dx =
                    MatMut::from_row_major_slice_mut(&mut lower[i - 1][..], batch, layer.inputs);
                matmul(dx, Accum::Replace, delta, w, 1.0f32, Par::Seq);
            }
        }
    }

    /// Copies every parameter from `other` (same shape).
    pub fn copy_from(&mut self, other: &QNetwork) {
        for (a, b) in self.layers.iter_mut().zip(&other.layers) {
            a.w.copy_from_slice(&b.w);
            a.b.copy_from_slice(&b.b);
        }
    }
}

/// Dot product with eight independent partial sums, so the compiler can keep them in SIMD
/// lanes (a single running sum forces a sequential order on floating-point additions).
#[inline]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, ra) = a.as_chunks::<8>();
    let (cb, rb) = b.as_chunks::<8>();
    for (x, y) in ca.iter().zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut sum: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        sum += x * y;
    }
    sum
}

/// Adam's settings (Kingma & Ba) with gradient-norm clipping, and the number of updates
/// made. Both networks' optimisers (`Adam`, `transformer::FlatAdam`) count their steps in it.
#[derive(Debug, Clone)]
pub struct AdamSettings {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub clip_norm: f32,
    pub t: u64,
}

impl AdamSettings {
    /// Learning rate `lr`, beta1 0.9, beta2 0.999, eps 1e-8, gradients clipped to norm 10;
    /// no update made yet.
    pub fn new(lr: f32) -> AdamSettings {
        AdamSettings {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            clip_norm: 10.0,
            t: 0,
        }
    }

    /// Counts one more update and returns its constants for a gradient of norm `norm`
    /// (scaled down to `clip_norm` when it is longer).
    pub(crate) fn next_step(&mut self, norm: f32) -> AdamStep {
        let scale = if norm > self.clip_norm {
            self.clip_norm / norm
        } else {
            1.0
        };
        self.t += 1;
        AdamStep::new((self.lr, self.beta1, self.beta2, self.eps), self.t, scale)
    }
}

/// Adam (Kingma & Ba) with gradient-norm clipping.
#[derive(Debug, Clone)]
pub struct Adam {
    pub settings: AdamSettings,
    pub m: Gradients,
    pub v: Gradients,
}

impl Adam {
    pub fn new(net: &QNetwork, lr: f32) -> Adam {
        Adam {
            settings: AdamSettings::new(lr),
            m: net.zero_gradients(),
            v: net.zero_gradients(),
        }
    }

    /// One update of `net` with `g`.
    pub fn step(&mut self, net: &mut QNetwork, g: &Gradients) {
        let norm =
            g.w.iter()
                .chain(g.b.iter())
                .flat_map(|v| v.iter())
                .map(|x| x * x)
                .sum::<f32>()
                .sqrt();
        let k = self.settings.next_step(norm);
        for (i, layer) in net.layers.iter_mut().enumerate() {
            k.apply(&mut layer.w, &g.w[i], &mut self.m.w[i], &mut self.v.w[i]);
            k.apply(&mut layer.b, &g.b[i], &mut self.m.b[i], &mut self.v.b[i]);
        }
    }
}

/// One Adam update's constants: the gradient's clipping scale and the bias corrections of
/// step `t`. Both networks' optimisers (`Adam`, `transformer::FlatAdam`) update through it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AdamStep {
    scale: f32,
    bc1: f32,
    bc2: f32,
    b1: f32,
    b2: f32,
    lr: f32,
    eps: f32,
}

impl AdamStep {
    /// `(lr, beta1, beta2, eps)` at step `t` (counted from 1), the gradient scaled by `scale`.
    pub(crate) fn new((lr, b1, b2, eps): (f32, f32, f32, f32), t: u64, scale: f32) -> AdamStep {
        AdamStep {
            scale,
            bc1: 1.0 - b1.powi(t as i32),
            bc2: 1.0 - b2.powi(t as i32),
            b1,
            b2,
            lr,
            eps,
        }
    }

    /// Updates the parameters `p` and the moments `m`, `v` from the gradient `g`.
    pub(crate) fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let AdamStep {
            scale,
            bc1,
            bc2,
            b1,
            b2,
            lr,
            eps,
        } = *self;
        for i in 0..p.len() {
            let gi = g[i] * scale;
            m[i] = b1 * m[i] + (1.0 - b1) * gi;
            v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
            p[i] -= lr * (m[i] / bc1) / ((v[i] / bc2).sqrt() + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn loss(net: &QNetwork, x: &[f32], batch: usize, target: &[f32]) -> f32 {
        let mut s = net.batch_scratch(batch);
        let q = net.forward_batch(x, &mut s);
        q.iter()
            .zip(target)
            .map(|(a, b)| 0.5 * (a - b).powi(2))
            .sum()
    }

    #[test]
    fn backpropagation_matches_finite_differences() {
        let net = QNetwork::new(&[7, 5, 4, 3], 42);
        let batch = 3;
        let x: Vec<f32> = (0..batch * 7)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 4.0)
            .collect();
        let target: Vec<f32> = (0..batch * 3).map(|i| (i as f32 * 0.3).sin()).collect();
        let mut s = net.batch_scratch(batch);
        let q = net.forward_batch(&x, &mut s).to_vec();
        let d: Vec<f32> = q.iter().zip(&target).map(|(a, b)| a - b).collect();
        let mut g = net.zero_gradients();
        net.backward(&d, &mut s, &mut g);
        let h = 1e-2f32;
        let mut checked = 0;
        for li in 0..net.layers.len() {
            for pi in (0..net.layers[li].w.len()).step_by(3) {
                let mut plus = net.clone();
                plus.layers[li].w[pi] += h;
                let mut minus = net.clone();
                minus.layers[li].w[pi] -= h;
                let numeric = (loss(&plus, &x, batch, &target) - loss(&minus, &x, batch, &target))
                    / (2.0 * h);
                let analytic = g.w[li][pi];
                assert!(
                    (numeric - analytic).abs() < 2e-2 * (1.0 + numeric.abs()),
                    "layer {li} w[{pi}]: {numeric} vs {analytic}"
                );
                checked += 1;
            }
            for pi in 0..net.layers[li].b.len() {
                let mut plus = net.clone();
                plus.layers[li].b[pi] += h;
                let mut minus = net.clone();
                minus.layers[li].b[pi] -= h;
                let numeric = (loss(&plus, &x, batch, &target) - loss(&minus, &x, batch, &target))
                    / (2.0 * h);
                assert!(
                    (numeric - g.b[li][pi]).abs() < 2e-2 * (1.0 + numeric.abs()),
                    "layer {li} b[{pi}]"
                );
                checked += 1;
            }
        }
        assert!(checked > 30);
    }

    #[test]
    fn single_and_batch_forward_agree() {
        let net = QNetwork::new(&[6, 8, 3], 1);
        let x: Vec<f32> = (0..12).map(|i| i as f32 * 0.1 - 0.5).collect();
        let mut bs = net.batch_scratch(2);
        let qb = net.forward_batch(&x, &mut bs).to_vec();
        let mut s = net.scratch();
        let q0 = net.forward(&x[..6], &mut s).to_vec();
        let q1 = net.forward(&x[6..], &mut s).to_vec();
        for (a, b) in qb.iter().zip(q0.iter().chain(&q1)) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn adam_fits_a_small_regression() {
        let mut net = QNetwork::new(&[2, 16, 1], 3);
        let mut adam = Adam::new(&net, 1e-2);
        let xs: Vec<f32> = (0..32)
            .flat_map(|i| {
                let a = i as f32 / 16.0 - 1.0;
                [a, -a * 0.5]
            })
            .collect();
        let ys: Vec<f32> = xs.chunks(2).map(|p| 2.0 * p[0] - p[1] + 0.5).collect();
        let first = loss(&net, &xs, 32, &ys);
        let mut s = net.batch_scratch(32);
        let mut g = net.zero_gradients();
        for _ in 0..300 {
            let q = net.forward_batch(&xs, &mut s).to_vec();
            let d: Vec<f32> = q.iter().zip(&ys).map(|(a, b)| a - b).collect();
            net.backward(&d, &mut s, &mut g);
            adam.step(&mut net, &g);
        }
        let last = loss(&net, &xs, 32, &ys);
        assert!(last < first * 0.01, "loss {first} -> {last}");
    }
}
