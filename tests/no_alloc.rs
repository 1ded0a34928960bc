//! The real-time path allocates nothing: a counting global allocator
//! watches this thread while the real loop code (`daemon::run_loop` around
//! `Engine::tick`, on the simulated clock) runs thousands of ticks through
//! every path: the enable handshake and its timeout, fade-in, steady
//! running, a stall with skipped deadlines (the controller sub-stepping
//! the gap, and restarting after a gap too long), overrun escalation to a
//! fault, late frames on either side, a lost wheel, a lost axle, drive
//! faults, a NaN and an angle jump from a sensor, one and two stop
//! requests, and a full telemetry queue (it is never drained while
//! counting). Every fault is injected by the daemon's own decorators
//! (`sbw_hil::inject`: the drives and the clock inside them, as in the
//! daemon), so their per-tick path is counted too. Everything is built
//! before counting starts. A second test
//! runs the loop with telemetry on, a live publisher thread and a
//! connected subscriber.

use sbw_control::controller::MAX_GAP_TICKS;
use sbw_hil::{
    backend::Drive,
    clock::{Clock, SimClock},
    config::DaemonConfig,
    daemon::{run_loop, LoopStats, NoStop, StopSource},
    engine::{Consumers, Engine, Reason, Side, State, TELEMETRY_CAPACITY},
};
use sbw_tests::alloc_count::{allocations, Counting};
use sbw_tests::{
    drives, engine_over, inject_clock, injected, plan, stall_at_tick, ScriptedStop, INJECTED_CODE,
};

#[global_allocator]
static A: Counting = Counting;

/// Runs the loop to its end under watch; the allocations seen. The
/// consumers stay alive and undrained: once the queue holds
/// `TELEMETRY_CAPACITY` records every further one is dropped and counted,
/// the RT side's path under a slow logger.
fn counted<W: Drive, A: Drive>(
    e: &mut Engine<W, A>,
    clock: &mut impl Clock,
    stop: &impl StopSource,
) -> u64 {
    let stats = Box::new(LoopStats::default());
    allocations(|| run_loop(e, clock, stop, &stats, &mut |_| {})).1
}

/// A run of `cfg` over the drives `w`, `a` for `run` s from its start:
/// no allocation, and it ends for `want` (`what` names the case).
fn allocation_free_until<W: Drive, A: Drive>(
    cfg: &DaemonConfig,
    run: f64,
    (w, a): (W, A),
    what: &str,
    want: Reason,
) -> Engine<W, A> {
    let (mut e, _c) = engine_over(cfg, Some(run), w, a);
    e.start().unwrap();
    assert_eq!(counted(&mut e, &mut SimClock::new(), &NoStop), 0, "{what}");
    assert_eq!(e.exit_reason(), Some(want), "{what}");
    e
}

/// The records of ticks `at..` still in the (full) queue, after counting.
fn record_at(c: &mut Consumers, tick: u64) -> sbw_hil::engine::TickRecord {
    loop {
        let r = c.telemetry.pop().expect("record still queued");
        if r.tick == tick {
            return r;
        }
    }
}

const P: u64 = 1_000_000;

#[test]
fn the_loop_allocates_nothing_on_any_path() {
    // the counter itself works: an allocation under watch is seen
    let ((), n) = allocations(|| drop(core::hint::black_box(Box::new([0u8; 64]))));
    assert!(n >= 2, "the counting allocator must count");

    let cfg = DaemonConfig::builtin_default();
    let run = 6.0;
    let long = (run / (cfg.period_ms * 1e-3)) as u64;
    assert!(long > TELEMETRY_CAPACITY as u64, "runs overflow the queue");
    // the daemon's composition: the drives inside the injector, with no
    // faults planned
    let plain = |run_for: Option<f64>| {
        let (w, a) = injected(&cfg, &sbw_hil::inject::Plan::default());
        let (mut e, c) = engine_over(&cfg, run_for, w, a);
        e.start().unwrap();
        (e, c)
    };

    // 1. handshake, fade-in, 6 s of running, clean stop with ramp, and the
    //    queue full from tick 4096 on
    let (mut e, _c) = plain(Some(run));
    assert_eq!(
        counted(&mut e, &mut SimClock::new(), &NoStop),
        0,
        "clean run"
    );
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    assert_eq!(e.state(), State::Stopped);
    assert!(e.counters().ticks >= long);
    assert!(
        e.counters().telemetry_dropped > 0,
        "queue-full path exercised"
    );

    // 1b. the same clean run with the rack_force law and the hand-torque
    //     observer on passenger-feel (brush tyre, relaxation, jacking
    //     torque, LuGre friction on the wheel, the rack and the EPS column)
    //     and wheel sync's road-torque feed-forward with its dead band at
    //     the preset's rack friction (18 Nm; the default); then the same
    //     without the feed-forward
    for feedforward in [true, false] {
        let mut feel = cfg.clone();
        feel.preset = "passenger-feel".to_string();
        feel.control.law = sbw_control::config::Law::RackForce;
        feel.control.wheel_sync.road_torque_feedforward = feedforward;
        allocation_free_until(
            &feel,
            run,
            injected(&feel, &sbw_hil::inject::Plan::default()),
            &format!(
                "clean run, rack_force law on passenger-feel, road-torque feed-forward {feedforward}"
            ),
            Reason::DurationElapsed,
        );
    }

    // 1c. the reference_model law on passenger-feel: the EPS column (RK4
    //     sub-steps, its LuGre friction as rendered) stepped inside the
    //     controller every tick
    let mut refm = cfg.clone();
    refm.preset = "passenger-feel".to_string();
    refm.control.law = sbw_control::config::Law::ReferenceModel;
    allocation_free_until(
        &refm,
        run,
        injected(&refm, &sbw_hil::inject::Plan::default()),
        "clean run, reference_model law on passenger-feel",
        Reason::DurationElapsed,
    );

    // 2. compute over budget every tick (0.5 ms per clock read: latency
    //    plus compute 1 ms > 0.9 ms): overrun escalation, fault, ramp; and
    //    a 19.5 ms stall, 19 skipped deadlines escalating at once; and 2 ms
    //    per read (every tick late: escalation again)
    let (mut e, _c) = plain(Some(run));
    let mut clock = SimClock::new();
    clock.step_cost = 500_000;
    assert_eq!(
        counted(&mut e, &mut clock, &NoStop),
        0,
        "overrun escalation"
    );
    assert_eq!(e.exit_reason(), Some(Reason::OverrunEscalation));
    assert_eq!(e.state(), State::Stopped);
    let (mut e, _c) = plain(Some(run));
    let mut clock = stall_at_tick(1000, 19 * P + P / 2);
    assert_eq!(counted(&mut e, &mut clock, &NoStop), 0, "stall escalation");
    assert_eq!(e.exit_reason(), Some(Reason::OverrunEscalation));
    assert_eq!(e.counters().skipped, 19);
    assert_eq!(e.state(), State::Stopped);
    let (mut e, _c) = plain(Some(run));
    let mut clock = SimClock::new();
    clock.step_cost = 2_000_000;
    assert_eq!(counted(&mut e, &mut clock, &NoStop), 0, "stale every tick");
    assert_eq!(e.state(), State::Stopped);
    assert!(e.faulted());

    // 3. stalls: 2.5 ms and 9.5 ms (the plant moved on during the stall
    //    and the sample after it is fresh: the step sub-steps 3 and 10
    //    periods), and 25 ms with a wider overrun policy (beyond
    //    MAX_GAP_TICKS: the filters and the observer restart)
    for (stall, elapsed_at, elapsed) in [(2_500_000, 1000, 3), (9_500_000, 1000, 10)] {
        let (mut e, mut c) = plain(Some(run));
        let mut clock = stall_at_tick(1000, stall);
        assert_eq!(counted(&mut e, &mut clock, &NoStop), 0, "stall {stall} ns");
        assert!(!e.faulted());
        let r = record_at(&mut c, elapsed_at);
        assert!(r.stepped);
        assert_eq!(r.inputs.elapsed_ticks, elapsed);
    }
    let mut wide = cfg.clone();
    wide.health.lost_after_ticks = 100;
    wide.overrun.consecutive = 1000;
    wide.overrun.max_in_window = 1000;
    let (w, a) = drives(&wide);
    let (mut e, mut c) = engine_over(&wide, Some(run), w, a);
    e.start().unwrap();
    let mut clock = stall_at_tick(1000, 25_000_000);
    assert_eq!(
        counted(&mut e, &mut clock, &NoStop),
        0,
        "restart after a gap"
    );
    assert!(!e.faulted());
    let r = record_at(&mut c, 1000);
    assert!(r.inputs.elapsed_ticks > MAX_GAP_TICKS && r.outputs.restarted);

    // 4. late frames: five on the wheel (held command, no step), five on
    //    the axle (stepped as stale), from ticks 2000 and 3000; and, on
    //    the same run, a burst of 5 late wake-ups of 950 us at tick 4000
    //    (overruns under the escalation's limit)
    let faults = plan(
        "[[inject]]\nkind = 'freeze'\ntarget = 'steering_wheel'\nat_s = 2.0\nfor_s = 0.005\n\
         [[inject]]\nkind = 'freeze'\ntarget = 'front_axle'\nat_s = 3.0\nfor_s = 0.005\n\
         [[inject]]\nkind = 'overruns'\nat_s = 4.0\ncount = 5\nlate_us = 950",
    );
    let (w, a) = injected(&cfg, &faults);
    let (mut e, _c) = engine_over(&cfg, Some(run), w, a);
    e.start().unwrap();
    assert_eq!(
        counted(&mut e, &mut inject_clock(&faults), &NoStop),
        0,
        "late frames"
    );
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
    assert_eq!(e.counters().wheel_stale, 5);
    assert!(e.counters().axle_stale >= 5);
    assert_eq!(e.counters().overruns, 5);

    // 5. losses and drive faults, each its own safe state
    let cases = [
        (
            "kind = 'lost'\ntarget = 'steering_wheel'",
            Reason::SteeringWheelLost,
        ),
        (
            "kind = 'lost'\ntarget = 'front_axle'",
            Reason::FrontAxleLost,
        ),
        (
            "kind = 'drive_error'\ntarget = 'steering_wheel'\ncode = 2",
            Reason::DriveFault {
                side: Side::SteeringWheel,
                code: INJECTED_CODE,
            },
        ),
        (
            "kind = 'drive_error'\ntarget = 'front_axle'\ncode = 2",
            Reason::DriveFault {
                side: Side::FrontAxle,
                code: INJECTED_CODE,
            },
        ),
    ];
    for (fault, want) in cases {
        let drives = injected(&cfg, &plan(&format!("[[inject]]\n{fault}\nat_s = 2.0")));
        let e = allocation_free_until(&cfg, run, drives, &format!("{want:?}"), want);
        assert_eq!(e.state(), State::Stopped);
    }

    // 6. sensor glitches at tick 3000: a NaN current (controller fault),
    //    an angle jump; each ramps and stops
    let glitches = [
        (
            "kind = 'nan'\nsignal = 'current'",
            Reason::ControllerFault(sbw_control::Faults::NON_FINITE.0),
        ),
        (
            "kind = 'jump'\nsignal = 'position'\nby = 0.5",
            Reason::AngleJump,
        ),
    ];
    for (glitch, want) in glitches {
        let glitch = plan(&format!(
            "[[inject]]\n{glitch}\ntarget = 'steering_wheel'\nat_s = 3.0\nfor_s = 0.001"
        ));
        allocation_free_until(
            &cfg,
            run,
            injected(&cfg, &glitch),
            &format!("{want:?}"),
            want,
        );
    }

    // 7. the handshake never completes: enable timeout
    let mut slow = cfg.clone();
    slow.sim.front_axle.enable_ticks = 1001;
    allocation_free_until(
        &slow,
        run,
        drives(&slow),
        "enable timeout",
        Reason::EnableTimeout,
    );

    // 8. one stop request (clean stop with ramp); then one followed by a
    //    second three ticks later (immediate stop)
    for (now_at, last) in [
        (u64::MAX, Reason::RampComplete),
        (5003, Reason::ImmediateStop),
    ] {
        let (mut e, mut c) = plain(None);
        let stop = ScriptedStop::new(5000, now_at);
        assert_eq!(counted(&mut e, &mut SimClock::new(), &stop), 0, "{last:?}");
        assert_eq!(e.state(), State::Stopped);
        assert_eq!(e.exit_reason(), Some(Reason::StopRequested));
        let mut events = Vec::new();
        while let Ok(ev) = c.events.pop() {
            events.push(ev);
        }
        assert_eq!(events.last().map(|e| e.reason), Some(last));
    }
}

/// The CAN drive's tick path (drain, decode, health, enable sequence,
/// commands, the loss of the wheel) allocates nothing: the engine over an
/// `OdriveDrive` on the in-process emulated bus (the bus is fixed arrays
/// too), through the handshake, running, garbage frames on unconsumed
/// ids, and a silenced encoder to a lost wheel. The SocketCAN path is
/// counted the same way on a real kernel (`crates/sbw-cli/tests/vcan.rs`).
#[test]
fn the_can_drive_allocates_nothing_per_tick() {
    use sbw_hil::backend::can::{
        bus::{Rx, RxKind},
        emulator::{CascadeGains, EmulatedBus, OdriveAxis},
        CanDriveConfig, OdriveDrive,
    };
    use sbw_hil::daemon::UntilTick;
    let mut cfg = DaemonConfig::builtin_default();
    cfg.control.actuation = sbw_control::config::Actuation::Torque;
    let (w, a) = drives(&cfg);
    let can = CanDriveConfig {
        node_id: 1,
        ..CanDriveConfig::default()
    };
    let kt = sbw_tests::preset(&cfg.preset).steering_wheel.motor_constant;
    let axis = OdriveAxis::new(w, can.clone(), CascadeGains::default(), kt, P);
    let mut d = OdriveDrive::new(EmulatedBus::new(axis, P), can, "can wheel");
    let mut clock = SimClock::new();
    d.connect(&mut clock).unwrap();
    let (mut e, _c) = engine_over(&cfg, Some(10.0), d, a);
    e.start().unwrap();
    // 2 s of handshake and running
    let n = counted(
        &mut e,
        &mut clock,
        &UntilTick(core::cell::Cell::new(0), 2000),
    );
    assert_eq!(n, 0, "handshake and running");
    assert_eq!(e.state(), State::Active);
    // garbage on an id the drive does not consume
    let junk = sbw_cansimple::Frame::new(1 << 5 | 0x1E, &[1, 2, 3]).unwrap();
    e.wheel_mut().bus_mut().inject = Some((
        Rx {
            kind: RxKind::Data(junk),
            at: 0,
        },
        50,
    ));
    let n = counted(
        &mut e,
        &mut clock,
        &UntilTick(core::cell::Cell::new(0), 500),
    );
    assert_eq!(n, 0, "garbage frames");
    assert!(e.wheel().counters().rx_ignored >= 50);
    // the encoder goes silent: stale, then lost, stop
    e.wheel_mut().bus_mut().axis_mut().faults.silence_encoder = true;
    let n = counted(&mut e, &mut clock, &NoStop);
    assert_eq!(n, 0, "lost wheel");
    assert_eq!(e.exit_reason(), Some(Reason::SteeringWheelLost));
}

/// With telemetry on and a subscriber connected, the loop's thread still
/// allocates nothing: the engine only pushes into the publisher's queues,
/// and the publisher thread (`ipc::publish::StreamPublisher`, as
/// `daemon::run`'s `sbw-pub`) does every iceoryx2 call, the connection
/// update that maps the subscriber's memory included, on its own thread.
#[test]
fn the_loop_allocates_nothing_with_a_live_publisher_and_subscriber() {
    use core::sync::atomic::{AtomicBool, Ordering};
    use sbw_hil::ipc::{publish::StreamPublisher, subscribe::StreamSubscriber};
    use sbw_hil::telemetry::samples::Converter;
    let cfg = DaemonConfig::builtin_default();
    assert!(cfg.telemetry.enabled);
    let prefix = format!("sbw/test-{}-no-alloc", std::process::id());
    let (w, a) = drives(&cfg);
    let (mut e, mut c) = engine_over(&cfg, Some(3.0), w, a);
    let mut queues = c
        .publish
        .take()
        .expect("telemetry on: the publisher's queues");
    let sub = StreamSubscriber::open("sbw-test-sub", &prefix).expect("subscriber");
    let done = std::sync::Arc::new(AtomicBool::new(false));
    let done_pub = done.clone();
    let p = prefix.clone();
    let publisher = std::thread::spawn(move || {
        let mut p = StreamPublisher::open(
            "sbw-test-pub",
            &p,
            Converter::new(0.1, 80.0, sbw_control::Law::Paper),
            100,
        )
        .expect("publisher");
        loop {
            let finished = done_pub.load(Ordering::SeqCst);
            p.publish_batch(&mut queues, Default::default);
            if finished {
                break;
            }
            sbw_hil::clock::idle_ms(1);
        }
        p.counters.clone()
    });
    e.start().unwrap();
    // the loop on the simulated clock in slices of 200 ticks, so that the
    // publisher keeps up; the subscriber reads between slices
    let mut clock = SimClock::new();
    let mut total = 0;
    let mut got = 0;
    while e.state() != State::Stopped {
        let until = sbw_hil::daemon::UntilTick(core::cell::Cell::new(0), 200);
        total += counted(&mut e, &mut clock, &until);
        // let the publisher drain (this thread is not watched here)
        sbw_hil::clock::idle_ms(20);
        while sub.torque().is_some() {
            got += 1;
        }
    }
    done.store(true, Ordering::SeqCst);
    let counters = publisher.join().unwrap();
    assert_eq!(total, 0, "allocations on the loop's thread");
    assert!(counters.records >= 3000, "published: {counters:?}");
    assert_eq!(e.counters().publish_dropped, 0);
    assert!(got >= 1000, "the subscriber received {got}");
}

#[test]
fn a_live_tuning_swap_allocates_nothing() {
    use sbw_hil::tuning::{
        link::{design_link, Retune},
        Key, Tuner,
    };
    let cfg = DaemonConfig::builtin_default();
    let params = sbw_tests::preset(&cfg.preset);
    let dt = cfg.period_ms * 1e-3;
    let (w, a) = drives(&cfg);
    let (mut e, _c) = engine_over(&cfg, Some(3.0), w, a);
    let (mut outbox, inbox) = design_link();
    e.attach_tuning(inbox);
    e.start().unwrap();
    let mut clock = SimClock::new();
    let pause = |n| sbw_hil::daemon::UntilTick(core::cell::Cell::new(0), n);
    assert_eq!(counted(&mut e, &mut clock, &pause(1000)), 0, "running");
    // designed off the loop, before counting: the schedule table (LQR
    // re-run) and then the torque limit
    let tuner = Tuner::new(&params, e.controller().config(), dt);
    let mut v = Key::Schedule.get(tuner.current());
    v[1] += 0.1;
    v[4] -= 0.1;
    let first = tuner.prepare(Key::Schedule, &v, 0.0).unwrap();
    outbox
        .send(Retune {
            design: first.design,
            key: "schedule",
        })
        .unwrap();
    // the swap happens inside the counted ticks
    assert_eq!(counted(&mut e, &mut clock, &pause(500)), 0, "a swap");
    let applied = outbox.answer().expect("applied");
    assert_eq!(applied.tick, 1000);
    assert!(applied.result.is_ok());
    let second = tuner.prepare(Key::MaxTorque, &[10.0], 0.0).unwrap();
    outbox
        .send(Retune {
            design: second.design,
            key: "envelope.max_torque",
        })
        .unwrap();
    // a second swap, then the run to its end (stop, ramp)
    assert_eq!(
        counted(&mut e, &mut clock, &NoStop),
        0,
        "a second swap and the stop"
    );
    assert_eq!(outbox.answer().expect("applied").generation, 2);
    assert_eq!(e.design_generation(), 2);
    assert_eq!(e.exit_reason(), Some(Reason::DurationElapsed));
}
