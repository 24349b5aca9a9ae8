//! The policy stage: the paper's policy network (a DQN over 12 discrete actions) and its
//! training with the categorical objective's data rule. No transport code here.

pub mod checkpoint;
pub mod dqn;
pub mod features;
pub mod loop_breaker;
pub mod model;
pub mod nbv;
pub mod qnet;
pub mod tracker;
pub mod transformer;
pub mod weights;

use serde::{Deserialize, Serialize};
use shared_types::{action_source, mode, rule, Decision, NO_ACTION};
use std::path::PathBuf;

/// The action a decision imposes, with who chose it, when the policy's own controller must
/// not act: cognition's hold (`rule::HOLD`: the UAV holds) or the action of the rule in force
/// (anomaly mode). `None`: the policy decides (normal mode, or an anomaly no rule handles).
pub fn imposed_action(d: &Decision) -> Option<(u8, u8)> {
    if d.rule == rule::HOLD {
        Some((NO_ACTION, action_source::HOLD))
    } else if d.mode != mode::NORMAL && d.rule_action != NO_ACTION {
        let source = if d.rule == rule::RULE_TWO {
            action_source::RULE_TWO
        } else {
            action_source::RULE_ONE
        };
        Some((d.rule_action, source))
    } else {
        None
    }
}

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
    /// The paper's next-best-view baseline (`nbv::NextBestView`): no weights; eval mode only.
    Nbv,
}

/// The policy stage's `[stage]` configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    pub mode: Mode,
    /// What acts in normal states: "network" (default), "tracker" or "nbv".
    pub controller: Controller,
    pub tracker: tracker::TrackerConfig,
    pub nbv: nbv::NbvConfig,
    /// Weights file; in train mode the starting point (absent: fresh network).
    pub weights: Option<PathBuf>,
    /// The Q-network's architecture: "mlp" (default: the CEL and EL(EA+SI) policy network) or
    /// "transformer" (EL(SI)). A weights file names its own; one of another architecture is
    /// refused.
    pub architecture: model::Architecture,
    /// Hidden layer widths of a fresh MLP.
    pub hidden: Vec<usize>,
    /// The shape of a fresh transformer.
    pub transformer: transformer::TransformerConfig,
    /// Train mode: where the curve (training.csv), checkpoints and final weights go.
    pub out_dir: Option<PathBuf>,
    /// Train mode: write a checkpoint every this many episodes (the weights,
    /// `policy-latest.celq`, and the whole training state, `trainer-latest.celt`).
    pub checkpoint_every: u32,
    /// Train mode: the number of this run's first episode in training.csv. A run that goes on
    /// from a checkpoint (`cel train --continue`) sets it to the episodes already done.
    pub first_episode: u32,
    /// Eval mode: after this many of the network's steps in a row each undoing the one before
    /// (turn left, turn right, ...), the action that would undo the last one again is refused
    /// and the next best taken (`loop_breaker.rs`; docs/policy.md, "Breaking two-step
    /// loops"). Default 0: off, purely greedy.
    pub break_loops_after: u32,
    pub train: dqn::TrainConfig,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            mode: Mode::Eval,
            controller: Controller::Network,
            tracker: tracker::TrackerConfig::default(),
            nbv: nbv::NbvConfig::default(),
            weights: None,
            architecture: model::Architecture::Mlp,
            hidden: vec![128, 64],
            transformer: transformer::TransformerConfig::default(),
            out_dir: None,
            checkpoint_every: 20,
            first_episode: 0,
            break_loops_after: 0,
            train: dqn::TrainConfig::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::Message;

    #[test]
    fn a_hold_from_cognition_holds_and_a_rule_action_is_passed_on_with_its_rule() {
        let mut d = Decision::zeroed();
        d.mode = mode::NORMAL;
        d.rule_action = NO_ACTION;
        assert_eq!(imposed_action(&d), None, "normal mode: the policy decides");
        d.mode = mode::ANOMALY;
        assert_eq!(imposed_action(&d), None, "an anomaly no rule handles");
        d.rule = rule::RULE_TWO;
        d.rule_action = 4;
        assert_eq!(imposed_action(&d), Some((4, action_source::RULE_TWO)));
        d.rule = rule::RULE_ONE;
        assert_eq!(imposed_action(&d), Some((4, action_source::RULE_ONE)));
        d.rule = rule::HOLD;
        d.rule_action = NO_ACTION;
        assert_eq!(imposed_action(&d), Some((NO_ACTION, action_source::HOLD)));
    }
}
