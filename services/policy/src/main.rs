//! The policy stage: takes `decision`, publishes `action`. When C_t = 0 it takes the network's
//! action (greedy in evaluation, epsilon-greedy in training), otherwise it passes the rule
//! action on, stamping the action's source. In train mode it also reads the rewards on
//! `truth` and learns online (DQN with the COF's replay rule).

use cel_policy::checkpoint::{self, RecordState};
use cel_policy::dqn::Learner;
use cel_policy::features::normalise_state;
use cel_policy::loop_breaker::LoopBreaker;
use cel_policy::model::{Architecture, QModel};
use cel_policy::nbv::NextBestView;
use cel_policy::qnet::QNetwork;
use cel_policy::tracker::MapTracker;
use cel_policy::transformer::TransformerQ;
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
    match cfg.architecture {
        Architecture::Mlp => serve(&stage, &cfg, |cfg| {
            let mut widths = vec![POLICY_STATE_DIM];
            widths.extend(&cfg.hidden);
            widths.push(NUM_ACTIONS);
            Ok(QNetwork::new(&widths, cfg.train.seed))
        }),
        Architecture::Transformer => serve(&stage, &cfg, |cfg| {
            TransformerQ::new(&cfg.transformer, NUM_ACTIONS, cfg.train.seed)
                .map_err(StageError::Usage)
        }),
    }
}

/// The network stage with a Q-network of architecture `N`: from the weights file (which must
/// name `N`'s architecture), or fresh (`fresh`) in train mode without one.
fn serve<N: QModel>(
    stage: &Stage,
    cfg: &PolicyConfig,
    fresh: impl FnOnce(&PolicyConfig) -> Result<N, StageError>,
) -> Result<cel_stage::StopReason, StageError> {
    let net: N = match &cfg.weights {
        Some(path) => weights::load::<N>(path, POLICY_STATE_DIM)
            .map_err(|e| StageError::Usage(e.to_string()))?,
        None if cfg.mode == Mode::Train => fresh(cfg)?,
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
        "network {} ({} parameters), mode {:?}",
        net.describe(),
        net.parameter_count(),
        cfg.mode
    );
    let decisions = stage.input::<Decision>()?;
    let actions = stage.output::<Action>()?;
    match cfg.mode {
        Mode::Eval => {
            let mut scratch = net.scratch();
            let mut input = Box::new([0.0f32; POLICY_STATE_DIM]);
            let mut loops = LoopBreaker::new(cfg.break_loops_after);
            let mut episode: Option<(u64, u32)> = None;
            stage.run(&[&decisions], None, |wake| {
                if wake != Wake::Input(0) {
                    return Ok(Flow::Continue);
                }
                if let Some(d) = decisions.take_latest()? {
                    stage.note_run(d.header.run_id);
                    let key = (d.header.run_id, d.header.episode);
                    if episode != Some(key) {
                        loops.interrupt();
                        episode = Some(key);
                    }
                    let (action, source, q_value) = match imposed_action(&d) {
                        Some((action, source)) => {
                            loops.interrupt();
                            (action, source, 0.0)
                        }
                        None => {
                            normalise_state(&d.policy_state, &mut input);
                            let (best, q) = loops.choose(net.forward(&input[..], &mut scratch));
                            (best, action_source::POLICY, q)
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
        Mode::Train => train(stage, cfg, net, &decisions, &actions),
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

/// Rewards and reference actions of recent frames:
/// (run, episode, frame) -> (r_g + r_l + r_b, the reference controller's action).
type FrameKey = (u64, u32, u64);

/// The training record: the episode in progress, its reward, and the rows of `training.csv`.
struct TrainingLog {
    csv: std::fs::File,
    csv_path: std::path::PathBuf,
    latest: std::path::PathBuf,
    /// The whole training state (`checkpoint::LATEST`), written with `latest`.
    state: std::path::PathBuf,
    checkpoint_every: u32,
    /// training.csv's number of this run's episode 0 (`first_episode`).
    first_episode: u32,
    recent: Ring<(FrameKey, f32, Option<u8>)>,
    current: Option<(u64, u32)>,
    episode_reward: f32,
    steps: u32,
    /// Episode rewards of the last 1000 episodes, for their average.
    history: Ring<f32>,
    episodes: u32,
    /// The learner's counters when the episode began (agreement with the reference action
    /// and the teacher's mean score, per episode).
    at_start: cel_policy::dqn::LearnerStats,
}

/// A failed write of `training.csv` at `path`.
fn csv_error(path: &std::path::Path, e: std::io::Error) -> StageError {
    StageError::Write {
        path: path.display().to_string(),
        source: e,
    }
}

impl TrainingLog {
    /// What a checkpoint keeps of the record.
    fn record(&self) -> RecordState {
        RecordState {
            episodes: self.episodes,
            history: self.history.iter().copied().collect(),
        }
    }

    /// Reads every waiting truth: its reward and reference action go into `recent`, and an
    /// episode's last truth ends the episode (its row in `training.csv`, a checkpoint).
    fn take_truths<N: QModel>(
        &mut self,
        truths: &cel_stage::Input<Truth>,
        learner: &mut Learner<N>,
    ) -> Result<(), StageError> {
        let mut finals = Vec::new();
        let recent = &mut self.recent;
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
            if self.current != Some((run, ep)) {
                continue;
            }
            learner.end_episode(r);
            self.episode_reward += r;
            self.history.push(self.episode_reward);
            let avg = self.history.iter().sum::<f32>() / self.history.len() as f32;
            let s = learner.stats;
            let evaluated = (s.evaluated - self.at_start.evaluated).max(1) as f64;
            let agreement = (s.agreed - self.at_start.agreed) as f64 / evaluated;
            let teacher_score = (s.score_sum - self.at_start.score_sum) / evaluated;
            writeln!(
                self.csv,
                concat!(
                    "{},{},{:.4},{:.4},{:.4},{:.5},",
                    "{},{},{},{},{},{},{:.4},{},{:.4},{:.4}"
                ),
                self.first_episode + ep,
                step,
                self.episode_reward,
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
                s.guided,
                agreement,
                teacher_score
            )
            .and_then(|()| self.csv.flush())
            .map_err(|e| csv_error(&self.csv_path, e))?;
            self.episodes += 1;
            if self.checkpoint_every > 0 && self.episodes.is_multiple_of(self.checkpoint_every) {
                if let Err(e) = weights::save(&self.latest, &learner.online, POLICY_STATE_DIM) {
                    cel_stage::warn!("checkpoint: {e}");
                }
                let started = std::time::Instant::now();
                match checkpoint::save(&self.state, learner, &self.record()) {
                    Ok(()) => cel_stage::info!(
                        "checkpoint after {} episodes written in {:.2} s",
                        self.episodes,
                        started.elapsed().as_secs_f64()
                    ),
                    Err(e) => cel_stage::warn!("checkpoint: {e}"),
                }
            }
            self.current = None;
            self.episode_reward = 0.0;
            self.steps = 0;
        }
        Ok(())
    }
}

fn train<N: QModel>(
    stage: &Stage,
    cfg: &PolicyConfig,
    net: N,
    decisions: &cel_stage::Input<Decision>,
    actions: &cel_stage::Output<Action>,
) -> Result<cel_stage::StopReason, StageError> {
    let out_dir = cfg
        .out_dir
        .clone()
        .ok_or_else(|| StageError::Usage("train mode needs `out_dir`".into()))?;
    std::fs::create_dir_all(&out_dir)
        .map_err(|e| StageError::Usage(format!("{}: {e}", out_dir.display())))?;
    if !(cfg.train.td_weight.is_finite() && cfg.train.td_weight >= 0.0) {
        return Err(StageError::Usage(format!(
            "[stages.policy.config.train] td_weight = {}: must be a finite number >= 0",
            cfg.train.td_weight
        )));
    }
    let csv_path = out_dir.join("training.csv");
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&csv_path)
        .map_err(|e| StageError::Usage(format!("{}: {e}", csv_path.display())))?;
    // The header goes into an empty file at once (a restarted stage appends to its file).
    let empty = csv.metadata().map(|m| m.len() == 0).unwrap_or(false);
    if empty {
        writeln!(csv, "episode,steps,episode_reward,avg_reward_1000,epsilon,loss,replay,stored,withheld,gradient_steps,env_steps,status,guide,guided,agreement,teacher_score")
            .map_err(|e| csv_error(&csv_path, e))?;
    }
    let truths = stage.observer_input::<Truth>()?;
    let mut learner = Learner::new(net, cfg.train.clone());
    let mut log = TrainingLog {
        csv,
        csv_path,
        latest: out_dir.join(LATEST_CHECKPOINT),
        state: out_dir.join(checkpoint::LATEST),
        checkpoint_every: cfg.checkpoint_every,
        first_episode: cfg.first_episode,
        recent: Ring::with_capacity(64),
        current: None,
        episode_reward: 0.0,
        steps: 0,
        history: Ring::with_capacity(1000),
        episodes: 0,
        at_start: learner.stats,
    };
    // A run that goes on (`cel train --continue`, or this stage restarted by the supervisor)
    // takes up the whole training state of its last checkpoint, not only the weights.
    if log.state.exists() {
        let record = checkpoint::load(&log.state, &mut learner)
            .map_err(|e| StageError::Usage(format!("{e} (delete it to start afresh)")))?;
        cel_stage::info!(
            "going on from {}: {} episodes, {} environment steps, {} gradient steps, {} transitions in the replay buffer",
            log.state.display(),
            record.episodes,
            learner.stats.env_steps,
            learner.stats.gradient_steps,
            learner.replay.len()
        );
        log.episodes = record.episodes;
        for r in record.history {
            log.history.push(r);
        }
        log.at_start = learner.stats;
    }
    let inputs: [&dyn cel_stage::Wakeable; 2] = [decisions, &truths];
    let result = stage.run(&inputs, None, |wake| {
        // Truths first, whatever woke us: a decision's reward and reference action must be
        // in `recent` before the decision is handled.
        log.take_truths(&truths, &mut learner)?;
        if wake == Wake::Input(0) {
            if let Some(d) = decisions.take_latest()? {
                let h = d.header;
                stage.note_run(h.run_id);
                if log.current != Some((h.run_id, h.episode)) {
                    learner.reset_episode();
                    log.at_start = learner.stats;
                    log.current = Some((h.run_id, h.episode));
                    log.episode_reward = 0.0;
                    log.steps = 0;
                }
                let (env_reward, reference) = log
                    .recent
                    .iter()
                    .rev()
                    .find(|(k, _, _)| *k == (h.run_id, h.episode, h.frame_id))
                    .map(|(_, r, a)| (*r, *a))
                    .unwrap_or((0.0, None));
                let choice = learner.step(&d, env_reward, reference);
                if log.steps > 0 {
                    log.episode_reward += env_reward + learner.stats.last_map_reward;
                }
                log.steps += 1;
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
    // The last episode's final truth may still be waiting when the stop came first: its row
    // is written now, not lost.
    if let Err(e) = log.take_truths(&truths, &mut learner) {
        cel_stage::warn!("the last truths: {e}");
    }
    let final_path = out_dir.join("policy.celq");
    // The state as of the last finished episode goes into the checkpoint, so a run stopped
    // here goes on from here (the episode cut short is run again).
    if let Err(e) = checkpoint::save(&log.state, &learner, &log.record()) {
        cel_stage::error!("checkpoint: {e}");
    }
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
