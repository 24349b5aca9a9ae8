//! Scoring by altitude (an addition to the paper, docs/perception-eval.md, "In closed loop, by
//! altitude"): from Rule 1's watch at 30 m the target covers a fraction of a 32-pixel block and
//! its block's colour score falls below the threshold, while at the cruise altitude a smaller
//! window or a lower threshold lets look-alikes lead. The paper's learned extractors see the
//! target at every scale; here each frame is scored with the settings for the altitude it was
//! taken from (the frame's pose), by one of two engines that share the templates.

use crate::{
    ConfigError, FrameStats, PerceptionConfig, PerceptionError, SimilarityEngine, TemplateError,
    TemplateStats,
};
use shared_types::{Templates, GRID_CELLS};

/// The engine for frames below `above_m` and, with a `high_altitude` section, the one for
/// frames from there up.
pub struct AltitudeBands {
    low: SimilarityEngine,
    high: Option<(f32, SimilarityEngine)>,
}

impl AltitudeBands {
    /// Both engines from one configuration (its `high_altitude` section makes the second).
    pub fn new(config: PerceptionConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let high = match config.high_altitude_config() {
            Some((above_m, c)) => Some((above_m, SimilarityEngine::new(c)?)),
            None => None,
        };
        Ok(AltitudeBands {
            low: SimilarityEngine::new(config)?,
            high,
        })
    }

    /// Gives both engines the templates; the statistics are the base engine's.
    pub fn set_templates(&mut self, templates: &Templates) -> Result<TemplateStats, TemplateError> {
        if let Some((_, high)) = &mut self.high {
            high.set_templates(templates)?;
        }
        self.low.set_templates(templates)
    }

    /// [`SimilarityEngine::set_template_images`] on both engines.
    pub fn set_template_images(
        &mut self,
        images: &[crate::TemplateView<'_>],
    ) -> Result<TemplateStats, TemplateError> {
        if let Some((_, high)) = &mut self.high {
            high.set_template_images(images)?;
        }
        self.low.set_template_images(images)
    }

    /// The engine that scores a frame taken at `altitude_m`.
    pub fn engine_for(&mut self, altitude_m: f32) -> &mut SimilarityEngine {
        match &mut self.high {
            Some((above_m, high)) if altitude_m >= *above_m => high,
            _ => &mut self.low,
        }
    }

    /// [`SimilarityEngine::compute`] with the engine for `altitude_m`.
    #[allow(clippy::too_many_arguments)]
    pub fn compute(
        &mut self,
        altitude_m: f32,
        rgb: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        values: &mut [f32; GRID_CELLS],
        best_template: &mut [u8; GRID_CELLS],
    ) -> Result<FrameStats, PerceptionError> {
        self.engine_for(altitude_m)
            .compute(rgb, width, height, stride, values, best_template)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::HighAltitude;
    use crate::synthetic::{paste, target_sprite, template_image, terrain, Rng};

    #[test]
    fn frames_from_above_are_scored_with_the_high_altitude_settings_only() {
        let base = PerceptionConfig::default();
        let mut cfg = base.clone();
        cfg.high_altitude = Some(HighAltitude {
            above_m: 25.0,
            threshold: Some(0.999),
            window_blocks: None,
        });
        let mut bands = AltitudeBands::new(cfg).expect("valid");
        let mut plain = SimilarityEngine::new(base).expect("valid");
        let sprite = target_sprite(48);
        let template = template_image(&sprite, 64, 1.0, 0.0, &mut Rng::new(1));
        bands
            .set_template_images(&[template.template_view()])
            .expect("templates");
        plain
            .set_template_images(&[template.template_view()])
            .expect("templates");
        let mut frame = terrain(240, 240, &mut Rng::new(2));
        paste(&mut frame, &sprite, 120.0, 120.0, 0.8, 0.3);
        let (w, h, stride) = (frame.width, frame.height, frame.stride());
        let (mut v_plain, mut v_low, mut v_high) =
            ([0.0; GRID_CELLS], [0.0; GRID_CELLS], [0.0; GRID_CELLS]);
        let mut best = [0u8; GRID_CELLS];
        plain
            .compute(&frame.rgb, w, h, stride, &mut v_plain, &mut best)
            .expect("map");
        bands
            .compute(12.0, &frame.rgb, w, h, stride, &mut v_low, &mut best)
            .expect("map");
        bands
            .compute(30.0, &frame.rgb, w, h, stride, &mut v_high, &mut best)
            .expect("map");
        assert_eq!(
            v_low, v_plain,
            "below above_m the base settings score the frame"
        );
        let above = |v: &[f32]| v.iter().filter(|&&x| x > 0.0).count();
        assert!(
            above(&v_plain) > 0,
            "the target scores above the base threshold"
        );
        assert!(
            above(&v_high) < above(&v_plain),
            "from above_m the high threshold applies: {} vs {}",
            above(&v_high),
            above(&v_plain)
        );
    }

    #[test]
    fn a_bad_high_altitude_field_is_named_with_its_section() {
        let mut cfg = PerceptionConfig::default();
        cfg.high_altitude = Some(HighAltitude {
            above_m: 25.0,
            threshold: Some(1.5),
            window_blocks: None,
        });
        let e = AltitudeBands::new(cfg.clone()).err().expect("refused");
        assert!(e.to_string().contains("high_altitude.threshold"), "{e}");
        cfg.high_altitude = Some(HighAltitude {
            above_m: -1.0,
            threshold: None,
            window_blocks: None,
        });
        let e = AltitudeBands::new(cfg).err().expect("refused");
        assert!(e.to_string().contains("high_altitude.above_m"), "{e}");
    }
}
