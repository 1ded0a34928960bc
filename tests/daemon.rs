//! The daemon's engine and loop on the simulated clock: the backend
//! contract suite on every simulated drive (and that it catches broken
//! ones), the state machine and its reasons, fade-in and stop ramp, the
//! enable handshake and its timeout, overruns and stalls (no catch-up, the
//! controller told the real elapsed time), sample health (late frames,
//! lost drives, drive faults) with each side's safe state, a diverging
//! plant, determinism, replay of the records, torque delivery in torque
//! mode, scripted stop requests, and configuration errors.

use sbw_control::{
    config::Actuation, AxleStatus, Controller, ControllerState, Design, Faults, Inputs,
};
use sbw_hil::{
    backend::{
        contract::{check, ContractOptions, Violation},
        sim::{SimAxle, SimWheel, SIM_ERROR_PLANT},
        BackendError, Command, CommandKind, Drive, DriveSample, DriveState, Health,
    },
    clock::{Clock, Nanos, SimClock},
    config::DaemonConfig,
    daemon::{run_loop, run_simulated, LoopStats, NoStop},
    engine::{Engine, EngineError, EngineSettings, Event, Reason, Side, State, TickRecord},
    inject::{InjectClock, Injector, Plan, Target},
};
use sbw_tests::{
    config_with, design, drives, engine_over, inject_clock, injected, largest_current, plan,
    preset, run_recorded, stall_at_tick, started, Counted, Recorded, ScriptedStop, INJECTED_CODE,
    NO_TORQUE_RULES,
};
use std::path::Path;

/// The default configuration's period, ns (1 ms).
const P: Nanos = 1_000_000;

fn cfg() -> DaemonConfig {
    DaemonConfig::builtin_default()
}

fn path(evs: &[Event]) -> Vec<(State, State, Reason)> {
    evs.iter().map(|e| (e.from, e.to, e.reason)).collect()
}

fn event_to(evs: &[Event], to: State) -> &Event {
    evs.iter()
        .find(|e| e.to == to)
        .unwrap_or_else(|| panic!("no transition to {to:?} in {evs:?}"))
}

// ---------------------------------------------------------------------
// 1. The backend contract suite
// ---------------------------------------------------------------------

/// The suite's options for a simulated drive whose handshake takes
/// `enable_ticks` writes and whose "no current" bound is `no_current`.
fn contract_options(enable_ticks: u32, no_current: f64) -> ContractOptions {
    ContractOptions {
        period: P,
        no_current,
        test_torque: 1.0,
        test_voltage: 1.0,
        // the sample read before the handshake's last write still says
        // Starting; the one after it says ClosedLoop: enable_ticks + 1 reads
        max_enable_ticks: enable_ticks + 1,
        settle_ticks: 200,
    }
}

/// The capability sets a simulated drive can be configured with.
const CAPS: [(bool, bool); 3] = [(true, false), (false, true), (true, true)];

fn sim_wheel(cfg: &DaemonConfig, noise: bool, (torque, voltage): (bool, bool)) -> SimWheel {
    let mut c = cfg.clone();
    if !noise {
        c.sim.steering_wheel.sensors.current_noise_a = 0.0;
    }
    let mut w = drives(&c).0;
    w.torque_capable = torque;
    w.voltage_capable = voltage;
    w
}

fn sim_axle(cfg: &DaemonConfig, noise: bool, (torque, voltage): (bool, bool)) -> SimAxle {
    let mut c = cfg.clone();
    if !noise {
        c.sim.front_axle.sensors.current_noise_a = 0.0;
    }
    let mut a = drives(&c).1;
    a.torque_capable = torque;
    a.voltage_capable = voltage;
    a
}

/// Runs the suite on a simulated drive with its realistic sensors.
///
/// "No current" bound, derived: the simulated drive measures the true
/// current plus `sigma * n`, where `n` is a sum of four uniforms on [0, 1)
/// minus 2, times sqrt(3): |n| < 2 sqrt(3), so the noise is below
/// 2 sqrt(3) sigma.
/// The true current is not zero either when the emulated bridge is open:
/// the emulation drives it to zero by the end of each period assuming the
/// rate constant over the period, so a rate that changes leaves a residual
/// (see `torque_mode_delivers_the_commanded_torque_one_period_later`). The
/// suite's commands do not depend on what it measures, and the sensors do
/// not act on the plant, so the same drive without current noise follows
/// the same true trajectory: run the suite on that twin with a zero bound,
/// and every "no torque" violation it reports names the true residual at
/// that check. The bound for the noisy drive is their largest plus the
/// noise bound (times 1 + 1e-12 for the round-off of adding the noise).
fn contract_on<D: Drive>(what: &str, sigma: f64, enable_ticks: u32, make: impl Fn(bool) -> D) {
    let twin = check(|| make(false), &contract_options(enable_ticks, 0.0));
    let residual = match &twin {
        Ok(()) => 0.0,
        Err(found) => {
            for v in found {
                assert!(
                    NO_TORQUE_RULES.contains(&v.rule),
                    "{what}: the noise-free twin breaks {v:?}"
                );
            }
            largest_current(found)
        }
    };
    let no_current = (residual + 2.0 * 3f64.sqrt() * sigma) * (1.0 + 1e-12);
    if let Err(found) = check(|| make(true), &contract_options(enable_ticks, no_current)) {
        panic!("{what} (no current {no_current} A): {found:#?}");
    }
}

#[test]
fn every_simulated_drive_meets_the_contract_in_every_capability_set() {
    let cfg = cfg();
    for caps in CAPS {
        contract_on(
            &format!("sim wheel {caps:?}"),
            cfg.sim.steering_wheel.sensors.current_noise_a,
            cfg.sim.steering_wheel.enable_ticks,
            |noise| sim_wheel(&cfg, noise, caps),
        );
        contract_on(
            &format!("sim axle {caps:?}"),
            cfg.sim.front_axle.sensors.current_noise_a,
            cfg.sim.front_axle.enable_ticks,
            |noise| sim_axle(&cfg, noise, caps),
        );
    }
    // the daemon's drives are the simulated ones inside the injector: with
    // no faults planned it passes the contract too
    let none = Plan::default();
    contract_on(
        "injector over the sim wheel",
        cfg.sim.steering_wheel.sensors.current_noise_a,
        cfg.sim.steering_wheel.enable_ticks,
        |noise| {
            Injector::new(
                sim_wheel(&cfg, noise, (true, true)),
                &none,
                Target::SteeringWheel,
            )
        },
    );
    contract_on(
        "injector over the sim axle",
        cfg.sim.front_axle.sensors.current_noise_a,
        cfg.sim.front_axle.enable_ticks,
        |noise| {
            Injector::new(
                sim_axle(&cfg, noise, (true, true)),
                &none,
                Target::FrontAxle,
            )
        },
    );
    // a lost drive answers Err(Lost), never a stale sample passed off as
    // fresh. The loss counts from the first read (the injector's time
    // base, not the first write): lost 1 ms after it
    let lost = plan(
        "[[inject]]\nkind = 'lost'\ntarget = 'steering_wheel'\nat_s = 0.001\n\
         [[inject]]\nkind = 'lost'\ntarget = 'front_axle'\nat_s = 0.001",
    );
    let mut w = Injector::new(
        sim_wheel(&cfg, true, (true, true)),
        &lost,
        Target::SteeringWheel,
    );
    assert!(w.read(P).is_ok());
    assert_eq!(w.write(P, Command::Idle), Ok(()));
    assert_eq!(w.read(2 * P), Err(BackendError::Lost));
    assert_eq!(w.write(2 * P, Command::Idle), Err(BackendError::Lost));
    // a write before any read starts no time: the first read (2 ms) does
    let mut a = Injector::new(sim_axle(&cfg, true, (true, true)), &lost, Target::FrontAxle);
    assert_eq!(a.write(P, Command::Idle), Ok(()));
    assert!(a.read(2 * P).is_ok());
    assert_eq!(a.read(3 * P), Err(BackendError::Lost));
    assert_eq!(a.write(3 * P, Command::Idle), Err(BackendError::Lost));
}

fn kind_of(c: &Command) -> Option<CommandKind> {
    match c {
        Command::Idle => None,
        Command::Torque(_) => Some(CommandKind::Torque),
        Command::Voltage(_) => Some(CommandKind::Voltage),
        Command::Position { .. } => Some(CommandKind::Position),
    }
}

/// Broken: enables itself on the first command, so it produces torque
/// before anyone asked it to enter closed loop.
struct SelfEnabling<D> {
    inner: D,
    asked: bool,
}

/// Broken: acknowledges `disable` and keeps executing commands.
struct DeafToDisable<D>(D);

impl<D: Drive> Drive for SelfEnabling<D> {
    sbw_tests::forward_drive!(inner; capabilities, request_enable, disable, read);
    fn name(&self) -> &'static str {
        "self-enabling drive"
    }
    fn write(&mut self, now: Nanos, cmd: Command) -> Result<(), BackendError> {
        if let (false, Some(kind)) = (self.asked, kind_of(&cmd)) {
            self.asked = true;
            let _ = self.inner.request_enable(kind);
        }
        self.inner.write(now, cmd)
    }
}

impl<D: Drive> Drive for DeafToDisable<D> {
    sbw_tests::forward_drive!(0; capabilities, request_enable, read, write);
    fn name(&self) -> &'static str {
        "drive deaf to disable"
    }
    fn disable(&mut self) -> Result<(), BackendError> {
        Ok(())
    }
}

fn rules(r: Result<(), Vec<Violation>>) -> Vec<&'static str> {
    r.err().unwrap_or_default().iter().map(|v| v.rule).collect()
}

#[test]
fn the_contract_suite_catches_broken_drives() {
    let cfg = cfg();
    let caps = (true, true);
    // noise-free, with the bound the healthy twin needs (see `contract_on`):
    // the healthy drive passes with it, the broken ones do not
    let base = contract_options(cfg.sim.steering_wheel.enable_ticks, 0.0);
    let residual = match check(|| sim_wheel(&cfg, false, caps), &base) {
        Ok(()) => 0.0,
        Err(found) => largest_current(&found),
    };
    let o = ContractOptions {
        no_current: residual * (1.0 + 1e-12),
        ..base
    };
    assert_eq!(check(|| sim_wheel(&cfg, false, caps), &o), Ok(()));
    let eager = rules(check(
        || SelfEnabling {
            inner: sim_wheel(&cfg, false, caps),
            asked: false,
        },
        &o,
    ));
    assert!(eager.contains(&"no torque before enable"), "{eager:?}");
    let deaf = rules(check(|| DeafToDisable(sim_wheel(&cfg, false, caps)), &o));
    assert!(deaf.contains(&"no torque after disable"), "{deaf:?}");
    assert!(deaf.contains(&"disable leaves closed loop"), "{deaf:?}");
    // a drive that accepts nothing is refused outright
    let none = rules(check(|| sim_wheel(&cfg, false, (false, false)), &o));
    assert!(
        none.contains(&"a drive accepts at least one command kind"),
        "{none:?}"
    );
}

// ---------------------------------------------------------------------
// 2. State machine, fade-in, stop ramp, disabled drives
// ---------------------------------------------------------------------

/// Steps the envelope needs at most to ramp any torque to zero: it moves
/// by `max_torque / ramp_time * dt` per step and the torque is never above
/// `max_torque`, so ceil(ramp_time / dt) steps; plus one, because the
/// repeated subtraction of the step in floating point can leave a last
/// remainder a few ulps above the step (a ramp from full torque at
/// 120 km/h takes 201 steps of 0.075 Nm from 15 Nm).
fn ramp_ticks(cfg: &DaemonConfig) -> u64 {
    (cfg.control.envelope.ramp_time / (cfg.period_ms * 1e-3)).ceil() as u64 + 1
}

/// The torque ramps to zero from `from` on: never grows, ends at zero
/// within the envelope's ramp time.
fn assert_ramps_to_zero(cfg: &DaemonConfig, recs: &[TickRecord], from: u64) {
    let ramp: Vec<f64> = recs
        .iter()
        .filter(|r| r.tick >= from && r.stepped)
        .map(|r| r.outputs.motor_torque.abs())
        .collect();
    assert!(!ramp.is_empty());
    assert!(
        ramp.windows(2).all(|w| w[1] <= w[0]),
        "the torque grew in the ramp"
    );
    assert_eq!(*ramp.last().unwrap(), 0.0);
    assert_eq!(recs.last().unwrap().outputs.motor_torque, 0.0);
    assert!(
        ramp.len() as u64 <= ramp_ticks(cfg),
        "ramp of {} steps, the envelope allows {}",
        ramp.len(),
        ramp_ticks(cfg)
    );
}

#[test]
fn states_enabling_fade_in_and_stop_ramp() {
    // the wheel's handshake takes 5 writes, the axle's 3: Enabling lasts
    // for the slower one
    let mut cfg =
        config_with("[sim.steering_wheel]\nenable_ticks = 5\n[sim.front_axle]\nenable_ticks = 3");
    cfg.fade_in_s = 0.5;
    let (w, a) = drives(&cfg);
    let (mut e, mut c) = engine_over(&cfg, Some(3.0), Counted::new(w), Counted::new(a));
    assert_eq!(e.state(), State::Init);
    e.start().unwrap();
    let Recorded { records, events } = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(
        path(&events),
        vec![
            (State::Init, State::Enabling, Reason::EnableRequested),
            (State::Enabling, State::Active, Reason::Started),
            (State::Active, State::Stopping, Reason::DurationElapsed),
            (State::Stopping, State::Stopped, Reason::RampComplete),
        ]
    );
    assert!(!e.faulted());
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    // Enabling: exactly the handshake's 5 ticks, nothing stepped, only Idle
    let enable_ticks = 5;
    assert_eq!(events[0].tick, 0);
    assert_eq!(events[1].tick, enable_ticks);
    for r in &records[..enable_ticks as usize] {
        assert_eq!(r.state, State::Enabling as u8);
        assert!(!r.stepped);
        assert_eq!(r.wheel_command, Command::Idle);
        assert_eq!(r.axle_command, Some(Command::Idle));
    }
    // fade-in: the scale rises by 1 / (fade_in_s / dt) per active tick to 1
    // (the tick that sees both drives in closed loop goes Active and steps)
    let fade_ticks = cfg.fade_in_s / (cfg.period_ms * 1e-3);
    let stop = event_to(&events, State::Stopping).tick;
    let active: Vec<&TickRecord> = records
        .iter()
        .filter(|r| r.stepped && r.tick < stop)
        .collect();
    assert_eq!(active[0].tick, enable_ticks);
    assert_eq!(active[0].state_after, State::Active as u8);
    for (j, r) in active.iter().enumerate() {
        let want = ((j as f64 + 1.0) / fade_ticks).min(1.0);
        assert_eq!(r.inputs.torque_scale, want, "active tick {j}");
    }
    assert!(active[fade_ticks as usize - 2].inputs.torque_scale < 1.0);
    assert_eq!(active[fade_ticks as usize - 1].inputs.torque_scale, 1.0);
    // the duration counts ticks: the stop comes at tick 3.0 s / 1 ms
    assert_eq!(stop, 3000);
    assert!(records
        .iter()
        .filter(|r| r.tick >= stop)
        .all(|r| r.inputs.ramp_down));
    assert!(
        records[stop as usize - 1].outputs.motor_torque.abs() > 0.1,
        "there is torque to ramp"
    );
    assert_ramps_to_zero(&cfg, &records, stop);
    // both drives disabled once, nothing written after
    assert_stopped_and_disabled(&e);
}

fn assert_stopped_and_disabled<W: Drive + SimState, A: Drive + SimState>(
    e: &Engine<Counted<W>, Counted<A>>,
) {
    assert_eq!(e.state(), State::Stopped);
    for (side, d, n, after) in [
        (
            "wheel",
            e.wheel().inner.sim_state(),
            e.wheel().disables,
            e.wheel().writes_after_disable,
        ),
        (
            "axle",
            e.axle().inner.sim_state(),
            e.axle().disables,
            e.axle().writes_after_disable,
        ),
    ] {
        assert_ne!(d, DriveState::ClosedLoop, "{side} still in closed loop");
        assert_eq!(n, 1, "{side} disabled {n} times");
        assert_eq!(after, 0, "{side} written after its disable");
    }
}

/// The simulated drives' own state (what the drive does, not what it
/// reported last).
trait SimState {
    fn sim_state(&self) -> DriveState;
}

impl SimState for SimWheel {
    fn sim_state(&self) -> DriveState {
        self.drive_state()
    }
}

impl SimState for SimAxle {
    fn sim_state(&self) -> DriveState {
        self.drive_state()
    }
}

impl<D: SimState + Drive> SimState for Injector<D> {
    fn sim_state(&self) -> DriveState {
        self.inner().sim_state()
    }
}

#[test]
fn an_engine_not_started_moves_nothing() {
    let cfg = cfg();
    let (w, a) = drives(&cfg);
    let (mut e, mut c) = engine_over(&cfg, None, Counted::new(w), Counted::new(a));
    let mut clock = SimClock::new();
    let rec = run_recorded(
        &mut e,
        &mut c,
        &mut clock,
        &sbw_hil::daemon::UntilTick(Default::default(), 100),
    );
    assert_eq!(e.state(), State::Init);
    assert!(rec.records.is_empty() && rec.events.is_empty());
    assert_eq!(e.wheel().writes + e.axle().writes, 0);
    assert_eq!(e.wheel().enables + e.axle().enables, 0);
}

/// Every way a run can end, and the reason it must name.
struct StopCase {
    name: &'static str,
    run_for: Option<f64>,
    cfg: fn(&mut DaemonConfig),
    /// `[[inject]]` entries (loop time: 1.0 s is tick 1000).
    inject: &'static str,
    step_cost: Nanos,
    stop: (u64, u64),
    want: Reason,
}

type CaseEngine = Engine<Counted<Injector<SimWheel>>, Counted<Injector<SimAxle>>>;

fn run_case(k: &StopCase) -> (CaseEngine, Recorded) {
    let mut cfg = cfg();
    (k.cfg)(&mut cfg);
    let (w, a) = injected(&cfg, &plan(k.inject));
    let (mut e, mut c) = engine_over(&cfg, k.run_for, Counted::new(w), Counted::new(a));
    e.start().unwrap();
    let mut clock = SimClock::new();
    clock.step_cost = k.step_cost;
    let r = run_recorded(
        &mut e,
        &mut c,
        &mut clock,
        &ScriptedStop::new(k.stop.0, k.stop.1),
    );
    (e, r)
}

fn stop_cases() -> Vec<StopCase> {
    let base = StopCase {
        name: "",
        run_for: Some(2.0),
        cfg: |_| {},
        inject: "",
        step_cost: 0,
        stop: (u64::MAX, u64::MAX),
        want: Reason::DurationElapsed,
    };
    vec![
        StopCase {
            name: "duration elapsed",
            ..base
        },
        StopCase {
            name: "stop requested",
            run_for: None,
            stop: (1500, u64::MAX),
            want: Reason::StopRequested,
            ..base
        },
        StopCase {
            name: "immediate stop",
            run_for: None,
            stop: (1500, 1503),
            want: Reason::StopRequested,
            ..base
        },
        StopCase {
            name: "overrun escalation",
            // 0.5 ms per clock read: latency plus compute 1 ms > 0.9 ms
            step_cost: 500_000,
            want: Reason::OverrunEscalation,
            ..base
        },
        StopCase {
            name: "steering wheel lost",
            inject: "[[inject]]\nkind = 'lost'\ntarget = 'steering_wheel'\nat_s = 1.0",
            want: Reason::SteeringWheelLost,
            ..base
        },
        StopCase {
            name: "front axle lost",
            inject: "[[inject]]\nkind = 'lost'\ntarget = 'front_axle'\nat_s = 1.0",
            want: Reason::FrontAxleLost,
            ..base
        },
        StopCase {
            name: "steering-wheel drive fault",
            inject:
                "[[inject]]\nkind = 'drive_error'\ntarget = 'steering_wheel'\nat_s = 1.0\ncode = 2",
            want: Reason::DriveFault {
                side: Side::SteeringWheel,
                code: INJECTED_CODE,
            },
            ..base
        },
        StopCase {
            name: "front-axle drive fault",
            inject: "[[inject]]\nkind = 'drive_error'\ntarget = 'front_axle'\nat_s = 1.0\ncode = 2",
            want: Reason::DriveFault {
                side: Side::FrontAxle,
                code: INJECTED_CODE,
            },
            ..base
        },
        StopCase {
            name: "enable timeout",
            // the default timeout is 1 s: 1000 ticks
            cfg: |c| c.sim.front_axle.enable_ticks = 1001,
            want: Reason::EnableTimeout,
            ..base
        },
        StopCase {
            name: "controller fault (NaN current)",
            inject: "[[inject]]\nkind = 'nan'\ntarget = 'steering_wheel'\nat_s = 1.0\n\
                     for_s = 0.001\nsignal = 'current'",
            want: Reason::ControllerFault(Faults::NON_FINITE.0),
            ..base
        },
        StopCase {
            name: "angle jump",
            inject: "[[inject]]\nkind = 'jump'\ntarget = 'steering_wheel'\nat_s = 1.0\n\
                     for_s = 0.001\nsignal = 'position'\nby = 0.5",
            want: Reason::AngleJump,
            ..base
        },
    ]
}

#[test]
fn the_drives_are_disabled_after_every_kind_of_stop() {
    for k in stop_cases() {
        let (e, r) = run_case(&k);
        assert_eq!(e.exit_reason(), Some(k.want), "{}", k.name);
        assert_eq!(e.faulted(), k.want.is_fault(), "{}", k.name);
        assert_eq!(
            r.events.last().map(|v| v.to),
            Some(State::Stopped),
            "{}",
            k.name
        );
        assert_stopped_and_disabled(&e);
        // no tick after the stop
        let stopped = event_to(&r.events, State::Stopped).tick;
        assert!(r.records.iter().all(|x| x.tick <= stopped), "{}", k.name);
    }
}

// ---------------------------------------------------------------------
// 3. Enable timeout
// ---------------------------------------------------------------------

#[test]
fn a_handshake_slower_than_the_timeout_is_a_fault_and_no_torque_is_sent() {
    let base = config_with("[health]\nenable_timeout_s = 0.01");
    // the engine gives up after ceil(timeout / dt) ticks of Enabling; the
    // handshake needs `enable_ticks` writes, and the sample after the last
    // one reports closed loop: enable_ticks == timeout ticks just makes it
    let timeout = (base.health.enable_timeout_s / (base.period_ms * 1e-3)).ceil() as u64;
    assert_eq!(timeout, 10);
    for (enable_ticks, fails) in [(timeout, false), (timeout + 1, true)] {
        let mut cfg = base.clone();
        cfg.sim.front_axle.enable_ticks = enable_ticks as u32;
        let (w, a) = drives(&cfg);
        let (mut e, mut c) = engine_over(&cfg, Some(0.5), Counted::new(w), Counted::new(a));
        e.start().unwrap();
        let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
        if !fails {
            assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
            assert_eq!(r.events[1].reason, Reason::Started);
            assert_eq!(r.events[1].tick, enable_ticks);
            continue;
        }
        assert_eq!(
            path(&r.events),
            vec![
                (State::Init, State::Enabling, Reason::EnableRequested),
                (State::Enabling, State::Fault, Reason::EnableTimeout),
                (State::Fault, State::Stopped, Reason::RampComplete),
            ]
        );
        assert_eq!(r.events[1].tick, timeout);
        assert_eq!(e.exit_reason(), Some(Reason::EnableTimeout));
        assert!(e.faulted());
        // nothing but Idle ever reached either drive, and the controller
        // never stepped
        assert_eq!(e.wheel().non_idle_writes, 0);
        assert_eq!(e.axle().non_idle_writes, 0);
        assert!(r.records.iter().all(|r| !r.stepped));
        assert_eq!(r.records.len() as u64, timeout + 1);
        assert_stopped_and_disabled(&e);
    }
}

// ---------------------------------------------------------------------
// 4. Overruns and stalls on the simulated clock
// ---------------------------------------------------------------------

/// Every step is told the loop time since the previous step, in periods:
/// the number of deadlines between the two wake-ups (a wake-up at time t
/// takes the latest deadline due, floor(t / P) periods into the loop).
fn assert_elapsed_is_wake_gap(recs: &[TickRecord]) {
    let steps: Vec<&TickRecord> = recs.iter().filter(|r| r.stepped).collect();
    for w in steps.windows(2) {
        assert_eq!(
            w[1].inputs.elapsed_ticks as u64,
            w[1].wake_ns / P - w[0].wake_ns / P,
            "tick {}",
            w[1].tick
        );
    }
}

#[test]
fn a_stall_skips_deadlines_and_the_controller_is_told_the_real_elapsed_time() {
    // (stall, deadlines skipped): a stall of 2.5 periods wakes the loop
    // 2.5 ms late; deadlines due while it slept are skipped, never made up
    for (stall, skipped) in [(2_500_000, 2u64), (9_500_000, 9)] {
        let cfg = cfg();
        let at = 1000;
        let (mut e, mut c) = started(&cfg, Some(2.0));
        let mut clock = stall_at_tick(at, stall);
        let stats = LoopStats::default();
        let mut recs = Vec::new();
        run_loop(&mut e, &mut clock, &NoStop, &stats, &mut |_| {
            while let Ok(r) = c.telemetry.pop() {
                recs.push(r);
            }
        });
        assert!(!e.faulted(), "one stall of {stall} ns is not a fault");
        assert_eq!(e.counters().skipped, skipped);
        assert_eq!(
            e.counters().overruns,
            1 + skipped,
            "the late tick and every deadline it swallowed"
        );
        assert_eq!(stats.latency.summary().max_us, stall as f64 / 1e3);
        let late = &recs[at as usize];
        assert_eq!(late.timing.skipped, skipped);
        assert_eq!(late.timing.latency_ns, stall);
        // no catch-up: the next tick is on the next deadline still ahead,
        // and every tick after is one period after the one before
        let next = &recs[at as usize + 1];
        assert_eq!(next.wake_ns, (at + 2 + skipped) * P);
        assert!(recs[at as usize + 1..]
            .windows(2)
            .all(|w| w[1].wake_ns - w[0].wake_ns == P));
        assert_eq!(recs.iter().filter(|r| r.timing.skipped > 0).count(), 1);
        // the plant did not wait for the loop: the read after the wake-up
        // brings the simulated drives to the wake time (the last command
        // held), so the sample is fresh, at most half a period old, and the
        // step is told the whole gap, 1 + skipped periods
        assert_eq!(late.wheel_health, Health::Fresh);
        assert!(late.wake_ns - late.wheel.measured_at < P);
        assert!(late.stepped);
        assert_eq!(late.inputs.elapsed_ticks as u64, 1 + skipped);
        assert_elapsed_is_wake_gap(&recs);
        // sub-stepped, not restarted: the gap is within MAX_GAP_TICKS
        assert!(recs.iter().all(|r| !r.outputs.restarted));
    }
}

#[test]
fn a_gap_longer_than_max_gap_ticks_restarts_the_filters() {
    // 25 ms: over MAX_GAP_TICKS (20). The overrun policy is widened so
    // that the stall is not a fault (the lost-sample limit too, though the
    // simulated plant moves on during the stall and its sample after it is
    // fresh).
    let mut cfg = config_with("[health]\nlost_after_ticks = 100");
    cfg.overrun.consecutive = 1000;
    cfg.overrun.max_in_window = 1000;
    let (mut e, mut c) = started(&cfg, Some(2.0));
    let mut clock = stall_at_tick(1000, 25_000_000);
    let r = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
    assert!(!e.faulted(), "{:?}", e.exit_reason());
    let restarted: Vec<&TickRecord> = r.records.iter().filter(|r| r.outputs.restarted).collect();
    assert_eq!(restarted.len(), 1);
    assert!(restarted[0].inputs.elapsed_ticks > sbw_control::controller::MAX_GAP_TICKS);
    assert_elapsed_is_wake_gap(&r.records);
}

#[test]
fn overruns_escalate_on_consecutive_count() {
    // A stall of n + 0.5 periods counts 1 + n overruns in a row; the
    // policy faults at `consecutive` (20 by default).
    let cfg = cfg();
    let consecutive = cfg.overrun.consecutive as u64;
    for (skipped, fault) in [(consecutive - 2, false), (consecutive - 1, true)] {
        let (mut e, mut c) = started(&cfg, Some(2.0));
        let mut clock = stall_at_tick(1000, skipped * P + P / 2);
        let r = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
        assert_eq!(e.counters().overruns, 1 + skipped);
        if fault {
            assert_eq!(e.exit_reason(), Some(Reason::OverrunEscalation));
            let f = event_to(&r.events, State::Fault);
            assert_eq!(f.tick, 1000, "the late tick itself escalates");
            assert_ramps_to_zero(&cfg, &r.records, f.tick);
        } else {
            assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
        }
    }
    // compute over budget on every tick: each clock read costs 0.5 ms, so
    // from tick 1 on, latency 0.5 ms + the previous tick's compute 0.5 ms
    // = 1 ms > 0.9 ms (tick 0 has no previous compute): the 20th overrun
    // in a row is at tick 20
    let (mut e, mut c) = started(&cfg, Some(5.0));
    let mut clock = SimClock::new();
    clock.step_cost = 500_000;
    let r = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::OverrunEscalation));
    let f = event_to(&r.events, State::Fault);
    assert_eq!(f.tick, consecutive);
    assert_ramps_to_zero(&cfg, &r.records, f.tick);
}

/// The simulated clock, waking `late_us` late at every `every`-th sleep
/// of the loop (the `every`-th, the `2 every`-th, ...: the first is tick
/// `every - 1`'s, before any deadline is skipped), to the end of any test
/// run (`overruns`: at most 1e5 of them).
fn periodic(every: u64, late_us: f64) -> InjectClock<SimClock> {
    inject_clock(&plan(&format!(
        "[[inject]]\nkind = 'overruns'\nat_s = {:?}\ncount = 100000\nlate_us = {late_us:?}\nevery = {every}",
        (every - 1) as f64 * 1e-3
    )))
}

#[test]
fn overruns_spread_over_a_window_escalate_too() {
    // A 0.95 ms late wake-up is over the 0.9 ms budget without skipping a
    // deadline; the next wake-up is on time, so there are never two in a
    // row. One in 2 ticks is 500 per 1000-tick window, over
    // max_in_window = 100: the fault comes at the 101st. One in 20 is 50
    // per window: never.
    let cfg = cfg();
    let budget = (cfg.overrun.budget_us * 1e3) as u64;
    let max = cfg.overrun.max_in_window as usize;
    assert_eq!(cfg.overrun.window_ticks, 1000);
    for (every, fault) in [(2, true), (20, false)] {
        let (mut e, mut c) = started(&cfg, Some(3.0));
        let mut clock = periodic(every, 950.0);
        let r = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
        let over: Vec<u64> = r
            .records
            .iter()
            .filter(|r| r.timing.latency_ns + r.timing.compute_ns > budget)
            .map(|r| r.tick)
            .collect();
        assert!(r.records.iter().all(|r| r.timing.skipped == 0));
        if fault {
            assert_eq!(e.exit_reason(), Some(Reason::OverrunEscalation));
            assert_eq!(event_to(&r.events, State::Fault).tick, over[max]);
        } else {
            assert!(!e.faulted(), "{:?}", e.exit_reason());
            assert_eq!(e.counters().overruns, over.len() as u64);
            assert!(over.len() > max, "more than one window's worth in all");
        }
    }
}

// ---------------------------------------------------------------------
// 5. Health: late frames, lost drives, drive faults
// ---------------------------------------------------------------------

/// `[[inject]]` for late frames on `side`: its reads of ticks `from..from +
/// count` (one read a tick, loop time from tick 0's) return the previous
/// sample again, with its old timestamp (`freeze`).
fn late_frames(side: &str, from: u64, count: u64) -> String {
    format!(
        "[[inject]]\nkind = 'freeze'\ntarget = '{side}'\nat_s = {:?}\nfor_s = {:?}\n",
        from as f64 * 1e-3,
        count as f64 * 1e-3
    )
}

#[test]
fn late_steering_wheel_frames_hold_the_command_without_a_fault() {
    let cfg = cfg();
    let (from, count) = (1000u64, 5u64);
    let (w, a) = injected(&cfg, &plan(&late_frames("steering_wheel", from, count)));
    let (mut e, mut c) = engine_over(&cfg, Some(2.0), w, a);
    e.start().unwrap();
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    assert_eq!(e.counters().wheel_stale, count);
    let before = &r.records[from as usize - 1];
    assert!(before.stepped);
    for (j, rec) in r.records[from as usize..(from + count) as usize]
        .iter()
        .enumerate()
    {
        // one read (one tick) per period: the late frame is j + 1 old
        assert_eq!(rec.wheel_health, Health::Stale(j as u32 + 1));
        assert!(!rec.stepped, "the controller must not step on a late frame");
        assert_eq!(rec.wheel_command, before.wheel_command, "command held");
        assert_eq!(
            rec.axle_command,
            Some(Command::Voltage(before.outputs.front_axle_command))
        );
    }
    let after = &r.records[(from + count) as usize];
    assert!(after.stepped);
    assert_eq!(after.inputs.elapsed_ticks as u64, 1 + count);
    assert_elapsed_is_wake_gap(&r.records);
}

/// A drive whose every sample is new but `age` periods old (a bus that
/// always delivers three periods late).
struct AlwaysOld<D> {
    inner: D,
    age: Nanos,
}

impl<D: Drive> Drive for AlwaysOld<D> {
    sbw_tests::forward_drive!(inner; capabilities, request_enable, disable, write);
    fn name(&self) -> &'static str {
        "always-old drive"
    }
    fn read(&mut self, now: Nanos) -> Result<DriveSample, BackendError> {
        let mut s = self.inner.read(now)?;
        s.measured_at = now.saturating_sub(self.age);
        Ok(s)
    }
}

#[test]
fn samples_that_are_always_old_make_the_wheel_lost_not_stale_forever() {
    // every sample is new but 3 periods old (> stale_after_ticks = 2):
    // stale on every tick; after lost_after_ticks stale ticks in a row the
    // wheel is lost and the engine stops (it used to wait for ever)
    let cfg = cfg();
    let lost_after = cfg.health.lost_after_ticks as u64;
    assert!(cfg.health.stale_after_ticks < 3);
    let (w, a) = drives(&cfg);
    let w = AlwaysOld {
        inner: w,
        age: 3 * P,
    };
    let (mut e, mut c) = engine_over(&cfg, Some(2.0), w, a);
    e.start().unwrap();
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::SteeringWheelLost));
    let last = r.records.last().unwrap();
    assert_eq!(last.wheel_health, Health::Lost);
    // exactly lost_after stale ticks in a row, then lost (the first ticks
    // of the run have samples younger than 3 periods: time starts at 0)
    let stale = r
        .records
        .iter()
        .filter(|r| matches!(r.wheel_health, Health::Stale(_)))
        .count() as u64;
    assert_eq!(stale, lost_after, "{:?}", r.events);
    assert!(r.records.iter().all(|r| !r.stepped));
    assert_eq!(e.state(), State::Stopped);
}

#[test]
fn steering_wheel_frames_late_beyond_lost_after_ticks_are_a_lost_wheel() {
    // the n-th late frame is n periods old; lost means older than
    // lost_after_ticks
    let cfg = cfg();
    let lost_after = cfg.health.lost_after_ticks as u64;
    let from = 1000u64;
    for (count, lost) in [(lost_after, false), (lost_after + 1, true)] {
        let (w, a) = injected(&cfg, &plan(&late_frames("steering_wheel", from, count)));
        let (mut e, mut c) = engine_over(&cfg, Some(2.0), Counted::new(w), Counted::new(a));
        e.start().unwrap();
        let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
        if !lost {
            assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
            assert_eq!(e.counters().wheel_stale, count);
            continue;
        }
        assert_eq!(e.exit_reason(), Some(Reason::SteeringWheelLost));
        // no torque can be ramped through a lost wheel: disabled at once
        let last = r.records.last().unwrap();
        assert_eq!(last.tick, from + lost_after);
        assert_eq!(last.wheel_health, Health::Lost);
        assert_eq!(
            path(&r.events)[2..],
            [
                (State::Active, State::Fault, Reason::SteeringWheelLost),
                (State::Fault, State::Stopped, Reason::ImmediateStop),
            ]
        );
        assert_stopped_and_disabled(&e);
    }
}

#[test]
fn late_front_axle_frames_are_stepped_as_stale_without_a_fault() {
    let cfg = cfg();
    let (from, count) = (1000u64, 5u64);
    let (w, a) = injected(&cfg, &plan(&late_frames("front_axle", from, count)));
    let (mut e, mut c) = engine_over(&cfg, Some(2.0), w, a);
    e.start().unwrap();
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    for rec in &r.records[from as usize..(from + count) as usize] {
        assert!(matches!(rec.axle_health, Health::Stale(_)), "{rec:?}");
        assert!(rec.stepped, "the controller steps; its observer predicts");
        assert_eq!(rec.inputs.front_axle.status, AxleStatus::Stale);
        assert!(matches!(rec.axle_command, Some(Command::Voltage(_))));
    }
    let after = &r.records[(from + count) as usize];
    assert_eq!(after.axle_health, Health::Fresh);
    assert_eq!(after.inputs.front_axle.status, AxleStatus::Fresh);
    // frames late for longer than lost_after_ticks: a lost axle
    let long = 2 * cfg.health.lost_after_ticks as u64;
    let (w, a) = injected(&cfg, &plan(&late_frames("front_axle", from, long)));
    let (mut e, mut c) = engine_over(&cfg, Some(2.0), w, a);
    e.start().unwrap();
    run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::FrontAxleLost));
}

#[test]
fn a_lost_front_axle_is_disabled_once_never_written_and_the_torque_ramps() {
    let cfg = cfg();
    // the loss counts from the first read (tick 0): tick 1500
    let lost = plan("[[inject]]\nkind = 'lost'\ntarget = 'front_axle'\nat_s = 1.5");
    let (w, a) = injected(&cfg, &lost);
    let (mut e, mut c) = engine_over(&cfg, Some(4.0), Counted::new(w), Counted::new(a));
    e.start().unwrap();
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::FrontAxleLost));
    assert!(e.faulted());
    let lost_at = 1500usize;
    let f = event_to(&r.events, State::Fault);
    assert_eq!(f.tick, lost_at as u64);
    assert_eq!(f.reason, Reason::FrontAxleLost);
    // disabled once at the loss, never read or written again
    let ax = e.axle();
    assert_eq!(ax.disables, 1);
    assert_eq!(ax.writes_after_disable, 0);
    assert_eq!(ax.reads_after_disable, 0);
    assert_eq!(ax.writes, lost_at as u64);
    // the controller is told the axle is lost: the values it gets are the
    // last measured ones, marked Lost, never zeros passed off as new
    let last_good = r.records[lost_at - 1].axle;
    assert!(last_good.position != 0.0);
    for rec in &r.records[lost_at..] {
        assert_eq!(rec.axle_health, Health::Lost);
        assert_eq!(rec.axle_command, None);
        assert!(rec.stepped);
        assert_eq!(rec.inputs.front_axle.status, AxleStatus::Lost);
        assert_eq!(rec.inputs.front_axle.motor_angle, last_good.position);
        assert_eq!(rec.outputs.front_axle_command, 0.0);
        assert!(rec.inputs.ramp_down);
    }
    // the steering-wheel torque ramps to zero, then both stop
    assert_ramps_to_zero(&cfg, &r.records, lost_at as u64);
    assert_eq!(r.events.last().unwrap().reason, Reason::RampComplete);
    assert_stopped_and_disabled(&e);
}

#[test]
fn injected_drive_faults_name_the_side_and_the_code() {
    for side in [Side::SteeringWheel, Side::FrontAxle] {
        let cfg = cfg();
        let target = match side {
            Side::SteeringWheel => "steering_wheel",
            Side::FrontAxle => "front_axle",
        };
        // the drive reports its fault from its read at 1 s (tick 1000) on,
        // and the engine sees it in that tick's sample. (The simulated
        // drive's old hook faulted the drive at its write of tick 1000, so
        // the engine saw it one tick later, at 1001; the injector corrupts
        // the sample itself, so the reaction is measured from the tick the
        // fault appears.)
        let fault = plan(&format!(
            "[[inject]]\nkind = 'drive_error'\ntarget = '{target}'\nat_s = 1.0\ncode = {INJECTED_CODE}"
        ));
        let (w, a) = injected(&cfg, &fault);
        let (mut e, mut c) = engine_over(&cfg, Some(3.0), Counted::new(w), Counted::new(a));
        e.start().unwrap();
        let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
        let want = Reason::DriveFault {
            side,
            code: INJECTED_CODE,
        };
        assert_eq!(e.exit_reason(), Some(want));
        let f = event_to(&r.events, State::Fault);
        assert_eq!((f.tick, f.reason), (1000, want));
        let rec = &r.records[1000];
        let h = match side {
            Side::SteeringWheel => rec.wheel_health,
            Side::FrontAxle => rec.axle_health,
        };
        assert_eq!(h, Health::DriveFault(INJECTED_CODE));
        // the tick before was healthy on both sides
        let before = &r.records[999];
        assert_eq!(
            (before.wheel_health, before.axle_health),
            (Health::Fresh, Health::Fresh)
        );
        match side {
            // the wheel cannot ramp: stopped at once
            Side::SteeringWheel => {
                assert_eq!(r.records.len(), 1001);
                assert_eq!(r.events.last().unwrap().reason, Reason::ImmediateStop);
            }
            // the axle is dropped, the wheel ramps
            Side::FrontAxle => {
                assert_ramps_to_zero(&cfg, &r.records, 1000);
                assert!(r.records[1000..].iter().all(|r| r.axle_command.is_none()));
            }
        }
        assert_stopped_and_disabled(&e);
    }
}

#[test]
fn a_sensor_glitch_ramps_the_torque_to_zero_and_stops() {
    // one read's sample corrupted: tick 2500's (loop time 2.5 s)
    let cases = [
        (
            "kind = 'jump'\nsignal = 'position'\nby = 0.5",
            Reason::AngleJump,
        ),
        (
            "kind = 'nan'\nsignal = 'current'",
            Reason::ControllerFault(Faults::NON_FINITE.0),
        ),
        // beyond the wheel's travel, and a jump: the jump is seen first
        (
            "kind = 'out_of_range'\nsignal = 'position'\nvalue = 100.0",
            Reason::AngleJump,
        ),
    ];
    for (glitch, want) in cases {
        let cfg = cfg();
        let glitch = plan(&format!(
            "[[inject]]\n{glitch}\ntarget = 'steering_wheel'\nat_s = 2.5\nfor_s = 0.001"
        ));
        let (w, a) = injected(&cfg, &glitch);
        let (mut e, mut c) = engine_over(&cfg, Some(5.0), w, a);
        e.start().unwrap();
        let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
        assert_eq!(e.exit_reason(), Some(want));
        assert_eq!(event_to(&r.events, State::Fault).tick, 2500);
        assert_eq!(e.state(), State::Stopped);
        assert_ramps_to_zero(&cfg, &r.records, 2500);
        assert!(r.records.iter().all(|r| r.outputs.motor_torque.is_finite()));
        if want == Reason::AngleJump {
            // the jumped sample is not stepped on: the controller saw the
            // last good angle in the fault tick
            let (before, at) = (&r.records[2499], &r.records[2500]);
            assert_ne!(at.wheel.position, before.wheel.position);
            assert_eq!(at.inputs.steering_angle, before.inputs.steering_angle);
        }
    }
}

// ---------------------------------------------------------------------
// 6. A diverging plant
// ---------------------------------------------------------------------

/// The passenger car's actuators and sensors on the printed Table 3
/// vehicle, which oversteers (critical speed 57 km/h). Note: the
/// `paper-printed` preset itself does not diverge in the coupled plant at
/// any speed (its road wheels are so loosely linked that they align
/// freely: the coupled plant's eigenvalues all have negative real parts);
/// with the passenger axle holding the road wheels it does.
fn oversteering() -> sbw_model::Params {
    let mut p = preset("passenger");
    p.vehicle = preset("paper-printed").vehicle;
    p
}

fn max_real_eigenvalue(p: &sbw_model::Params, kmh: f64) -> f64 {
    let plant = sbw_model::plant::RoadWheelPlant::new(
        p.front_axle,
        p.vehicle,
        p.tire,
        sbw_model::plant::Operating {
            speed: sbw_model::kmh_to_ms(kmh),
            mu: 1.0,
        },
        1e-3,
    )
    .unwrap();
    plant
        .state_space()
        .eigenvalues()
        .unwrap()
        .iter()
        .fold(f64::NEG_INFINITY, |m, e| m.max(e.0))
}

#[test]
fn a_diverging_plant_is_a_fault_not_ignored() {
    let p = oversteering();
    assert!(max_real_eigenvalue(&preset("paper-printed"), 80.0) < 0.0);
    assert!(max_real_eigenvalue(&p, 120.0) > 0.5, "unstable at 120 km/h");
    let mut cfg = cfg();
    cfg.speed_kmh = 120.0;
    let dt = cfg.period_ms * 1e-3;
    let design = Design::new(&p, &cfg.control, dt).unwrap();
    let w = SimWheel::new(
        &p,
        cfg.driver.input.clone(),
        cfg.driver.arm,
        cfg.sim.steering_wheel.drive(),
        dt,
    )
    .unwrap();
    let a = SimAxle::new(&p, cfg.speed_kmh, cfg.mu, cfg.sim.front_axle.drive(), dt).unwrap();
    let (mut e, mut c) = Engine::new(design, EngineSettings::of(&cfg, Some(60.0)), w, a).unwrap();
    e.start().unwrap();
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    // The closed loop holds the road wheels while the car diverges; the
    // road's torque drives the axle motor past any physical current, and
    // the controller refuses it as out of range (before the plant's states
    // reach the simulator's bound): a fault, ramp, stop.
    assert_eq!(
        e.exit_reason(),
        Some(Reason::ControllerFault(Faults::OUT_OF_RANGE.0))
    );
    let f = event_to(&r.events, State::Fault).tick as usize;
    assert!(r.records[f].axle.current.abs() > cfg.control.max_current);
    assert_ramps_to_zero(&cfg, &r.records, f as u64);
    assert!(e.wheel().drive_state() != DriveState::ClosedLoop);
}

#[test]
fn a_plant_step_that_fails_is_a_drive_fault() {
    // The oversteering plant driven open loop at full voltage diverges
    // until a step fails: the drive faults with SIM_ERROR_PLANT.
    let p = oversteering();
    let cfg = cfg();
    let dt = cfg.period_ms * 1e-3;
    let mut drive = cfg.sim.front_axle.drive();
    drive.enable_ticks = 50;
    let axle = || SimAxle::new(&p, 120.0, 1.0, drive, dt).unwrap();
    let push = |a: &mut SimAxle, n: u64| {
        a.request_enable(CommandKind::Voltage).unwrap();
        for k in 0..n {
            let now = (k + 1) * P;
            let s = a.read(now).unwrap();
            if s.state == DriveState::Fault {
                return Some((k, s));
            }
            a.write(now, Command::Voltage(12.0)).unwrap();
        }
        None
    };
    let mut a = axle();
    let (fail, s) = push(&mut a, 200_000).expect("the plant diverges");
    assert_eq!(s.error, SIM_ERROR_PLANT);
    assert_eq!(
        sbw_hil::backend::health(&Ok(s), fail * P, P, 2, 20),
        Health::DriveFault(SIM_ERROR_PLANT)
    );
    // The same plant brought to a few ticks before that and handed to the
    // engine: the step fails while the drives enable, and the engine stops
    // on the front axle's drive fault with the plant's code.
    let mut a = axle();
    assert!(push(&mut a, fail - 5).is_none());
    a.disable().unwrap();
    let (w, _) = drives(&cfg);
    let mut settings = EngineSettings::of(&cfg, Some(1.0));
    settings.speed_kmh = 120.0;
    let design = Design::new(&p, &cfg.control, dt).unwrap();
    let (mut e, mut c) = Engine::new(design, settings, w, a).unwrap();
    e.start().unwrap();
    // the axle's own time went on to (fail - 5) periods: start the loop
    // there, so that its samples are not from the future
    let mut clock = SimClock::new();
    clock.sleep_until((fail - 5) * P);
    let r = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
    assert_eq!(
        e.exit_reason(),
        Some(Reason::DriveFault {
            side: Side::FrontAxle,
            code: SIM_ERROR_PLANT,
        })
    );
    let f = event_to(&r.events, State::Fault);
    assert_eq!(f.from, State::Enabling);
    let last = r.records.last().unwrap();
    assert_eq!(last.axle_health, Health::DriveFault(SIM_ERROR_PLANT));
    assert_eq!(last.axle_command, None, "a faulted axle is not written");
    assert_eq!(e.state(), State::Stopped);
    // nothing but Idle was ever sent, the controller never stepped
    assert!(r.records.iter().all(|r| !r.stepped));
    assert!(r.records.iter().all(|r| r.wheel_command == Command::Idle));
}

// ---------------------------------------------------------------------
// 7. Determinism
// ---------------------------------------------------------------------

/// A 2.5 ms stall at tick 1200, then three late frames on each side, the
/// wheel's at 1.5 s and the axle's at 1.7 s of loop time (ticks 1498 and
/// 1698: the stall's two skipped deadlines are loop time without a tick).
fn stall_and_late_frames() -> Plan {
    plan(&format!(
        "[[inject]]\nkind = 'stall'\nat_s = 1.2\nms = 2.5\n{}{}",
        late_frames("steering_wheel", 1500, 3),
        late_frames("front_axle", 1700, 3)
    ))
}

#[test]
fn same_config_same_records_to_the_bit() {
    // realistic sensors (seeded noise, encoders, delay), a stall and late
    // frames on both sides: every record of two runs is identical; Debug
    // of an f64 is its shortest round-trip form, so equal text is equal
    // bits (PartialEq alone would take -0.0 for 0.0)
    let go = || {
        let cfg = cfg();
        let faults = stall_and_late_frames();
        let (w, a) = injected(&cfg, &faults);
        let (mut e, mut c) = engine_over(&cfg, Some(3.0), w, a);
        e.start().unwrap();
        run_recorded(&mut e, &mut c, &mut inject_clock(&faults), &NoStop)
    };
    let (a, b) = (go(), go());
    assert!(a.records.len() > 3000);
    assert_eq!(a.records, b.records);
    assert_eq!(a.events, b.events);
    for (x, y) in a.records.iter().zip(&b.records) {
        assert_eq!(format!("{x:?}"), format!("{y:?}"), "tick {}", x.tick);
    }
    // and `sbw daemon --sim-clock`'s runner
    let r1 = run_simulated(&cfg(), 2.0, None).unwrap();
    let r2 = run_simulated(&cfg(), 2.0, None).unwrap();
    assert_eq!(format!("{r1:?}"), format!("{r2:?}"));
    assert_eq!(r1.reason, Some(Reason::DurationElapsed));
}

// ---------------------------------------------------------------------
// 8. Replay
// ---------------------------------------------------------------------

fn replay_each(design: &Design, recs: &[TickRecord]) -> usize {
    let mut n = 0;
    for r in recs.iter().filter(|r| r.stepped) {
        let out = Controller::from_parts(*design, r.before).step(&r.inputs);
        assert_eq!(out, r.outputs, "tick {}", r.tick);
        assert_eq!(
            format!("{out:?}"),
            format!("{:?}", r.outputs),
            "tick {}",
            r.tick
        );
        n += 1;
    }
    n
}

fn replay_sequence(design: &Design, recs: &[TickRecord]) {
    let steps: Vec<&TickRecord> = recs.iter().filter(|r| r.stepped).collect();
    assert_eq!(
        steps[0].before,
        ControllerState::new(design),
        "starts at rest"
    );
    let mut c = Controller::from_parts(*design, steps[0].before);
    for r in steps {
        assert_eq!(*c.state(), r.before, "tick {}", r.tick);
        assert_eq!(c.step(&r.inputs), r.outputs, "tick {}", r.tick);
    }
}

#[test]
fn replaying_the_records_reproduces_every_step_to_the_bit() {
    let cfg = cfg();
    let faults = stall_and_late_frames();
    let (w, a) = injected(&cfg, &faults);
    let (mut e, mut c) = engine_over(&cfg, Some(3.0), w, a);
    e.start().unwrap();
    let recs = run_recorded(&mut e, &mut c, &mut inject_clock(&faults), &NoStop).records;
    let design = *e.controller().design();
    // every path is in the records: sub-steps, a stale axle, the ramp
    let steps: Vec<&Inputs> = recs
        .iter()
        .filter(|r| r.stepped)
        .map(|r| &r.inputs)
        .collect();
    assert!(steps.iter().any(|i| i.elapsed_ticks > 1));
    assert!(steps
        .iter()
        .any(|i| i.front_axle.status == AxleStatus::Stale));
    assert!(steps.iter().any(|i| i.ramp_down));
    assert!(steps.iter().any(|i| i.torque_scale < 1.0));
    let n = replay_each(&design, &recs);
    assert_eq!(n as u64, e.counters().steps);
    replay_sequence(&design, &recs);
    // a design with other gains does not replay: every step whose feedback
    // torque was not zero comes out different (k_feel scales it)
    let mut changed = cfg.control;
    for cell in &mut changed.schedule.cells {
        cell.k_feel *= 0.9;
    }
    let other = Design::new(&preset(&cfg.preset), &changed, cfg.period_ms * 1e-3).unwrap();
    let mut differ = 0;
    let mut nonzero = 0;
    for r in recs.iter().filter(|r| r.stepped) {
        let out = Controller::from_parts(other, r.before).step(&r.inputs);
        if r.outputs.terms.tau_total != 0.0 {
            nonzero += 1;
            assert_ne!(
                out.terms.tau_total, r.outputs.terms.tau_total,
                "tick {}",
                r.tick
            );
        }
        if out != r.outputs {
            differ += 1;
        }
    }
    assert!(nonzero > 2000);
    assert!(differ >= nonzero);
    // the study runner's records replay the same way
    let params = preset("passenger");
    let mut sim = sbw_study::sim::Simulation::new(
        &params,
        &cfg.control,
        cfg.driver.input.clone(),
        sbw_study::sim::SimOptions::new(80.0, 1.0, 1e-3).ideal_sensors(),
    )
    .unwrap();
    let mut recs = Vec::new();
    sim.run_with(2000, |_, r| recs.push(*r)).unwrap();
    let design = *sim.engine().controller().design();
    assert!(replay_each(&design, &recs) > 1900);
    replay_sequence(&design, &recs);
}

// ---------------------------------------------------------------------
// 9. Torque delivery in torque mode
// ---------------------------------------------------------------------

#[test]
fn torque_mode_delivers_the_commanded_torque_one_period_later() {
    // An ODrive-style drive: we send torque, the drive closes its current
    // loop. The steering wheel's sensors are ideal so that the measured
    // current is the model's.
    let cfg = config_with(
        "[control]\nactuation = \"torque\"\n\
         [sim.steering_wheel]\nencoder_counts = 0\ncurrent_noise_a = 0.0",
    );
    assert_eq!(cfg.sim.steering_wheel.sensors.delay_ticks, 0);
    let (mut e, mut c) = started(&cfg, Some(3.0));
    let stats = LoopStats::default();
    let mut recs = Vec::new();
    let mut truth = Vec::new();
    run_loop(&mut e, &mut SimClock::new(), &NoStop, &stats, &mut |e| {
        while let Ok(r) = c.telemetry.pop() {
            recs.push(r);
        }
        truth.push(e.wheel().truth());
    });
    assert!(!e.faulted(), "{:?}", e.exit_reason());
    let m = preset(&cfg.preset).steering_wheel;
    let (k, l, r_, j, b) = (
        m.motor_constant,
        m.inductance,
        m.resistance,
        m.inertia,
        m.damping,
    );
    let t = cfg.period_ms * 1e-3;
    // The emulated drive (`voltage_for_current`) applies over the period
    // the voltage v = (i* - a i0) / c + k w0 that would bring the current
    // from i0 to i* = tau / k if the rate stayed at w0, with tau_e = L / R,
    // a = exp(-T / tau_e), c = (1 - a) / R: the exact solution of
    // L i' = -R i + v - k w(s) with w = w0. With the real rate
    // w(s) = w0 + d(s) the current at the end of the period is
    //     i(T) = i* - (k / L) int_0^T exp(-(T - s) / tau_e) d(s) ds.
    // The rate change d(s) = int_0^s alpha, alpha = (k i - b w + h) / J with
    // the driver's hand torque h held over the period. So
    //     |d(s)| <= s A,  A = sup |alpha| over the period, and
    //     |k i(T) - tau| <= (k^2 / L) A int_0^T exp(-(T - s) / tau_e) s ds
    //                     = (k^2 / L) A (T tau_e - tau_e^2 (1 - a)).
    // Within the period i moves monotonically from i0 towards i*, up to
    // the same deviation p(s) (|p| <= k c M, M = sup |d| <= T A), and w
    // moves by at most M: alpha stays between its values at the two ends
    // of the period, alpha0 and alpha1 (computed from the model's state
    // before and after), widened by 2 (k^2 c + b) M / J. Hence
    //     A <= max(|alpha0|, |alpha1|) / (1 - 2 (k^2 c + b) T / J).
    // The rate changes within the period are what the bound is made of;
    // the end-to-end rate change alone would not do: alpha can change sign
    // inside the period, and then d(s) exceeds |w1 - w0|. Round-off adds a
    // few ulps of the torques and currents involved (all below 100).
    let tau_e = l / r_;
    let a = libm::exp(-t / tau_e);
    let cc = (1.0 - a) / r_;
    let gain = k * k / l * (t * tau_e - tau_e * tau_e * (1.0 - a));
    let widen = 1.0 - 2.0 * (k * k * cc + b) * t / j;
    assert!(widen > 0.9);
    let roundoff = 1e3 * f64::EPSILON * 100.0;
    let hand_limit = sbw_model::motor::HAND_TORQUE_LIMIT;
    let alpha = |i: f64, w: f64, h: f64| (k * i - b * w + h.clamp(-hand_limit, hand_limit)) / j;
    let mut checked = 0;
    let mut peak = 0.0f64;
    let mut worst = 0.0f64;
    let mut ratio = 0.0f64;
    for n in 1..recs.len() - 1 {
        let (now, next) = (&recs[n], &recs[n + 1]);
        let Command::Torque(tau) = now.wheel_command else {
            assert!(now.state == State::Enabling as u8, "{now:?}");
            continue;
        };
        assert_eq!(now.outputs.steering_voltage, 0.0);
        let (s0, s1) = (truth[n - 1], truth[n]);
        // the current the drive measures is the model's (ideal sensor)
        assert_eq!(next.wheel.current, s1.current);
        let v = (tau / k - a * s0.current) / cc + k * s0.rate;
        assert!(v.abs() < m.voltage_limit, "the emulation saturated");
        let a_max = alpha(s0.current, s0.rate, s1.hand_torque)
            .abs()
            .max(alpha(s1.current, s1.rate, s1.hand_torque).abs());
        let bound = gain * a_max / widen + roundoff;
        let residual = (next.wheel.current * k - tau).abs();
        assert!(
            residual <= bound,
            "tick {}: delivered {} Nm for {tau} Nm, bound {bound}",
            now.tick,
            next.wheel.current * k
        );
        checked += 1;
        peak = peak.max(tau.abs());
        worst = worst.max(residual);
        ratio = ratio.max(residual / bound);
    }
    assert!(checked > 3000);
    assert!(peak > 0.5, "torque was commanded: peak {peak} Nm");
    assert!(worst > 0.0, "the rate does change within a period");
    // the bound is the mechanism, not a loose cap: somewhere the residual
    // comes within a factor of two of it
    assert!(ratio > 0.5, "residual at most {ratio} of the bound");
}

// ---------------------------------------------------------------------
// 10. Configuration errors
// ---------------------------------------------------------------------

#[test]
fn a_partial_control_section_keeps_the_defaults_of_the_keys_it_does_not_give() {
    // issue 13, item 9: docs/daemon.md says sections are optional; a
    // section may give any of its keys (an unknown one is still refused)
    let base = sbw_hil::config::DEFAULT_CONFIG;
    let from = "# [control.envelope]\n# max_torque = 15.0";
    assert!(base.contains(from), "the default's commented envelope");
    let text = base.replacen(from, "[control.envelope]\nslew_rate = 400.0", 1);
    let cfg = sbw_hil::config::DaemonConfig::parse(&text, "partial.toml", Path::new("."))
        .unwrap_or_else(|e| panic!("{e}"));
    let want = sbw_control::envelope::EnvelopeParams {
        slew_rate: 400.0,
        ..Default::default()
    };
    assert_eq!(cfg.control.envelope, want);
    let text = base.replacen(from, "[control.envelope]\nslew_rat = 400.0", 1);
    let e = sbw_hil::config::DaemonConfig::parse(&text, "partial.toml", Path::new("."))
        .unwrap_err()
        .to_string();
    assert!(e.contains("slew_rat") && e.contains("unknown field"), "{e}");
}

#[test]
fn configuration_errors_name_file_key_value_and_range() {
    let base = sbw_hil::config::DEFAULT_CONFIG;
    let edits: [(&str, &str, &[&str]); 9] = [
        ("speed_kmh = 80.0", "speed_kmh = 300.0", &["x.toml", "speed_kmh", "300", "120"]),
        (
            "heap_reserve_mib = 64",
            "heap_reserve_mib = 5000",
            &["rt.heap_reserve_mib", "5000", "[0, 1024]"],
        ),
        ("period_ms = 1.0", "period_ms = 0.0", &["period_ms", "0", "[0.1, 20]"]),
        ("priority = 80", "priority = 120", &["rt.priority", "120", "99"]),
        ("mu = 1.0", "mu = 1.0\nfriction = 2", &["friction"]),
        ("backend = \"sim\"", "backend = \"can\"", &["steering_wheel.can", "missing", "docs/can.md"]),
        ("budget_us = 900.0", "budget_us = nan", &["overrun.budget_us", "NaN"]),
        (
            "# [control.envelope]\n# max_torque = 15.0",
            "[control.envelope]\nmax_torque = -1.0\nspeed_limit = [[0.0, 8.0], [60.0, 12.0], [120.0, 15.0]]\nslew_rate = 500.0\nramp_time = 0.2",
            &["control.envelope.max_torque", "-1"],
        ),
        // the old key: encoder counts moved to [sim.steering_wheel]
        ("zeta = 0.9", "zeta = 0.9\nencoder_counts = 2000", &["encoder_counts", "driver"]),
    ];
    let appended: [(&str, &[&str]); 13] = [
        (
            // unfiltered, the feed-forward's loop was unstable
            "[control.wheel_sync]\nroad_torque_feedforward = true\nroad_torque_filter_s = 0.0",
            &["wheel_sync.road_torque_filter_s", "0", "[0.03, 1]"],
        ),
        (
            "[control.wheel_sync]\nroad_torque_feedforward = true\nroad_torque_deadband_nm = -5.0",
            &["wheel_sync.road_torque_deadband_nm", "-5", "[0, 200]"],
        ),
        (
            "[health]\nstale_after_ticks = 0",
            &["health.stale_after_ticks", "0", "[1, 1000]"],
        ),
        (
            "[health]\nstale_after_ticks = 5\nlost_after_ticks = 3",
            &["health.lost_after_ticks", "3", "[5, 10000]"],
        ),
        (
            "[health]\nenable_timeout_s = 0.0",
            &["health.enable_timeout_s", "0", "[0.001, 60]"],
        ),
        (
            "[health]\nstale_after = 3",
            &["stale_after", "stale_after_ticks"],
        ),
        (
            "[sim.steering_wheel]\nencoder_counts = 2000000000",
            &[
                "sim.steering_wheel.encoder_counts",
                "2000000000",
                "[360, 1073741824]",
            ],
        ),
        (
            "[sim.front_axle]\ncurrent_noise_a = -1.0",
            &["sim.front_axle.current_noise_a", "-1", "[0, 100]"],
        ),
        (
            // at most 0.45 of the 1 kHz sampling rate
            "[sim.front_axle]\nvelocity_bandwidth_hz = 1000.0",
            &["sim.front_axle.velocity_bandwidth_hz", "1000", "[0.1, 450]"],
        ),
        (
            "[sim.steering_wheel]\ndelay_ticks = 2",
            &["sim.steering_wheel.delay_ticks", "2", "[0, 1]"],
        ),
        (
            "[sim.front_axle]\nenable_ticks = 5000",
            &["sim.front_axle.enable_ticks", "5000", "[0, 1000]"],
        ),
        ("[sim.front_axle]\nencoder = 5", &["encoder"]),
        (
            // the observer told a different sample age than the sim gives
            "[sim.front_axle]\ndelay_ticks = 0",
            &[
                "control.observer.delay_ticks",
                "sim.front_axle.delay_ticks = 0",
            ],
        ),
    ];
    let mut texts: Vec<(String, &[&str])> = Vec::new();
    for (from, to, needles) in edits {
        let text = base.replacen(from, to, 1);
        assert_ne!(text, base, "fixture edit {from}");
        texts.push((text, needles));
    }
    for (extra, needles) in appended {
        texts.push((format!("{base}\n{extra}\n"), needles));
    }
    for (text, needles) in texts {
        let e = DaemonConfig::parse(&text, "x.toml", Path::new("."))
            .err()
            .unwrap_or_else(|| panic!("accepted {needles:?}"))
            .to_string();
        assert!(e.contains("x.toml"), "{e}");
        for n in needles {
            assert!(e.contains(n), "`{n}` missing in: {e}");
        }
    }
}

/// The default configuration with the virtual driver turning the wheel
/// by 90 deg in 0.2 s (a raised cosine: 707 deg/s at its steepest, over a
/// third of the plausible 2000 deg/s) and the steering wheel's encoder at
/// `counts` per turn, parsed and validated.
fn fast_turn(counts: u32) -> Result<DaemonConfig, sbw_hil::config::ConfigError> {
    let text = sbw_hil::config::DEFAULT_CONFIG.replacen(
        "input = { kind = \"sine\", amplitude_deg = 12.0, frequency_hz = 0.2, start_s = 0.5, fade_s = 2.0 }",
        "input = { kind = \"step\", amplitude_deg = 90.0, start_s = 0.7, rise_s = 0.2 }",
        1,
    );
    assert_ne!(text, sbw_hil::config::DEFAULT_CONFIG, "fixture edit");
    let text = format!("{text}\n[sim.steering_wheel]\nencoder_counts = {counts}\n");
    DaemonConfig::parse(&text, "x.toml", Path::new("."))
}

#[test]
fn the_coarsest_encoder_the_angle_jump_check_allows_runs_a_fast_turn_and_a_coarser_is_refused() {
    // the derivation (sensors::min_wheel_encoder_counts): one count at most
    // half of 2000 deg/s x 1 ms, so 360 counts per turn
    let min = sbw_hil::backend::sim::sensors::min_wheel_encoder_counts(2000.0, 1.0);
    assert_eq!(min, 360);
    assert_eq!(
        sbw_hil::backend::sim::sensors::min_wheel_encoder_counts(500.0, 0.1),
        14_400
    );
    for counts in [1, 3, 16, min - 1] {
        let e = fast_turn(counts).unwrap_err();
        assert_eq!(e.key, "sim.steering_wheel.encoder_counts", "{e}");
        assert!(e.message.contains("[360, 1073741824]"), "{e}");
    }
    let ideal = fast_turn(0).unwrap();
    let cfg = fast_turn(min).unwrap();
    let (mut e, mut c) = started(&cfg, Some(1.5));
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(
        e.exit_reason(),
        Some(Reason::DurationElapsed),
        "{:?}",
        r.events
    );
    // the wheel did turn, and its reading moved in whole counts
    let q = core::f64::consts::TAU / f64::from(min);
    let last = r.records.last().unwrap().inputs.steering_angle;
    assert!(
        (last.to_degrees() - 90.0).abs() < 5.0,
        "{}",
        last.to_degrees()
    );
    assert!(r.records.iter().all(|t| {
        let n = t.inputs.steering_angle / q;
        (n - n.round()).abs() < 1e-6
    }));
    let steepest = r
        .records
        .windows(2)
        .map(|w| (w[1].inputs.steering_angle - w[0].inputs.steering_angle).abs())
        .fold(0.0, f64::max);
    // one count at least (half of one, for the rounding of n q - m q)
    assert!(steepest >= 0.5 * q, "the reading never moved by a count");
    // the same turn read by a coarser encoder (validation bypassed): every
    // count is a jump, and the run ends in one
    let mut coarse = ideal;
    coarse.sim.steering_wheel.sensors.encoder_counts = 90;
    let (mut e, mut c) = started(&coarse, Some(1.5));
    run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::AngleJump));
}

#[test]
fn shipped_configs_check() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    for f in [
        "default.toml",
        "paper.toml",
        "wheel-sync-no-feedforward.toml",
    ] {
        DaemonConfig::load(&dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    // both axes on CAN, one bus each, within the budget
    let can = DaemonConfig::load(&dir.join("can.toml")).unwrap_or_else(|e| panic!("can.toml: {e}"));
    let loads = can.bus_loads();
    assert_eq!(loads.len(), 2, "{loads:?}");
    for (iface, load) in loads {
        assert!(load > 0.0 && load <= 0.7, "{iface}: {load}");
    }
}

/// Bad CAN settings name the key, the value and what is allowed; the bus
/// budget is checked against the worst-case frame lengths (two axes at
/// 1 kHz on one 1 Mbit/s bus: 2 x (95 + 135 + 135) bits per ms + the 10 Hz
/// messages = 73.5 %, above 70 %).
#[test]
fn can_configuration_errors_name_the_key() {
    let base =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/can.toml"))
            .unwrap();
    let cases: [(&str, &str, &[&str]); 11] = [
        // the steering-wheel drive's own clamp is a hand-wheel's: 20 Nm
        (
            "torque_limit_nm = 10.0 ",
            "torque_limit_nm = 25.0 ",
            &["steering_wheel.can.torque_limit_nm", "25", "[0.01, 20]"],
        ),
        // position mode without telling the observer who closes the loop
        (
            "mode = \"torque\"              # torque (torque-mode wheel sync)",
            "mode = \"position\" #",
            &["control.observer.drive_loop", "false", "expected true"],
        ),
        // held 60 ms when stale, the drives' watchdogs expire after 50
        (
            "lost_after_ticks = 20 ",
            "lost_after_ticks = 60 ",
            &[
                "steering_wheel.can.watchdog_timeout_ms",
                "60 ms",
                "lost_after_ticks 60",
            ],
        ),
        (
            "interface = \"can1\"",
            "interface = \"can0\"",
            &[
                "steering_wheel.can.max_bus_load",
                "73.5 %",
                "can0",
                "70.0 %",
            ],
        ),
        (
            "node_id = 1 ",
            "node_id = 64 ",
            &["steering_wheel.can.node_id", "64", "[0, 63]"],
        ),
        (
            "direction = 1 ",
            "direction = 2 ",
            &["steering_wheel.can.direction", "2", "1 or -1"],
        ),
        (
            "firmware = \"0.5\"",
            "firmware = \"0.7\"",
            &["firmware", "0.7"],
        ),
        (
            "mode = \"torque\"",
            "mode = \"position\"",
            &["steering_wheel.can.mode", "Position", "torque"],
        ),
        (
            "torques_rate_hz = 0.0",
            "torques_rate_hz = 100.0",
            &["steering_wheel.can.torques_rate_hz", "100", "0.6"],
        ),
        (
            "actuation = \"torque\"             #",
            "actuation = \"voltage\"             #",
            &["control.actuation", "Voltage", "torque"],
        ),
        (
            "watchdog_timeout_ms = 50.0",
            "watchdog_timeout_ms = 1.0",
            &["steering_wheel.can.watchdog_timeout_ms", "1", "[3, 500]"],
        ),
    ];
    for (from, to, needles) in cases {
        let text = base.replacen(from, to, 1);
        assert_ne!(text, base, "fixture edit {from}");
        let e = DaemonConfig::parse(&text, "can.toml", Path::new("."))
            .err()
            .unwrap_or_else(|| panic!("accepted {to}"))
            .to_string();
        for n in needles {
            assert!(e.contains(n), "`{n}` missing in: {e}");
        }
    }
}

#[test]
fn an_actuation_the_drive_does_not_accept_is_refused_naming_the_key() {
    // The simulated drives accept torque and voltage whatever the
    // configuration says, so this is not reachable from a config file:
    // turn a capability off on the drive itself.
    let mut cfg = cfg();
    cfg.control.front_axle_actuation = Actuation::Torque;
    let (w, mut a) = drives(&cfg);
    a.torque_capable = false;
    let err = match Engine::new(design(&cfg), EngineSettings::of(&cfg, None), w, a) {
        Err(e) => e,
        Ok(_) => panic!("accepted a torque command kind on a voltage-only axle"),
    };
    assert!(matches!(err, EngineError::Unsupported { .. }), "{err:?}");
    let msg = err.to_string();
    for n in [
        "control.front_axle_actuation",
        "\"torque\"",
        "sim axle",
        "accepts voltage",
    ] {
        assert!(msg.contains(n), "`{n}` missing in: {msg}");
    }
    let cfg = DaemonConfig::builtin_default();
    let (mut w, a) = drives(&cfg);
    w.voltage_capable = false;
    let msg = match Engine::new(design(&cfg), EngineSettings::of(&cfg, None), w, a) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("accepted a voltage command kind on a torque-only wheel"),
    };
    for n in [
        "control.actuation",
        "\"voltage\"",
        "sim wheel",
        "accepts torque",
    ] {
        assert!(msg.contains(n), "`{n}` missing in: {msg}");
    }
}

// ---------------------------------------------------------------------
// 11. Stop requests on the simulated clock
// ---------------------------------------------------------------------

#[test]
fn one_stop_request_ramps_a_second_one_stops_at_once() {
    let cfg = cfg();
    let go = |stop: ScriptedStop| {
        let (w, a) = drives(&cfg);
        let (mut e, mut c) = engine_over(&cfg, None, Counted::new(w), Counted::new(a));
        e.start().unwrap();
        let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &stop);
        (e, r)
    };
    // one request before tick 2000: ramp, then a clean stop
    let (e, r) = go(ScriptedStop::new(2000, u64::MAX));
    assert!(!e.faulted());
    assert_eq!(e.exit_reason(), Some(Reason::StopRequested));
    assert_eq!(
        path(&r.events)[2..],
        [
            (State::Active, State::Stopping, Reason::StopRequested),
            (State::Stopping, State::Stopped, Reason::RampComplete),
        ]
    );
    assert_eq!(r.events[2].tick, 2000);
    assert_ramps_to_zero(&cfg, &r.records, 2000);
    assert_stopped_and_disabled(&e);
    // a second request two ticks into the ramp: stopped before the next
    // tick, the torque not yet ramped out, the drives disabled
    let (e, r) = go(ScriptedStop::new(2000, 2002));
    assert_eq!(e.exit_reason(), Some(Reason::StopRequested));
    assert!(!e.faulted());
    assert_eq!(
        path(&r.events)[2..],
        [
            (State::Active, State::Stopping, Reason::StopRequested),
            (State::Stopping, State::Stopped, Reason::ImmediateStop),
        ]
    );
    let last = r.records.last().unwrap();
    assert_eq!(last.tick, 2001);
    assert!(last.outputs.envelope.ramping);
    assert!(
        last.outputs.motor_torque != 0.0,
        "the immediate stop came before the ramp ended"
    );
    assert_stopped_and_disabled(&e);
    // a request while the drives enable: nothing to ramp, stopped
    let (e, r) = go(ScriptedStop::new(1, u64::MAX));
    assert_eq!(
        path(&r.events),
        [
            (State::Init, State::Enabling, Reason::EnableRequested),
            (State::Enabling, State::Stopping, Reason::StopRequested),
            (State::Stopping, State::Stopped, Reason::RampComplete),
        ]
    );
    assert!(r.records.iter().all(|r| r.outputs.motor_torque == 0.0));
    assert_stopped_and_disabled(&e);
    // the request lands before the tick (the loop asks first): the engine
    // never reached Active, so it never stepped the controller and sent
    // only Idle
    assert_eq!(e.wheel().non_idle_writes + e.axle().non_idle_writes, 0);
    assert!(r.records.iter().all(|r| !r.stepped));
}

/// A clock whose wake-ups are late by a pseudo-random latency in
/// `[0, max)` every tick (a real machine's jitter), deterministic.
struct JitterClock {
    t: Nanos,
    max: Nanos,
    seed: u64,
}

impl Clock for JitterClock {
    fn now(&mut self) -> Nanos {
        self.t
    }
    fn sleep_until(&mut self, t: Nanos) {
        self.seed ^= self.seed << 13;
        self.seed ^= self.seed >> 7;
        self.seed ^= self.seed << 17;
        self.t = self.t.max(t) + self.seed % self.max;
    }
}

#[test]
fn wake_up_jitter_within_half_a_period_never_makes_a_late_frame() {
    // the simulated plants keep their own time: a tick that wakes earlier
    // in its period than the first one did must still find a new sample
    // (found on the real clock: 11-62 false late frames in 2 s)
    let mut cfg = cfg();
    cfg.overrun.budget_us = 1e6;
    let (mut e, mut c) = started(&cfg, Some(2.0));
    let mut clock = JitterClock {
        t: 0,
        max: P / 2,
        seed: 0x9e37_79b9_7f4a_7c15,
    };
    let r = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    assert!(r.records.len() > 1900);
    let stale: Vec<_> = r
        .records
        .iter()
        .filter(|x| x.wheel_health != Health::Fresh || x.axle_health != Health::Fresh)
        .map(|x| {
            (
                x.tick,
                x.wake_ns,
                x.wheel.measured_at,
                x.axle.measured_at,
                x.wheel_health,
                x.axle_health,
            )
        })
        .collect();
    assert_eq!(e.counters().wheel_stale, 0, "{stale:?}");
    assert_eq!(e.counters().axle_stale, 0, "{stale:?}");
    // and no sample is stamped after the read that returned it
    assert!(r.records.iter().all(|x| x.wheel.measured_at <= x.wake_ns));
}

/// A drive that refuses to enable.
struct Refusing<D>(D);

impl<D: Drive> Drive for Refusing<D> {
    sbw_tests::forward_drive!(0; capabilities, disable, read, write);
    fn name(&self) -> &'static str {
        "refusing drive"
    }
    fn request_enable(&mut self, _: CommandKind) -> Result<(), BackendError> {
        Err(BackendError::Refused)
    }
}

#[test]
fn a_wheel_that_refuses_to_enable_takes_the_axle_back() {
    let cfg = cfg();
    let (w, a) = drives(&cfg);
    let (mut e, _c) = engine_over(&cfg, Some(1.0), Refusing(w), Counted::new(a));
    let err = e.start().unwrap_err();
    assert!(matches!(
        err,
        EngineError::Enable {
            side: Side::SteeringWheel,
            error: BackendError::Refused
        }
    ));
    // the axle was asked first; it is disabled again, not left enabling
    assert_eq!(e.axle().enables, 1);
    assert_eq!(e.axle().disables, 1);
    assert_eq!(e.state(), State::Init);
}

#[test]
fn a_partial_sim_section_keeps_that_sides_own_defaults() {
    // the two sides' defaults differ (the front axle's encoder, its
    // one-period delay); a file that sets one key of a side keeps the rest
    // of that side's defaults, not the other side's
    let def = sbw_hil::config::SimConfig::default();
    let cfg = config_with(
        "[sim.front_axle]\nenable_ticks = 3\n[sim.steering_wheel]\ncurrent_noise_a = 0.2",
    );
    assert_eq!(cfg.sim.front_axle.enable_ticks, 3);
    assert_eq!(cfg.sim.front_axle.sensors, def.front_axle.sensors);
    assert_eq!(cfg.sim.steering_wheel.sensors.current_noise_a, 0.2);
    assert_eq!(
        cfg.sim.steering_wheel.sensors.encoder_counts,
        def.steering_wheel.sensors.encoder_counts
    );
    assert_ne!(def.front_axle.sensors, def.steering_wheel.sensors);
}

#[test]
fn a_design_swapped_in_between_ticks_runs_on_and_replays_with_its_generation() {
    // Run 1 s, swap in a design with other k_feel between two ticks, run
    // on: the torque stays within one slew step across the swap, the
    // records name the design they ran, and each generation's records
    // replay to the bit with that generation's design.
    let cfg = cfg();
    let (mut e, mut c) = started(&cfg, Some(2.0));
    let mut clock = SimClock::new();
    let stats = LoopStats::default();
    let mut recs = Vec::new();
    let collect = |c: &mut sbw_hil::engine::Consumers, recs: &mut Vec<TickRecord>| {
        while let Ok(r) = c.telemetry.pop() {
            recs.push(r);
        }
    };
    run_loop(
        &mut e,
        &mut clock,
        &sbw_hil::daemon::UntilTick(Default::default(), 1000),
        &stats,
        &mut |_| {},
    );
    collect(&mut c, &mut recs);
    let first = design(&cfg);
    let mut tuned = cfg.clone();
    for cell in &mut tuned.control.schedule.cells {
        cell.k_feel = 0.9;
    }
    let second = design(&tuned);
    let old = e.swap_design(second).unwrap();
    assert_eq!(old, first);
    assert_eq!(e.design_generation(), 1);
    run_loop(&mut e, &mut clock, &NoStop, &stats, &mut |_| {});
    collect(&mut c, &mut recs);
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    let at = recs.iter().position(|r| r.design_generation == 1).unwrap();
    assert_eq!(at, 1000);
    assert!(recs[..at].iter().all(|r| r.design_generation == 0));
    assert!(recs[at..].iter().all(|r| r.design_generation == 1));
    let slew = cfg.control.envelope.slew_rate * cfg.period_ms * 1e-3;
    let jump = (recs[at].outputs.motor_torque - recs[at - 1].outputs.motor_torque).abs();
    assert!(jump <= slew * (1.0 + 1e-12), "{jump} > {slew}");
    assert_eq!(recs[at + 10].outputs.terms.k_feel, 0.9);
    for r in recs.iter().filter(|r| r.stepped) {
        let d = if r.design_generation == 0 {
            first
        } else {
            second
        };
        assert_eq!(
            Controller::from_parts(d, r.before).step(&r.inputs),
            r.outputs,
            "tick {}",
            r.tick
        );
    }
    // a design of another period is refused and changes nothing
    let mut slow = cfg.clone();
    slow.period_ms = 2.0;
    assert!(e.swap_design(design(&slow)).is_err());
    assert_eq!(e.design_generation(), 1);
}

/// A known difference, kept checked: the default wheel-sync tuning (Bryson
/// 0.1 deg road-wheel error) is too stiff to ride out missed deadlines on
/// the real clock: a 3.5 ms stall every 50 ticks drives the torque-mode
/// front-axle command into its limit. A tuning of 1 deg (the vcan test's,
/// tests/can/vcan.toml) never saturates under the same stalls. If the
/// default stops saturating, the robustness changed: update docs/can.md
/// and this test.
#[test]
fn missed_deadlines_saturate_the_default_wheel_sync_and_not_a_softer_tuning() {
    for soft in [false, true] {
        let mut cfg = config_with(
            "[control]\nactuation = \"torque\"\nfront_axle_actuation = \"torque\"\n\
             [sim.steering_wheel]\ncurrent_noise_a = 0.0\n[sim.front_axle]\ncurrent_noise_a = 0.0\n",
        );
        cfg.overrun.budget_us = 1e6;
        cfg.overrun.consecutive = 1_000_000;
        cfg.overrun.window_ticks = 10_000_000;
        cfg.overrun.max_in_window = 10_000_000;
        cfg.driver.input = sbw_hil::backend::sim::driver::Profile::Sine {
            amplitude_deg: 45.0,
            frequency_hz: 0.5,
            start_s: 1.0,
            fade_s: 0.0,
        };
        if soft {
            cfg.control.wheel_sync.max_road_wheel_error_deg = 1.0;
            cfg.control.wheel_sync.max_integral_deg_s = 0.05;
        }
        let (mut e, mut c) = started(&cfg, Some(5.0));
        // a 3.5 ms stall every 50 sleeps (a loaded machine, the
        // software-emulated VM of the vcan test)
        let mut clock = periodic(50, 3500.0);
        let rec = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
        assert!(e.counters().skipped > 200, "{:?}", e.counters());
        let saturated = rec
            .records
            .iter()
            .filter(|r| r.stepped && r.outputs.wheel_sync_saturated)
            .count();
        if soft {
            assert_eq!(saturated, 0, "the 1 deg tuning saturated under stalls");
        } else {
            assert!(
                saturated > 0,
                "the default tuning no longer saturates under stalls: news (see the doc comment)"
            );
        }
    }
}

// ---------------------------------------------------------------------
// The end stop on the simulated wheel (issue 13, item 7)
// ---------------------------------------------------------------------

/// The default configuration at 40 km/h with the driver's input `input`.
fn at_40_with(input: sbw_hil::backend::sim::driver::Profile) -> DaemonConfig {
    let mut cfg = cfg();
    cfg.speed_kmh = 40.0;
    cfg.driver.input = input;
    cfg
}

#[test]
fn a_hand_torque_in_the_fade_in_ends_held_at_the_end_stop_as_after_it() {
    use sbw_hil::backend::sim::driver::Profile;
    // 10 Nm from 0.1 s (inside the 0.5 s fade-in, when the feel torque is
    // still small and the wheel runs into the stop) and from 1 s (after
    // it): 10 Nm is below max_torque (15 Nm), so the end stop, which
    // reaches max_torque at the lock, holds the wheel short of it in both
    let lock = cfg().control.max_wheel_angle_deg.to_radians();
    for start in [0.1, 1.0] {
        let cfg = at_40_with(Profile::HandTorque {
            points: vec![[0.0, 0.0], [start, 0.0], [start + 0.1, 10.0]],
        });
        assert!(cfg.fade_in_s > start || start >= 1.0);
        let (mut e, mut c) = started(&cfg, Some(6.0));
        let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
        assert_eq!(
            e.exit_reason(),
            Some(Reason::DurationElapsed),
            "10 Nm from {start} s: {:?}",
            path(&r.events)
        );
        // it reached the stop zone, and was held short of the lock for
        // the last second of the run
        let peak = r
            .records
            .iter()
            .map(|x| x.wheel.position.abs())
            .fold(0.0, f64::max);
        assert!(
            peak > lock - 15f64.to_radians(),
            "from {start} s: peak {peak} rad"
        );
        let last_s = r
            .records
            .iter()
            .filter(|x| x.stepped && x.tick >= 5000 && x.tick < 6000);
        for x in last_s {
            assert!(
                x.wheel.position.abs() < lock,
                "from {start} s, tick {}: {} rad",
                x.tick,
                x.wheel.position
            );
        }
    }
}

/// Runs the default engine over `cfg` for `secs` on the simulated clock,
/// asserts that it ends because its time elapsed (no fault), and returns
/// the run and the tick it began stopping.
fn run_to_the_end(cfg: &DaemonConfig, secs: f64) -> (Recorded, u64) {
    let (mut e, mut c) = started(cfg, Some(secs));
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(
        e.exit_reason(),
        Some(Reason::DurationElapsed),
        "{:?}",
        path(&r.events)
    );
    let stop = event_to(&r.events, State::Stopping).tick;
    (r, stop)
}

#[test]
fn a_wheel_pushed_past_the_lock_is_held_at_max_torque_not_let_go() {
    use sbw_hil::backend::sim::driver::Profile;
    // the driver's stiff arm turns the wheel 30 deg past the 450 deg lock
    // at 200 deg/s and holds it there: the controller pushes back with the
    // whole max_torque and never faults (it used to latch OUT_OF_RANGE at
    // the lock and ramp to zero: a limp wheel exactly when it is out of
    // range)
    let cfg = at_40_with(Profile::Ramp {
        rate_deg_s: 200.0,
        max_deg: 480.0,
        start_s: 0.6,
    });
    let lock = cfg.control.max_wheel_angle_deg.to_radians();
    let max = cfg.control.envelope.max_torque;
    let (r, stop) = run_to_the_end(&cfg, 4.5);
    let beyond: Vec<&TickRecord> = r
        .records
        .iter()
        .filter(|x| x.stepped && x.tick < stop && x.wheel.position > lock)
        .collect();
    // 30 deg at 200 deg/s, then held until 4.5 s: well over a second
    assert!(
        beyond.len() > 1000,
        "{} ticks beyond the lock",
        beyond.len()
    );
    for x in &beyond {
        assert!(x.outputs.faults.is_empty());
        assert!(x.outputs.motor_torque < 0.0, "tick {}: pushes back", x.tick);
    }
    // once the slew has reached it, the whole max_torque
    let slew_ticks =
        (max / (cfg.control.envelope.slew_rate * cfg.period_ms * 1e-3)).ceil() as usize;
    for x in &beyond[slew_ticks..] {
        assert_eq!(x.outputs.motor_torque, -max, "tick {}", x.tick);
    }
}

#[test]
fn an_overpowered_wheel_turning_past_the_lock_is_held_not_let_go() {
    use sbw_hil::backend::sim::driver::Profile;
    // issue 13, item 7's case: 30 Nm of hand torque, twice max_torque, at
    // 40 km/h, for 0.25 s, then the hand lets go. The wheel turns past the
    // lock faster than faults.max_wheel_rate_deg_s, smoothly: not a jump.
    // The controller never lets go: beyond the lock it pushes back, with
    // the whole max_torque once the slew has reached it.
    let cfg = at_40_with(Profile::HandTorque {
        points: vec![
            [0.0, 0.0],
            [1.0, 0.0],
            [1.01, 30.0],
            [1.25, 30.0],
            [1.26, 0.0],
        ],
    });
    let lock = cfg.control.max_wheel_angle_deg.to_radians();
    let max = cfg.control.envelope.max_torque;
    let (r, stop) = run_to_the_end(&cfg, 8.0);
    let active: Vec<&TickRecord> = r
        .records
        .iter()
        .filter(|x| x.stepped && x.tick < stop)
        .collect();
    // it was faster than the rate limit (the old check faulted at it)
    let fastest = active
        .windows(2)
        .map(|w| (w[1].wheel.position - w[0].wheel.position).abs() / (cfg.period_ms * 1e-3))
        .fold(0.0, f64::max);
    assert!(
        fastest > cfg.faults.max_wheel_rate_deg_s.to_radians(),
        "{fastest} rad/s"
    );
    let beyond: Vec<&&TickRecord> = active
        .iter()
        .filter(|x| x.wheel.position.abs() > lock)
        .collect();
    assert!(!beyond.is_empty(), "it went past the lock");
    for x in &beyond {
        assert!(x.outputs.faults.is_empty(), "tick {}", x.tick);
        assert!(
            x.outputs.motor_torque * x.wheel.position < 0.0,
            "tick {}: {} Nm at {} rad",
            x.tick,
            x.outputs.motor_torque,
            x.wheel.position
        );
    }
    let slew_ticks =
        (max / (cfg.control.envelope.slew_rate * cfg.period_ms * 1e-3)).ceil() as usize;
    let held = beyond
        .iter()
        .filter(|x| x.outputs.motor_torque.abs() == max)
        .count();
    assert!(
        held + slew_ticks >= beyond.len(),
        "{held} of {} ticks at max",
        beyond.len()
    );
}

#[test]
fn a_jump_of_the_reading_while_the_wheel_spins_fast_is_still_a_jump() {
    use sbw_hil::backend::sim::driver::Profile;
    // the overpowered turn above, and at 1.2 s (the wheel turning faster
    // than faults.max_wheel_rate_deg_s) one reading 0.5 rad off: that is
    // a sensor's jump, and the engine faults on it
    let cfg = at_40_with(Profile::HandTorque {
        points: vec![
            [0.0, 0.0],
            [1.0, 0.0],
            [1.01, 30.0],
            [1.25, 30.0],
            [1.26, 0.0],
        ],
    });
    let glitch = plan(
        "[[inject]]\nkind = 'jump'\nsignal = 'position'\nby = 0.5\n\
         target = 'steering_wheel'\nat_s = 1.2\nfor_s = 0.001",
    );
    let (w, a) = injected(&cfg, &glitch);
    let (mut e, mut c) = engine_over(&cfg, Some(3.0), w, a);
    e.start().unwrap();
    let r = run_recorded(&mut e, &mut c, &mut SimClock::new(), &NoStop);
    assert_eq!(
        e.exit_reason(),
        Some(Reason::AngleJump),
        "{:?}",
        path(&r.events)
    );
    let f = event_to(&r.events, State::Fault).tick as usize;
    assert_eq!(f, 1200);
    let rate = (r.records[f - 1].wheel.position - r.records[f - 2].wheel.position).abs()
        / (cfg.period_ms * 1e-3);
    assert!(
        rate > cfg.faults.max_wheel_rate_deg_s.to_radians(),
        "{rate} rad/s"
    );
}

#[test]
fn a_stall_while_the_axle_turns_fast_is_no_axle_jump() {
    use sbw_hil::backend::sim::driver::Profile;
    // the wheel ramps at 400 deg/s (the axle motor about 7 rad/s) and the
    // loop stalls for 15 ms: the axle moves 15 periods' worth between two
    // samples. That is motion over the samples' own time, not a jump (the
    // check once took the ticks between them for the time and faulted a
    // real-clock soak at its first long wake-up).
    let cfg = at_40_with(Profile::Ramp {
        rate_deg_s: 400.0,
        max_deg: 300.0,
        start_s: 0.6,
    });
    let (mut e, mut c) = started(&cfg, Some(2.0));
    let mut clock = sbw_tests::stall_at_tick(900, 15_000_000);
    let r = run_recorded(&mut e, &mut c, &mut clock, &NoStop);
    assert_eq!(
        e.exit_reason(),
        Some(Reason::DurationElapsed),
        "{:?}",
        path(&r.events)
    );
    assert!(
        e.counters().skipped >= 14,
        "the stall skipped {} deadlines",
        e.counters().skipped
    );
    // the axle did move more in that gap than the per-tick bound allows
    let (a, b) = r
        .records
        .windows(2)
        .map(|w| (w[0].axle.position, w[1].axle.position))
        .fold((0.0f64, 0.0f64), |m, (x, y)| {
            if (y - x).abs() > (m.1 - m.0).abs() {
                (x, y)
            } else {
                m
            }
        });
    let m = &preset("passenger").front_axle.motor;
    let per_tick = 2.0 * m.voltage_limit / m.motor_constant * cfg.period_ms * 1e-3;
    assert!(
        (b - a).abs() > per_tick,
        "largest axle step {} rad",
        (b - a).abs()
    );
}
