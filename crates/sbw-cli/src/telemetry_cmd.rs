//! `sbw telemetry`: subscribes to a daemon's streams from another process
//! (docs/telemetry.md). A live terminal view by default, `--csv` rows of
//! one stream on stdout, and at exit a summary on stderr: samples
//! received, ticks missing from the sequence (dropped), daemon restarts,
//! and the receive latency (`CLOCK_MONOTONIC` at receive minus the
//! sample's `published_ns`, and minus its `timestamp_ns`, the tick's wake
//! time).
//!
//! Tick numbers count executed ticks: a deadline the loop skipped after a
//! late wake-up has no tick number, so it is not a gap; a gap in the torque
//! or angle stream is a sample lost (the daemon's publisher queue, or this
//! subscriber's buffer overwritten while it lagged). A tick number that
//! goes backwards is a restarted daemon.

use anyhow::{Context, Result};
use sbw_hil::clock::{Clock, RealClock, Stopwatch};
use sbw_hil::ipc::subscribe::StreamSubscriber;
use sbw_msg::{Kind, Message, Stamped, StatusSample, STATE_NAMES};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use crate::exit;

/// Which stream `--csv` prints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum StreamKind {
    /// `sbw_msg::TorqueSample`, every tick.
    Torque,
    /// `sbw_msg::AngleSample`, every tick.
    Angle,
    /// `sbw_msg::StatusSample`, every `status_every_ms` and at state changes.
    Status,
}

/// How to wait for samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum WaitMode {
    /// Busy-poll the subscribers (lowest latency; one core spins).
    Poll,
    /// Sleep on the `samples` event until the publisher's notification.
    Event,
}

/// Arguments of `sbw telemetry`.
#[derive(Debug, clap::Args)]
pub(crate) struct TelemetryArgs {
    /// The daemon's service prefix (`[telemetry] prefix`); default
    /// `sbw/default`.
    #[arg(long, conflicts_with = "config")]
    prefix: Option<String>,
    /// Take the prefix from this daemon configuration.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stream rows of one stream (`--stream`) as CSV on stdout: the
    /// layout's fields in order (docs/telemetry.md), then `recv_ns`.
    #[arg(long)]
    csv: bool,
    /// The stream of `--csv`.
    #[arg(long, value_enum, default_value = "torque")]
    stream: StreamKind,
    /// Stop after this many seconds (otherwise at SIGINT/SIGTERM).
    #[arg(long = "for")]
    run_for: Option<f64>,
    /// Busy-poll, or wait on the `samples` event.
    #[arg(long, value_enum, default_value = "event")]
    wait: WaitMode,
    /// End once a status sample says the daemon stopped (or `--for`).
    #[arg(long)]
    until_stopped: bool,
    /// Print the exit summary as one JSON line on stderr too.
    #[arg(long)]
    json: bool,
    /// Serve the streams to Foxglove on its WebSocket protocol at ADDR
    /// (default 127.0.0.1:8765; port 0: any free port, printed on stderr)
    /// instead of printing them (docs/telemetry.md, "Foxglove").
    #[arg(
        long,
        value_name = "ADDR",
        num_args = 0..=1,
        default_missing_value = "127.0.0.1:8765",
        conflicts_with_all = ["csv", "until_stopped", "wait"]
    )]
    foxglove: Option<core::net::SocketAddr>,
    /// Print the layout tables of `sbw_msg` as JSON and exit (tests, the
    /// Python mirror's check).
    #[arg(long, hide = true)]
    layout_json: bool,
}

/// The layout tables as JSON.
fn layout_json() -> serde_json::Value {
    let streams: Vec<_> = sbw_msg::STREAMS
        .iter()
        .map(|(service, type_name, fields, size)| {
            let fields: Vec<_> = fields
                .iter()
                .map(|f| {
                    serde_json::json!({
                        "name": f.name, "offset": f.offset, "size": f.size, "kind": f.kind.name(),
                    })
                })
                .collect();
            serde_json::json!({
                "service": service, "type_name": type_name, "size": size, "fields": fields,
            })
        })
        .collect();
    use sbw_msg::service as s;
    serde_json::json!({
        "version": sbw_msg::VERSION,
        "streams": streams,
        "service": {
            "subscriber_buffer": s::SUBSCRIBER_BUFFER, "history": s::HISTORY,
            "max_subscribers": s::MAX_SUBSCRIBERS, "max_publishers": s::MAX_PUBLISHERS,
            "max_nodes": s::MAX_NODES, "max_listeners": s::MAX_LISTENERS,
            "max_notifiers": s::MAX_NOTIFIERS, "event_id_max": s::EVENT_ID_MAX,
        },
        "event": {
            "state_base": sbw_msg::event::STATE_BASE, "fault_base": sbw_msg::event::FAULT_BASE,
            "new_samples": sbw_msg::event::NEW_SAMPLES,
        },
        "state_names": STATE_NAMES,
        "health_names": sbw_msg::HEALTH_NAMES,
        "reason_names": sbw_hil::engine::Reason::NAMES,
    })
}

/// The bytes of a message (no padding: `sbw_msg`'s tests check the fields
/// tile it).
fn bytes_of<T: Message>(v: &T) -> &[u8] {
    // SAFETY: `T` is a `#[repr(C)]` struct of plain numbers without padding
    // (sbw_msg's tests), so all `T::SIZE` bytes are initialized.
    unsafe { core::slice::from_raw_parts((v as *const T).cast::<u8>(), T::SIZE) }
}

/// The CSV header of a message type.
fn csv_header<T: Message>() -> String {
    let mut h: Vec<&str> = T::FIELDS
        .iter()
        .filter(|f| !matches!(f.kind, Kind::Bytes | Kind::F64Array))
        .map(|f| f.name)
        .collect();
    h.push("recv_ns");
    h.join(",") + "\n"
}

/// One CSV row: every field in layout order (f64 in Rust's shortest
/// round-trip form, as `sbw daemon --trace` writes), then `recv_ns`.
fn csv_row<T: Message>(v: &T, recv_ns: u64, out: &mut String) {
    use core::fmt::Write as _;
    let b = bytes_of(v);
    for f in T::FIELDS {
        let raw = &b[f.offset..f.offset + f.size];
        let _ = match f.kind {
            Kind::U32 => write!(
                out,
                "{},",
                u32::from_ne_bytes(raw.try_into().unwrap_or([0; 4]))
            ),
            Kind::U64 => write!(
                out,
                "{},",
                u64::from_ne_bytes(raw.try_into().unwrap_or([0; 8]))
            ),
            Kind::F64 => write!(
                out,
                "{},",
                f64::from_ne_bytes(raw.try_into().unwrap_or([0; 8]))
            ),
            // the streams have none (the tuning messages do)
            Kind::Bytes | Kind::F64Array => Ok(()),
        };
    }
    let _ = writeln!(out, "{recv_ns}");
}

/// Per-stream sequence accounting.
#[derive(Debug, Default, Clone, serde::Serialize)]
struct Sequence {
    received: u64,
    dropped: u64,
    restarts: u64,
    #[serde(skip)]
    last: Option<u64>,
    #[serde(skip)]
    window: u64,
}

impl Sequence {
    fn see(&mut self, tick: u64, gaps_count: bool) {
        self.received += 1;
        self.window += 1;
        match self.last {
            Some(l) if tick <= l => self.restarts += 1,
            Some(l) if gaps_count => self.dropped += tick - l - 1,
            _ => {}
        }
        self.last = Some(tick);
    }
}

/// What receiving needs besides the stream: the clock, the CSV row
/// buffer and the stream `--csv` prints (if any).
struct Take<'a> {
    clock: &'a mut RealClock,
    row: &'a mut String,
    csv: Option<StreamKind>,
}

impl Take<'_> {
    /// Receives every waiting sample of one stream (`next`): its sequence,
    /// with `lat` its receive latencies (from publish and from the tick),
    /// its CSV row when `--csv` prints `kind`, the last one. The count.
    fn all<T: Message + Stamped>(
        &mut self,
        mut next: impl FnMut() -> Option<T>,
        kind: StreamKind,
        seq: &mut Sequence,
        last: &mut Option<T>,
        mut lat: Option<&mut (&mut Window, &mut Window)>,
    ) -> u64 {
        let mut n = 0;
        while let Some(t) = next() {
            let now = self.clock.now();
            if let Some((lp, lt)) = lat.as_mut() {
                lp.push(now.saturating_sub(t.published_ns()));
                lt.push(now.saturating_sub(t.timestamp_ns()));
            }
            seq.see(t.tick(), lat.is_some());
            if self.csv == Some(kind) {
                csv_row(&t, now, self.row);
            }
            *last = Some(t);
            n += 1;
        }
        n
    }
}

/// The MCAP log's state in a status sample, for the live view.
fn log_state(s: &StatusSample) -> String {
    use sbw_msg::status_flags as f;
    if s.flags & f::LOG_STOPPED != 0 {
        "STOPPED on an error (the daemon's stderr says why)".to_string()
    } else if s.flags & f::LOGGING != 0 {
        format!("on, {} file(s)", s.log_files)
    } else {
        "off".to_string()
    }
}

/// Latency samples kept for the summary: the latest ten minutes at 1 kHz
/// on two streams (about 10 MB at most).
const LATENCY_WINDOW: usize = 1_200_000;

/// The latest [`LATENCY_WINDOW`] samples (a ring once full).
#[derive(Default)]
struct Window {
    v: Vec<u64>,
    next: usize,
}

impl Window {
    fn push(&mut self, x: u64) {
        if self.v.len() < LATENCY_WINDOW {
            self.v.push(x);
        } else {
            self.v[self.next] = x;
            self.next = (self.next + 1) % LATENCY_WINDOW;
        }
    }
}

/// Percentiles of a set of nanosecond figures, microseconds.
fn percentiles(v: &mut [u64]) -> serde_json::Value {
    if v.is_empty() {
        return serde_json::json!({"count": 0});
    }
    let p = crate::bench_ipc::pct(v);
    serde_json::json!({
        "count": p.n, "p50_us": p.p50_us, "p99_us": p.p99_us, "max_us": p.max_us,
    })
}

/// Writes to stdout, counting failures (a closed pipe never panics).
struct Out {
    failures: u64,
    tty: bool,
}

impl Out {
    fn put(&mut self, s: &str) {
        let mut o = std::io::stdout().lock();
        if o.write_all(s.as_bytes()).and_then(|()| o.flush()).is_err() {
            self.failures += 1;
        }
    }
}

fn fmt_f(v: f64) -> String {
    format!("{v:>10.4}")
}

pub(crate) fn telemetry(a: &TelemetryArgs) -> Result<ExitCode> {
    if a.layout_json {
        crate::emit(&(serde_json::to_string_pretty(&layout_json())? + "\n"))?;
        return Ok(ExitCode::SUCCESS);
    }
    if let Some(Err(code)) = a.run_for.map(|s| crate::positive("for", s)) {
        return Ok(ExitCode::from(code));
    }
    let prefix = match crate::telemetry_prefix(a.prefix.as_deref(), a.config.as_deref()) {
        Ok(p) => p,
        Err(code) => return Ok(ExitCode::from(code)),
    };
    if let Some(addr) = a.foxglove {
        crate::foxglove_bridge::run(&prefix, addr, a.run_for)?;
        return Ok(ExitCode::SUCCESS);
    }
    // SIGINT/SIGTERM end the run with its summary; SIGPIPE is ignored (a
    // closed stdout is a counted write failure)
    sbw_hil::daemon::install_signal_handlers();
    let watch = Stopwatch::start();
    let over = |w: &Stopwatch| {
        a.run_for.is_some_and(|s| w.elapsed_s() >= s)
            || sbw_hil::daemon::SIGNALS.load(core::sync::atomic::Ordering::SeqCst) > 0
    };
    let mut out = Out {
        failures: 0,
        tty: std::io::IsTerminal::is_terminal(&std::io::stdout()),
    };
    // open, retrying while the services are being created by a starting
    // daemon (or another subscriber)
    let mut reported = false;
    let sub = loop {
        match StreamSubscriber::open("sbw-telemetry", &prefix) {
            Ok(s) => break Some(s),
            Err(e) => {
                if !reported {
                    eprintln!("sbw telemetry: {prefix}: {e}; retrying");
                    reported = true;
                }
            }
        }
        if over(&watch) {
            break None;
        }
        sbw_hil::clock::idle_ms(100);
    };
    let Some(sub) = sub else {
        eprintln!("sbw telemetry: {prefix}: the services never opened");
        return Ok(ExitCode::from(exit::RUNTIME));
    };
    eprintln!(
        "sbw telemetry: subscribed to {prefix}/{{torque,angle,status}}{}",
        if sub.daemon_present() {
            ""
        } else {
            " (no daemon yet: waiting)"
        }
    );
    if a.csv {
        out.put(&match a.stream {
            StreamKind::Torque => csv_header::<sbw_msg::TorqueSample>(),
            StreamKind::Angle => csv_header::<sbw_msg::AngleSample>(),
            StreamKind::Status => csv_header::<StatusSample>(),
        });
    }
    let mut clock = RealClock;
    let (mut torque, mut angle, mut status) = (
        Sequence::default(),
        Sequence::default(),
        Sequence::default(),
    );
    // the latest LATENCY_WINDOW samples of each (memory stays bounded on a
    // long live view)
    let mut lat_pub = Window::default();
    let mut lat_tick = Window::default();
    let mut last_t: Option<sbw_msg::TorqueSample> = None;
    let mut last_a: Option<sbw_msg::AngleSample> = None;
    let mut last_s: Option<StatusSample> = None;
    let mut events: Vec<usize> = Vec::new();
    let mut event_count = 0u64;
    let mut present = sub.daemon_present();
    let mut appearances = u64::from(present);
    let mut next_view = 0.0;
    let mut view_t = 0.0;
    let mut row = String::new();
    let stopped = |s: &Option<StatusSample>| {
        s.is_some_and(|s| STATE_NAMES.get(s.state as usize) == Some(&"stopped"))
    };
    while !over(&watch) {
        if a.until_stopped && stopped(&last_s) {
            break;
        }
        let mut got = 0u64;
        row.clear();
        let mut lat = Some((&mut lat_pub, &mut lat_tick));
        let mut take = Take {
            clock: &mut clock,
            row: &mut row,
            csv: if a.csv { Some(a.stream) } else { None },
        };
        got += take.all(
            || sub.torque(),
            StreamKind::Torque,
            &mut torque,
            &mut last_t,
            lat.as_mut(),
        );
        got += take.all(
            || sub.angle(),
            StreamKind::Angle,
            &mut angle,
            &mut last_a,
            lat.as_mut(),
        );
        // status samples come at a lower rate: their tick gaps are no drops
        got += take.all(
            || sub.status(),
            StreamKind::Status,
            &mut status,
            &mut last_s,
            None,
        );
        if !row.is_empty() {
            out.put(&row);
            if out.failures > 0 {
                // stdout closed (`| head`): nothing more can be delivered
                break;
            }
        }
        let before = events.len();
        sub.events(&mut events);
        event_count += (events.len() - before) as u64;
        if events.len() > 64 {
            events.drain(..events.len() - 64);
        }
        let t = watch.elapsed_s();
        if t >= next_view {
            next_view = t + 0.25;
            let now_present = sub.daemon_present();
            if now_present && !present {
                appearances += 1;
                eprintln!("sbw telemetry: a daemon publishes on {prefix}");
            } else if !now_present && present {
                eprintln!("sbw telemetry: the daemon on {prefix} is gone; waiting for it");
            }
            present = now_present;
            if !a.csv {
                let dt = (t - view_t).max(1e-3);
                view_t = t;
                let view = live_view(
                    &prefix,
                    present,
                    [&mut torque, &mut angle, &mut status],
                    dt,
                    last_t.as_ref(),
                    last_a.as_ref(),
                    last_s.as_ref(),
                    &events,
                );
                let clear = if out.tty { "\x1b[H\x1b[2J" } else { "" };
                out.put(&format!("{clear}{view}"));
            }
        }
        if got == 0 {
            match a.wait {
                WaitMode::Poll => std::thread::yield_now(),
                WaitMode::Event => {
                    sub.wait_samples(core::time::Duration::from_millis(50));
                }
            }
        }
    }
    let summary = serde_json::json!({
        "prefix": prefix,
        "wait": clap::ValueEnum::to_possible_value(&a.wait).map(|v| v.get_name().to_string()),
        "seconds": watch.elapsed_s(),
        "torque": torque,
        "angle": angle,
        "status": status,
        "dropped": torque.dropped + angle.dropped,
        "restarts": torque.restarts,
        "daemon_appearances": appearances,
        "events": event_count,
        "last_events": events,
        "latency_publish_to_receive": percentiles(&mut lat_pub.v),
        "latency_tick_to_receive": percentiles(&mut lat_tick.v),
        "write_failures": out.failures,
        "stderr_failures": crate::STDERR_FAILURES.load(core::sync::atomic::Ordering::Relaxed),
    });
    let p = |k: &str, q: &str| summary[k][q].as_f64().unwrap_or(f64::NAN);
    eprintln!(
        "sbw telemetry: received torque {} angle {} status {}; dropped {} (torque {}, angle {}); \
         restarts {}; receive latency from publish p50/p99/max {:.1}/{:.1}/{:.1} us, from the \
         tick's wake-up {:.1}/{:.1}/{:.1} us; {} stdout write failures",
        torque.received,
        angle.received,
        status.received,
        torque.dropped + angle.dropped,
        torque.dropped,
        angle.dropped,
        torque.restarts,
        p("latency_publish_to_receive", "p50_us"),
        p("latency_publish_to_receive", "p99_us"),
        p("latency_publish_to_receive", "max_us"),
        p("latency_tick_to_receive", "p50_us"),
        p("latency_tick_to_receive", "p99_us"),
        p("latency_tick_to_receive", "max_us"),
        out.failures,
    );
    if a.json {
        eprintln!(
            "{}",
            serde_json::to_string(&summary).context("the summary")?
        );
    }
    Ok(ExitCode::from(exit::OK))
}

/// The live view's text.
#[allow(clippy::too_many_arguments)] // one caller; the view's parts
fn live_view(
    prefix: &str,
    present: bool,
    seqs: [&mut Sequence; 3],
    dt: f64,
    t: Option<&sbw_msg::TorqueSample>,
    an: Option<&sbw_msg::AngleSample>,
    s: Option<&StatusSample>,
    events: &[usize],
) -> String {
    let mut v = format!(
        "sbw telemetry  {prefix}  daemon: {}\n\nstream     received    rate/s   dropped  restarts\n",
        if present { "publishing" } else { "absent (waiting)" }
    );
    for (name, q) in ["torque", "angle", "status"].into_iter().zip(seqs) {
        v += &format!(
            "{name:<8} {:>10} {:>9.1} {:>9} {:>9}\n",
            q.received,
            q.window as f64 / dt,
            q.dropped,
            q.restarts
        );
        q.window = 0;
    }
    if let Some(s) = s {
        let state = STATE_NAMES.get(s.state as usize).copied().unwrap_or("?");
        let reason = sbw_hil::engine::Reason::NAMES
            .get(s.reason as usize)
            .copied()
            .unwrap_or("?");
        v += &format!(
            "\nstate {state}  reason {reason} ({})  tick {}  design {}  faults {:#x}\n\
             ticks {}  steps {}  skipped {}  overruns {}  stale wheel/axle {}/{}\n\
             records dropped {}  publish failed {}  log {} (dropped {})\n\
             loop wake-up p50/p99/max {:.0}/{:.0}/{:.0} us  compute p50/p99/max {:.0}/{:.0}/{:.0} us\n",
            s.reason_detail,
            s.tick,
            s.design_generation,
            s.faults,
            s.ticks,
            s.steps,
            s.skipped,
            s.overruns,
            s.wheel_stale,
            s.axle_stale,
            s.records_dropped,
            s.publish_failed,
            log_state(s),
            s.log_dropped,
            s.latency_p50_ns as f64 / 1e3,
            s.latency_p99_ns as f64 / 1e3,
            s.latency_max_ns as f64 / 1e3,
            s.compute_p50_ns as f64 / 1e3,
            s.compute_p99_ns as f64 / 1e3,
            s.compute_max_ns as f64 / 1e3,
        );
    }
    if let Some(t) = t {
        if t.flags & sbw_msg::torque_flags::RACK_FORCE_LAW != 0 {
            v += &format!(
                "\ntorque (Nm)  command {}  measured {}  demand {}  rack_force law: rack {}  map {}  damp {}  friction {}  return {}\n",
                fmt_f(t.tau_command),
                fmt_f(t.tau_measured),
                fmt_f(t.tau_demand),
                fmt_f(t.tau_rack),
                fmt_f(t.tau_rack_map),
                fmt_f(t.tau_rack_damp),
                fmt_f(t.tau_friction),
                fmt_f(t.tau_return),
            );
        } else if t.flags & sbw_msg::torque_flags::REFERENCE_MODEL_LAW != 0 {
            v += &format!(
                "\ntorque (Nm)  command {}  measured {}  demand {}  reference_model law (the EPS column's torsion bar)\n",
                fmt_f(t.tau_command),
                fmt_f(t.tau_measured),
                fmt_f(t.tau_demand),
            );
        } else {
            v += &format!(
                "\ntorque (Nm)  command {}  measured {}  total {}  map {}  damp {}  inertia {}  k_feel {}\n",
                fmt_f(t.tau_command),
                fmt_f(t.tau_measured),
                fmt_f(t.tau_total),
                fmt_f(t.tau_map),
                fmt_f(t.tau_damp),
                fmt_f(t.tau_inertia),
                fmt_f(t.k_feel),
            );
        }
    }
    if let Some(a) = an {
        v += &format!(
            "angle        steering {} rad  road wheel {} rad (target {})  yaw rate {} rad/s  \
             speed {} km/h  SAT {} Nm\n",
            fmt_f(a.steering_angle),
            fmt_f(a.road_wheel_angle),
            fmt_f(a.road_wheel_target),
            fmt_f(a.yaw_rate),
            fmt_f(a.speed_kmh),
            fmt_f(a.sat_estimate),
        );
    }
    if !events.is_empty() {
        let names: Vec<String> = events
            .iter()
            .rev()
            .take(6)
            .map(|&id| event_name(id))
            .collect();
        v += &format!("events (newest first): {}\n", names.join(", "));
    }
    v
}

fn event_name(id: usize) -> String {
    use sbw_msg::event::{FAULT_BASE, STATE_BASE};
    if id >= FAULT_BASE {
        let r = sbw_hil::engine::Reason::NAMES
            .get(id - FAULT_BASE)
            .copied()
            .unwrap_or("?");
        format!("fault:{r}")
    } else if id >= STATE_BASE {
        let s = STATE_NAMES.get(id - STATE_BASE).copied().unwrap_or("?");
        format!("state:{s}")
    } else {
        format!("id {id}")
    }
}
