//! Round trips between two processes over iceoryx2, event-driven (WaitSet/listener wake-ups,
//! no busy polling): a 480x480 RGB frame (691,200 bytes, written in full each time) answered
//! by a 15x15 map, and a 15x15 map answered by a fused state. One iteration is one round trip,
//! so a single hop is about half of it; the one-way hop latencies of the 5-process loop come
//! from the trace (see docs/benchmarks.md and the `cel-bench-loop` harness).

use cel_stage::{Input, Output};
use criterion::{criterion_group, criterion_main, Criterion};
use iceoryx2::prelude::*;
use shared_types::*;
use std::process::Child;
use std::time::Duration;

struct Peer(Child);

impl Drop for Peer {
    fn drop(&mut self) {
        // SAFETY: kill has no memory-safety preconditions.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

fn spawn_peer(domain: &Domain, mode: &str) -> Peer {
    let child = cel_benches::hop::spawn_echo(domain, mode)
        .expect("cel-bench-echo: build it with `cargo build --release -p cel-benches`");
    Peer(child)
}

fn wait_reply<T: Message>(input: &Input<T>) -> bool {
    for _ in 0..1000 {
        let _ = input.timed_wait(Duration::from_millis(10));
        if let Ok(Some(_)) = input.take_latest() {
            return true;
        }
    }
    false
}

fn round_trips(c: &mut Criterion) {
    let mut group = c.benchmark_group("round_trip");
    group.measurement_time(Duration::from_secs(5));

    let frame_domain = Domain::new(&format!("bench-frame-{}", std::process::id())).unwrap();
    {
        let domain = frame_domain.clone();
        let config = domain.iceoryx_config().unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let frames: Output<Frame> = Output::open(&node, &domain, StageId::Simulator).unwrap();
        let maps: Input<SimilarityMap> = Input::open_standalone(&node, &domain).unwrap();
        let _peer = spawn_peer(&domain, "frame");
        let mut k = 0u64;
        let send = |k: u64| {
            frames
                .publish(
                    Header {
                        frame_id: k,
                        capture_ns: monotonic_ns(),
                        ..Header::default()
                    },
                    Some(monotonic_ns()),
                    |f| {
                        f.width = 480;
                        f.height = 480;
                        f.stride = 480 * 3;
                        f.encoding = encoding::RGB8;
                        f.pixels[..691_200].fill(k as u8);
                    },
                )
                .unwrap();
        };
        // Until the peer is up, pings go unanswered.
        let mut up = false;
        for _ in 0..500 {
            send(0);
            if wait_reply(&maps) {
                up = true;
                break;
            }
        }
        assert!(up, "echo peer never answered");
        group.bench_function("frame_480x480_to_map", |b| {
            b.iter(|| {
                k += 1;
                send(k);
                assert!(wait_reply(&maps));
            })
        });
    }
    clean(&frame_domain);
    let map_domain = Domain::new(&format!("bench-map-{}", std::process::id())).unwrap();
    {
        let domain = map_domain.clone();
        let config = domain.iceoryx_config().unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let maps: Output<SimilarityMap> =
            Output::open(&node, &domain, StageId::Perception).unwrap();
        let fused: Input<FusedState> = Input::open_standalone(&node, &domain).unwrap();
        let _peer = spawn_peer(&domain, "map");
        let send = |k: u64| {
            maps.publish(
                Header {
                    frame_id: k,
                    ..Header::default()
                },
                Some(monotonic_ns()),
                |m| {
                    m.values = [k as f32; GRID_CELLS];
                },
            )
            .unwrap();
        };
        let mut up = false;
        for _ in 0..500 {
            send(0);
            if wait_reply(&fused) {
                up = true;
                break;
            }
        }
        assert!(up, "echo peer never answered");
        let mut k = 0u64;
        group.bench_function("map_15x15_to_fused", |b| {
            b.iter(|| {
                k += 1;
                send(k);
                assert!(wait_reply(&fused));
            })
        });
    }
    clean(&map_domain);
    group.finish();
}

/// Leaves /dev/shm and /tmp/iceoryx2 as the benchmark found them.
fn clean(domain: &Domain) {
    if let Ok(config) = domain.iceoryx_config() {
        cel_orchestrator::cleanup::clean_domain(domain, &config);
    }
}

criterion_group!(benches, round_trips);
criterion_main!(benches);
