//! Time is an input: one [`Clock`] trait, a real implementation on
//! `CLOCK_MONOTONIC` and a simulated one. This module is the only place that
//! reads the system clock or sleeps.

/// Nanoseconds on some monotonic timeline.
pub type Nanos = u64;

/// A monotonic clock that can sleep until an absolute deadline.
///
/// Contract: `now` never goes backwards; `sleep_until(t)` returns at or
/// after `t` (at once if `t` has passed) and never allocates.
pub trait Clock {
    /// The present time.
    fn now(&mut self) -> Nanos;
    /// Sleeps until the absolute time `t`.
    fn sleep_until(&mut self, t: Nanos);
}

/// `CLOCK_MONOTONIC` with absolute-deadline `clock_nanosleep`
/// (`TIMER_ABSTIME`), as cyclictest does.
#[derive(Debug, Default, Clone, Copy)]
pub struct RealClock;

impl Clock for RealClock {
    fn now(&mut self) -> Nanos {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }

    fn sleep_until(&mut self, t: Nanos) {
        let ts = libc::timespec {
            tv_sec: (t / 1_000_000_000) as libc::time_t,
            tv_nsec: (t % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
            let rc = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    core::ptr::null_mut(),
                )
            };
            // EINTR (a signal): sleep again to the same absolute deadline.
            if rc != libc::EINTR {
                break;
            }
        }
    }
}

/// A simulated clock: sleeping jumps time to the deadline; `step_cost`
/// adds a fixed cost to every `now` call, to model tick compute time (0 by
/// default). Runs as fast as the machine can. Late wake-ups (stalls,
/// overruns) are injected by wrapping it in `inject::InjectClock`.
#[derive(Debug, Default, Clone, Copy)]
pub struct SimClock {
    t: Nanos,
    /// Extra nanoseconds added at each `now` (simulated work), normally 0.
    pub step_cost: Nanos,
}

impl SimClock {
    /// A simulated clock at time 0.
    pub fn new() -> Self {
        SimClock::default()
    }
}

impl Clock for SimClock {
    fn now(&mut self) -> Nanos {
        self.t += self.step_cost;
        self.t
    }

    fn sleep_until(&mut self, t: Nanos) {
        if t > self.t {
            self.t = t;
        }
    }
}

/// Reads `CLOCK_MONOTONIC` (the loop's clock) and `CLOCK_REALTIME` (the
/// kernel's CAN receive timestamps) back to back: `(monotonic, realtime)`,
/// ns. vDSO reads: no syscall, no allocation.
pub fn monotonic_and_realtime() -> (Nanos, u64) {
    let read = |id| {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid out-pointer; both clocks always exist.
        unsafe { libc::clock_gettime(id, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    };
    (read(libc::CLOCK_MONOTONIC), read(libc::CLOCK_REALTIME))
}

/// Sleeps a non-real-time thread (consumers, tools) for `ms` milliseconds.
pub fn idle_ms(ms: u64) {
    std::thread::sleep(core::time::Duration::from_millis(ms));
}

/// Wall-clock stopwatch for benchmarks and reports (never on the tick path).
#[derive(Debug, Clone, Copy)]
pub struct Stopwatch(std::time::Instant);

impl Stopwatch {
    /// Starts now.
    pub fn start() -> Self {
        Stopwatch(std::time::Instant::now())
    }

    /// Seconds since start.
    pub fn elapsed_s(&self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }
}
