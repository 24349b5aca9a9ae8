//! Semantic feature cognition (SFC) of the CEL pipeline (paper, Results, "The CEL framework for
//! the anomaly active target tracking task"; Methods, "Semantic similarity map"): the raw
//! observation image X_t is gridded into 15 x 15 blocks, features are extracted from every
//! block and from every target template, and their cosine similarities form the semantic
//! similarity map S_t^raw = M(s_t).
//!
//! The paper's extractors are CNNs (APEN, TAdaCNN); this crate uses colour histograms
//! (hue/saturation by default, optionally with a rotation-invariant gradient descriptor) that
//! survive the scale and viewpoint changes of a UAV, measured in docs/perception.md. No
//! transport code lives here: `main.rs` wires [`SimilarityEngine`] to the stage runtime.
//!
//! Use: [`SimilarityEngine::new`] with a [`PerceptionConfig`], then
//! [`SimilarityEngine::set_templates`] (or [`SimilarityEngine::set_template_images`]), then
//! [`SimilarityEngine::compute`] per frame `(rgb, width, height, stride)`. An evaluation compares
//! [`FrameStats::peak_block`] (or the arg-max of the map) with a truth block.

pub mod config;
mod features;
pub mod ppm;
pub mod sfc;
pub mod synthetic;
pub mod truth_map;
pub mod wiring;

pub use config::{ConfigError, FeatureKind, PerceptionConfig};
pub use sfc::{
    FrameStats, PerceptionError, SimilarityEngine, TemplateError, TemplateStats, TemplateView,
};
