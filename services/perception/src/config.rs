//! Configuration of the semantic feature cognition (SFC). Everything the paper leaves open
//! (the feature itself, the threshold, the window scales) is a field here; the defaults are
//! the values docs/perception.md measured and explains.

use serde::{Deserialize, Serialize};

/// Which hand-made feature stands in for the paper's CNN extractors (APEN, TAdaCNN).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureKind {
    /// Hue/saturation histogram (soft hue bins, achromatic pixels binned by value) together
    /// with a rotation-invariant gradient descriptor (flat share, edge share and the DFT
    /// magnitudes of the gradient-orientation histogram).
    HsGradient,
    /// The hue/saturation histogram alone. The default: as accurate as `hs_gradient` on the
    /// test sets, with a wider target/ground margin, at half the cost.
    Hs,
    /// A joint RGB histogram, `rgb_bins` levels per channel (an alternative, for comparison).
    Rgb,
}

/// The `[stage]` section of the perception stage's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    /// Similarity below which a block becomes 0 (paper, Results: "the similarity value of each
    /// small image ... is lower than the threshold value", so a hidden target gives the
    /// all-zero map). Default 0.65.
    pub threshold: f32,
    /// The feature. Default `hs` (docs/perception.md compares the three).
    pub feature: FeatureKind,
    /// Hue bins (soft, linear between neighbouring bin centres). Default 12.
    pub hue_bins: usize,
    /// Saturation bins for chromatic pixels. Default 3.
    pub saturation_bins: usize,
    /// Value bins for achromatic pixels (grey, black, white). Default 4.
    pub gray_bins: usize,
    /// Pixels with saturation below this are achromatic (their hue is noise). Default 0.15.
    pub min_saturation: f32,
    /// Pixels with value (max channel / 255) below this are achromatic. Default 0.15.
    pub min_value: f32,
    /// Levels per channel of the joint RGB histogram (feature `rgb` only). Default 4.
    pub rgb_bins: usize,
    /// Gradient-orientation bins over 360 degrees (even; soft binning). Default 8.
    pub orientation_bins: usize,
    /// Luma gradient magnitude (central differences, 0..255 luma) at which a pixel counts as
    /// a full edge; weaker gradients count partly as flat. Default 40.
    pub gradient_clip: f32,
    /// Weight of the colour part in the cosine, 0..1; the gradient part gets the rest, so the
    /// score is `colour_weight * cos_colour + (1 - colour_weight) * cos_gradient`.
    /// Default 0.85.
    pub colour_weight: f32,
    /// Power applied to histogram entries before the cosine (0.5 = Hellinger / Bhattacharyya,
    /// 1 = plain histograms). Default 0.5.
    pub histogram_power: f32,
    /// Sample every `pixel_step`-th pixel of a frame in x and y (1 = every pixel); gradients
    /// are central differences on the sampling grid. Templates always use every pixel.
    /// Default 1.
    pub pixel_step: usize,
    /// Histogram cells per block side (the integral-histogram resolution). Default 4.
    pub cells_per_block: usize,
    /// Window sizes, in blocks, whose features are compared with the templates; each block's
    /// value is the best over its windows. Windows up to one block slide inside the block in
    /// steps of one cell; larger ones are centred on the block. Default [0.5, 1, 2, 3].
    pub window_blocks: Vec<f32>,
    /// How much a window larger than a block counts for that block: the block's value is
    /// `max(own, (1 - context_weight) * own + context_weight * large)`, `own` being its best
    /// window of at most one block. 1 = plain maximum over all windows (a neighbour whose
    /// large window contains a small target ties with the target's block); 0 = ignore larger
    /// windows. Default 0.5.
    pub context_weight: f32,
    /// Edge suppression: a block loses `edge_suppression` times the amount by which a
    /// neighbour's best window larger than a block matches better than its own, so a target
    /// spanning several blocks peaks at its centre block, not at an edge block whose
    /// sub-block windows happen to match as well. 0 = off. Default 0.5.
    pub edge_suppression: f32,
    /// Background weighting of colour bins (a corrected background-weighted histogram): a
    /// bin that holds more than `background_share / colour_bins` of the whole frame is
    /// down-weighted in proportion, in the frame's windows and in the templates alike, so
    /// the ground's own colours stop making every block look like the target. 0 = off.
    /// Default 1.
    pub background_share: f32,
    /// Exponent of the background weight (`(fair / share)^background_exponent` for a bin
    /// above its fair share): 1 = full correction, smaller = gentler. Default 1.
    pub background_exponent: f32,
    /// Apply the background weights to the frame's windows too (true), or to the templates
    /// only (false, the original background-weighted histogram). Default false.
    pub weigh_windows: bool,
    /// Describe each window (and template) by two colour histograms, of its centre (the
    /// middle half in each axis) and of its surround, instead of one: a rotation-invariant
    /// layout that tells a whole target from a part of it. Default false (docs/perception.md).
    pub centre_surround: bool,
    /// Gaussian centre weighting of template pixels, sigma as a fraction of the template's
    /// side (0 = uniform). Down-weights the ground around the target in a template crop.
    /// Default 0.15.
    pub template_sigma: f32,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            threshold: 0.65,
            feature: FeatureKind::Hs,
            hue_bins: 12,
            saturation_bins: 3,
            gray_bins: 4,
            min_saturation: 0.15,
            min_value: 0.15,
            rgb_bins: 4,
            orientation_bins: 8,
            gradient_clip: 40.0,
            colour_weight: 0.85,
            histogram_power: 0.5,
            pixel_step: 1,
            cells_per_block: 4,
            window_blocks: vec![0.5, 1.0, 2.0, 3.0],
            context_weight: 0.5,
            edge_suppression: 0.5,
            background_share: 1.0,
            background_exponent: 1.0,
            weigh_windows: false,
            centre_surround: false,
            template_sigma: 0.15,
        }
    }
}

/// Why a configuration cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} = {value}: {reason}")]
    OutOfRange {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
}

fn out_of_range(field: &'static str, value: impl ToString, reason: &'static str) -> ConfigError {
    ConfigError::OutOfRange {
        field,
        value: value.to_string(),
        reason,
    }
}

impl PerceptionConfig {
    /// Checks every field; the engine refuses a configuration that fails.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.threshold.is_finite() && (0.0..=1.0).contains(&self.threshold)) {
            return Err(out_of_range(
                "threshold",
                self.threshold,
                "must be in 0..=1",
            ));
        }
        if !(1..=64).contains(&self.hue_bins) {
            return Err(out_of_range("hue_bins", self.hue_bins, "must be 1..=64"));
        }
        if !(1..=8).contains(&self.saturation_bins) {
            return Err(out_of_range(
                "saturation_bins",
                self.saturation_bins,
                "must be 1..=8",
            ));
        }
        if !(1..=16).contains(&self.gray_bins) {
            return Err(out_of_range("gray_bins", self.gray_bins, "must be 1..=16"));
        }
        if !(0.0..1.0).contains(&self.min_saturation) {
            return Err(out_of_range(
                "min_saturation",
                self.min_saturation,
                "must be in 0..1",
            ));
        }
        if !(0.0..1.0).contains(&self.min_value) {
            return Err(out_of_range("min_value", self.min_value, "must be in 0..1"));
        }
        if !(2..=8).contains(&self.rgb_bins) {
            return Err(out_of_range("rgb_bins", self.rgb_bins, "must be 2..=8"));
        }
        if self.colour_bins() > 1024 {
            return Err(out_of_range(
                "hue_bins",
                self.colour_bins(),
                "colour bins (hue x saturation + grey, or rgb^3) must be at most 1024",
            ));
        }
        if !(2..=36).contains(&self.orientation_bins) || !self.orientation_bins.is_multiple_of(2) {
            return Err(out_of_range(
                "orientation_bins",
                self.orientation_bins,
                "must be even and 2..=36",
            ));
        }
        if !(self.gradient_clip.is_finite() && self.gradient_clip > 0.0) {
            return Err(out_of_range(
                "gradient_clip",
                self.gradient_clip,
                "must be > 0",
            ));
        }
        if !(0.0..=1.0).contains(&self.colour_weight) {
            return Err(out_of_range(
                "colour_weight",
                self.colour_weight,
                "must be in 0..=1",
            ));
        }
        if !(self.histogram_power > 0.0 && self.histogram_power <= 1.0) {
            return Err(out_of_range(
                "histogram_power",
                self.histogram_power,
                "must be in (0, 1]",
            ));
        }
        if !(1..=8).contains(&self.pixel_step) {
            return Err(out_of_range("pixel_step", self.pixel_step, "must be 1..=8"));
        }
        if !(1..=8).contains(&self.cells_per_block) {
            return Err(out_of_range(
                "cells_per_block",
                self.cells_per_block,
                "must be 1..=8",
            ));
        }
        if self.window_blocks.is_empty() || self.window_blocks.len() > 8 {
            return Err(out_of_range(
                "window_blocks",
                format!("{:?}", self.window_blocks),
                "needs 1..=8 sizes",
            ));
        }
        if let Some(bad) = self
            .window_blocks
            .iter()
            .find(|s| !(s.is_finite() && **s > 0.0 && **s <= 5.0))
        {
            return Err(out_of_range(
                "window_blocks",
                bad,
                "each size must be in (0, 5] blocks",
            ));
        }
        if !self
            .window_blocks
            .iter()
            .any(|s| (s * self.cells_per_block as f32).round() <= self.cells_per_block as f32)
        {
            return Err(out_of_range(
                "window_blocks",
                format!("{:?}", self.window_blocks),
                "needs at least one size of at most one block",
            ));
        }
        if !(0.0..=1.0).contains(&self.context_weight) {
            return Err(out_of_range(
                "context_weight",
                self.context_weight,
                "must be in 0..=1",
            ));
        }
        if !(self.edge_suppression.is_finite() && (0.0..=2.0).contains(&self.edge_suppression)) {
            return Err(out_of_range(
                "edge_suppression",
                self.edge_suppression,
                "must be in 0..=2",
            ));
        }
        if !(self.background_share.is_finite() && self.background_share >= 0.0) {
            return Err(out_of_range(
                "background_share",
                self.background_share,
                "must be >= 0",
            ));
        }
        if !(self.background_exponent.is_finite()
            && (0.0..=2.0).contains(&self.background_exponent))
        {
            return Err(out_of_range(
                "background_exponent",
                self.background_exponent,
                "must be in 0..=2",
            ));
        }
        if !(self.template_sigma.is_finite() && self.template_sigma >= 0.0) {
            return Err(out_of_range(
                "template_sigma",
                self.template_sigma,
                "must be >= 0",
            ));
        }
        Ok(())
    }

    /// Entries of the colour histogram.
    pub fn colour_bins(&self) -> usize {
        match self.feature {
            FeatureKind::HsGradient | FeatureKind::Hs => {
                self.hue_bins * self.saturation_bins + self.gray_bins
            }
            FeatureKind::Rgb => self.rgb_bins * self.rgb_bins * self.rgb_bins,
        }
    }

    /// Whether the gradient part is used.
    pub fn uses_gradient(&self) -> bool {
        self.feature == FeatureKind::HsGradient
    }
}
