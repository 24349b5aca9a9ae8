//! The simulator's per-frame cost on one core: rendering a 480x480 frame of test-1, and one
//! whole step (agents, UAV, line-of-sight truth, render). Targets: <= 4 ms and <= 6 ms median.

use cel_simulator::oracle::oracle_action;
use cel_simulator::{Scenario, Simulation};
use criterion::{criterion_group, criterion_main, Criterion};
use std::path::Path;

fn test_1() -> Scenario {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/test-1.toml");
    Scenario::load(&path, &[]).expect("scenarios/test-1.toml")
}

fn simulator(c: &mut Criterion) {
    let scenario = test_1();
    let mut sim = Simulation::new(&scenario, 1);
    // Fly a little into the episode so the view is a typical one.
    for _ in 0..120 {
        let a = oracle_action(&sim);
        sim.apply(a);
    }
    let mut frame = vec![0u8; 480 * 480 * 3];
    c.bench_function("simulator/render_480x480_test1", |b| {
        b.iter(|| sim.render(std::hint::black_box(&mut frame), 480 * 3))
    });
    let mut sim = Simulation::new(&scenario, 1);
    c.bench_function("simulator/step_test1", |b| {
        b.iter(|| {
            if sim.status != shared_types::episode_status::RUNNING {
                sim = Simulation::new(&scenario, 1);
            }
            let a = oracle_action(&sim);
            sim.apply(a);
            sim.render(&mut frame, 480 * 3)
        })
    });
}

criterion_group!(benches, simulator);
criterion_main!(benches);
