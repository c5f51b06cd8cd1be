//! The complete quality of service of every hiprehab service, in one place.
//!
//! iceoryx2 fixes a service's QoS when the first process *creates* it; every later process
//! that *opens* it must request settings the service satisfies (and the same type name, size
//! and alignment), otherwise opening fails. All processes therefore open their services only
//! through the `open_*` helpers here, which `open_or_create` with exactly the same settings;
//! whoever comes first creates, the rest open, and nobody ever sees a mismatch.
//!
//! Design choices:
//! * **Latest value, never block.** Pub/sub services use `enable_safe_overflow = true` (a full
//!   subscriber buffer drops its *oldest* sample) and publishers are created with
//!   [`PUBLISHER_BACKPRESSURE`] = `DiscardData`, so a stalled reader can never block the 1 kHz
//!   loop. Readers drain their buffer each cycle, use the newest sample and detect gaps with
//!   `cycle`/`sequence`.
//! * **No history** (`history_size = 0`): a process that (re)connects never acts on an old
//!   setpoint or command.
//! * **Single writer** on setpoint, command, feedback and telemetry (`max_publishers = 1`) and
//!   single daemon (`max_servers = 1`, `max_notifiers = 1`): a second, rogue writer is refused
//!   with `ExceedsMaxSupportedPublishers` instead of interleaving its samples.
//! * **Control requests are not overwritten** (`enable_safe_overflow_for_requests = false`), so
//!   an `EStop` cannot be pushed out by later requests; clients use `DiscardData` and a timeout
//!   instead of blocking. Responses overflow (the daemon never blocks on a slow client).
//! * **Exact static config, verified after every open.** iceoryx2 0.10 checks a requested QoS
//!   only as a *lower bound* when it opens an existing service (`max_publishers = 2` satisfies a
//!   request for 1) and the payload by type name, size and alignment. A service pre-created by
//!   another process with `max_publishers = 2` would let a second, rogue publisher in next to the
//!   daemon. Every `open_*` helper here therefore reads the opened service's `static_config()`
//!   and compares every field with the numbers below ([`PubSubQos::verify`],
//!   [`EventQos::verify`], [`RequestResponseQos::verify`]): any difference is refused with
//!   [`ShmError::StaticConfigMismatch`], naming the service, the setting, what hiprehab requires
//!   and what was found.

use core::fmt::Debug;
use core::time::Duration;

use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{
    BackpressureStrategy, EventId, Node, PortFactory as _, ServiceName, ZeroCopySend,
};
use iceoryx2::service::builder::{event, publish_subscribe, request_response};
use iceoryx2::service::port_factory;
use iceoryx2::service::static_config::message_type_details::{TypeDetail, TypeVariant};
use iceoryx2::service::static_config::{
    event::StaticConfig as EventStaticConfig,
    publish_subscribe::StaticConfig as PubSubStaticConfig,
    request_response::StaticConfig as RequestResponseStaticConfig,
};
use iceoryx2::service::{ipc, Service};

use crate::{
    ControlRequest, ControlResponse, MotorCommand, MotorFeedback, PoseSetpoint, ShmError,
    Telemetry, EVENT_MOTOR_COMMAND, EVENT_MOTOR_FEEDBACK, EVENT_TELEMETRY, SERVICE_CONTROL,
    SERVICE_MOTOR_COMMAND, SERVICE_MOTOR_FEEDBACK, SERVICE_POSE_SETPOINT, SERVICE_TELEMETRY,
};

// ---------------------------------------------------------------------------------------------
// Numbers
// ---------------------------------------------------------------------------------------------

/// Service-level QoS of a publish-subscribe service (fixed at creation, verified at open).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubQos {
    /// Maximum concurrent publishers.
    pub max_publishers: usize,
    /// Maximum concurrent subscribers.
    pub max_subscribers: usize,
    /// Maximum nodes that may have the service open.
    pub max_nodes: usize,
    /// Samples a late-joining subscriber receives from the past.
    pub history_size: usize,
    /// Maximum (and default) receive buffer of a subscriber, samples.
    pub subscriber_max_buffer_size: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_max_borrowed_samples: usize,
    /// Full subscriber buffer drops its oldest sample (`true`) instead of applying backpressure.
    pub enable_safe_overflow: bool,
    /// Samples a publisher may have loaned at once (port setting, applied by [`publisher`]).
    pub publisher_max_loaned_samples: usize,
}

/// [`crate::SERVICE_POSE_SETPOINT`]: planner/CLI → daemon, 100 Hz–1 kHz.
pub const POSE_SETPOINT: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
    history_size: 0,
    subscriber_max_buffer_size: 4,
    subscriber_max_borrowed_samples: 2,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 2,
};

/// [`crate::SERVICE_MOTOR_COMMAND`]: daemon → motor-io, 1 kHz.
pub const MOTOR_COMMAND: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
    history_size: 0,
    subscriber_max_buffer_size: 4,
    subscriber_max_borrowed_samples: 2,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 2,
};

/// [`crate::SERVICE_MOTOR_FEEDBACK`]: motor-io → daemon, 1 kHz. One publisher: a real motor-io
/// and an emulator can never feed the daemon at the same time.
pub const MOTOR_FEEDBACK: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
    history_size: 0,
    subscriber_max_buffer_size: 4,
    subscriber_max_borrowed_samples: 2,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 2,
};

/// [`crate::SERVICE_TELEMETRY`]: daemon → logger/CLI, 1 kHz. The large buffer (0.5 s) lets a
/// logger that wakes every 10–100 ms keep every sample; other readers pass a smaller
/// `buffer_size` to [`subscriber`].
pub const TELEMETRY: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
    history_size: 0,
    subscriber_max_buffer_size: 512,
    subscriber_max_borrowed_samples: 4,
    enable_safe_overflow: true,
    publisher_max_loaned_samples: 2,
};

/// Backpressure strategy of every publisher, client and server created here: never wait for a
/// full receiver (only matters where overflow is disabled, i.e. control requests).
pub const PUBLISHER_BACKPRESSURE: BackpressureStrategy = BackpressureStrategy::DiscardData;

/// Event id of "a new sample was published" (the `notify()` default of [`notifier`]).
pub const EVENT_ID_SAMPLE: usize = 1;
/// Event id iceoryx2 emits when a notifier of the service is created.
pub const EVENT_ID_NOTIFIER_CREATED: usize = 2;
/// Event id iceoryx2 emits when a notifier of the service is dropped (orderly shutdown).
pub const EVENT_ID_NOTIFIER_DROPPED: usize = 3;
/// Event id iceoryx2 emits when a notifier's process is found dead (crash), e.g. the daemon
/// learns through the feedback event that motor-io died.
pub const EVENT_ID_NOTIFIER_DEAD: usize = 4;

/// Service-level QoS of an event (wake-up) service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventQos {
    /// Maximum concurrent notifiers.
    pub max_notifiers: usize,
    /// Maximum concurrent listeners.
    pub max_listeners: usize,
    /// Maximum nodes that may have the service open.
    pub max_nodes: usize,
    /// Largest event id.
    pub event_id_max_value: usize,
    /// Id emitted when a notifier is created.
    pub notifier_created_event: usize,
    /// Id emitted when a notifier is dropped.
    pub notifier_dropped_event: usize,
    /// Id emitted when a notifier is found dead.
    pub notifier_dead_event: usize,
    /// Deadline between notifications (`None`: none; staleness is judged from the samples).
    pub deadline: Option<Duration>,
}

const WAKEUP_EVENT: EventQos = EventQos {
    max_notifiers: 1,
    max_listeners: 8,
    max_nodes: 16,
    event_id_max_value: 15,
    notifier_created_event: EVENT_ID_NOTIFIER_CREATED,
    notifier_dropped_event: EVENT_ID_NOTIFIER_DROPPED,
    notifier_dead_event: EVENT_ID_NOTIFIER_DEAD,
    deadline: None,
};

/// [`crate::EVENT_MOTOR_COMMAND`]: notified by the daemon after each command.
pub const MOTOR_COMMAND_EVENT: EventQos = WAKEUP_EVENT;
/// [`crate::EVENT_MOTOR_FEEDBACK`]: notified by motor-io after each feedback.
pub const MOTOR_FEEDBACK_EVENT: EventQos = WAKEUP_EVENT;
/// [`crate::EVENT_TELEMETRY`]: notified by the daemon after each telemetry sample.
pub const TELEMETRY_EVENT: EventQos = WAKEUP_EVENT;

/// Service-level QoS of a request-response service (plus the port settings applied by
/// [`control_client`] / [`control_server`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestResponseQos {
    /// Maximum concurrent servers.
    pub max_servers: usize,
    /// Maximum concurrent clients.
    pub max_clients: usize,
    /// Maximum nodes that may have the service open.
    pub max_nodes: usize,
    /// Requests in flight per client.
    pub max_active_requests_per_client: usize,
    /// Responses buffered per pending request.
    pub max_response_buffer_size: usize,
    /// Requests a client may have loaned at once.
    pub max_loaned_requests: usize,
    /// Responses a client may hold at once per pending request.
    pub max_borrowed_responses_per_pending_response: usize,
    /// Server's full request buffer overwrites the oldest request.
    pub enable_safe_overflow_for_requests: bool,
    /// Client's full response buffer overwrites the oldest response.
    pub enable_safe_overflow_for_responses: bool,
    /// Requests are delivered even if the client drops the pending response first.
    pub enable_fire_and_forget_requests: bool,
    /// Responses the server may have loaned at once per request (port setting).
    pub server_max_loaned_responses_per_request: usize,
}

/// [`crate::SERVICE_CONTROL`]: operator CLI ↔ daemon.
pub const CONTROL: RequestResponseQos = RequestResponseQos {
    max_servers: 1,
    max_clients: 8,
    max_nodes: 16,
    max_active_requests_per_client: 4,
    max_response_buffer_size: 4,
    max_loaned_requests: 2,
    max_borrowed_responses_per_pending_response: 2,
    enable_safe_overflow_for_requests: false,
    enable_safe_overflow_for_responses: true,
    enable_fire_and_forget_requests: true,
    server_max_loaned_responses_per_request: 2,
};

// ---------------------------------------------------------------------------------------------
// Applying the numbers to builders
// ---------------------------------------------------------------------------------------------

impl PubSubQos {
    /// Sets every service-level field on an iceoryx2 publish-subscribe builder.
    pub fn apply<T: Debug + ZeroCopySend, S: Service>(
        &self,
        builder: publish_subscribe::Builder<T, (), S>,
    ) -> publish_subscribe::Builder<T, (), S> {
        builder
            .max_publishers(self.max_publishers)
            .max_subscribers(self.max_subscribers)
            .max_nodes(self.max_nodes)
            .history_size(self.history_size)
            .subscriber_max_buffer_size(self.subscriber_max_buffer_size)
            .subscriber_max_borrowed_samples(self.subscriber_max_borrowed_samples)
            .enable_safe_overflow(self.enable_safe_overflow)
    }
}

impl EventQos {
    /// Sets every service-level field on an iceoryx2 event builder.
    pub fn apply<S: Service>(&self, builder: event::Builder<S>) -> event::Builder<S> {
        let builder = builder
            .max_notifiers(self.max_notifiers)
            .max_listeners(self.max_listeners)
            .max_nodes(self.max_nodes)
            .event_id_max_value(self.event_id_max_value)
            .notifier_created_event(EventId::new(self.notifier_created_event))
            .notifier_dropped_event(EventId::new(self.notifier_dropped_event))
            .notifier_dead_event(EventId::new(self.notifier_dead_event));
        match self.deadline {
            Some(d) => builder.deadline(d),
            None => builder.disable_deadline(),
        }
    }
}

impl RequestResponseQos {
    /// Sets every service-level field on an iceoryx2 request-response builder.
    pub fn apply<Req: Debug + ZeroCopySend, Res: Debug + ZeroCopySend, S: Service>(
        &self,
        builder: request_response::Builder<Req, (), Res, (), S>,
    ) -> request_response::Builder<Req, (), Res, (), S> {
        builder
            .max_servers(self.max_servers)
            .max_clients(self.max_clients)
            .max_nodes(self.max_nodes)
            .max_active_requests_per_client(self.max_active_requests_per_client)
            .max_response_buffer_size(self.max_response_buffer_size)
            .max_loaned_requests(self.max_loaned_requests)
            .max_borrowed_responses_per_pending_response(
                self.max_borrowed_responses_per_pending_response,
            )
            .enable_safe_overflow_for_requests(self.enable_safe_overflow_for_requests)
            .enable_safe_overflow_for_responses(self.enable_safe_overflow_for_responses)
            .enable_fire_and_forget_requests(self.enable_fire_and_forget_requests)
    }
}

// ---------------------------------------------------------------------------------------------
// Verifying an opened service (iceoryx2 checks only lower bounds on open)
// ---------------------------------------------------------------------------------------------

/// `Err(StaticConfigMismatch)` unless `found == expected`.
fn require<V: PartialEq + Debug>(
    service: &'static str,
    setting: &'static str,
    expected: V,
    found: V,
) -> Result<(), ShmError> {
    if expected == found {
        Ok(())
    } else {
        Err(ShmError::StaticConfigMismatch {
            service,
            setting,
            expected: format!("{expected:?}"),
            found: format!("{found:?}"),
        })
    }
}

/// The payload (and the absent user header) of a service must be exactly `T` and `()`.
fn require_types<T: ZeroCopySend>(
    service: &'static str,
    what: &'static str,
    found: &TypeDetail,
) -> Result<(), ShmError> {
    require(
        service,
        what,
        TypeDetail::new::<T>(TypeVariant::FixedSize),
        *found,
    )
}

impl PubSubQos {
    /// Checks the static config of an opened service against these numbers and payload `T`,
    /// exactly (iceoryx2 accepts any service whose limits are at least the requested ones).
    pub fn verify<T: Debug + ZeroCopySend>(
        &self,
        service: &'static str,
        found: &PubSubStaticConfig,
    ) -> Result<(), ShmError> {
        require(
            service,
            "max_publishers",
            self.max_publishers,
            found.max_publishers(),
        )?;
        require(
            service,
            "max_subscribers",
            self.max_subscribers,
            found.max_subscribers(),
        )?;
        require(service, "max_nodes", self.max_nodes, found.max_nodes())?;
        require(
            service,
            "history_size",
            self.history_size,
            found.history_size(),
        )?;
        require(
            service,
            "subscriber_max_buffer_size",
            self.subscriber_max_buffer_size,
            found.subscriber_max_buffer_size(),
        )?;
        require(
            service,
            "subscriber_max_borrowed_samples",
            self.subscriber_max_borrowed_samples,
            found.subscriber_max_borrowed_samples(),
        )?;
        require(
            service,
            "enable_safe_overflow",
            self.enable_safe_overflow,
            found.has_safe_overflow(),
        )?;
        let types = found.message_type_details();
        require_types::<T>(service, "payload type", &types.payload)?;
        require_types::<()>(service, "user header type", &types.user_header)
    }
}

impl EventQos {
    /// Checks the static config of an opened event service against these numbers, exactly.
    pub fn verify(&self, service: &'static str, found: &EventStaticConfig) -> Result<(), ShmError> {
        require(
            service,
            "max_notifiers",
            self.max_notifiers,
            found.max_notifiers(),
        )?;
        require(
            service,
            "max_listeners",
            self.max_listeners,
            found.max_listeners(),
        )?;
        require(service, "max_nodes", self.max_nodes, found.max_nodes())?;
        require(
            service,
            "event_id_max_value",
            self.event_id_max_value,
            found.event_id_max_value(),
        )?;
        require(
            service,
            "notifier_created_event",
            Some(EventId::new(self.notifier_created_event)),
            found.notifier_created_event(),
        )?;
        require(
            service,
            "notifier_dropped_event",
            Some(EventId::new(self.notifier_dropped_event)),
            found.notifier_dropped_event(),
        )?;
        require(
            service,
            "notifier_dead_event",
            Some(EventId::new(self.notifier_dead_event)),
            found.notifier_dead_event(),
        )?;
        require(service, "deadline", self.deadline, found.deadline())
    }
}

impl RequestResponseQos {
    /// Checks the static config of an opened request-response service against these numbers
    /// and the types `Req` → `Res`, exactly.
    pub fn verify<Req: Debug + ZeroCopySend, Res: Debug + ZeroCopySend>(
        &self,
        service: &'static str,
        found: &RequestResponseStaticConfig,
    ) -> Result<(), ShmError> {
        require(
            service,
            "max_servers",
            self.max_servers,
            found.max_servers(),
        )?;
        require(
            service,
            "max_clients",
            self.max_clients,
            found.max_clients(),
        )?;
        require(service, "max_nodes", self.max_nodes, found.max_nodes())?;
        require(
            service,
            "max_active_requests_per_client",
            self.max_active_requests_per_client,
            found.max_active_requests_per_client(),
        )?;
        require(
            service,
            "max_response_buffer_size",
            self.max_response_buffer_size,
            found.max_response_buffer_size(),
        )?;
        require(
            service,
            "max_loaned_requests",
            self.max_loaned_requests,
            found.max_loaned_requests(),
        )?;
        require(
            service,
            "max_borrowed_responses_per_pending_response",
            self.max_borrowed_responses_per_pending_response,
            found.max_borrowed_responses_per_pending_response(),
        )?;
        require(
            service,
            "enable_safe_overflow_for_requests",
            self.enable_safe_overflow_for_requests,
            found.has_safe_overflow_for_requests(),
        )?;
        require(
            service,
            "enable_safe_overflow_for_responses",
            self.enable_safe_overflow_for_responses,
            found.has_safe_overflow_for_responses(),
        )?;
        require(
            service,
            "enable_fire_and_forget_requests",
            self.enable_fire_and_forget_requests,
            found.does_support_fire_and_forget_requests(),
        )?;
        let req = found.request_message_type_details();
        require_types::<Req>(service, "request payload type", &req.payload)?;
        require_types::<()>(service, "request user header type", &req.user_header)?;
        let res = found.response_message_type_details();
        require_types::<Res>(service, "response payload type", &res.payload)?;
        require_types::<()>(service, "response user header type", &res.user_header)
    }
}

// ---------------------------------------------------------------------------------------------
// Opening the services
// ---------------------------------------------------------------------------------------------

/// Port factory of a hiprehab publish-subscribe service.
pub type PubSubService<T, S = ipc::Service> =
    port_factory::publish_subscribe::PortFactory<S, T, ()>;
/// [`crate::SERVICE_POSE_SETPOINT`].
pub type PoseSetpointService<S = ipc::Service> = PubSubService<PoseSetpoint, S>;
/// [`crate::SERVICE_MOTOR_COMMAND`].
pub type MotorCommandService<S = ipc::Service> = PubSubService<MotorCommand, S>;
/// [`crate::SERVICE_MOTOR_FEEDBACK`].
pub type MotorFeedbackService<S = ipc::Service> = PubSubService<MotorFeedback, S>;
/// [`crate::SERVICE_TELEMETRY`].
pub type TelemetryService<S = ipc::Service> = PubSubService<Telemetry, S>;
/// Event services ([`crate::EVENT_MOTOR_COMMAND`], …).
pub type EventService<S = ipc::Service> = port_factory::event::PortFactory<S>;
/// [`crate::SERVICE_CONTROL`].
pub type ControlService<S = ipc::Service> =
    port_factory::request_response::PortFactory<S, ControlRequest, (), ControlResponse, ()>;

/// Publisher on a hiprehab service.
pub type HiPublisher<T, S = ipc::Service> = Publisher<S, T, ()>;
/// Subscriber on a hiprehab service.
pub type HiSubscriber<T, S = ipc::Service> = Subscriber<S, T, ()>;
/// Control client (operator CLI).
pub type ControlClient<S = ipc::Service> = Client<S, ControlRequest, (), ControlResponse, ()>;
/// Control server (daemon).
pub type ControlServer<S = ipc::Service> = Server<S, ControlRequest, (), ControlResponse, ()>;

fn service_name(name: &'static str) -> Result<ServiceName, ShmError> {
    ServiceName::new(name).map_err(|_| ShmError::InvalidServiceName(name))
}

/// Opens (or creates) publish-subscribe service `name` for `T` with `qos`.
pub fn open_pubsub<T: Debug + ZeroCopySend, S: Service>(
    node: &Node<S>,
    name: &'static str,
    qos: &PubSubQos,
) -> Result<PubSubService<T, S>, ShmError> {
    let service = qos
        .apply(
            node.service_builder(&service_name(name)?)
                .publish_subscribe::<T>(),
        )
        .open_or_create()
        .map_err(|source| ShmError::PublishSubscribe {
            service: name,
            source,
        })?;
    qos.verify::<T>(name, service.static_config())?;
    Ok(service)
}

/// Opens (or creates) event service `name` with `qos`.
pub fn open_event<S: Service>(
    node: &Node<S>,
    name: &'static str,
    qos: &EventQos,
) -> Result<EventService<S>, ShmError> {
    let service = qos
        .apply(node.service_builder(&service_name(name)?).event())
        .open_or_create()
        .map_err(|source| ShmError::Event {
            service: name,
            source,
        })?;
    qos.verify(name, service.static_config())?;
    Ok(service)
}

/// [`crate::SERVICE_POSE_SETPOINT`] with [`POSE_SETPOINT`].
pub fn open_setpoint_service<S: Service>(
    node: &Node<S>,
) -> Result<PoseSetpointService<S>, ShmError> {
    open_pubsub(node, SERVICE_POSE_SETPOINT, &POSE_SETPOINT)
}

/// [`crate::SERVICE_MOTOR_COMMAND`] with [`MOTOR_COMMAND`].
pub fn open_command_service<S: Service>(
    node: &Node<S>,
) -> Result<MotorCommandService<S>, ShmError> {
    open_pubsub(node, SERVICE_MOTOR_COMMAND, &MOTOR_COMMAND)
}

/// [`crate::SERVICE_MOTOR_FEEDBACK`] with [`MOTOR_FEEDBACK`].
pub fn open_feedback_service<S: Service>(
    node: &Node<S>,
) -> Result<MotorFeedbackService<S>, ShmError> {
    open_pubsub(node, SERVICE_MOTOR_FEEDBACK, &MOTOR_FEEDBACK)
}

/// [`crate::SERVICE_TELEMETRY`] with [`TELEMETRY`].
pub fn open_telemetry_service<S: Service>(node: &Node<S>) -> Result<TelemetryService<S>, ShmError> {
    open_pubsub(node, SERVICE_TELEMETRY, &TELEMETRY)
}

/// [`crate::SERVICE_CONTROL`] with [`CONTROL`].
pub fn open_control_service<S: Service>(node: &Node<S>) -> Result<ControlService<S>, ShmError> {
    let service = CONTROL
        .apply(
            node.service_builder(&service_name(SERVICE_CONTROL)?)
                .request_response::<ControlRequest, ControlResponse>(),
        )
        .open_or_create()
        .map_err(|source| ShmError::RequestResponse {
            service: SERVICE_CONTROL,
            source,
        })?;
    CONTROL.verify::<ControlRequest, ControlResponse>(SERVICE_CONTROL, service.static_config())?;
    Ok(service)
}

/// [`crate::EVENT_MOTOR_COMMAND`] with [`MOTOR_COMMAND_EVENT`].
pub fn open_command_event<S: Service>(node: &Node<S>) -> Result<EventService<S>, ShmError> {
    open_event(node, EVENT_MOTOR_COMMAND, &MOTOR_COMMAND_EVENT)
}

/// [`crate::EVENT_MOTOR_FEEDBACK`] with [`MOTOR_FEEDBACK_EVENT`].
pub fn open_feedback_event<S: Service>(node: &Node<S>) -> Result<EventService<S>, ShmError> {
    open_event(node, EVENT_MOTOR_FEEDBACK, &MOTOR_FEEDBACK_EVENT)
}

/// [`crate::EVENT_TELEMETRY`] with [`TELEMETRY_EVENT`].
pub fn open_telemetry_event<S: Service>(node: &Node<S>) -> Result<EventService<S>, ShmError> {
    open_event(node, EVENT_TELEMETRY, &TELEMETRY_EVENT)
}

// ---------------------------------------------------------------------------------------------
// Ports
// ---------------------------------------------------------------------------------------------

/// Publisher with `qos.publisher_max_loaned_samples` and [`PUBLISHER_BACKPRESSURE`].
/// Fails with `ExceedsMaxSupportedPublishers` on a single-publisher service that already has
/// one.
pub fn publisher<T: Debug + ZeroCopySend, S: Service>(
    service: &PubSubService<T, S>,
    qos: &PubSubQos,
) -> Result<HiPublisher<T, S>, ShmError> {
    Ok(service
        .publisher_builder()
        .max_loaned_samples(qos.publisher_max_loaned_samples)
        .backpressure_strategy(PUBLISHER_BACKPRESSURE)
        .create()?)
}

/// Subscriber; `buffer_size` `None` = the service maximum, otherwise clamped to 1..=maximum.
pub fn subscriber<T: Debug + ZeroCopySend, S: Service>(
    service: &PubSubService<T, S>,
    buffer_size: Option<usize>,
) -> Result<HiSubscriber<T, S>, ShmError> {
    let builder = service.subscriber_builder();
    let builder = match buffer_size {
        Some(n) => {
            let max = service.static_config().subscriber_max_buffer_size();
            builder.buffer_size(n.clamp(1, max))
        }
        None => builder,
    };
    Ok(builder.create()?)
}

/// Notifier whose `notify()` sends [`EVENT_ID_SAMPLE`].
pub fn notifier<S: Service>(service: &EventService<S>) -> Result<Notifier<S>, ShmError> {
    Ok(service
        .notifier_builder()
        .default_event_id(EventId::new(EVENT_ID_SAMPLE))
        .create()?)
}

/// Listener.
pub fn listener<S: Service>(service: &EventService<S>) -> Result<Listener<S>, ShmError> {
    Ok(service.listener_builder().create()?)
}

/// Control server (the daemon): [`PUBLISHER_BACKPRESSURE`] for responses. Fails with
/// `ExceedsMaxSupportedServers` if a daemon already serves.
pub fn control_server<S: Service>(
    service: &ControlService<S>,
) -> Result<ControlServer<S>, ShmError> {
    Ok(service
        .server_builder()
        .max_loaned_responses_per_request(CONTROL.server_max_loaned_responses_per_request)
        .backpressure_strategy(PUBLISHER_BACKPRESSURE)
        .create()?)
}

/// Control client (the CLI): [`PUBLISHER_BACKPRESSURE`] for requests (a stuck daemon makes the
/// client time out rather than hang).
pub fn control_client<S: Service>(
    service: &ControlService<S>,
) -> Result<ControlClient<S>, ShmError> {
    Ok(service
        .client_builder()
        .backpressure_strategy(PUBLISHER_BACKPRESSURE)
        .create()?)
}
