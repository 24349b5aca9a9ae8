//! The CEL message contract.
//!
//! Every process of the pipeline (simulator, perception, memory, cognition, policy, the `cel`
//! supervisor, and any user replacement) talks through the types and services defined here.
//! See `docs/contract.md` for the wire layout and the rules for changing it.

pub mod constants;
pub mod contract;
pub mod geometry;
pub mod header;
pub mod messages;
pub mod ring;
pub mod rng;
pub mod run_section;
pub mod services;
pub mod state;
pub mod transport;

/// The linear algebra of `geometry` (its `Camera` and poses are nalgebra types), re-exported so
/// every stage uses the same version.
pub use nalgebra;

pub use constants::*;
pub use header::{monotonic_ns, Header, StageId, Trace, TraceStamp};
pub use messages::*;
pub use run_section::RunSection;
pub use services::{
    open_event, open_publish_subscribe, Domain, DomainError, Message, Qos, ServiceError,
    ALL_SERVICES,
};
pub use transport::Transport;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_twelve_actions_round_trip_through_their_index() {
        for (i, a) in FlightAction::ALL.iter().enumerate() {
            assert_eq!(a.index() as usize, i);
            assert_eq!(FlightAction::from_index(i as u8), Some(*a));
        }
        assert_eq!(FlightAction::from_index(12), None);
        assert_eq!(FlightAction::from_index(NO_ACTION), None);
        assert_eq!(FlightAction::RotateRight.name(), "rotate-right");
    }

    #[test]
    fn a_trace_gives_each_hop_from_send_to_receive() {
        let mut t = Trace::default();
        for (i, stage) in StageId::PIPELINE.iter().enumerate() {
            let base = 1000 * i as u64;
            t.push(TraceStamp {
                stage: *stage as u32,
                _reserved: 0,
                recv_ns: base + 100,
                send_ns: base + 400,
            });
        }
        let hops: Vec<_> = t.hops().collect();
        assert_eq!(hops.len(), 4);
        assert_eq!(
            hops[0],
            (StageId::Simulator as u32, StageId::Perception as u32, 700)
        );
        assert!(hops.iter().all(|h| h.2 == 700));
    }

    #[test]
    fn a_full_trace_keeps_its_entries_and_records_the_overflow() {
        let mut t = Trace::default();
        for i in 0..(MAX_TRACE as u64 + 2) {
            t.push(TraceStamp {
                stage: 1,
                _reserved: 0,
                recv_ns: i,
                send_ns: i,
            });
        }
        assert_eq!(t.stamps().len(), MAX_TRACE);
        assert_eq!(t.overflowed, 1);
        assert_eq!(t.stamps()[MAX_TRACE - 1].recv_ns, MAX_TRACE as u64 - 1);
    }

    #[test]
    fn a_frame_whose_declared_size_exceeds_its_buffer_is_refused() {
        let mut frame = Frame::boxed_zeroed();
        frame.encoding = encoding::RGB8;
        frame.width = 640;
        frame.height = 481;
        frame.stride = 640 * 3;
        assert!(matches!(
            frame.rgb(),
            Err(FrameGeometryError::ExceedsBuffer { .. })
        ));
        frame.height = 480;
        assert_eq!(frame.rgb().map(|p| p.len()), Ok(MAX_FRAME_BYTES));
        frame.stride = 10;
        assert!(matches!(
            frame.rgb(),
            Err(FrameGeometryError::StrideTooSmall { .. })
        ));
    }

    #[test]
    fn domains_are_isolated_by_name_and_prefix() {
        let d = Domain::new("lab-1").unwrap();
        assert_eq!(d.service_name("frame"), "cel/lab-1/frame");
        assert_eq!(d.file_prefix(), "cel_lab-1_");
        assert!(
            Domain::new("a_b").is_err(),
            "'_' would make prefixes ambiguous"
        );
        assert!(Domain::new("").is_err());
        assert!(Domain::new(&"x".repeat(41)).is_err());
    }

    #[test]
    fn every_message_has_a_versioned_type_name() {
        let names = [
            Frame::contract_type_name(),
            Templates::contract_type_name(),
            SimilarityMap::contract_type_name(),
            FusedState::contract_type_name(),
            Decision::contract_type_name(),
            Action::contract_type_name(),
            Truth::contract_type_name(),
            WorldMap::contract_type_name(),
            Heartbeat::contract_type_name(),
            Control::contract_type_name(),
        ];
        for n in names {
            let version = n.rsplit_once("/v").map(|(_, v)| v).unwrap_or("");
            assert!(
                n.starts_with("cel::")
                    && !version.is_empty()
                    && version.chars().all(|c| c.is_ascii_digit()),
                "{n}"
            );
        }
        assert_eq!(POLICY_STATE_DIM, 1524);
    }
}
