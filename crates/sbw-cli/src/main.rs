//! `sbw`: the command-line front end over `sbw-hil`.
//!
//! This is the only place that uses `anyhow`; every subcommand maps its
//! errors to a message and a non-zero exit code.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

/// Diagnostics that cannot stop the program: std's `eprintln!` panics when
/// stderr cannot be written (a closed pipe, a full disk), and the release
/// profile aborts on panic, so a daemon in Active could die without its
/// ramp. This one writes what it can and counts what it could not
/// ([`STDERR_FAILURES`], in the daemon's JSON report). Every `eprintln!`
/// of this crate is this one.
macro_rules! eprintln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        if writeln!(std::io::stderr(), $($t)*).is_err() {
            $crate::STDERR_FAILURES.fetch_add(1, core::sync::atomic::Ordering::Relaxed);
        }
    }};
}

/// Lines `eprintln!` could not write.
pub(crate) static STDERR_FAILURES: core::sync::atomic::AtomicU64 =
    core::sync::atomic::AtomicU64::new(0);

mod bench_cmd;
mod bench_ipc;
mod can_cmd;
mod daemon_cmd;
mod foxglove_bridge;
mod gains_cmd;
mod log_cmd;
mod model_cmd;
mod observer_cmd;
mod replay_cmd;
mod sim_cmd;
mod soak_cmd;
mod telemetry_cmd;
mod tune_cmd;

/// Steer-by-wire force-feedback control daemon and tools.
#[derive(Debug, Parser)]
#[command(name = "sbw", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print every subsystem's parameters, continuous and discrete
    /// state-space matrices, eigenvalues and steady-state gains.
    Model(model_cmd::ModelArgs),
    /// Print the LQR designs of every Table 4 band: design matrices,
    /// Bryson's Q and R, the gain and the closed-loop poles.
    Gains(gains_cmd::GainsArgs),
    /// The front-axle observer against full-state feedback: estimation and
    /// tracking errors (docs/control.md).
    Observer(observer_cmd::ObserverArgs),
    /// Run a scenario file on the simulated clock: metrics, CSV, figures.
    Sim(sim_cmd::SimArgs),
    /// Benchmarks that print figures.
    Bench(bench_cmd::BenchArgs),
    /// Run the 1 ms real-time loop (simulated plant by default).
    Daemon(daemon_cmd::DaemonArgs),
    /// Check a daemon configuration or print the default one.
    Config(daemon_cmd::ConfigArgs),
    /// Emulate an ODrive axis (the steering-wheel or front-axle motor
    /// model) on a SocketCAN interface.
    MotorSim(can_cmd::MotorSimArgs),
    /// CAN bring-up: decode live traffic, find nodes by heartbeat.
    Can(can_cmd::CanArgs),
    /// Subscribe to a daemon's live streams (iceoryx2): a live view, CSV
    /// rows, drops and receive latency (docs/telemetry.md).
    Telemetry(telemetry_cmd::TelemetryArgs),
    /// Live tuning of a running daemon: `sbw tune KEY VALUE...`, `--list`.
    Tune(tune_cmd::TuneArgs),
    /// Replay an MCAP log's controller inputs and compare every output bit
    /// for bit (docs/logging.md).
    Replay(replay_cmd::ReplayArgs),
    /// MCAP log tools: `info`, `export --csv`, `recover` a file cut short
    /// (docs/logging.md).
    Log(log_cmd::LogArgs),
}

/// Exit codes of every `sbw` subcommand, one table (README, docs/daemon.md).
pub(crate) mod exit {
    /// Success; for the daemon, a clean stop (signal, `--for` elapsed).
    pub(crate) const OK: u8 = 0;
    /// A runtime failure: I/O, a thread, anything not listed below.
    pub(crate) const RUNTIME: u8 = 1;
    /// Bad input: a config, scenario or preset file that does not parse,
    /// or a value out of range (the message names file, key, value, range).
    pub(crate) const BAD_INPUT: u8 = 2;
    /// Stopped on a fault: the torque was ramped to zero and the drives
    /// disabled (`sbw daemon`), or a simulated run faulted (`sbw sim`).
    pub(crate) const FAULT: u8 = 3;
    /// Real-time scheduling required (`--require-rt`) but not available.
    pub(crate) const NO_RT: u8 = 4;
    /// A check failed: a study's expectations (`sbw sim`).
    pub(crate) const CHECK_FAILED: u8 = 5;
    /// A drive could not be reached: a CAN interface that does not open,
    /// a node that sends no heartbeat or encoder estimate, a drive another
    /// process drives.
    pub(crate) const NO_DRIVE: u8 = 6;
    /// No daemon answers: `sbw tune` finds no tuning service under the
    /// prefix (no daemon, or its tuning disabled), or no answer in time.
    pub(crate) const NO_DAEMON: u8 = 7;
    /// A replay differs from its log (`sbw replay`: the first differing
    /// tick and signal are printed), or replayed nothing.
    pub(crate) const REPLAY_DIFFERS: u8 = 8;
    /// Usage: unknown or missing arguments, arguments that do not go
    /// together (sysexits' EX_USAGE).
    pub(crate) const USAGE: u8 = 64;
}

/// An error with its exit code.
#[derive(Debug)]
pub(crate) struct Coded {
    /// The exit code.
    pub(crate) code: u8,
    /// The message.
    pub(crate) message: String,
}

impl core::fmt::Display for Coded {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.message)
    }
}

impl core::error::Error for Coded {}

/// An error that exits with `code`.
pub(crate) fn coded(code: u8, message: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(Coded {
        code,
        message: message.into(),
    })
}

/// The exit code of an engine error: a design or a command kind the
/// configuration asks for is bad input; a drive refusing is a runtime
/// failure.
fn engine_error_code(e: &sbw_hil::engine::EngineError) -> u8 {
    use sbw_hil::engine::EngineError as E;
    match e {
        E::Design(_) | E::Unsupported { .. } => exit::BAD_INPUT,
        E::Enable { .. } => exit::RUNTIME,
    }
}

/// The exit code of a daemon error (`sbw daemon`, `sbw bench loop`).
pub(crate) fn daemon_error_code(e: &sbw_hil::daemon::DaemonError) -> u8 {
    use sbw_hil::daemon::DaemonError as E;
    match e {
        E::Preset(_) | E::Param(_) | E::Config(_) => exit::BAD_INPUT,
        E::Engine(e) => engine_error_code(e),
        E::NoRealTime(_) => exit::NO_RT,
        E::Thread(_) | E::Trace { .. } | E::Tuning(_) => exit::RUNTIME,
        E::CanOpen(_) | E::CanConnect(_) | E::Locked(_) => exit::NO_DRIVE,
    }
}

/// The exit code of a simulated run's error (`sbw sim`, `sbw bench sim`).
fn run_error_code(e: &sbw_study::runner::RunError) -> u8 {
    use sbw_study::{runner::RunError as R, sim::SimError as S};
    match e {
        R::Preset { .. } | R::TooLong { .. } | R::Inject { .. } => exit::BAD_INPUT,
        R::Sim { error, .. } => match error {
            S::Param(_) | S::Design(_) => exit::BAD_INPUT,
            S::Engine(e) => engine_error_code(e),
            S::Step { .. } => exit::RUNTIME,
            S::Fault { .. } => exit::FAULT,
        },
    }
}

/// The exit code of an error: its own, or by what caused it (one table for
/// every subcommand).
fn code_of(e: &anyhow::Error) -> u8 {
    for cause in e.chain() {
        if let Some(c) = cause.downcast_ref::<Coded>() {
            return c.code;
        }
        if let Some(r) = cause.downcast_ref::<sbw_study::runner::RunError>() {
            return run_error_code(r);
        }
        if let Some(d) = cause.downcast_ref::<sbw_hil::daemon::DaemonError>() {
            return daemon_error_code(d);
        }
        // the model's report: a parameter, a design or a numerical failure,
        // all from the preset and the flags
        if cause.is::<sbw_study::inspect::InspectError>() {
            return exit::BAD_INPUT;
        }
        if let Some(e) = cause.downcast_ref::<sbw_study::observer_study::StudyError>() {
            use sbw_study::observer_study::StudyError as E;
            return match e {
                E::Design(_) => exit::BAD_INPUT,
                E::Step { .. } => exit::RUNTIME,
            };
        }
        if cause.is::<sbw_hil::config::ConfigError>()
            || cause.is::<sbw_hil::PresetError>()
            || cause.is::<sbw_model::ParamError>()
            || cause.is::<sbw_control::DesignError>()
        {
            return exit::BAD_INPUT;
        }
    }
    exit::RUNTIME
}

/// Writes text to stdout; a closed pipe (`sbw model | head`) is not an error.
/// The daemon configuration of `--config FILE`, else the built-in default;
/// a file that does not load is printed (file, key, value, range) and is
/// `Err(exit::BAD_INPUT)`.
pub(crate) fn load_config(
    path: Option<&std::path::Path>,
) -> core::result::Result<sbw_hil::config::DaemonConfig, u8> {
    match path {
        Some(p) => sbw_hil::config::DaemonConfig::load(p).map_err(|e| {
            eprintln!("error: {e}");
            exit::BAD_INPUT
        }),
        None => Ok(sbw_hil::config::DaemonConfig::builtin_default()),
    }
}

/// The telemetry prefix of a client (`sbw telemetry`, `sbw tune`):
/// `--prefix`, else the `[telemetry] prefix` of `--config FILE`, else the
/// default; a bad one is printed and is `Err(exit::BAD_INPUT)`.
pub(crate) fn telemetry_prefix(
    prefix: Option<&str>,
    config: Option<&std::path::Path>,
) -> core::result::Result<String, u8> {
    let prefix = match (prefix, config) {
        (Some(p), _) => p.to_string(),
        (None, Some(_)) => load_config(config)?.telemetry.prefix,
        (None, None) => sbw_hil::config::TelemetryConfig::default().prefix,
    };
    if let Some(problem) = sbw_hil::config::TelemetryConfig::prefix_problem(&prefix) {
        eprintln!("error: --prefix: {problem}");
        return Err(exit::BAD_INPUT);
    }
    Ok(prefix)
}

/// `--FLAG`'s value must be finite and positive; otherwise it is printed
/// with the allowed range and is `Err(exit::BAD_INPUT)`.
pub(crate) fn positive(flag: &str, v: f64) -> core::result::Result<(), u8> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        eprintln!("error: --{flag}: value {v} is out of range: expected a finite value > 0");
        Err(exit::BAD_INPUT)
    }
}

pub(crate) fn emit(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

fn main() -> std::process::ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            use clap::error::ErrorKind;
            let code = match e.kind() {
                ErrorKind::DisplayHelp
                | ErrorKind::DisplayVersion
                | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => exit::OK,
                _ => exit::USAGE,
            };
            if e.print().is_err() {
                STDERR_FAILURES.fetch_add(1, core::sync::atomic::Ordering::Relaxed);
            }
            return std::process::ExitCode::from(code);
        }
    };
    // every subcommand ends with its exit code or an error, whose code
    // `code_of` finds
    let ok = |r: Result<()>| r.map(|()| std::process::ExitCode::SUCCESS);
    let result = match &cli.command {
        Command::Daemon(a) => daemon_cmd::daemon(a).context("sbw daemon"),
        Command::Config(a) => daemon_cmd::config(a).context("sbw config"),
        Command::MotorSim(a) => can_cmd::motor_sim(a).context("sbw motor-sim"),
        Command::Can(a) => can_cmd::can(a).context("sbw can"),
        Command::Telemetry(a) => telemetry_cmd::telemetry(a).context("sbw telemetry"),
        Command::Tune(a) => tune_cmd::run(a).context("sbw tune"),
        Command::Model(a) => ok(model_cmd::run(a).context("sbw model")),
        Command::Gains(a) => ok(gains_cmd::run(a).context("sbw gains")),
        Command::Sim(a) => ok(sim_cmd::run(a).context("sbw sim")),
        Command::Observer(a) => ok(observer_cmd::run(a).context("sbw observer")),
        Command::Bench(a) => ok(bench_cmd::run(a).context("sbw bench")),
        Command::Replay(a) => ok(replay_cmd::run(a).context("sbw replay")),
        Command::Log(a) => ok(log_cmd::run(a).context("sbw log")),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(code_of(&e))
        }
    }
}
