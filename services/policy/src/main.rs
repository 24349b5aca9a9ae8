//! The policy stage: takes `decision`, publishes `action`. When C_t = 0 it takes the network's
//! action (greedy in evaluation, epsilon-greedy in training), otherwise it passes the rule
//! action on, stamping the action's source. In train mode it also reads the rewards on
//! `truth` and learns online (DQN with the COF's replay rule).

use cel_policy::dqn::{argmax, Learner};
use cel_policy::features::normalise_state;
use cel_policy::nbv::NextBestView;
use cel_policy::qnet::QNetwork;
use cel_policy::tracker::MapTracker;
use cel_policy::{imposed_action, weights, Controller, Mode, PolicyConfig};
use cel_stage::{exit_with, CommonArgs, Flow, Stage, StageError, Wake};
use clap::Parser;
use shared_types::ring::Ring;
use shared_types::*;
use std::io::Write;

#[derive(Parser)]
#[command(about = "CEL policy stage: the Q-network and its training")]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
}

/// The checkpoint a training policy writes every `checkpoint_every` episodes.
const LATEST_CHECKPOINT: &str = "policy-latest.celq";

fn main() {
    let args = Args::parse();
    exit_with(run(&args));
}

fn run(args: &Args) -> Result<cel_stage::StopReason, StageError> {
    let stage = Stage::start(StageId::Policy, "policy", &args.common)?;
    let mut cfg: PolicyConfig = stage.config_section("stage")?;
    let run = stage.run_section();
    // Relative paths in the pipeline file are relative to the pipeline file.
    if let (Some(w), Some(dir)) = (&cfg.weights, &run.pipeline_dir) {
        if w.is_relative() {
            cfg.weights = Some(dir.join(w));
        }
    }
    if cfg.controller != Controller::Network {
        let (name, mut agent): (&str, Box<dyn LearningFree>) = match cfg.controller {
            Controller::Nbv => ("nbv", Box::new(NextBestView::new(cfg.nbv.clone()))),
            _ => ("tracker", Box::new(MapTracker::new(cfg.tracker.clone()))),
        };
        if cfg.mode == Mode::Train {
            return Err(StageError::Usage(format!(
                "the {name} controller learns nothing: it runs in eval mode only"
            )));
        }
        cel_stage::info!("controller: {name} (no network)");
        return run_learning_free(&stage, agent.as_mut());
    }
    // A training policy restarted by the supervisor (a crash, a fault) resumes from its last
    // checkpoint instead of its starting weights, so the run keeps what it learned up to
    // there (docs/faults.md). The replay buffer starts empty again.
    if cfg.mode == Mode::Train {
        if let Some(latest) = cfg
            .out_dir
            .as_ref()
            .map(|d| d.join(LATEST_CHECKPOINT))
            .filter(|p| p.exists())
        {
            cel_stage::info!("resuming from the checkpoint {}", latest.display());
            cfg.weights = Some(latest);
        }
    }
    let net = match &cfg.weights {
        Some(path) => {
            weights::load(path, POLICY_STATE_DIM).map_err(|e| StageError::Usage(e.to_string()))?
        }
        None if cfg.mode == Mode::Train => {
            let mut widths = vec![POLICY_STATE_DIM];
            widths.extend(&cfg.hidden);
            widths.push(NUM_ACTIONS);
            QNetwork::new(&widths, cfg.train.seed)
        }
        None => {
            return Err(StageError::Usage(
                "no weights: set `weights = \"...\"` in the policy's [stages.policy.config]".into(),
            ))
        }
    };
    if net.output_dim() != NUM_ACTIONS {
        return Err(StageError::Usage(format!(
            "the network has {} outputs, the contract has {NUM_ACTIONS} actions",
            net.output_dim()
        )));
    }
    cel_stage::info!(
        "network {:?} ({} parameters), mode {:?}",
        net.widths(),
        net.parameter_count(),
        cfg.mode
    );
    let decisions = stage.input::<Decision>()?;
    let actions = stage.output::<Action>()?;
    match cfg.mode {
        Mode::Eval => {
            let mut scratch = net.scratch();
            let mut input = Box::new([0.0f32; POLICY_STATE_DIM]);
            stage.run(&[&decisions], None, |wake| {
                if wake != Wake::Input(0) {
                    return Ok(Flow::Continue);
                }
                if let Some(d) = decisions.take_latest()? {
                    stage.note_run(d.header.run_id);
                    let (action, source, q_value) = match imposed_action(&d) {
                        Some((action, source)) => (action, source, 0.0),
                        None => {
                            normalise_state(&d.policy_state, &mut input);
                            let (best, q) = argmax(net.forward(&input[..], &mut scratch));
                            (best as u8, action_source::POLICY, q)
                        }
                    };
                    actions.publish_derived(&d, |a| {
                        a.action = action;
                        a.source = source;
                        a.q_value = q_value;
                    })?;
                }
                Ok(Flow::Continue)
            })
        }
        Mode::Train => train(&stage, &cfg, net, &decisions, &actions),
    }
}

/// A controller without weights: the map-steered tracker or NBV.
trait LearningFree {
    fn reset(&mut self);
    fn act(&mut self, s: &[f32; shared_types::POLICY_STATE_DIM]) -> u8;
}

impl LearningFree for MapTracker {
    fn reset(&mut self) {
        MapTracker::reset(self)
    }
    fn act(&mut self, s: &[f32; shared_types::POLICY_STATE_DIM]) -> u8 {
        MapTracker::act(self, s)
    }
}

impl LearningFree for NextBestView {
    fn reset(&mut self) {
        NextBestView::reset(self)
    }
    fn act(&mut self, s: &[f32; shared_types::POLICY_STATE_DIM]) -> u8 {
        NextBestView::act(self, s)
    }
}

/// Eval mode with a learning-free controller in normal states.
fn run_learning_free(
    stage: &Stage,
    tracker: &mut dyn LearningFree,
) -> Result<cel_stage::StopReason, StageError> {
    let decisions = stage.input::<Decision>()?;
    let actions = stage.output::<Action>()?;
    let mut episode: Option<(u64, u32)> = None;
    stage.run(&[&decisions], None, |wake| {
        if wake != Wake::Input(0) {
            return Ok(Flow::Continue);
        }
        if let Some(d) = decisions.take_latest()? {
            stage.note_run(d.header.run_id);
            let key = (d.header.run_id, d.header.episode);
            if episode != Some(key) {
                tracker.reset();
                episode = Some(key);
            }
            let (action, source) = imposed_action(&d)
                .unwrap_or_else(|| (tracker.act(&d.policy_state), action_source::POLICY));
            actions.publish_derived(&d, |a| {
                a.action = action;
                a.source = source;
                a.q_value = 0.0;
            })?;
        }
        Ok(Flow::Continue)
    })
}

fn train(
    stage: &Stage,
    cfg: &PolicyConfig,
    net: QNetwork,
    decisions: &cel_stage::Input<Decision>,
    actions: &cel_stage::Output<Action>,
) -> Result<cel_stage::StopReason, StageError> {
    let out_dir = cfg
        .out_dir
        .clone()
        .ok_or_else(|| StageError::Usage("train mode needs `out_dir`".into()))?;
    std::fs::create_dir_all(&out_dir)
        .map_err(|e| StageError::Usage(format!("{}: {e}", out_dir.display())))?;
    let csv_path = out_dir.join("training.csv");
    let fresh = !csv_path.exists();
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&csv_path)
        .map_err(|e| StageError::Usage(format!("{}: {e}", csv_path.display())))?;
    let csv_error = |e: std::io::Error| StageError::Write {
        path: csv_path.display().to_string(),
        source: e,
    };
    if fresh {
        writeln!(csv, "episode,steps,episode_reward,avg_reward_1000,epsilon,loss,replay,stored,withheld,gradient_steps,env_steps,status,guide,guided")
            .map_err(csv_error)?;
    }
    let truths = stage.observer_input::<Truth>()?;
    let mut learner = Learner::new(net, cfg.train.clone());
    // Rewards and reference actions of recent frames:
    // (run, episode, frame) -> (r_g + r_l + r_b, the reference controller's action).
    type Key = (u64, u32, u64);
    let mut recent: Ring<(Key, f32, Option<u8>)> = Ring::with_capacity(64);
    let mut current: Option<(u64, u32)> = None;
    let mut episode_reward = 0.0f32;
    let mut steps = 0u32;
    // Episode rewards of the last 1000 episodes, for their average.
    let mut history: Ring<f32> = Ring::with_capacity(1000);
    let mut episodes = 0u32;
    let latest = out_dir.join(LATEST_CHECKPOINT);
    let inputs: [&dyn cel_stage::Wakeable; 2] = [decisions, &truths];
    let result = stage.run(&inputs, None, |wake| {
        // Truths first, whatever woke us: a decision's reward and reference action must be
        // in `recent` before the decision is handled.
        let mut finals = Vec::new();
        truths.take_all(|t| {
            let key = (t.header.run_id, t.header.episode, t.header.frame_id);
            let r = t.r_g + t.r_l + t.r_b;
            let reference = u8::try_from(t.reference_action)
                .ok()
                .filter(|&a| (a as usize) < NUM_ACTIONS);
            recent.push((key, r, reference));
            if t.episode_status != episode_status::RUNNING {
                finals.push((key, r, t.episode_status, t.step));
            }
        })?;
        for ((run, ep, _), r, status, step) in finals {
            if current != Some((run, ep)) {
                continue;
            }
            learner.end_episode(r);
            episode_reward += r;
            history.push(episode_reward);
            let avg = history.iter().sum::<f32>() / history.len() as f32;
            let s = learner.stats;
            writeln!(
                csv,
                concat!(
                    "{},{},{:.4},{:.4},{:.4},{:.5},",
                    "{},{},{},{},{},{},{:.4},{}"
                ),
                ep,
                step,
                episode_reward,
                avg,
                learner.epsilon(),
                s.last_loss,
                learner.replay.len(),
                s.stored,
                s.withheld,
                s.gradient_steps,
                s.env_steps,
                episode_status::name(status),
                learner.guide(),
                s.guided
            )
            .and_then(|()| csv.flush())
            .map_err(csv_error)?;
            episodes += 1;
            if cfg.checkpoint_every > 0 && episodes.is_multiple_of(cfg.checkpoint_every) {
                if let Err(e) = weights::save(&latest, &learner.online, POLICY_STATE_DIM) {
                    cel_stage::warn!("checkpoint: {e}");
                }
            }
            current = None;
            episode_reward = 0.0;
            steps = 0;
        }
        if wake == Wake::Input(0) {
            if let Some(d) = decisions.take_latest()? {
                let h = d.header;
                stage.note_run(h.run_id);
                if current != Some((h.run_id, h.episode)) {
                    learner.reset_episode();
                    current = Some((h.run_id, h.episode));
                    episode_reward = 0.0;
                    steps = 0;
                }
                let (env_reward, reference) = recent
                    .iter()
                    .rev()
                    .find(|(k, _, _)| *k == (h.run_id, h.episode, h.frame_id))
                    .map(|(_, r, a)| (*r, *a))
                    .unwrap_or((0.0, None));
                let choice = learner.step(&d, env_reward, reference);
                if steps > 0 {
                    episode_reward += env_reward + learner.stats.last_map_reward;
                }
                steps += 1;
                actions.publish_derived(&d, |a| {
                    a.action = choice.action;
                    a.source = choice.source;
                    a.q_value = choice.q_value;
                })?;
                // The gradient step runs while the simulator renders the next frame.
                learner.learn_if_due();
            }
        }
        Ok(Flow::Continue)
    });
    let final_path = out_dir.join("policy.celq");
    // The weights are written even when the run ended with an error; a failed write is the
    // run's error (after the run's own, which comes first).
    let saved = weights::save(&final_path, &learner.online, POLICY_STATE_DIM);
    match &saved {
        Ok(()) => cel_stage::info!("weights written to {}", final_path.display()),
        Err(e) => cel_stage::error!("{e}"),
    }
    let reason = result?;
    saved.map_err(|e| match e {
        weights::WeightsError::Io { path, source } => StageError::Write { path, source },
        other => StageError::Write {
            path: final_path.display().to_string(),
            source: std::io::Error::other(other),
        },
    })?;
    Ok(reason)
}
