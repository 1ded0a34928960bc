//! `sbw daemon` and `sbw config`.

use anyhow::Result;
use sbw_hil::config::{DaemonConfig, DEFAULT_CONFIG};
use sbw_hil::daemon;
use std::path::PathBuf;
use std::process::ExitCode;

use crate::exit;

/// Arguments of `sbw daemon`.
#[derive(Debug, clap::Args)]
pub(crate) struct DaemonArgs {
    /// Daemon configuration (TOML). Without it, the built-in default: both
    /// sides simulated, a virtual driver weaving the wheel.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stop cleanly after this many seconds.
    #[arg(long = "for")]
    run_for: Option<f64>,
    /// Drive the simulated wheel with a scenario file's run (its preset,
    /// speed, friction, period, encoder and input; it stops after the run's
    /// duration unless `--for` says otherwise). The first run unless
    /// `--run` names one.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// The run of `--scenario` to use.
    #[arg(long)]
    run: Option<String>,
    /// Refuse to run without real-time scheduling.
    #[arg(long)]
    require_rt: bool,
    /// Print the exit report as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Print the loop's timing figures every this many seconds while running.
    #[arg(long)]
    report_every: Option<f64>,
    /// Run the same loop on the simulated clock, as fast as possible, on
    /// this thread (needs `--for` or `--scenario`); a CAN side runs in
    /// lockstep with `sbw motor-sim --lockstep` (docs/can.md).
    #[arg(long)]
    sim_clock: bool,
    /// Write every tick's record as CSV to this file (from the consumer
    /// thread; the loop never waits for it).
    #[arg(long)]
    trace: Option<PathBuf>,
    /// Log the run to this MCAP file (docs/logging.md; turns `[log]` on
    /// with this path; the loop never waits for it).
    #[arg(long, value_name = "FILE.mcap")]
    log: Option<PathBuf>,
    /// Run the configuration's or the scenario run's injected faults
    /// (`[[inject]]`, docs/safety.md) on the real clock too: without this
    /// flag a configuration that injects faults runs only with
    /// `--sim-clock`, so a test setting never reaches a bench by mistake.
    #[arg(long)]
    inject_faults: bool,
}

/// Arguments of `sbw config`.
#[derive(Debug, clap::Args)]
pub(crate) struct ConfigArgs {
    #[command(subcommand)]
    what: ConfigWhat,
}

#[derive(Debug, clap::Subcommand)]
enum ConfigWhat {
    /// Validate a configuration file without running it.
    Check {
        /// The file.
        file: PathBuf,
    },
    /// Print the built-in default configuration.
    Default,
}

pub(crate) fn config(a: &ConfigArgs) -> Result<ExitCode> {
    match &a.what {
        ConfigWhat::Default => {
            crate::emit(DEFAULT_CONFIG)?;
            Ok(ExitCode::SUCCESS)
        }
        ConfigWhat::Check { file } => match DaemonConfig::load(file) {
            Ok(cfg) => {
                let mut text = format!("{}: ok\n", file.display());
                for (iface, load) in cfg.bus_loads() {
                    text += &format!(
                        "  {iface}: worst-case bus load {:.1} % (docs/can.md, the bus budget)\n",
                        100.0 * load
                    );
                }
                crate::emit(&text)?;
                Ok(ExitCode::SUCCESS)
            }
            Err(e) => {
                eprintln!("error: {e}");
                Ok(ExitCode::from(exit::BAD_INPUT))
            }
        },
    }
}

pub(crate) fn daemon(a: &DaemonArgs) -> Result<ExitCode> {
    let mut cfg = match crate::load_config(a.config.as_deref()) {
        Ok(c) => c,
        Err(code) => return Ok(ExitCode::from(code)),
    };
    let mut run_for = a.run_for;
    if a.run.is_some() && a.scenario.is_none() {
        eprintln!("error: --run names a run of a scenario file: it needs --scenario FILE");
        return Ok(ExitCode::from(exit::USAGE));
    }
    if let Some(path) = &a.scenario {
        match apply_scenario(
            &mut cfg,
            path,
            a.run.as_deref(),
            a.config.is_some(),
            "sbw daemon",
        ) {
            Ok(secs) => run_for = run_for.or(Some(secs)),
            Err(code) => return Ok(ExitCode::from(code)),
        }
    }
    if let Some(Err(code)) = run_for.map(|s| crate::positive("for", s)) {
        return Ok(ExitCode::from(code));
    }
    if a.require_rt {
        cfg.rt.require_rt = true;
    }
    if let Some(p) = &a.log {
        cfg.log.enabled = true;
        cfg.log.path = p.display().to_string();
        if let Some((key, message)) = cfg.log.problem() {
            eprintln!("error: --log: log.{key}: {message}");
            return Ok(ExitCode::from(exit::BAD_INPUT));
        }
    }
    if !cfg.inject.is_empty() {
        if !a.sim_clock && !a.inject_faults {
            eprintln!(
                "error: inject: the configuration injects {} fault(s) ([[inject]] or the \
                 scenario run's inject list, docs/safety.md): a test setting; it runs with \
                 --sim-clock, or on the real clock with --inject-faults",
                cfg.inject.len()
            );
            return Ok(ExitCode::from(exit::BAD_INPUT));
        }
        eprintln!(
            "sbw daemon: INJECTING {} FAULT(S) (docs/safety.md): a fault this run reports \
             may be an injected one",
            cfg.inject.len()
        );
    }
    let require = cfg.rt.require_rt;
    let lock_memory = cfg.rt.lock_memory;
    if a.sim_clock {
        let Some(secs) = run_for else {
            eprintln!("error: --sim-clock needs --for SECONDS or --scenario");
            return Ok(ExitCode::from(exit::USAGE));
        };
        // the same signals as on the real clock: a ramp, never a default death
        daemon::install_signal_handlers();
        return match daemon::run_simulated_logged(
            &cfg,
            secs,
            a.trace.as_deref(),
            a.config.as_deref(),
        ) {
            Ok(r) => finish(a, r),
            Err(e) => {
                eprintln!("error: {e}");
                Ok(ExitCode::from(crate::daemon_error_code(&e)))
            }
        };
    }
    daemon::install_signal_handlers();
    eprintln!(
        "sbw daemon: preset {}, {} km/h, period {} ms, steering wheel {}, front axle {}{}",
        cfg.preset,
        cfg.speed_kmh,
        cfg.period_ms,
        cfg.steering_wheel.backend.name(),
        cfg.front_axle.backend.name(),
        run_for.map(|s| format!(", for {s} s")).unwrap_or_default()
    );
    if let Some(s) = a.report_every {
        if !(s.is_finite() && s >= 0.1) {
            eprintln!(
                "error: --report-every: value {s} is out of range: expected a finite value >= 0.1"
            );
            return Ok(ExitCode::from(exit::BAD_INPUT));
        }
    }
    let on_stats: Option<(f64, daemon::StatsCallback)> =
        a.report_every.map(|every| {
            let f: daemon::StatsCallback = Box::new(|s| {
                eprintln!(
                    "sbw daemon: {} ticks; wake-up p50/p99/max {:.0}/{:.0}/{:.0} us; compute p99 {:.0} us",
                    s.wake_latency.count,
                    s.wake_latency.p50_us,
                    s.wake_latency.p99_us,
                    s.wake_latency.max_us,
                    s.compute.p99_us
                )
            });
            (every, f)
        });
    let result = daemon::run(
        &cfg,
        run_for,
        |e| match e.reason {
            sbw_hil::engine::Reason::Retuned { generation, key } => eprintln!(
                "sbw daemon: tick {}: tuned {key} (design generation {generation})",
                e.tick
            ),
            _ => eprintln!("sbw daemon: {}", transition(e)),
        },
        on_stats,
        move |st| {
            if require && st.is_rt() && !st.locked && lock_memory {
                return Err(format!("memory not locked: {}", st.problems.join("; ")));
            }
            if st.is_rt() {
                eprintln!(
                    "sbw daemon: real-time: SCHED_FIFO on, memory locked {}, pinned {}, dma latency held {}",
                    st.locked,
                    st.pinned,
                    st.dma_latency.is_some()
                );
                for p in &st.problems {
                    eprintln!("sbw daemon: warning: {p}");
                }
                Ok(())
            } else if require {
                Err(st.problems.join("; "))
            } else {
                eprintln!(
                    "sbw daemon: WARNING: no real-time privileges, running at normal priority:"
                );
                for p in &st.problems {
                    eprintln!("sbw daemon:   {p}");
                }
                Ok(())
            }
        },
        a.trace.as_deref(),
        |t| eprintln!("sbw daemon: {}", t.notice()),
        a.config.as_deref(),
        Some(Box::new(|e: &str| {
            eprintln!("sbw daemon: WARNING: log: {e}")
        })),
    );
    let report = match result {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(ExitCode::from(crate::daemon_error_code(&e)));
        }
    };
    finish(a, report)
}

/// Applies a scenario file's run to a configuration (its preset, speed,
/// friction, period, encoder and input, and its controller choices:
/// scheduling, compensation, `k_feel`); returns the run's duration, or the exit code of an error
/// (already printed). `who` prefixes the notice.
pub(crate) fn apply_scenario(
    cfg: &mut DaemonConfig,
    path: &std::path::Path,
    run: Option<&str>,
    from_config: bool,
    who: &str,
) -> Result<f64, u8> {
    let study = match sbw_study::scenario::Study::load(path) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return Err(exit::BAD_INPUT);
        }
    };
    let Some((ix, spec)) = (match run {
        Some(n) => study.runs.iter().enumerate().find(|(_, r)| r.name == n),
        None => study.runs.iter().enumerate().next(),
    }) else {
        let names: Vec<&str> = study.runs.iter().map(|r| r.name.as_str()).collect();
        eprintln!(
            "error: {}: --run: value `{}` is not a run of the file: expected one of {}",
            path.display(),
            run.unwrap_or_default(),
            names.join(", ")
        );
        return Err(exit::BAD_INPUT);
    };
    cfg.preset = if sbw_hil::BUILTIN_PRESETS
        .iter()
        .any(|(n, _)| *n == spec.preset)
    {
        spec.preset.clone()
    } else {
        study.dir.join(&spec.preset).display().to_string()
    };
    cfg.speed_kmh = spec.speed_kmh;
    cfg.mu = spec.mu;
    cfg.period_ms = spec.period_ms;
    cfg.sim.steering_wheel.sensors.encoder_counts = spec.encoder_counts;
    cfg.driver.input = spec.input.clone();
    cfg.inject = spec.inject.clone();
    // the scenario's controller choices (scheduling, compensation, k_feel)
    // over the configuration's [control] section, which keeps the rest
    // (actuation, observer, envelope)
    let from_run = spec.control_config();
    cfg.control.scheduling = from_run.scheduling;
    cfg.control.compensation.enabled = from_run.compensation.enabled;
    cfg.control.schedule = from_run.schedule;
    cfg.control.fixed = from_run.fixed;
    eprintln!(
        "{who}: scenario {} run {}: overrides {}preset, speed_kmh, mu, period_ms, \
         sim.steering_wheel.encoder_counts, driver.input, inject and control.scheduling, \
         control.compensation.enabled, control.schedule, control.fixed",
        path.display(),
        spec.name,
        if from_config { "the config's " } else { "" },
    );
    // the run's period and controller choices meet the configuration's
    // other settings (the CAN bus budget and rates depend on the period)
    if let Err(e) = cfg.check(&format!(
        "{} with {}",
        cfg_source(from_config),
        path.display()
    )) {
        if e.key == "preset" {
            // the preset is the run's: name its key in the scenario file
            eprintln!("error: {}: run[{ix}].preset: {}", path.display(), e.message);
        } else {
            eprintln!("error: {e}");
        }
        return Err(exit::BAD_INPUT);
    }
    Ok(spec.duration_s)
}

/// A transition in words: `tick 12: active -> fault (controller fault:
/// input out of range)`; a live-tuning change says what was tuned.
fn transition(e: &sbw_hil::engine::Event) -> String {
    if e.from == e.to {
        format!("tick {}: {}", e.tick, e.reason)
    } else {
        format!("tick {}: {} -> {} ({})", e.tick, e.from, e.to, e.reason)
    }
}

fn cfg_source(from_config: bool) -> &'static str {
    if from_config {
        "the configuration"
    } else {
        "builtin:default"
    }
}

fn finish(a: &DaemonArgs, report: daemon::RunReport) -> Result<ExitCode> {
    if a.sim_clock {
        eprintln!("sbw daemon: {}", report.telemetry.notice());
        for e in &report.events {
            eprintln!("sbw daemon: {}", transition(e));
        }
    }
    let s = &report.stats;
    eprintln!(
        "sbw daemon: stopped ({}), {} ticks, {} skipped, {} overruns; wake-up latency p50/p99/p99.9/max {:.0}/{:.0}/{:.0}/{:.0} us; compute p50/p99/p99.9/max {:.0}/{:.0}/{:.0}/{:.1} us",
        report
            .reason
            .map_or_else(|| "no reason recorded".to_string(), |r| r.to_string()),
        report.counters.ticks,
        report.counters.skipped,
        report.counters.overruns,
        s.wake_latency.p50_us,
        s.wake_latency.p99_us,
        s.wake_latency.p999_us,
        s.wake_latency.max_us,
        s.compute.p50_us,
        s.compute.p99_us,
        s.compute.p999_us,
        s.compute.max_us,
    );
    for b in report.wheel_bus.iter().chain(report.axle_bus.iter()) {
        let c = &b.counters;
        eprintln!(
            "sbw daemon: {} ({} node {}): rx {} frames, {} ignored, {} bad, {} error frames; tx {} frames, {} failed; sensor-to-command latency p50/p99/max {:.0}/{:.0}/{:.0} us",
            b.drive, b.interface, b.node_id, c.rx_frames, c.rx_ignored, c.rx_bad, c.error_frames,
            c.tx_frames, c.tx_failed, b.latency.p50_us, b.latency.p99_us, b.latency.max_us
        );
    }
    if report.trace_failed > 0 {
        eprintln!(
            "sbw daemon: warning: {} trace rows could not be written",
            report.trace_failed
        );
    }
    if let Some(l) = &report.log {
        match &l.error {
            Some(e) => eprintln!("sbw daemon: WARNING: log: {e}"),
            None => eprintln!(
                "sbw daemon: log: {} ({} records, {} messages, {} records dropped)",
                l.files.join(", "),
                l.records,
                l.messages,
                l.dropped
            ),
        }
    }
    if a.json {
        let doc = serde_json::json!({
            "log": report.log,
            "stderr_failures": crate::STDERR_FAILURES.load(core::sync::atomic::Ordering::Relaxed),
            "wheel_bus": report.wheel_bus,
            "axle_bus": report.axle_bus,
            "trace_failed": report.trace_failed,
            "state": report.state,
            "faulted": report.faulted,
            "reason": report.reason,
            "counters": report.counters,
            "stats": report.stats,
            "realtime": report.realtime,
            "rt_problems": report.rt_problems,
            "events": report.events,
            "telemetry_received": report.telemetry_received,
            "telemetry_high_water": report.telemetry_high_water,
            "notify_failed": report.notify_failed,
            "telemetry": report.telemetry,
            "tuning": report.tuning,
        });
        crate::emit(&(serde_json::to_string_pretty(&doc)? + "\n"))?;
    }
    Ok(ExitCode::from(if report.faulted {
        exit::FAULT
    } else {
        exit::OK
    }))
}
