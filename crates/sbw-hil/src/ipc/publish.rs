//! The daemon's publishing end: the torque, angle and status streams and
//! the `events` and `samples` notifiers of one prefix, fed from the
//! engine's publisher queues ([`crate::engine::PublishConsumers`]) by a
//! non-real-time thread (`sbw-pub` in [`crate::daemon::run`]; the calling
//! thread between loop slices in `daemon::run_simulated`).
//!
//! Per record: one [`sbw_msg::TorqueSample`] and one
//! [`sbw_msg::AngleSample`] (loaned, written in place, sent; safe overflow
//! is on, so a slow subscriber loses its oldest samples and the publisher
//! never waits). A [`sbw_msg::StatusSample`] every `status_every_ticks`
//! ticks and after every state change. After each batch one
//! `event::NEW_SAMPLES` on `samples`; on every state change `STATE_BASE +
//! state` on `events`, on a fault `FAULT_BASE + reason code` too, and
//! `event::RETUNED` for an applied live-tuning change.

use super::{events, node, stream, Ipc, IpcError};
use crate::clock::{Clock, RealClock};
use crate::daemon::StatsSummary;
use crate::engine::{Event, PublishConsumers, State, TickRecord};
use crate::telemetry::samples::Converter;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::prelude::*;
use sbw_msg::{event, service, AngleSample, StatusSample, TorqueSample};

/// What a publisher did, for the run report.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct PublishCounters {
    /// Records published (one torque and one angle sample each).
    pub records: u64,
    /// Status samples published.
    pub status: u64,
    /// Samples that could not be loaned or sent.
    pub failed: u64,
    /// Notifications that failed.
    pub notify_failed: u64,
    /// Batches (one `NEW_SAMPLES` notification each).
    pub batches: u64,
}

/// The daemon's ports on one prefix.
pub struct StreamPublisher {
    torque: IoxPublisher<Ipc, TorqueSample, ()>,
    angle: IoxPublisher<Ipc, AngleSample, ()>,
    status: IoxPublisher<Ipc, StatusSample, ()>,
    events: Notifier<Ipc>,
    samples: Notifier<Ipc>,
    // the node outlives its ports (declared last: dropped last)
    _node: Node<Ipc>,
    conv: Converter,
    status_every_ticks: u64,
    next_status: u64,
    last_state: Option<u8>,
    last: Option<TickRecord>,
    clock: RealClock,
    log: Option<std::sync::Arc<crate::log::LogHealth>>,
    /// What was published.
    pub counters: PublishCounters,
}

fn send<T: core::fmt::Debug + ZeroCopySend>(
    p: &IoxPublisher<Ipc, T, ()>,
    v: T,
    failed: &mut u64,
) -> bool {
    let ok = match p.loan_uninit() {
        Ok(s) => s.write_payload(v).send().is_ok(),
        Err(_) => false,
    };
    if !ok {
        *failed += 1;
    }
    ok
}

impl StreamPublisher {
    /// Opens (or creates) the services of `prefix` and their publishers
    /// and notifiers, on a node of its own named `node_name`. Fails when
    /// another live daemon publishes on the prefix (one publisher per
    /// stream).
    pub fn open(
        node_name: &str,
        prefix: &str,
        conv: Converter,
        status_every_ticks: u64,
    ) -> Result<StreamPublisher, IpcError> {
        let n = node(node_name)?;
        let what = |s: &str| format!("publisher on {prefix}/{s}");
        let torque = stream::<TorqueSample>(&n, prefix, service::TORQUE)?
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::new(what(service::TORQUE), e))?;
        let angle = stream::<AngleSample>(&n, prefix, service::ANGLE)?
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::new(what(service::ANGLE), e))?;
        let status = stream::<StatusSample>(&n, prefix, service::STATUS)?
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::new(what(service::STATUS), e))?;
        let events_port = events(&n, prefix, service::EVENTS)?
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::new(format!("notifier on {prefix}/{}", service::EVENTS), e))?;
        let samples = events(&n, prefix, service::SAMPLES)?
            .notifier_builder()
            .default_event_id(EventId::new(event::NEW_SAMPLES))
            .create()
            .map_err(|e| IpcError::new(format!("notifier on {prefix}/{}", service::SAMPLES), e))?;
        Ok(StreamPublisher {
            torque,
            angle,
            status,
            events: events_port,
            samples,
            _node: n,
            conv,
            status_every_ticks: status_every_ticks.max(1),
            next_status: 0,
            last_state: None,
            log: None,
            last: None,
            clock: RealClock,
            counters: PublishCounters::default(),
        })
    }

    fn notify(&mut self, id: usize) {
        if self
            .events
            .notify_with_custom_event_id(EventId::new(id))
            .is_err()
        {
            self.counters.notify_failed += 1;
        }
    }

    fn on_event(&mut self, e: &Event) {
        self.conv.note_event(e);
        if e.is_retune() {
            // not a transition: a live-tuning change was applied
            self.notify(event::RETUNED);
            return;
        }
        self.notify(event::STATE_BASE + e.to as usize);
        if e.to == State::Fault {
            self.notify(event::FAULT_BASE + e.reason.code() as usize);
        }
    }

    fn publish_status(&mut self, r: &TickRecord, timing: &StatsSummary) {
        let now = self.clock.now();
        let log = self.log.as_ref().map_or((0, 0), |h| h.get());
        let s = self.conv.status(r, timing, now, self.counters.failed, log);
        let mut failed = 0;
        if send(&self.status, s, &mut failed) {
            self.counters.status += 1;
        }
        self.counters.failed += failed;
    }

    /// The status samples carry this log's state (flags and files).
    pub fn set_log_health(&mut self, h: std::sync::Arc<crate::log::LogHealth>) {
        self.log = Some(h);
    }

    /// Drains both queues and publishes; `timing` reads the loop's
    /// figures (called only when a status sample is due). Returns the
    /// records published.
    pub fn publish_batch(
        &mut self,
        q: &mut PublishConsumers,
        timing: impl Fn() -> StatsSummary,
    ) -> u64 {
        let mut n = 0;
        while let Ok(r) = q.records.pop() {
            while q.events.peek().is_ok_and(|e| e.tick <= r.tick) {
                if let Ok(e) = q.events.pop() {
                    self.on_event(&e);
                }
            }
            self.conv.note(&r);
            let now = self.clock.now();
            let mut failed = 0;
            send(&self.torque, self.conv.torque(&r, now), &mut failed);
            send(&self.angle, self.conv.angle(&r, now), &mut failed);
            self.counters.failed += failed;
            self.counters.records += 1;
            n += 1;
            let changed = self.last_state != Some(r.state_after);
            if changed || r.tick >= self.next_status {
                self.publish_status(&r, &timing());
                self.next_status = r.tick + self.status_every_ticks;
            }
            self.last_state = Some(r.state_after);
            self.last = Some(r);
        }
        // transitions without a record of their own (an immediate stop
        // from the loop, or records the queue could not take)
        while let Ok(e) = q.events.pop() {
            self.on_event(&e);
            if let Some(mut r) = self.last {
                if self.last_state != Some(e.to as u8) {
                    r.state_after = e.to as u8;
                    self.last_state = Some(r.state_after);
                    self.publish_status(&r, &timing());
                }
            }
        }
        if n > 0 {
            self.counters.batches += 1;
            if self.samples.notify().is_err() {
                self.counters.notify_failed += 1;
            }
        }
        n
    }
}
