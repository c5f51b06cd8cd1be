//! The error of the iceoryx2 helpers.

use std::path::PathBuf;

use iceoryx2::node::{NodeCreationFailure, NodeListFailure};
use iceoryx2::port::listener::ListenerCreateError;
use iceoryx2::port::notifier::NotifierCreateError;
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::builder::request_response::RequestResponseOpenOrCreateError;
use iceoryx2::service::port_factory::client::ClientCreateError;
use iceoryx2::service::port_factory::server::ServerCreateError;

/// Failure of an iceoryx2 helper of this crate. Every variant names what was being done.
#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// The iceoryx2 prefix is not a valid file name.
    #[error("invalid iceoryx2 prefix {0:?} (must be a valid file name, e.g. \"hiprehab_\")")]
    InvalidPrefix(String),
    /// The iceoryx2 root path is not a valid absolute path.
    #[error("invalid iceoryx2 root path {0:?} (must be an absolute path)")]
    InvalidRootPath(PathBuf),
    /// Root path + prefix too long for iceoryx2's Unix socket paths.
    #[error("iceoryx2 root path + prefix is {len} bytes, at most {max} fit a Unix socket path")]
    PathTooLong {
        /// Bytes of root path (with trailing '/') + prefix.
        len: usize,
        /// [`crate::MAX_ROOT_AND_PREFIX_LEN`].
        max: usize,
    },
    /// The process could not join the domain (not in its group, a closed domain open to
    /// others, or no private mount namespace).
    #[error(transparent)]
    Domain(#[from] crate::DomainError),
    /// A node name iceoryx2 does not accept.
    #[error("invalid iceoryx2 node name {0:?}")]
    InvalidNodeName(String),
    /// A service name iceoryx2 does not accept.
    #[error("invalid iceoryx2 service name {0:?}")]
    InvalidServiceName(&'static str),
    /// Creating the node failed.
    #[error("creating iceoryx2 node {name:?}: {source}")]
    NodeCreation {
        /// Node name.
        name: String,
        /// iceoryx2's error.
        source: NodeCreationFailure,
    },
    /// Listing the nodes (for the dead-node cleanup) failed.
    #[error("listing iceoryx2 nodes: {0}")]
    NodeList(#[from] NodeListFailure),
    /// Opening or creating a publish-subscribe service failed (`IncompatibleTypes` means the
    /// peer speaks another protocol version, `DoesNotSupportRequested…` another QoS).
    #[error("opening publish-subscribe service {service:?}: {source}")]
    PublishSubscribe {
        /// Service name.
        service: &'static str,
        /// iceoryx2's error.
        source: PublishSubscribeOpenOrCreateError,
    },
    /// Opening or creating an event service failed.
    #[error("opening event service {service:?}: {source}")]
    Event {
        /// Service name.
        service: &'static str,
        /// iceoryx2's error.
        source: EventOpenOrCreateError,
    },
    /// Opening or creating a request-response service failed.
    #[error("opening request-response service {service:?}: {source}")]
    RequestResponse {
        /// Service name.
        service: &'static str,
        /// iceoryx2's error.
        source: RequestResponseOpenOrCreateError,
    },
    /// An opened service's static config differs from hiprehab's QoS (`crate::qos`): someone
    /// created the service with other settings (e.g. `max_publishers = 2`, which would let a
    /// second publisher in next to the daemon). Refused; nothing was connected.
    #[error(
        "service {service:?} exists with {setting} = {found}, hiprehab requires exactly {expected}: \
         it was created by a process that is not hiprehab's (or of another version); stop every \
         process of this iceoryx2 domain and remove the service, then start the stack again"
    )]
    StaticConfigMismatch {
        /// Service name.
        service: &'static str,
        /// The setting that differs.
        setting: &'static str,
        /// What hiprehab requires.
        expected: String,
        /// What the service has.
        found: String,
    },
    /// Creating a publisher failed (`ExceedsMaxSupportedPublishers`: another process already
    /// publishes on a single-publisher service).
    #[error("creating publisher: {0}")]
    Publisher(#[from] PublisherCreateError),
    /// Creating a subscriber failed.
    #[error("creating subscriber: {0}")]
    Subscriber(#[from] SubscriberCreateError),
    /// Creating a notifier failed.
    #[error("creating notifier: {0}")]
    Notifier(#[from] NotifierCreateError),
    /// Creating a listener failed.
    #[error("creating listener: {0}")]
    Listener(#[from] ListenerCreateError),
    /// Creating a control server failed (`ExceedsMaxSupportedServers`: a daemon already runs).
    #[error("creating control server: {0}")]
    Server(#[from] ServerCreateError),
    /// Creating a control client failed.
    #[error("creating control client: {0}")]
    Client(#[from] ClientCreateError),
}
