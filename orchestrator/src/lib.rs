//! The `cel` supervisor as a library: pipeline files, process supervision, runs, metrics,
//! status and cleanup, and the commands (`cmd`). The binary in `main.rs` is only its command
//! line.

pub mod bench;
pub mod chaos;
pub mod cleanup;
pub mod cmd;
pub mod conformance;
pub mod eval;
pub mod harness_error;
pub mod lost;
pub mod metrics;
pub mod pipeline;
pub mod plot;
pub mod replay;
pub mod run;
pub mod sim_render;
pub mod status;
pub mod supervisor;
pub mod switches;
pub mod train;
