//! The training checkpoint: everything a training run has that its weights file does not, so
//! that a run stopped at an episode's end goes on exactly as if it had never stopped
//! (`cel train --continue`, docs/policy.md "Stopping and going on").
//!
//! A weights file (`policy-latest.celq`) holds only the online network. Going on from it alone
//! restarts Adam's moments, empties the replay buffer, forgets the target network and sets
//! epsilon and the guide back to their start. This file holds all of it: both networks, Adam's
//! update count and moments, the replay buffer slot by slot, the exploration generator, the
//! learner's counters (the schedules run on them) and the training record's running state
//! (episodes done, the rewards the 1000-episode average is taken over).
//!
//! Layout (little endian), format version 1: magic `CELTRAIN`, format version u32, payload
//! length u64, FNV-1a 64 of the payload u64, then the payload: episodes done u32, the reward
//! history (count u32, f32s), the online and the target network (each a weights file,
//! length-prefixed u64), Adam (update count u64, parameter count u64, the first and the second
//! moments as f32s), the generator's state u64, the counters, the replay buffer (capacity,
//! length, next slot as u64, then the occupied slots column by column).
//!
//! Beside it goes a small JSON file with the counters a supervisor needs without reading the
//! payload (`trainer-latest.json`: episodes, environment and gradient steps, replay length).

use crate::dqn::Learner;
use crate::model::QModel;
use crate::weights::fnv1a;
use std::path::{Path, PathBuf};

pub const MAGIC: &[u8; 8] = b"CELTRAIN";
pub const FORMAT_VERSION: u32 = 1;
/// The checkpoint a training policy writes beside `policy-latest.celq`.
pub const LATEST: &str = "trainer-latest.celt";
/// Its counters as JSON, for the supervisor.
pub const LATEST_SUMMARY: &str = "trainer-latest.json";

/// Why a checkpoint could not be written or was refused. A refused file changes nothing.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a CEL training checkpoint (bad magic)")]
    BadMagic { path: String },
    #[error(
        "{path}: checkpoint format version {found}, this build reads version {FORMAT_VERSION}"
    )]
    Version { path: String, found: u32 },
    #[error("{path}: truncated: {why}")]
    Truncated { path: String, why: String },
    #[error(
        "{path}: checksum mismatch (file corrupt): stored {stored:016x}, computed {computed:016x}"
    )]
    Checksum {
        path: String,
        stored: u64,
        computed: u64,
    },
    #[error("{path}: does not fit this training run: {why}")]
    Mismatch { path: String, why: String },
}

/// The training record's running state a checkpoint carries.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordState {
    /// Episodes finished (rows of training.csv) when the checkpoint was written.
    pub episodes: u32,
    /// Their rewards, oldest first (at most the last 1000).
    pub history: Vec<f32>,
}

/// Appends little-endian values to a buffer.
#[derive(Default)]
pub(crate) struct Writer {
    pub(crate) buf: Vec<u8>,
}

impl Writer {
    pub(crate) fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn u64(&mut self, v: u64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn f32(&mut self, v: f32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn f64(&mut self, v: f64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn f32s(&mut self, v: &[f32]) {
        self.buf.reserve(v.len() * 4);
        for x in v {
            self.f32(*x);
        }
    }
    pub(crate) fn bytes(&mut self, v: &[u8]) {
        self.u64(v.len() as u64);
        self.buf.extend_from_slice(v);
    }
}

/// Reads little-endian values; every read says what was missing.
pub(crate) struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(b: &'a [u8]) -> Reader<'a> {
        Reader { b, at: 0 }
    }
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let Some(end) = end else {
            return Err(format!(
                "{what}: {n} bytes wanted at offset {}, {} left",
                self.at,
                self.b.len() - self.at
            ));
        };
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    pub(crate) fn u32(&mut self, what: &str) -> Result<u32, String> {
        let s = self.take(4, what)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    pub(crate) fn u64(&mut self, what: &str) -> Result<u64, String> {
        let s = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Ok(u64::from_le_bytes(a))
    }
    /// A count or length, which must fit in what is left (each item at least `item` bytes).
    pub(crate) fn len(&mut self, item: usize, what: &str) -> Result<usize, String> {
        let n = self.u64(what)?;
        let left = (self.b.len() - self.at) as u64;
        if n.saturating_mul(item.max(1) as u64) > left {
            return Err(format!(
                "{what}: {n} items of {item} bytes, {left} bytes left"
            ));
        }
        Ok(n as usize)
    }
    pub(crate) fn f32(&mut self, what: &str) -> Result<f32, String> {
        let s = self.take(4, what)?;
        Ok(f32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    pub(crate) fn f64(&mut self, what: &str) -> Result<f64, String> {
        Ok(f64::from_bits(self.u64(what)?))
    }
    pub(crate) fn f32s(&mut self, n: usize, what: &str) -> Result<Vec<f32>, String> {
        let s = self.take(n * 4, what)?;
        Ok(s.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
    pub(crate) fn f32s_into(&mut self, out: &mut [f32], what: &str) -> Result<(), String> {
        let s = self.take(out.len() * 4, what)?;
        for (o, c) in out.iter_mut().zip(s.chunks_exact(4)) {
            *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        Ok(())
    }
    pub(crate) fn bytes(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.len(1, what)?;
        self.take(n, what)
    }
    pub(crate) fn raw(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        self.take(n, what)
    }
    /// Bytes not read yet.
    pub(crate) fn remaining(&self) -> usize {
        self.b.len() - self.at
    }
    pub(crate) fn is_at_end(&self) -> bool {
        self.at == self.b.len()
    }
}

/// The checkpoint's bytes.
pub fn to_bytes<N: QModel>(learner: &Learner<N>, record: &RecordState) -> Vec<u8> {
    let mut p = Writer::default();
    p.u32(record.episodes);
    p.u32(record.history.len() as u32);
    p.f32s(&record.history);
    learner.encode_state(&mut p);
    let mut out = Vec::with_capacity(p.buf.len() + 28);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(p.buf.len() as u64).to_le_bytes());
    out.extend_from_slice(&fnv1a(&p.buf).to_le_bytes());
    out.extend_from_slice(&p.buf);
    out
}

/// Sets `learner` to the checkpoint in `b` (named `path` in errors) and returns the record's
/// state. The learner keeps its configuration (learning rate, batch, schedules' lengths): a
/// run may go on with other settings. On any error the learner is left as it was.
pub fn from_bytes<N: QModel>(
    path: &str,
    b: &[u8],
    learner: &mut Learner<N>,
) -> Result<RecordState, CheckpointError> {
    let path_s = path.to_string();
    if b.len() < 8 || &b[..8] != MAGIC {
        return Err(CheckpointError::BadMagic { path: path_s });
    }
    let truncated = |why: String| CheckpointError::Truncated {
        path: path.to_string(),
        why,
    };
    let mut head = Reader::new(&b[8..]);
    let version = head.u32("format version").map_err(truncated)?;
    if version != FORMAT_VERSION {
        return Err(CheckpointError::Version {
            path: path_s,
            found: version,
        });
    }
    let len = head.u64("payload length").map_err(truncated)?;
    let stored = head.u64("checksum").map_err(truncated)?;
    let payload = &b[28.min(b.len())..];
    if payload.len() as u64 != len {
        return Err(truncated(format!(
            "a payload of {len} bytes announced, {} found",
            payload.len()
        )));
    }
    let computed = fnv1a(payload);
    if stored != computed {
        return Err(CheckpointError::Checksum {
            path: path_s,
            stored,
            computed,
        });
    }
    let mismatch = |why: String| CheckpointError::Mismatch {
        path: path.to_string(),
        why,
    };
    let mut r = Reader::new(payload);
    let episodes = r.u32("episodes").map_err(mismatch)?;
    let n = r.u32("reward history length").map_err(mismatch)? as usize;
    let history = r.f32s(n, "reward history").map_err(mismatch)?;
    let restored = learner.decode_state(path, &mut r).map_err(mismatch)?;
    if !r.is_at_end() {
        return Err(mismatch("bytes left over after the replay buffer".into()));
    }
    learner.restore(restored).map_err(mismatch)?;
    Ok(RecordState { episodes, history })
}

/// The counters file written beside a checkpoint.
fn summary_json<N: QModel>(learner: &Learner<N>, record: &RecordState) -> String {
    let s = learner.stats;
    format!(
        "{{\n  \"format\": {FORMAT_VERSION},\n  \"episodes\": {},\n  \"env_steps\": {},\n  \"gradient_steps\": {},\n  \"replay\": {},\n  \"architecture\": \"{}\"\n}}\n",
        record.episodes,
        s.env_steps,
        s.gradient_steps,
        learner.replay.len(),
        N::ARCHITECTURE.name()
    )
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    crate::weights::write_atomically(path, bytes).map_err(|source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Writes the checkpoint to `path` and its counters to [`summary_path`]`(path)`, each
/// atomically (a temporary file, then a rename): a reader sees the old file or the new one.
pub fn save<N: QModel>(
    path: &Path,
    learner: &Learner<N>,
    record: &RecordState,
) -> Result<(), CheckpointError> {
    write_atomically(path, &to_bytes(learner, record))?;
    write_atomically(
        &summary_path(path),
        summary_json(learner, record).as_bytes(),
    )
}

/// Where the counters of the checkpoint at `path` go: the same name with `.json`
/// ([`LATEST_SUMMARY`] for [`LATEST`]).
pub fn summary_path(path: &Path) -> PathBuf {
    path.with_extension("json")
}

/// Reads the checkpoint at `path` into `learner` (see [`from_bytes`]).
pub fn load<N: QModel>(
    path: &Path,
    learner: &mut Learner<N>,
) -> Result<RecordState, CheckpointError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: p.clone(),
        source,
    })?;
    from_bytes(&p, &bytes, learner)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dqn::TrainConfig;
    use crate::qnet::QNetwork;
    use crate::transformer::{TransformerConfig, TransformerQ};
    use shared_types::{mode, Decision, Message, NO_ACTION, NUM_ACTIONS, POLICY_STATE_DIM};

    fn config(replay_capacity: usize) -> TrainConfig {
        TrainConfig {
            learn_start: 40,
            batch: 8,
            train_every: 2,
            target_sync: 7,
            replay_capacity,
            epsilon_decay_steps: 300,
            guide_start: 0.5,
            guide_decay_steps: 300,
            label_all_states: true,
            ..TrainConfig::default()
        }
    }

    fn mlp(replay_capacity: usize) -> Learner<QNetwork> {
        let net = QNetwork::new(&[POLICY_STATE_DIM, 8, NUM_ACTIONS], 1);
        Learner::new(net, config(replay_capacity))
    }

    /// One episode of `steps` decisions whose states and rewards depend on `episode`, every
    /// fifth in an anomaly with a rule action; the reference action varies.
    fn episode<N: QModel>(l: &mut Learner<N>, episode: u32, steps: u32) {
        l.reset_episode();
        for k in 0..steps {
            let mut d = Decision::zeroed();
            let anomalous = k % 5 == 4;
            d.mode = if anomalous {
                mode::ANOMALY
            } else {
                mode::NORMAL
            };
            d.rule = if anomalous {
                shared_types::rule::RULE_ONE
            } else {
                shared_types::rule::NONE
            };
            d.rule_action = if anomalous { 3 } else { NO_ACTION };
            for (i, v) in d.policy_state.iter_mut().enumerate().take(40) {
                *v = ((i as u32 * 7 + k * 3 + episode * 11) % 17) as f32 / 17.0;
            }
            let reward = ((k + episode) % 3) as f32 * 0.1;
            l.step(&d, reward, Some(((k + episode) % NUM_ACTIONS as u32) as u8));
            l.learn_if_due();
        }
        l.end_episode(0.5);
    }

    fn params<N: QModel>(l: &Learner<N>) -> Vec<u8> {
        crate::weights::to_bytes(&l.online, POLICY_STATE_DIM)
    }

    #[test]
    fn a_learner_restored_from_its_checkpoint_goes_on_exactly_as_one_that_never_stopped() {
        // The replay buffer wraps (capacity 150 < 3 x 80 steps), the target network is copied
        // several times and epsilon and the guide are mid-schedule at the checkpoint.
        let mut straight = mlp(150);
        let mut first = mlp(150);
        for e in 0..3 {
            episode(&mut straight, e, 80);
            episode(&mut first, e, 80);
        }
        let record = RecordState {
            episodes: 3,
            history: vec![1.0, 2.0, 3.0],
        };
        let bytes = to_bytes(&first, &record);
        // A fresh learner of another seed: everything it has must come from the file.
        let mut resumed = Learner::new(
            QNetwork::new(&[POLICY_STATE_DIM, 8, NUM_ACTIONS], 99),
            config(150),
        );
        assert_eq!(from_bytes("t.celt", &bytes, &mut resumed).unwrap(), record);
        assert_eq!(resumed.stats, first.stats);
        assert!(resumed.stats.gradient_steps > 14, "{:?}", resumed.stats);
        for e in 3..6 {
            episode(&mut straight, e, 80);
            episode(&mut resumed, e, 80);
        }
        assert_eq!(resumed.stats, straight.stats);
        assert_eq!(
            params(&resumed),
            params(&straight),
            "the same weights, bit for bit"
        );
        assert_eq!(resumed.epsilon(), straight.epsilon());
        assert_eq!(resumed.guide(), straight.guide());
    }

    #[test]
    fn a_transformer_learner_round_trips_through_its_checkpoint() {
        let cfg = TransformerConfig {
            d_model: 8,
            heads: 2,
            blocks: 1,
            ff: 16,
            head_hidden: 8,
        };
        let make = |seed| {
            Learner::new(
                TransformerQ::new(&cfg, NUM_ACTIONS, seed).unwrap(),
                config(100),
            )
        };
        let mut a = make(1);
        episode(&mut a, 0, 60);
        let bytes = to_bytes(&a, &RecordState::default());
        let mut b = make(2);
        from_bytes("t.celt", &bytes, &mut b).unwrap();
        assert_eq!(params(&b), params(&a));
        episode(&mut a, 1, 30);
        episode(&mut b, 1, 30);
        assert_eq!(params(&b), params(&a));
    }

    #[test]
    fn a_smaller_replay_buffer_keeps_the_newest_transitions() {
        let mut a = mlp(150);
        episode(&mut a, 0, 80);
        episode(&mut a, 1, 80);
        assert_eq!(
            a.replay.len(),
            128,
            "4 in 5 steps are stored, up to the capacity"
        );
        let bytes = to_bytes(&a, &RecordState::default());
        let mut small = mlp(50);
        from_bytes("t.celt", &bytes, &mut small).unwrap();
        assert_eq!(small.replay.len(), 50);
        let mut large = mlp(1000);
        from_bytes("t.celt", &bytes, &mut large).unwrap();
        assert_eq!(large.replay.len(), 128);
    }

    #[test]
    fn a_damaged_or_foreign_checkpoint_is_refused_and_changes_nothing() {
        let mut a = mlp(150);
        episode(&mut a, 0, 80);
        let bytes = to_bytes(&a, &RecordState::default());
        let mut fresh = mlp(150);
        let before = params(&fresh);
        let refuse = |b: &[u8], fresh: &mut Learner<QNetwork>| {
            from_bytes("run/trainer-latest.celt", b, fresh)
                .unwrap_err()
                .to_string()
        };
        let msg = refuse(&bytes[..bytes.len() - 10], &mut fresh);
        assert!(
            msg.contains("run/trainer-latest.celt") && msg.contains("truncated"),
            "{msg}"
        );
        let mut flipped = bytes.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 1;
        assert!(refuse(&flipped, &mut fresh).contains("checksum"));
        assert!(refuse(b"CELQNET\0 not this", &mut fresh).contains("bad magic"));
        let mut other_version = bytes.clone();
        other_version[8] = 9;
        assert!(refuse(&other_version, &mut fresh).contains("format version 9"));
        // Another network shape: named, both sides.
        let mut wide = Learner::new(
            QNetwork::new(&[POLICY_STATE_DIM, 16, NUM_ACTIONS], 1),
            config(150),
        );
        let msg = refuse(&bytes, &mut wide);
        assert!(
            msg.contains("[1524, 8, 12]") && msg.contains("[1524, 16, 12]"),
            "{msg}"
        );
        assert_eq!(params(&fresh), before, "nothing changed");
        assert_eq!(fresh.stats, mlp(150).stats);
        assert!(fresh.replay.is_empty());
    }

    #[test]
    fn saving_writes_the_checkpoint_and_its_counters_beside_it() {
        let dir = std::env::temp_dir().join(format!("cel-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut a = mlp(150);
        episode(&mut a, 0, 80);
        let path = dir.join(LATEST);
        let record = RecordState {
            episodes: 7,
            history: vec![0.5],
        };
        save(&path, &a, &record).unwrap();
        let json = std::fs::read_to_string(dir.join(LATEST_SUMMARY)).unwrap();
        assert!(json.contains("\"episodes\": 7"), "{json}");
        assert!(
            json.contains(&format!("\"env_steps\": {}", a.stats.env_steps)),
            "{json}"
        );
        let mut b = mlp(150);
        assert_eq!(load(&path, &mut b).unwrap(), record);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
