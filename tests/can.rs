//! The CAN backend on the host, without a kernel CAN interface: an
//! `OdriveDrive` over the in-process `EmulatedBus` to an emulated ODrive
//! axis (`OdriveAxis`) over the simulated drives. The contract suite on
//! both simulated drives, both firmware generations, both directions and a
//! gear; unit conversions against closed forms; the start-up and disable
//! sequences on the bus; the drive's watchdog; the heartbeat timeout;
//! faults through the engine (silent encoder, dead node, garbage frames,
//! bad frames, error frames); the emulated transport against the simulated
//! drive itself (exactly one period of command delay and f32 rounding, at
//! the drive and in the closed loop), and determinism.
//!
//! `connect`: the emulated bus runs the axis' first tick at the first
//! `recv`, and that tick sends every cyclic message (heartbeat, encoder
//! estimate, Iq, bus voltage) at once, so the first `read` of a drive that
//! never connected already has a heartbeat and an encoder estimate
//! (`emulated_bus_starts_at_the_first_recv` checks that). The daemon
//! always connects, so the contract suite and the engine tests connect too,
//! on a simulated clock placed where their loop starts. The transport
//! comparisons do not: `run_loop` ticks first one period after the clock's
//! time, so a connect before it would start the emulated plant one period
//! before the directly simulated one and shift the virtual driver's profile
//! between the two runs by that period.

use core::cell::Cell;
use core::f64::consts::TAU;
use sbw_cansimple::{
    self as proto, arbitration_id, cmd, AxisState, ControlMode, Frame, InputMode, Message,
};
use sbw_hil::{
    backend::{
        can::{
            bus::{err, BusError, CanBus, Rx, RxKind},
            emulator::{axis_error, CascadeGains, EmulatedBus, OdriveAxis},
            CanDriveConfig, FirmwareGen, OdriveDrive, CAN_FAULT_BAD_FRAME, CAN_FAULT_BUS_OFF,
            CAN_FAULT_ERROR_PASSIVE,
        },
        contract::{check, ContractOptions},
        sim::{driver::Profile, SimAxle, SimWheel},
        BackendError, Capabilities, Command, CommandKind, Drive, DriveState,
    },
    clock::{Clock, Nanos, SimClock},
    config::DaemonConfig,
    daemon::{run_loop, LoopStats, StopSource},
    engine::{Consumers, Engine, Event, Reason, Side, State, TickRecord},
    inject::{Injector, Target},
};
use sbw_tests::{config_with, drives, engine_over, largest_current, plan, preset, NO_TORQUE_RULES};

/// The loop period of every configuration here, ns (1 ms).
const P: Nanos = 1_000_000;

/// Where the contract suite's clock starts (its `Run::now`).
const SUITE_START: Nanos = 1_000_000_000;

/// 2^-24: the relative rounding of an f64 to the nearest f32 (half an ulp).
const F32_REL: f64 = 1.0 / 16_777_216.0;

/// The node every test drive sits on (not 0, so a node mix-up shows).
const NODE: u8 = 5;

fn base_cfg() -> DaemonConfig {
    DaemonConfig::builtin_default()
}

/// A CAN drive configuration as a user writes it: firmware, direction and
/// gear; on 0.6 also the torques and the cyclic error message.
fn can_cfg(fw: FirmwareGen, direction: i8, gear: f64) -> CanDriveConfig {
    let v06 = fw == FirmwareGen::V06;
    let c = CanDriveConfig {
        interface: "emu0".to_string(),
        node_id: NODE,
        firmware: fw,
        direction,
        gear_ratio: gear,
        torques_rate_hz: if v06 { 100.0 } else { 0.0 },
        error_rate_hz: if v06 { 10.0 } else { 0.0 },
        ..CanDriveConfig::default()
    };
    c.validate(1.0)
        .unwrap_or_else(|e| panic!("test CAN config: {e:?}"));
    c
}

/// The emulated axis over `drive` on a bus ticking every period. The same
/// configuration goes to the emulated drive as to the host's drive. The
/// simulated drive's current is the emulated motor's (the winding is the
/// same); its torque is at the output, so the motor's torque constant is
/// the output's divided by the gear.
fn emulated<D: Drive>(drive: D, c: &CanDriveConfig, k_output: f64) -> EmulatedBus<D> {
    let axis = OdriveAxis::new(
        drive,
        c.clone(),
        CascadeGains::default(),
        k_output / c.gear_ratio,
        P,
    );
    EmulatedBus::new(axis, P)
}

fn k_wheel(cfg: &DaemonConfig) -> f64 {
    preset(&cfg.preset).steering_wheel.motor_constant
}

fn k_axle(cfg: &DaemonConfig) -> f64 {
    preset(&cfg.preset).front_axle.motor.motor_constant
}

/// The configuration's simulated wheel, optionally without current noise.
fn sim_wheel(cfg: &DaemonConfig, noise: bool) -> SimWheel {
    let mut c = cfg.clone();
    if !noise {
        c.sim.steering_wheel.sensors.current_noise_a = 0.0;
    }
    drives(&c).0
}

fn sim_axle(cfg: &DaemonConfig, noise: bool) -> SimAxle {
    let mut c = cfg.clone();
    if !noise {
        c.sim.front_axle.sensors.current_noise_a = 0.0;
    }
    drives(&c).1
}

/// A CAN drive over the emulated axis, connected on a simulated clock at
/// `at` (see the module doc).
fn connected<B: CanBus>(bus: B, c: &CanDriveConfig, at: Nanos) -> OdriveDrive<B> {
    let mut d = OdriveDrive::new(bus, c.clone(), "can drive");
    let mut clock = SimClock::new();
    clock.sleep_until(at);
    d.connect(&mut clock)
        .unwrap_or_else(|e| panic!("connect to the emulated axis: {e}"));
    assert_eq!(clock.now(), at, "the emulated axis answers at once");
    d
}

/// A bus that records what passes: every frame the host sends (with its
/// time) and everything it receives.
struct Recorded<B> {
    inner: B,
    sent: Vec<(Nanos, Frame)>,
    got: Vec<Rx>,
}

impl<B> Recorded<B> {
    fn new(inner: B) -> Self {
        Recorded {
            inner,
            sent: Vec::new(),
            got: Vec::new(),
        }
    }
}

impl<B: CanBus> CanBus for Recorded<B> {
    fn send(&mut self, now: Nanos, frame: &Frame) -> Result<Nanos, BusError> {
        self.sent.push((now, *frame));
        self.inner.send(now, frame)
    }
    fn recv(&mut self, now: Nanos) -> Result<Option<Rx>, BusError> {
        let r = self.inner.recv(now);
        if let Ok(Some(rx)) = r {
            self.got.push(rx);
        }
        r
    }
}

fn decode(fw: FirmwareGen, f: &Frame) -> Message {
    match proto::decode(fw.codec(), f) {
        Ok((node, m)) => {
            assert_eq!(node, NODE, "frame for another node: {f:?}");
            m
        }
        Err(e) => panic!("frame {f:?} does not decode: {e:?}"),
    }
}

// ---------------------------------------------------------------------
// 1. The contract suite
// ---------------------------------------------------------------------

/// The suite's options for a CAN drive. The handshake, derived: the
/// drive sends Clear_Errors, Set_Controller_Mode, Set_Limits and
/// Set_Axis_State on four consecutive writes; the emulated axis enters
/// closed loop on the last, and the drive learns it from the next
/// heartbeat, at most one heartbeat period later, read on the tick after
/// it arrives.
fn can_options(c: &CanDriveConfig, no_current: f64) -> ContractOptions {
    let heartbeat_ticks = (1e3 / c.heartbeat_rate_hz).ceil() as u32;
    ContractOptions {
        period: P,
        no_current,
        test_torque: 1.0,
        test_voltage: 1.0,
        max_enable_ticks: 4 + heartbeat_ticks + 1,
        settle_ticks: 200,
    }
}

/// The CAN drive offering one command kind only, so that the suite runs
/// each kind on its own (the other kinds it refuses as Unsupported, as the
/// suite requires; the drive's own refusal of voltage is checked
/// directly).
struct Only<D> {
    inner: D,
    kind: CommandKind,
}

impl<D: Drive> Drive for Only<D> {
    sbw_tests::forward_drive!(inner; name, disable, read);
    fn capabilities(&self) -> Capabilities {
        Capabilities {
            torque: self.kind == CommandKind::Torque,
            voltage: false,
            position: self.kind == CommandKind::Position,
        }
    }
    fn request_enable(&mut self, kind: CommandKind) -> Result<(), BackendError> {
        if kind != self.kind {
            return Err(BackendError::Unsupported);
        }
        self.inner.request_enable(kind)
    }
    fn write(&mut self, now: Nanos, cmd: Command) -> Result<(), BackendError> {
        if !self.capabilities().accepts(&cmd) {
            return Err(BackendError::Unsupported);
        }
        self.inner.write(now, cmd)
    }
}

/// The suite on a CAN drive with the method of `tests/daemon.rs`
/// (`contract_on`): the same drive without current noise follows the same
/// true trajectory (the suite's commands do not depend on what it
/// measures); run on that twin with a zero bound, every "no torque"
/// violation names the true residual current at that check (the open
/// bridge of the simulated drive does not zero a current whose rate
/// changes within the period); the noisy drive's bound is the largest of
/// those plus the noise bound 2 sqrt(3) sigma (times 1 + 1e-12 for the
/// round-off). The current crosses the bus as an f32, which rounds it by
/// at most 2^-24 of itself: the residual the twin reports already went
/// through that rounding, and so does the noisy drive's; the noise term is
/// widened by the same relative amount.
///
/// The twin method trusts the twin: a drive that really produces torque
/// where the suite wants none would have it absorbed into the bound. So
/// the twin's residual must stay below `cap`, a tenth of the current the
/// suite's test torque produces: the open-bridge residual is a
/// second-order effect of the rate changing within one period, a current
/// of the size of a command's is torque. Returns the twin's residual.
fn contract_on<D: Drive>(
    what: &str,
    sigma: f64,
    c: &CanDriveConfig,
    cap: f64,
    make: impl Fn(bool) -> D,
) -> f64 {
    let twin = check(|| make(false), &can_options(c, 0.0));
    let residual = match &twin {
        Ok(()) => 0.0,
        Err(found) => {
            for v in found {
                assert!(
                    NO_TORQUE_RULES.contains(&v.rule),
                    "{what}: the noise-free twin breaks {v:?}"
                );
            }
            let r = largest_current(found);
            assert!(
                r < cap,
                "{what}: the noise-free twin produces {r} A where the suite wants no torque \
                 (more than a residual: cap {cap} A): {found:#?}"
            );
            r
        }
    };
    let no_current = (residual + 2.0 * 3f64.sqrt() * sigma * (1.0 + F32_REL)) * (1.0 + 1e-12);
    if let Err(found) = check(|| make(true), &can_options(c, no_current)) {
        panic!("{what} (no current {no_current} A): {found:#?}");
    }
    residual
}

/// The suite in `kind` on both simulated drives behind the emulated axis,
/// firmware 0.5 and 0.6, direction +1 gear 1 and direction -1 gear 3.
fn contract_in(kind: CommandKind) {
    let cfg = base_cfg();
    let test_torque = can_options(&can_cfg(FirmwareGen::V05, 1, 1.0), 0.0).test_torque;
    let mut residuals = Vec::new();
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        for (direction, gear) in [(1, 1.0), (-1, 3.0)] {
            let c = can_cfg(fw, direction, gear);
            let what = format!(
                "can wheel {} fw {} dir {direction} gear {gear}",
                kind.name(),
                fw.name()
            );
            let r = contract_on(
                &what,
                cfg.sim.steering_wheel.sensors.current_noise_a,
                &c,
                0.1 * test_torque / k_wheel(&cfg),
                |noise| Only {
                    inner: connected(
                        emulated(sim_wheel(&cfg, noise), &c, k_wheel(&cfg)),
                        &c,
                        SUITE_START,
                    ),
                    kind,
                },
            );
            residuals.push((what, r));
            let what = format!(
                "can axle {} fw {} dir {direction} gear {gear}",
                kind.name(),
                fw.name()
            );
            let r = contract_on(
                &what,
                cfg.sim.front_axle.sensors.current_noise_a,
                &c,
                0.1 * test_torque / k_axle(&cfg),
                |noise| Only {
                    inner: connected(
                        emulated(sim_axle(&cfg, noise), &c, k_axle(&cfg)),
                        &c,
                        SUITE_START,
                    ),
                    kind,
                },
            );
            residuals.push((what, r));
        }
    }
    eprintln!("twin residual currents (A): {residuals:#?}");
}

#[test]
fn the_can_drive_meets_the_contract_in_torque_mode() {
    contract_in(CommandKind::Torque);
}

#[test]
fn the_can_drive_meets_the_contract_in_position_mode() {
    contract_in(CommandKind::Position);
}

#[test]
fn the_can_drive_refuses_voltage() {
    let cfg = base_cfg();
    let c = can_cfg(FirmwareGen::V05, 1, 1.0);
    let mut d = connected(
        emulated(sim_wheel(&cfg, false), &c, k_wheel(&cfg)),
        &c,
        SUITE_START,
    );
    assert_eq!(
        d.capabilities(),
        Capabilities {
            torque: true,
            voltage: false,
            position: true
        }
    );
    assert_eq!(
        d.request_enable(CommandKind::Voltage),
        Err(BackendError::Unsupported)
    );
    assert_eq!(
        d.write(SUITE_START, Command::Voltage(1.0)),
        Err(BackendError::Unsupported)
    );
    // nothing reached the axis
    assert_eq!(d.bus().host_frames, 0);
}

#[test]
fn emulated_bus_starts_at_the_first_recv() {
    let cfg = base_cfg();
    let c = can_cfg(FirmwareGen::V05, 1, 1.0);
    let mut d = OdriveDrive::new(
        emulated(sim_wheel(&cfg, false), &c, k_wheel(&cfg)),
        c.clone(),
        "can wheel",
    );
    // no connect: the first read runs the axis' first tick, which sends
    // every cyclic message at once
    let t = SUITE_START + P;
    let s = d.read(t).unwrap_or_else(|e| panic!("first read: {e}"));
    let n = d.counters();
    assert_eq!(s.state, DriveState::Idle);
    assert_eq!(s.measured_at, t, "the encoder estimate of the first tick");
    // heartbeat, encoder estimates, Iq, bus voltage
    assert_eq!((n.rx_frames, n.rx_ignored, n.rx_bad), (4, 0, 0), "{n:?}");
}

// ---------------------------------------------------------------------
// 2. Unit conversions
// ---------------------------------------------------------------------

/// Ticks a CAN drive (read, then write `cmd`) until it reports closed loop.
fn enable<B: CanBus>(d: &mut OdriveDrive<B>, now: &mut Nanos, kind: CommandKind, cmd: Command) {
    d.request_enable(kind)
        .unwrap_or_else(|e| panic!("enable: {e}"));
    for _ in 0..200 {
        *now += P;
        let s = d.read(*now).unwrap_or_else(|e| panic!("read: {e}"));
        d.write(*now, cmd).unwrap_or_else(|e| panic!("write: {e}"));
        if s.state == DriveState::ClosedLoop {
            return;
        }
    }
    panic!("no closed loop within 200 ticks");
}

#[test]
fn units_convert_through_gear_and_direction() {
    let cfg = base_cfg();
    let (direction, gear) = (-1i8, 3.0);
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        let c = can_cfg(fw, direction, gear);
        let bus = Recorded::new(emulated(sim_wheel(&cfg, false), &c, k_wheel(&cfg)));
        let mut d = OdriveDrive::new(bus, c.clone(), "can wheel");
        let mut now = SUITE_START;
        enable(&mut d, &mut now, CommandKind::Torque, Command::Idle);

        // position: the last estimate the drive received, in motor turns,
        // is -2 pi turns / 3 rad at the output (rounding: two f64
        // operations, 2^-52 of the value)
        let closed_form = |turns: f32| -TAU * f64::from(turns) / gear;
        for t in [0.75f32, -12.3456, 1e-3] {
            // a known motor position: the emulated axis silent, the
            // estimate injected (the frame a real drive would send)
            d.bus_mut().inner.axis_mut().faults.silence_encoder = true;
            let f = proto::encode(
                fw.codec(),
                NODE,
                &Message::EncoderEstimates {
                    pos_turns: t,
                    vel_turns_s: 2.0 * t,
                },
            )
            .unwrap_or_else(|e| panic!("{e:?}"));
            d.bus_mut().inner.inject = Some((
                Rx {
                    kind: RxKind::Data(f),
                    at: now + P,
                },
                1,
            ));
            now += P;
            let s = d.read(now).unwrap_or_else(|e| panic!("{e}"));
            let want = closed_form(t);
            assert!(
                (s.position - want).abs() <= 2.0 * f64::EPSILON * want.abs(),
                "fw {}: {t} turns: {} rad, want {want}",
                fw.name(),
                s.position
            );
            let want_v = closed_form(2.0 * t);
            assert!(
                (s.velocity - want_v).abs() <= 2.0 * f64::EPSILON * want_v.abs(),
                "fw {}: {} turns/s: {} rad/s, want {want_v}",
                fw.name(),
                2.0 * t,
                s.velocity
            );
            d.write(now, Command::Idle)
                .unwrap_or_else(|e| panic!("{e}"));
        }
        // the emulated axis' own estimates convert the same way
        d.bus_mut().inner.axis_mut().faults.silence_encoder = false;
        now += P;
        let s = d.read(now).unwrap_or_else(|e| panic!("{e}"));
        let last = d
            .bus()
            .got
            .iter()
            .rev()
            .find_map(|rx| match rx.kind {
                RxKind::Data(f) if f.cmd() == cmd::GET_ENCODER_ESTIMATES => Some(f),
                _ => None,
            })
            .unwrap_or_else(|| panic!("no encoder estimate"));
        let Message::EncoderEstimates { pos_turns, .. } = decode(fw, &last) else {
            panic!("{last:?}")
        };
        let want = closed_form(pos_turns);
        assert!((s.position - want).abs() <= 2.0 * f64::EPSILON * want.abs());

        // torque: T Nm at the output is Set_Input_Torque of -T/3 Nm at the
        // motor (rounded to the nearest f32), clamped to torque_limit_nm
        let lim = c.torque_limit_nm;
        for (t, expect) in [
            (1.5, -1.5 / gear),
            (-0.2, 0.2 / gear),
            (2.0 * lim, -lim / gear),
            (-3.0 * lim, lim / gear),
        ] {
            d.bus_mut().sent.clear();
            d.write(now, Command::Torque(t))
                .unwrap_or_else(|e| panic!("{e}"));
            let sent = &d.bus().sent;
            assert_eq!(sent.len(), 1, "one frame per write: {sent:?}");
            let f = sent[0].1;
            assert_eq!(f.id, arbitration_id(NODE, cmd::SET_INPUT_TORQUE));
            assert_eq!(f.len, 4);
            assert_eq!(
                f.data[..4],
                (expect as f32).to_le_bytes(),
                "fw {}: {t} Nm at the output",
                fw.name()
            );
            assert_eq!(
                decode(fw, &f),
                Message::SetInputTorque {
                    torque_nm: expect as f32
                }
            );
            now += P;
            d.read(now).unwrap_or_else(|e| panic!("{e}"));
        }

        // position mode: the set-point in motor turns, the feed-forwards
        // in motor turns/s and motor Nm (i16 x 0.001 on the wire: within
        // half a step, 0.0005, of the closed form)
        let c = can_cfg(fw, direction, gear);
        let bus = Recorded::new(emulated(sim_wheel(&cfg, false), &c, k_wheel(&cfg)));
        let mut d = OdriveDrive::new(bus, c.clone(), "can wheel");
        let mut now = SUITE_START;
        let hold = Command::Position {
            position: 0.0,
            velocity_ff: 0.0,
            torque_ff: 0.0,
        };
        enable(&mut d, &mut now, CommandKind::Position, hold);
        let (p, v, tq) = (0.4, -2.5, 1.2);
        d.bus_mut().sent.clear();
        now += P;
        d.read(now).unwrap_or_else(|e| panic!("{e}"));
        d.write(
            now,
            Command::Position {
                position: p,
                velocity_ff: v,
                torque_ff: tq,
            },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let f = d.bus().sent[0].1;
        assert_eq!(f.id, arbitration_id(NODE, cmd::SET_INPUT_POS));
        let Message::SetInputPos {
            pos_turns,
            vel_ff_turns_s,
            torque_ff_nm,
        } = decode(fw, &f)
        else {
            panic!("{f:?}")
        };
        assert_eq!(pos_turns, (-p * gear / TAU) as f32);
        assert!((f64::from(vel_ff_turns_s) - (-v * gear / TAU)).abs() <= 0.0005 + 1e-6);
        assert!((f64::from(torque_ff_nm) - (-tq / gear)).abs() <= 0.0005 + 1e-6);
    }
}

// ---------------------------------------------------------------------
// 3. Start-up and disable on the bus
// ---------------------------------------------------------------------

#[test]
fn enable_and_disable_send_the_odrive_sequence() {
    let cfg = base_cfg();
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        for (kind, control, cmd) in [
            (
                CommandKind::Torque,
                ControlMode::Torque,
                Command::Torque(0.5),
            ),
            // position mode enables in torque control (zero torque) and
            // switches on its first set-point
            (
                CommandKind::Position,
                ControlMode::Torque,
                Command::Position {
                    position: 0.1,
                    velocity_ff: 0.0,
                    torque_ff: 0.0,
                },
            ),
        ] {
            let c = can_cfg(fw, -1, 3.0);
            let bus = Recorded::new(emulated(sim_wheel(&cfg, false), &c, k_wheel(&cfg)));
            let mut d = connected(bus, &c, SUITE_START);
            let mut now = SUITE_START;
            // idle: nothing is sent whatever is written
            for _ in 0..5 {
                now += P;
                d.read(now).unwrap_or_else(|e| panic!("{e}"));
                d.write(now, cmd).unwrap_or_else(|e| panic!("{e}"));
            }
            assert!(d.bus().sent.is_empty(), "{:?}", d.bus().sent);
            d.request_enable(kind).unwrap_or_else(|e| panic!("{e}"));
            let mut writes = Vec::new();
            let mut closed_at = None;
            for k in 0..200u32 {
                now += P;
                let s = d.read(now).unwrap_or_else(|e| panic!("{e}"));
                if s.state == DriveState::ClosedLoop && closed_at.is_none() {
                    closed_at = Some(k);
                }
                let before = d.bus().sent.len();
                d.write(now, cmd).unwrap_or_else(|e| panic!("{e}"));
                writes.push(d.bus().sent.len() - before);
                if closed_at.is_some_and(|c| k >= c + 10) {
                    break;
                }
            }
            let what = format!("fw {} {}", fw.name(), kind.name());
            let closed_at = closed_at.unwrap_or_else(|| panic!("{what}: no closed loop"));
            // one frame per tick; position mode: two on the tick it switches
            // to position control (the set-point, then the mode)
            let doubles = writes.iter().filter(|n| **n == 2).count();
            assert!(
                writes.iter().all(|n| *n == 1 || *n == 2)
                    && doubles == usize::from(kind == CommandKind::Position),
                "{what}: one frame per tick: {writes:?}"
            );
            let msgs: Vec<Message> = d.bus().sent.iter().map(|(_, f)| decode(fw, f)).collect();
            let vel_limit = (c.velocity_limit_rad_s * c.gear_ratio / TAU) as f32;
            assert_eq!(
                msgs[..4],
                [
                    Message::ClearErrors,
                    Message::SetControllerMode {
                        control,
                        input: InputMode::Passthrough
                    },
                    Message::SetLimits {
                        vel_limit_turns_s: vel_limit,
                        current_limit_a: c.current_limit_a as f32
                    },
                    Message::SetAxisState(AxisState::ClosedLoopControl),
                ],
                "{what}"
            );
            // then the command every tick: zero torque (or a hold) until the
            // heartbeat reports closed loop, the command after
            let cmd_id = match kind {
                CommandKind::Torque => cmd::SET_INPUT_TORQUE,
                _ => cmd::SET_INPUT_POS,
            };
            let switch = msgs
                .iter()
                .position(|m| {
                    *m == Message::SetControllerMode {
                        control: ControlMode::Position,
                        input: InputMode::Passthrough,
                    }
                })
                .filter(|_| kind == CommandKind::Position);
            for (i, (_, f)) in d.bus().sent.iter().enumerate().skip(4) {
                let want = match switch {
                    Some(sw) if i == sw => cmd::SET_CONTROLLER_MODE,
                    Some(sw) if i < sw - 1 => cmd::SET_INPUT_TORQUE,
                    _ => cmd_id,
                };
                assert_eq!(f.cmd(), want, "{what}: frame {i}: {f:?}");
            }
            let last = *msgs.last().unwrap_or_else(|| panic!("{what}"));
            match kind {
                CommandKind::Torque => {
                    assert_eq!(
                        last,
                        Message::SetInputTorque {
                            torque_nm: (-0.5 / 3.0) as f32
                        }
                    );
                    // before the heartbeat said closed loop: zero torque
                    let k_closed = closed_at as usize;
                    for m in &msgs[4..k_closed] {
                        assert_eq!(*m, Message::SetInputTorque { torque_nm: 0.0 }, "{what}");
                    }
                }
                _ => {
                    let Message::SetInputPos { pos_turns, .. } = last else {
                        panic!("{last:?}")
                    };
                    assert_eq!(pos_turns, (-0.1 * 3.0 / TAU) as f32);
                }
            }
            assert_eq!(
                d.bus().inner.axis().axis_state(),
                AxisState::ClosedLoopControl
            );

            // disable: Set_Axis_State(Idle), then nothing at all
            let n = d.bus().sent.len();
            d.disable().unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(d.bus().sent.len(), n + 1);
            assert_eq!(
                decode(fw, &d.bus().sent[n].1),
                Message::SetAxisState(AxisState::Idle)
            );
            let wd_ticks = (c.watchdog_timeout_ms * 1e6) as u64 / P;
            for _ in 0..2 * wd_ticks {
                now += P;
                d.read(now).unwrap_or_else(|e| panic!("{e}"));
                d.write(now, cmd).unwrap_or_else(|e| panic!("{e}"));
            }
            assert_eq!(d.bus().sent.len(), n + 1, "{what}: frames after disable");
            assert_eq!(d.bus().inner.axis().axis_state(), AxisState::Idle);
            // idle: its watchdog does not fire
            assert_eq!(d.bus().inner.axis().axis_error(), 0);
        }
    }
}

// ---------------------------------------------------------------------
// 4. The drive's watchdog, the heartbeat timeout
// ---------------------------------------------------------------------

#[test]
fn the_drive_watchdog_expires_when_the_host_stops_writing() {
    let cfg = base_cfg();
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        let c = can_cfg(fw, -1, 3.0);
        let bus = Recorded::new(emulated(sim_wheel(&cfg, false), &c, k_wheel(&cfg)));
        let mut d = connected(bus, &c, SUITE_START);
        let mut now = SUITE_START;
        enable(&mut d, &mut now, CommandKind::Torque, Command::Torque(0.5));
        for _ in 0..20 {
            now += P;
            d.read(now).unwrap_or_else(|e| panic!("{e}"));
            d.write(now, Command::Torque(0.5))
                .unwrap_or_else(|e| panic!("{e}"));
        }
        let last_write = now;
        // the host keeps reading and stops writing
        let wd = (c.watchdog_timeout_ms * 1e6) as Nanos;
        let hb = (1e9 / c.heartbeat_rate_hz) as Nanos;
        let mut expired_at = None;
        let mut fault_at = None;
        while now < last_write + wd + hb + 10 * P {
            now += P;
            let s = d.read(now).unwrap_or_else(|e| panic!("{e}"));
            if expired_at.is_none() && d.bus().inner.axis().axis_error() != 0 {
                expired_at = Some(now);
            }
            if s.state == DriveState::Fault && fault_at.is_none() {
                fault_at = Some(now);
                assert_eq!(s.error, axis_error::watchdog(fw), "fw {}", fw.name());
            }
        }
        let what = format!("fw {}", fw.name());
        // the axis checks `now - last frame > timeout` once a period: it
        // expires on the first tick strictly past the timeout
        let expired_at = expired_at.unwrap_or_else(|| panic!("{what}: no watchdog"));
        assert_eq!(expired_at, last_write + (wd / P + 1) * P, "{what}");
        assert_eq!(d.bus().inner.axis().axis_error(), axis_error::watchdog(fw));
        assert_eq!(d.bus().inner.axis().axis_state(), AxisState::Idle);
        assert_eq!(d.bus().inner.axis().drive().drive_state(), DriveState::Idle);
        // the drive learns it from the next heartbeat (at most one
        // heartbeat period later), on the read of that tick
        let fault_at = fault_at.unwrap_or_else(|| panic!("{what}: no fault sample"));
        assert!(
            fault_at >= expired_at && fault_at <= expired_at + hb,
            "{what}: expired {expired_at}, fault seen {fault_at}"
        );
        // it stays a fault with that code
        now += P;
        let s = d.read(now).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (s.state, s.error),
            (DriveState::Fault, axis_error::watchdog(fw))
        );
    }
}

#[test]
fn a_silent_node_is_lost_after_the_heartbeat_timeout() {
    let cfg = base_cfg();
    let c = can_cfg(FirmwareGen::V06, 1, 1.0);
    let bus = Recorded::new(emulated(sim_wheel(&cfg, false), &c, k_wheel(&cfg)));
    let mut d = connected(bus, &c, SUITE_START);
    let mut now = SUITE_START;
    enable(&mut d, &mut now, CommandKind::Torque, Command::Torque(0.2));
    d.bus_mut().inner.axis_mut().faults.silence_all = true;
    let last_heartbeat = d
        .bus()
        .got
        .iter()
        .rev()
        .find_map(|rx| match rx.kind {
            RxKind::Data(f) if f.cmd() == cmd::HEARTBEAT => Some(rx.at),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no heartbeat"));
    let limit = (c.heartbeat_timeout_ms * 1e6) as Nanos;
    let mut lost_at = None;
    for _ in 0..1000 {
        now += P;
        match d.read(now) {
            Ok(_) => {
                d.write(now, Command::Torque(0.2))
                    .unwrap_or_else(|e| panic!("{e}"));
            }
            Err(e) => {
                assert_eq!(e, BackendError::Lost);
                lost_at = Some(now);
                break;
            }
        }
    }
    // lost on the first read strictly past the timeout
    let lost_at = lost_at.unwrap_or_else(|| panic!("never lost"));
    let first_past = last_heartbeat + (limit / P + 1) * P;
    assert_eq!(lost_at, first_past, "last heartbeat {last_heartbeat}");
}

// ---------------------------------------------------------------------
// 5. Faults through the engine
// ---------------------------------------------------------------------

type CanWheel = OdriveDrive<EmulatedBus<SimWheel>>;

/// Pauses `run_loop` after `n` ticks.
struct PauseAfter(Cell<u64>);

impl StopSource for PauseAfter {
    fn level(&self) -> u32 {
        0
    }
    fn pause(&self) -> bool {
        let n = self.0.get();
        if n == 0 {
            true
        } else {
            self.0.set(n - 1);
            false
        }
    }
}

/// The engine on the simulated clock, resumable between chunks of ticks
/// (fault injection between them), with every record and event kept.
struct Loop<W: Drive, A: Drive> {
    e: Engine<W, A>,
    c: Consumers,
    clock: SimClock,
    records: Vec<TickRecord>,
    events: Vec<Event>,
}

impl<W: Drive, A: Drive> Loop<W, A> {
    fn new(e: Engine<W, A>, c: Consumers, clock: SimClock) -> Self {
        Loop {
            e,
            c,
            clock,
            records: Vec::new(),
            events: Vec::new(),
        }
    }

    /// Runs `n` ticks (fewer if the engine stops).
    fn ticks(&mut self, n: u64) {
        let Loop {
            e,
            c,
            clock,
            records,
            events,
        } = self;
        let stats = LoopStats::default();
        run_loop(e, clock, &PauseAfter(Cell::new(n)), &stats, &mut |_| {
            while let Ok(r) = c.telemetry.pop() {
                records.push(r);
            }
            while let Ok(ev) = c.events.pop() {
                events.push(ev);
            }
        });
        while let Ok(ev) = c.events.pop() {
            events.push(ev);
        }
    }
}

fn torque_cfg() -> DaemonConfig {
    config_with("[control]\nactuation = \"torque\"\n")
}

/// The engine over a CAN steering wheel (emulated) and the simulated
/// axle, connected, started and run to `Active`.
fn can_engine(fw: FirmwareGen) -> Loop<CanWheel, SimAxle> {
    can_engine_with(fw, None)
}

/// [`can_engine`], the steering wheel configured as a CAN side with its
/// own `lost_after_ticks` when given.
fn can_engine_with(fw: FirmwareGen, lost_after: Option<u32>) -> Loop<CanWheel, SimAxle> {
    can_engine_over(fw, lost_after, |w| w)
}

/// [`can_engine_with`], the emulated axis over `wrap` of the simulated
/// wheel (the fault injector, say).
fn can_engine_over<D: Drive>(
    fw: FirmwareGen,
    lost_after: Option<u32>,
    wrap: impl FnOnce(SimWheel) -> D,
) -> Loop<OdriveDrive<EmulatedBus<D>>, SimAxle> {
    let mut cfg = torque_cfg();
    let mut c = can_cfg(fw, -1, 3.0);
    if let Some(n) = lost_after {
        c.lost_after_ticks = Some(n);
        cfg.steering_wheel.backend = sbw_hil::config::BackendKind::Can;
        cfg.steering_wheel.can = Some(c.clone());
    }
    let (w, a) = drives(&cfg);
    let mut clock = SimClock::new();
    let mut wheel = OdriveDrive::new(
        emulated(wrap(w), &c, k_wheel(&cfg)),
        c,
        "can steering wheel",
    );
    wheel
        .connect(&mut clock)
        .unwrap_or_else(|e| panic!("connect: {e}"));
    let (mut e, c) = engine_over(&cfg, None, wheel, a);
    e.start().unwrap_or_else(|e| panic!("start: {e}"));
    let mut l = Loop::new(e, c, clock);
    // the handshake: four frames, then the next heartbeat (10 Hz)
    l.ticks(300);
    assert_eq!(l.e.state(), State::Active, "{:?}", l.events);
    l
}

fn faulted<W: Drive>(l: &Loop<W, SimAxle>, from_tick: u64) -> &Event {
    l.events
        .iter()
        .find(|ev| ev.to == State::Fault && ev.tick >= from_tick)
        .unwrap_or_else(|| panic!("no fault after tick {from_tick}: {:?}", l.events))
}

/// After the engine stopped on a wheel fault: the wheel's torque is gone
/// (the axis idle, the simulated drive idle, the last command idle).
fn assert_wheel_off(l: &Loop<CanWheel, SimAxle>) {
    assert_eq!(l.e.state(), State::Stopped);
    let axis = l.e.wheel().bus().axis();
    assert_eq!(axis.axis_state(), AxisState::Idle);
    assert_ne!(axis.drive().drive_state(), DriveState::ClosedLoop);
    let last = l.records.last().unwrap_or_else(|| panic!("no records"));
    assert_eq!(last.wheel_command, Command::Idle);
    assert!(l.e.counters().disable_failures == 0);
}

/// A CAN side's own `lost_after_ticks` replaces `[health]`'s for that side
/// (the same silent-encoder bound as below, with 60 instead of 20).
#[test]
fn a_can_side_has_its_own_staleness_thresholds() {
    let lost = 60;
    assert_ne!(lost, torque_cfg().health.lost_after_ticks);
    let mut l = can_engine_with(FirmwareGen::V05, Some(lost));
    let k0 = l.e.tick_count();
    l.e.wheel_mut().bus_mut().axis_mut().faults.silence_encoder = true;
    l.ticks(u64::from(lost) + 50);
    let ev = *faulted(&l, k0);
    assert_eq!(ev.reason, Reason::SteeringWheelLost, "{:?}", l.events);
    let h = torque_cfg().health;
    assert!(
        ev.tick > k0 + u64::from(h.lost_after_ticks) + 2 && ev.tick <= k0 + u64::from(lost) + 2,
        "lost at tick {} (injected before {k0})",
        ev.tick
    );
}

#[test]
fn a_silent_encoder_or_node_loses_the_wheel() {
    for silence_all in [false, true] {
        let mut l = can_engine(FirmwareGen::V05);
        let k0 = l.e.tick_count();
        let faults = &mut l.e.wheel_mut().bus_mut().axis_mut().faults;
        if silence_all {
            faults.silence_all = true;
        } else {
            faults.silence_encoder = true;
        }
        let h = torque_cfg().health;
        l.ticks(u64::from(h.lost_after_ticks) + 50);
        let ev = *faulted(&l, k0);
        assert_eq!(ev.reason, Reason::SteeringWheelLost, "{:?}", l.events);
        assert_eq!(l.e.exit_reason(), Some(Reason::SteeringWheelLost));
        // the last estimate is from tick k0 - 1; the wheel is lost once it
        // is more than lost_after_ticks old: tick k0 + lost_after_ticks.
        // Allowed: 2 ticks more (the strict comparison, and the emulator
        // tick in which the silence takes effect)
        let latest = k0 + u64::from(h.lost_after_ticks) + 2;
        eprintln!(
            "silence_all {silence_all}: injected before tick {k0}, lost at tick {}",
            ev.tick
        );
        assert!(
            ev.tick > k0 + u64::from(h.stale_after_ticks) && ev.tick <= latest,
            "lost at tick {} (injected before {k0}, latest {latest})",
            ev.tick
        );
        assert_wheel_off(&l);
    }
}

fn data(id: u16, payload: &[u8]) -> RxKind {
    RxKind::Data(Frame::new(id, payload).unwrap_or_else(|| panic!("frame {id:#x}")))
}

#[test]
fn frames_on_ids_the_drive_does_not_consume_are_counted_and_ignored() {
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        let mut l = can_engine(fw);
        let other = proto::encode(
            fw.codec(),
            NODE + 1,
            &Message::EncoderEstimates {
                pos_turns: 1.0,
                vel_turns_s: 0.0,
            },
        )
        .unwrap_or_else(|e| panic!("{e:?}"));
        let garbage = [
            // an unknown command id of the node
            data(arbitration_id(NODE, 0x1F), &[0xff; 8]),
            // 0x1C is Get_ADC_Voltage on 0.5 and not consumed; Get_Torques
            // on 0.6 is consumed, so use an id consumed by neither
            data(arbitration_id(NODE, 0x1D), &[1, 2, 3]),
            // another node's encoder estimate and heartbeat id
            RxKind::Data(other),
            data(arbitration_id(NODE + 1, cmd::HEARTBEAT), &[0xff; 8]),
            // a remote frame on the node's encoder id
            RxKind::Remote(arbitration_id(NODE, cmd::GET_ENCODER_ESTIMATES)),
            RxKind::Extended(0x1234_5678),
            // a NaN on the node's Set_Input_Torque id (host to drive)
            data(
                arbitration_id(NODE, cmd::SET_INPUT_TORQUE),
                &f32::NAN.to_le_bytes(),
            ),
            // garbage on the node's Set_Axis_State id
            data(arbitration_id(NODE, cmd::SET_AXIS_STATE), &[0xff; 8]),
        ];
        let before = l.e.wheel().counters();
        let k0 = l.e.tick_count();
        let copies = 3;
        for kind in garbage {
            let at = l.clock.now();
            l.e.wheel_mut().bus_mut().inject = Some((Rx { kind, at }, copies));
            l.ticks(5);
        }
        let after = l.e.wheel().counters();
        let what = format!("fw {}", fw.name());
        assert_eq!(
            after.rx_ignored - before.rx_ignored,
            u64::from(copies) * garbage.len() as u64,
            "{what}: {after:?}"
        );
        assert_eq!(after.rx_bad, before.rx_bad, "{what}");
        assert_eq!(after.error_frames, before.error_frames, "{what}");
        assert_eq!(l.e.state(), State::Active, "{what}: {:?}", l.events);
        assert!(
            l.events.iter().all(|ev| ev.tick < k0),
            "{what}: {:?}",
            l.events
        );
        assert!(l.records.iter().filter(|r| r.tick >= k0).all(|r| r.stepped));
    }
}

/// Injects `kind` once into a running engine; returns the fault event.
fn inject_fault(fw: FirmwareGen, kind: RxKind) -> (Loop<CanWheel, SimAxle>, u64, Event) {
    let mut l = can_engine(fw);
    let k0 = l.e.tick_count();
    let at = l.clock.now();
    l.e.wheel_mut().bus_mut().inject = Some((Rx { kind, at }, 1));
    l.ticks(10);
    let ev = *faulted(&l, k0);
    (l, k0, ev)
}

#[test]
fn bad_frames_on_the_encoder_id_and_bus_errors_are_faults() {
    let enc = arbitration_id(NODE, cmd::GET_ENCODER_ESTIMATES);
    let mut nan = [0u8; 8];
    nan[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let mut passive = [0u8; 8];
    passive[1] = err::CRTL_RX_PASSIVE;
    let cases = [
        ("NaN estimate", data(enc, &nan), CAN_FAULT_BAD_FRAME),
        ("4-byte estimate", data(enc, &[0; 4]), CAN_FAULT_BAD_FRAME),
        (
            "bus off",
            RxKind::Error {
                class: err::BUSOFF,
                data: [0; 8],
            },
            CAN_FAULT_BUS_OFF,
        ),
        (
            "error passive",
            RxKind::Error {
                class: err::CRTL,
                data: passive,
            },
            CAN_FAULT_ERROR_PASSIVE,
        ),
    ];
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        for (what, kind, code) in cases {
            let (l, k0, ev) = inject_fault(fw, kind);
            let what = format!("fw {}: {what}", fw.name());
            assert_eq!(
                ev.reason,
                Reason::DriveFault {
                    side: Side::SteeringWheel,
                    code
                },
                "{what}"
            );
            // the frame is drained by the next read: that tick faults
            assert_eq!(ev.tick, k0, "{what}");
            assert_wheel_off(&l);
            let n = l.e.wheel().counters();
            if code == CAN_FAULT_BAD_FRAME {
                assert_eq!(n.rx_bad, 1, "{what}");
            } else {
                assert_eq!(n.error_frames, 1, "{what}");
            }
        }
    }
    // a warning-level controller error is only counted
    let mut warning = [0u8; 8];
    warning[1] = err::CRTL_RX_WARNING | err::CRTL_TX_WARNING;
    let mut l = can_engine(FirmwareGen::V05);
    let k0 = l.e.tick_count();
    let at = l.clock.now();
    l.e.wheel_mut().bus_mut().inject = Some((
        Rx {
            kind: RxKind::Error {
                class: err::CRTL,
                data: warning,
            },
            at,
        },
        1,
    ));
    l.ticks(20);
    assert_eq!(l.e.wheel().counters().error_frames, 1);
    assert_eq!(l.e.state(), State::Active, "{:?}", l.events);
    assert!(l.events.iter().all(|ev| ev.tick < k0));
}

// ---------------------------------------------------------------------
// 6. The emulated transport against the simulated drive itself
// ---------------------------------------------------------------------

/// A simulated drive whose commands take effect one period late: each
/// write executes the previous write's command (what the emulated bus
/// does: the axis applies a frame at its next tick).
struct OneLate<D> {
    inner: D,
    held: Command,
}

impl<D: Drive> Drive for OneLate<D> {
    sbw_tests::forward_drive!(inner; capabilities, request_enable, disable, read);
    fn name(&self) -> &'static str {
        "one period late"
    }
    fn write(&mut self, now: Nanos, cmd: Command) -> Result<(), BackendError> {
        let run = core::mem::replace(&mut self.held, cmd);
        self.inner.write(now, run)
    }
}

/// Sensors without noise or quantization: the only differences left are
/// the transport's.
fn exact_sensors(mut cfg: DaemonConfig) -> DaemonConfig {
    for s in [&mut cfg.sim.steering_wheel, &mut cfg.sim.front_axle] {
        s.sensors.current_noise_a = 0.0;
        s.sensors.encoder_counts = 0;
    }
    cfg
}

#[test]
fn the_emulated_bus_is_the_simulated_drive_one_period_later() {
    // Open loop, at the drive: the same torque sequence to a CAN drive over
    // the emulated axis and, one period late, to a twin simulated wheel.
    // The twin's handshake is shorter; before the CAN drive reports closed
    // loop it sends zero torque and the twin gets `Idle`, which the
    // simulated drive executes identically (the open bridge is a zero
    // current target).
    //
    // Bound, derived: the position crosses the bus as f32 motor turns,
    // rounded by at most 2^-24 of itself, and comes back through two f64
    // operations (2^-52 each); the torque crosses as an f32 too, so the
    // emulated plant is driven by torques off by at most 2^-24 |T|, which
    // moves the wheel by at most |h|_1 2^-24 max|T|, where |h|_1 is the L1
    // norm of the held wheel's response to a torque (the virtual driver's
    // PD at 20 Hz, zeta 0.9, on the wheel's inertia: (1 + r)/(1 - r) / kp
    // with r = exp(-pi zeta / sqrt(1 - zeta^2)) = 1.5e-3, and 1.1 / kp
    // covers it with margin for the per-period hold of the hand torque).
    // The current crosses as an f32 (2^-24 of itself) plus the plant's
    // difference: a current target off by 2^-24 |T| / k.
    //
    // The virtual driver holds the wheel at zero (a time-invariant
    // driver): where the emulated plant's time starts (the loop's first
    // tick, or the host's first frame) then does not matter, only the
    // commands do.
    let mut cfg = exact_sensors(base_cfg());
    cfg.driver.input = Profile::Step {
        amplitude_deg: 0.0,
        start_s: 0.0,
        rise_s: 0.1,
    };
    let params = preset(&cfg.preset);
    let k = params.steering_wheel.motor_constant;
    let j = params.steering_wheel.inertia;
    let wd = TAU * cfg.driver.arm.bandwidth_hz;
    let kp = j * wd * wd;
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        let c = can_cfg(fw, -1, 3.0);
        let mut can = OdriveDrive::new(emulated(sim_wheel(&cfg, false), &c, k), c.clone(), "can");
        let mut twin = OneLate {
            inner: sim_wheel(&cfg, false),
            held: Command::Idle,
        };
        can.request_enable(CommandKind::Torque)
            .unwrap_or_else(|e| panic!("{e}"));
        twin.request_enable(CommandKind::Torque)
            .unwrap_or_else(|e| panic!("{e}"));
        let torque = |i: u64| 1.5 * libm::sin(TAU * 3.0 * i as f64 * 1e-3);
        let (mut max_t, mut max_p, mut max_i) = (0.0f64, 0.0f64, 0.0f64);
        let mut worst = (0.0f64, 0.0f64);
        let mut closed = 0;
        let mut rows = Vec::new();
        for i in 0..1500u64 {
            let now = SUITE_START + (i + 1) * P;
            let s = can.read(now).unwrap_or_else(|e| panic!("{e}"));
            let t = twin.read(now).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(s.measured_at, t.measured_at, "tick {i}");
            rows.push((s.position, t.position, s.current, t.current));
            max_t = max_t.max(torque(i).abs());
            max_p = max_p.max(t.position.abs());
            max_i = max_i.max(t.current.abs());
            let cmd = Command::Torque(torque(i));
            can.write(now, cmd).unwrap_or_else(|e| panic!("{e}"));
            let twin_cmd = if s.state == DriveState::ClosedLoop {
                closed += 1;
                cmd
            } else {
                Command::Idle
            };
            twin.write(now, twin_cmd).unwrap_or_else(|e| panic!("{e}"));
        }
        assert!(
            closed > 1000,
            "fw {}: closed loop for {closed} ticks",
            fw.name()
        );
        let pos_bound = F32_REL * max_p + 4.0 * f64::EPSILON * max_p + 1.1 / kp * F32_REL * max_t;
        let cur_bound = F32_REL * max_i + 4.0 * f64::EPSILON * max_i + F32_REL * max_t / k;
        for (i, (sp, tp, si, ti)) in rows.iter().enumerate() {
            worst = (worst.0.max((sp - tp).abs()), worst.1.max((si - ti).abs()));
            assert!(
                (sp - tp).abs() <= pos_bound,
                "fw {}: tick {i}: position {sp} over the bus, {tp} direct (bound {pos_bound})",
                fw.name()
            );
            assert!(
                (si - ti).abs() <= cur_bound,
                "fw {}: tick {i}: current {si} over the bus, {ti} direct (bound {cur_bound})",
                fw.name()
            );
        }
        eprintln!(
            "fw {}: position diff {:.3e} rad (bound {pos_bound:.3e}), current diff {:.3e} A \
             (bound {cur_bound:.3e})",
            fw.name(),
            worst.0,
            worst.1
        );
    }
}

/// One closed-loop tick of the comparison: tick, state, the steering-wheel
/// motor torque command (Nm), the simulated wheel's true angle (rad) and
/// the virtual driver's angle reference (rad: the profile at the
/// simulated plant's own time).
type Row = (u64, u8, f64, f64, f64);

/// A simulated drive that ignores its first `skip` writes: its plant (and
/// the virtual driver's profile) starts `skip` ticks after the loop's.
struct StartsLate<D> {
    inner: D,
    skip: u64,
}

impl<D: Drive> Drive for StartsLate<D> {
    sbw_tests::forward_drive!(inner; name, capabilities, request_enable, disable, read);
    fn write(&mut self, now: Nanos, cmd: Command) -> Result<(), BackendError> {
        if self.skip > 0 {
            self.skip -= 1;
            return Ok(());
        }
        self.inner.write(now, cmd)
    }
}

const LOOP_S: f64 = 3.0;

/// The closed-loop configuration: torque actuation, exact sensors, a
/// 15 degree sine at 0.5 Hz from 0.2 s (faded in over 0.5 s).
fn loop_cfg() -> DaemonConfig {
    let mut cfg = exact_sensors(torque_cfg());
    cfg.driver.input = Profile::Sine {
        amplitude_deg: 15.0,
        frequency_hz: 0.5,
        start_s: 0.2,
        fade_s: 0.5,
    };
    cfg
}

/// The CAN configuration of the closed loop: gear 3, direction -1, the
/// drive's limits above the envelope's (the transport, not a clamp, is
/// under test).
fn loop_can_cfg(cfg: &DaemonConfig) -> CanDriveConfig {
    let k = k_wheel(cfg);
    let mut c = can_cfg(FirmwareGen::V06, -1, 3.0);
    c.torque_limit_nm = 100.0;
    c.current_limit_a = (2.0 * cfg.control.envelope.max_torque / k).min(120.0);
    c.validate(1.0).unwrap_or_else(|e| panic!("{e:?}"));
    c
}

fn run_rows<W: Drive>(
    cfg: &DaemonConfig,
    wheel: W,
    truth: impl Fn(&W) -> sbw_hil::backend::sim::WheelTruth,
) -> (Vec<Row>, Vec<Event>) {
    let (_, axle) = drives(cfg);
    let (mut e, mut c) = engine_over(cfg, Some(LOOP_S), wheel, axle);
    e.start().unwrap_or_else(|e| panic!("start: {e}"));
    let mut clock = SimClock::new();
    let stats = LoopStats::default();
    let mut rows = Vec::new();
    let mut events = Vec::new();
    run_loop(
        &mut e,
        &mut clock,
        &sbw_hil::daemon::NoStop,
        &stats,
        &mut |e| {
            if let Some(r) = e.last_record() {
                let t = truth(e.wheel());
                rows.push((
                    r.tick,
                    r.state,
                    r.outputs.motor_torque,
                    t.angle,
                    t.angle_ref,
                ));
            }
            while c.telemetry.pop().is_ok() {}
            while let Ok(ev) = c.events.pop() {
                events.push(ev);
            }
        },
    );
    (rows, events)
}

fn can_rows(cfg: &DaemonConfig) -> (Vec<Row>, Vec<Event>) {
    let c = loop_can_cfg(cfg);
    let wheel = OdriveDrive::new(emulated(drives(cfg).0, &c, k_wheel(cfg)), c, "can wheel");
    run_rows(cfg, wheel, |w: &CanWheel| w.bus().axis().drive().truth())
}

fn started_at(events: &[Event]) -> u64 {
    events
        .iter()
        .find(|ev| ev.reason == Reason::Started)
        .unwrap_or_else(|| panic!("never started: {events:?}"))
        .tick
}

#[test]
fn the_closed_loop_over_the_emulated_bus_follows_the_simulated_one() {
    let cfg = loop_cfg();
    let (can, can_events) = can_rows(&cfg);
    let n = started_at(&can_events);
    // The direct run is aligned with the CAN run on its inputs, not on its
    // results: (a) the emulated plant may start later than the loop (the
    // axis may hold its simulated drive at rest until the host's first
    // frame), so the direct wheel starts `skip` ticks late, the `skip` for
    // which the virtual driver's angle reference (an input: the profile at
    // the plant's time) is the same bits on every tick in both runs;
    // (b) the direct wheel takes as many ticks to report closed loop as
    // the CAN handshake did (four frames and the next heartbeat), so both
    // start fading the torque in on the same tick.
    let aligned = (0..3u64).find_map(|skip| {
        let mut ref_cfg = cfg.clone();
        ref_cfg.sim.steering_wheel.enable_ticks = u32::try_from(n - skip).unwrap_or(u32::MAX);
        let wheel = StartsLate {
            inner: drives(&ref_cfg).0,
            skip,
        };
        let (rows, events) = run_rows(&ref_cfg, wheel, |w: &StartsLate<SimWheel>| w.inner.truth());
        let same_input = rows.len() == can.len()
            && rows
                .iter()
                .zip(&can)
                .all(|(a, b)| a.0 == b.0 && a.4.to_bits() == b.4.to_bits());
        same_input.then_some((skip, rows, events))
    });
    let (skip, direct, direct_events) =
        aligned.unwrap_or_else(|| panic!("no start offset aligns the driver's profile"));
    eprintln!("the emulated plant starts {skip} tick(s) after the loop");
    assert_eq!(started_at(&direct_events), n);
    assert!(
        can_events.iter().all(|ev| !ev.reason.is_fault()),
        "{can_events:?}"
    );
    assert!(
        direct_events.iter().all(|ev| !ev.reason.is_fault()),
        "{direct_events:?}"
    );

    // The window: Active, after the fade-in, until the run's end.
    let fade = (cfg.fade_in_s / (cfg.period_ms * 1e-3)).round() as u64;
    let active = State::Active as u8;
    let end = direct
        .iter()
        .filter(|r| r.1 == active)
        .map(|r| r.0)
        .max()
        .unwrap_or(0);
    assert!(
        end > n + fade + 1000,
        "window too short: start {n}, end {end}"
    );
    let at = |rows: &[Row], k: u64| -> Row {
        *rows
            .iter()
            .find(|r| r.0 == k)
            .unwrap_or_else(|| panic!("no tick {k}"))
    };

    // Tolerance, derived before looking at the comparison.
    //
    // The CAN path differs from the direct one in three ways: (1) the
    // wheel executes each command one period later (the axis applies a
    // frame at its next tick), (2) the measured current the law feeds back
    // (its tau_sm term) is therefore one period older too, (3) position,
    // current and torque cross the bus as f32.
    //
    // Torque command. (1) and (2) delay loop signals by one tick; the
    // command's response to a one-tick delay of a signal u is its response
    // to u(t-1) - u(t), bounded by D = max |tau(t) - tau(t-1)| over the
    // direct trace since the torque first moved (the Active tick). The
    // path that feeds it back: the current through the 5 Hz filter, the
    // signed RMS and k_feel <= 1 (its validated range) back to the
    // command, a negative feedback whose closed loop has an L1 gain below
    // 1 (about 0.7 for unit k_feel on the 2nd-order Butterworth), plus the
    // wheel's motion from that torque difference into the damping and
    // inertia terms (k_inertia / J = 0.09 of it). Stated factor 2 for the
    // lot: bound_tau = 2 D. f32 terms: the torque frame and the current
    // rounded to 2^-24 of themselves (through a loop gain below 2:
    // 4 2^-24 max|tau| together), and the angle rounded to 2^-24 of
    // itself through the compensation differentiator (critically damped
    // at f_d: L1 gains 2 w/e for the rate, 2.3 w^2 for the acceleration,
    // w = 2 pi f_d), weighted by k_damp and k_inertia.
    //
    // True angle. The wheel is held by the virtual driver's PD; a torque
    // difference moves it by at most |h|_1 times its largest value, with
    // |h|_1 <= 1.1 / kp (see the open-loop test). The torque the CAN wheel
    // executes at t is its command of t-1; the direct one executes its
    // command of t: they differ by at most D + bound_tau + the f32 rounding
    // of the torque frame. bound_angle = 1.1 (D + bound_tau + 2^-24
    // max|tau|) / kp.
    let mut d_tau = 0.0f64;
    let mut d_angle = 0.0f64;
    let (mut max_tau, mut max_angle) = (0.0f64, 0.0f64);
    let mut prev = at(&direct, n - 1);
    for k in n..=end {
        let r = at(&direct, k);
        d_tau = d_tau.max((r.2 - prev.2).abs());
        d_angle = d_angle.max((r.3 - prev.3).abs());
        max_tau = max_tau.max(r.2.abs());
        max_angle = max_angle.max(r.3.abs());
        prev = r;
    }
    let params = preset(&cfg.preset);
    let wd = TAU * cfg.driver.arm.bandwidth_hz;
    let kp = params.steering_wheel.inertia * wd * wd;
    let comp = cfg.control.compensation;
    let w = TAU * comp.differentiator_hz;
    let f32_tau = 4.0 * F32_REL * max_tau
        + (comp.k_damp * 2.0 * w / core::f64::consts::E + comp.k_inertia * 2.3 * w * w)
            * F32_REL
            * max_angle;
    let bound_tau = 2.0 * d_tau + f32_tau;
    let bound_angle = 1.1 * (d_tau + bound_tau + F32_REL * max_tau) / kp;

    let (mut e_tau, mut e_angle) = (0.0f64, 0.0f64);
    for k in (n + fade)..=end {
        let (a, b) = (at(&direct, k), at(&can, k));
        assert_eq!((a.1, b.1), (active, active), "tick {k}");
        e_tau = e_tau.max((a.2 - b.2).abs());
        e_angle = e_angle.max((a.3 - b.3).abs());
    }
    eprintln!(
        "active from tick {n}, compared {}..={end}: D_tau {d_tau:.3e} Nm, D_angle {d_angle:.3e} \
         rad, max tau {max_tau:.3} Nm, max angle {max_angle:.3} rad; torque diff {e_tau:.3e} \
         (bound {bound_tau:.3e}) Nm, angle diff {e_angle:.3e} (bound {bound_angle:.3e}) rad",
        n + fade
    );
    assert!(e_tau <= bound_tau, "torque: {e_tau} > {bound_tau}");
    assert!(e_angle <= bound_angle, "angle: {e_angle} > {bound_angle}");
}

#[test]
fn the_closed_loop_over_the_emulated_bus_is_deterministic() {
    let cfg = loop_cfg();
    let bits = |rows: &[Row]| -> Vec<(u64, u8, u64, u64, u64)> {
        rows.iter()
            .map(|r| (r.0, r.1, r.2.to_bits(), r.3.to_bits(), r.4.to_bits()))
            .collect()
    };
    let (a, ea) = can_rows(&cfg);
    let (b, eb) = can_rows(&cfg);
    assert!(a.len() > 2000);
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(ea, eb);
}

/// The front axle in the drive's own position control
/// (`front_axle.can.mode = "position"`) through the engine: the engine
/// sends `Command::Position` built from the torque design's equilibrium,
/// the emulated ODrive's cascade follows it, the run ends cleanly, and the
/// road wheel follows the target better than standing still would (its
/// RMS error below the target's own RMS: a bound that needs no tuning; the
/// emulator's default cascade gains are ODrive's, not tuned for this plant).
#[test]
fn the_front_axle_follows_in_position_mode() {
    let mut cfg =
        config_with("[control]\nactuation = \"torque\"\nfront_axle_actuation = \"torque\"\n");
    cfg.driver.input = Profile::Sine {
        amplitude_deg: 45.0,
        frequency_hz: 0.5,
        start_s: 1.0,
        fade_s: 0.0,
    };
    let (w, a) = drives(&cfg);
    let can = CanDriveConfig {
        node_id: 2,
        mode: sbw_hil::backend::can::CanMode::Position,
        current_limit_a: 40.0,
        torque_limit_nm: 90.0,
        max_velocity_rad_s: 500.0,
        ..CanDriveConfig::default()
    };
    cfg.front_axle.backend = sbw_hil::config::BackendKind::Can;
    cfg.front_axle.can = Some(can.clone());
    // the drive closes its own loop: the observer holds its measured torque
    cfg.control.observer.drive_loop = true;
    cfg.check("test").unwrap_or_else(|e| panic!("{e}"));
    let d = connected(emulated(a, &can, k_axle(&cfg)), &can, 0);
    let (mut e, mut c) = engine_over(&cfg, Some(4.0), w, d);
    e.start().unwrap_or_else(|e| panic!("{e}"));
    let rec = sbw_tests::run_recorded(
        &mut e,
        &mut c,
        &mut SimClock::new(),
        &sbw_hil::daemon::NoStop,
    );
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    let active: Vec<&TickRecord> = rec
        .records
        .iter()
        .filter(|r| r.stepped && r.tick > 1500)
        .collect();
    assert!(active
        .iter()
        .all(|r| matches!(r.axle_command, Some(Command::Position { .. }))));
    let rms = |f: &dyn Fn(&TickRecord) -> f64| {
        libm::sqrt(active.iter().map(|r| f(r) * f(r)).sum::<f64>() / active.len() as f64)
    };
    let target = rms(&|r| r.outputs.road_wheel_target);
    let error = rms(&|r| r.outputs.estimate.road_wheel_angle - r.outputs.road_wheel_target);
    assert!(
        error < target,
        "road-wheel RMS error {error} rad against the target's RMS {target} rad"
    );
}

/// A drive left with an error (its watchdog expired when the last run
/// ended) starts: the handshake's `Clear_Errors` clears it, and only a
/// heartbeat after it counts; an error set after that is a fault.
#[test]
fn a_drive_left_with_an_error_is_cleared_by_the_handshake() {
    for fw in [FirmwareGen::V05, FirmwareGen::V06] {
        let cfg = torque_cfg();
        let c = can_cfg(fw, 1, 1.0);
        let (w, a) = drives(&cfg);
        let mut bus = emulated(w, &c, k_wheel(&cfg));
        bus.axis_mut().set_axis_error(axis_error::watchdog(fw));
        let mut clock = SimClock::new();
        let mut wheel = OdriveDrive::new(bus, c, "can steering wheel");
        wheel
            .connect(&mut clock)
            .unwrap_or_else(|e| panic!("connect: {e}"));
        let s = wheel.read(clock.now()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            s.error,
            axis_error::watchdog(fw),
            "the error is seen before enabling"
        );
        let (mut e, c) = engine_over(&cfg, None, wheel, a);
        e.start().unwrap_or_else(|e| panic!("start: {e}"));
        let mut l = Loop::new(e, c, clock);
        l.ticks(300);
        assert_eq!(
            l.e.state(),
            State::Active,
            "fw {}: {:?}",
            fw.name(),
            l.events
        );
        assert_eq!(l.e.wheel().bus().axis().axis_error(), 0);
        // a new error in closed loop is the drive's fault, with its code
        let k0 = l.e.tick_count();
        l.e.wheel_mut()
            .bus_mut()
            .axis_mut()
            .set_axis_error(axis_error::estop(fw));
        l.ticks(200);
        let ev = *faulted(&l, k0);
        assert_eq!(
            ev.reason,
            Reason::DriveFault {
                side: Side::SteeringWheel,
                code: axis_error::estop(fw)
            },
            "{:?}",
            l.events
        );
    }
}

/// The rest of docs/can.md's fault table, each through the engine:
/// implausible values, a 0.5 heartbeat's subsystem flag, a silent Iq
/// stream, the interface going down; and a flood of frames only cut the
/// drain, counted.
#[test]
fn implausible_values_silent_streams_and_a_down_interface_are_faults() {
    use sbw_hil::backend::can::{CAN_FAULT_IMPLAUSIBLE, CAN_FAULT_STREAM, CAN_FAULT_SUBSYSTEM};
    let fw = FirmwareGen::V05;
    let enc = arbitration_id(NODE, cmd::GET_ENCODER_ESTIMATES);
    // 1000 turns/s at the motor: 2094 rad/s at the output (gear 3), above
    // max_velocity_rad_s (200)
    let mut fast = [0u8; 8];
    fast[4..].copy_from_slice(&1000f32.to_le_bytes());
    // 100 V, above bus_voltage_range_v (8-60)
    let mut volts = [0u8; 8];
    volts[..4].copy_from_slice(&100f32.to_le_bytes());
    // axis error 0, closed loop, the motor-error flag set
    let hb = [0, 0, 0, 0, 8, 1, 0, 0];
    let cases = [
        (
            "implausible velocity",
            data(enc, &fast),
            CAN_FAULT_IMPLAUSIBLE,
        ),
        (
            "implausible bus voltage",
            data(arbitration_id(NODE, cmd::GET_BUS_VOLTAGE_CURRENT), &volts),
            CAN_FAULT_IMPLAUSIBLE,
        ),
        (
            "0.5 subsystem flag",
            data(arbitration_id(NODE, cmd::HEARTBEAT), &hb),
            CAN_FAULT_SUBSYSTEM,
        ),
    ];
    for (what, kind, code) in cases {
        let (l, k0, ev) = inject_fault(fw, kind);
        assert_eq!(
            ev.reason,
            Reason::DriveFault {
                side: Side::SteeringWheel,
                code
            },
            "{what}"
        );
        assert_eq!(ev.tick, k0, "{what}");
        assert_wheel_off(&l);
    }
    // Iq silent while the encoder goes on: a fault within the stream's
    // limit, max(3 periods, heartbeat_timeout_ms = 300 ms), + 2 ticks
    let mut l = can_engine(fw);
    let k0 = l.e.tick_count();
    l.e.wheel_mut().bus_mut().axis_mut().faults.silence_iq = true;
    l.ticks(400);
    let ev = *faulted(&l, k0);
    assert_eq!(
        ev.reason,
        Reason::DriveFault {
            side: Side::SteeringWheel,
            code: CAN_FAULT_STREAM
        },
        "{:?}",
        l.events
    );
    assert!(
        ev.tick > k0 + 290 && ev.tick <= k0 + 302,
        "tick {} after {k0}",
        ev.tick
    );
    // the interface goes down: lost at once
    let mut l = can_engine(fw);
    let k0 = l.e.tick_count();
    l.e.wheel_mut().bus_mut().down = true;
    l.ticks(5);
    let ev = *faulted(&l, k0);
    assert_eq!(ev.reason, Reason::SteeringWheelLost);
    assert_eq!(ev.tick, k0);
    // a flood: more than MAX_DRAIN frames pending cuts the drain (counted),
    // ignored frames fault nothing
    let mut l = can_engine(fw);
    let junk = data(arbitration_id(NODE, 0x1F), &[0; 8]);
    let at = l.clock.now();
    let n = sbw_hil::backend::can::MAX_DRAIN as u32 * 3;
    l.e.wheel_mut().bus_mut().inject = Some((Rx { kind: junk, at }, n));
    l.ticks(10);
    let c = l.e.wheel().counters();
    assert!(c.drain_limited >= 2, "{c:?}");
    assert_eq!(c.rx_ignored, u64::from(n), "{c:?}");
    assert_eq!(l.e.state(), State::Active, "{:?}", l.events);
}

/// The emulated motor fails when its simulated drive does (a failed read
/// or write of the plant is never dropped): the axis reports the motor
/// failure in its heartbeat, the host faults on it, the failures are
/// counted.
#[test]
fn a_failed_plant_step_in_the_emulator_is_the_drives_fault() {
    let fw = FirmwareGen::V05;
    // the simulated drive is lost from 0.5 s of its loop time on: its
    // time starts at the emulator's first read of it, at the host's first
    // frame (connect, clock 0), and the host's tick k runs at (k + 1) ms,
    // so the emulator's read at 0.5 s is in tick 499's, after can_engine's
    // 300 ticks to Active
    let lost = plan("[[inject]]\nkind = 'lost'\ntarget = 'steering_wheel'\nat_s = 0.5");
    let mut l = can_engine_over(fw, None, |w| Injector::new(w, &lost, Target::SteeringWheel));
    let k0 = 499;
    l.ticks(k0 - l.e.tick_count());
    assert_eq!(l.e.state(), State::Active, "{:?}", l.events);
    assert_eq!(l.e.wheel().bus().axis().drive_errors, 0);
    l.ticks(1);
    assert!(
        l.e.wheel().bus().axis().drive_errors > 0,
        "the drive is lost in tick {k0}"
    );
    l.ticks(199);
    let ev = *faulted(&l, k0);
    assert_eq!(
        ev.reason,
        Reason::DriveFault {
            side: Side::SteeringWheel,
            code: axis_error::motor_failed(fw)
        },
        "{:?}",
        l.events
    );
    // within one heartbeat period (10 Hz) and the tick that reads it
    assert!(ev.tick <= k0 + 101, "tick {} after {k0}", ev.tick);
    assert!(l.e.wheel().bus().axis().drive_errors > 0);
}
