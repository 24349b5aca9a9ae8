//! The memory stage: the paper's sequential cognitive memory (SCM; Results, "The CEL framework
//! for the anomaly active target tracking task", Fig. 2b, and Fig. 6a).
//!
//! S_t^raw (a 15x15 similarity map) goes through peak cognition (m_t), joins a sequential
//! memory of the last k + 1 = 5 steps (maps, peaks, UAV poses and cameras), and fake peak
//! elimination queries the current peaks against the history projected into the current view,
//! so that the true target's cumulative similarity grows while transient distractors and noise
//! decay. The output is `shared_types::FusedState`: S_t, m_t, the history s_h, p_h, m_h, the
//! tracked peaks with their cumulative similarity and the landmark Rule 2 returns to.
//!
//! No transport code here: `main.rs` wires [`SequentialMemory::update`] to the runtime. See
//! docs/memory.md for the formulas, the configuration and the measurements.

pub mod config;
pub mod eval;
pub mod memory;
pub mod peaks;
pub mod projection;
pub mod synthetic;

pub use config::{ConfigError, MemoryConfig, PeakConfig};
pub use eval::{evaluate_sequence, score_map, EvalConfig, SequenceMetrics};
pub use memory::{
    MemoryError, MemoryStats, ResetReason, SequentialMemory, TrackInfo, UpdateStats, TRACK_CAPACITY,
};
pub use peaks::{arg_max, for_each_peak, peak_cognition};
pub use projection::{GeometryError, View};
