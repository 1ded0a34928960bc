//! The Foxglove bridge: subscribes to a daemon's torque, angle and status
//! streams over iceoryx2 and serves them on the Foxglove WebSocket
//! protocol (`foxglove` crate), so Foxglove shows live plots: channels
//! `/sbw/torque`, `/sbw/angle`, `/sbw/status`, message encoding `cdr`,
//! schema encoding `ros2msg`, the schemas of `sbw_msg::schema` (the MCAP
//! logger records the same), log time = the sample's `timestamp_ns`.
//! docs/telemetry.md ("Foxglove") describes it.
//!
//! The bridge opens the streams with `sbw_hil::ipc` (the daemon's own
//! settings; opening creates a service the daemon has not created yet, so
//! a bridge started first simply waits), retries while a service cannot be
//! opened (settings of another version, a service being created at that
//! moment), and keeps its subscribers across daemon restarts: a new
//! daemon's publisher is connected on the next receive.

use anyhow::{Context as _, Result};
use core::fmt::Debug;
use core::net::SocketAddr;
use core::sync::atomic::{AtomicBool, Ordering};
use core::time::Duration;
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ZeroCopySend;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use sbw_hil::clock::{idle_ms, Stopwatch};
use sbw_hil::ipc::{self, Ipc};
use sbw_msg::schema::{self, SchemaName, SchemaText};
use sbw_msg::{service, AngleSample, Message, Stamped, StatusSample, TorqueSample};
use std::sync::Arc;

/// The bridge's topics, in stream order (torque, angle, status).
pub(crate) const TOPICS: [&str; 3] = ["/sbw/torque", "/sbw/angle", "/sbw/status"];

/// What one stream did during a run.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub(crate) struct StreamReport {
    /// Samples received over iceoryx2.
    pub(crate) received: u64,
    /// Samples sent to the WebSocket server (received while a client was
    /// subscribed to the channel).
    pub(crate) forwarded: u64,
    /// Samples missing from tick sequence gaps (torque and angle are sent
    /// every tick; status only at a lower rate, so its gaps are 0).
    pub(crate) gaps: u64,
    /// Times the tick went backwards (a restarted daemon).
    pub(crate) restarts: u64,
}

/// What a bridge run did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub(crate) struct BridgeReport {
    /// The address served (with the port the system chose for port 0).
    pub(crate) addr: String,
    /// Per stream, in [`TOPICS`] order.
    pub(crate) streams: [StreamReport; 3],
    /// Times the bridge saw a publisher appear on the torque stream (a
    /// daemon starting or restarting).
    pub(crate) publisher_arrivals: u64,
    /// Failed attempts to open the services (retried every second).
    pub(crate) open_failures: u64,
    /// Seconds run.
    pub(crate) seconds: f64,
}

/// One stream: its iceoryx2 service and subscriber, its Foxglove channel.
struct Stream<T: Message + Stamped + Debug + ZeroCopySend> {
    service: PortFactory<Ipc, T, ()>,
    subscriber: Subscriber<Ipc, T, ()>,
    channel: Arc<RawChannel>,
    last_tick: Option<u64>,
    every_tick: bool,
}

impl<T: Message + Stamped + Debug + ZeroCopySend> Stream<T> {
    fn open(
        node: &iceoryx2::node::Node<Ipc>,
        prefix: &str,
        suffix: &str,
        channel: Arc<RawChannel>,
        every_tick: bool,
    ) -> Result<Self> {
        let service = ipc::stream::<T>(node, prefix, suffix)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| ipc::IpcError::new(format!("subscriber {prefix}/{suffix}"), e))?;
        Ok(Stream {
            service,
            subscriber,
            channel,
            last_tick: None,
            every_tick,
        })
    }

    /// Forwards every waiting sample; returns how many there were.
    fn drain(&mut self, r: &mut StreamReport, buf: &mut [u8]) -> Result<u64> {
        let mut n = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| ipc::IpcError::new("receive", e))?
        {
            let s: &T = sample.payload();
            n += 1;
            r.received += 1;
            let (tick, ts) = (s.tick(), s.timestamp_ns());
            if let Some(last) = self.last_tick {
                if tick <= last {
                    r.restarts += u64::from(tick < last);
                } else if self.every_tick {
                    r.gaps += tick - last - 1;
                }
            }
            self.last_tick = Some(tick);
            if self.channel.has_sinks() {
                let len = schema::encode_cdr(s, buf).context("CDR encoding")?;
                self.channel
                    .log_with_meta(&buf[..len], PartialMetadata::with_log_time(ts));
                r.forwarded += 1;
            }
        }
        Ok(n)
    }
}

/// The Foxglove channel of a message type.
fn channel<T: Message>(ctx: &Arc<Context>, topic: &str) -> Result<Arc<RawChannel>> {
    let schema = Schema::new(
        SchemaName::<T>::new().to_string(),
        schema::SCHEMA_ENCODING,
        SchemaText::<T>::new().to_string().into_bytes(),
    );
    ChannelBuilder::new(topic)
        .context(ctx)
        .message_encoding(schema::MESSAGE_ENCODING)
        .schema(schema)
        .add_metadata("iceoryx2_type", T::TYPE_NAME)
        .build_raw()
        .with_context(|| format!("foxglove channel {topic}"))
}

/// The three subscribed streams.
struct Streams {
    torque: Stream<TorqueSample>,
    angle: Stream<AngleSample>,
    status: Stream<StatusSample>,
}

/// Serves the streams of the daemon under `prefix` on `addr` (port 0: any
/// free port; the URL is printed on stderr) until `stop` is set or
/// `run_for` seconds have passed. Errors: the WebSocket server cannot bind,
/// the iceoryx2 node cannot be created. A service that cannot be opened is
/// retried every second (and counted), never an error.
pub(crate) fn serve(
    prefix: &str,
    addr: SocketAddr,
    run_for: Option<f64>,
    stop: &AtomicBool,
) -> Result<BridgeReport> {
    let clock = Stopwatch::start();
    let ctx = Context::new();
    let chans = [
        channel::<TorqueSample>(&ctx, TOPICS[0])?,
        channel::<AngleSample>(&ctx, TOPICS[1])?,
        channel::<StatusSample>(&ctx, TOPICS[2])?,
    ];
    let server = WebSocketServer::new()
        .name("sbw")
        .context(&ctx)
        .bind(addr.ip().to_string(), addr.port())
        .start_blocking()
        .with_context(|| format!("foxglove WebSocket server on {addr}"))?;
    let served = SocketAddr::new(addr.ip(), server.port());
    eprintln!("foxglove bridge: serving {prefix} on ws://{served}");
    let mut report = BridgeReport {
        addr: served.to_string(),
        ..BridgeReport::default()
    };
    let node = ipc::node("sbw-foxglove").context("iceoryx2 node")?;
    let mut streams: Option<Streams> = None;
    let mut samples_listener = None;
    let mut last_error = String::new();
    let mut publishers = 0;
    let mut buf = vec![0u8; 4096];
    let done =
        |c: &Stopwatch| stop.load(Ordering::Relaxed) || run_for.is_some_and(|s| c.elapsed_s() >= s);
    while !done(&clock) {
        let Some(s) = streams.as_mut() else {
            let opened = Stream::open(&node, prefix, service::TORQUE, chans[0].clone(), true)
                .and_then(|torque| {
                    Ok(Streams {
                        torque,
                        angle: Stream::open(&node, prefix, service::ANGLE, chans[1].clone(), true)?,
                        status: Stream::open(
                            &node,
                            prefix,
                            service::STATUS,
                            chans[2].clone(),
                            false,
                        )?,
                    })
                });
            match opened {
                Ok(s) => {
                    eprintln!("foxglove bridge: subscribed to {prefix}/{{torque,angle,status}}");
                    streams = Some(s);
                }
                Err(e) => {
                    report.open_failures += 1;
                    let msg = format!("{e:#}");
                    if msg != last_error {
                        eprintln!("foxglove bridge: {msg}; retrying every second");
                        last_error = msg;
                    }
                    idle_ms(1000);
                }
            }
            continue;
        };
        if samples_listener.is_none() {
            // event-driven when the daemon notifies after each batch; the
            // timed wait below also bounds the delay when it does not
            samples_listener = ipc::events(&node, prefix, service::SAMPLES)
                .ok()
                .and_then(|ev| ev.listener_builder().create().ok());
        }
        let now = s.torque.service.dynamic_config().number_of_publishers();
        if now > publishers {
            report.publisher_arrivals += 1;
        }
        publishers = now;
        let n = s.torque.drain(&mut report.streams[0], &mut buf)?
            + s.angle.drain(&mut report.streams[1], &mut buf)?
            + s.status.drain(&mut report.streams[2], &mut buf)?;
        if n == 0 {
            match &samples_listener {
                Some(l) => {
                    if l.timed_wait(|_| {}, Duration::from_millis(5)).is_err() {
                        idle_ms(5);
                    }
                }
                None => idle_ms(5),
            }
        }
    }
    report.seconds = clock.elapsed_s();
    server.stop().wait_blocking();
    Ok(report)
}

/// `sbw telemetry --foxglove [ADDR]`: serves until a stop signal or
/// `--for`; prints the report as JSON on stdout.
pub(crate) fn run(prefix: &str, addr: SocketAddr, run_for: Option<f64>) -> Result<()> {
    sbw_hil::daemon::install_signal_handlers();
    let stop = AtomicBool::new(false);
    let report = std::thread::scope(|sc| {
        let bridge = sc.spawn(|| serve(prefix, addr, run_for, &stop));
        while !bridge.is_finished() {
            if sbw_hil::daemon::SIGNALS.load(Ordering::SeqCst) > 0 {
                stop.store(true, Ordering::Relaxed);
            }
            idle_ms(50);
        }
        bridge
            .join()
            .unwrap_or_else(|_| Err(anyhow::anyhow!("bridge thread panicked")))
    })?;
    crate::emit(&format!("{}\n", serde_json::to_string(&report)?))
}
