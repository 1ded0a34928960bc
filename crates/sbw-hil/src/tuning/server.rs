//! The `<prefix>/tune` request-response service: the daemon's tuning
//! thread (`sbw-tune`, never real-time) and the client `sbw tune` uses.
//!
//! A request is decoded strictly (version, operation, UTF-8 key, known
//! key, arity), validated and designed by the [`Tuner`], handed to the
//! loop through the [`DesignOutbox`], and answered once the loop says at
//! which tick it applied the change. Requests are served one at a time,
//! so at most one change is in flight. The service and its ports are
//! opened by [`crate::ipc::tune`] only.

use super::link::{DesignOutbox, Refusal, Retune};
use super::{Key, Prepared, TuneChange, TuneError, Tuner, KEYS};
use crate::clock::{idle_ms, Stopwatch};
use crate::ipc::{self, IpcError, TuneOpenError};
use core::sync::atomic::{AtomicBool, Ordering};
use sbw_msg::tune::{get_str, op, put_str, status, TuneRequest, TuneResponse, MAX_VALUES};
use std::sync::Arc;

/// A decoded request.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Set a key.
    Set(Key, Vec<f64>),
    /// Get a key's entry.
    Get(Key),
    /// Every key's entry.
    List,
}

/// Decodes a request; a malformed one is an error naming what is wrong.
pub fn decode(r: &TuneRequest) -> Result<Request, TuneError> {
    if r.version != sbw_msg::VERSION {
        return Err(TuneError::Version {
            got: r.version,
            expected: sbw_msg::VERSION,
        });
    }
    if r.op == op::LIST {
        return Ok(Request::List);
    }
    if r.op != op::SET && r.op != op::GET {
        return Err(TuneError::UnknownOp(r.op));
    }
    let name = get_str(&r.key).map_err(|_| TuneError::BadUtf8)?;
    let key = Key::parse(name).ok_or_else(|| TuneError::UnknownKey(name.to_string()))?;
    if r.op == op::GET {
        return Ok(Request::Get(key));
    }
    let n = r.count as usize;
    if n != key.arity() || n > MAX_VALUES {
        return Err(TuneError::Arity {
            key,
            expected: key.arity(),
            got: n,
        });
    }
    Ok(Request::Set(key, r.values[..n].to_vec()))
}

/// A set request for `key` with `values` (more than [`MAX_VALUES`] are
/// cut; the count says how many were given, so the server refuses it).
pub fn set_request(key: &str, values: &[f64]) -> TuneRequest {
    let mut r = TuneRequest::new(op::SET);
    put_str(&mut r.key, key);
    r.count = values.len().min(u32::MAX as usize) as u32;
    for (d, v) in r.values.iter_mut().zip(values) {
        *d = *v;
    }
    r
}

/// A get request for `key`.
pub fn get_request(key: &str) -> TuneRequest {
    let mut r = TuneRequest::new(op::GET);
    put_str(&mut r.key, key);
    r
}

/// A list request.
pub fn list_request() -> TuneRequest {
    TuneRequest::new(op::LIST)
}

/// A refusal.
pub fn refused(e: &TuneError, generation: u32) -> TuneResponse {
    let mut r = TuneResponse::new(status::REFUSED);
    r.generation = generation;
    put_str(&mut r.text, &e.to_string());
    r
}

/// `key`'s entry in the tuner's present state.
pub fn entry(t: &Tuner, key: Key, index: u32, total: u32) -> TuneResponse {
    let mut r = TuneResponse::new(status::ENTRY);
    r.generation = t.generation();
    r.index = index;
    r.total = total;
    r.min_interval_ms = t.limits().min_interval_ms;
    put_str(&mut r.key, key.name());
    let vals = key.get(t.current());
    let specs = t.limits().specs(key);
    r.count = vals.len() as u32;
    for (i, (v, s)) in vals.iter().zip(&specs).enumerate() {
        r.values[i] = *v;
        r.lo[i] = s.lo;
        r.hi[i] = s.hi;
        r.max_up[i] = s.max_up;
        r.max_down[i] = s.max_down;
    }
    let text = specs
        .iter()
        .map(|s| {
            if s.unit.is_empty() {
                s.field.to_string()
            } else {
                format!("{} ({})", s.field, s.unit)
            }
        })
        .collect::<Vec<_>>()
        .join(", ");
    put_str(&mut r.text, &text);
    r
}

/// What the tuning thread serves with.
pub struct Service {
    /// The tuning state.
    pub tuner: Tuner,
    /// The hand-off to the loop.
    pub outbox: DesignOutbox,
    /// Set when the loop has ended.
    pub done: Arc<AtomicBool>,
    /// The thread's clock (the rate rule's time).
    pub clock: Stopwatch,
    /// Every applied change, in order.
    pub changes: Vec<TuneChange>,
    /// Called for every applied change with the configuration now in
    /// force (the daemon's MCAP log).
    pub on_change: OnChange,
    /// A change handed to the loop whose answer did not come within
    /// [`APPLY_TIMEOUT_S`]: it stays in the loop's slot and lands at the
    /// loop's next tick (or never, if the loop stopped). Settled before
    /// anything else is served; nothing new is sent while it waits.
    pub pending: Option<Prepared>,
    /// Answers that could not be sent (the client went away first).
    pub answers_failed: u64,
}

/// What the tuning thread did, when it ends.
#[derive(Debug, Default)]
pub struct ServeReport {
    /// Every applied change, in order.
    pub changes: Vec<TuneChange>,
    /// Answers that could not be sent.
    pub answers_failed: u64,
}

/// The hook of every applied change: the change and the configuration now
/// in force.
pub type OnChange = Box<dyn Fn(&TuneChange, &sbw_control::ControlConfig) + Send>;

/// The longest the tuning thread waits for the loop to take a change, s:
/// the loop takes it at its next tick (1 ms), so only a stopped loop is
/// this slow.
pub const APPLY_TIMEOUT_S: f64 = 1.0;

impl Service {
    fn now_ms(&self) -> f64 {
        self.clock.elapsed_s() * 1e3
    }

    /// Takes the loop's late answer to a change that timed out, if it has
    /// come: an applied change is committed and logged like any other (so
    /// the values, the rate rule and the next answer's tick are right).
    /// `Err` while it still waits.
    fn settle_pending(&mut self) -> Result<(), TuneError> {
        let Some(p) = self.pending.take() else {
            return Ok(());
        };
        match self.outbox.answer() {
            Some(a) => {
                if a.result.is_ok() {
                    self.record(&p, a.tick, a.generation);
                }
                Ok(())
            }
            None => {
                self.pending = Some(p);
                Err(TuneError::NotApplied(
                    "an earlier change is still waiting for the loop's tick boundary; nothing \
                     else is accepted until it lands"
                        .into(),
                ))
            }
        }
    }

    fn record(&mut self, p: &Prepared, tick: u64, generation: u32) -> TuneChange {
        let c = self.tuner.commit(p, tick, generation, self.now_ms());
        (self.on_change)(&c, self.tuner.current());
        self.changes.push(c.clone());
        c
    }

    /// Answers one request: the responses to send.
    pub fn answer(&mut self, req: &TuneRequest) -> Vec<TuneResponse> {
        // a late answer first, so a list or a get shows what the loop runs
        let settled = self.settle_pending();
        let g = self.tuner.generation();
        match decode(req) {
            Err(e) => vec![refused(&e, g)],
            Ok(Request::List) => {
                let n = KEYS.len() as u32;
                KEYS.iter()
                    .enumerate()
                    .map(|(i, k)| entry(&self.tuner, *k, i as u32, n))
                    .collect()
            }
            Ok(Request::Get(k)) => vec![entry(&self.tuner, k, 0, 1)],
            Ok(Request::Set(k, v)) => match settled.and_then(|()| self.apply(k, &v)) {
                Ok(change) => {
                    let mut r = entry(&self.tuner, k, 0, 1);
                    r.status = status::ACCEPTED;
                    r.tick = change.tick;
                    vec![r]
                }
                Err(e) => vec![refused(&e, self.tuner.generation())],
            },
        }
    }

    /// Validates, designs and hands a change to the loop; waits for the
    /// loop's answer (the next tick).
    pub fn apply(&mut self, key: Key, values: &[f64]) -> Result<TuneChange, TuneError> {
        let p = self.tuner.prepare(key, values, self.now_ms())?;
        if self.done.load(Ordering::SeqCst) || self.outbox.loop_gone() {
            return Err(TuneError::NotApplied("the loop has stopped".into()));
        }
        if self
            .outbox
            .send(Retune {
                design: p.design,
                key: key.name(),
            })
            .is_err()
        {
            return Err(TuneError::NotApplied(
                "the loop has not taken the previous change".into(),
            ));
        }
        let t0 = self.clock.elapsed_s();
        let applied = loop {
            if let Some(a) = self.outbox.answer() {
                break a;
            }
            if self.done.load(Ordering::SeqCst) {
                // the loop ended before the tick boundary: it never takes
                // the design now
                return Err(TuneError::NotApplied(
                    "the loop stopped before its next tick boundary".into(),
                ));
            }
            if self.clock.elapsed_s() - t0 > APPLY_TIMEOUT_S {
                // stalled: the design stays in the loop's slot and lands at
                // its next tick; settled before the next request
                self.pending = Some(p);
                return Err(TuneError::NotApplied(format!(
                    "the loop did not reach a tick boundary within {APPLY_TIMEOUT_S} s: the \
                     change is pending and lands at the loop's next tick (or never, if it \
                     stops); `sbw tune --list` then shows it"
                )));
            }
            idle_ms(1);
        };
        match applied.result {
            // the old design moved out of the real-time thread: dropped here
            Ok(_old) => Ok(self.record(&p, applied.tick, applied.generation)),
            Err((_, Refusal::Design(error))) => Err(TuneError::Design { key, error }),
            Err((_, Refusal::NotRunning(state))) => Err(TuneError::NotApplied(format!(
                "the daemon is {}: changes are taken only while enabling or active",
                state.name()
            ))),
        }
    }
}

/// Why the tuning thread did not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The service or its server port did not open.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The thread did not spawn.
    #[error("spawning the tuning thread: {0}")]
    Thread(std::io::Error),
}

/// Spawns the tuning thread `sbw-tune` serving `<prefix>/tune` until
/// `svc.done` is set; returns once the service is open (or why it is
/// not). The thread returns every applied change.
pub fn spawn(
    prefix: &str,
    mut svc: Service,
) -> Result<std::thread::JoinHandle<ServeReport>, ServeError> {
    let prefix = prefix.to_string();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), IpcError>>();
    let handle = std::thread::Builder::new()
        .name("sbw-tune".into())
        .spawn(move || {
            let opened = (|| {
                let node = ipc::node("sbw-tune")?;
                let service = ipc::tune(&node, &prefix, true).map_err(|e| match e {
                    TuneOpenError::Ipc(e) => e,
                    other => IpcError::new("tuning service", other),
                })?;
                let server = service
                    .server_builder()
                    .create()
                    .map_err(|e| IpcError::new(format!("server of {prefix}/tune"), e))?;
                Ok((node, service, server))
            })();
            // the spawner waits for this answer; one it cannot take (it is
            // gone) ends the thread too
            let announced = ready_tx
                .send(opened.as_ref().map(|_| ()).map_err(Clone::clone))
                .is_ok();
            let (_node, _service, server) = match opened {
                Ok(o) if announced => o,
                _ => return ServeReport::default(),
            };
            while !svc.done.load(Ordering::SeqCst) {
                while let Ok(Some(req)) = server.receive() {
                    let answers = svc.answer(req.payload());
                    for a in answers {
                        // a client that went away first: counted
                        if req.send_copy(a).is_err() {
                            svc.answers_failed += 1;
                        }
                    }
                }
                idle_ms(5);
            }
            ServeReport {
                changes: svc.changes,
                answers_failed: svc.answers_failed,
            }
        })
        .map_err(ServeError::Thread)?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e.into())
        }
        Err(_) => {
            let _ = handle.join();
            Err(ServeError::Thread(std::io::Error::other(
                "the tuning thread ended before opening its service",
            )))
        }
    }
}

/// Why a client request got no answer.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The service is absent or did not open.
    #[error(transparent)]
    Open(#[from] TuneOpenError),
    /// A port did not open or a request could not be sent.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// No answer in time.
    #[error("no answer from {service} within {secs} s: {why}")]
    Timeout {
        /// The service.
        service: String,
        /// The timeout.
        secs: f64,
        /// What was seen.
        why: &'static str,
    },
}

/// Sends `req` to `<prefix>/tune` and collects the answer (every response
/// of a list), waiting at most `timeout_s`.
pub fn request(
    prefix: &str,
    req: &TuneRequest,
    timeout_s: f64,
) -> Result<Vec<TuneResponse>, ClientError> {
    let service_name = format!("{prefix}/{}", sbw_msg::tune::SERVICE);
    let node = ipc::node("sbw-tune-client")?;
    let service = ipc::tune(&node, prefix, false)?;
    let client = service
        .client_builder()
        .create()
        .map_err(|e| IpcError::new(format!("client of {service_name}"), e))?;
    let pending = client
        .send_copy(*req)
        .map_err(|e| IpcError::new(format!("request to {service_name}"), e))?;
    let watch = Stopwatch::start();
    let mut got = Vec::new();
    loop {
        while let Ok(Some(r)) = pending.receive() {
            got.push(*r.payload());
        }
        if let Some(last) = got.last() {
            if got.len() as u32 >= last.total.max(1) {
                return Ok(got);
            }
        }
        if watch.elapsed_s() > timeout_s {
            return Err(ClientError::Timeout {
                service: service_name,
                secs: timeout_s,
                why: if pending.number_of_server_connections() == 0 {
                    "no server is connected (the daemon is gone or stopping)"
                } else if got.is_empty() {
                    "the server did not answer"
                } else {
                    "the answer is incomplete"
                },
            });
        }
        idle_ms(2);
    }
}
