//! What the DQN trains (`dqn::Learner`) and a weights file holds: a Q-network mapping the
//! normalised state to the 12 action values, with a batch forward and backward pass and its
//! own optimiser. Two architectures implement it: the MLP of the CEL and EL(EA+SI) agents
//! (`qnet::QNetwork`) and EL(SI)'s transformer (`transformer::TransformerQ`).

use serde::{Deserialize, Serialize};

/// The architectures a weights file can name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    /// The multilayer perceptron (`qnet::QNetwork`).
    #[default]
    Mlp,
    /// EL(SI)'s transformer over detection tokens (`transformer::TransformerQ`).
    Transformer,
}

impl Architecture {
    pub const ALL: [Architecture; 2] = [Architecture::Mlp, Architecture::Transformer];

    /// The name in weights files, configurations and messages.
    pub fn name(self) -> &'static str {
        match self {
            Architecture::Mlp => "mlp",
            Architecture::Transformer => "transformer",
        }
    }

    pub fn from_name(name: &str) -> Option<Architecture> {
        Self::ALL.into_iter().find(|a| a.name() == name)
    }
}

impl std::fmt::Display for Architecture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What Adam has accumulated: the update count and the first and second moments, flat, in
/// the parameters' file order.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimizerState {
    pub t: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl OptimizerState {
    /// Whether both moments have `n` entries; the error says what they have.
    pub fn check_len(&self, n: usize) -> Result<(), String> {
        if self.m.len() != n || self.v.len() != n {
            return Err(format!(
                "optimiser moments of {} and {} entries for a network of {n} parameters",
                self.m.len(),
                self.v.len()
            ));
        }
        Ok(())
    }
}

/// A Q-network the DQN trains and a weights file stores.
pub trait QModel: Clone {
    /// Buffers of a single-state forward pass.
    type Scratch;
    /// Buffers of a batch forward and backward pass.
    type Batch;
    /// Gradients of every parameter.
    type Grads;
    /// Optimiser state (Adam with gradient-norm clipping).
    type Optimizer;

    /// The architecture's name in weights files.
    const ARCHITECTURE: Architecture;

    fn input_dim(&self) -> usize;
    fn output_dim(&self) -> usize;
    fn parameter_count(&self) -> usize;
    /// The shape, for logs.
    fn describe(&self) -> String;

    fn scratch(&self) -> Self::Scratch;
    fn batch_scratch(&self, batch: usize) -> Self::Batch;
    fn zero_gradients(&self) -> Self::Grads;
    /// Q-values of one state; allocation-free.
    fn forward<'s>(&self, x: &[f32], s: &'s mut Self::Scratch) -> &'s [f32];
    /// Q-values of a batch (row-major), keeping what `backward` needs.
    fn forward_batch<'s>(&self, x: &[f32], s: &'s mut Self::Batch) -> &'s [f32];
    /// The loss gradient w.r.t. every parameter from its gradient w.r.t. the Q-values of the
    /// last `forward_batch` (`grads` is overwritten).
    fn backward(&self, d_out: &[f32], s: &mut Self::Batch, grads: &mut Self::Grads);
    /// Copies every parameter from `other` (same shape).
    fn copy_from(&mut self, other: &Self);
    fn optimizer(&self, learning_rate: f32) -> Self::Optimizer;
    fn optimizer_step(&mut self, opt: &mut Self::Optimizer, grads: &Self::Grads);
    /// The optimiser's state, for a training checkpoint: its update count and its two
    /// moments, each in the parameters' file order.
    fn optimizer_state(opt: &Self::Optimizer) -> OptimizerState;
    /// Sets the optimiser's update count and moments from a checkpoint (its learning rate and
    /// other settings stay as configured), or says why they do not fit this network.
    fn restore_optimizer(
        &self,
        opt: &mut Self::Optimizer,
        state: &OptimizerState,
    ) -> Result<(), String>;

    /// The shape words a weights file stores (the input dimension first).
    fn shape_words(&self) -> Vec<u32>;
    /// Every parameter in file order.
    fn parameters(&self) -> Vec<&[f32]>;
    /// Parameters a network of this shape has, or why the shape is not one of this
    /// architecture's.
    fn parameter_count_of(shape: &[u32]) -> Result<usize, String>;
    /// The network of a checked shape with these parameters (in file order), or why the
    /// shape is not one of this architecture's.
    fn from_parts(shape: &[u32], params: Vec<f32>) -> Result<Self, String>;
}

impl QModel for crate::qnet::QNetwork {
    type Scratch = crate::qnet::Scratch;
    type Batch = crate::qnet::BatchScratch;
    type Grads = crate::qnet::Gradients;
    type Optimizer = crate::qnet::Adam;
    const ARCHITECTURE: Architecture = Architecture::Mlp;

    fn input_dim(&self) -> usize {
        crate::qnet::QNetwork::input_dim(self)
    }
    fn output_dim(&self) -> usize {
        crate::qnet::QNetwork::output_dim(self)
    }
    fn parameter_count(&self) -> usize {
        crate::qnet::QNetwork::parameter_count(self)
    }
    fn describe(&self) -> String {
        format!("mlp {:?}", self.widths())
    }
    fn scratch(&self) -> Self::Scratch {
        crate::qnet::QNetwork::scratch(self)
    }
    fn batch_scratch(&self, batch: usize) -> Self::Batch {
        crate::qnet::QNetwork::batch_scratch(self, batch)
    }
    fn zero_gradients(&self) -> Self::Grads {
        crate::qnet::QNetwork::zero_gradients(self)
    }
    fn forward<'s>(&self, x: &[f32], s: &'s mut Self::Scratch) -> &'s [f32] {
        crate::qnet::QNetwork::forward(self, x, s)
    }
    fn forward_batch<'s>(&self, x: &[f32], s: &'s mut Self::Batch) -> &'s [f32] {
        crate::qnet::QNetwork::forward_batch(self, x, s)
    }
    fn backward(&self, d_out: &[f32], s: &mut Self::Batch, grads: &mut Self::Grads) {
        crate::qnet::QNetwork::backward(self, d_out, s, grads)
    }
    fn copy_from(&mut self, other: &Self) {
        crate::qnet::QNetwork::copy_from(self, other)
    }
    fn optimizer(&self, learning_rate: f32) -> Self::Optimizer {
        crate::qnet::Adam::new(self, learning_rate)
    }
    fn optimizer_step(&mut self, opt: &mut Self::Optimizer, grads: &Self::Grads) {
        opt.step(self, grads)
    }
    fn optimizer_state(opt: &Self::Optimizer) -> OptimizerState {
        let flat = |g: &crate::qnet::Gradients| -> Vec<f32> {
            g.w.iter()
                .zip(&g.b)
                .flat_map(|(w, b)| w.iter().chain(b.iter()).copied())
                .collect()
        };
        OptimizerState {
            t: opt.settings.t,
            m: flat(&opt.m),
            v: flat(&opt.v),
        }
    }
    fn restore_optimizer(
        &self,
        opt: &mut Self::Optimizer,
        state: &OptimizerState,
    ) -> Result<(), String> {
        state.check_len(self.parameter_count())?;
        let fill = |g: &mut crate::qnet::Gradients, flat: &[f32]| {
            let mut at = 0;
            for (w, b) in g.w.iter_mut().zip(g.b.iter_mut()) {
                for part in [w, b] {
                    let n = part.len();
                    part.copy_from_slice(&flat[at..at + n]);
                    at += n;
                }
            }
        };
        fill(&mut opt.m, &state.m);
        fill(&mut opt.v, &state.v);
        opt.settings.t = state.t;
        Ok(())
    }

    fn shape_words(&self) -> Vec<u32> {
        self.widths().iter().map(|&w| w as u32).collect()
    }
    fn parameters(&self) -> Vec<&[f32]> {
        self.layers
            .iter()
            .flat_map(|l| [&l.w[..], &l.b[..]])
            .collect()
    }
    fn parameter_count_of(widths: &[u32]) -> Result<usize, String> {
        if widths.len() < 2 || widths.len() > 17 || widths.iter().any(|&w| w == 0 || w > 1 << 16) {
            return Err(format!("implausible mlp widths {widths:?}"));
        }
        Ok(widths
            .windows(2)
            .map(|w| (w[0] as usize + 1) * w[1] as usize)
            .sum())
    }
    fn from_parts(widths: &[u32], params: Vec<f32>) -> Result<Self, String> {
        let mut floats = params.into_iter();
        let layers = widths
            .windows(2)
            .map(|w| {
                let (i, o) = (w[0] as usize, w[1] as usize);
                crate::qnet::Layer {
                    inputs: i,
                    outputs: o,
                    w: floats.by_ref().take(i * o).collect(),
                    b: floats.by_ref().take(o).collect(),
                }
            })
            .collect();
        Ok(crate::qnet::QNetwork { layers })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn architecture_names_round_trip() {
        for a in Architecture::ALL {
            assert_eq!(Architecture::from_name(a.name()), Some(a));
        }
        assert_eq!(Architecture::from_name("cnn"), None);
    }
}
