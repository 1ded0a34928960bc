//! Shared helpers for the workspace-level tests: preset loading, an
//! independent fine-step reference integrator, and for the daemon tests
//! the engine over the simulated drives, faults injected by the daemon's
//! own decorators (`sbw_hil::inject`, from `[[inject]]` entries written
//! as a configuration's: [`plan`], [`injected`], [`inject_clock`]), a drive
//! wrapper that counts what the engine does to a drive, and scripted stop
//! requests. None of the per-tick helpers allocates (`tests/no_alloc.rs`
//! runs them under a counting allocator).

use core::cell::Cell;
use nalgebra::SVector;
use sbw_control::Design;
use sbw_hil::{
    backend::{
        sim::{SimAxle, SimWheel},
        BackendError, Command, CommandKind, Drive, DriveSample,
    },
    clock::{Clock, Nanos, SimClock},
    config::DaemonConfig,
    daemon::{run_loop, sim_drives, LoopStats, StopSource},
    engine::{Consumers, Engine, EngineSettings, Event, TickRecord},
    inject::{InjectClock, Injector, Plan, Target},
};
use sbw_model::{linear::rk4_step, Params, StateSpace};

/// Loads a built-in preset or panics with the loader's message (tests only).
pub fn preset(name: &str) -> Params {
    sbw_hil::load_preset(name).unwrap_or_else(|e| panic!("preset {name}: {e}"))
}

/// The built-in preset names.
pub fn preset_names() -> Vec<&'static str> {
    sbw_hil::BUILTIN_PRESETS.iter().map(|(n, _)| *n).collect()
}

/// Integrates `x' = A x + B u` over `[0, dt]` with `u` held, by classical
/// RK4 with `sub` sub-steps: an integration independent of the ZOH
/// exponential, used as the reference.
pub fn rk4_reference<const N: usize, const M: usize>(
    ss: &StateSpace<N, M>,
    x: &SVector<f64, N>,
    u: &SVector<f64, M>,
    dt: f64,
    sub: usize,
) -> SVector<f64, N> {
    let h = dt / sub as f64;
    let mut x = *x;
    for _ in 0..sub {
        x = rk4_step(&x, h, |s| ss.a * s + ss.b * u);
    }
    x
}

/// Largest absolute entry.
pub fn max_abs<const N: usize>(x: &SVector<f64, N>) -> f64 {
    x.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// The built-in default daemon configuration with `extra` TOML appended
/// (extra tables such as `[health]` or `[sim.steering_wheel]`), parsed and
/// validated as a file would be.
pub fn config_with(extra: &str) -> DaemonConfig {
    let text = format!("{}\n{extra}\n", sbw_hil::config::DEFAULT_CONFIG);
    DaemonConfig::parse(&text, "test.toml", std::path::Path::new("."))
        .unwrap_or_else(|e| panic!("test config: {e}"))
}

/// The controller design of a configuration.
pub fn design(cfg: &DaemonConfig) -> Design {
    let params = preset(&cfg.preset);
    Design::new(&params, &cfg.control, cfg.period_ms * 1e-3)
        .unwrap_or_else(|e| panic!("design: {e}"))
}

/// The simulated drives of a configuration.
pub fn drives(
    cfg: &DaemonConfig,
) -> (
    sbw_hil::backend::sim::SimWheel,
    sbw_hil::backend::sim::SimAxle,
) {
    sim_drives(cfg, &preset(&cfg.preset)).unwrap_or_else(|e| panic!("drives: {e}"))
}

/// The engine of a configuration over the given drives, not yet started.
pub fn engine_over<W: Drive, A: Drive>(
    cfg: &DaemonConfig,
    run_for: Option<f64>,
    wheel: W,
    axle: A,
) -> (Engine<W, A>, Consumers) {
    Engine::new(design(cfg), EngineSettings::of(cfg, run_for), wheel, axle)
        .unwrap_or_else(|e| panic!("engine: {e}"))
}

/// The engine over the configuration's own simulated drives, started.
pub fn started(
    cfg: &DaemonConfig,
    run_for: Option<f64>,
) -> (
    Engine<sbw_hil::backend::sim::SimWheel, sbw_hil::backend::sim::SimAxle>,
    Consumers,
) {
    let (w, a) = drives(cfg);
    let (mut e, c) = engine_over(cfg, run_for, w, a);
    e.start().unwrap_or_else(|e| panic!("start: {e}"));
    (e, c)
}

/// What a run left in the queues.
#[derive(Debug, Clone, Default)]
pub struct Recorded {
    /// Every tick record, in order (none dropped: the queue is drained
    /// after every tick).
    pub records: Vec<TickRecord>,
    /// Every state transition, in order.
    pub events: Vec<Event>,
}

/// Runs `run_loop` until the engine stops (or `stop` pauses it), draining
/// both queues after every tick so that nothing is dropped.
pub fn run_recorded<W: Drive, A: Drive>(
    e: &mut Engine<W, A>,
    c: &mut Consumers,
    clock: &mut impl Clock,
    stop: &impl StopSource,
) -> Recorded {
    let stats = LoopStats::default();
    let mut out = Recorded::default();
    run_loop(e, clock, stop, &stats, &mut |_| {
        while let Ok(r) = c.telemetry.pop() {
            out.records.push(r);
        }
        while let Ok(ev) = c.events.pop() {
            out.events.push(ev);
        }
    });
    while let Ok(ev) = c.events.pop() {
        out.events.push(ev);
    }
    assert_eq!(e.counters().telemetry_dropped, 0, "records were dropped");
    out
}

/// The error code the tests' injected drive faults carry (`drive_error`'s
/// `code`; the simulated drive's own codes are `SIM_ERROR_*`, and 0x2 was
/// its injected fault's before the injector replaced it).
pub const INJECTED_CODE: u32 = 0x2;

/// The faults of `entries`, `[[inject]]` tables in TOML, checked as a
/// configuration file's are (`DaemonConfig::inject_plan`); panics with the
/// checker's message (tests only). Times are loop time: a drive's from its
/// first read (tick 0, on the simulated clock), the clock's from the first
/// deadline (tick 0's); the default configuration's period is 1 ms, so
/// `at_s = 0.001 * k` is tick k until a stall shifts the ticks.
pub fn plan(entries: &str) -> Plan {
    config_with(entries)
        .inject_plan("test.toml")
        .unwrap_or_else(|e| panic!("test faults: {e}"))
}

/// The simulated drives of a configuration inside the injector, with the
/// faults of `plan` on each side.
pub fn injected(cfg: &DaemonConfig, plan: &Plan) -> (Injector<SimWheel>, Injector<SimAxle>) {
    let (w, a) = drives(cfg);
    (
        Injector::new(w, plan, Target::SteeringWheel),
        Injector::new(a, plan, Target::FrontAxle),
    )
}

/// The simulated clock at 0 with the clock faults of `plan`.
pub fn inject_clock(plan: &Plan) -> InjectClock<SimClock> {
    InjectClock::new(SimClock::new(), plan)
}

/// The simulated clock at 0, stalling once by `stall` ns at the deadline
/// of tick `tick` (`kind = "stall"`; the default 1 ms period).
pub fn stall_at_tick(tick: u64, stall: Nanos) -> InjectClock<SimClock> {
    inject_clock(&plan(&format!(
        "[[inject]]\nkind = \"stall\"\nat_s = {:?}\nms = {:?}",
        tick as f64 * 1e-3,
        stall as f64 * 1e-6
    )))
}

/// A drive that counts what the engine does to it (no allocation: plain
/// counters, readable through `Engine::wheel()` / `Engine::axle()`).
#[derive(Debug)]
pub struct Counted<B> {
    /// The wrapped drive.
    pub inner: B,
    /// `request_enable` calls.
    pub enables: u32,
    /// `disable` calls.
    pub disables: u32,
    /// `read` calls.
    pub reads: u64,
    /// `write` calls.
    pub writes: u64,
    /// `write` calls with anything but `Command::Idle`.
    pub non_idle_writes: u64,
    /// `read` calls after the first `disable`.
    pub reads_after_disable: u64,
    /// `write` calls after the first `disable`.
    pub writes_after_disable: u64,
    /// The last command written.
    pub last: Option<Command>,
}

impl<B> Counted<B> {
    /// Wraps `inner` with every counter at zero.
    pub fn new(inner: B) -> Self {
        Counted {
            inner,
            enables: 0,
            disables: 0,
            reads: 0,
            writes: 0,
            non_idle_writes: 0,
            reads_after_disable: 0,
            writes_after_disable: 0,
            last: None,
        }
    }
}

impl<B: Drive> Drive for Counted<B> {
    crate::forward_drive!(inner; name, capabilities);
    fn request_enable(&mut self, kind: CommandKind) -> Result<(), BackendError> {
        self.enables += 1;
        self.inner.request_enable(kind)
    }
    fn disable(&mut self) -> Result<(), BackendError> {
        self.disables += 1;
        self.inner.disable()
    }
    fn read(&mut self, now: Nanos) -> Result<DriveSample, BackendError> {
        self.reads += 1;
        if self.disables > 0 {
            self.reads_after_disable += 1;
        }
        self.inner.read(now)
    }
    fn write(&mut self, now: Nanos, c: Command) -> Result<(), BackendError> {
        self.writes += 1;
        if c != Command::Idle {
            self.non_idle_writes += 1;
        }
        if self.disables > 0 {
            self.writes_after_disable += 1;
        }
        self.last = Some(c);
        self.inner.write(now, c)
    }
}

/// Stop requests scripted on the loop's own iterations: level 0 for the
/// first `clean_at` checks, then 1 (a clean stop) until check `now_at`,
/// then 2 (stop now). `u64::MAX` leaves a level out. `run_loop` checks
/// once per tick, so check `n` (0-based) comes just before tick `n`.
#[derive(Debug)]
pub struct ScriptedStop {
    /// Checks so far.
    pub calls: Cell<u64>,
    /// First check answering 1.
    pub clean_at: u64,
    /// First check answering 2.
    pub now_at: u64,
}

impl ScriptedStop {
    /// A clean stop request before tick `clean_at`, an immediate one before
    /// tick `now_at`.
    pub fn new(clean_at: u64, now_at: u64) -> Self {
        ScriptedStop {
            calls: Cell::new(0),
            clean_at,
            now_at,
        }
    }
}

impl StopSource for ScriptedStop {
    fn level(&self) -> u32 {
        let n = self.calls.get();
        self.calls.set(n + 1);
        if n >= self.now_at {
            2
        } else if n >= self.clean_at {
            1
        } else {
            0
        }
    }
}

/// The contract suite's rules about "no torque" (`backend::contract`).
pub const NO_TORQUE_RULES: [&str; 3] = [
    "no torque before enable",
    "a non-finite command produces no torque",
    "no torque after disable",
];

/// The largest current named in "no torque" violations (the suite writes
/// the measured current as `...: <value> A...`).
pub fn largest_current(found: &[sbw_hil::backend::contract::Violation]) -> f64 {
    found
        .iter()
        .map(|v| {
            let amps = v.detail.split(" A").next().unwrap_or_default();
            let value = amps.rsplit(": ").next().unwrap_or_default();
            value
                .parse::<f64>()
                .unwrap_or_else(|e| panic!("{v:?}: {e}"))
                .abs()
        })
        .fold(0.0, f64::max)
}

/// The `Drive` methods a test wrapper does not change, forwarded to its
/// field `$f` (`inner`, `0`): `forward_drive!(inner; name, read);` inside
/// an `impl Drive for ...` block, beside the methods it does change.
#[macro_export]
macro_rules! forward_drive {
    ($f:tt; $($m:ident),* $(,)?) => { $( $crate::forward_drive!(@ $f $m); )* };
    (@ $f:tt name) => {
        fn name(&self) -> &'static str {
            self.$f.name()
        }
    };
    (@ $f:tt capabilities) => {
        fn capabilities(&self) -> ::sbw_hil::backend::Capabilities {
            self.$f.capabilities()
        }
    };
    (@ $f:tt request_enable) => {
        fn request_enable(
            &mut self,
            kind: ::sbw_hil::backend::CommandKind,
        ) -> Result<(), ::sbw_hil::backend::BackendError> {
            self.$f.request_enable(kind)
        }
    };
    (@ $f:tt disable) => {
        fn disable(&mut self) -> Result<(), ::sbw_hil::backend::BackendError> {
            self.$f.disable()
        }
    };
    (@ $f:tt read) => {
        fn read(
            &mut self,
            now: ::sbw_hil::clock::Nanos,
        ) -> Result<::sbw_hil::backend::DriveSample, ::sbw_hil::backend::BackendError> {
            self.$f.read(now)
        }
    };
    (@ $f:tt write) => {
        fn write(
            &mut self,
            now: ::sbw_hil::clock::Nanos,
            cmd: ::sbw_hil::backend::Command,
        ) -> Result<(), ::sbw_hil::backend::BackendError> {
            self.$f.write(now, cmd)
        }
    };
}

/// A counting global allocator for the no-allocation proofs: a test binary
/// installs it (`#[global_allocator] static A: Counting = Counting;`) and
/// runs code under [`allocations`], which counts the allocations and
/// frees of the calling thread only.
pub mod alloc_count {
    use core::alloc::{GlobalAlloc, Layout};
    use core::cell::Cell;

    /// The allocator: the system's, counting while the thread watches.
    pub struct Counting;

    // Both per thread: a window counts its own thread's allocations only,
    // so tests watching at the same time (the probe's deliberate
    // allocation included) never see each other's.
    thread_local! {
        static WATCH: Cell<bool> = const { Cell::new(false) };
        static ALLOCS: Cell<u64> = const { Cell::new(0) };
    }

    fn note() {
        if WATCH.with(|w| w.get()) {
            ALLOCS.with(|n| n.set(n.get() + 1));
        }
    }

    // SAFETY: forwards to the system allocator; only counts.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, l: Layout) -> *mut u8 {
            note();
            // SAFETY: same layout contract as the caller's.
            unsafe { std::alloc::System.alloc(l) }
        }
        unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
            note();
            // SAFETY: p was allocated by System with l.
            unsafe { std::alloc::System.dealloc(p, l) }
        }
        unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
            note();
            // SAFETY: as above.
            unsafe { std::alloc::System.realloc(p, l, n) }
        }
    }

    /// Runs `f` on this thread under watch: its result and the allocations,
    /// frees and reallocations it made (0 unless [`Counting`] is the
    /// binary's global allocator: see the probe in `tests/no_alloc.rs`).
    pub fn allocations<R>(f: impl FnOnce() -> R) -> (R, u64) {
        ALLOCS.with(|n| n.set(0));
        WATCH.with(|w| w.set(true));
        let r = f();
        WATCH.with(|w| w.set(false));
        (r, ALLOCS.with(|n| n.get()))
    }
}

/// The project's Python: `scripts/python-env` creates (or reuses) the venv
/// in `target/py-venv` with the pinned packages of the independent checks
/// (cantools, iceoryx2, mcap, mcap-ros2-support, websockets) and prints its
/// interpreter. A failure fails the calling test, never skips it.
pub fn python() -> std::path::PathBuf {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/python-env");
    let out = std::process::Command::new("bash")
        .arg(&script)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", script.display()));
    assert!(
        out.status.success(),
        "{} failed ({}); it needs python3 with venv and the PyPI registry on first run.\n{}",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let path = stdout.lines().last().unwrap_or_default().trim().to_owned();
    assert!(
        std::path::Path::new(&path).is_file(),
        "{} printed no python path (stdout {stdout:?})",
        script.display()
    );
    std::path::PathBuf::from(path)
}

/// Helpers for the tests of the `sbw` binary (`crates/sbw-cli/tests`).
/// `env!("CARGO_BIN_EXE_sbw")` exists only there: callers pass it in.
pub mod cli {
    use std::io::{BufRead, BufReader, Read};
    use std::path::{Path, PathBuf};
    use std::process::Command;
    use std::sync::mpsc::{Receiver, RecvTimeoutError};

    /// The workspace root.
    pub fn root() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
    }

    /// The `sbw` binary at `bin` (`env!("CARGO_BIN_EXE_sbw")`), run in the
    /// workspace root (relative paths such as `configs/can.toml` resolve).
    pub fn sbw(bin: &str) -> Command {
        let mut c = Command::new(bin);
        c.current_dir(root());
        c
    }

    /// Bytes as text, lossily (a child's stdout or stderr).
    pub fn text(b: &[u8]) -> String {
        String::from_utf8_lossy(b).into_owned()
    }

    /// Writes `text` to `dir/name` and returns the path.
    pub fn write_file(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        p
    }

    /// A path as a command-line argument (the tests' paths are UTF-8).
    pub fn path_str(p: &Path) -> &str {
        p.to_str().expect("a UTF-8 path")
    }

    /// A fresh, empty directory for one test's files:
    /// `<tmp>/sbw-<tag>-<pid>` (anything a previous process of the same
    /// pid left there is removed), removed again when the guard drops,
    /// unless the test is failing (then it is kept for the post-mortem and
    /// its path printed). A guard that never drops (one kept in a
    /// `static`) is swept by a later test process: every `<tmp>/sbw-*-<pid>`
    /// whose process is gone is removed by the next `scratch`.
    pub fn scratch(tag: &str) -> Scratch {
        sweep_dead();
        let d = std::env::temp_dir().join(format!("sbw-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
        Scratch(d)
    }

    /// A test's scratch directory ([`scratch`]): a `Path` that removes
    /// itself when dropped.
    #[derive(Debug)]
    pub struct Scratch(PathBuf);

    impl core::ops::Deref for Scratch {
        type Target = Path;
        fn deref(&self) -> &Path {
            &self.0
        }
    }

    impl AsRef<Path> for Scratch {
        fn as_ref(&self) -> &Path {
            &self.0
        }
    }

    impl AsRef<std::ffi::OsStr> for Scratch {
        fn as_ref(&self) -> &std::ffi::OsStr {
            self.0.as_os_str()
        }
    }

    impl Drop for Scratch {
        fn drop(&mut self) {
            if std::thread::panicking() {
                eprintln!("kept for the post-mortem: {}", self.0.display());
            } else {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }

    /// Removes `<tmp>/sbw-<anything>-<pid>` directories whose process is
    /// gone (no `/proc/<pid>`), once per process.
    fn sweep_dead() {
        static SWEPT: std::sync::Once = std::sync::Once::new();
        SWEPT.call_once(|| {
            let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else {
                return;
            };
            for e in entries.flatten() {
                let name = e.file_name();
                let Some(name) = name.to_str() else { continue };
                let Some(pid) = name
                    .strip_prefix("sbw-")
                    .and_then(|r| r.rsplit_once('-'))
                    .and_then(|(_, pid)| pid.parse::<i32>().ok())
                else {
                    continue;
                };
                let gone = pid > 0 && !Path::new("/proc").join(pid.to_string()).exists();
                if gone && e.file_type().is_ok_and(|t| t.is_dir()) {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        });
    }

    /// The built-in default configuration's text with its telemetry (and
    /// tuning) service prefix `prefix`, so that tests run in parallel with
    /// each other and with other daemons.
    pub fn config_text(prefix: &str) -> String {
        let text = sbw_hil::config::DEFAULT_CONFIG.replace(
            "prefix = \"sbw/default\"",
            &format!("prefix = \"{prefix}\""),
        );
        assert!(
            text.contains(&format!("prefix = \"{prefix}\"")),
            "the default config names the prefix"
        );
        text
    }

    /// A configuration's text with the loop's overrun escalation relaxed
    /// (`[overrun] consecutive` and `max_in_window` of the default raised
    /// far out of reach): for tests of telemetry or logging on the real
    /// clock, not of timing, which a loaded machine's overruns must not
    /// end in a fault (the escalation has its own tests in
    /// tests/daemon.rs). Each key must be the default's.
    pub fn relax_overruns(text: &str) -> String {
        let mut text = text.to_string();
        for (from, to) in [
            ("consecutive = 20 ", "consecutive = 1000000 "),
            ("max_in_window = 100 ", "max_in_window = 1000 "),
        ] {
            assert!(text.contains(from), "the default config has {from:?}");
            text = text.replacen(from, to, 1);
        }
        text
    }

    /// A `sbw daemon --sim-clock --for <secs> --json --config <cfg> --log
    /// <log> [--trace <trace>]` run by `sbw` (the [`sbw`] command), which
    /// must succeed: its JSON report and counted ticks and steps.
    pub fn logged_sim_run(
        mut sbw: Command,
        cfg: &Path,
        secs: &str,
        log: &Path,
        trace: Option<&Path>,
    ) -> (serde_json::Value, u64, u64) {
        sbw.args(["daemon", "--sim-clock", "--for", secs, "--json", "--config"])
            .arg(cfg)
            .arg("--log")
            .arg(log);
        if let Some(t) = trace {
            sbw.arg("--trace").arg(t);
        }
        let o = sbw.output().expect("sbw runs");
        assert!(o.status.success(), "{}", text(&o.stderr));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let ticks = report["counters"]["ticks"].as_u64().unwrap();
        let steps = report["counters"]["steps"].as_u64().unwrap();
        (report, ticks, steps)
    }

    /// The lines of a child's pipe (`child.stdout.take().unwrap()`), read
    /// on a thread of their own until the pipe ends: a full pipe never
    /// stalls the child.
    pub fn lines(r: impl Read + Send + 'static) -> Receiver<String> {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(r).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        rx
    }

    /// Waits for the first line of `rx` for which `pred` holds and returns
    /// it; panics, naming `what` and the lines before it, when the pipe
    /// ends first or no line comes for 60 s.
    pub fn wait_for(
        rx: &Receiver<String>,
        mut pred: impl FnMut(&str) -> bool,
        what: &str,
    ) -> String {
        let mut seen = Vec::new();
        loop {
            match rx.recv_timeout(core::time::Duration::from_secs(60)) {
                Ok(l) if pred(&l) => return l,
                Ok(l) => seen.push(l),
                Err(RecvTimeoutError::Timeout) => {
                    panic!("waiting for {what}: no line for 60 s after {seen:#?}")
                }
                Err(RecvTimeoutError::Disconnected) => {
                    panic!("waiting for {what}: the pipe ended after {seen:#?}")
                }
            }
        }
    }
}
