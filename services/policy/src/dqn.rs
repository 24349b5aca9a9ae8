//! DQN training with the categorical objective's data rule (paper, Results, "The training
//! process of CEL ..."; Fig. 3): epsilon-greedy exploration, experience replay, a target
//! network and Double DQN targets, the reward r_t = r_g + r_m + r_l + r_b, and - the COF's point -
//! only transitions the network decided in normal states enter the replay buffer (a flag
//! stores every transition instead, to reproduce the divergence of agents without it).
//!
//! The learner trains any [`QModel`]: the MLP (`qnet`) or EL(SI)'s transformer. With
//! `teacher_reward` and `teacher_distill` it is EL(STF)'s student: a teacher evaluates the
//! student's own predictions, and the student learns from that evaluation (docs/policy.md,
//! "EL(STF)").

use crate::checkpoint::{Reader, Writer};
use crate::features::{map_reward, normalise_state, MapRewardWeights};
use crate::model::{OptimizerState, QModel};
use crate::qnet::QNetwork;
use shared_types::rng::SplitMix64;
use shared_types::state::layout;
use shared_types::{
    action_source, mode, Decision, FlightAction, NO_ACTION, NUM_ACTIONS, POLICY_STATE_DIM,
};

/// Training hyper-parameters (the `[stage]` section of the policy in train mode).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub gamma: f32,
    pub learning_rate: f32,
    pub batch: usize,
    pub replay_capacity: usize,
    /// Transitions stored before learning starts.
    pub learn_start: usize,
    /// Environment steps between two gradient steps.
    pub train_every: u64,
    /// Gradient steps between two target-network copies.
    pub target_sync: u64,
    pub epsilon_start: f32,
    pub epsilon_end: f32,
    /// Environment steps over which epsilon decays linearly.
    pub epsilon_decay_steps: u64,
    /// Store every transition, rule-decided and anomalous ones too (no COF).
    pub store_all: bool,
    /// Guided exploration (not in the paper; docs/policy.md, "Guided training"): the
    /// probability that a normal-state step takes the simulator's reference action instead of
    /// the epsilon-greedy one, decaying linearly to 0 over `guide_decay_steps`. 0 (the default)
    /// is plain DQN.
    pub guide_start: f32,
    pub guide_decay_steps: u64,
    /// Large-margin demonstration loss on guided transitions (DQfD, Hester et al. 2018):
    /// `demo_weight * (max_a [Q(s,a) + margin(a)] - Q(s, a_ref))`, margin `demo_margin` for
    /// every a other than the reference action.
    pub demo_margin: f32,
    pub demo_weight: f32,
    /// Label every stored normal-state transition with the simulator's reference action, not
    /// only the guided ones, so the margin loss applies to the states the agent's own actions
    /// lead to (DAgger, Ross et al. 2011, with DQfD's margin loss as the imitation term; not in
    /// the paper). Default false.
    pub label_all_states: bool,
    /// Weight of the TD (Huber) term in the loss; 1 (the default) is the DQN. 0 with
    /// `label_all_states` is pure imitation of the reference actions on the agent's own states
    /// (DAgger with the large-margin loss as its classifier loss; docs/policy.md, "Imitation
    /// alone"): the TD term no longer undoes what the labels teach, and the next-state forward
    /// passes it needs are skipped.
    pub td_weight: f32,
    /// EL(STF)'s teacher (docs/policy.md, "EL(STF)"; not the CEL agents' training): the
    /// simulator's reference controller evaluates every action the student (the network)
    /// chooses itself, and `teacher_reward` times its score is added to that transition's
    /// reward. The score is the cosine between the body-frame motions of the student's and the
    /// teacher's actions (1 the same action, 0 an orthogonal one, -1 the opposite). 0 (the
    /// default): no teacher reward.
    pub teacher_reward: f32,
    /// EL(STF)'s distillation: on every stored state where the student chose its own action,
    /// the teacher's scores of all 12 actions, as the distribution softmax(score /
    /// `teacher_temperature`), are the target of the student's softmax(Q(s, .)): the loss adds
    /// `teacher_distill` times the cross-entropy. 0 (the default): none.
    pub teacher_distill: f32,
    pub teacher_temperature: f32,
    pub map_reward: MapRewardWeights,
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            gamma: 0.97,
            learning_rate: 2.5e-4,
            batch: 32,
            replay_capacity: 10_000,
            learn_start: 500,
            train_every: 4,
            target_sync: 500,
            epsilon_start: 1.0,
            epsilon_end: 0.05,
            epsilon_decay_steps: 30_000,
            store_all: false,
            guide_start: 0.0,
            guide_decay_steps: 100_000,
            demo_margin: 0.8,
            demo_weight: 1.0,
            label_all_states: false,
            td_weight: 1.0,
            teacher_reward: 0.0,
            teacher_distill: 0.0,
            teacher_temperature: 0.25,
            map_reward: MapRewardWeights::default(),
            seed: 7,
        }
    }
}

/// A ring of transitions with normalised states.
pub struct Replay {
    capacity: usize,
    len: usize,
    next: usize,
    s: Vec<f32>,
    s2: Vec<f32>,
    a: Vec<u8>,
    r: Vec<f32>,
    done: Vec<bool>,
    /// The reference controller's action for the state, when the demonstration loss applies
    /// to it (guided steps, or every step with `label_all_states`); `NO_ACTION` otherwise.
    label: Vec<u8>,
    /// The teacher's action for the state when the student chose its own action there (EL(STF)'s
    /// distillation target); `NO_ACTION` otherwise.
    teacher: Vec<u8>,
}

impl Replay {
    pub fn new(capacity: usize) -> Replay {
        let capacity = capacity.max(1);
        Replay {
            capacity,
            len: 0,
            next: 0,
            s: vec![0.0; capacity * POLICY_STATE_DIM],
            s2: vec![0.0; capacity * POLICY_STATE_DIM],
            a: vec![0; capacity],
            r: vec![0.0; capacity],
            done: vec![false; capacity],
            label: vec![NO_ACTION; capacity],
            teacher: vec![NO_ACTION; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, s: &[f32], a: u8, r: f32, s2: &[f32], done: bool, label: u8) {
        self.push_taught(s, a, r, s2, done, label, NO_ACTION)
    }

    /// [`Replay::push`] with the teacher's action for the state.
    #[allow(clippy::too_many_arguments)]
    pub fn push_taught(
        &mut self,
        s: &[f32],
        a: u8,
        r: f32,
        s2: &[f32],
        done: bool,
        label: u8,
        teacher: u8,
    ) {
        let i = self.next;
        self.teacher[i] = teacher;
        self.s[i * POLICY_STATE_DIM..(i + 1) * POLICY_STATE_DIM].copy_from_slice(s);
        self.s2[i * POLICY_STATE_DIM..(i + 1) * POLICY_STATE_DIM].copy_from_slice(s2);
        self.a[i] = a;
        self.r[i] = r;
        self.done[i] = done;
        self.label[i] = label;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }
}

impl Replay {
    /// The buffer for a checkpoint: capacity, length, next slot, then the occupied slots
    /// (0..len: a buffer that is not full has filled them in order) column by column.
    fn encode(&self, w: &mut Writer) {
        let n = self.len;
        w.u64(self.capacity as u64);
        w.u64(n as u64);
        w.u64(self.next as u64);
        w.f32s(&self.s[..n * POLICY_STATE_DIM]);
        w.f32s(&self.s2[..n * POLICY_STATE_DIM]);
        w.buf.extend_from_slice(&self.a[..n]);
        w.f32s(&self.r[..n]);
        w.buf.extend(self.done[..n].iter().map(|&d| u8::from(d)));
        w.buf.extend_from_slice(&self.label[..n]);
        w.buf.extend_from_slice(&self.teacher[..n]);
    }

    /// Reads `n` transitions of a checkpoint into slots 0..n (column by column, as `encode`
    /// wrote them); the buffer must hold at least `n`.
    fn read_slots(&mut self, r: &mut Reader, n: usize) -> Result<(), String> {
        r.f32s_into(&mut self.s[..n * POLICY_STATE_DIM], "replay states")?;
        r.f32s_into(&mut self.s2[..n * POLICY_STATE_DIM], "replay next states")?;
        self.a[..n].copy_from_slice(r.raw(n, "replay actions")?);
        r.f32s_into(&mut self.r[..n], "replay rewards")?;
        for (d, &b) in self.done[..n]
            .iter_mut()
            .zip(r.raw(n, "replay done flags")?)
        {
            *d = b != 0;
        }
        self.label[..n].copy_from_slice(r.raw(n, "replay labels")?);
        self.teacher[..n].copy_from_slice(r.raw(n, "replay teacher actions")?);
        Ok(())
    }

    /// A buffer of `capacity` from a checkpoint. Of the same capacity it is the stored one slot
    /// for slot (a run that goes on samples exactly what it would have); of another, the
    /// stored transitions are pushed oldest first and the oldest fall out of a smaller one.
    fn decode(r: &mut Reader, capacity: usize) -> Result<Replay, String> {
        let stored_capacity = r.u64("replay capacity")?;
        let n = r.u64("replay length")?;
        let next = r.u64("replay next slot")?;
        if n > stored_capacity
            || next >= stored_capacity.max(1)
            || (n < stored_capacity && next != n)
        {
            return Err(format!(
                "replay of {n} transitions, next slot {next}, capacity {stored_capacity}: not a buffer"
            ));
        }
        // Only what the file holds is allocated, never the capacity it names.
        let row = 2 * POLICY_STATE_DIM * 4 + 8;
        if n.saturating_mul(row as u64) > r.remaining() as u64 {
            return Err(format!(
                "replay of {n} transitions, {} bytes left",
                r.remaining()
            ));
        }
        let n = n as usize;
        let capacity = capacity.max(1);
        if stored_capacity == capacity as u64 {
            // Slot for slot, straight into the run's buffer: a run that goes on samples exactly
            // what it would have.
            let mut out = Replay::new(capacity);
            out.read_slots(r, n)?;
            out.len = n;
            out.next = next as usize;
            return Ok(out);
        }
        let mut stored = Replay::new(n.max(1));
        stored.read_slots(r, n)?;
        let mut out = Replay::new(capacity);
        // Another capacity: oldest first, so a smaller buffer keeps the newest.
        let next = next as usize;
        let oldest_first: Vec<usize> = if (n as u64) < stored_capacity {
            (0..n).collect()
        } else {
            (next..n).chain(0..next).collect()
        };
        for i in oldest_first {
            let (from, to) = (i * POLICY_STATE_DIM, (i + 1) * POLICY_STATE_DIM);
            out.push_taught(
                &stored.s[from..to],
                stored.a[i],
                stored.r[i],
                &stored.s2[from..to],
                stored.done[i],
                stored.label[i],
                stored.teacher[i],
            );
        }
        Ok(out)
    }
}

/// A learner's state read from a checkpoint, checked, not yet in force
/// ([`Learner::restore`]).
pub struct RestoredState<N: QModel> {
    online: N,
    target: N,
    optimizer: OptimizerState,
    rng: u64,
    stats: LearnerStats,
    replay: Replay,
}

/// The previous step, waiting for its reward and next state.
struct Pending {
    state: Box<[f32; POLICY_STATE_DIM]>,
    action: u8,
    /// Decided by the network in a normal state: eligible for the replay buffer under the COF.
    eligible: bool,
    /// The reference action the demonstration loss teaches for this state, or `NO_ACTION`.
    label: u8,
    /// The teacher's reward for this action (EL(STF); 0 without a teacher).
    teacher: f32,
    /// The teacher's action when the student chose its own here, or `NO_ACTION`.
    teacher_action: u8,
}

/// The teacher's score of the student's action against its own: the cosine between the two
/// actions' body-frame motions (forward, left, up, turn), in -1..1.
pub fn teacher_score(student: u8, teacher: u8) -> f32 {
    match (
        FlightAction::from_index(student),
        FlightAction::from_index(teacher),
    ) {
        (Some(a), Some(b)) => {
            let (x, y) = (a.body_motion(), b.body_motion());
            let dot = x.0 * y.0 + x.1 * y.1 + x.2 * y.2 + x.3 * y.3;
            let norm =
                |m: (f32, f32, f32, f32)| (m.0 * m.0 + m.1 * m.1 + m.2 * m.2 + m.3 * m.3).sqrt();
            dot / (norm(x) * norm(y))
        }
        _ => 0.0,
    }
}

/// What the learner chose for a decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    pub action: u8,
    pub source: u8,
    pub q_value: f32,
    pub explored: bool,
    /// The reference controller's action (guided exploration).
    pub guided: bool,
}

/// Counters of a learner.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LearnerStats {
    pub env_steps: u64,
    pub gradient_steps: u64,
    pub stored: u64,
    pub withheld: u64,
    /// Steps that took the reference action.
    pub guided: u64,
    pub last_loss: f32,
    /// r_m of the latest state.
    pub last_map_reward: f32,
    /// The network's own steps (not guided, not imposed) that had a reference action, those
    /// whose action was the reference one, and the sum of their teacher scores
    /// ([`teacher_score`], counted whether or not `teacher_reward` rewards them).
    pub evaluated: u64,
    pub agreed: u64,
    pub score_sum: f64,
}

/// The DQN learner behind the policy stage in train mode.
pub struct Learner<N: QModel = QNetwork> {
    pub cfg: TrainConfig,
    pub online: N,
    target: N,
    adam: N::Optimizer,
    pub replay: Replay,
    scratch: N::Scratch,
    batch_online: N::Batch,
    batch_target: N::Batch,
    batch_next: N::Batch,
    grads: N::Grads,
    xs: Vec<f32>,
    xs2: Vec<f32>,
    d_out: Vec<f32>,
    pending: Option<Pending>,
    rng: SplitMix64,
    pub stats: LearnerStats,
    normalised: Box<[f32; POLICY_STATE_DIM]>,
    /// EL(STF): the teacher's distribution over the actions for each of its own actions.
    teacher_dist: [[f32; NUM_ACTIONS]; NUM_ACTIONS],
}

/// The teacher's distribution over the student's actions when its own action is `teacher`:
/// softmax of the scores ([`teacher_score`]) at `temperature`.
pub fn teacher_distribution(teacher: u8, temperature: f32) -> [f32; NUM_ACTIONS] {
    let t = temperature.max(1e-3);
    let mut p = [0.0f32; NUM_ACTIONS];
    for (a, v) in p.iter_mut().enumerate() {
        *v = (teacher_score(a as u8, teacher) / t).exp();
    }
    let sum: f32 = p.iter().sum();
    p.iter_mut().for_each(|v| *v /= sum);
    p
}

impl<N: QModel> Learner<N> {
    pub fn new(online: N, cfg: TrainConfig) -> Learner<N> {
        let b = cfg.batch.max(1);
        Learner {
            target: online.clone(),
            adam: online.optimizer(cfg.learning_rate),
            replay: Replay::new(cfg.replay_capacity),
            scratch: online.scratch(),
            batch_online: online.batch_scratch(b),
            batch_target: online.batch_scratch(b),
            batch_next: online.batch_scratch(b),
            grads: online.zero_gradients(),
            xs: vec![0.0; b * POLICY_STATE_DIM],
            xs2: vec![0.0; b * POLICY_STATE_DIM],
            d_out: vec![0.0; b * NUM_ACTIONS],
            pending: None,
            rng: SplitMix64::salted(cfg.seed, 0xA076_1D64_78BD_642F),
            stats: LearnerStats::default(),
            normalised: Box::new([0.0; POLICY_STATE_DIM]),
            teacher_dist: std::array::from_fn(|t| {
                teacher_distribution(t as u8, cfg.teacher_temperature)
            }),
            online,
            cfg,
        }
    }

    fn rand(&mut self) -> u64 {
        self.rng.next_u64()
    }

    /// The learner's state for a checkpoint (`checkpoint::to_bytes`): both networks, Adam,
    /// the generator, the counters and the replay buffer. The step in flight is not in it: a
    /// checkpoint is taken at an episode's end, where there is none.
    pub(crate) fn encode_state(&self, w: &mut Writer) {
        w.bytes(&crate::weights::to_bytes(&self.online, POLICY_STATE_DIM));
        w.bytes(&crate::weights::to_bytes(&self.target, POLICY_STATE_DIM));
        let opt = N::optimizer_state(&self.adam);
        w.u64(opt.t);
        w.u64(opt.m.len() as u64);
        w.f32s(&opt.m);
        w.f32s(&opt.v);
        w.u64(self.rng.state());
        let s = &self.stats;
        for v in [
            s.env_steps,
            s.gradient_steps,
            s.stored,
            s.withheld,
            s.guided,
        ] {
            w.u64(v);
        }
        w.f32(s.last_loss);
        w.f32(s.last_map_reward);
        w.u64(s.evaluated);
        w.u64(s.agreed);
        w.f64(s.score_sum);
        self.replay.encode(w);
    }

    /// Reads and checks a learner's state (`path` names the file in errors); nothing changes
    /// until [`Learner::restore`]. The networks must have this learner's architecture and
    /// shape.
    pub(crate) fn decode_state(
        &self,
        path: &str,
        r: &mut Reader,
    ) -> Result<RestoredState<N>, String> {
        let net = |r: &mut Reader, what: &str| -> Result<N, String> {
            let b = r.bytes(what)?;
            let n =
                crate::weights::from_bytes::<N>(&format!("{path} ({what})"), b, POLICY_STATE_DIM)
                    .map_err(|e| e.to_string())?;
            if n.shape_words() != self.online.shape_words() {
                return Err(format!(
                    "the {what} is {}, this run's network is {}",
                    n.describe(),
                    self.online.describe()
                ));
            }
            Ok(n)
        };
        let online = net(r, "online network")?;
        let target = net(r, "target network")?;
        let t = r.u64("Adam's update count")?;
        let n = r.len(8, "Adam's moments")?;
        let optimizer = OptimizerState {
            t,
            m: r.f32s(n, "Adam's first moment")?,
            v: r.f32s(n, "Adam's second moment")?,
        };
        optimizer.check_len(online.parameter_count())?;
        let rng = r.u64("the generator")?;
        let stats = LearnerStats {
            env_steps: r.u64("environment steps")?,
            gradient_steps: r.u64("gradient steps")?,
            stored: r.u64("stored transitions")?,
            withheld: r.u64("withheld transitions")?,
            guided: r.u64("guided steps")?,
            last_loss: r.f32("last loss")?,
            last_map_reward: r.f32("last map reward")?,
            evaluated: r.u64("evaluated steps")?,
            agreed: r.u64("agreeing steps")?,
            score_sum: r.f64("teacher score sum")?,
        };
        let replay = Replay::decode(r, self.cfg.replay_capacity)?;
        Ok(RestoredState {
            online,
            target,
            optimizer,
            rng,
            stats,
            replay,
        })
    }

    /// Puts a checked state in force: the run goes on from it as if it had never stopped.
    pub(crate) fn restore(&mut self, s: RestoredState<N>) -> Result<(), String> {
        // Checked first, so that a refusal changes nothing.
        s.optimizer.check_len(self.online.parameter_count())?;
        self.online = s.online;
        self.target = s.target;
        self.online
            .restore_optimizer(&mut self.adam, &s.optimizer)?;
        self.rng = SplitMix64::from_state(s.rng);
        self.stats = s.stats;
        self.replay = s.replay;
        self.pending = None;
        Ok(())
    }

    /// The probability of a guided step now.
    pub fn guide(&self) -> f32 {
        let t = (self.stats.env_steps as f32 / self.cfg.guide_decay_steps.max(1) as f32).min(1.0);
        (self.cfg.guide_start * (1.0 - t)).max(0.0)
    }

    pub fn epsilon(&self) -> f32 {
        let t = (self.stats.env_steps as f32 / self.cfg.epsilon_decay_steps.max(1) as f32).min(1.0);
        self.cfg.epsilon_start + t * (self.cfg.epsilon_end - self.cfg.epsilon_start)
    }

    /// Completes the pending transition with `reward` (r_g + r_l + r_b from truth; r_m is added
    /// from the next state here) and the next state, storing it under the COF rule.
    fn complete(&mut self, reward: f32, next: Option<&[f32; POLICY_STATE_DIM]>, done: bool) {
        let Some(p) = self.pending.take() else { return };
        if p.eligible || self.cfg.store_all {
            let zeros = [0.0f32; POLICY_STATE_DIM];
            let s2 = next.map(|n| &n[..]).unwrap_or(&zeros[..]);
            self.replay.push_taught(
                &p.state[..],
                p.action,
                reward + p.teacher,
                s2,
                done,
                p.label,
                p.teacher_action,
            );
            self.stats.stored += 1;
        } else {
            self.stats.withheld += 1;
        }
    }

    /// One decision: completes the previous transition with `env_reward` (from the truth of this
    /// frame) and chooses this frame's action. `reference` is the simulator's reference action
    /// for this frame, used by guided exploration. Call [`Learner::learn_if_due`] after the
    /// action is on its way, so the gradient step overlaps the simulator's next frame.
    pub fn step(&mut self, d: &Decision, env_reward: f32, reference: Option<u8>) -> Choice {
        let state: &[f32; POLICY_STATE_DIM] = &d.policy_state;
        normalise_state(state, &mut self.normalised);
        let r_m = map_reward(&state[layout::M_T..layout::M_H], &self.cfg.map_reward);
        self.stats.last_map_reward = r_m;
        let next = self.normalised.clone();
        self.complete(env_reward + r_m, Some(&next), false);
        self.stats.env_steps += 1;
        // A reference action outside the action set is no reference (guidance and labels).
        let reference = reference.filter(|&r| (r as usize) < NUM_ACTIONS);
        let choice = if let Some((action, source)) = crate::imposed_action(d) {
            Choice {
                action,
                source,
                q_value: 0.0,
                explored: false,
                guided: false,
            }
        } else {
            let q = self.online.forward(&next[..], &mut self.scratch);
            let (best, qv) = argmax(q);
            let draw = (self.rand() >> 40) as f32 / (1u64 << 24) as f32;
            let guide_draw = (self.rand() >> 40) as f32 / (1u64 << 24) as f32;
            let guided = reference.is_some() && guide_draw < self.guide();
            let explore = !guided && draw < self.epsilon();
            let action = if guided {
                self.stats.guided += 1;
                reference.unwrap_or(best as u8)
            } else if explore {
                (self.rand() % NUM_ACTIONS as u64) as u8
            } else {
                best as u8
            };
            Choice {
                action,
                source: action_source::POLICY,
                q_value: qv,
                explored: explore,
                guided,
            }
        };
        let label = match reference {
            Some(r) if choice.guided => r,
            Some(r) if self.cfg.label_all_states && choice.source == action_source::POLICY => r,
            _ => NO_ACTION,
        };
        // The teacher evaluates the student's own actions (not the guide's, not a rule's).
        let (teacher, teacher_action) = match reference {
            Some(r) if choice.source == action_source::POLICY && !choice.guided => {
                let score = teacher_score(choice.action, r);
                self.stats.evaluated += 1;
                self.stats.agreed += u64::from(choice.action == r);
                self.stats.score_sum += score as f64;
                (self.cfg.teacher_reward * score, r)
            }
            _ => (0.0, NO_ACTION),
        };
        self.pending = Some(Pending {
            state: next,
            action: choice.action,
            eligible: d.mode == mode::NORMAL && choice.source == action_source::POLICY,
            label,
            teacher,
            teacher_action,
        });
        choice
    }

    /// A gradient step when one is due (every `train_every` environment steps).
    pub fn learn_if_due(&mut self) -> Option<f32> {
        if self.stats.env_steps > 0
            && self
                .stats
                .env_steps
                .is_multiple_of(self.cfg.train_every.max(1))
        {
            self.train_step()
        } else {
            None
        }
    }

    /// The episode ended after the pending step, with this final reward.
    pub fn end_episode(&mut self, env_reward: f32) {
        self.complete(env_reward, None, true);
    }

    /// Forgets the pending step (a new episode started without a final report).
    pub fn reset_episode(&mut self) {
        self.pending = None;
    }

    /// One gradient step of Double DQN with a Huber loss; returns the loss.
    pub fn train_step(&mut self) -> Option<f32> {
        let b = self.cfg.batch.max(1);
        if self.replay.len() < self.cfg.learn_start.max(b) {
            return None;
        }
        let mut idx = [0usize; 256];
        let b = b.min(256);
        for slot in idx.iter_mut().take(b) {
            *slot = (self.rand() % self.replay.len() as u64) as usize;
        }
        for (row, &i) in idx.iter().take(b).enumerate() {
            let (from, to) = (i * POLICY_STATE_DIM, (i + 1) * POLICY_STATE_DIM);
            self.xs[row * POLICY_STATE_DIM..(row + 1) * POLICY_STATE_DIM]
                .copy_from_slice(&self.replay.s[from..to]);
            self.xs2[row * POLICY_STATE_DIM..(row + 1) * POLICY_STATE_DIM]
                .copy_from_slice(&self.replay.s2[from..to]);
        }
        // Double DQN: the online network picks the next action, the target network values it.
        let td = self.cfg.td_weight;
        let (q_next_online, q_next_target) = if td > 0.0 {
            (
                self.online
                    .forward_batch(&self.xs2, &mut self.batch_next)
                    .to_vec(),
                self.target
                    .forward_batch(&self.xs2, &mut self.batch_target)
                    .to_vec(),
            )
        } else {
            (Vec::new(), Vec::new())
        };
        let q = self
            .online
            .forward_batch(&self.xs, &mut self.batch_online)
            .to_vec();
        let mut loss = 0.0;
        self.d_out.fill(0.0);
        for (row, &i) in idx.iter().take(b).enumerate() {
            let o = row * NUM_ACTIONS;
            if td > 0.0 {
                let (best, _) = argmax(&q_next_online[o..o + NUM_ACTIONS]);
                let bootstrap = if self.replay.done[i] {
                    0.0
                } else {
                    self.cfg.gamma * q_next_target[o + best]
                };
                let y = self.replay.r[i] + bootstrap;
                let a = self.replay.a[i] as usize;
                let err = q[o + a] - y;
                loss += td
                    * if err.abs() < 1.0 {
                        0.5 * err * err
                    } else {
                        err.abs() - 0.5
                    };
                self.d_out[o + a] = td * err.clamp(-1.0, 1.0) / b as f32;
            }
            let label = self.replay.label[i] as usize;
            if label < NUM_ACTIONS && self.cfg.demo_weight > 0.0 {
                // DQfD's large-margin loss: the reference action must beat every other by
                // the margin; its gradient lifts Q(s, a_ref) and lowers the best rival.
                let row_q = &q[o..o + NUM_ACTIONS];
                let (rival, rival_value) = row_q
                    .iter()
                    .enumerate()
                    .map(|(k, &v)| {
                        (
                            k,
                            if k == label {
                                v
                            } else {
                                v + self.cfg.demo_margin
                            },
                        )
                    })
                    .fold(
                        (label, f32::MIN),
                        |(bk, bv), (k, v)| if v > bv { (k, v) } else { (bk, bv) },
                    );
                if rival != label {
                    loss += self.cfg.demo_weight * (rival_value - row_q[label]);
                    let g = self.cfg.demo_weight / b as f32;
                    self.d_out[o + rival] += g;
                    self.d_out[o + label] -= g;
                }
            }
            let teacher = self.replay.teacher[i] as usize;
            if teacher < NUM_ACTIONS && self.cfg.teacher_distill > 0.0 {
                // EL(STF): cross-entropy of the student's softmax(Q) against the teacher's
                // evaluation of every action; its gradient w.r.t. Q is p_student - p_teacher.
                let row_q = &q[o..o + NUM_ACTIONS];
                let max = row_q.iter().fold(f32::MIN, |m, &v| m.max(v));
                let mut ps = [0.0f32; NUM_ACTIONS];
                for (p, &v) in ps.iter_mut().zip(row_q) {
                    *p = (v - max).exp();
                }
                let sum: f32 = ps.iter().sum();
                let pt = &self.teacher_dist[teacher];
                let w = self.cfg.teacher_distill;
                for k in 0..NUM_ACTIONS {
                    ps[k] /= sum;
                    loss -= w * pt[k] * ps[k].max(1e-12).ln();
                    self.d_out[o + k] += w * (ps[k] - pt[k]) / b as f32;
                }
            }
        }
        self.online
            .backward(&self.d_out, &mut self.batch_online, &mut self.grads);
        self.online.optimizer_step(&mut self.adam, &self.grads);
        self.stats.gradient_steps += 1;
        if self
            .stats
            .gradient_steps
            .is_multiple_of(self.cfg.target_sync.max(1))
        {
            self.target.copy_from(&self.online);
        }
        self.stats.last_loss = loss / b as f32;
        Some(self.stats.last_loss)
    }
}

/// Index and value of the largest Q-value.
pub fn argmax(q: &[f32]) -> (usize, f32) {
    q.iter().enumerate().fold(
        (0, f32::MIN),
        |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::{rule, Message};

    fn decision(mode_: u8, rule_action: u8) -> Decision {
        let mut d = Decision::zeroed();
        d.mode = mode_;
        d.rule = if mode_ == mode::ANOMALY {
            rule::RULE_ONE
        } else {
            rule::NONE
        };
        d.rule_action = rule_action;
        d.policy_state[3] = 0.8;
        d
    }

    /// A learner on a small network (8 hidden units, seed 1) with the given training settings.
    fn small_learner(cfg: TrainConfig) -> Learner {
        let net = QNetwork::new(&[POLICY_STATE_DIM, 8, NUM_ACTIONS], 1);
        Learner::new(net, cfg)
    }

    fn learner(store_all: bool) -> Learner {
        small_learner(TrainConfig {
            store_all,
            learn_start: 1_000_000,
            ..TrainConfig::default()
        })
    }

    #[test]
    fn a_checkpointed_replay_naming_a_huge_capacity_allocates_only_what_it_holds() {
        let mut w = crate::checkpoint::Writer::default();
        w.u64(1 << 60);
        w.u64(0);
        w.u64(0);
        let b = w.buf;
        let replay = Replay::decode(&mut Reader::new(&b), 100).unwrap();
        assert_eq!((replay.capacity, replay.len()), (100, 0));
        // A length the file does not hold is refused before anything is allocated.
        let mut w = crate::checkpoint::Writer::default();
        w.u64(1 << 60);
        w.u64(1 << 40);
        w.u64(1 << 40);
        let b = w.buf;
        let e = Replay::decode(&mut Reader::new(&b), 100).err().unwrap();
        assert!(e.contains("bytes left"), "{e}");
    }

    #[test]
    fn only_network_decisions_in_normal_states_enter_the_replay_buffer() {
        let mut l = learner(false);
        for k in 0..10 {
            let d = if (3..7).contains(&k) {
                decision(mode::ANOMALY, 4)
            } else {
                decision(mode::NORMAL, NO_ACTION)
            };
            let c = l.step(&d, 0.1, None);
            if (3..7).contains(&k) {
                assert_eq!(
                    (c.action, c.source),
                    (4, action_source::RULE_ONE),
                    "the rule acts in anomalies"
                );
            } else {
                assert_eq!(c.source, action_source::POLICY);
            }
        }
        l.end_episode(1.0);
        // 10 steps: transitions 0,1,2 and 7,8,9 were network-decided in normal states.
        assert_eq!(l.replay.len(), 6);
        assert_eq!(l.stats.withheld, 4);
    }

    #[test]
    fn the_store_all_flag_keeps_rule_transitions_too() {
        let mut l = learner(true);
        for k in 0..10 {
            let d = if (3..7).contains(&k) {
                decision(mode::ANOMALY, 4)
            } else {
                decision(mode::NORMAL, NO_ACTION)
            };
            l.step(&d, 0.1, None);
        }
        l.end_episode(1.0);
        assert_eq!(l.replay.len(), 10);
    }

    #[test]
    fn epsilon_decays_linearly_to_its_floor() {
        let mut l = learner(false);
        assert_eq!(l.epsilon(), 1.0);
        l.stats.env_steps = l.cfg.epsilon_decay_steps / 2;
        assert!((l.epsilon() - 0.525).abs() < 1e-3);
        l.stats.env_steps = l.cfg.epsilon_decay_steps * 3;
        assert!((l.epsilon() - 0.05).abs() < 1e-6);
    }

    /// Learning from the first 32 stored transitions, with no bootstrap.
    fn fixed_buffer_config() -> TrainConfig {
        TrainConfig {
            learn_start: 32,
            learning_rate: 1e-3,
            gamma: 0.0,
            ..TrainConfig::default()
        }
    }

    /// A small learner that learns from the first 32 stored transitions, with no bootstrap.
    fn fixed_buffer_learner(seed: u64) -> Learner {
        let net = QNetwork::new(&[POLICY_STATE_DIM, 16, NUM_ACTIONS], seed);
        Learner::new(net, fixed_buffer_config())
    }

    #[test]
    fn learning_lowers_the_td_error_on_a_fixed_buffer() {
        let mut l = fixed_buffer_learner(2);
        let mut s = vec![0.0f32; POLICY_STATE_DIM];
        for k in 0..64 {
            // Two kinds of state, told apart by their first 100 features.
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            s[..100].fill(sign);
            l.replay.push(
                &s,
                (k % 3) as u8,
                if k % 2 == 0 { 1.0 } else { -1.0 },
                &s,
                true,
                NO_ACTION,
            );
        }
        let first = l.train_step().unwrap();
        let mut last = first;
        for _ in 0..500 {
            last = l.train_step().unwrap();
        }
        assert!(last < first * 0.5, "loss {first} -> {last}");
    }

    #[test]
    fn guided_steps_take_the_reference_action_and_are_marked_as_demonstrations() {
        let mut l = small_learner(TrainConfig {
            guide_start: 1.0,
            guide_decay_steps: 1_000_000,
            learn_start: 1_000_000,
            ..TrainConfig::default()
        });
        for _ in 0..20 {
            let c = l.step(&decision(mode::NORMAL, NO_ACTION), 0.0, Some(7));
            assert!(c.guided && !c.explored);
            assert_eq!((c.action, c.source), (7, action_source::POLICY));
        }
        // No reference action for this frame: an ordinary epsilon-greedy step.
        let c = l.step(&decision(mode::NORMAL, NO_ACTION), 0.0, None);
        assert!(!c.guided);
        // A rule in force wins over guidance.
        let c = l.step(&decision(mode::ANOMALY, 4), 0.0, Some(7));
        assert_eq!(
            (c.action, c.source, c.guided),
            (4, action_source::RULE_ONE, false)
        );
        l.end_episode(0.0);
        assert_eq!(l.stats.guided, 20);
        assert!(l.replay.label[..20].iter().all(|&d| d == 7));
        assert_eq!(l.replay.label[20], NO_ACTION);
    }

    #[test]
    fn with_label_all_states_the_agents_own_steps_carry_the_reference_action_too() {
        for label_all_states in [false, true] {
            let mut l = small_learner(TrainConfig {
                guide_start: 0.0,
                label_all_states,
                learn_start: 1_000_000,
                ..TrainConfig::default()
            });
            for _ in 0..10 {
                let c = l.step(&decision(mode::NORMAL, NO_ACTION), 0.0, Some(3));
                assert!(!c.guided);
            }
            // A rule step is withheld (COF) whatever its label would be.
            l.step(&decision(mode::ANOMALY, 4), 0.0, Some(3));
            l.end_episode(0.0);
            assert_eq!(l.replay.len(), 10);
            let want = if label_all_states { 3 } else { NO_ACTION };
            assert!(
                l.replay.label[..10].iter().all(|&x| x == want),
                "label_all_states {label_all_states}: {:?}",
                &l.replay.label[..10]
            );
        }
    }

    #[test]
    fn the_demonstration_margin_makes_the_reference_action_greedy() {
        let mut l = fixed_buffer_learner(3);
        // Two kinds of state with different reference actions and no reward at all: only the
        // margin loss can tell the actions apart. The action taken is another one (0), as on
        // the agent's own steps with `label_all_states`: the label is what is taught.
        let mut s = vec![0.0f32; POLICY_STATE_DIM];
        for k in 0..64 {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            s[..100].fill(sign);
            let label = if k % 2 == 0 { 2 } else { 9 };
            l.replay.push(&s, 0, 0.0, &s, true, label);
        }
        for _ in 0..300 {
            l.train_step();
        }
        let mut scratch = l.online.scratch();
        for (sign, want) in [(1.0f32, 2usize), (-1.0, 9)] {
            s[..100].fill(sign);
            let (best, _) = argmax(l.online.forward(&s, &mut scratch));
            assert_eq!(best, want, "state {sign}");
        }
    }
    #[test]
    fn with_no_td_term_the_rewards_change_nothing_and_the_labels_are_learned() {
        // The same buffer twice but for the rewards of the agent's own action (0): 0 and 5.
        // With `td_weight = 0` the two networks end bit for bit the same and greedy on the
        // labels (2 and 9); with the TD term the rewards move the values apart.
        let run = |td_weight: f32, reward: f32| {
            let net = QNetwork::new(&[POLICY_STATE_DIM, 16, NUM_ACTIONS], 3);
            let mut l = Learner::new(
                net,
                TrainConfig {
                    td_weight,
                    ..fixed_buffer_config()
                },
            );
            let mut s = vec![0.0f32; POLICY_STATE_DIM];
            for k in 0..64 {
                let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
                s[..100].fill(sign);
                let label = if k % 2 == 0 { 2 } else { 9 };
                l.replay.push(&s, 0, reward, &s, true, label);
            }
            for _ in 0..300 {
                l.train_step();
            }
            let mut scratch = l.online.scratch();
            [1.0f32, -1.0].map(|sign| {
                s[..100].fill(sign);
                l.online.forward(&s, &mut scratch).to_vec()
            })
        };
        let (a, b) = (run(0.0, 0.0), run(0.0, 5.0));
        assert_eq!(a, b, "imitation alone does not see the reward");
        assert_eq!([argmax(&a[0]).0, argmax(&a[1]).0], [2, 9]);
        assert_ne!(run(1.0, 0.0), run(1.0, 5.0), "the DQN does");
    }

    #[test]
    fn the_teacher_scores_an_action_by_how_close_its_move_is_to_its_own() {
        use FlightAction as A;
        let score = |a: A, b: A| teacher_score(a.index(), b.index());
        assert_eq!(score(A::Left, A::Left), 1.0);
        assert_eq!(score(A::Left, A::Right), -1.0);
        assert_eq!(score(A::Forward, A::Left), 0.0);
        assert_eq!(score(A::RotateLeft, A::Up), 0.0);
        assert!((score(A::Forward, A::UpLeft) - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6);
        assert_eq!(teacher_score(A::Left.index(), NO_ACTION), 0.0);
    }

    #[test]
    fn the_teachers_evaluation_of_the_students_own_action_is_part_of_its_reward() {
        let mut l = small_learner(TrainConfig {
            teacher_reward: 0.5,
            learn_start: 1_000_000,
            ..TrainConfig::default()
        });
        let reference = FlightAction::Forward.index();
        let mut taken = Vec::new();
        for _ in 0..30 {
            taken.push(
                l.step(&decision(mode::NORMAL, NO_ACTION), 0.1, Some(reference))
                    .action,
            );
        }
        // A frame without a reference: no evaluation.
        taken.push(l.step(&decision(mode::NORMAL, NO_ACTION), 0.1, None).action);
        l.end_episode(0.1);
        assert_eq!(l.replay.len(), 31);
        for (i, &a) in taken.iter().enumerate() {
            let teacher = if i < 30 {
                0.5 * teacher_score(a, reference)
            } else {
                0.0
            };
            assert!(
                (l.replay.r[i] - (0.1 + teacher)).abs() < 1e-6,
                "step {i}: action {a}, reward {}",
                l.replay.r[i]
            );
            assert_eq!(
                l.replay.label[i], NO_ACTION,
                "the margin's label is not set"
            );
            let want = if i < 30 { reference } else { NO_ACTION };
            assert_eq!(l.replay.teacher[i], want, "step {i}: the teacher's action");
        }
        assert_eq!(l.stats.evaluated, 30);
        assert_eq!(
            l.stats.agreed,
            taken[..30].iter().filter(|&&a| a == reference).count() as u64
        );
        assert!(taken.iter().any(|&a| a != reference), "epsilon 1 explores");
    }

    #[test]
    fn the_teachers_distribution_peaks_at_its_own_action_and_shuns_the_opposite() {
        let p = teacher_distribution(FlightAction::Forward.index(), 0.25);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let (best, _) = argmax(&p);
        assert_eq!(best as u8, FlightAction::Forward.index());
        assert!(p[FlightAction::UpLeft as usize] > p[FlightAction::Left as usize]);
        assert!(p[FlightAction::Back as usize] < p[FlightAction::Left as usize]);
    }

    #[test]
    fn the_teachers_evaluation_alone_makes_its_action_the_students_greedy_one() {
        // Two kinds of state with different teacher actions, no environment reward: the
        // student explores (epsilon 1) and learns from the teacher's evaluation only, as a
        // reward (TD) or as a distribution to match (distillation).
        for (teacher_reward, teacher_distill) in [(1.0, 0.0), (0.0, 1.0)] {
            the_teacher_alone_teaches(teacher_reward, teacher_distill);
        }
    }

    fn the_teacher_alone_teaches(teacher_reward: f32, teacher_distill: f32) {
        let net = QNetwork::new(&[POLICY_STATE_DIM, 16, NUM_ACTIONS], 4);
        let mut l = Learner::new(
            net,
            TrainConfig {
                teacher_reward,
                teacher_distill,
                gamma: 0.0,
                learn_start: 64,
                learning_rate: 1e-3,
                epsilon_decay_steps: 1_000_000,
                map_reward: MapRewardWeights {
                    contrast: 0.0,
                    pseudo: 0.0,
                },
                ..TrainConfig::default()
            },
        );
        let kinds = [
            (1.0f32, FlightAction::Left),
            (-1.0, FlightAction::RotateRight),
        ];
        let mut d = decision(mode::NORMAL, NO_ACTION);
        for k in 0..3000 {
            let (sign, teacher) = kinds[k % 2];
            d.policy_state[..100].fill(sign);
            l.step(&d, 0.0, Some(teacher.index()));
            l.learn_if_due();
        }
        let mut scratch = l.online.scratch();
        let mut input = Box::new([0.0f32; POLICY_STATE_DIM]);
        for (sign, teacher) in kinds {
            d.policy_state[..100].fill(sign);
            normalise_state(&d.policy_state, &mut input);
            let (best, _) = argmax(l.online.forward(&input[..], &mut scratch));
            assert_eq!(
                best as u8,
                teacher.index(),
                "state {sign}, reward {teacher_reward}, distillation {teacher_distill}"
            );
        }
    }

    #[test]
    fn the_transformer_trains_in_the_same_learner() {
        use crate::transformer::{TransformerConfig, TransformerQ};
        let cfg = TransformerConfig {
            d_model: 16,
            heads: 2,
            blocks: 1,
            ff: 16,
            head_hidden: 16,
        };
        let net = TransformerQ::new(&cfg, NUM_ACTIONS, 2).unwrap();
        let mut l = Learner::new(net, fixed_buffer_config());
        let mut s = vec![0.0f32; POLICY_STATE_DIM];
        for k in 0..64 {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            s[..100].fill(sign);
            let label = if k % 2 == 0 { 2 } else { 9 };
            l.replay.push(&s, (k % 3) as u8, sign, &s, true, label);
        }
        let first = l.train_step().unwrap();
        let mut last = first;
        for _ in 0..300 {
            last = l.train_step().unwrap();
        }
        assert!(last < first * 0.5, "loss {first} -> {last}");
        let mut scratch = l.online.scratch();
        for (sign, want) in [(1.0f32, 2usize), (-1.0, 9)] {
            s[..100].fill(sign);
            let (best, _) = argmax(l.online.forward(&s, &mut scratch));
            assert_eq!(best, want, "state {sign}: the margin's label is greedy");
        }
    }
}
