//! Service names, their QoS, and the one place that opens each service.
//!
//! Every process opens a service through [`open_publish_subscribe`] and [`open_event`] with
//! the QoS of its message type ([`Message::QOS`]), so the first creator and every later opener
//! agree (iceoryx2 refuses an opener that asks for more than the creator set up).

use crate::messages::*;
use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as ps_factory};

/// Quality of service of one publish-subscribe service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Largest buffer a subscriber may ask for (the service's limit; it sizes shared memory).
    pub subscriber_max_buffer: usize,
    /// Buffer a stage's latest-wins input uses: samples kept before the oldest is overwritten
    /// (safe overflow). Observers that must see everything ask for `subscriber_max_buffer`.
    pub subscriber_buffer: usize,
    /// Samples a late subscriber receives on connecting.
    pub history: usize,
    pub max_subscribers: usize,
    pub max_publishers: usize,
    pub max_nodes: usize,
    /// Samples one subscriber may hold at once.
    pub max_borrowed: usize,
}

/// A latest-wins stream: a small buffer that overwrites the oldest sample.
const STREAM: Qos = Qos {
    subscriber_max_buffer: 64,
    subscriber_buffer: 2,
    history: 0,
    max_subscribers: 6,
    max_publishers: 3,
    max_nodes: 16,
    max_borrowed: 2,
};

/// A message of the contract: its service and QoS.
///
/// # Safety
/// Implementors are `#[repr(C)]` and made only of integers, floats and arrays of them, so
/// that every bit pattern is a valid value. The stage runtime relies on it to let a stage write
/// a loaned shared-memory sample in place (the memory of an iceoryx2 data segment is always
/// initialised bytes: the kernel zero-fills it and later samples only overwrite it).
pub unsafe trait Message: ZeroCopySend + core::fmt::Debug + Sized + 'static {
    /// Service name below the domain prefix (`cel/<domain>/<SERVICE>`).
    const SERVICE: &'static str;
    const QOS: Qos;
    /// When set, the runtime zero-fills a loaned sample before the stage writes it. Off for the
    /// large image messages, whose writers set every field they send.
    const ZERO_ON_LOAN: bool;
    /// The versioned type name (`cel::Frame/v1`).
    fn contract_type_name() -> &'static str {
        // SAFETY: `type_name` of ZeroCopySend only reads a string constant.
        unsafe { <Self as ZeroCopySend>::type_name() }
    }
    /// An all-zero message. Safe because every bit pattern is valid (see the trait's safety
    /// contract). Builds the value on the stack: for small messages only, not `Frame`.
    fn zeroed() -> Self {
        // SAFETY: implementors guarantee that all-zero bytes are a valid value.
        unsafe { core::mem::zeroed() }
    }
    /// An all-zero message on the heap, built there (no stack copy): for any size, `Frame`
    /// included.
    fn boxed_zeroed() -> Box<Self>
    where
        Self: Sized,
    {
        let layout = std::alloc::Layout::new::<Self>();
        // SAFETY: implementors guarantee that all-zero bytes are a valid value; the pointer
        // comes from the global allocator with Self's layout (messages are never zero-sized)
        // and is checked for null before Box takes it.
        unsafe {
            let ptr = std::alloc::alloc_zeroed(layout) as *mut Self;
            if ptr.is_null() {
                std::alloc::handle_alloc_error(layout);
            }
            Box::from_raw(ptr)
        }
    }
    fn header(&self) -> &crate::Header;
    fn header_mut(&mut self) -> &mut crate::Header;
}

macro_rules! message {
    ($t:ty, $service:expr, $qos:expr, $zero:expr) => {
        // SAFETY: every field of the contract types is an integer, a float or an array of
        // them (see messages.rs); no references, bools or enums.
        unsafe impl Message for $t {
            const SERVICE: &'static str = $service;
            const QOS: Qos = $qos;
            const ZERO_ON_LOAN: bool = $zero;
            fn header(&self) -> &crate::Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut crate::Header {
                &mut self.header
            }
        }
    };
}

// Frames are 900 KB: no deep buffers (6 subscribers x 2 x 900 KB is already 11 MB).
message!(
    Frame,
    "frame",
    Qos {
        subscriber_max_buffer: 2,
        ..STREAM
    },
    false
);
message!(
    Templates,
    "templates",
    Qos {
        subscriber_max_buffer: 1,
        subscriber_buffer: 1,
        history: 1,
        ..STREAM
    },
    false
);
message!(SimilarityMap, "similarity", STREAM, true);
message!(FusedState, "fused", STREAM, true);
message!(Decision, "decision", STREAM, true);
message!(
    Action,
    "action",
    Qos {
        max_publishers: 4,
        ..STREAM
    },
    true
);
// Truth is accounted for by the supervisor: nothing may be lost, so the buffer is deep.
message!(
    Truth,
    "truth",
    Qos {
        subscriber_max_buffer: 256,
        subscriber_buffer: 256,
        max_borrowed: 4,
        ..STREAM
    },
    true
);
message!(
    WorldMap,
    "world",
    Qos {
        subscriber_max_buffer: 1,
        subscriber_buffer: 1,
        history: 1,
        ..STREAM
    },
    true
);
message!(
    Heartbeat,
    "heartbeat",
    Qos {
        subscriber_buffer: 64,
        max_publishers: 16,
        ..STREAM
    },
    true
);
message!(
    Control,
    "control",
    Qos {
        subscriber_max_buffer: 8,
        subscriber_buffer: 8,
        ..STREAM
    },
    true
);

/// Names of every service of a pipeline, for listing and checks.
pub const ALL_SERVICES: [&str; 10] = [
    Frame::SERVICE,
    Templates::SERVICE,
    SimilarityMap::SERVICE,
    FusedState::SERVICE,
    Decision::SERVICE,
    Action::SERVICE,
    Truth::SERVICE,
    WorldMap::SERVICE,
    Heartbeat::SERVICE,
    Control::SERVICE,
];

/// A domain: the isolation unit. Its services live under `cel/<domain>/` and its iceoryx2
/// files carry the prefix `cel_<domain>_`, so two domains on one machine never meet. It also
/// says how the data plane is reached ([`crate::transport`]): iceoryx2, unless it was built
/// with another transport.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Domain(String, pub(crate) crate::transport::Transport);

/// Why a domain name is not acceptable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DomainError {
    #[error("domain name is empty")]
    Empty,
    #[error("domain name '{0}' is longer than {max} characters", max = Domain::MAX_LEN)]
    TooLong(String),
    #[error("domain name '{0}' may hold only ASCII letters, digits and '-'")]
    BadCharacter(String),
}

impl Domain {
    pub const MAX_LEN: usize = 40;

    pub fn new(name: &str) -> Result<Self, DomainError> {
        if name.is_empty() {
            return Err(DomainError::Empty);
        }
        if name.len() > Self::MAX_LEN {
            return Err(DomainError::TooLong(name.to_string()));
        }
        // No '_': the file prefix `cel_<domain>_` must end exactly where the domain ends, so
        // that cleaning domain "a" can never touch the files of domain "a_b".
        if !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
            return Err(DomainError::BadCharacter(name.to_string()));
        }
        Ok(Domain(
            name.to_string(),
            crate::transport::Transport::Iceoryx2,
        ))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The iceoryx2 file prefix of this domain.
    pub fn file_prefix(&self) -> String {
        format!("cel_{}_", self.0)
    }

    /// Full service name of `service` in this domain.
    pub fn service_name(&self, service: &str) -> String {
        format!("cel/{}/{}", self.0, service)
    }

    /// The iceoryx2 configuration of this domain, built in code: nothing is looked up from the
    /// working directory, so every spawned process gets the same one.
    pub fn iceoryx_config(&self) -> Result<Config, ServiceError> {
        let mut config = Config::default();
        config.global.prefix = FileName::new(self.file_prefix().as_bytes())
            .map_err(|_| ServiceError::BadName(self.file_prefix()))?;
        Ok(config)
    }
}

impl core::fmt::Display for Domain {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Why a service could not be opened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ServiceError {
    #[error("'{0}' is not a valid iceoryx2 name")]
    BadName(String),
    #[error("service '{service}' carries type '{existing}' ({existing_size} bytes, align {existing_align}) but this process expects '{expected}' ({expected_size} bytes, align {expected_align})")]
    TypeMismatch {
        service: String,
        expected: String,
        expected_size: usize,
        expected_align: usize,
        existing: String,
        existing_size: usize,
        existing_align: usize,
    },
    #[error("service '{service}' exists with other QoS than the contract asks for: {detail}")]
    QosMismatch { service: String, detail: String },
    #[error("cannot open publish-subscribe service '{service}': {detail}")]
    PublishSubscribe { service: String, detail: String },
    #[error("cannot open event service '{service}': {detail}")]
    Event { service: String, detail: String },
}

/// The payload type a service was created with (name, size, alignment), read from its static
/// configuration.
pub fn existing_payload_type(
    config: &Config,
    service: &ServiceName,
) -> Option<(String, usize, usize)> {
    let details =
        ipc::Service::details(service, config, MessagingPattern::PublishSubscribe).ok()??;
    let payload = details
        .static_details
        .publish_subscribe()
        .message_type_details()
        .payload;
    Some((
        payload.type_name().to_string(),
        payload.size(),
        payload.alignment(),
    ))
}

/// Opens (or creates) the publish-subscribe service of `T` in `domain` with the contract's QoS.
pub fn open_publish_subscribe<T: Message>(
    node: &Node<ipc::Service>,
    domain: &Domain,
) -> Result<ps_factory::PortFactory<ipc::Service, T, ()>, ServiceError> {
    let full = domain.service_name(T::SERVICE);
    let name: ServiceName = full
        .as_str()
        .try_into()
        .map_err(|_| ServiceError::BadName(full.clone()))?;
    let qos = T::QOS;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(qos.subscriber_max_buffer)
        .history_size(qos.history)
        .max_subscribers(qos.max_subscribers)
        .max_publishers(qos.max_publishers)
        .max_nodes(qos.max_nodes)
        .subscriber_max_borrowed_samples(qos.max_borrowed)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| match e {
            PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError::IncompatibleTypes,
            ) => {
                let (existing, existing_size, existing_align) =
                    existing_payload_type(node.config(), &name)
                        .unwrap_or_else(|| ("<unreadable>".to_string(), 0, 0));
                ServiceError::TypeMismatch {
                    service: full.clone(),
                    expected: T::contract_type_name().to_string(),
                    expected_size: core::mem::size_of::<T>(),
                    expected_align: core::mem::align_of::<T>(),
                    existing,
                    existing_size,
                    existing_align,
                }
            }
            PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(open) => {
                let detail = format!("{open:?}");
                if detail.contains("DoesNotSupport") || detail.contains("Exceeds") {
                    ServiceError::QosMismatch {
                        service: full.clone(),
                        detail,
                    }
                } else {
                    ServiceError::PublishSubscribe {
                        service: full.clone(),
                        detail,
                    }
                }
            }
            other => ServiceError::PublishSubscribe {
                service: full.clone(),
                detail: format!("{other:?}"),
            },
        })
}

/// Opens (or creates) the wake-up event service paired with `T`'s publish-subscribe service.
pub fn open_event<T: Message>(
    node: &Node<ipc::Service>,
    domain: &Domain,
) -> Result<event_factory::PortFactory<ipc::Service>, ServiceError> {
    let full = domain.service_name(T::SERVICE);
    let name: ServiceName = full
        .as_str()
        .try_into()
        .map_err(|_| ServiceError::BadName(full.clone()))?;
    node.service_builder(&name)
        .event()
        .max_notifiers(16)
        .max_listeners(8)
        .max_nodes(T::QOS.max_nodes)
        .open_or_create()
        .map_err(|e: EventOpenOrCreateError| ServiceError::Event {
            service: full,
            detail: format!("{e:?}"),
        })
}
