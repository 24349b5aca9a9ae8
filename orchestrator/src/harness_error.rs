//! What the two harnesses, `cel conformance` and `cel replay`, can fail on alike while they set
//! themselves up: each error keeps its source.

use crate::supervisor::SpawnError;
use cel_stage::{Iceoryx2Error, StageError};

/// Why a harness could not set itself up: the domain's iceoryx2 configuration, its own node,
/// wait set, service list or ports, or the candidate's process.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    /// The domain's iceoryx2 configuration could not be built.
    #[error("iceoryx2 config: {0}")]
    Config(#[source] shared_types::ServiceError),
    /// The harness's node, wait set or service list.
    #[error("{what}: {source}")]
    Iceoryx2 {
        what: &'static str,
        #[source]
        source: Iceoryx2Error,
    },
    /// The harness's own port on a service could not be opened: a type or QoS mismatch keeps
    /// its typed source.
    #[error("{service}: {source}")]
    Port {
        service: &'static str,
        #[source]
        source: StageError,
    },
    /// The candidate could not be prepared or started (its run directory, its configuration
    /// file, its process).
    #[error("candidate: {0}")]
    Spawn(#[source] SpawnError),
}

/// For `map_err`: `what` failed with an iceoryx2 error, kept boxed with its type.
pub(crate) fn iceoryx2<E: std::error::Error + Send + Sync + 'static>(
    what: &'static str,
) -> impl Fn(E) -> HarnessError + Copy {
    move |e| HarnessError::Iceoryx2 {
        what,
        source: Box::new(e),
    }
}

/// For `map_err`: the harness's port on `service` could not be opened.
pub(crate) fn port(service: &'static str) -> impl Fn(StageError) -> HarnessError + Copy {
    move |source| HarnessError::Port { service, source }
}

/// In tests: the source of `e`, if it is a `T`.
#[cfg(test)]
pub(crate) fn source_as<'e, T: std::error::Error + 'static>(
    e: &'e (dyn std::error::Error + 'static),
) -> Option<&'e T> {
    e.source().and_then(|s| s.downcast_ref::<T>())
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::*;
    use shared_types::ServiceError;
    use std::io::ErrorKind;

    #[test]
    fn a_candidate_that_cannot_be_prepared_keeps_the_io_error_under_the_spawn_error() {
        let e = HarnessError::Spawn(SpawnError::File {
            path: "/run/config/memory.toml".into(),
            source: std::io::Error::new(ErrorKind::PermissionDenied, "denied"),
        });
        let text = e.to_string();
        assert!(
            text.starts_with("candidate: cannot write /run/config/memory.toml"),
            "{text}"
        );
        let spawn = source_as::<SpawnError>(&e).expect("the SpawnError");
        let io = source_as::<std::io::Error>(spawn).expect("the io::Error under it");
        assert_eq!(io.kind(), ErrorKind::PermissionDenied);
    }

    #[test]
    fn a_type_mismatch_on_a_harness_port_stays_one_and_names_the_service() {
        let mismatch = StageError::Service(ServiceError::TypeMismatch {
            service: "cel/unit/fused".into(),
            expected: "FusedState".into(),
            expected_size: 8,
            expected_align: 8,
            existing: "Other".into(),
            existing_size: 4,
            existing_align: 4,
        });
        let e = port("fused")(mismatch);
        assert!(
            e.to_string().starts_with("fused: service 'cel/unit/fused'"),
            "{e}"
        );
        let source = source_as::<StageError>(&e).expect("the StageError");
        assert_eq!(source.exit_code(), shared_types::exit_code::CONTRACT);
    }

    #[test]
    fn an_iceoryx2_error_keeps_its_type_and_says_what_failed() {
        let bad = FileName::new(b"no/slash").expect_err("a file name has no '/'");
        let e = iceoryx2("node name")(bad);
        assert!(matches!(
            e,
            HarnessError::Iceoryx2 {
                what: "node name",
                ..
            }
        ));
        assert!(e.to_string().starts_with("node name: "), "{e}");
        assert!(source_as::<SemanticStringError>(&e).is_some());
    }
}
