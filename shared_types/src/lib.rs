//! The CEL message contract.
//!
//! Every process of the pipeline (simulator, perception, memory, cognition, policy, the `cel`
//! supervisor, and any user replacement) talks through the types and services defined here.
//! See `docs/contract.md` for the wire layout and the rules for changing it.

pub mod constants;
pub mod header;
pub mod messages;
pub mod services;

pub use constants::*;
pub use header::{monotonic_ns, Header, StageId, Trace, TraceStamp};
pub use messages::*;
pub use services::{
    open_event, open_publish_subscribe, Domain, DomainError, Message, Qos, ServiceError,
    ALL_SERVICES,
};
