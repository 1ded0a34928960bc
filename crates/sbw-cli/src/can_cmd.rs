//! `sbw motor-sim` (an emulated ODrive axis on a SocketCAN interface) and
//! `sbw can monitor|probe` (bring-up tools).

use anyhow::Result;
use core::sync::atomic::Ordering;
use sbw_cansimple as proto;
use sbw_hil::backend::can::{
    bus::{CanBus, RxKind},
    emulator::{CascadeGains, OdriveAxis, MAX_TX},
    socket::SocketBus,
    CanDriveConfig,
};
use sbw_hil::backend::Drive;
use sbw_hil::clock::{Clock, Nanos, RealClock};
use std::path::PathBuf;
use std::process::ExitCode;

use crate::exit;

/// Which axis the emulator is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Side {
    /// The steering-wheel motor of Table 1, turned by the virtual driver.
    SteeringWheel,
    /// The front-axle motor with rack, tyres and vehicle.
    FrontAxle,
}

/// Arguments of `sbw motor-sim`.
#[derive(Debug, clap::Args)]
pub(crate) struct MotorSimArgs {
    /// Daemon configuration whose `[<side>.can]` table describes the drive
    /// (firmware, rates, watchdog, gear, direction); its preset, speed,
    /// `[driver]` and `[sim]` give the plant. Without it: the built-in
    /// default daemon configuration and a drive with the default CAN
    /// settings (docs/can.md), on `--iface` and `--node`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Which axis to emulate.
    #[arg(long, value_enum, default_value = "steering-wheel")]
    side: Side,
    /// Interface (overrides the config's).
    #[arg(long)]
    iface: Option<String>,
    /// Node id (overrides the config's).
    #[arg(long)]
    node: Option<u8>,
    /// Turn the wheel with a scenario file's run (as `sbw daemon
    /// --scenario` does).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// The run of `--scenario`.
    #[arg(long)]
    run: Option<String>,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long = "for")]
    run_for: Option<f64>,
    /// Fault injection: stop sending encoder estimates after this many
    /// seconds (the heartbeat goes on).
    #[arg(long)]
    silence_encoder_after: Option<f64>,
    /// Step in lockstep with `sbw daemon --sim-clock`: one period per tick
    /// frame from the host, no clock of its own (docs/can.md); ends after
    /// 10 s without a frame.
    #[arg(long)]
    lockstep: bool,
}

/// Arguments of `sbw can`.
#[derive(Debug, clap::Args)]
pub(crate) struct CanArgs {
    #[command(subcommand)]
    what: CanWhat,
}

#[derive(Debug, clap::Subcommand)]
enum CanWhat {
    /// Decode live CANSimple traffic, one line per frame.
    Monitor {
        /// Interface.
        #[arg(long)]
        iface: String,
        /// Firmware generation to decode with ("0.5" or "0.6").
        #[arg(long, default_value = "0.5")]
        firmware: String,
        /// Stop after this many seconds.
        #[arg(long = "for")]
        run_for: Option<f64>,
        /// Stop after this many frames.
        #[arg(long)]
        count: Option<u64>,
    },
    /// List the nodes that send heartbeats.
    Probe {
        /// Interface.
        #[arg(long)]
        iface: String,
        /// Firmware generation to decode with ("0.5" or "0.6").
        #[arg(long, default_value = "0.5")]
        firmware: String,
        /// How long to listen, s.
        #[arg(long, default_value_t = 1.0)]
        wait: f64,
    },
}

fn firmware(s: &str) -> Result<proto::Firmware, u8> {
    match s {
        "0.5" => Ok(proto::Firmware::V05),
        "0.6" => Ok(proto::Firmware::V06),
        other => {
            eprintln!(
                "error: --firmware: value {other:?} is not allowed: expected \"0.5\" or \"0.6\""
            );
            Err(exit::BAD_INPUT)
        }
    }
}

fn open(iface: &str, nodes: Option<&[u8]>) -> Result<SocketBus, u8> {
    let r = match nodes {
        Some(n) => SocketBus::open(iface, n),
        None => SocketBus::open_all(iface),
    };
    r.map_err(|e| {
        eprintln!("error: {e}");
        exit::NO_DRIVE
    })
}

/// `sbw motor-sim`.
pub(crate) fn motor_sim(a: &MotorSimArgs) -> Result<ExitCode> {
    let code = |c: u8| Ok(ExitCode::from(c));
    let mut cfg = match crate::load_config(a.config.as_deref()) {
        Ok(c) => c,
        Err(c) => return code(c),
    };
    let source = a
        .config
        .as_ref()
        .map_or("builtin:default".to_string(), |p| p.display().to_string());
    let mut run_for = a.run_for;
    if let Some(p) = &a.scenario {
        match crate::daemon_cmd::apply_scenario(
            &mut cfg,
            p,
            a.run.as_deref(),
            true,
            "sbw motor-sim",
        ) {
            // in lockstep the host's ticks set the pace and the end: the
            // run's duration is the daemon's (it ramps down after it)
            Ok(s) if !a.lockstep => run_for = run_for.or(Some(s)),
            Ok(_) => {}
            Err(c) => return code(c),
        }
    }
    let (key, side_cfg) = match a.side {
        Side::SteeringWheel => ("steering_wheel.can", &cfg.steering_wheel.can),
        Side::FrontAxle => ("front_axle.can", &cfg.front_axle.can),
    };
    let mut can = match (side_cfg.clone(), a.config.is_some()) {
        (Some(c), _) => c,
        // no file: a drive with the default settings
        (None, false) => CanDriveConfig::default(),
        (None, true) => {
            eprintln!(
                "error: {source}: {key}: missing: the emulator takes the drive's settings from \
                 this table"
            );
            return code(exit::BAD_INPUT);
        }
    };
    if let Some(i) = &a.iface {
        can.interface = i.clone();
    }
    if let Some(n) = a.node {
        if n > proto::MAX_NODE {
            eprintln!("error: --node: value {n} is out of range: expected 0-63");
            return code(exit::BAD_INPUT);
        }
        can.node_id = n;
    }
    // the emulated drive measures at its own tick; the bus is the delay
    // (the `[sim]` sensors' one-period delay models that bus for the
    // simulated backend)
    cfg.sim.steering_wheel.sensors.delay_ticks = 0;
    cfg.sim.front_axle.sensors.delay_ticks = 0;
    let params = match sbw_hil::load_preset(&cfg.preset) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            return code(exit::BAD_INPUT);
        }
    };
    let (wheel, axle) = match sbw_hil::daemon::sim_drives(&cfg, &params) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: {e}");
            return code(exit::BAD_INPUT);
        }
    };
    let period = (cfg.period_ms * 1e6).round() as Nanos;
    // lockstep listens to everything: the tick frame has an extended id
    let nodes = [can.node_id];
    let bus = match open(&can.interface, (!a.lockstep).then_some(&nodes[..])) {
        Ok(b) => b,
        Err(c) => return code(c),
    };
    eprintln!(
        "sbw motor-sim: {} as ODrive node {} (firmware {}) on {}, {} ms period{}",
        clap::ValueEnum::to_possible_value(&a.side)
            .map_or_else(String::new, |v| v.get_name().to_string()),
        can.node_id,
        can.firmware.name(),
        can.interface,
        cfg.period_ms,
        run_for.map(|s| format!(", for {s} s")).unwrap_or_default()
    );
    // an emulated drive is hardware: real-time like the daemon (one
    // priority below it), best effort without privileges
    let mut rt = cfg.rt.clone();
    rt.priority = (rt.priority - 1).max(1);
    rt.dma_latency = false;
    let status = sbw_hil::rt::setup_current_thread(&rt);
    if !status.is_rt() {
        eprintln!(
            "sbw motor-sim: warning: no real-time scheduling ({})",
            status.problems.join("; ")
        );
    }
    let run = RunOptions {
        run_for,
        silence_encoder_after: a.silence_encoder_after,
        lockstep: a.lockstep,
    };
    let r = match a.side {
        // the emulator works at the motor: the preset's constant is at the
        // output (wheel shaft, pinion), the motor's is that over the gear
        Side::SteeringWheel => {
            let kt = params.steering_wheel.motor_constant / can.gear_ratio;
            emulate(wheel, bus, can, kt, period, &run)
        }
        Side::FrontAxle => {
            let kt = params.front_axle.motor.motor_constant / can.gear_ratio;
            emulate(axle, bus, can, kt, period, &run)
        }
    };
    eprintln!(
        "sbw motor-sim: stopped after {} ticks; rx {} frames ({} undecodable), tx {} ({} failed); {} simulated-drive failures; final axis state {:?}, error {:#x}",
        r.ticks, r.rx, r.rx_bad, r.tx, r.tx_failed, r.drive_errors, r.state, r.error
    );
    code(exit::OK)
}

/// How long and how the emulator runs.
#[derive(Clone, Copy)]
struct RunOptions {
    run_for: Option<f64>,
    silence_encoder_after: Option<f64>,
    lockstep: bool,
}

struct EmulatorRun {
    ticks: u64,
    rx: u64,
    rx_bad: u64,
    drive_errors: u64,
    tx: u64,
    tx_failed: u64,
    state: proto::AxisState,
    error: u32,
}

impl EmulatorRun {
    /// One emulator tick at `t` and its frames on the bus, counted.
    fn tick<D: Drive>(
        &mut self,
        axis: &mut OdriveAxis<D>,
        bus: &mut SocketBus,
        t: Nanos,
        out: &mut [proto::Frame; MAX_TX],
    ) {
        let n = axis.tick(t, out);
        for f in &out[..n] {
            match bus.send(t, f) {
                Ok(_) => self.tx += 1,
                Err(_) => self.tx_failed += 1,
            }
        }
        self.ticks += 1;
    }
}

fn emulate<D: Drive>(
    drive: D,
    mut bus: SocketBus,
    can: CanDriveConfig,
    torque_constant: f64,
    period: Nanos,
    run: &RunOptions,
) -> EmulatorRun {
    let RunOptions {
        run_for,
        silence_encoder_after,
        lockstep,
    } = *run;
    sbw_hil::daemon::install_signal_handlers();
    let mut axis = OdriveAxis::new(drive, can, CascadeGains::default(), torque_constant, period);
    let stop_at = run_for.map(|s| (s * 1e9) as Nanos);
    let silence_at = silence_encoder_after.map(|s| (s * 1e9) as Nanos);
    let mut out = [proto::Frame {
        id: 0,
        len: 0,
        data: [0; 8],
    }; MAX_TX];
    let mut r = EmulatorRun {
        ticks: 0,
        rx: 0,
        rx_bad: 0,
        drive_errors: 0,
        tx: 0,
        tx_failed: 0,
        state: proto::AxisState::Idle,
        error: 0,
    };
    if lockstep {
        // one period per tick frame; the clock is the host's
        use sbw_hil::backend::can::lockstep;
        let mut t: Nanos = 0;
        let mut last_seq = None;
        let node = lockstep::node_bits(axis.node());
        let tick_base = lockstep::TICK_BASE | node;
        while sbw_hil::daemon::SIGNALS.load(Ordering::SeqCst) == 0
            && stop_at.is_none_or(|s| t < s)
            && bus.wait_readable(10_000)
        {
            while let Ok(Some(rx)) = bus.recv(t) {
                match rx.kind {
                    RxKind::Data(f) => {
                        r.rx += 1;
                        axis.on_frame(t, &f);
                    }
                    RxKind::Extended(id) if id & !lockstep::SEQ_MASK == tick_base => {
                        let seq = id & lockstep::SEQ_MASK;
                        // a repeated tick frame: answer again, do not advance
                        if last_seq != Some(seq) {
                            last_seq = Some(seq);
                            t += period;
                            if silence_at.is_some_and(|s| t >= s) {
                                axis.faults.silence_encoder = true;
                            }
                            r.tick(&mut axis, &mut bus, t, &mut out);
                        }
                        let done = lockstep::DONE_BASE | node | seq;
                        if bus.send_extended(done, &t.to_le_bytes()).is_err() {
                            r.tx_failed += 1;
                        }
                    }
                    _ => {}
                }
            }
        }
    } else {
        real_clock(
            &mut axis, &mut bus, &mut r, &mut out, period, stop_at, silence_at,
        );
    }
    r.rx_bad = axis.rx_bad;
    r.drive_errors = axis.drive_errors;
    r.state = axis.axis_state();
    r.error = axis.axis_error();
    r
}

/// The emulator on its own clock: one tick per period, late wake-ups skip
/// deadlines as the daemon's loop does.
fn real_clock<D: Drive>(
    axis: &mut OdriveAxis<D>,
    bus: &mut SocketBus,
    r: &mut EmulatorRun,
    out: &mut [proto::Frame; MAX_TX],
    period: Nanos,
    stop_at: Option<Nanos>,
    silence_at: Option<Nanos>,
) {
    let mut clock = RealClock;
    let start = clock.now() + period;
    let mut k: u64 = 0;
    loop {
        let deadline = start + k * period;
        clock.sleep_until(deadline);
        let now = clock.now();
        // a late wake-up skips deadlines, as the daemon's loop does
        k = k.max(now.saturating_sub(start) / period);
        if sbw_hil::daemon::SIGNALS.load(Ordering::SeqCst) > 0
            || stop_at.is_some_and(|t| now.saturating_sub(start) >= t)
        {
            break;
        }
        if silence_at.is_some_and(|t| now.saturating_sub(start) >= t) {
            axis.faults.silence_encoder = true;
        }
        while let Ok(Some(rx)) = bus.recv(now) {
            if let RxKind::Data(f) = rx.kind {
                r.rx += 1;
                axis.on_frame(rx.at, &f);
            }
        }
        r.tick(axis, bus, now, out);
        k += 1;
    }
}

/// `sbw can`.
pub(crate) fn can(a: &CanArgs) -> Result<ExitCode> {
    let code = |c: u8| Ok(ExitCode::from(c));
    match &a.what {
        CanWhat::Monitor {
            iface,
            firmware: fw,
            run_for,
            count,
        } => {
            let fw = match firmware(fw) {
                Ok(f) => f,
                Err(c) => return code(c),
            };
            let mut bus = match open(iface, None) {
                Ok(b) => b,
                Err(c) => return code(c),
            };
            sbw_hil::daemon::install_signal_handlers();
            let mut clock = RealClock;
            let t0 = clock.now();
            let mut seen = 0u64;
            let mut text = String::new();
            loop {
                let now = clock.now();
                if sbw_hil::daemon::SIGNALS.load(Ordering::SeqCst) > 0
                    || run_for.is_some_and(|s| now.saturating_sub(t0) as f64 * 1e-9 >= s)
                    || count.is_some_and(|n| seen >= n)
                {
                    break;
                }
                let mut got = false;
                while let Ok(Some(rx)) = bus.recv(now) {
                    got = true;
                    seen += 1;
                    let t = rx.at.saturating_sub(t0) as f64 * 1e-9;
                    text += &format!("{t:10.6} {}\n", describe(fw, &rx.kind));
                    if count.is_some_and(|n| seen >= n) {
                        break;
                    }
                }
                if !text.is_empty() {
                    crate::emit(&text)?;
                    text.clear();
                }
                if !got {
                    clock.sleep_until(now + 1_000_000);
                }
            }
            code(exit::OK)
        }
        CanWhat::Probe {
            iface,
            firmware: fw,
            wait,
        } => {
            let fw = match firmware(fw) {
                Ok(f) => f,
                Err(c) => return code(c),
            };
            if !(wait.is_finite() && *wait > 0.0 && *wait <= 60.0) {
                eprintln!("error: --wait: value {wait} is out of range: expected (0, 60] s");
                return code(exit::BAD_INPUT);
            }
            let mut bus = match open(iface, None) {
                Ok(b) => b,
                Err(c) => return code(c),
            };
            let mut clock = RealClock;
            let t0 = clock.now();
            // per node: heartbeats, last state and error, other frames
            let mut nodes: [(u64, proto::AxisState, u32, u64); 64] =
                [(0, proto::AxisState::Undefined, 0, 0); 64];
            while (clock.now().saturating_sub(t0) as f64) * 1e-9 < *wait {
                let now = clock.now();
                while let Ok(Some(rx)) = bus.recv(now) {
                    if let RxKind::Data(f) = rx.kind {
                        let (node, _) = proto::split_id(f.id);
                        let slot = &mut nodes[usize::from(node & 63)];
                        match proto::decode(fw, &f) {
                            Ok((
                                _,
                                proto::Message::Heartbeat {
                                    axis_error,
                                    axis_state,
                                    ..
                                },
                            )) => {
                                slot.0 += 1;
                                slot.1 = axis_state;
                                slot.2 = axis_error;
                            }
                            _ => slot.3 += 1,
                        }
                    }
                }
                clock.sleep_until(now + 1_000_000);
            }
            let mut text = String::new();
            for (n, (hb, state, err, other)) in nodes.iter().enumerate() {
                if *hb > 0 {
                    text += &format!(
                        "node {n}: {hb} heartbeats in {wait} s ({:.1} Hz), state {state:?}, axis error {err:#x}, {other} other frames\n",
                        *hb as f64 / wait
                    );
                }
            }
            if text.is_empty() {
                eprintln!(
                    "sbw can probe: no heartbeat on {iface} in {wait} s (firmware {}): check power, bit rate and termination",
                    fw.name()
                );
                return code(exit::NO_DRIVE);
            }
            crate::emit(&text)?;
            code(exit::OK)
        }
    }
}

/// One frame as text: id, node, command and decoded fields (or why it
/// does not decode).
fn describe(fw: proto::Firmware, kind: &RxKind) -> String {
    match kind {
        RxKind::Data(f) => {
            let (node, cmd) = proto::split_id(f.id);
            let bytes: String = f.payload().iter().map(|b| format!("{b:02X}")).collect();
            match proto::decode(fw, f) {
                Ok((_, m)) => format!(
                    "{:03X} [{}] {bytes:<16} node {node:2} {:<24} {m:?}",
                    f.id,
                    f.len,
                    proto::cmd::name(fw, cmd)
                ),
                Err(e) => format!(
                    "{:03X} [{}] {bytes:<16} node {node:2} {:<24} undecodable: {e}",
                    f.id,
                    f.len,
                    proto::cmd::name(fw, cmd)
                ),
            }
        }
        RxKind::Remote(id) => format!("{id:03X} remote (RTR)"),
        RxKind::Extended(id) => format!("{id:08X} extended-id or FD frame (not CANSimple)"),
        RxKind::Error { class, data } => format!(
            "error frame class {class:#05x} data {:02X?} ({:?})",
            data,
            sbw_hil::backend::can::bus::classify(*class, data)
        ),
    }
}
