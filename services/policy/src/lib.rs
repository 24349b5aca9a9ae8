//! The policy stage: the paper's policy network (a DQN over 12 discrete actions) and its
//! training with the categorical objective's data rule. No transport code here.

pub mod dqn;
pub mod features;
pub mod qnet;
pub mod tracker;
pub mod weights;

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Evaluation or training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Greedy network actions in normal states, rule actions otherwise.
    #[default]
    Eval,
    /// Epsilon-greedy, learning online from the rewards on `truth`.
    Train,
}

/// What acts in normal states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Controller {
    /// The Q-network (the paper's policy).
    #[default]
    Network,
    /// The learning-free map-steered reference agent (`tracker::MapTracker`): no weights;
    /// eval mode only.
    Tracker,
}

/// The policy stage's `[stage]` configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    pub mode: Mode,
    /// What acts in normal states: "network" (default) or "tracker".
    pub controller: Controller,
    pub tracker: tracker::TrackerConfig,
    /// Weights file; in train mode the starting point (absent: fresh network).
    pub weights: Option<PathBuf>,
    /// Hidden layer widths of a fresh network.
    pub hidden: Vec<usize>,
    /// Train mode: where the curve (training.csv), checkpoints and final weights go.
    pub out_dir: Option<PathBuf>,
    /// Train mode: write a checkpoint every this many episodes.
    pub checkpoint_every: u32,
    pub train: dqn::TrainConfig,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            mode: Mode::Eval,
            controller: Controller::Network,
            tracker: tracker::TrackerConfig::default(),
            weights: None,
            hidden: vec![128, 64],
            out_dir: None,
            checkpoint_every: 20,
            train: dqn::TrainConfig::default(),
        }
    }
}
