//! The daemon's loop and engine on the simulated clock: states and reasons,
//! fade-in, stop ramp, overrun policy (no catch-up), faults, determinism,
//! the backend contract, and configuration errors.

use sbw_hil::{
    backend::{
        BackendError, FrontAxleBackend, SimAxle, SimWheel, SteeringWheelBackend, WheelCommand,
        WheelSample,
    },
    clock::SimClock,
    config::DaemonConfig,
    daemon::{run_loop, LoopStats, NoStop, StopSource},
    engine::{Consumers, Engine, Reason, State, TelemetryRecord},
};
use std::path::Path;

fn cfg() -> DaemonConfig {
    DaemonConfig::builtin_default()
}

fn build(
    cfg: &DaemonConfig,
    wheel: Box<dyn SteeringWheelBackend>,
    run_for: Option<f64>,
) -> (Engine, Consumers) {
    let params = sbw_hil::load_preset(&cfg.preset).unwrap();
    let axle = SimAxle::new(&params, cfg.speed_kmh, cfg.mu, cfg.period_ms * 1e-3).unwrap();
    let (mut e, c) = Engine::new(cfg, &params, wheel, Box::new(axle), run_for).unwrap();
    e.start().unwrap();
    (e, c)
}

fn sim_wheel(cfg: &DaemonConfig) -> SimWheel {
    let params = sbw_hil::load_preset(&cfg.preset).unwrap();
    SimWheel::new(
        &params,
        cfg.driver.input.clone(),
        cfg.driver.arm,
        cfg.driver.encoder_counts,
        cfg.period_ms * 1e-3,
    )
    .unwrap()
}

/// Runs to the end, then drains the queues. The telemetry queue holds 4096
/// records: every run here is shorter, which the helper asserts (nothing
/// dropped), so `recs.last()` is the last tick.
fn run(
    mut e: Engine,
    mut c: Consumers,
    clock: &mut SimClock,
    stop: &dyn StopSource,
) -> (Engine, Vec<TelemetryRecord>, Vec<sbw_hil::engine::Event>) {
    struct Dyn<'a>(&'a dyn StopSource);
    impl StopSource for Dyn<'_> {
        fn level(&self) -> u32 {
            self.0.level()
        }
    }
    let mut recs = Vec::new();
    let mut evs = Vec::new();
    let stats = LoopStats::default();
    run_loop(&mut e, clock, &Dyn(stop), &stats);
    while let Ok(r) = c.telemetry.pop() {
        recs.push(r);
    }
    while let Ok(ev) = c.events.pop() {
        evs.push(ev);
    }
    assert_eq!(
        e.counters().telemetry_dropped,
        0,
        "run too long for the queue"
    );
    (e, recs, evs)
}

#[test]
fn states_fade_in_and_stop_ramp() {
    let mut cfg = cfg();
    cfg.fade_in_s = 0.5;
    let (e, c) = build(&cfg, Box::new(sim_wheel(&cfg)), Some(3.0));
    let (e, recs, evs) = run(e, c, &mut SimClock::new(), &NoStop);
    let path: Vec<(State, State, Reason)> = evs.iter().map(|e| (e.from, e.to, e.reason)).collect();
    assert_eq!(
        path,
        vec![
            (State::Init, State::Ready, Reason::BackendsEnabled),
            (State::Ready, State::Active, Reason::Started),
            (State::Active, State::Stopping, Reason::DurationElapsed),
            (State::Stopping, State::Stopped, Reason::RampComplete),
        ]
    );
    assert!(!e.faulted());
    // fade-in: the scale rises linearly to 1 over 0.5 s
    let scale_at = |tick: u64| recs.iter().find(|r| r.tick == tick).unwrap().torque_scale;
    assert!((scale_at(0) - 1.0 / 500.0).abs() < 1e-12);
    assert!((scale_at(249) - 0.5).abs() < 1e-12);
    assert_eq!(scale_at(499), 1.0);
    // the stop ramp ends at zero torque within the envelope's ramp time
    let stop_tick = evs[2].tick;
    let end_tick = evs[3].tick;
    let ramp_ticks = (cfg.control.envelope.ramp_time / (cfg.period_ms * 1e-3)).ceil() as u64;
    assert!(end_tick - stop_tick <= ramp_ticks + 1);
    assert_eq!(recs.last().unwrap().control.motor_torque, 0.0);
}

/// A simulated clock that stalls once, for `stall` ns, on the first
/// wake-up at or after `at` ns (as this machine's hypervisor does).
struct StallClock {
    inner: SimClock,
    at: u64,
    stall: u64,
    done: bool,
}

impl sbw_hil::clock::Clock for StallClock {
    fn now(&mut self) -> u64 {
        self.inner.now()
    }
    fn sleep_until(&mut self, t: u64) {
        if !self.done && t >= self.at {
            self.done = true;
            self.inner.stall_once = self.stall;
        }
        self.inner.sleep_until(t);
    }
}

#[test]
fn a_stall_is_counted_and_skipped_never_made_up() {
    // A 9.5 ms stall: the loop wakes late once, skips the 9 deadlines that
    // passed and resumes on the next one ahead; no burst of catch-up ticks.
    let cfg = cfg();
    let (mut e, mut c) = build(&cfg, Box::new(sim_wheel(&cfg)), Some(2.0));
    let mut clock = StallClock {
        inner: SimClock::new(),
        at: 1_000_000_000,
        stall: 9_500_000,
        done: false,
    };
    let stats = LoopStats::default();
    run_loop(&mut e, &mut clock, &NoStop, &stats);
    let mut recs = Vec::new();
    while let Ok(r) = c.telemetry.pop() {
        recs.push(r);
    }
    assert_eq!(e.counters().skipped, 9);
    assert_eq!(
        e.counters().overruns,
        10,
        "the late tick plus the 9 deadlines it swallowed"
    );
    assert!(!e.faulted(), "one 9.5 ms stall is not a fault");
    // one record carries the skip; every tick is one period of loop time
    // after the previous, so 9 fewer ticks ran than the wall time allows
    assert_eq!(recs.iter().filter(|r| r.timing.skipped == 9).count(), 1);
    let late = recs
        .iter()
        .find(|r| r.timing.latency_ns >= 9_000_000)
        .unwrap();
    assert!(late.timing.latency_ns <= 10_000_000);
    assert!(stats.latency.summary().max_us >= 9000.0);
}

#[test]
fn persistent_overruns_escalate_to_a_fault_and_ramp() {
    let cfg = cfg();
    let (e, c) = build(&cfg, Box::new(sim_wheel(&cfg)), Some(5.0));
    let mut clock = SimClock::new();
    clock.step_cost = 500_000; // 0.5 ms per now(): compute about 1 ms > 0.9 ms budget
    let (e, recs, evs) = run(e, c, &mut clock, &NoStop);
    assert!(e.faulted());
    assert_eq!(e.exit_reason(), Some(Reason::OverrunEscalation));
    assert!(evs.iter().any(|v| v.to == State::Fault));
    assert_eq!(recs.last().unwrap().control.motor_torque, 0.0);
}

use sbw_tests::GlitchWheel as Glitch;

#[test]
fn sensor_faults_ramp_the_torque_to_zero_and_stop() {
    type Case = (fn(&mut WheelSample), fn(Reason) -> bool);
    let cases: [Case; 3] = [
        (|s| s.angle += 0.5, |r| r == Reason::AngleJump),
        (
            |s| s.current = f64::NAN,
            |r| matches!(r, Reason::ControllerFault(_)),
        ),
        (
            |s| s.angle = 100.0,
            |r| matches!(r, Reason::AngleJump | Reason::ControllerFault(_)),
        ),
    ];
    for (glitch, want) in cases {
        let cfg = cfg();
        let w = Glitch {
            inner: sim_wheel(&cfg),
            at: 2500,
            n: 0,
            f: glitch,
        };
        let (e, c) = build(&cfg, Box::new(w), Some(5.0));
        let (e, recs, _) = run(e, c, &mut SimClock::new(), &NoStop);
        assert!(e.faulted(), "{:?}", e.exit_reason());
        assert!(want(e.exit_reason().unwrap()), "{:?}", e.exit_reason());
        assert_eq!(e.state(), State::Stopped);
        // the ramp: |torque| never grows after the fault, ends at zero
        let after: Vec<f64> = recs
            .iter()
            .filter(|r| r.tick >= 2500)
            .map(|r| r.control.motor_torque.abs())
            .collect();
        assert!(after.windows(2).all(|w| w[1] <= w[0] + 1e-15));
        assert_eq!(*after.last().unwrap(), 0.0);
        assert!(recs.iter().all(|r| r.control.motor_torque.is_finite()));
    }
}

#[test]
fn a_lost_steering_wheel_is_a_fault_and_stops_at_once() {
    // without a wheel there is no torque to ramp: the engine stops at once
    // (zero command, disable), the fault recorded
    let cfg = cfg();
    let mut w = sim_wheel(&cfg);
    w.lose_after = Some(1.0);
    let (e, c) = build(&cfg, Box::new(w), Some(5.0));
    let (e, recs, evs) = run(e, c, &mut SimClock::new(), &NoStop);
    assert!(e.faulted());
    assert_eq!(e.exit_reason(), Some(Reason::SteeringWheelLost));
    assert_eq!(evs.last().unwrap().to, State::Stopped);
    assert!(
        recs.last().unwrap().t < 1.0 + 1e-9,
        "no tick after the loss"
    );
}

#[test]
fn signals_clean_stop_and_immediate_stop() {
    struct After(core::cell::Cell<u32>, u32, u32);
    impl StopSource for After {
        fn level(&self) -> u32 {
            let n = self.0.get() + 1;
            self.0.set(n);
            if n >= self.2 {
                2
            } else if n >= self.1 {
                1
            } else {
                0
            }
        }
    }
    let cfg = cfg();
    // one signal at tick 2000: ramp, then stop cleanly
    let (e, c) = build(&cfg, Box::new(sim_wheel(&cfg)), None);
    let (e, recs, evs) = run(
        e,
        c,
        &mut SimClock::new(),
        &After(Default::default(), 2000, u32::MAX),
    );
    assert!(!e.faulted());
    assert_eq!(evs[2].reason, Reason::StopRequested);
    assert_eq!(evs.last().unwrap().reason, Reason::RampComplete);
    assert_eq!(recs.last().unwrap().control.motor_torque, 0.0);
    // a second signal two ticks later: stop at once, mid-ramp
    let (e, c) = build(&cfg, Box::new(sim_wheel(&cfg)), None);
    let (e, recs, evs) = run(
        e,
        c,
        &mut SimClock::new(),
        &After(Default::default(), 2000, 2002),
    );
    assert_eq!(e.state(), State::Stopped);
    assert_eq!(e.exit_reason(), Some(Reason::StopRequested));
    assert_eq!(evs.last().unwrap().reason, Reason::ImmediateStop);
    assert!(
        recs.last().unwrap().control.motor_torque != 0.0,
        "the immediate stop came before the ramp ended"
    );
}

#[test]
fn same_config_same_bits_on_the_simulated_clock() {
    let cfg = cfg();
    let go = || {
        let (e, c) = build(&cfg, Box::new(sim_wheel(&cfg)), Some(3.0));
        run(e, c, &mut SimClock::new(), &NoStop).1
    };
    let (a, b) = (go(), go());
    assert!(a.len() > 2900);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        let bits = |r: &TelemetryRecord| {
            [
                r.steering_angle.to_bits(),
                r.steering_current.to_bits(),
                r.control.motor_torque.to_bits(),
                r.control.steering_voltage.to_bits(),
                r.control.front_axle_voltage.to_bits(),
                r.control.terms.tau_total.to_bits(),
                r.front_axle[5].to_bits(),
            ]
        };
        assert_eq!(bits(x), bits(y), "tick {}", x.tick);
    }
}

/// The backend contract, run against every implementation.
fn wheel_contract(w: &mut dyn SteeringWheelBackend) {
    w.enable().unwrap();
    for _ in 0..200 {
        w.write(WheelCommand {
            torque: 1.0,
            voltage: 2.0,
        })
        .unwrap();
    }
    let on = w.read().unwrap();
    assert!(
        on.current.abs() > 1e-3,
        "enabled: the command drives current"
    );
    w.disable().unwrap();
    for _ in 0..200 {
        w.write(WheelCommand {
            torque: 1.0,
            voltage: 2.0,
        })
        .unwrap();
    }
    let off = w.read().unwrap();
    assert!(
        off.current.abs() < 1e-2 * on.current.abs(),
        "disabled: writes are ignored, no current"
    );
    assert!(off.angle.is_finite());
}

fn axle_contract(a: &mut dyn FrontAxleBackend) {
    a.enable().unwrap();
    for _ in 0..200 {
        a.write(1.0).unwrap();
    }
    let on = a.read().unwrap();
    assert!(on[2].abs() > 1e-3);
    a.disable().unwrap();
    for _ in 0..500 {
        a.write(1.0).unwrap();
    }
    let off = a.read().unwrap();
    assert!(off[2].abs() < 1e-2 * on[2].abs());
}

#[test]
fn every_backend_meets_the_contract() {
    let cfg = cfg();
    let params = sbw_hil::load_preset(&cfg.preset).unwrap();
    wheel_contract(&mut sim_wheel(&cfg));
    let mut torque_drive = sim_wheel(&cfg);
    torque_drive.torque_mode = true;
    wheel_contract(&mut torque_drive);
    let mut lost = sim_wheel(&cfg);
    lost.lose_after = Some(0.0);
    assert_eq!(lost.read(), Err(BackendError::Lost));
    axle_contract(&mut SimAxle::new(&params, 80.0, 1.0, 1e-3).unwrap());
}

#[test]
fn configuration_errors_name_file_key_value_and_range() {
    let base = sbw_hil::config::DEFAULT_CONFIG;
    let cases: [(&str, &str, &[&str]); 7] = [
        ("speed_kmh = 80.0", "speed_kmh = 300.0", &["x.toml", "speed_kmh", "300", "120"]),
        ("period_ms = 1.0", "period_ms = 0.0", &["period_ms", "0", "[0.1, 20]"]),
        ("priority = 80", "priority = 120", &["rt.priority", "120", "99"]),
        ("mu = 1.0", "mu = 1.0\nfriction = 2", &["friction"]),
        ("backend = \"sim\"", "backend = \"can\"", &["steering_wheel.backend", "can", "sim"]),
        ("budget_us = 900.0", "budget_us = nan", &["overrun.budget_us", "NaN"]),
        (
            "# [control.envelope]\n# max_torque = 15.0",
            "[control.envelope]\nmax_torque = -1.0\nspeed_limit = [[0.0, 8.0], [60.0, 12.0], [120.0, 15.0]]\nslew_rate = 500.0\nramp_time = 0.2",
            &["control.envelope.max_torque", "-1"],
        ),
    ];
    for (from, to, needles) in cases {
        let text = base.replacen(from, to, 1);
        assert_ne!(text, base, "fixture edit {from}");
        let e = DaemonConfig::parse(&text, "x.toml", Path::new("."))
            .err()
            .unwrap_or_else(|| panic!("accepted {to}"))
            .to_string();
        for n in needles {
            assert!(e.contains(n), "`{n}` missing in: {e}");
        }
    }
}

#[test]
fn shipped_configs_check() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    for f in ["default.toml", "paper.toml"] {
        DaemonConfig::load(&dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    // the CAN template is valid TOML but names a backend this build lacks
    let e = DaemonConfig::load(&dir.join("can.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("backend") && e.contains("CAN issue"), "{e}");
}

#[test]
fn torque_actuation_runs_through_the_daemon() {
    // An ODrive-style drive (torque commands): the same law, the torque is
    // delivered (k i follows the command) and the run ends cleanly.
    let mut cfg = cfg();
    cfg.control.actuation = sbw_control::config::Actuation::Torque;
    let (e, c) = sbw_hil::daemon::build_engine(&cfg, Some(3.0)).unwrap();
    let mut e = e;
    e.start().unwrap();
    let (e, recs, _) = run(e, c, &mut SimClock::new(), &NoStop);
    assert!(!e.faulted(), "{:?}", e.exit_reason());
    let k = sbw_hil::load_preset(&cfg.preset)
        .unwrap()
        .steering_wheel
        .motor_constant;
    // the current measured at tick n + 1 carries the torque commanded at n
    let mut worst = 0.0f64;
    let mut peak = 0.0f64;
    for w in recs.windows(2).skip(1000).take(1500) {
        let cmd = w[0].control.motor_torque;
        peak = peak.max(cmd.abs());
        worst = worst.max((w[1].steering_current * k - cmd).abs());
    }
    assert!(peak > 0.5, "torque was commanded");
    // The emulated drive is deadbeat with the back-EMF at the rate of the
    // period's start, so the wheel's acceleration within a period leaves a
    // small error; a real drive's current loop is specified to about 1 %.
    assert!(
        worst < 0.01 * peak,
        "delivered torque off by {worst} Nm of {peak}"
    );
    assert!(recs.iter().all(|r| r.control.steering_voltage == 0.0));
}

/// Shares a backend's enabled state with the test.
struct Watched<B> {
    inner: B,
    enabled: std::sync::Arc<core::sync::atomic::AtomicBool>,
}

impl<B: SteeringWheelBackend> SteeringWheelBackend for Watched<B> {
    fn enable(&mut self) -> Result<(), BackendError> {
        self.enabled
            .store(true, core::sync::atomic::Ordering::SeqCst);
        self.inner.enable()
    }
    fn disable(&mut self) -> Result<(), BackendError> {
        self.enabled
            .store(false, core::sync::atomic::Ordering::SeqCst);
        self.inner.disable()
    }
    fn read(&mut self) -> Result<WheelSample, BackendError> {
        self.inner.read()
    }
    fn write(&mut self, c: WheelCommand) -> Result<(), BackendError> {
        self.inner.write(c)
    }
}

#[test]
fn the_motor_is_disabled_after_every_kind_of_stop() {
    let cfg = cfg();
    for case in 0..3 {
        let flag = std::sync::Arc::new(core::sync::atomic::AtomicBool::new(false));
        let mut inner = sim_wheel(&cfg);
        if case == 2 {
            inner.lose_after = Some(1.0);
        }
        let w = Watched {
            inner,
            enabled: flag.clone(),
        };
        let (e, c) = build(&cfg, Box::new(w), Some(2.0));
        assert!(
            flag.load(core::sync::atomic::Ordering::SeqCst),
            "enabled at start"
        );
        let mut clock = SimClock::new();
        if case == 1 {
            clock.step_cost = 500_000; // overrun escalation
        }
        let (e, _, _) = run(e, c, &mut clock, &NoStop);
        assert_eq!(e.state(), State::Stopped);
        assert!(
            !flag.load(core::sync::atomic::Ordering::SeqCst),
            "case {case}: motor still enabled after {:?}",
            e.exit_reason()
        );
    }
}

#[test]
fn a_lost_front_axle_is_a_fault_and_the_torque_ramps_to_zero() {
    let cfg = cfg();
    let params = sbw_hil::load_preset(&cfg.preset).unwrap();
    let mut axle = SimAxle::new(&params, cfg.speed_kmh, cfg.mu, 1e-3).unwrap();
    axle.lose_after = Some(1.5);
    let (mut e, c) = Engine::new(
        &cfg,
        &params,
        Box::new(sim_wheel(&cfg)),
        Box::new(axle),
        Some(4.0),
    )
    .unwrap();
    e.start().unwrap();
    let (e, recs, _) = run(e, c, &mut SimClock::new(), &NoStop);
    assert!(e.faulted());
    assert_eq!(e.exit_reason(), Some(Reason::FrontAxleLost));
    assert_eq!(recs.last().unwrap().control.motor_torque, 0.0);
}

#[test]
fn overruns_spread_over_a_window_escalate_too() {
    // every other tick over budget: never `consecutive` in a row, but more
    // than `max_in_window` per window
    struct EveryOther {
        inner: SimClock,
        n: u64,
    }
    impl sbw_hil::clock::Clock for EveryOther {
        fn now(&mut self) -> u64 {
            self.n += 1;
            // the wake-up read of every second tick comes 0.95 ms late
            if self.n % 4 == 1 {
                self.inner.stall_once = 0;
                return self.inner.now() + 950_000;
            }
            self.inner.now()
        }
        fn sleep_until(&mut self, t: u64) {
            self.inner.sleep_until(t)
        }
    }
    let mut cfg = cfg();
    cfg.overrun.consecutive = 1_000_000;
    cfg.overrun.window_ticks = 1000;
    cfg.overrun.max_in_window = 100;
    let (mut e, mut c) = build(&cfg, Box::new(sim_wheel(&cfg)), Some(3.0));
    let mut clock = EveryOther {
        inner: SimClock::new(),
        n: 0,
    };
    let stats = LoopStats::default();
    run_loop(&mut e, &mut clock, &NoStop, &stats);
    while c.telemetry.pop().is_ok() {}
    assert!(e.faulted(), "{:?}", e.exit_reason());
    assert_eq!(e.exit_reason(), Some(Reason::OverrunEscalation));
    assert!(e.counters().overruns > 100 && e.counters().overruns < 400);
}
