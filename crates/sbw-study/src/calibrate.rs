//! Calibration of the paper law's `k_feel` schedule against the EPS
//! reference: for each Table 4 band that has a calibration manoeuvre,
//! the `k_feel` at which the SBW torque has the EPS reference's RMS level
//! (`sbw_over_eps_rms` = 1) on that manoeuvre.
//!
//! Why: Table 4's `k_feel` values were tuned by the paper against its own
//! EPS; against ours they give 1.5-1.6 times the reference's torque at 80
//! and 120 km/h. In steady state the law gives
//! `tau = k/(1+k) (tau_fm + tau_map)` (the steering-wheel motor's own
//! torque closes a loop of gain `k` through `tau_sm`, docs/control.md), so
//! the level grows monotonically with `k` and one root is found by the
//! secant method, started at Table 4's value and at the value the
//! `k/(1+k)` proportionality predicts.
//!
//! The manoeuvres ([`MANOEUVRES`]) are sines, not the paper's double lane
//! changes on which the calibrated schedule is then judged
//! (`tests/scenarios/kfeel_calibrated.toml`): a calibration that only fits
//! the runs it is checked on would prove nothing. Band 0 (0-30 km/h) is not
//! calibrated: at 10 km/h the linear single-track model without kingpin
//! jacking torque has no self-centring (docs/reproduction.md), so the
//! reference's level there says nothing about feel; it keeps Table 4's
//! value.

use crate::{
    runner::{self, RunError},
    scenario::{RunSpec, Study},
};

/// The calibration manoeuvres, one run per calibrated band (the run's name
/// is `band<i>`): a 0.5 Hz sine reaching about 0.4 g on the linear tyre, at
/// a speed inside the band (80 and 120 km/h, the speeds of the paper's
/// manoeuvres).
pub const MANOEUVRES: &str = r#"
description = "k_feel calibration manoeuvres: 0.5 Hz sines inside Table 4's bands 1 and 2"

[defaults]
duration_s = 6.0

[[run]]
name = "band1"
speed_kmh = 80.0
input = { kind = "sine", amplitude_deg = 45.0, frequency_hz = 0.5, start_s = 0.5 }

[[run]]
name = "band2"
speed_kmh = 120.0
input = { kind = "sine", amplitude_deg = 20.0, frequency_hz = 0.5, start_s = 0.5 }
"#;

/// Stop when `|ratio - 1|` is below this: a thousandth of the level, ten
/// times finer than the 0.9-1.1 band the schedule is judged by.
pub const RATIO_TOLERANCE: f64 = 1e-3;

/// Most secant steps.
pub const MAX_ITERATIONS: usize = 12;

/// The result for one band.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct BandCalibration {
    /// Table 4 band index.
    pub band: usize,
    /// Speed of its manoeuvre, km/h.
    pub speed_kmh: f64,
    /// Table 4's k_feel.
    pub table4_k_feel: f64,
    /// `sbw_over_eps_rms` with Table 4's k_feel.
    pub table4_ratio: f64,
    /// The calibrated k_feel.
    pub k_feel: f64,
    /// `sbw_over_eps_rms` with it.
    pub ratio: f64,
    /// Runs taken (each a full simulation).
    pub runs: usize,
}

/// Why a calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// A run failed.
    #[error(transparent)]
    Run(#[from] RunError),
    /// The manoeuvres did not parse (a bug).
    #[error(transparent)]
    Scenario(#[from] crate::scenario::ScenarioError),
    /// A run did not produce the ratio (no EPS reference, no torque).
    #[error("run `{0}`: no sbw_over_eps_rms metric")]
    NoRatio(String),
    /// No k_feel in the allowed range reaches the level.
    #[error(
        "band {band}: k_feel {k_feel} gives sbw_over_eps_rms {ratio} after {runs} runs: \
         expected a k_feel in [0.1, 1] with a ratio within {RATIO_TOLERANCE} of 1"
    )]
    NoRoot {
        /// Band.
        band: usize,
        /// The last k_feel tried.
        k_feel: f64,
        /// Its ratio.
        ratio: f64,
        /// Runs taken.
        runs: usize,
    },
}

fn ratio(spec: &RunSpec, k_feel: f64) -> Result<f64, CalibrateError> {
    let mut s = spec.clone();
    s.k_feel = Some(k_feel);
    let out = runner::run(&s, std::path::Path::new("."))?;
    out.metrics
        .get("sbw_over_eps_rms")
        .copied()
        .ok_or_else(|| CalibrateError::NoRatio(s.name.clone()))
}

/// Calibrates every band of [`MANOEUVRES`] on `preset` (a built-in name or
/// a path) at `period_ms`.
pub fn calibrate_k_feel(
    preset: &str,
    period_ms: f64,
) -> Result<Vec<BandCalibration>, CalibrateError> {
    let study = Study::parse(MANOEUVRES, "k_feel calibration", std::path::Path::new("."))?;
    let table4 = sbw_control::schedule::Schedule::default();
    let mut out = Vec::new();
    for mut spec in study.runs {
        spec.preset = preset.to_string();
        spec.period_ms = period_ms;
        let band: usize = spec.name.trim_start_matches("band").parse().unwrap_or(0);
        let k0 = table4.cells[band].k_feel;
        let r0 = ratio(&spec, k0)?;
        // k/(1+k) proportional to the level
        let g = k0 / (1.0 + k0) / r0;
        let mut k1 = (g / (1.0 - g)).clamp(0.1, 1.0);
        let (mut ka, mut ra) = (k0, r0);
        let mut r1 = ratio(&spec, k1)?;
        let mut runs = 2;
        while (r1 - 1.0).abs() > RATIO_TOLERANCE {
            if runs >= MAX_ITERATIONS || r1 == ra {
                return Err(CalibrateError::NoRoot {
                    band,
                    k_feel: k1,
                    ratio: r1,
                    runs,
                });
            }
            let k2 = (k1 - (r1 - 1.0) * (k1 - ka) / (r1 - ra)).clamp(0.1, 1.0);
            (ka, ra) = (k1, r1);
            k1 = k2;
            r1 = ratio(&spec, k1)?;
            runs += 1;
        }
        out.push(BandCalibration {
            band,
            speed_kmh: spec.speed_kmh,
            table4_k_feel: k0,
            table4_ratio: r0,
            k_feel: k1,
            ratio: r1,
            runs,
        });
    }
    Ok(out)
}
