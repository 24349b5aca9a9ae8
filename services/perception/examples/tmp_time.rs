use cel_perception::synthetic::{paste, target_sprite, template_image, terrain, Image, Rng};
use cel_perception::{PerceptionConfig, SimilarityEngine, TemplateView};
fn main() {
    let side = 480;
    let mut rng = Rng::new(42);
    let sprite = target_sprite(48);
    let mut frame = terrain(side, side, &mut rng);
    paste(&mut frame, &sprite, 200.0, 260.0, 1.1, 0.7);
    let templates: Vec<Image> = (0..8)
        .map(|i| {
            template_image(
                &sprite,
                64,
                if i % 2 == 0 { 1.0 } else { 0.75 },
                i as f32 * 0.785,
                &mut rng,
            )
        })
        .collect();
    let views: Vec<TemplateView<'_>> = templates
        .iter()
        .map(|t| TemplateView {
            width: t.width,
            height: t.height,
            rgb: &t.rgb,
        })
        .collect();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let config: PerceptionConfig = toml::from_str(&args.join("\n")).unwrap();
    let mut engine = SimilarityEngine::new(config).unwrap();
    engine.set_template_images(&views).unwrap();
    let mut values = [0.0f32; 225];
    let mut best = [0u8; 225];
    let mut t = Vec::new();
    for _ in 0..1500 {
        let t0 = std::time::Instant::now();
        engine
            .compute(&frame.rgb, side, side, side * 3, &mut values, &mut best)
            .unwrap();
        t.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(|a, b| a.total_cmp(b));
    println!(
        "min {:.3} p10 {:.3} median {:.3} ms",
        t[0],
        t[t.len() / 10],
        t[t.len() / 2]
    );
}
