//! One SCM update (peak cognition, fake peak elimination over a full 5-step history projected
//! into the current view, track update, fused map, the whole FusedState written) on realistic
//! maps: the synthetic interference sequence (a moving UAV, the target, ~2 transient
//! distractors and background noise: several peaks per map). Target: <= 200 us median.
//!
//! `cargo bench -p cel-benches --bench memory`

use cel_memory::synthetic::{generate, SceneConfig};
use cel_memory::{MemoryConfig, SequentialMemory};
use criterion::{criterion_group, criterion_main, Criterion};
use shared_types::{FusedState, Message, HISTORY};
use std::hint::black_box;
use std::time::Duration;

fn update(c: &mut Criterion) {
    let mut frames = generate(&SceneConfig {
        frames: 600,
        ..SceneConfig::interference(42)
    });
    let mut memory = Box::new(SequentialMemory::new(MemoryConfig::default()).expect("config"));
    let mut out = Box::new(FusedState::zeroed());
    let mut frame_id = 0u64;
    // Fill the history first.
    for f in frames.iter_mut().take(HISTORY) {
        f.map.header.frame_id = frame_id;
        frame_id += 1;
        memory.update(&f.map, &mut out).expect("valid frame");
    }
    let n = frames.len();
    let mut i = HISTORY;
    let mut group = c.benchmark_group("memory");
    group.measurement_time(Duration::from_secs(5));
    group.bench_function("update_full_history", |b| {
        b.iter(|| {
            // Cycle through the sequence with ever-increasing frame ids (no reset).
            let map = &mut frames[i % n].map;
            map.header.frame_id = frame_id;
            frame_id += 1;
            i += 1;
            let st = memory.update(black_box(map), &mut out);
            black_box((&st, &out.fused));
        })
    });
    group.finish();
    assert_eq!(memory.history_len(), HISTORY);
    println!(
        "memory stats after the bench: {:?}; peaks in the last map: {}",
        memory.stats(),
        out.history_peaks[0].n
    );
}

criterion_group!(benches, update);
criterion_main!(benches);
