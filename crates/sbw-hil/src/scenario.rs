//! Scenario files: scripted manoeuvres for the simulated closed loop.
//!
//! A file is a *study*: shared `[defaults]`, one or more `[[run]]` tables
//! (each a complete scenario once merged with the defaults), and optional
//! `[[expect]]` tables that state what the runs must show. Everything is
//! validated before anything runs; an error names the file, the key (as a
//! dotted path such as `run[1].speed_kmh`), the value and the allowed range.
//! The schema is documented in `docs/scenarios.md`.

use sbw_control::ControlConfig;
use sbw_model::{deg_to_rad, eps::WheelMotion};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Highest scenario speed, km/h: the paper's V_max.
pub const V_MAX_KMH: f64 = 120.0;

/// Lowest scenario speed, km/h: the single-track model's 0.5 m/s, rounded up.
pub const MIN_KMH: f64 = 2.0;

/// Which controller variant runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// Fixed LQR gains (no scheduling), the paper's "LQR".
    Lqr,
    /// LQR with Table 4 gain scheduling, the paper's "LQR + GS".
    #[default]
    LqrGs,
}

/// A driver input profile. Angles in degrees, times in seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Profile {
    /// A smooth step (raised-cosine rise over `rise_s`).
    Step {
        /// Final angle.
        amplitude_deg: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
        /// Rise time of the raised-cosine edge.
        #[serde(default = "default_rise")]
        rise_s: f64,
    },
    /// A sine `A sin(2 pi f (t - start))` from `start_s` (0 before), its
    /// amplitude faded in over `fade_s` with a raised cosine so the wheel
    /// does not start with a jump in rate.
    Sine {
        /// Amplitude.
        amplitude_deg: f64,
        /// Frequency, Hz.
        frequency_hz: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
        /// Fade-in time of the amplitude.
        #[serde(default = "default_fade")]
        fade_s: f64,
    },
    /// A double lane change: a lane change of `period_s` (out to the next
    /// lane and straight), a dwell of `dwell_s`, then the mirror (back).
    /// Each lane change is `A (sin x - sin(2x)/2) / (3 sqrt(3)/4)`,
    /// `x = 2 pi t / period`: peak `A`, and angle, rate and acceleration
    /// all zero at its ends, so it starts and stops without a jerk.
    DoubleLaneChange {
        /// Amplitude.
        amplitude_deg: f64,
        /// Length of one lane change, s.
        period_s: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
        /// Straight driving between the two lane changes, s.
        #[serde(default)]
        dwell_s: f64,
    },
    /// A ramp at `rate_deg_s` from `start_s` until `max_deg`, then held.
    Ramp {
        /// Rate.
        rate_deg_s: f64,
        /// Final angle.
        max_deg: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
    },
    /// Linear interpolation through `[t, deg]` points (held after the last).
    Table {
        /// The points, ascending time.
        points: Vec<[f64; 2]>,
    },
    /// Driver hand torque through `[t, Nm]` points (linear, held after).
    HandTorque {
        /// The points, ascending time.
        points: Vec<[f64; 2]>,
    },
    /// Steer to `angle_deg` with a smooth edge of `rise_s`, hold, then let
    /// go at `release_s` (hands off): returnability.
    Release {
        /// Angle held before release.
        angle_deg: f64,
        /// Rise time.
        #[serde(default = "default_rise")]
        rise_s: f64,
        /// Release time.
        release_s: f64,
    },
}

fn default_rise() -> f64 {
    0.05
}

fn default_fade() -> f64 {
    0.5
}

fn default_period_ms() -> f64 {
    1.0
}

fn default_mu() -> f64 {
    1.0
}

fn default_true() -> bool {
    true
}

fn default_encoder() -> u32 {
    2000
}

fn default_preset() -> String {
    crate::preset::DEFAULT_PRESET.to_string()
}

/// What the driver does at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriverCommand {
    /// Hold this wheel motion.
    Angle(WheelMotion),
    /// Apply this hand torque, Nm.
    Torque(f64),
}

/// Smooth step 0 -> 1 over `[0, rise]` (raised cosine) with derivatives.
fn smooth_step(t: f64, rise: f64) -> (f64, f64, f64) {
    if t <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if t >= rise || rise <= 0.0 {
        (1.0, 0.0, 0.0)
    } else {
        let w = core::f64::consts::PI / rise;
        (
            0.5 * (1.0 - (w * t).cos()),
            0.5 * w * (w * t).sin(),
            0.5 * w * w * (w * t).cos(),
        )
    }
}

fn interp(points: &[[f64; 2]], t: f64) -> (f64, f64) {
    match points {
        [] => (0.0, 0.0),
        [p] => (p[1], 0.0),
        _ => {
            if t <= points[0][0] {
                return (points[0][1], 0.0);
            }
            for w in points.windows(2) {
                if t < w[1][0] {
                    let slope = (w[1][1] - w[0][1]) / (w[1][0] - w[0][0]);
                    return (w[0][1] + slope * (t - w[0][0]), slope);
                }
            }
            (points[points.len() - 1][1], 0.0)
        }
    }
}

impl Profile {
    /// The driver command at time `t` (analytic derivatives).
    pub fn at(&self, t: f64) -> DriverCommand {
        let motion = |a: f64, r: f64, acc: f64| {
            DriverCommand::Angle(WheelMotion {
                angle: deg_to_rad(a),
                rate: deg_to_rad(r),
                acceleration: deg_to_rad(acc),
            })
        };
        match self {
            Profile::Step {
                amplitude_deg,
                start_s,
                rise_s,
            } => {
                let (s, ds, dds) = smooth_step(t - start_s, *rise_s);
                motion(amplitude_deg * s, amplitude_deg * ds, amplitude_deg * dds)
            }
            Profile::Sine {
                amplitude_deg,
                frequency_hz,
                start_s,
                fade_s,
            } => {
                if t < *start_s {
                    return motion(0.0, 0.0, 0.0);
                }
                let w = 2.0 * core::f64::consts::PI * frequency_hz;
                let tau = t - start_s;
                let x = w * tau;
                let (e, de, dde) = smooth_step(tau, *fade_s);
                let a = *amplitude_deg;
                motion(
                    a * e * x.sin(),
                    a * (de * x.sin() + e * w * x.cos()),
                    a * (dde * x.sin() + 2.0 * de * w * x.cos() - e * w * w * x.sin()),
                )
            }
            Profile::DoubleLaneChange {
                amplitude_deg,
                period_s,
                start_s,
                dwell_s,
            } => {
                let w = 2.0 * core::f64::consts::PI / period_s;
                let tau = t - start_s;
                let (sign, x) = if tau < 0.0 {
                    (0.0, 0.0)
                } else if tau < *period_s {
                    (1.0, tau)
                } else if tau < period_s + dwell_s {
                    (0.0, 0.0)
                } else if tau < 2.0 * period_s + dwell_s {
                    (-1.0, tau - period_s - dwell_s)
                } else {
                    (0.0, 0.0)
                };
                // sin x - sin(2x)/2, normalized to a peak of 1
                let a = sign * amplitude_deg * 4.0 / (3.0 * 3f64.sqrt());
                let y = w * x;
                motion(
                    a * (y.sin() - 0.5 * (2.0 * y).sin()),
                    a * w * (y.cos() - (2.0 * y).cos()),
                    a * w * w * (-y.sin() + 2.0 * (2.0 * y).sin()),
                )
            }
            Profile::Ramp {
                rate_deg_s,
                max_deg,
                start_s,
            } => {
                let tau = t - start_s;
                if tau <= 0.0 {
                    motion(0.0, 0.0, 0.0)
                } else {
                    let a = rate_deg_s * tau;
                    if a.abs() >= max_deg.abs() {
                        motion(*max_deg, 0.0, 0.0)
                    } else {
                        motion(a, *rate_deg_s, 0.0)
                    }
                }
            }
            Profile::Table { points } => {
                let (a, r) = interp(points, t);
                motion(a, r, 0.0)
            }
            Profile::HandTorque { points } => DriverCommand::Torque(interp(points, t).0),
            Profile::Release {
                angle_deg,
                rise_s,
                release_s,
            } => {
                if t >= *release_s {
                    DriverCommand::Torque(0.0)
                } else {
                    let (s, ds, dds) = smooth_step(t, *rise_s);
                    motion(angle_deg * s, angle_deg * ds, angle_deg * dds)
                }
            }
        }
    }

    /// The release time, if the profile lets go of the wheel.
    pub fn release_time(&self) -> Option<f64> {
        match self {
            Profile::Release { release_s, .. } => Some(*release_s),
            _ => None,
        }
    }
}

/// One fully specified run (defaults merged in).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Run name, unique in the file.
    pub name: String,
    /// Parameter preset: built-in name or TOML path (relative to the file).
    #[serde(default = "default_preset")]
    pub preset: String,
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Road friction.
    #[serde(default = "default_mu")]
    pub mu: f64,
    /// Duration, s.
    pub duration_s: f64,
    /// Period, ms.
    #[serde(default = "default_period_ms")]
    pub period_ms: f64,
    /// Controller variant.
    #[serde(default)]
    pub controller: Variant,
    /// Whether the compensation torques are on.
    #[serde(default = "default_true")]
    pub compensation: bool,
    /// Override of k_feel for every band and the fixed gains (a
    /// steering-feel gain sweep), within the paper's range 0.1-1.
    #[serde(default)]
    pub k_feel: Option<f64>,
    /// Encoder counts per turn (0: ideal).
    #[serde(default = "default_encoder")]
    pub encoder_counts: u32,
    /// Run the EPS reference alongside.
    #[serde(default = "default_true")]
    pub eps: bool,
    /// The driver input.
    pub input: Profile,
}

/// A trend or bound a study must show.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Expect {
    /// `metric` of `run` lies in `[min, max]` (either optional).
    Bound {
        /// Run name.
        run: String,
        /// Metric name.
        metric: String,
        /// Lower bound.
        #[serde(default)]
        min: Option<f64>,
        /// Upper bound.
        #[serde(default)]
        max: Option<f64>,
        /// Set when our model is known not to reproduce this claim: the
        /// reason. The verdict is reported, not enforced.
        #[serde(default)]
        differs: Option<String>,
    },
    /// `metric` strictly increases along `runs`.
    Increasing {
        /// Metric name.
        metric: String,
        /// Run names in order.
        runs: Vec<String>,
        /// Set when our model is known not to reproduce this claim: the
        /// reason. The verdict is reported, not enforced.
        #[serde(default)]
        differs: Option<String>,
    },
    /// `metric` of `lower` is below that of `higher` (by `margin` at least).
    Less {
        /// Metric name.
        metric: String,
        /// The run that must be lower.
        lower: String,
        /// The run that must be higher.
        higher: String,
        /// Required margin (absolute), default 0.
        #[serde(default)]
        margin: f64,
        /// Set when our model is known not to reproduce this claim: the
        /// reason. The verdict is reported, not enforced.
        #[serde(default)]
        differs: Option<String>,
    },
    /// `metric` of `run` divided by that of `base` lies in `[min, max]`.
    Ratio {
        /// Metric name.
        metric: String,
        /// Numerator run.
        run: String,
        /// Denominator run.
        base: String,
        /// Lower bound.
        min: f64,
        /// Upper bound.
        max: f64,
        /// Set when our model is known not to reproduce this claim: the
        /// reason. The verdict is reported, not enforced.
        #[serde(default)]
        differs: Option<String>,
    },
}

/// A parsed and validated study.
#[derive(Debug, Clone, PartialEq)]
pub struct Study {
    /// Where it came from (for messages).
    pub source: String,
    /// Directory for relative preset paths.
    pub dir: std::path::PathBuf,
    /// Description.
    pub description: String,
    /// Figure layout for `--plot`.
    pub figure: Figure,
    /// The runs.
    pub runs: Vec<RunSpec>,
    /// Expectations.
    pub expect: Vec<Expect>,
}

/// Which figure `--plot` draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Figure {
    /// Steering torque and angle against time, and torque against angle.
    #[default]
    TorqueAngle,
    /// Wheel synchronization: steering, front-axle motor and road-wheel
    /// angles against time.
    WheelSync,
    /// Feedback-torque terms against time.
    Terms,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStudy {
    #[serde(default)]
    description: String,
    #[serde(default)]
    figure: Figure,
    #[serde(default)]
    defaults: Option<toml::Table>,
    run: Vec<toml::Table>,
    #[serde(default)]
    expect: Vec<Expect>,
}

/// A scenario error: file, key, and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{source_name}: {key}: {message}")]
pub struct ScenarioError {
    /// File.
    pub source_name: String,
    /// Dotted key path.
    pub key: String,
    /// What is wrong (value and allowed range).
    pub message: String,
}

fn err(source: &str, key: impl Into<String>, message: impl Into<String>) -> ScenarioError {
    ScenarioError {
        source_name: source.to_string(),
        key: key.into(),
        message: message.into(),
    }
}

fn check_range(source: &str, key: String, v: f64, lo: f64, hi: f64) -> Result<(), ScenarioError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(err(
            source,
            key,
            format!("value {v} is out of range: expected a finite value in [{lo}, {hi}]"),
        ))
    }
}

impl RunSpec {
    fn validate(&self, source: &str, ix: usize) -> Result<(), ScenarioError> {
        let k = |f: &str| format!("run[{ix}].{f}");
        check_range(source, k("speed_kmh"), self.speed_kmh, MIN_KMH, V_MAX_KMH)?;
        check_range(source, k("mu"), self.mu, 0.05, 2.0)?;
        check_range(source, k("duration_s"), self.duration_s, 1e-3, 3600.0)?;
        check_range(source, k("period_ms"), self.period_ms, 0.1, 20.0)?;
        let ticks = self.duration_s / (self.period_ms * 1e-3);
        if (ticks - ticks.round()).abs() > 1e-6 * ticks.max(1.0) {
            return Err(err(
                source,
                k("duration_s"),
                format!(
                    "value {} is not a whole number of periods of {} ms",
                    self.duration_s, self.period_ms
                ),
            ));
        }
        if let Some(kf) = self.k_feel {
            check_range(source, k("k_feel"), kf, 0.1, 1.0)?;
        }
        check_range(
            source,
            k("encoder_counts"),
            self.encoder_counts as f64,
            0.0,
            1e7,
        )?;
        self.validate_profile(source, &format!("run[{ix}].input"))
    }

    /// Checks the input profile; errors name keys under `prefix`.
    pub fn validate_profile(&self, source: &str, prefix: &str) -> Result<(), ScenarioError> {
        let ki = |f: &str| format!("{prefix}.{f}");
        let angle = |f: &str, v: f64| check_range(source, ki(f), v, -405.0, 405.0);
        let time = |f: &str, v: f64| check_range(source, ki(f), v, 0.0, 3600.0);
        match &self.input {
            Profile::Step {
                amplitude_deg,
                start_s,
                rise_s,
            } => {
                angle("amplitude_deg", *amplitude_deg)?;
                time("start_s", *start_s)?;
                check_range(source, ki("rise_s"), *rise_s, 1e-3, 60.0)?;
            }
            Profile::Sine {
                amplitude_deg,
                frequency_hz,
                start_s,
                fade_s,
            } => {
                check_range(source, ki("fade_s"), *fade_s, 0.0, 3600.0)?;
                angle("amplitude_deg", *amplitude_deg)?;
                check_range(source, ki("frequency_hz"), *frequency_hz, 1e-3, 20.0)?;
                time("start_s", *start_s)?;
            }
            Profile::DoubleLaneChange {
                amplitude_deg,
                period_s,
                start_s,
                dwell_s,
            } => {
                angle("amplitude_deg", *amplitude_deg)?;
                check_range(source, ki("period_s"), *period_s, 0.1, 60.0)?;
                time("start_s", *start_s)?;
                time("dwell_s", *dwell_s)?;
            }
            Profile::Ramp {
                rate_deg_s,
                max_deg,
                start_s,
            } => {
                check_range(source, ki("rate_deg_s"), *rate_deg_s, -2000.0, 2000.0)?;
                angle("max_deg", *max_deg)?;
                time("start_s", *start_s)?;
                if rate_deg_s * max_deg < 0.0 {
                    return Err(err(
                        source,
                        ki("max_deg"),
                        "must have the sign of rate_deg_s".to_string(),
                    ));
                }
            }
            Profile::Table { points } | Profile::HandTorque { points } => {
                if points.is_empty() {
                    return Err(err(
                        source,
                        ki("points"),
                        "needs at least one [t, value] point",
                    ));
                }
                let is_torque = matches!(self.input, Profile::HandTorque { .. });
                let mut prev = f64::NEG_INFINITY;
                for (j, p) in points.iter().enumerate() {
                    check_range(source, ki(&format!("points[{j}][0]")), p[0], 0.0, 3600.0)?;
                    if p[0] <= prev {
                        return Err(err(
                            source,
                            ki(&format!("points[{j}][0]")),
                            format!("time {} must be greater than the previous {prev}", p[0]),
                        ));
                    }
                    prev = p[0];
                    if is_torque {
                        check_range(source, ki(&format!("points[{j}][1]")), p[1], -100.0, 100.0)?;
                    } else {
                        angle(&format!("points[{j}][1]"), p[1])?;
                    }
                }
            }
            Profile::Release {
                angle_deg,
                rise_s,
                release_s,
            } => {
                angle("angle_deg", *angle_deg)?;
                check_range(source, ki("rise_s"), *rise_s, 1e-3, 60.0)?;
                check_range(
                    source,
                    ki("release_s"),
                    *release_s,
                    *rise_s,
                    self.duration_s,
                )?;
            }
        }
        Ok(())
    }

    /// The controller configuration for this run.
    pub fn control_config(&self) -> ControlConfig {
        let mut cfg = ControlConfig {
            scheduling: match self.controller {
                Variant::Lqr => sbw_control::config::Scheduling::Fixed,
                Variant::LqrGs => sbw_control::config::Scheduling::Table4,
            },
            ..Default::default()
        };
        cfg.compensation.enabled = self.compensation;
        if let Some(kf) = self.k_feel {
            for c in &mut cfg.schedule.cells {
                c.k_feel = kf;
            }
            cfg.fixed.k_feel = kf;
        }
        cfg
    }

    /// Number of ticks.
    pub fn ticks(&self) -> u64 {
        (self.duration_s / (self.period_ms * 1e-3)).round() as u64
    }
}

fn merge(base: &toml::Table, over: &toml::Table) -> toml::Table {
    let mut out = base.clone();
    for (k, v) in over {
        match (out.get_mut(k), v) {
            // `input` is replaced whole, never merged key by key
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) if k != "input" => {
                *b = merge(b, o);
            }
            _ => {
                out.insert(k.clone(), v.clone());
            }
        }
    }
    out
}

impl Expect {
    /// The documented reason this claim does not reproduce, if any.
    pub fn differs(&self) -> Option<&str> {
        match self {
            Expect::Bound { differs, .. }
            | Expect::Increasing { differs, .. }
            | Expect::Less { differs, .. }
            | Expect::Ratio { differs, .. } => differs.as_deref(),
        }
    }
}

impl Study {
    /// Parses and validates study text.
    pub fn parse(text: &str, source: &str, dir: &Path) -> Result<Study, ScenarioError> {
        let raw: RawStudy =
            toml::from_str(text).map_err(|e| err(source, "(file)", e.to_string().trim_end()))?;
        if raw.run.is_empty() {
            return Err(err(source, "run", "at least one [[run]] is required"));
        }
        let defaults = raw.defaults.unwrap_or_default();
        let mut runs: Vec<RunSpec> = Vec::new();
        for (i, r) in raw.run.iter().enumerate() {
            let merged = merge(&defaults, r);
            let spec: RunSpec =
                toml::Value::Table(merged)
                    .try_into()
                    .map_err(|e: toml::de::Error| {
                        err(source, format!("run[{i}]"), e.to_string().trim_end())
                    })?;
            spec.validate(source, i)?;
            if runs.iter().any(|o| o.name == spec.name) {
                return Err(err(
                    source,
                    format!("run[{i}].name"),
                    format!("duplicate run name `{}`", spec.name),
                ));
            }
            runs.push(spec);
        }
        let names: Vec<&str> = runs.iter().map(|r| r.name.as_str()).collect();
        for (i, e) in raw.expect.iter().enumerate() {
            let check = |n: &String| {
                if names.contains(&n.as_str()) {
                    Ok(())
                } else {
                    Err(err(
                        source,
                        format!("expect[{i}]"),
                        format!("unknown run `{n}` (runs: {})", names.join(", ")),
                    ))
                }
            };
            match e {
                Expect::Bound { run, min, max, .. } => {
                    check(run)?;
                    if min.is_none() && max.is_none() {
                        return Err(err(
                            source,
                            format!("expect[{i}]"),
                            "a bound needs `min`, `max` or both",
                        ));
                    }
                }
                Expect::Increasing { runs, .. } => {
                    for r in runs {
                        check(r)?;
                    }
                }
                Expect::Less { lower, higher, .. } => {
                    check(lower)?;
                    check(higher)?;
                }
                Expect::Ratio { run, base, .. } => {
                    check(run)?;
                    check(base)?;
                }
            }
        }
        Ok(Study {
            source: source.to_string(),
            dir: dir.to_path_buf(),
            description: raw.description,
            figure: raw.figure,
            runs,
            expect: raw.expect,
        })
    }

    /// Loads and validates a study file.
    pub fn load(path: &Path) -> Result<Study, ScenarioError> {
        let source = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| err(&source, "(file)", format!("cannot read: {e}")))?;
        Study::parse(&text, &source, path.parent().unwrap_or(Path::new(".")))
    }
}
