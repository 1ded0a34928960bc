//! The real-time path allocates nothing: a counting global allocator
//! watches this thread while the real loop code (`daemon::run_loop`, on the
//! simulated clock) runs thousands of ticks through every path: fade-in,
//! steady running, a stall with skipped ticks and an overrun escalation to a
//! fault, a backend loss, a clean stop with its ramp, and a NaN from a
//! sensor. Everything is built before counting starts.

use core::alloc::{GlobalAlloc, Layout};
use core::cell::Cell;
use core::sync::atomic::{AtomicU64, Ordering};
use sbw_hil::{
    backend::{SimAxle, SimWheel, SteeringWheelBackend},
    clock::SimClock,
    config::DaemonConfig,
    daemon::{run_loop, LoopStats, NoStop},
    engine::{Engine, State},
};
use std::alloc::System;

struct Counting;

thread_local! {
    static WATCH: Cell<bool> = const { Cell::new(false) };
}
static ALLOCS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if WATCH.with(|w| w.get()) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: same layout contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        if WATCH.with(|w| w.get()) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: p was allocated by System with l.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if WATCH.with(|w| w.get()) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn engine(
    wheel: Box<dyn SteeringWheelBackend>,
    cfg: &DaemonConfig,
    run_for: Option<f64>,
) -> Engine {
    let params = sbw_hil::load_preset(&cfg.preset).unwrap();
    let axle = SimAxle::new(&params, cfg.speed_kmh, cfg.mu, cfg.period_ms * 1e-3).unwrap();
    let (mut e, consumers) = Engine::new(cfg, &params, wheel, Box::new(axle), run_for).unwrap();
    // The consumers are dropped: the queues fill up and records are
    // dropped and counted, which is the RT side's path under a slow logger.
    drop(consumers);
    e.start().unwrap();
    e
}

/// Level 1 from the 3000th check, level 2 from the 3003rd.
struct Signals2(Cell<u32>);

impl sbw_hil::daemon::StopSource for Signals2 {
    fn level(&self) -> u32 {
        let n = self.0.get() + 1;
        self.0.set(n);
        match n {
            0..3000 => 0,
            3000..3003 => 1,
            _ => 2,
        }
    }
}

fn counted(e: Engine, clock: SimClock) -> (u64, Engine) {
    counted_with(e, clock, &NoStop)
}

fn counted_with(
    mut e: Engine,
    mut clock: SimClock,
    stop: &impl sbw_hil::daemon::StopSource,
) -> (u64, Engine) {
    let stats = Box::new(LoopStats::default());
    ALLOCS.store(0, Ordering::SeqCst);
    WATCH.with(|w| w.set(true));
    run_loop(&mut e, &mut clock, stop, &stats);
    WATCH.with(|w| w.set(false));
    (ALLOCS.load(Ordering::SeqCst), e)
}

#[test]
fn the_loop_allocates_nothing_on_any_path() {
    // the counter itself works: an allocation under watch is seen
    ALLOCS.store(0, Ordering::SeqCst);
    WATCH.with(|w| w.set(true));
    let probe = core::hint::black_box(Box::new([0u8; 64]));
    drop(probe);
    WATCH.with(|w| w.set(false));
    assert!(
        ALLOCS.load(Ordering::SeqCst) >= 2,
        "the counting allocator must count"
    );

    let cfg = DaemonConfig::builtin_default();
    let params = sbw_hil::load_preset(&cfg.preset).unwrap();
    let dt = cfg.period_ms * 1e-3;
    let wheel = |lose: Option<f64>| {
        let mut w =
            SimWheel::new(&params, cfg.driver.input.clone(), cfg.driver.arm, 2000, dt).unwrap();
        w.lose_after = lose;
        w
    };

    // 1. fade-in, 6 s of running, clean stop with ramp
    let (n, e) = counted(
        engine(Box::new(wheel(None)), &cfg, Some(6.0)),
        SimClock::new(),
    );
    assert_eq!(n, 0, "allocations in a clean run");
    assert_eq!(e.state(), State::Stopped);
    assert!(e.counters().ticks >= 6000);
    assert!(
        e.counters().telemetry_dropped > 0,
        "queue-full path exercised"
    );

    // 2. compute over budget every tick: overrun escalation, fault, ramp
    let mut clock = SimClock::new();
    clock.step_cost = 2_000_000; // 2 ms per now(): every tick over budget
    let (n, e) = counted(engine(Box::new(wheel(None)), &cfg, Some(6.0)), clock);
    assert_eq!(n, 0, "allocations in an overrun escalation");
    assert!(e.faulted() && e.counters().skipped > 0);

    // 3. the wheel backend is lost after 2 s
    let (n, e) = counted(
        engine(Box::new(wheel(Some(2.0))), &cfg, Some(6.0)),
        SimClock::new(),
    );
    assert_eq!(n, 0, "allocations on a backend loss");
    assert!(e.faulted());

    // 4. a NaN current at tick 3000: controller fault, ramp, stop
    let nan = sbw_tests::GlitchWheel {
        inner: wheel(None),
        at: 3000,
        n: 0,
        f: |s| s.current = f64::NAN,
    };
    let (n, e) = counted(engine(Box::new(nan), &cfg, Some(6.0)), SimClock::new());
    assert_eq!(n, 0, "allocations on a controller fault");
    assert!(e.faulted());

    // 5. one signal (clean stop with ramp), then a second (immediate stop)
    let (n, e) = counted_with(
        engine(Box::new(wheel(None)), &cfg, None),
        SimClock::new(),
        &Signals2(Cell::new(0)),
    );
    assert_eq!(n, 0, "allocations on the signal paths");
    assert_eq!(e.state(), State::Stopped);
    assert_eq!(
        e.exit_reason(),
        Some(sbw_hil::engine::Reason::StopRequested)
    );
}
