//! The scenario runner: runs each scenario through the daemon's own engine
//! and loop on the simulated clock ([`crate::sim::Simulation`]), as fast as
//! it can, and collects records, metrics and the verdicts of a study's
//! expectations.

use crate::{
    metrics::{self, Metrics},
    scenario::{Expect, RunSpec, Study},
    sim::{SimError, SimOptions, Simulation, TickRecord},
};
use std::io::Write;

/// The result of one run.
#[derive(Debug, Clone)]
pub struct RunOutput {
    /// The run.
    pub spec: RunSpec,
    /// One record per tick.
    pub records: Vec<TickRecord>,
    /// The metrics.
    pub metrics: Metrics,
    /// The MCAP log ([`run_logged`]), when one was asked for.
    pub log: Option<sbw_hil::log::LogReport>,
    /// The fault a run with injected faults ended in (its records stop
    /// there); `None` for a run that ran to its end.
    pub fault: Option<RunFault>,
}

/// The fault a run with injected faults ended in.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RunFault {
    /// When the engine stopped, s.
    pub t_s: f64,
    /// Why (the engine's reason).
    pub reason: sbw_hil::engine::Reason,
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The preset did not load.
    #[error("run `{run}`: {error}")]
    Preset {
        /// Run name.
        run: String,
        /// Error.
        error: sbw_hil::preset::PresetError,
    },
    /// Too many ticks to keep the records in memory.
    #[error(
        "run `{run}`: duration_s {duration_s} at period_ms {period_ms} is {ticks} ticks: \
         expected at most {MAX_RUN_TICKS} ticks (sbw sim keeps a run's records in memory; \
         sbw daemon --sim-clock --scenario FILE --run {run} streams it)"
    )]
    TooLong {
        /// Run name.
        run: String,
        /// Its duration, s.
        duration_s: f64,
        /// Its period, ms.
        period_ms: f64,
        /// Its ticks.
        ticks: u64,
    },
    /// The run's injected faults are not valid.
    #[error("run `{run}`: {error}")]
    Inject {
        /// Run name.
        run: String,
        /// Error.
        error: sbw_hil::config::ConfigError,
    },
    /// The closed loop could not be built or stepped.
    #[error("run `{run}`: {error}")]
    Sim {
        /// Run name.
        run: String,
        /// Error.
        error: SimError,
    },
}

/// The most ticks of one run of [`run`]: its records stay in memory for
/// the metrics, the CSV and the figures (at most 1 GiB of them: a test
/// checks it).
pub const MAX_RUN_TICKS: u64 = 1_000_000;

/// Runs one scenario. Presets named by a relative path are looked up next
/// to the study file.
pub fn run(spec: &RunSpec, dir: &std::path::Path) -> Result<RunOutput, RunError> {
    run_logged(spec, dir, None)
}

/// [`run`], logging the engine's records to the MCAP file `log` through
/// the daemon's writer ([`sbw_hil::log::McapLogger`], docs/logging.md). A
/// log that cannot be written is reported in [`RunOutput::log`]; the run
/// goes on.
pub fn run_logged(
    spec: &RunSpec,
    dir: &std::path::Path,
    log: Option<&std::path::Path>,
) -> Result<RunOutput, RunError> {
    if spec.ticks() > MAX_RUN_TICKS {
        return Err(RunError::TooLong {
            run: spec.name.clone(),
            duration_s: spec.duration_s,
            period_ms: spec.period_ms,
            ticks: spec.ticks(),
        });
    }
    let preset = if sbw_hil::preset::BUILTIN_PRESETS
        .iter()
        .any(|(n, _)| *n == spec.preset)
    {
        spec.preset.clone()
    } else {
        dir.join(&spec.preset).display().to_string()
    };
    let params = sbw_hil::load_preset(&preset).map_err(|error| RunError::Preset {
        run: spec.name.clone(),
        error,
    })?;
    let mut opts = SimOptions::new(spec.speed_kmh, spec.mu, spec.period_ms * 1e-3);
    opts.eps = spec.eps;
    opts.sensors.steering_wheel.sensors.encoder_counts = spec.encoder_counts;
    // checked when the study was loaded; checked again, never unchecked
    opts.inject =
        sbw_hil::inject::Plan::check(&spec.inject, &spec.name, "inject").map_err(|e| {
            RunError::Inject {
                run: spec.name.clone(),
                error: e,
            }
        })?;
    let sim_err = |error| RunError::Sim {
        run: spec.name.clone(),
        error,
    };
    let mut sim = Simulation::new(&params, &spec.control_config(), spec.input.clone(), opts)
        .map_err(sim_err)?;
    let mut logger = None;
    let mut log_report = None;
    if let Some(path) = log {
        let setup = sbw_hil::log::LogSetup {
            path: path.to_path_buf(),
            log: sbw_hil::log::LogConfig::default(),
            source: "sim".to_string(),
            config_toml: toml::to_string(spec).unwrap_or_else(|e| format!("# not serialised: {e}")),
            config_file: None,
            preset: spec.preset.clone(),
            params,
            control: spec.control_config(),
            dt: spec.period_ms * 1e-3,
            speed_kmh: spec.speed_kmh,
            // the daemon's default status period (`[telemetry]`)
            status_every_ticks: ((sbw_hil::config::TelemetryConfig::default().status_every_ms
                / spec.period_ms)
                .round() as u64)
                .max(1),
            health: Default::default(),
        };
        match sbw_hil::log::McapLogger::create(setup) {
            Ok(l) => logger = Some(l),
            Err(e) => {
                log_report = Some(sbw_hil::log::LogReport {
                    error: Some(e.to_string()),
                    ..Default::default()
                })
            }
        }
    }
    let mut records = Vec::with_capacity(spec.ticks() as usize);
    let result = sim.run_with(spec.ticks(), |r, rec| {
        records.push(*r);
        if let Some(l) = &mut logger {
            l.record(rec);
        }
    });
    if let Some(mut l) = logger {
        for e in sim.take_events() {
            l.event(&e);
        }
        log_report = Some(l.finish());
    }
    // a run with injected faults may end in a fault: that is its result
    // (the records up to the stop, the fault and its timing as metrics);
    // any other fault is the run's failure
    let fault = match result {
        Ok(()) => None,
        Err(SimError::Fault { t, reason }) if !spec.inject.is_empty() => {
            Some(RunFault { t_s: t, reason })
        }
        Err(e) => return Err(sim_err(e)),
    };
    let mut metrics = metrics::compute(&records, &spec.input, 0.2);
    if let Some(f) = fault {
        let first = spec
            .inject
            .iter()
            .map(|i| i.at_s)
            .fold(f64::INFINITY, f64::min);
        metrics.insert("fault_t_s", f.t_s);
        // from the first injected fault to the first tick the controller
        // latched a fault or the engine left Active (the stop, when no
        // record shows it first)
        let active = sbw_hil::engine::State::Active as u8;
        let reacted = records
            .iter()
            .find(|r| r.t > first && (r.state != active || !r.control.faults.is_empty()))
            .map_or(f.t_s, |r| r.t);
        metrics.insert(
            "fault_after_injection_ticks",
            ((reacted - first) / (spec.period_ms * 1e-3)).round(),
        );
    }
    if let sbw_hil::backend::sim::driver::Profile::Step { start_s, .. } = spec.input {
        // wheel synchronization: road wheels against their final target
        let t: Vec<f64> = records.iter().map(|r| r.t).collect();
        let y: Vec<f64> = records.iter().map(|r| r.road.road_wheel_angle).collect();
        if let Some(last) = records.last() {
            let target = last.control.road_wheel_target;
            if let Some((rise, os, _)) = metrics::step_response(&t, &y, target, start_s) {
                metrics.insert("road_wheel_rise_time_s", rise);
                metrics.insert("road_wheel_overshoot_pct", os);
            }
            if target != 0.0 {
                metrics.insert(
                    "road_wheel_steady_state_error_pct",
                    (1.0 - last.road.road_wheel_angle / target) * 100.0,
                );
                // how far the road wheels ever run ahead of their own target
                // (the steering wheel's own overshoot, the driver's, excluded)
                let ahead = records
                    .iter()
                    .map(|r| (r.road.road_wheel_angle - r.control.road_wheel_target) / target)
                    .fold(0.0f64, f64::max);
                metrics.insert("road_wheel_tracking_overshoot_pct", ahead * 100.0);
            }
            if last.steering_angle != 0.0 {
                metrics.insert(
                    "motor_angle_per_steering_angle",
                    last.road.motor_angle / last.steering_angle,
                );
                metrics.insert(
                    "road_wheel_per_steering_angle",
                    last.road.road_wheel_angle / last.steering_angle,
                );
            }
        }
    }
    Ok(RunOutput {
        spec: spec.clone(),
        records,
        metrics,
        log: log_report,
        fault,
    })
}

/// A checked expectation.
#[derive(Debug, Clone)]
pub struct Verdict {
    /// What was expected, in words.
    pub what: String,
    /// Whether it held.
    pub ok: bool,
    /// The documented reason it is known not to reproduce (then `ok` is
    /// reported but not enforced).
    pub differs: Option<String>,
}

impl Verdict {
    /// Whether this verdict fails the study: a plain expectation that did
    /// not hold, or a documented difference that no longer differs (it now
    /// holds: news, to be looked at and the fixture updated, never a silent
    /// pass).
    pub fn fails(&self) -> bool {
        match self.differs {
            None => !self.ok,
            Some(_) => self.ok,
        }
    }
}

fn metric(outs: &[RunOutput], run: &str, name: &str) -> Result<f64, String> {
    let o = outs
        .iter()
        .find(|o| o.spec.name == run)
        .ok_or_else(|| format!("no run `{run}`"))?;
    o.metrics
        .get(name)
        .copied()
        .ok_or_else(|| format!("run `{run}` has no metric `{name}`"))
}

/// Evaluates the study's expectations against its runs.
pub fn check(study: &Study, outs: &[RunOutput]) -> Vec<Verdict> {
    let mut v = Vec::new();
    for e in &study.expect {
        let r: Result<Verdict, String> = (|| {
            Ok(match e {
                Expect::Bound {
                    run,
                    metric: mname,
                    min,
                    max,
                    ..
                } => {
                    let x = metric(outs, run, mname)?;
                    let ok = min.is_none_or(|m| x >= m) && max.is_none_or(|m| x <= m);
                    Verdict {
                        what: format!(
                            "{run}.{mname} = {x:.6} in [{}, {}]",
                            min.map_or("-inf".to_string(), |m| m.to_string()),
                            max.map_or("inf".to_string(), |m| m.to_string())
                        ),
                        ok,
                        differs: None,
                    }
                }
                Expect::Increasing {
                    metric: mname,
                    runs,
                    ..
                } => {
                    let xs: Result<Vec<f64>, String> =
                        runs.iter().map(|r| metric(outs, r, mname)).collect();
                    let xs = xs?;
                    let ok = xs.windows(2).all(|w| w[1] > w[0]);
                    Verdict {
                        what: format!(
                            "{mname} increases along {}: {}",
                            runs.join(", "),
                            xs.iter()
                                .map(|x| format!("{x:.4}"))
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                        ok,
                        differs: None,
                    }
                }
                Expect::Less {
                    metric: mname,
                    lower,
                    higher,
                    margin,
                    ..
                } => {
                    let a = metric(outs, lower, mname)?;
                    let b = metric(outs, higher, mname)?;
                    Verdict {
                        what: format!(
                            "{mname}: {lower} ({a:.4}) < {higher} ({b:.4}) by {margin} at least"
                        ),
                        ok: a + margin < b,
                        differs: None,
                    }
                }
                Expect::Ratio {
                    metric: mname,
                    run,
                    base,
                    min,
                    max,
                    ..
                } => {
                    let a = metric(outs, run, mname)?;
                    let b = metric(outs, base, mname)?;
                    let q = a / b;
                    Verdict {
                        what: format!("{mname}: {run}/{base} = {q:.4} in [{min}, {max}]"),
                        ok: q >= *min && q <= *max,
                        differs: None,
                    }
                }
            })
        })();
        // a missing metric or run is a fixture error: it fails even where a
        // known difference is documented
        let verdict = match r {
            Ok(mut v) => {
                v.differs = e.differs().map(str::to_string);
                v
            }
            Err(msg) => Verdict {
                what: msg,
                ok: false,
                differs: None,
            },
        };
        v.push(verdict);
    }
    v
}

/// The CSV header (units in the names).
pub const CSV_HEADER: &str =
    "t_s,angle_ref_deg,steering_angle_deg,steering_rate_rad_s,hand_torque_nm,\
motor_torque_nm,tau_total_nm,tau_map_nm,tau_sm_nm,tau_fm_nm,tau_rms_nm,tau_damp_nm,tau_inertia_nm,\
k_feel,steering_current_a,steering_voltage_v,front_axle_command,front_axle_motor_angle_deg,\
front_axle_current_a,road_wheel_angle_deg,road_wheel_target_deg,yaw_rate_rad_s,sideslip_rad,\
lateral_acc_m_s2,aligning_torque_nm,eps_driver_torque_nm,eps_lateral_acc_m_s2,eps_road_wheel_deg,\
road_wheel_estimate_deg,road_torque_estimate_nm,faults";

/// Writes the records as CSV (one row per tick; `{:e}`-free plain decimal
/// with enough digits to round-trip).
pub fn write_csv(w: &mut impl Write, recs: &[TickRecord]) -> std::io::Result<()> {
    writeln!(w, "{CSV_HEADER}")?;
    for r in recs {
        let c = &r.control;
        let t = &c.terms;
        let vals = [
            r.t,
            r.angle_ref.to_degrees(),
            r.steering_angle.to_degrees(),
            r.steering_rate,
            r.hand_torque,
            c.motor_torque,
            t.tau_total,
            t.tau_map,
            t.tau_sm,
            t.tau_fm,
            t.tau_rms,
            t.tau_damp,
            t.tau_inertia,
            t.k_feel,
            r.steering_current,
            c.steering_voltage,
            c.front_axle_command,
            r.road.motor_angle.to_degrees(),
            r.road.motor_current,
            r.road.road_wheel_angle.to_degrees(),
            c.road_wheel_target.to_degrees(),
            r.road.yaw_rate,
            r.road.sideslip,
            r.road.lateral_acceleration,
            r.road.aligning_torque,
            r.eps.driver_torque,
            r.eps.lateral_acceleration,
            r.eps.road_wheel_angle.to_degrees(),
            c.estimate.road_wheel_angle.to_degrees(),
            c.estimate.road_torque,
        ];
        let mut line = String::with_capacity(512);
        for v in vals {
            line.push_str(&format!("{v:?},"));
        }
        line.push_str(&c.faults.0.to_string());
        writeln!(w, "{line}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_too_long_to_keep_in_memory_is_refused_before_it_allocates() {
        // the bound keeps the records of the longest allowed run under 1 GiB
        let record = core::mem::size_of::<crate::sim::TickRecord>() as u64;
        assert!(MAX_RUN_TICKS * record <= 1 << 30, "{record} B per record");
        let text = "[[run]]\nname = \"long\"\nspeed_kmh = 80.0\nduration_s = 3600.0\n\
                    period_ms = 0.1\nencoder_counts = 3600\n\
                    input = { kind = \"step\", amplitude_deg = 15.0, \
                    start_s = 0.5, rise_s = 0.05 }\n";
        let study =
            match crate::scenario::Study::parse(text, "long.toml", std::path::Path::new(".")) {
                Ok(s) => s,
                Err(e) => panic!("{e}"),
            };
        let e = run(&study.runs[0], std::path::Path::new("."))
            .map(|_| ())
            .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("duration_s 3600 at period_ms 0.1 is 36000000 ticks")
                && msg.contains("at most 1000000 ticks"),
            "{msg}"
        );
    }
}
