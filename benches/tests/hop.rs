//! The one-hop harness behind `cel-bench-transport`: each transport answers every round trip
//! with both one-way times, and a hop leaves no shared memory, iceoryx2 file, socket or
//! scratch directory behind.

use cel_benches::hop::{self, HopPayload, HopTransport};
use shared_types::Transport;

fn leftovers(payload: HopPayload) -> Vec<std::path::PathBuf> {
    let mut left = Vec::new();
    for t in [Transport::Iceoryx2, Transport::Uds] {
        let d = hop::stage_domain(t, payload).expect("domain");
        let config = d.iceoryx_config().expect("config");
        left.extend(cel_orchestrator::cleanup::domain_files(&d, &config));
        let scratch = std::env::temp_dir().join(format!("cel-{}", d.as_str()));
        left.extend(scratch.exists().then_some(scratch));
    }
    let socket = hop::socket_dir(payload);
    left.extend(socket.exists().then_some(socket));
    left
}

#[test]
fn every_transport_times_both_ways_and_leaves_nothing() {
    for payload in [
        HopPayload::Map,
        HopPayload::Frame {
            width: 160,
            height: 120,
        },
    ] {
        for t in HopTransport::ALL {
            let hops = hop::measure(t, payload, 30, 0)
                .unwrap_or_else(|e| panic!("{} {}: {e}", t.name(), payload.label()));
            assert_eq!(hops.out_ns.len(), 30);
            assert_eq!(hops.back_ns.len(), 30);
            // Stamps of one machine's CLOCK_MONOTONIC: positive and well under a second.
            for ns in hops.out_ns.iter().chain(&hops.back_ns) {
                assert!(*ns > 0 && *ns < 1_000_000_000, "{} {ns} ns", t.name());
            }
        }
        let left = leftovers(payload);
        assert!(left.is_empty(), "left behind: {left:#?}");
    }
}

#[test]
fn a_bad_payload_names_itself() {
    let e = HopPayload::parse("frame:0x10").unwrap_err().to_string();
    assert!(e.contains("'frame:0x10'"), "{e}");
}
