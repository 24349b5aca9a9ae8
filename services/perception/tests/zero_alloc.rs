//! `SimilarityEngine::compute` allocates nothing: a counting global allocator (this test
//! binary only) watches the calling thread while frames are mapped.

use cel_perception::synthetic::{paste, target_sprite, template_image, terrain, Rng};
use cel_perception::{FeatureKind, PerceptionConfig, SimilarityEngine, TemplateView};
use shared_types::{GRID_CELLS, MAX_TEMPLATES};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    static WATCHING: Cell<bool> = const { Cell::new(false) };
}

fn note() {
    // `try_with`: the thread-local may already be gone while a thread shuts down.
    if WATCHING.try_with(|w| w.get()).unwrap_or(false) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations made by `f` on this thread.
fn allocations_in(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    WATCHING.with(|w| w.set(true));
    f();
    WATCHING.with(|w| w.set(false));
    ALLOCATIONS.load(Ordering::Relaxed) - before
}

#[test]
fn computing_a_map_allocates_nothing() {
    let sprite = target_sprite(48);
    let mut rng = Rng::new(11);
    let templates: Vec<_> = (0..MAX_TEMPLATES)
        .map(|i| template_image(&sprite, 64, 1.0, i as f32, &mut rng))
        .collect();
    let views: Vec<TemplateView<'_>> = templates.iter().map(|t| t.template_view()).collect();
    // The largest frame, a small one and a 480 x 480 one, for every feature kind.
    let frames: Vec<_> = [(640usize, 480usize), (96, 64), (480, 480)]
        .iter()
        .map(|&(w, h)| {
            let mut f = terrain(w, h, &mut rng);
            paste(&mut f, &sprite, w as f32 / 2.0, h as f32 / 2.0, 1.0, 0.5);
            f
        })
        .collect();
    let mut configs: Vec<PerceptionConfig> =
        [FeatureKind::HsGradient, FeatureKind::Hs, FeatureKind::Rgb]
            .into_iter()
            .map(|feature| PerceptionConfig {
                feature,
                ..PerceptionConfig::default()
            })
            .collect();
    // The pipelines' settings (orchestrator/pipelines/*.toml).
    configs.push(PerceptionConfig {
        threshold: 0.7,
        pixel_step: 2,
        background_exponent: 0.5,
        ..PerceptionConfig::default()
    });
    for config in configs {
        let feature = config.feature;
        let mut engine = SimilarityEngine::new(config).expect("config");
        engine.set_template_images(&views).expect("templates");
        let mut values = [0.0f32; GRID_CELLS];
        let mut best = [0u8; GRID_CELLS];
        let n = allocations_in(|| {
            for f in &frames {
                let stats = engine.compute_image(f, &mut values, &mut best);
                assert!(stats.is_ok());
            }
        });
        assert_eq!(n, 0, "{feature:?}: {n} allocations in compute");
        assert!(
            values.iter().any(|&v| v > 0.0),
            "{feature:?}: the target shows"
        );
    }
}

#[test]
fn the_counter_sees_allocations() {
    let n = allocations_in(|| {
        let v: Vec<u64> = (0..100).collect();
        assert_eq!(v.len(), 100);
    });
    assert!(n >= 1);
}
