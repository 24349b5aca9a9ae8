//! The similarity map on synthetic scenes: textured, distractor-free ground with the target
//! pasted in at random scales, rotations and positions (cel_perception::synthetic).

use cel_perception::synthetic::{
    paste, target_sprite, template_image, terrain, Image, Placement, Rng, Sprite,
};
use cel_perception::{
    FrameStats, PerceptionConfig, PerceptionError, SimilarityEngine, TemplateError, TemplateView,
};
use shared_types::{GRID, GRID_CELLS};

const SIDE: usize = 480;
const TARGET: usize = 48;

struct Scene {
    engine: SimilarityEngine,
    sprite: Sprite,
}

fn views(images: &[Image]) -> Vec<TemplateView<'_>> {
    images.iter().map(|t| t.template_view()).collect()
}

/// An engine with the default configuration and three template views of the target, rendered
/// on ground as the simulator would.
fn scene(seed: u64) -> Scene {
    let sprite = target_sprite(TARGET);
    let mut rng = Rng::new(seed);
    let templates: Vec<Image> = [(0.0f32, 1.0f32), (2.1, 1.0), (4.2, 0.8)]
        .iter()
        .map(|&(a, s)| template_image(&sprite, 64, s, a, &mut rng))
        .collect();
    let mut engine = SimilarityEngine::new(PerceptionConfig::default()).expect("default config");
    let stats = engine
        .set_template_images(&views(&templates))
        .expect("templates");
    assert_eq!(stats.used, 3);
    Scene { engine, sprite }
}

struct Map {
    values: [f32; GRID_CELLS],
    best: [u8; GRID_CELLS],
    stats: FrameStats,
}

fn map(engine: &mut SimilarityEngine, frame: &Image) -> Map {
    let mut values = [f32::NAN; GRID_CELLS];
    let mut best = [255u8; GRID_CELLS];
    let stats = engine
        .compute_image(frame, &mut values, &mut best)
        .expect("map");
    Map {
        values,
        best,
        stats,
    }
}

fn argmax(values: &[f32; GRID_CELLS]) -> (usize, usize) {
    let mut top = 0;
    for (i, v) in values.iter().enumerate() {
        if *v > values[top] {
            top = i;
        }
    }
    (top % GRID, top / GRID)
}

/// Pastes the target into fresh ground; returns the frame and where the target went.
fn frame_with_target(
    sprite: &Sprite,
    rng: &mut Rng,
    scale: f32,
    at: Option<(f32, f32)>,
) -> (Image, Placement) {
    let mut frame = terrain(SIDE, SIDE, rng);
    let angle = rng.range(0.0, std::f32::consts::TAU);
    let margin = TARGET as f32 * scale * 0.6;
    let (cx, cy) = at.unwrap_or_else(|| {
        (
            rng.range(margin, SIDE as f32 - margin),
            rng.range(margin, SIDE as f32 - margin),
        )
    });
    let placement = paste(&mut frame, sprite, cx, cy, scale, angle);
    (frame, placement)
}

#[test]
fn the_argmax_block_holds_a_pasted_scaled_rotated_target_in_95_percent_of_trials() {
    let mut s = scene(1);
    let trials = 60;
    let mut hits = 0;
    for trial in 0..trials {
        let mut rng = Rng::new(1000 + trial);
        let scale = rng.range(0.5, 1.5);
        let (frame, placement) = frame_with_target(&s.sprite, &mut rng, scale, None);
        let m = map(&mut s.engine, &frame);
        let (col, row) = argmax(&m.values);
        if placement.holds(col, row, SIDE, SIDE) {
            hits += 1;
        }
    }
    assert!(
        hits * 100 >= 95 * trials,
        "arg-max held the target in {hits} of {trials} trials"
    );
}

#[test]
fn a_hidden_target_gives_the_all_zero_map() {
    let mut s = scene(2);
    for seed in 0..8 {
        let frame = terrain(SIDE, SIDE, &mut Rng::new(500 + seed));
        let m = map(&mut s.engine, &frame);
        assert!(
            m.values.iter().all(|&v| v == 0.0),
            "seed {seed}: peak {:.3} at {:?} (threshold {})",
            m.stats.peak_value,
            m.stats.peak_block,
            s.engine.config().threshold
        );
        assert_eq!(m.stats.blocks_above_threshold, 0);
        assert!(
            m.stats.peak_value > 0.0,
            "the raw similarity is still reported"
        );
    }
}

#[test]
fn the_target_is_above_the_threshold_where_it_is() {
    let mut s = scene(3);
    let mut rng = Rng::new(77);
    let (frame, placement) = frame_with_target(&s.sprite, &mut rng, 1.0, None);
    let m = map(&mut s.engine, &frame);
    let (col, row) = placement.centre_block(SIDE, SIDE);
    let around = (0..GRID_CELLS)
        .filter(|&b| placement.holds(b % GRID, b / GRID, SIDE, SIDE))
        .map(|b| m.values[b])
        .fold(0.0f32, f32::max);
    assert!(
        around >= s.engine.config().threshold,
        "target at ({col},{row}) scores {around:.3}"
    );
    // Far from the target the map is zero.
    for b in 0..GRID_CELLS {
        let (c, r) = (b % GRID, b / GRID);
        if c.abs_diff(col) > 3 || r.abs_diff(row) > 3 {
            assert_eq!(m.values[b], 0.0, "block ({c},{r}) far from the target");
        }
    }
}

#[test]
fn a_target_smaller_than_a_block_peaks_at_its_block() {
    let mut s = scene(4);
    let positions = [
        (100.0f32, 300.0f32),
        (341.0, 75.0),
        (250.0, 420.0),
        (57.0, 61.0),
    ];
    for (i, &(cx, cy)) in positions.iter().enumerate() {
        // 48 px at scale 0.5 is 24 x 16 px, a third of a 32 px block, off the block's
        // centre: the published map peaks there.
        let mut rng = Rng::new(40 + i as u64);
        let (frame, placement) = frame_with_target(&s.sprite, &mut rng, 0.5, Some((cx, cy)));
        let m = map(&mut s.engine, &frame);
        let centre = placement.centre_block(SIDE, SIDE);
        assert_eq!(
            argmax(&m.values),
            centre,
            "target at ({cx},{cy}): peak {:.3} at {:?}",
            m.stats.peak_value,
            m.stats.peak_block
        );
        assert!(m.values[centre.1 * GRID + centre.0] > 0.0);
        // At scale 0.35 (17 x 11 px, a ninth of the block) the similarity before the
        // threshold still peaks at the right block (docs/perception.md: such a target is
        // above the default threshold in about three frames of four).
        let mut rng = Rng::new(80 + i as u64);
        let (frame, placement) = frame_with_target(&s.sprite, &mut rng, 0.35, Some((cx, cy)));
        let m = map(&mut s.engine, &frame);
        assert_eq!(
            m.stats.peak_block,
            placement.centre_block(SIDE, SIDE),
            "small target at ({cx},{cy}): raw peak {:.3}",
            m.stats.peak_value
        );
    }
}

#[test]
fn a_target_spanning_three_by_three_blocks_peaks_at_its_centre_block() {
    let mut s = scene(5);
    // 48 px at scale 2 is 96 x 64 px: three blocks tall, two to three wide.
    for (i, &(col, row)) in [(7usize, 7usize), (3, 10), (11, 4)].iter().enumerate() {
        let block = SIDE as f32 / GRID as f32;
        let (cx, cy) = ((col as f32 + 0.5) * block, (row as f32 + 0.5) * block);
        let mut rng = Rng::new(60 + i as u64);
        let (frame, _) = frame_with_target(&s.sprite, &mut rng, 2.0, Some((cx, cy)));
        let m = map(&mut s.engine, &frame);
        assert_eq!(
            argmax(&m.values),
            (col, row),
            "peak {:.3} at {:?}",
            m.stats.peak_value,
            m.stats.peak_block
        );
    }
}

#[test]
fn every_block_names_its_best_template_and_every_value_is_a_cosine_or_zero() {
    let mut s = scene(6);
    let mut rng = Rng::new(9);
    let (frame, _) = frame_with_target(&s.sprite, &mut rng, 1.0, None);
    let m = map(&mut s.engine, &frame);
    let threshold = s.engine.config().threshold;
    for b in 0..GRID_CELLS {
        assert!(m.best[b] < 3, "block {b}: template {}", m.best[b]);
        let v = m.values[b];
        assert!(v == 0.0 || (threshold..=1.0).contains(&v), "block {b}: {v}");
        assert!((0.0..=1.0).contains(&s.engine.raw_values()[b]));
    }
    assert_eq!(m.stats.guarded_features, 0);
}

#[test]
fn a_frame_larger_than_its_buffer_or_the_contract_is_rejected() {
    let mut s = scene(7);
    let frame = terrain(64, 64, &mut Rng::new(1));
    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    // Declares more rows than the buffer holds.
    assert!(matches!(
        s.engine
            .compute(&frame.rgb, 64, 65, 64 * 3, &mut values, &mut best),
        Err(PerceptionError::BufferTooSmall { .. })
    ));
    assert!(matches!(
        s.engine
            .compute(&frame.rgb, 64, 64, 10, &mut values, &mut best),
        Err(PerceptionError::StrideTooSmall { .. })
    ));
    assert!(matches!(
        s.engine
            .compute(&frame.rgb, 0, 64, 0, &mut values, &mut best),
        Err(PerceptionError::EmptyFrame { .. })
    ));
    let wide = vec![0u8; 700 * 3 * 10];
    assert!(matches!(
        s.engine
            .compute(&wide, 700, 10, 700 * 3, &mut values, &mut best),
        Err(PerceptionError::FrameTooLarge { .. })
    ));
}

#[test]
fn a_frame_with_a_row_stride_wider_than_its_pixels_is_read_correctly() {
    let mut s = scene(8);
    let mut rng = Rng::new(21);
    let (frame, _) = frame_with_target(&s.sprite, &mut rng, 1.0, None);
    let tight = map(&mut s.engine, &frame);
    // The same pixels with 17 bytes of junk after every row.
    let stride = frame.stride() + 17;
    let mut padded = vec![0xAAu8; stride * SIDE];
    for y in 0..SIDE {
        padded[y * stride..y * stride + frame.stride()]
            .copy_from_slice(&frame.rgb[y * frame.stride()..(y + 1) * frame.stride()]);
    }
    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    s.engine
        .compute(&padded, SIDE, SIDE, stride, &mut values, &mut best)
        .expect("padded frame");
    assert_eq!(values, tight.values);
    assert_eq!(best, tight.best);
}

#[test]
fn without_templates_there_is_no_map() {
    let mut engine = SimilarityEngine::new(PerceptionConfig::default()).expect("config");
    let frame = terrain(96, 96, &mut Rng::new(3));
    let mut values = [0.0f32; GRID_CELLS];
    let mut best = [0u8; GRID_CELLS];
    assert_eq!(
        engine.compute(&frame.rgb, 96, 96, 96 * 3, &mut values, &mut best),
        Err(PerceptionError::NoTemplates)
    );
    assert_eq!(engine.set_template_images(&[]), Err(TemplateError::Empty));
}

#[test]
fn unusable_templates_are_left_out_and_the_rest_keep_their_index() {
    let mut engine = SimilarityEngine::new(PerceptionConfig::default()).expect("config");
    let sprite = target_sprite(TARGET);
    let good = template_image(&sprite, 64, 1.0, 0.0, &mut Rng::new(4));
    let short = [0u8; 10];
    let big = vec![0u8; 65 * 65 * 3];
    let set = [
        TemplateView {
            width: 8,
            height: 8,
            rgb: &short,
        },
        TemplateView {
            width: 65,
            height: 65,
            rgb: &big,
        },
        TemplateView {
            width: good.width,
            height: good.height,
            rgb: &good.rgb,
        },
    ];
    let stats = engine.set_template_images(&set).expect("one usable");
    assert_eq!((stats.used, stats.guarded), (1, 2));
    let mut rng = Rng::new(5);
    let (frame, _) = frame_with_target(&sprite, &mut rng, 1.0, None);
    let m = map(&mut engine, &frame);
    assert!(m.best.iter().all(|&t| t == 2), "{:?}", &m.best[..16]);
    assert!(matches!(
        engine.set_template_images(&set[..2]),
        Err(TemplateError::NoUsableTemplates {
            given: 2,
            guarded: 2
        })
    ));
    assert_eq!(engine.template_count(), 0);
}

#[test]
fn new_templates_replace_the_old_ones() {
    let mut s = scene(9);
    let mut rng = Rng::new(31);
    let (frame, placement) = frame_with_target(&s.sprite, &mut rng, 1.0, None);
    let before = map(&mut s.engine, &frame);
    let (col, row) = argmax(&before.values);
    assert!(placement.holds(col, row, SIDE, SIDE));
    // A different target (hues turned by 180 degrees): the pasted one no longer matches.
    let other = s.sprite.hue_shifted(180.0);
    let t = template_image(&other, 64, 1.0, 0.0, &mut Rng::new(8));
    s.engine
        .set_template_images(&views(std::slice::from_ref(&t)))
        .expect("template");
    let after = map(&mut s.engine, &frame);
    let b = row * GRID + col;
    assert!(
        after.values[b] < before.values[b],
        "{} -> {}",
        before.values[b],
        after.values[b]
    );
    assert_eq!(s.engine.template_count(), 1);
}

#[test]
fn a_tiny_frame_guards_its_empty_windows_instead_of_dividing_by_zero() {
    let mut s = scene(10);
    // 20 x 20 pixels for 60 x 60 histogram cells: most windows see no pixel at all.
    let frame = terrain(20, 20, &mut Rng::new(6));
    let m = map(&mut s.engine, &frame);
    assert!(m.stats.guarded_features > 0);
    assert!(m
        .values
        .iter()
        .all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
}

#[test]
fn the_configuration_is_read_from_toml_with_defaults_and_refuses_unknown_keys() {
    let c: PerceptionConfig = toml::from_str("threshold = 0.5\nfeature = \"hs\"").expect("toml");
    assert_eq!(c.threshold, 0.5);
    assert_eq!(c.feature, cel_perception::FeatureKind::Hs);
    assert_eq!(c.hue_bins, PerceptionConfig::default().hue_bins);
    assert!(toml::from_str::<PerceptionConfig>("treshold = 0.5").is_err());
    let bad = PerceptionConfig {
        window_blocks: vec![2.0, 3.0],
        ..PerceptionConfig::default()
    };
    assert!(SimilarityEngine::new(bad).is_err());
    let bad = PerceptionConfig {
        threshold: f32::NAN,
        ..PerceptionConfig::default()
    };
    assert!(SimilarityEngine::new(bad).is_err());
}
