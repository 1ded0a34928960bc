//! The subscribing end of a daemon's streams (`sbw telemetry`; the
//! Foxglove bridge opens its own, through the same [`super::stream`]):
//! subscribers on the torque, angle and status streams
//! and listeners on `samples` and `events`, opened with the same settings
//! as the publisher ([`super::stream`]). Opening creates the services when
//! no daemon runs yet: a subscriber started first simply waits, and one
//! that outlives its daemon keeps the services, so a restarted daemon
//! publishes into them again and the subscriber receives without
//! reopening.

use super::{events, node, stream, Ipc, IpcError};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use sbw_msg::{service, AngleSample, StatusSample, TorqueSample};

/// Subscribers on one prefix.
pub struct StreamSubscriber {
    torque: Subscriber<Ipc, TorqueSample, ()>,
    angle: Subscriber<Ipc, AngleSample, ()>,
    status: Subscriber<Ipc, StatusSample, ()>,
    samples: Listener<Ipc>,
    events: Listener<Ipc>,
    torque_service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, TorqueSample, ()>,
    _node: Node<Ipc>,
}

fn take<T: Copy + core::fmt::Debug + ZeroCopySend>(s: &Subscriber<Ipc, T, ()>) -> Option<T> {
    match s.receive() {
        Ok(Some(sample)) => Some(*sample.payload()),
        _ => None,
    }
}

impl StreamSubscriber {
    /// Opens (or creates) the services of `prefix` with a node named
    /// `node_name`.
    pub fn open(node_name: &str, prefix: &str) -> Result<StreamSubscriber, IpcError> {
        let n = node(node_name)?;
        let what = |s: &str| format!("subscriber on {prefix}/{s}");
        let torque_service = stream::<TorqueSample>(&n, prefix, service::TORQUE)?;
        let torque = torque_service
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::new(what(service::TORQUE), e))?;
        let angle = stream::<AngleSample>(&n, prefix, service::ANGLE)?
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::new(what(service::ANGLE), e))?;
        let status = stream::<StatusSample>(&n, prefix, service::STATUS)?
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::new(what(service::STATUS), e))?;
        let samples = events(&n, prefix, service::SAMPLES)?
            .listener_builder()
            .create()
            .map_err(|e| IpcError::new(format!("listener on {prefix}/{}", service::SAMPLES), e))?;
        let events_l = events(&n, prefix, service::EVENTS)?
            .listener_builder()
            .create()
            .map_err(|e| IpcError::new(format!("listener on {prefix}/{}", service::EVENTS), e))?;
        Ok(StreamSubscriber {
            torque,
            angle,
            status,
            samples,
            events: events_l,
            torque_service,
            _node: n,
        })
    }

    /// The next torque sample, if any.
    pub fn torque(&self) -> Option<TorqueSample> {
        take(&self.torque)
    }

    /// The next angle sample, if any.
    pub fn angle(&self) -> Option<AngleSample> {
        take(&self.angle)
    }

    /// The next status sample, if any.
    pub fn status(&self) -> Option<StatusSample> {
        take(&self.status)
    }

    /// Whether a daemon publishes on the prefix now (the torque stream
    /// has a live publisher).
    pub fn daemon_present(&self) -> bool {
        // a daemon killed with SIGKILL leaves its publisher registered
        // until some node removes the dead ones: do it here (a scan of
        // the node directory, so call it a few times a second at most)
        let _ = self._node.try_cleanup_dead_nodes();
        self.torque_service.dynamic_config().number_of_publishers() > 0
    }

    /// Waits up to `timeout` for a `samples` notification (returns at
    /// once when one is pending). Whether one came.
    pub fn wait_samples(&self, timeout: core::time::Duration) -> bool {
        let mut got = false;
        let _ = self.samples.timed_wait(|_| got = true, timeout);
        got
    }

    /// The `events` ids that arrived since the last call (state changes:
    /// `STATE_BASE + state`; faults: `FAULT_BASE + reason code`; applied
    /// tuning changes: `RETUNED`).
    pub fn events(&self, out: &mut Vec<usize>) {
        let _ = self.events.try_wait(|a| out.push(a.id.as_value()));
    }
}
