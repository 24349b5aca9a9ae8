//! How the data plane is carried: iceoryx2 shared memory (zero-copy, the default), or Unix
//! domain sockets with a copy of every message (`uds`, the copying baseline of `cel bench
//! --transport uds`; docs/benchmarks.md, "The whole pipeline over sockets").
//!
//! Only the data services ([`DATA_PLANE`]: frame, similarity, fused, decision, action) change
//! transport; the control services (heartbeat, control, truth, templates, world) stay on
//! iceoryx2 whatever the domain says, so the supervisor's liveness, lockstep and accounting
//! work the same way in both.

use crate::messages::*;
use crate::services::{Domain, Message};
use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

/// The data plane's transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Transport {
    /// iceoryx2 shared memory: the receiver reads the sender's slot.
    #[default]
    Iceoryx2,
    /// Unix domain sockets: every message is serialised (a byte copy of the `#[repr(C)]`
    /// message, only a frame's used pixels), written, read and copied into an owned message.
    Uds,
}

impl Transport {
    pub const ALL: [Transport; 2] = [Transport::Iceoryx2, Transport::Uds];

    pub fn name(self) -> &'static str {
        match self {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Uds => "uds",
        }
    }
}

impl fmt::Display for Transport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A transport name that is not one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("transport '{0}': expected iceoryx2 or uds")]
pub struct TransportError(pub String);

impl FromStr for Transport {
    type Err = TransportError;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Transport::ALL
            .into_iter()
            .find(|t| t.name() == text.trim())
            .ok_or_else(|| TransportError(text.to_string()))
    }
}

/// The services a non-default transport carries: the pipeline's data path.
pub const DATA_PLANE: [&str; 5] = [
    Frame::SERVICE,
    SimilarityMap::SERVICE,
    FusedState::SERVICE,
    Decision::SERVICE,
    Action::SERVICE,
];

/// Whether `service` (a name below the domain prefix) belongs to the data plane.
pub fn is_data_plane(service: &str) -> bool {
    DATA_PLANE.contains(&service)
}

impl Domain {
    /// This domain with its data plane on `transport`.
    pub fn with_transport(mut self, transport: Transport) -> Self {
        self.1 = transport;
        self
    }

    /// The data plane's transport.
    pub fn transport(&self) -> Transport {
        self.1
    }

    /// The transport that carries `T`'s service in this domain.
    pub fn transport_of<T: Message>(&self) -> Transport {
        if is_data_plane(T::SERVICE) {
            self.1
        } else {
            Transport::Iceoryx2
        }
    }

    /// The directory of this domain's sockets: `$XDG_RUNTIME_DIR/cel-uds-<domain>`, or
    /// `/tmp/cel-uds-<domain>` without one.
    pub fn socket_dir(&self) -> PathBuf {
        let base = std::env::var_os("XDG_RUNTIME_DIR")
            .map(PathBuf::from)
            .filter(|p| p.is_absolute())
            .unwrap_or_else(|| PathBuf::from("/tmp"));
        base.join(format!("cel-uds-{}", self.as_str()))
    }

    /// The socket of `service` (its publisher listens there).
    pub fn socket_path(&self, service: &str) -> PathBuf {
        self.socket_dir().join(format!("{service}.sock"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transports_read_back_as_written_and_a_bad_one_is_named() {
        for t in Transport::ALL {
            assert_eq!(t.name().parse::<Transport>(), Ok(t));
        }
        let e = "tcp".parse::<Transport>().unwrap_err();
        assert!(e.to_string().contains("'tcp'"), "{e}");
    }

    #[test]
    fn only_the_data_services_change_transport() {
        let d = Domain::new("t1").unwrap().with_transport(Transport::Uds);
        assert_eq!(d.transport_of::<Frame>(), Transport::Uds);
        assert_eq!(d.transport_of::<Action>(), Transport::Uds);
        assert_eq!(d.transport_of::<Truth>(), Transport::Iceoryx2);
        assert_eq!(d.transport_of::<Heartbeat>(), Transport::Iceoryx2);
        assert_eq!(d.transport_of::<Templates>(), Transport::Iceoryx2);
        let plain = Domain::new("t1").unwrap();
        assert_eq!(plain.transport(), Transport::Iceoryx2);
        assert_eq!(plain.transport_of::<Frame>(), Transport::Iceoryx2);
        let p = d.socket_path("frame");
        assert!(p.ends_with("cel-uds-t1/frame.sock"), "{}", p.display());
    }
}
