//! The daemon: the deterministic periodic loop around [`Engine`], the
//! real-time thread, signal handling, and the non-real-time consumers of
//! telemetry and events.
//!
//! Deadlines are absolute: tick `k` is due at `start + k * period`, computed
//! from the tick count, never from "now + period". A late wake-up (a stall
//! of the machine) is counted and the missed ticks are *skipped*: the loop
//! resumes at the next deadline still ahead, never with a burst of
//! catch-up ticks.

use crate::backend::can::{
    lockstep::LockstepBus,
    socket::{OpenError, SocketBus},
    BusReport, CanDriveConfig, ConnectError, OdriveDrive,
};
use crate::backend::sim::{SimAxle, SimWheel};
use crate::backend::Drive;
use crate::clock::{Clock, Nanos};
use crate::config::BackendKind;
use crate::config::DaemonConfig;
use crate::engine::{
    Consumers, Engine, EngineError, EngineSettings, Event, Flow, Reason, State, Timing,
};
use crate::histogram::{Histogram, Summary};
use crate::inject::{InjectClock, Injector, Target};
use crate::telemetry::{TickRecord, TraceWriter};
use core::sync::atomic::{AtomicU32, Ordering};

/// Stop signals received (SIGINT, SIGTERM, SIGHUP, SIGQUIT): 1 asks for a
/// clean stop, 2 or more for an immediate stop. Written by the signal
/// handler, read by the loop.
pub static SIGNALS: AtomicU32 = AtomicU32::new(0);

extern "C" fn on_signal(_: libc::c_int) {
    // async-signal-safe: one atomic add
    SIGNALS.fetch_add(1, Ordering::SeqCst);
}

/// The signals that stop the daemon with its ramp (a second one: at once).
pub const STOP_SIGNALS: [libc::c_int; 4] =
    [libc::SIGINT, libc::SIGTERM, libc::SIGHUP, libc::SIGQUIT];

/// The signals the daemon ignores (their default action would end it
/// without a ramp): SIGUSR1, SIGUSR2, SIGALRM, and SIGPIPE (a closed pipe
/// is then a write error, counted, never a death).
pub const IGNORED_SIGNALS: [libc::c_int; 4] =
    [libc::SIGUSR1, libc::SIGUSR2, libc::SIGALRM, libc::SIGPIPE];

/// Installs the stop handler on [`STOP_SIGNALS`] and ignores
/// [`IGNORED_SIGNALS`].
pub fn install_signal_handlers() {
    // SAFETY: a zeroed sigaction with a valid handler (or SIG_IGN); the
    // handler only touches an atomic.
    unsafe {
        let mut sa: libc::sigaction = core::mem::zeroed();
        sa.sa_sigaction = on_signal as *const () as usize;
        libc::sigemptyset(&mut sa.sa_mask);
        sa.sa_flags = 0;
        for sig in STOP_SIGNALS {
            libc::sigaction(sig, &sa, core::ptr::null_mut());
        }
        let mut ign: libc::sigaction = core::mem::zeroed();
        ign.sa_sigaction = libc::SIG_IGN;
        libc::sigemptyset(&mut ign.sa_mask);
        for sig in IGNORED_SIGNALS {
            libc::sigaction(sig, &ign, core::ptr::null_mut());
        }
    }
}

/// Loop statistics: written by the loop, readable at any time from another
/// thread without a lock (atomic buckets), reported at exit and exposed to
/// the consumer thread for telemetry.
#[derive(Debug, Default)]
pub struct LoopStats {
    /// Wake-up latency past each deadline.
    pub latency: Histogram,
    /// Compute time of each tick.
    pub compute: Histogram,
    /// The latest `run_loop` call's time origin: its tick `k` is due at
    /// `start_ns + (k + 1) * period` (0 before the first call). The
    /// publisher thread wakes half a period after the loop's deadlines.
    pub start_ns: core::sync::atomic::AtomicU64,
}

/// Summaries of [`LoopStats`].
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StatsSummary {
    /// Wake-up latency, us.
    pub wake_latency: Summary,
    /// Tick compute time, us.
    pub compute: Summary,
}

impl LoopStats {
    /// The summaries (the run report's, the status stream's).
    pub fn summary(&self) -> StatsSummary {
        StatsSummary {
            wake_latency: self.latency.summary(),
            compute: self.compute.summary(),
        }
    }
}

/// Where stop requests come from.
pub trait StopSource {
    /// 0: keep running, 1: clean stop, 2+: stop now. Asked once per tick,
    /// after the wake-up.
    fn level(&self) -> u32;
    /// Whether `run_loop` should return now, before sleeping to its next
    /// deadline, leaving the engine as it is (the caller resumes it with
    /// another `run_loop`; no deadline is consumed). Asked once per tick,
    /// before the sleep.
    fn pause(&self) -> bool {
        false
    }
}

/// The process's signal counter.
#[derive(Debug, Default, Clone, Copy)]
pub struct Signals;

impl StopSource for Signals {
    fn level(&self) -> u32 {
        SIGNALS.load(Ordering::SeqCst)
    }
}

/// Never asks to stop.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoStop;

impl StopSource for NoStop {
    fn level(&self) -> u32 {
        0
    }
}

/// Runs the periodic loop until the engine stops. The loop body is
/// allocation-free; `stats` must be allocated by the caller. `after_tick`
/// runs after every tick (the daemon passes a no-op; `sbw sim` collects
/// its study records there).
pub fn run_loop<W: Drive, A: Drive, C: Clock, S: StopSource>(
    engine: &mut Engine<W, A>,
    clock: &mut C,
    stop: &S,
    stats: &LoopStats,
    after_tick: &mut impl FnMut(&Engine<W, A>),
) {
    let period: Nanos = (engine.dt() * 1e9).round() as Nanos;
    let origin = clock.now();
    stats.start_ns.store(origin, Ordering::Relaxed);
    let start = origin + period;
    let mut k: u64 = 0;
    let mut last_compute: Nanos = 0;
    loop {
        if stop.pause() {
            break;
        }
        let deadline = start + k * period;
        clock.sleep_until(deadline);
        let wake = clock.now();
        let latency = wake.saturating_sub(deadline);
        stats.latency.record(latency);
        // Deadlines that passed while we slept late are skipped, not made
        // up: this tick takes the latest one due.
        let due = wake.saturating_sub(start) / period;
        let skipped = due.saturating_sub(k);
        k = k.max(due);
        match stop.level() {
            0 => {}
            1 => engine.request_stop(Reason::StopRequested),
            _ => {
                engine.stop_now();
                break;
            }
        }
        let timing = Timing {
            latency_ns: latency,
            compute_ns: last_compute,
            skipped,
        };
        engine.account(&timing);
        let flow = engine.tick(wake, timing);
        after_tick(engine);
        let end = clock.now();
        last_compute = end.saturating_sub(wake);
        stats.compute.record(last_compute);
        if flow == Flow::Done {
            break;
        }
        k += 1;
    }
}

/// The daemon's engine over the simulated drives.
pub type SimEngine = Engine<SimWheel, SimAxle>;

/// Builds the simulated drives of a configuration (virtual driver, sensors).
pub fn sim_drives(
    cfg: &DaemonConfig,
    params: &sbw_model::Params,
) -> Result<(SimWheel, SimAxle), DaemonError> {
    let dt = cfg.period_ms * 1e-3;
    // the axle-angle jump check (`Reason::AxleAngleJump`) at twice the
    // motor's no-load speed: one count at most half a period's motion at
    // it, as for the steering wheel (sensors::min_wheel_encoder_counts)
    let m = &params.front_axle.motor;
    let axle_rate_deg_s = (2.0 * m.voltage_limit / m.motor_constant).to_degrees();
    let counts = cfg.sim.front_axle.sensors.encoder_counts;
    let min =
        crate::backend::sim::sensors::min_wheel_encoder_counts(axle_rate_deg_s, cfg.period_ms);
    if counts != 0 && counts < min {
        return Err(DaemonError::Config(crate::config::ConfigError {
            source_name: "the configuration".to_string(),
            key: "sim.front_axle.encoder_counts".to_string(),
            message: format!(
                "value {counts} is out of range: expected 0 (the exact angle) or a count per \
                 turn in [{min}, {}] (one count may be at most half the axle-angle jump \
                 threshold: twice the preset's no-load speed, {axle_rate_deg_s:.0} deg/s, over \
                 period_ms = {} ms; docs/safety.md)",
                crate::backend::sim::sensors::MAX_ENCODER_COUNTS,
                cfg.period_ms
            ),
        }));
    }
    let wheel = SimWheel::new(
        params,
        cfg.driver.input.clone(),
        cfg.driver.arm,
        cfg.sim.steering_wheel.drive(),
        dt,
    )?;
    let axle = SimAxle::new(
        params,
        cfg.speed_kmh,
        cfg.mu,
        cfg.sim.front_axle.drive(),
        dt,
    )?;
    Ok((wheel, axle))
}

/// The daemon's engine: each side a simulated or a CAN drive.
pub type DaemonEngine = Engine<Box<dyn Drive>, Box<dyn Drive>>;

/// Opens a CAN drive and waits for its heartbeat and first encoder
/// estimate (on the calling thread, before the loop starts).
pub fn can_drive(
    c: &CanDriveConfig,
    name: &'static str,
) -> Result<OdriveDrive<SocketBus>, DaemonError> {
    let lock = crate::lock::lock_can_drive(&c.interface, c.node_id)?;
    let bus = SocketBus::open(&c.interface, &[c.node_id]).map_err(DaemonError::CanOpen)?;
    let mut d = OdriveDrive::new(bus, c.clone(), name);
    d.hold_lock(lock);
    d.connect(&mut crate::clock::RealClock)
        .map_err(DaemonError::CanConnect)?;
    Ok(d)
}

/// Opens a CAN drive in lockstep with `sbw motor-sim --lockstep` (the
/// simulated clock over a real bus, [`crate::backend::can::lockstep`]).
pub fn can_drive_lockstep(
    c: &CanDriveConfig,
    name: &'static str,
) -> Result<OdriveDrive<LockstepBus>, DaemonError> {
    use crate::backend::can::lockstep::{node_bits, DONE_BASE, SEQ_MASK};
    let done = (DONE_BASE | node_bits(c.node_id), !SEQ_MASK);
    let bus = SocketBus::open_filtered(&c.interface, &[c.node_id], &[done])
        .map_err(DaemonError::CanOpen)?;
    let lock = crate::lock::lock_can_drive(&c.interface, c.node_id)?;
    let timeout_ms = (c.connect_timeout_s * 1e3) as i32;
    let mut d = OdriveDrive::new(
        LockstepBus::new(bus, c.node_id, timeout_ms),
        c.clone(),
        name,
    );
    d.hold_lock(lock);
    d.connect(&mut crate::clock::SimClock::new())
        .map_err(DaemonError::CanConnect)?;
    Ok(d)
}

/// Builds the engine with the configured backends, for plant `params`
/// (the configuration's preset, loaded once by the caller; `lockstep`: the
/// CAN sides in lockstep with their emulators, for the simulated clock;
/// `publish`: with the publisher's queues, `[telemetry] enabled` and a
/// publisher that opened).
pub fn build_engine(
    cfg: &DaemonConfig,
    params: &sbw_model::Params,
    run_for: Option<f64>,
    lockstep: bool,
    publish: bool,
) -> Result<(DaemonEngine, Consumers), DaemonError> {
    let design = sbw_control::Design::new(params, &cfg.control, cfg.period_ms * 1e-3)
        .map_err(EngineError::from)?;
    let (sim_wheel, sim_axle) = sim_drives(cfg, params)?;
    let can = |c: &CanDriveConfig, name| -> Result<Box<dyn Drive>, DaemonError> {
        Ok(if lockstep {
            Box::new(can_drive_lockstep(c, name)?)
        } else {
            Box::new(can_drive(c, name)?)
        })
    };
    let wheel: Box<dyn Drive> = match (&cfg.steering_wheel.backend, &cfg.steering_wheel.can) {
        (BackendKind::Can, Some(c)) => can(c, "can steering wheel")?,
        _ => Box::new(sim_wheel),
    };
    let axle: Box<dyn Drive> = match (&cfg.front_axle.backend, &cfg.front_axle.can) {
        (BackendKind::Can, Some(c)) => can(c, "can front axle")?,
        _ => Box::new(sim_axle),
    };
    // the injected faults (none: the decorators pass everything through)
    let plan = cfg.inject_plan("the configuration")?;
    let wheel: Box<dyn Drive> = Box::new(Injector::new(wheel, &plan, Target::SteeringWheel));
    let axle: Box<dyn Drive> = Box::new(Injector::new(axle, &plan, Target::FrontAxle));
    let mut settings = EngineSettings::of(cfg, run_for);
    if !publish {
        settings.publish_capacity = 0;
    }
    Ok(Engine::new(design, settings, wheel, axle)?)
}

/// Why the daemon could not run.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The preset did not load.
    #[error(transparent)]
    Preset(#[from] crate::preset::PresetError),
    /// A parameter is out of range.
    #[error(transparent)]
    Param(#[from] sbw_model::ParamError),
    /// A configuration value is out of range.
    #[error("{0}")]
    Config(#[from] crate::config::ConfigError),
    /// The engine could not be built or started.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// Real-time scheduling was required and is not available.
    #[error("real-time scheduling required (--require-rt) but not available: {0}")]
    NoRealTime(String),
    /// A thread could not be spawned.
    #[error("spawning a thread: {0}")]
    Thread(std::io::Error),
    /// A CAN interface did not open.
    #[error("CAN: {0}")]
    CanOpen(OpenError),
    /// A CAN drive did not answer.
    #[error("CAN: {0}")]
    CanConnect(ConnectError),
    /// Another process drives that drive.
    #[error(transparent)]
    Locked(#[from] crate::lock::LockError),
    /// The live-tuning service did not start.
    #[error("live tuning: {0}")]
    Tuning(#[from] crate::tuning::server::ServeError),
    /// The trace file could not be created.
    #[error("--trace {path}: {error}")]
    Trace {
        /// The file.
        path: String,
        /// Why.
        error: std::io::Error,
    },
}

/// How a daemon run ended.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The last state.
    pub state: State,
    /// Whether it ended on a fault.
    pub faulted: bool,
    /// Why it stopped.
    pub reason: Option<Reason>,
    /// Engine counters.
    pub counters: crate::engine::Counters,
    /// Timing.
    pub stats: StatsSummary,
    /// Whether SCHED_FIFO was in force.
    pub realtime: bool,
    /// What the real-time set-up could not do.
    pub rt_problems: Vec<String>,
    /// The heap reserved at start (`rt.heap_reserve_mib`), bytes; 0 when
    /// off or refused (the reason then in `rt_problems`).
    pub heap_reserved: usize,
    /// Whether all memory was locked (`mlockall`, `rt.lock_memory`).
    pub memory_locked: bool,
    /// Every state transition, in order.
    pub events: Vec<Event>,
    /// Telemetry records received by the consumer.
    pub telemetry_received: u64,
    /// sd_notify messages (READY, STATUS, STOPPING, WATCHDOG) that could
    /// not be sent (counted, never fatal).
    pub notify_failed: u64,
    /// The most records the consumer found waiting in its queue (the
    /// log's and `--trace`'s; capacity `engine::TELEMETRY_CAPACITY`) at any
    /// pop: how close the log came to dropping (on the simulated clock,
    /// about one slice of the loop).
    pub telemetry_high_water: u64,
    /// The steering wheel's bus figures (a CAN drive).
    pub wheel_bus: Option<BusReport>,
    /// The front axle's bus figures (a CAN drive).
    pub axle_bus: Option<BusReport>,
    /// Trace rows that could not be written.
    pub trace_failed: u64,
    /// Live telemetry over iceoryx2.
    pub telemetry: TelemetryReport,
    /// Every applied live-tuning change, in order (docs/tuning.md).
    pub tuning: Vec<crate::tuning::TuneChange>,
    /// The MCAP log (`[log]`, `--log`), when one was asked for.
    pub log: Option<crate::log::LogReport>,
}

/// What live telemetry did in a run (docs/telemetry.md).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct TelemetryReport {
    /// `[telemetry] enabled`.
    pub enabled: bool,
    /// The services' prefix.
    pub prefix: String,
    /// Why publishing did not start (the run went on without it): for
    /// example another live daemon publishing on the same prefix.
    pub error: Option<String>,
    /// What the publisher did.
    pub published: crate::ipc::publish::PublishCounters,
    /// `[telemetry] tuning` (with `enabled`): live tuning was asked for.
    pub tuning: bool,
    /// Why the tuning service did not start (the run went on without it).
    pub tuning_error: Option<String>,
    /// Tuning answers that could not be sent (the client went away first).
    pub tuning_answers_failed: u64,
}

impl TelemetryReport {
    /// The one-line notice of a run's telemetry (for stderr).
    pub fn notice(&self) -> String {
        let tuning = match (&self.tuning_error, self.tuning) {
            (_, false) => String::new(),
            (Some(e), true) => {
                format!("; WARNING: live tuning disabled for this run, control goes on: {e}")
            }
            (None, true) => format!("; live tuning on {}/tune", self.prefix),
        };
        self.stream_notice() + &tuning
    }

    fn stream_notice(&self) -> String {
        match (&self.error, self.enabled) {
            (_, false) => "telemetry off ([telemetry] enabled = false)".to_string(),
            (Some(e), true) => format!(
                "WARNING: telemetry disabled for this run, control goes on: {e} \
                 (another daemon on prefix {:?}? set [telemetry] prefix)",
                self.prefix
            ),
            (None, true) => format!(
                "telemetry: publishing on {}/{{torque,angle,status,events,samples}}",
                self.prefix
            ),
        }
    }
}

/// The node name of a daemon's publisher.
pub const PUBLISHER_NODE: &str = "sbw-daemon";

/// What the publisher needs from the engine and the configuration.
struct PublisherSetup {
    prefix: String,
    motor_constant: f64,
    speed_kmh: f64,
    law: sbw_control::config::Law,
    status_every_ticks: u64,
    /// The log's state, for the status stream (None: no log asked for).
    log: Option<std::sync::Arc<crate::log::LogHealth>>,
}

impl PublisherSetup {
    fn of(
        cfg: &DaemonConfig,
        params: &sbw_model::Params,
        log: Option<std::sync::Arc<crate::log::LogHealth>>,
    ) -> PublisherSetup {
        PublisherSetup {
            prefix: cfg.telemetry.prefix.clone(),
            motor_constant: params.steering_wheel.motor_constant,
            speed_kmh: cfg.speed_kmh,
            law: cfg.control.law,
            status_every_ticks: cfg.status_every_ticks(),
            log,
        }
    }

    /// Opens the publisher (a few tries: a subscriber may be creating the
    /// services at the same moment); the last error otherwise.
    fn open(&self) -> Result<crate::ipc::publish::StreamPublisher, String> {
        let mut last = String::new();
        for attempt in 0..5 {
            if attempt > 0 {
                crate::clock::idle_ms(20);
            }
            let conv = crate::telemetry::samples::Converter::new(
                self.motor_constant,
                self.speed_kmh,
                self.law,
            );
            match crate::ipc::publish::StreamPublisher::open(
                PUBLISHER_NODE,
                &self.prefix,
                conv,
                self.status_every_ticks,
            ) {
                Ok(mut p) => {
                    if let Some(h) = &self.log {
                        p.set_log_health(h.clone());
                    }
                    return Ok(p);
                }
                Err(e) => last = e.to_string(),
            }
        }
        Err(last)
    }
}

/// A design made by live tuning, for the log (the tuning thread sends it).
pub type DesignChange = (crate::tuning::TuneChange, sbw_control::ControlConfig);

/// The log's setup of a configuration (`None`: `[log] enabled` is off).
/// `config_file`: the file the configuration came from (attached).
pub fn log_setup(
    cfg: &DaemonConfig,
    params: &sbw_model::Params,
    source: &str,
    config_file: Option<&std::path::Path>,
) -> Option<crate::log::LogSetup> {
    if !cfg.log.enabled {
        return None;
    }
    Some(crate::log::LogSetup {
        path: crate::log::LogSetup::resolve_path(&cfg.log.path),
        log: cfg.log.clone(),
        source: source.to_string(),
        config_toml: toml::to_string(cfg).unwrap_or_else(|e| format!("# not serialised: {e}")),
        config_file: config_file.map(std::path::Path::to_path_buf),
        preset: cfg.preset.clone(),
        params: *params,
        control: cfg.control,
        dt: cfg.period_ms * 1e-3,
        speed_kmh: cfg.speed_kmh,
        status_every_ticks: cfg.status_every_ticks(),
        health: Default::default(),
    })
}

/// Opens the log of a setup: the logger, or the report of why not (the
/// run goes on without it), and the log's state for the status stream
/// (None: no log asked for).
fn open_log(setup: Option<crate::log::LogSetup>) -> OpenedLog {
    let Some(setup) = setup else {
        return (None, None, None);
    };
    let health = setup.health.clone();
    match crate::log::McapLogger::create(setup) {
        Ok(l) => (Some(l), None, Some(health)),
        Err(e) => (
            None,
            Some(crate::log::LogReport {
                error: Some(format!("{e}; no log for this run, control goes on")),
                ..Default::default()
            }),
            Some(health),
        ),
    }
}

/// [`open_log`]'s answer.
type OpenedLog = (
    Option<crate::log::McapLogger>,
    Option<crate::log::LogReport>,
    Option<std::sync::Arc<crate::log::LogHealth>>,
);

impl RunReport {
    /// The report of an engine after its run.
    pub fn of<W: Drive, A: Drive>(
        engine: &Engine<W, A>,
        stats: &LoopStats,
        realtime: bool,
        rt_problems: Vec<String>,
        events: Vec<Event>,
        telemetry_received: u64,
    ) -> RunReport {
        RunReport {
            state: engine.state(),
            faulted: engine.faulted(),
            reason: engine.exit_reason(),
            counters: engine.counters(),
            stats: stats.summary(),
            realtime,
            rt_problems,
            heap_reserved: 0,
            memory_locked: false,
            events,
            telemetry_received,
            telemetry_high_water: 0,
            notify_failed: 0,
            wheel_bus: engine.wheel().bus_report(),
            axle_bus: engine.axle().bus_report(),
            trace_failed: 0,
            telemetry: TelemetryReport::default(),
            tuning: Vec::new(),
            log: None,
        }
    }
}

/// Opens the trace file of `--trace`.
fn open_trace(
    path: Option<&std::path::Path>,
) -> Result<Option<TraceWriter<std::io::BufWriter<std::fs::File>>>, DaemonError> {
    path.map(|p| {
        std::fs::File::create(p)
            .map(|f| TraceWriter::new(std::io::BufWriter::new(f)))
            .map_err(|error| DaemonError::Trace {
                path: p.display().to_string(),
                error,
            })
    })
    .transpose()
}

/// Drains the record queue into the trace and the log (the consumer's
/// work, on either clock): the records taken; `high_water` keeps the most
/// that were waiting at any pop (the queue fills during a slow drain, not
/// only while the consumer sleeps).
fn drain_records<W: std::io::Write>(
    q: &mut rtrb::Consumer<TickRecord>,
    trace: &mut Option<TraceWriter<W>>,
    log: &mut Option<crate::log::McapLogger>,
    high_water: &mut u64,
) -> u64 {
    let mut n = 0;
    while let Ok(r) = {
        *high_water = (*high_water).max(q.slots() as u64);
        q.pop()
    } {
        if let Some(t) = trace.as_mut() {
            t.row(&r);
        }
        if let Some(l) = log.as_mut() {
            l.record(&r);
        }
        n += 1;
    }
    n
}

/// Runs the same loop on the simulated clock on the calling thread, as fast
/// as the machine can (no real-time set-up, no signals). Deterministic: the
/// same configuration gives the same run, bit for bit.
pub fn run_simulated(
    cfg: &DaemonConfig,
    run_for: f64,
    trace: Option<&std::path::Path>,
) -> Result<RunReport, DaemonError> {
    run_simulated_logged(cfg, run_for, trace, None)
}

/// [`run_simulated`] with the configuration file's path for the log's
/// attachment (`[log] enabled`).
pub fn run_simulated_logged(
    cfg: &DaemonConfig,
    run_for: f64,
    trace: Option<&std::path::Path>,
    config_file: Option<&std::path::Path>,
) -> Result<RunReport, DaemonError> {
    let params = crate::load_preset(&cfg.preset)?;
    let (mut log, log_failed, log_health) =
        open_log(log_setup(cfg, &params, "daemon --sim-clock", config_file));
    let mut trace = open_trace(trace)?;
    // publishing on the simulated clock too (between loop slices, on this
    // thread): the values are the deterministic run's
    let mut telemetry = TelemetryReport {
        enabled: cfg.telemetry.enabled,
        prefix: cfg.telemetry.prefix.clone(),
        ..TelemetryReport::default()
    };
    let mut publisher = None;
    if cfg.telemetry.enabled {
        match PublisherSetup::of(cfg, &params, log_health).open() {
            Ok(p) => publisher = Some(p),
            Err(e) => telemetry.error = Some(e),
        }
    }
    // a CAN side runs in lockstep with its emulator (`sbw motor-sim
    // --lockstep`): the simulated clock over the real bus
    let (mut engine, mut consumers) =
        build_engine(cfg, &params, Some(run_for), true, publisher.is_some())?;
    engine.start()?;
    let stats = Box::new(LoopStats::default());
    let mut clock = InjectClock::new(
        crate::clock::SimClock::new(),
        &cfg.inject_plan("the configuration")?,
    );
    let mut events = Vec::new();
    let mut received = 0u64;
    let mut high_water = 0u64;
    // the loop in slices of one second of loop time (at most the record
    // queue's and the publisher queue's length, so a slice never
    // overflows them), draining the queues in between as the consumer and
    // publisher threads would
    let mut slice = ((1.0 / engine.dt()).round() as u64)
        .min(crate::engine::TELEMETRY_CAPACITY as u64 - 1)
        .max(1);
    if publisher.is_some() {
        slice = slice.min(crate::engine::PUBLISH_CAPACITY as u64 - 1);
    }
    loop {
        run_loop(
            &mut engine,
            &mut clock,
            &SignalsUntil(UntilTick(core::cell::Cell::new(0), slice)),
            &stats,
            &mut |_| {},
        );
        if let Some(l) = &mut log {
            l.set_timing(stats.summary());
        }
        while let Ok(e) = consumers.events.pop() {
            if let Some(l) = &mut log {
                l.event(&e);
            }
            events.push(e);
        }
        received += drain_records(
            &mut consumers.telemetry,
            &mut trace,
            &mut log,
            &mut high_water,
        );
        if let (Some(p), Some(q)) = (&mut publisher, &mut consumers.publish) {
            p.publish_batch(q, || stats.summary());
        }
        if engine.state() == State::Stopped {
            break;
        }
    }
    let mut report = RunReport::of(
        &engine,
        &stats,
        false,
        vec!["simulated clock: no real-time set-up".to_string()],
        events,
        received,
    );
    if let Some(t) = &mut trace {
        t.flush();
        report.trace_failed = t.failed;
    }
    if let Some(p) = &publisher {
        telemetry.published = p.counters.clone();
    }
    report.telemetry = telemetry;
    report.telemetry_high_water = high_water;
    report.log = log.map(crate::log::McapLogger::finish).or(log_failed);
    Ok(report)
}

/// The stop signals ([`SIGNALS`]) and an [`UntilTick`] pause: the
/// simulated clock's loop stops on a signal as the real one does.
pub struct SignalsUntil(pub UntilTick);

impl StopSource for SignalsUntil {
    fn level(&self) -> u32 {
        SIGNALS.load(Ordering::SeqCst)
    }

    fn pause(&self) -> bool {
        self.0.pause()
    }
}

/// Pauses `run_loop` after a number of its ticks (the loop returns before
/// sleeping to the next deadline, without touching the engine; the caller
/// resumes it with another `run_loop`); never asks to stop.
pub struct UntilTick(pub core::cell::Cell<u64>, pub u64);

impl StopSource for UntilTick {
    fn level(&self) -> u32 {
        0
    }

    fn pause(&self) -> bool {
        let n = self.0.get() + 1;
        self.0.set(n);
        n > self.1
    }
}

/// Starts live tuning when the configuration asks for it (`[telemetry]
/// enabled` and `tuning`): links the engine to a new `sbw-tune` thread
/// serving `<prefix>/tune`, which runs until `done` is set and returns
/// the applied changes. `None`: tuning is off.
pub fn start_tuning<W: Drive, A: Drive>(
    cfg: &DaemonConfig,
    params: &sbw_model::Params,
    engine: &mut Engine<W, A>,
    done: std::sync::Arc<core::sync::atomic::AtomicBool>,
    report: &mut TelemetryReport,
    to_log: Option<(
        std::sync::mpsc::Sender<DesignChange>,
        std::sync::Arc<core::sync::atomic::AtomicU64>,
    )>,
) -> Result<Option<std::thread::JoinHandle<crate::tuning::server::ServeReport>>, DaemonError> {
    use crate::tuning::{link, server, Tuner};
    let t = &cfg.telemetry;
    if !(t.enabled && t.tuning) {
        return Ok(None);
    }
    let (outbox, inbox) = link::design_link();
    let svc = server::Service {
        tuner: Tuner::new(params, engine.controller().config(), engine.dt()),
        outbox,
        done,
        clock: crate::clock::Stopwatch::start(),
        changes: Vec::new(),
        // the engine's `Retuned` event is the log line (the consumer prints
        // it); the MCAP log gets the whole new configuration
        on_change: Box::new(move |c, cfg| {
            if let Some((tx, lost)) = &to_log {
                // the logger thread has ended (it takes these until the
                // loop is done): the change is not in the log, counted
                if tx.send((c.clone(), *cfg)).is_err() {
                    lost.fetch_add(1, Ordering::Relaxed);
                }
            }
        }),
        pending: None,
        answers_failed: 0,
    };
    report.tuning = true;
    // a service that does not open (another daemon serves the prefix) is
    // reported, and the run goes on without tuning, as without telemetry
    let handle = match server::spawn(&t.prefix, svc) {
        Ok(h) => h,
        Err(server::ServeError::Ipc(e)) => {
            report.tuning_error = Some(e.to_string());
            return Ok(None);
        }
        Err(e) => return Err(e.into()),
    };
    engine.attach_tuning(inbox);
    Ok(Some(handle))
}

/// Sets its flag when dropped, however the scope ends (an unwinding panic
/// included): releases the threads that wait for it.
struct SetOnDrop(std::sync::Arc<core::sync::atomic::AtomicBool>);

impl Drop for SetOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

/// Called from the consumer thread with the loop's live timing figures.
pub type StatsCallback = Box<dyn Fn(&StatsSummary) + Send>;

/// Runs the daemon on the real clock: a named real-time loop thread
/// (`sbw-rt`), a named consumer thread (`sbw-log`) and, with `[telemetry]
/// enabled`, a named publisher thread (`sbw-pub`, not real-time: it owns
/// every iceoryx2 port and wakes half a period after each of the loop's
/// deadlines to publish what the loop queued). `on_event` is called from
/// the consumer thread for every transition (it may print);
/// `on_stats = Some((every_s, f))` calls `f` with the live timing figures
/// every `every_s` seconds, read lock-free from the loop's histograms, and
/// only while the loop runs: never once it has ended, nor while it ends
/// (the loop thread, after its last tick, waits for a call in progress
/// before it releases its set-up and lets the other threads go;
/// tests/stats_callback.rs);
/// `on_telemetry` is called once, before the loop starts, with the
/// telemetry's state (a publisher that could not open is reported there
/// and the run goes on without telemetry). With `[log] enabled` the
/// `sbw-log` thread writes the MCAP log: `config_file` is the file the
/// configuration came from (attached), `on_log_error` is called once when
/// logging stops on an error.
#[allow(clippy::too_many_arguments)] // one call site per front end; each argument is a hook
pub fn run(
    cfg: &DaemonConfig,
    run_for: Option<f64>,
    on_event: impl Fn(&Event) + Send + 'static,
    on_stats: Option<(f64, StatsCallback)>,
    on_rt_status: impl FnOnce(&crate::rt::RtStatus) -> Result<(), String> + Send + 'static,
    trace: Option<&std::path::Path>,
    on_telemetry: impl FnOnce(&TelemetryReport),
    config_file: Option<&std::path::Path>,
    on_log_error: Option<crate::log::OnError>,
) -> Result<RunReport, DaemonError> {
    // before any allocation of the run and before its threads start, so
    // that the log's and the publisher's memory comes from the reserve
    let heap = (cfg.rt.heap_reserve_mib > 0).then(|| {
        (cfg.rt.heap_reserve_mib as usize)
            .checked_mul(1 << 20)
            .ok_or_else(|| "larger than the address space".to_string())
            .and_then(crate::rt::reserve_heap)
    });
    // the real-time thread reports a refusal with its other set-up problems
    let (heap_reserved, heap_refused) = match heap {
        Some(Ok(bytes)) => (bytes, None),
        Some(Err(e)) => (0, Some(e)),
        None => (0, None),
    };
    let mut trace = open_trace(trace)?;
    let params = crate::load_preset(&cfg.preset)?;
    let plan = cfg.inject_plan("the configuration")?;
    let (mut log, log_failed, log_health) =
        open_log(log_setup(cfg, &params, "daemon", config_file));
    if let (Some(l), Some(f)) = (log.as_mut(), on_log_error) {
        l.set_on_error(f);
    }
    let (design_tx, design_rx) = std::sync::mpsc::channel::<DesignChange>();
    let designs_unlogged = std::sync::Arc::new(core::sync::atomic::AtomicU64::new(0));
    let design_tx = log.is_some().then(|| (design_tx, designs_unlogged.clone()));
    let done = std::sync::Arc::new(core::sync::atomic::AtomicBool::new(false));
    // held by the consumer thread while it takes a statistics sample, and
    // by the loop thread, after its last tick, while it ends the run (its
    // real-time set-up released, `done` set): a sample sees the run whole
    // or not at all, never its threads and descriptors going
    let sampling = std::sync::Arc::new(std::sync::Mutex::new(()));
    let sampling_rt = sampling.clone();
    let stats = std::sync::Arc::new(LoopStats::default());
    let mut telemetry_report = TelemetryReport {
        enabled: cfg.telemetry.enabled,
        prefix: cfg.telemetry.prefix.clone(),
        ..TelemetryReport::default()
    };
    // the publisher thread opens its ports first and says whether it could;
    // then it is handed the engine's queues (none: the engine did not build)
    type PubQueues = crate::engine::PublishConsumers;
    let mut publisher: Option<(
        std::sync::mpsc::Sender<PubQueues>,
        std::thread::JoinHandle<crate::ipc::publish::PublishCounters>,
    )> = None;
    if cfg.telemetry.enabled {
        let setup = PublisherSetup::of(cfg, &params, log_health);
        let period = (cfg.period_ms * 1e6).round() as Nanos;
        let (opened_tx, opened_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let (queues_tx, queues_rx) = std::sync::mpsc::channel::<PubQueues>();
        let (done_pub, stats_pub) = (done.clone(), stats.clone());
        let handle = std::thread::Builder::new()
            .name("sbw-pub".into())
            .spawn(move || {
                let opened = setup.open();
                // the spawner waits for this answer; one it cannot take (it
                // is gone) ends the thread too
                let announced = opened_tx
                    .send(opened.as_ref().map(|_| ()).map_err(Clone::clone))
                    .is_ok();
                let mut p = match opened {
                    Ok(p) if announced => p,
                    _ => return Default::default(),
                };
                let Ok(mut q) = queues_rx.recv() else {
                    return p.counters.clone();
                };
                publish_until_done(&mut p, &mut q, period, &done_pub, &stats_pub);
                p.counters.clone()
            })
            .map_err(DaemonError::Thread)?;
        match opened_rx.recv() {
            Ok(Ok(())) => publisher = Some((queues_tx, handle)),
            Ok(Err(e)) => {
                telemetry_report.error = Some(e);
                let _ = handle.join();
            }
            Err(_) => {
                telemetry_report.error = Some("the publisher thread ended".to_string());
                let _ = handle.join();
            }
        }
    }
    let built = build_engine(cfg, &params, run_for, false, publisher.is_some());
    let (mut engine, consumers) = match built {
        Ok(b) => b,
        Err(e) => {
            // the publisher thread sees its channel close and ends
            if let Some((tx, h)) = publisher {
                drop(tx);
                let _ = h.join();
            }
            return Err(e);
        }
    };
    let rt_cfg = cfg.rt.clone();
    let done_rt = done.clone();
    let tuning = start_tuning(
        cfg,
        &params,
        &mut engine,
        done.clone(),
        &mut telemetry_report,
        design_tx,
    )?;
    on_telemetry(&telemetry_report);
    // however `run` returns, the tuning thread ends
    let _release_tuning = SetOnDrop(done.clone());
    let done_tuning = done.clone();
    let Consumers {
        mut telemetry,
        mut events,
        publish,
    } = consumers;
    let publisher = match (publisher, publish) {
        (Some((tx, h)), Some(q)) => {
            if tx.send(q).is_ok() {
                Some(h)
            } else {
                // the publisher thread ended before the loop started
                telemetry_report.error = Some("the publisher thread ended before the loop".into());
                telemetry_report.published = h.join().unwrap_or_default();
                None
            }
        }
        (Some((tx, h)), None) => {
            drop(tx);
            let _ = h.join();
            None
        }
        _ => None,
    };
    let stats_rt = stats.clone();
    let watchdog = spawn_watchdog(done.clone(), stats.clone())?;
    let logger = std::thread::Builder::new()
        .name("sbw-log".into())
        .spawn(move || {
            let mut got = 0u64;
            let mut high_water = 0u64;
            let mut evs = Vec::new();
            let watch = crate::clock::Stopwatch::start();
            let mut next_report = on_stats.as_ref().map(|(every, _)| *every);
            // systemd (Type=notify): READY once the drives are in closed
            // loop and the loop runs, WATCHDOG while ticks advance,
            // STOPPING when the stop begins; errors are counted, never fatal
            let notifier = crate::notify::Notifier::from_env();
            let mut notify_errors = 0u64;
            let mut count = |r: std::io::Result<()>| {
                if r.is_err() {
                    notify_errors += 1;
                }
            };
            // the designs of applied tuning changes, for the log
            let log_designs = |log: &mut Option<crate::log::McapLogger>| {
                while let Ok((c, cfg)) = design_rx.try_recv() {
                    if let Some(l) = log.as_mut() {
                        l.design(c.generation, c.tick, &cfg, c.key, &c.to);
                    }
                }
            };
            loop {
                let finished = done.load(Ordering::SeqCst);
                // live figures only: once the loop has ended (its thread,
                // the publisher's and the tuning thread's going) no call
                if let (Some(t), Some((every, f)), false) = (next_report, &on_stats, finished) {
                    if watch.elapsed_s() >= t {
                        // (a poisoned lock: a sample panicked; go on)
                        let _live = sampling.lock().unwrap_or_else(|e| e.into_inner());
                        if !done.load(Ordering::SeqCst) {
                            f(&stats.summary());
                        }
                        next_report = Some(t + every);
                    }
                }
                if let Some(l) = &mut log {
                    l.set_timing(stats.summary());
                }
                log_designs(&mut log);
                while let Ok(e) = events.pop() {
                    on_event(&e);
                    if let Some(l) = &mut log {
                        l.event(&e);
                    }
                    // a live-tuning change is no transition
                    if let (Some(n), false) = (&notifier, e.is_retune()) {
                        match e.to {
                            State::Active => {
                                count(n.ready());
                                count(n.status("active"));
                            }
                            State::Fault | State::Stopping => {
                                count(n.stopping());
                                count(n.status(&format!("{}: {}", e.to, e.reason)));
                            }
                            _ => {}
                        }
                    }
                    evs.push(e);
                }
                got += drain_records(&mut telemetry, &mut trace, &mut log, &mut high_water);
                if finished {
                    // a change the tuning thread sent as the loop ended
                    log_designs(&mut log);
                    break;
                }
                crate::clock::idle_ms(20);
            }
            let failed = trace.as_mut().map_or(0, |t| {
                t.flush();
                t.failed
            });
            let log = log.map(crate::log::McapLogger::finish).or(log_failed);
            (got, evs, failed, log, high_water, notify_errors)
        })
        .map_err(DaemonError::Thread)?;
    let rt = std::thread::Builder::new()
        .name("sbw-rt".into())
        .stack_size(1024 * 1024)
        .spawn(move || -> Result<_, DaemonError> {
            // releases the consumer thread however this thread ends (an
            // unwinding panic included)
            let _done = SetOnDrop(done_rt.clone());
            let mut status = crate::rt::setup_current_thread(&rt_cfg);
            if let Some(e) = heap_refused {
                status.problems.push(format!(
                    "heap reserve of {} MiB not made ({e}): the allocator's defaults apply",
                    rt_cfg.heap_reserve_mib
                ));
            }
            if let Err(msg) = on_rt_status(&status) {
                done_rt.store(true, Ordering::SeqCst);
                return Err(DaemonError::NoRealTime(msg));
            }
            let realtime = status.is_rt();
            let problems = status.problems.clone();
            let memory_locked = status.locked;
            let stats = stats_rt;
            if let Err(e) = engine.start() {
                done_rt.store(true, Ordering::SeqCst);
                return Err(e.into());
            }
            let mut clock = InjectClock::new(crate::clock::RealClock, &plan);
            run_loop(&mut engine, &mut clock, &Signals, &stats, &mut |_| {});
            // after the last tick (no tick waits on this lock): a
            // statistics sample in progress ends first, none starts
            // until `done` is set
            let _ending = sampling_rt.lock().unwrap_or_else(|e| e.into_inner());
            drop(status); // releases /dev/cpu_dma_latency
            done_rt.store(true, Ordering::SeqCst);
            Ok((engine, stats, realtime, problems, memory_locked))
        })
        .map_err(DaemonError::Thread)?;
    let joined = rt.join();
    let (received, events, trace_failed, log, high_water, notify_errors) =
        logger.join().unwrap_or_default();
    let watchdog_errors = watchdog.map_or(0, |h| h.join().unwrap_or_default());
    if let Some(h) = publisher {
        telemetry_report.published = h.join().unwrap_or_default();
    }
    done_tuning.store(true, Ordering::SeqCst);
    let served = tuning
        .map(|h| h.join().unwrap_or_default())
        .unwrap_or_default();
    telemetry_report.tuning_answers_failed = served.answers_failed;
    let (engine, stats, realtime, rt_problems, memory_locked) = match joined {
        Ok(r) => r?,
        Err(_) => {
            return Err(DaemonError::Thread(std::io::Error::other(
                "the real-time thread panicked",
            )))
        }
    };
    let mut report = RunReport::of(&engine, &stats, realtime, rt_problems, events, received);
    report.heap_reserved = heap_reserved;
    report.memory_locked = memory_locked;
    report.trace_failed = trace_failed;
    report.telemetry_high_water = high_water;
    report.notify_failed = notify_errors + watchdog_errors;
    report.telemetry = telemetry_report;
    report.tuning = served.changes;
    report.log = log;
    if let Some(l) = report.log.as_mut() {
        l.designs_unlogged = designs_unlogged.load(Ordering::Relaxed);
    }
    Ok(report)
}

/// systemd's watchdog (`WATCHDOG_USEC`), on a thread of its own that does
/// no other I/O: `WATCHDOG=1` every half timeout while the loop's ticks
/// advance, so a stalled disk under the log writer cannot get the daemon
/// killed. None without a watchdog; the thread ends with `done` and
/// returns the notifications that failed.
fn spawn_watchdog(
    done: std::sync::Arc<core::sync::atomic::AtomicBool>,
    stats: std::sync::Arc<LoopStats>,
) -> Result<Option<std::thread::JoinHandle<u64>>, DaemonError> {
    let (Some(n), Some(every)) = (
        crate::notify::Notifier::from_env(),
        crate::notify::watchdog_interval(),
    ) else {
        return Ok(None);
    };
    let every = every.as_secs_f64();
    std::thread::Builder::new()
        .name("sbw-watchdog".into())
        .spawn(move || {
            let watch = crate::clock::Stopwatch::start();
            let (mut next_ping, mut pinged_ticks, mut failed) = (0.0, 0u64, 0u64);
            while !done.load(Ordering::SeqCst) {
                // one latency sample per tick: the tick counter
                let ticks = stats.latency.count();
                if watch.elapsed_s() >= next_ping && ticks > pinged_ticks {
                    failed += u64::from(n.watchdog().is_err());
                    pinged_ticks = ticks;
                    next_ping = watch.elapsed_s() + every;
                }
                crate::clock::idle_ms(10);
            }
            failed
        })
        .map(Some)
        .map_err(DaemonError::Thread)
}

/// The publisher thread's loop: wakes half a period after each of the
/// loop's deadlines (absolute, `clock_nanosleep`; a late wake-up skips to
/// the next), publishes what the loop queued, and after the loop is done
/// publishes the rest.
fn publish_until_done(
    p: &mut crate::ipc::publish::StreamPublisher,
    q: &mut crate::engine::PublishConsumers,
    period: Nanos,
    done: &core::sync::atomic::AtomicBool,
    stats: &LoopStats,
) {
    let mut clock = crate::clock::RealClock;
    let period = period.max(1);
    loop {
        let finished = done.load(Ordering::SeqCst);
        p.publish_batch(q, || stats.summary());
        if finished {
            break;
        }
        let now = clock.now();
        let origin = stats.start_ns.load(Ordering::Relaxed);
        let next = if origin == 0 {
            now + period
        } else {
            // the loop's deadlines are origin + (k + 1) period
            let base = origin + period + period / 2;
            if now < base {
                base
            } else {
                base + ((now - base) / period + 1) * period
            }
        };
        clock.sleep_until(next);
    }
}
