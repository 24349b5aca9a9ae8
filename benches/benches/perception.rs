//! The perception stage's per-frame cost: the semantic similarity map of one 480x480 frame
//! (textured ground with the target pasted in) against 8 templates, on one core, with the
//! default configuration (target: <= 2 ms median, docs/perception.md), and for comparison with
//! the alternative features.
//!
//! cargo bench -p cel-benches --bench perception

use cel_perception::synthetic::{paste, target_sprite, template_image, terrain, Image, Rng};
use cel_perception::{FeatureKind, PerceptionConfig, SimilarityEngine, TemplateView};
use criterion::{criterion_group, criterion_main, Criterion};
use shared_types::{DEFAULT_FRAME_SIDE, GRID_CELLS, MAX_TEMPLATES};
use std::hint::black_box;

fn similarity_map(c: &mut Criterion) {
    let side = DEFAULT_FRAME_SIDE;
    let mut rng = Rng::new(42);
    let sprite = target_sprite(48);
    let mut frame = terrain(side, side, &mut rng);
    paste(&mut frame, &sprite, 200.0, 260.0, 1.1, 0.7);
    // Eight views: headings around the circle, two scales.
    let templates: Vec<Image> = (0..MAX_TEMPLATES)
        .map(|i| {
            let angle = i as f32 * std::f32::consts::TAU / MAX_TEMPLATES as f32;
            let scale = if i % 2 == 0 { 1.0 } else { 0.75 };
            template_image(&sprite, 64, scale, angle, &mut rng)
        })
        .collect();
    let views: Vec<TemplateView<'_>> = templates.iter().map(|t| t.template_view()).collect();
    let default = PerceptionConfig::default();
    let variants = [
        ("similarity_map_480x480_8_templates", default.clone()),
        (
            // orchestrator/pipelines/*.toml
            "pipelines_settings_480x480_8_templates",
            PerceptionConfig {
                threshold: 0.7,
                pixel_step: 2,
                background_exponent: 0.5,
                ..default.clone()
            },
        ),
        (
            "alternative/hs_gradient_pixel_step_2",
            PerceptionConfig {
                feature: FeatureKind::HsGradient,
                pixel_step: 2,
                ..default.clone()
            },
        ),
        (
            "alternative/rgb",
            PerceptionConfig {
                feature: FeatureKind::Rgb,
                ..default.clone()
            },
        ),
    ];
    for (name, config) in variants {
        let mut engine = SimilarityEngine::new(config).expect("config");
        engine.set_template_images(&views).expect("templates");
        let mut values = [0.0f32; GRID_CELLS];
        let mut best = [0u8; GRID_CELLS];
        c.bench_function(&format!("perception/{name}"), |b| {
            b.iter(|| {
                let stats = engine
                    .compute(
                        black_box(&frame.rgb),
                        side,
                        side,
                        frame.stride(),
                        &mut values,
                        &mut best,
                    )
                    .expect("map");
                black_box((stats, &values, &best));
            })
        });
    }
}

criterion_group!(benches, similarity_map);
criterion_main!(benches);
