//! `sbw`: the command-line front end over `sbw-hil`.
//!
//! This is the only place that uses `anyhow`; every subcommand maps its
//! errors to a message and a non-zero exit code.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

mod bench_cmd;
mod daemon_cmd;
mod gains_cmd;
mod model_cmd;
mod sim_cmd;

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
    /// Run a scenario file on the simulated clock: metrics, CSV, figures.
    Sim(sim_cmd::SimArgs),
    /// Benchmarks that print figures.
    Bench(bench_cmd::BenchArgs),
    /// Run the 1 ms real-time loop (simulated plant by default).
    Daemon(daemon_cmd::DaemonArgs),
    /// Check a daemon configuration or print the default one.
    Config(daemon_cmd::ConfigArgs),
}

/// Writes text to stdout; a closed pipe (`sbw model | head`) is not an error.
pub(crate) fn emit(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let coded = match &cli.command {
        Command::Daemon(a) => Some(daemon_cmd::daemon(a).context("sbw daemon")),
        Command::Config(a) => Some(daemon_cmd::config(a).context("sbw config")),
        _ => None,
    };
    if let Some(r) = coded {
        return match r {
            Ok(code) => code,
            Err(e) => {
                eprintln!("error: {e:#}");
                std::process::ExitCode::from(daemon_cmd::exit::RUNTIME)
            }
        };
    }
    let result: Result<()> = match cli.command {
        Command::Daemon(_) | Command::Config(_) => Ok(()),
        Command::Model(a) => model_cmd::run(&a).context("sbw model"),
        Command::Gains(a) => gains_cmd::run(&a).context("sbw gains"),
        Command::Sim(a) => sim_cmd::run(&a).context("sbw sim"),
        Command::Bench(a) => bench_cmd::run(&a).context("sbw bench"),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
