//! `sbw bench ipc`: what publishing the streams over iceoryx2 costs, and
//! how long a sample takes to reach a subscriber in another process
//! (docs/benchmarks.md). Prints figures; nothing asserts them.
//!
//! The parent publishes `TorqueSample` and `AngleSample` under a private
//! prefix with the daemon's service settings (`sbw_hil::ipc`), timing each
//! `loan_uninit` + `write_payload` + `send` and each event notify on
//! `CLOCK_MONOTONIC`, first with no subscriber, then with a subscriber in
//! a child process (`sbw bench ipc --role subscriber`), once busy-polling
//! and once waiting on a listener of the `samples` event service. Each
//! torque sample carries its `published_ns` (read just before `send`); the
//! child stamps the receive and reports the differences: publish to
//! receive, p50/p99/max.

use anyhow::{bail, Context as _, Result};
use core::time::Duration;
use iceoryx2::prelude::*;
use sbw_hil::clock::{idle_ms, Clock, RealClock};
use sbw_hil::ipc;
use sbw_msg::{event, service, AngleSample, TorqueSample};
use std::io::BufRead;
use std::process::{Command, Stdio};

/// `TorqueSample::flags` of a timed sample (warm-up samples and the one a
/// late subscriber gets from the history carry other flags).
const TIMED: u32 = 0x7113;
/// The end marker in `TorqueSample::flags`.
const END: u32 = 0xE0D;
/// `TorqueSample::flags` of a stream sample interleaved with the pings
/// (the `pong` child stamps its receive instead of echoing it).
const STREAM: u32 = 0x7115;

/// Arguments of `sbw bench ipc`.
#[derive(Debug, clap::Args)]
pub(crate) struct IpcArgs {
    /// Samples per measurement (100-1000000; the back-to-back ping-pong
    /// takes 10 times as many, the loop's cost 3 times as many ticks).
    #[arg(long, default_value_t = 10_000)]
    samples: usize,
    /// Microseconds between publishes (1000: the loop's rate).
    #[arg(long, default_value_t = 1000)]
    gap_us: u64,
    /// Pin the publishing process to CPU 0 and each child (the subscriber,
    /// the ping-pong's echo) to CPU 1, so that neither end is moved or
    /// shares its CPU with the other (needs two CPUs).
    #[arg(long)]
    pin: bool,
    /// Internal: `subscriber` or `pong` runs the child end.
    #[arg(long, hide = true)]
    role: Option<String>,
    /// Internal: the child's service prefix.
    #[arg(long, hide = true)]
    prefix: Option<String>,
    /// Internal: the child waits on the samples event (otherwise busy-polls).
    #[arg(long, hide = true)]
    event: bool,
}

fn now() -> u64 {
    RealClock.now()
}

/// p50, p99 and max of nanosecond figures, in microseconds.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub(crate) struct Pct {
    pub(crate) n: usize,
    pub(crate) p50_us: f64,
    pub(crate) p99_us: f64,
    pub(crate) max_us: f64,
}

pub(crate) fn pct(v: &mut [u64]) -> Pct {
    v.sort_unstable();
    let at = |p: f64| {
        if v.is_empty() {
            return f64::NAN;
        }
        let i = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
        v[i] as f64 / 1000.0
    };
    Pct {
        n: v.len(),
        p50_us: at(0.50),
        p99_us: at(0.99),
        max_us: v.last().map_or(f64::NAN, |&x| x as f64 / 1000.0),
    }
}

/// Waits until `t` on `CLOCK_MONOTONIC`: sleeps while more than 1.1 ms
/// are left, then spins.
fn pace_until(t: u64) {
    loop {
        let n = now();
        if n >= t {
            return;
        }
        if t - n > 1_100_000 {
            idle_ms(1);
        } else {
            core::hint::spin_loop();
        }
    }
}

/// The publisher's ports.
struct Ports<'a> {
    torque: &'a iceoryx2::port::publisher::Publisher<ipc::Ipc, TorqueSample, ()>,
    angle: &'a iceoryx2::port::publisher::Publisher<ipc::Ipc, AngleSample, ()>,
    notifier: &'a iceoryx2::port::notifier::Notifier<ipc::Ipc>,
}

/// The publisher side: one measurement of `samples` publishes.
struct Measured {
    torque: Pct,
    angle: Pct,
    notify: Pct,
}

fn publish_round(ports: &Ports<'_>, samples: usize, gap_us: u64, timed: bool) -> Result<Measured> {
    let (tp, ap, notifier) = (ports.torque, ports.angle, ports.notifier);
    let mut t = Vec::with_capacity(samples);
    let mut a = Vec::with_capacity(samples);
    let mut nt = Vec::with_capacity(samples);
    let id = EventId::new(event::NEW_SAMPLES);
    let mut next = now();
    for tick in 0..samples as u64 {
        next += gap_us * 1000;
        pace_until(next);
        let t0 = now();
        let s = tp.loan_uninit().context("loan torque")?;
        let s = s.write_payload(TorqueSample {
            flags: if timed { TIMED } else { 0 },
            tick,
            timestamp_ns: t0,
            published_ns: now(),
            tau_command: tick as f64 * 1e-3,
            ..TorqueSample::default()
        });
        s.send().context("send torque")?;
        let t1 = now();
        let s = ap.loan_uninit().context("loan angle")?;
        let s = s.write_payload(AngleSample {
            tick,
            timestamp_ns: t0,
            published_ns: t1,
            ..AngleSample::default()
        });
        s.send().context("send angle")?;
        let t2 = now();
        notifier.notify_with_custom_event_id(id).context("notify")?;
        let t3 = now();
        t.push(t1 - t0);
        a.push(t2 - t1);
        nt.push(t3 - t2);
    }
    if timed {
        // the end marker
        let s = tp.loan_uninit().context("loan end")?;
        s.write_payload(TorqueSample {
            flags: END,
            ..TorqueSample::default()
        })
        .send()
        .context("send end")?;
        notifier.notify_with_custom_event_id(id).context("notify")?;
    }
    Ok(Measured {
        torque: pct(&mut t),
        angle: pct(&mut a),
        notify: pct(&mut nt),
    })
}

/// The child: receives torque samples until the end marker, prints the
/// publish-to-receive percentiles as JSON.
fn subscriber(prefix: &str, use_event: bool) -> Result<()> {
    let node = ipc::node("sbw-bench-sub")?;
    let ts = ipc::stream::<TorqueSample>(&node, prefix, service::TORQUE)?;
    let sub = ts
        .subscriber_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("subscriber", e))?;
    let ev = ipc::events(&node, prefix, service::SAMPLES)?;
    let listener = ev
        .listener_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("listener", e))?;
    crate::emit("ready\n")?;
    let mut lat = Vec::with_capacity(100_000);
    'outer: loop {
        if use_event {
            listener
                .timed_wait(|_| {}, Duration::from_secs(10))
                .map_err(|e| ipc::IpcError::new("wait", e))?;
        }
        while let Some(s) = sub
            .receive()
            .map_err(|e| ipc::IpcError::new("receive", e))?
        {
            let t = now();
            let p = s.payload();
            // an end marker from the history (the last round's) is not ours
            if p.flags == END && !lat.is_empty() {
                break 'outer;
            }
            if p.flags == TIMED {
                lat.push(t.saturating_sub(p.published_ns));
            }
        }
    }
    let p = pct(&mut lat);
    crate::emit(&format!("{}\n", serde_json::to_string(&p)?))
}

/// A child's report line (the JSON of its [`Pct`]; an empty figure's
/// percentiles, NaN, arrive as null and come back as NaN).
fn child_pct(line: &str) -> Result<Pct> {
    let p: serde_json::Value = serde_json::from_str(line.trim()).context("child report")?;
    let get = |k: &str| p[k].as_f64().unwrap_or(f64::NAN);
    Ok(Pct {
        n: p["n"].as_u64().unwrap_or(0) as usize,
        p50_us: get("p50_us"),
        p99_us: get("p99_us"),
        max_us: get("max_us"),
    })
}

/// A child silent this long (ns) ends a measurement with an error: a lost
/// echo or a dead child must not hang the benchmark.
const STALL_NS: u64 = 5_000_000_000;

/// The service the `pong` child answers on.
const PONG: &str = "bench-pong";

/// The ping-pong child: echoes every timed torque sample back on
/// [`PONG`], busy-polling, until the end marker; samples flagged
/// [`STREAM`] it stamps instead (publish to receive, as the subscriber
/// does), and prints their percentiles as JSON at the end.
fn pong(prefix: &str) -> Result<()> {
    let node = ipc::node("sbw-bench-pong")?;
    let sub = ipc::stream::<TorqueSample>(&node, prefix, service::TORQUE)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("subscriber", e))?;
    let back = ipc::stream::<TorqueSample>(&node, prefix, PONG)?
        .publisher_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("publisher", e))?;
    crate::emit("ready\n")?;
    let mut seen = false;
    let mut lat = Vec::with_capacity(100_000);
    loop {
        if let Some(s) = sub
            .receive()
            .map_err(|e| ipc::IpcError::new("receive", e))?
        {
            let t = now();
            let p = *s.payload();
            if p.flags == END && seen {
                let p = pct(&mut lat);
                return crate::emit(&format!("{}\n", serde_json::to_string(&p)?));
            }
            if p.flags == STREAM {
                seen = true;
                lat.push(t.saturating_sub(p.published_ns));
            }
            if p.flags == TIMED {
                seen = true;
                back.send_copy(p)
                    .map_err(|e| ipc::IpcError::new("send", e))?;
            }
        }
    }
}

/// Ping-pong with the `pong` child: half of each round trip, per
/// iteration, counted from just before the send. `gap_us = None`: back to
/// back, as iceoryx2's own benchmark does (a closed loop: a stall of either
/// end delays one iteration and the next starts after it, so the stall
/// shows in one figure only). `Some(g)`: an open loop, one send every `g` us
/// on `CLOCK_MONOTONIC` whatever the echoes, as the loop publishes (a stall
/// of the echo delays every ping sent during it, as a stalled subscriber
/// delays the stream's samples). With `interleave` (and a gap) every other
/// send is a stream sample instead of a ping, which the child stamps on
/// receipt: the stream's publish to receive and the ping-pong in the same
/// window, between the same two processes, over the same service. Returns
/// the ping-pong's figure, the mean one way (of the back-to-back loop), and
/// with `interleave` the stream's figure.
fn ping_pong(
    prefix: &str,
    tp: &iceoryx2::port::publisher::Publisher<ipc::Ipc, TorqueSample, ()>,
    n: usize,
    pin: bool,
    gap_us: Option<u64>,
    interleave: bool,
) -> Result<(Pct, f64, Option<Pct>)> {
    let node = ipc::node("sbw-bench-ping")?;
    let back = ipc::stream::<TorqueSample>(&node, prefix, PONG)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("subscriber", e))?;
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(["bench", "ipc", "--role", "pong", "--prefix", prefix]);
    if pin {
        cmd.arg("--pin");
    }
    let mut child = cmd
        .stdout(Stdio::piped())
        .spawn()
        .context("spawn the pong child")?;
    let mut out = std::io::BufReader::new(child.stdout.take().context("child stdout")?);
    let mut line = String::new();
    out.read_line(&mut line)?;
    if line.trim() != "ready" {
        bail!("pong child said {line:?}");
    }
    // drop what the history hands a new subscriber
    while back
        .receive()
        .map_err(|e| ipc::IpcError::new("receive", e))?
        .is_some()
    {}
    let mut half = Vec::with_capacity(n);
    let warm = if gap_us.is_some() { 100 } else { 1000 };
    let total = n + warm;
    let start = now();
    let mut timed_start = start;
    let receive = |back: &iceoryx2::port::subscriber::Subscriber<ipc::Ipc, TorqueSample, ()>| {
        back.receive()
            .map_err(|e| ipc::IpcError::new("receive", e))
            .map(|s| s.map(|s| (now(), *s.payload())))
    };
    match gap_us {
        None => {
            for i in 0..total {
                if i == warm {
                    timed_start = now();
                }
                let t0 = now();
                tp.send_copy(TorqueSample {
                    flags: TIMED,
                    tick: i as u64,
                    ..TorqueSample::default()
                })
                .map_err(|e| ipc::IpcError::new("send", e))?;
                let t1 = loop {
                    match receive(&back)? {
                        Some((t, p)) if p.tick == i as u64 => break t,
                        _ if now() - t0 > STALL_NS => bail!("no echo from the pong child for 5 s"),
                        _ => core::hint::spin_loop(),
                    }
                };
                if i >= warm {
                    half.push((t1 - t0) / 2);
                }
            }
        }
        Some(g) => {
            // an open loop: every send on its schedule, whatever the echoes;
            // each echo is taken as it arrives and carries its send time
            let is_stream = |i: usize| interleave && i % 2 == 1;
            let pings = (warm..total).filter(|&i| !is_stream(i)).count();
            let (mut i, mut next, mut heard) = (0, start, start);
            while i < total || half.len() < pings {
                while let Some((t, p)) = receive(&back)? {
                    if p.flags == TIMED && p.tick >= warm as u64 {
                        half.push((t - p.published_ns) / 2);
                    }
                    heard = t;
                }
                let t = now();
                if i < total && t >= next {
                    if i == warm {
                        timed_start = t;
                    }
                    let flags = match (is_stream(i), i >= warm) {
                        (true, true) => STREAM,
                        (true, false) => 0,
                        (false, _) => TIMED,
                    };
                    tp.send_copy(TorqueSample {
                        flags,
                        tick: i as u64,
                        // read just before the send, as the stream's
                        published_ns: now(),
                        ..TorqueSample::default()
                    })
                    .map_err(|e| ipc::IpcError::new("send", e))?;
                    i += 1;
                    next += g * 1000;
                } else if t - heard > STALL_NS {
                    bail!("no echo from the pong child for 5 s");
                } else {
                    core::hint::spin_loop();
                }
            }
        }
    }
    let mean_ns = (now() - timed_start) as f64 / (2.0 * n as f64);
    tp.send_copy(TorqueSample {
        flags: END,
        ..TorqueSample::default()
    })
    .map_err(|e| ipc::IpcError::new("send", e))?;
    line.clear();
    out.read_line(&mut line)?;
    let status = child.wait()?;
    if !status.success() {
        bail!("pong child exited with {status}");
    }
    let stream = if interleave {
        Some(child_pct(&line)?)
    } else {
        None
    };
    Ok((pct(&mut half), mean_ns, stream))
}

/// Runs one child subscriber over `samples` publishes.
fn with_child(
    prefix: &str,
    use_event: bool,
    ports: &Ports<'_>,
    n_subs: impl Fn() -> usize,
    a: &IpcArgs,
) -> Result<(Measured, Pct)> {
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.args(["bench", "ipc", "--role", "subscriber", "--prefix", prefix]);
    if use_event {
        cmd.arg("--event");
    }
    if a.pin {
        cmd.arg("--pin");
    }
    let mut child = cmd
        .stdout(Stdio::piped())
        .spawn()
        .context("spawn the subscriber")?;
    let mut out = std::io::BufReader::new(child.stdout.take().context("child stdout")?);
    let mut line = String::new();
    out.read_line(&mut line)?;
    if line.trim() != "ready" {
        bail!("subscriber said {line:?}");
    }
    while n_subs() == 0 {
        idle_ms(1);
    }
    // the first sends connect the new subscriber (map memory); not timed
    publish_round(ports, 100, a.gap_us, false)?;
    let m = publish_round(ports, a.samples, a.gap_us, true)?;
    line.clear();
    out.read_line(&mut line)?;
    let status = child.wait()?;
    if !status.success() {
        bail!("subscriber exited with {status}");
    }
    Ok((m, child_pct(&line)?))
}

/// The loop's added cost of telemetry: two engines of the default
/// configuration, one with `[telemetry] enabled` (its tick pushes a copy of
/// the record and its events into the publisher's queues) and one without,
/// ticked alternately on the same simulated time base, each tick timed; the
/// queues are drained between timed ticks, as the publisher thread would.
/// Only the telemetry flag differs between the two.
fn loop_cost(ticks: usize) -> Result<(Pct, Pct)> {
    use sbw_hil::config::DaemonConfig;
    use sbw_hil::telemetry::Timing;
    let mut engines = Vec::new();
    for enabled in [false, true] {
        let mut cfg = DaemonConfig::builtin_default();
        cfg.telemetry.enabled = enabled;
        let run_for = ticks as f64 * cfg.period_ms * 1e-3 + 1.0;
        let params = sbw_hil::load_preset(&cfg.preset)?;
        let (mut e, c) =
            sbw_hil::daemon::build_engine(&cfg, &params, Some(run_for), false, enabled)?;
        e.start()?;
        engines.push((e, c));
    }
    let period = (engines[0].0.dt() * 1e9).round() as u64;
    let mut times = [Vec::with_capacity(ticks), Vec::with_capacity(ticks)];
    for k in 0..ticks as u64 {
        for (i, (e, c)) in engines.iter_mut().enumerate() {
            let t0 = now();
            e.tick((k + 1) * period, Timing::default());
            times[i].push(now() - t0);
            while c.telemetry.pop().is_ok() {}
            while c.events.pop().is_ok() {}
            if let Some(q) = &mut c.publish {
                while q.records.pop().is_ok() {}
                while q.events.pop().is_ok() {}
            }
        }
    }
    let [mut off, mut on] = times;
    Ok((pct(&mut off), pct(&mut on)))
}

fn row(what: &str, p: &Pct) -> String {
    format!(
        "{what:<46} n={:<6} p50 {:>7.2} us  p99 {:>7.2} us  max {:>8.2} us\n",
        p.n, p.p50_us, p.p99_us, p.max_us
    )
}

/// `sbw bench ipc`.
pub(crate) fn run(a: &IpcArgs) -> Result<()> {
    if a.pin {
        let cpu = if a.role.is_some() { 1 } else { 0 };
        sbw_hil::rt::pin_current_thread(cpu).map_err(anyhow::Error::msg)?;
    }
    match (a.role.as_deref(), a.prefix.as_deref()) {
        (Some("subscriber"), Some(prefix)) => return subscriber(prefix, a.event),
        (Some("pong"), Some(prefix)) => return pong(prefix),
        (Some(r), _) => bail!(
            "--role {r:?} --prefix {:?}: roles are subscriber and pong, with a prefix",
            a.prefix
        ),
        (None, _) => {}
    }
    if !(100..=1_000_000).contains(&a.samples) {
        bail!(
            "--samples: value {} is out of range: expected an integer in [100, 1000000]",
            a.samples
        );
    }
    if !(1..=1_000_000).contains(&a.gap_us) {
        bail!(
            "--gap-us: value {} is out of range: expected an integer in [1, 1000000]",
            a.gap_us
        );
    }
    let prefix = format!("sbw/bench-ipc-{}", std::process::id());
    let node = ipc::node("sbw-bench-pub")?;
    let ts = ipc::stream::<TorqueSample>(&node, &prefix, service::TORQUE)?;
    let as_ = ipc::stream::<AngleSample>(&node, &prefix, service::ANGLE)?;
    let ev = ipc::events(&node, &prefix, service::SAMPLES)?;
    let tp = ts
        .publisher_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("publisher", e))?;
    let ap = as_
        .publisher_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("publisher", e))?;
    let notifier = ev
        .notifier_builder()
        .create()
        .map_err(|e| ipc::IpcError::new("notifier", e))?;
    let mut s = format!(
        "sbw bench ipc: {} samples per figure, one every {} us; CLOCK_MONOTONIC; {}\n",
        a.samples,
        a.gap_us,
        if a.pin {
            "publisher on CPU 0, children on CPU 1"
        } else {
            "not pinned"
        }
    );
    let ports = Ports {
        torque: &tp,
        angle: &ap,
        notifier: &notifier,
    };
    publish_round(&ports, 100, a.gap_us, false)?;
    let m0 = publish_round(&ports, a.samples, a.gap_us, false)?;
    s += &row("publish TorqueSample, 0 subscribers", &m0.torque);
    s += &row("publish AngleSample, 0 subscribers", &m0.angle);
    s += &row("notify, 0 listeners", &m0.notify);
    let n_subs = || ts.dynamic_config().number_of_subscribers();
    let (m1, poll) = with_child(&prefix, false, &ports, n_subs, a)?;
    s += &row("publish TorqueSample, 1 subscriber (polling)", &m1.torque);
    s += &row("publish AngleSample, 1 subscriber (polling)", &m1.angle);
    s += &row("notify, 1 listener not waiting", &m1.notify);
    s += &row("publish -> receive, busy-poll", &poll);
    let (m2, evd) = with_child(&prefix, true, &ports, n_subs, a)?;
    s += &row("publish TorqueSample, 1 subscriber (waiting)", &m2.torque);
    s += &row("publish AngleSample, 1 subscriber (waiting)", &m2.angle);
    s += &row("notify, 1 listener waiting (wakes it)", &m2.notify);
    s += &row("publish -> receive, event-driven", &evd);
    let (pp, mean, _) = ping_pong(&prefix, &tp, a.samples * 10, a.pin, None, false)?;
    s += &row("ping-pong one way (round trip / 2), busy-poll", &pp);
    s += &format!(
        "ping-pong one way, mean (iceoryx2's figure)     {:.0} ns\n",
        mean
    );
    let (paced, _, _) = ping_pong(&prefix, &tp, a.samples, a.pin, Some(a.gap_us), false)?;
    s += &row("ping-pong one way, one ping per gap (paced)", &paced);
    let (inter_pp, _, inter_stream) =
        ping_pong(&prefix, &tp, 2 * a.samples, a.pin, Some(a.gap_us), true)?;
    let inter_stream = inter_stream.context("the interleaved stream's figure")?;
    s += &row("interleaved: publish -> receive, busy-poll", &inter_stream);
    s += &row("interleaved: ping-pong one way", &inter_pp);
    // the telemetry issue's goal: publish-to-receive p99 at most 1.5x the
    // ping-pong's p99, against both ping-pongs
    s += &format!(
        "publish -> receive p99 (busy-poll) / ping-pong p99: back to back {:.2}x, paced {:.2}x, \
         interleaved {:.2}x (goal <= 1.5x)\n",
        poll.p99_us / pp.p99_us,
        poll.p99_us / paced.p99_us,
        inter_stream.p99_us / inter_pp.p99_us
    );
    let (off, on) = loop_cost(a.samples * 3)?;
    s += &row("loop tick, telemetry off", &off);
    s += &row("loop tick, telemetry on (record + events queued)", &on);
    s += &format!(
        "loop's added cost per tick: p50 {:+.2} us, p99 {:+.2} us\n",
        on.p50_us - off.p50_us,
        on.p99_us - off.p99_us
    );
    crate::emit(&s)
}
