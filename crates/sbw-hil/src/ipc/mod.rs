//! iceoryx2 shared memory: the one place that opens the daemon's services,
//! for both ends (the daemon's publisher and tuning threads, `sbw
//! telemetry`, `sbw tune`, the Foxglove bridge), so every port requests
//! the same service settings (`sbw_msg::service`); a Python or C
//! subscriber must request the same ones (docs/telemetry.md), or opening
//! fails.
//!
//! Nothing here runs on the real-time thread: opening a port, and a
//! publisher's first send after a subscriber connects, map shared memory
//! and allocate (`Publisher::send` updates its connections), so the loop
//! hands its records to a publisher thread through a wait-free queue.

pub mod publish;
pub mod subscribe;

use core::fmt::Debug;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use sbw_msg::tune::{settings as tune_settings, TuneRequest, TuneResponse};
use sbw_msg::{service, Message};

/// The iceoryx2 service flavour: inter-process, each port used by one
/// thread.
pub type Ipc = ipc::Service;

/// Why a shared-memory resource could not be opened.
#[derive(Debug, Clone, thiserror::Error)]
#[error("iceoryx2: {what}: {detail}")]
pub struct IpcError {
    /// What was being opened (`node`, `service sbw/default/torque`, ...).
    pub what: String,
    /// iceoryx2's error.
    pub detail: String,
}

impl IpcError {
    /// An error opening `what`.
    pub fn new(what: impl Into<String>, detail: impl Debug) -> IpcError {
        IpcError {
            what: what.into(),
            detail: format!("{detail:?}"),
        }
    }
}

/// A node named `name` (`sbw-daemon`, `sbw-telemetry`, ...). iceoryx2's
/// own signal handling is off: the daemon's handlers (ramp on
/// INT/TERM/HUP/QUIT) must stay the only ones. Dead nodes (a daemon or a
/// subscriber killed with SIGKILL) are cleaned up first, so their stale
/// shared memory never blocks a restart.
pub fn node(name: &str) -> Result<Node<Ipc>, IpcError> {
    let node_name =
        NodeName::new(name).map_err(|e| IpcError::new(format!("node name {name:?}"), e))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| IpcError::new(format!("node {name:?}"), e))?;
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

/// `<prefix>/<suffix>` as a service name.
pub fn service_name(prefix: &str, suffix: &str) -> Result<ServiceName, IpcError> {
    let full = format!("{prefix}/{suffix}");
    ServiceName::new(&full).map_err(|e| IpcError::new(format!("service name {full:?}"), e))
}

/// A stream's publish-subscribe service, opened or created with the
/// settings of `sbw_msg::service` (safe overflow on: a slow subscriber
/// loses its oldest samples, the publisher never waits).
pub fn stream<T: Message + Debug + ZeroCopySend>(
    node: &Node<Ipc>,
    prefix: &str,
    suffix: &str,
) -> Result<publish_subscribe::PortFactory<Ipc, T, ()>, IpcError> {
    let name = service_name(prefix, suffix)?;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(service::SUBSCRIBER_BUFFER)
        .history_size(service::HISTORY)
        .max_subscribers(service::MAX_SUBSCRIBERS)
        .max_publishers(service::MAX_PUBLISHERS)
        .max_nodes(service::MAX_NODES)
        .open_or_create()
        .map_err(|e| IpcError::new(format!("service {name}"), e))
}

/// An event service (`sbw_msg::service::EVENTS` or `SAMPLES`).
pub fn events(
    node: &Node<Ipc>,
    prefix: &str,
    suffix: &str,
) -> Result<event::PortFactory<Ipc>, IpcError> {
    let name = service_name(prefix, suffix)?;
    node.service_builder(&name)
        .event()
        .max_listeners(service::MAX_LISTENERS)
        .max_notifiers(service::MAX_NOTIFIERS)
        .max_nodes(service::MAX_NODES)
        .event_id_max_value(service::EVENT_ID_MAX)
        .open_or_create()
        .map_err(|e| IpcError::new(format!("event service {name}"), e))
}

/// The request-response service of live tuning, `<prefix>/tune`
/// (`sbw_msg::tune`), with the settings of `sbw_msg::tune::settings`.
/// The daemon's tuning thread creates it (`create = true`: open or
/// create); a client only opens it (`create = false`), so a daemon that
/// does not serve tuning gives [`TuneOpenError::Absent`].
pub fn tune(
    node: &Node<Ipc>,
    prefix: &str,
    create: bool,
) -> Result<request_response::PortFactory<Ipc, TuneRequest, (), TuneResponse, ()>, TuneOpenError> {
    let name = service_name(prefix, sbw_msg::tune::SERVICE)?;
    let b = node
        .service_builder(&name)
        .request_response::<TuneRequest, TuneResponse>()
        .enable_safe_overflow_for_requests(false)
        .enable_safe_overflow_for_responses(false)
        .max_active_requests_per_client(tune_settings::MAX_ACTIVE_REQUESTS_PER_CLIENT)
        .max_response_buffer_size(tune_settings::MAX_RESPONSE_BUFFER)
        .max_servers(tune_settings::MAX_SERVERS)
        .max_clients(tune_settings::MAX_CLIENTS)
        .max_nodes(tune_settings::MAX_NODES);
    if create {
        b.open_or_create()
            .map_err(|e| IpcError::new(format!("service {name}"), e).into())
    } else {
        b.open().map_err(|e| {
            use iceoryx2::service::builder::request_response::RequestResponseOpenError as E;
            match e {
                E::DoesNotExist => TuneOpenError::Absent(name.to_string()),
                e => IpcError::new(format!("service {name}"), e).into(),
            }
        })
    }
}

/// Why the tuning service could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum TuneOpenError {
    /// No daemon serves it.
    #[error("no daemon serves {0}: none runs with this prefix, or its tuning is disabled ([telemetry] enabled = false or tuning = false)")]
    Absent(String),
    /// Anything else.
    #[error(transparent)]
    Ipc(#[from] IpcError),
}
