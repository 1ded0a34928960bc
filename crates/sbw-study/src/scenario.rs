//! Scenario files: scripted manoeuvres for the simulated closed loop.
//!
//! A file is a *study*: shared `[defaults]`, one or more `[[run]]` tables
//! (each a complete scenario once merged with the defaults), and optional
//! `[[expect]]` tables that state what the runs must show. Everything is
//! validated before anything runs; an error names the file, the key (as a
//! dotted path such as `run[1].speed_kmh`), the value and the allowed range.
//! The schema is documented in `docs/scenarios.md`.

use sbw_control::ControlConfig;
use sbw_hil::backend::sim::driver::check_range;
pub use sbw_hil::backend::sim::driver::{DriverCommand, DriverParams, Profile};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub use sbw_hil::config::{MIN_KMH, V_MAX_KMH};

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

impl Variant {
    /// The file's name of it (`"lqr"`, `"lqr_gs"`).
    pub fn name(self) -> &'static str {
        match self {
            Variant::Lqr => "lqr",
            Variant::LqrGs => "lqr_gs",
        }
    }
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
    sbw_hil::preset::DEFAULT_PRESET.to_string()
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
    /// Override of each Table 4 band's k_feel, cells 0, 1, 2 (a calibrated
    /// schedule, `sbw gains --calibrate-k-feel`), each within 0.1-1; not
    /// with `k_feel`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_feel_bands: Option<[f64; 3]>,
    /// Encoder counts per turn (0: ideal).
    #[serde(default = "default_encoder")]
    pub encoder_counts: u32,
    /// Run the EPS reference alongside.
    #[serde(default = "default_true")]
    pub eps: bool,
    /// The driver input.
    pub input: Profile,
    /// Faults injected into the run (docs/safety.md); none unless given.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inject: Vec<sbw_hil::inject::InjectSpec>,
    /// A daemon configuration file (relative to the study file) whose
    /// `[control]` the run starts from: the law, its gains, the envelope
    /// (`controller`, `compensation`, `k_feel` and `k_feel_bands` apply on
    /// top; its other sections are not used).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
    /// The `[control]` of `config`, loaded when the study is.
    #[serde(skip)]
    pub control_base: Option<ControlConfig>,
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

/// A scenario error: file, key, and what is wrong (the runtime's field
/// error, so profile validation is shared with the daemon config).
pub type ScenarioError = sbw_hil::config::ConfigError;

fn err(source: &str, key: impl Into<String>, message: impl Into<String>) -> ScenarioError {
    ScenarioError {
        source_name: source.to_string(),
        key: key.into(),
        message: message.into(),
    }
}

impl RunSpec {
    fn validate(&self, source: &str, ix: usize) -> Result<(), ScenarioError> {
        let k = |f: &str| format!("run[{ix}].{f}");
        // a run's name becomes a file name (`--out`, `--plot`): no path
        let ok = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
        if self.name.is_empty()
            || self.name.len() > 64
            || self.name.starts_with('.')
            || !self.name.chars().all(ok)
        {
            return Err(err(
                source,
                k("name"),
                format!(
                    "value {:?} is not allowed: expected 1 to 64 characters of A-Z a-z 0-9 _ - ., \
                     not starting with '.' (a run's name names its output files)",
                    self.name
                ),
            ));
        }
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
        if let Some(bands) = self.k_feel_bands {
            if self.k_feel.is_some() {
                return Err(err(
                    source,
                    k("k_feel_bands"),
                    "is given with k_feel: expected one of the two (k_feel sets every band)",
                ));
            }
            for (j, kf) in bands.iter().enumerate() {
                check_range(source, k(&format!("k_feel_bands[{j}]")), *kf, 0.1, 1.0)?;
            }
        }
        // the studies run the angle-jump check at the default rate
        sbw_hil::backend::sim::sensors::check_encoder_counts(
            source,
            &k("encoder_counts"),
            self.encoder_counts,
            Some((
                sbw_hil::config::DEFAULT_MAX_WHEEL_RATE_DEG_S,
                self.period_ms,
            )),
        )?;
        sbw_hil::inject::Plan::check(&self.inject, source, &k("inject"))?;
        self.input
            .validate(source, &format!("run[{ix}].input"), self.duration_s)
    }

    /// The controller configuration for this run.
    pub fn control_config(&self) -> ControlConfig {
        let mut cfg = ControlConfig {
            scheduling: match self.controller {
                Variant::Lqr => sbw_control::config::Scheduling::Fixed,
                Variant::LqrGs => sbw_control::config::Scheduling::Table4,
            },
            ..self.control_base.unwrap_or_default()
        };
        cfg.compensation.enabled = self.compensation;
        if let Some(kf) = self.k_feel {
            for c in &mut cfg.schedule.cells {
                c.k_feel = kf;
            }
            cfg.fixed.k_feel = kf;
        }
        if let Some(bands) = self.k_feel_bands {
            for (c, kf) in cfg.schedule.cells.iter_mut().zip(bands) {
                c.k_feel = kf;
            }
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
        let raw: RawStudy = toml::from_str(text)
            .map_err(|e| err(source, "", sbw_hil::input::toml_error(text, &e)))?;
        if raw.run.is_empty() {
            return Err(err(source, "run", "at least one [[run]] is required"));
        }
        let defaults = raw.defaults.unwrap_or_default();
        let mut runs: Vec<RunSpec> = Vec::new();
        for (i, r) in raw.run.iter().enumerate() {
            // a key's error names where the key is written: the run, or
            // `[defaults]` when the run takes it from there
            let at = |path: &str| {
                let top = path.split(['.', '[']).next().unwrap_or(path);
                if !r.contains_key(top) && defaults.contains_key(top) {
                    format!("defaults.{path}")
                } else {
                    format!("run[{i}].{path}")
                }
            };
            let merged = merge(&defaults, r);
            let spec: RunSpec =
                toml::Value::Table(merged)
                    .try_into()
                    .map_err(|e: toml::de::Error| {
                        let text = e.to_string();
                        let mut lines: Vec<&str> = text.trim_end().lines().collect();
                        // toml ends the message with the key path: "in `speed_kmh`"
                        let path = lines
                            .last()
                            .and_then(|l| l.strip_prefix("in `"))
                            .and_then(|l| l.strip_suffix('`'))
                            .map(str::to_string);
                        match path {
                            Some(p) => {
                                lines.pop();
                                err(source, at(&p), lines.join("; "))
                            }
                            None => err(source, format!("run[{i}]"), lines.join("; ")),
                        }
                    })?;
            let mut spec = spec;
            spec.validate(source, i).map_err(|mut e| {
                if let Some(path) = e.key.strip_prefix(&format!("run[{i}].")) {
                    e.key = at(path);
                }
                e
            })?;
            if let Some(file) = &spec.config {
                let path = dir.join(file);
                let cfg = sbw_hil::config::DaemonConfig::load(&path).map_err(|e| {
                    err(
                        source,
                        at("config"),
                        format!("value `{file}` does not load: {e}"),
                    )
                })?;
                spec.control_base = Some(cfg.control);
            }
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
            let key = |f: &str| format!("expect[{i}].{f}");
            let metric = match e {
                Expect::Bound { metric, .. }
                | Expect::Increasing { metric, .. }
                | Expect::Less { metric, .. }
                | Expect::Ratio { metric, .. } => metric,
            };
            if !crate::metrics::NAMES.contains(&metric.as_str()) {
                return Err(err(
                    source,
                    key("metric"),
                    format!(
                        "value `{metric}` is not a metric: expected one of the metrics of \
                         docs/scenarios.md ({})",
                        crate::metrics::NAMES.join(", ")
                    ),
                ));
            }
            // a bound is finite, and its lower end not above its upper
            let bounds = |min: Option<f64>, max: Option<f64>| {
                for (f, v) in [("min", min), ("max", max)] {
                    if let Some(v) = v.filter(|v| !v.is_finite()) {
                        return Err(err(
                            source,
                            key(f),
                            format!("value {v} is not allowed: expected a finite number"),
                        ));
                    }
                }
                if let (Some(lo), Some(hi)) = (min, max) {
                    if lo > hi {
                        return Err(err(
                            source,
                            key("min"),
                            format!(
                                "value {lo} is above max = {hi}: expected min <= max (no value \
                                 lies in an empty range)"
                            ),
                        ));
                    }
                }
                Ok(())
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
                    bounds(*min, *max)?;
                }
                Expect::Increasing { runs, .. } => {
                    for r in runs {
                        check(r)?;
                    }
                    if runs.len() < 2 {
                        return Err(err(
                            source,
                            key("runs"),
                            format!(
                                "{} run(s): expected at least 2 (a trend needs two points)",
                                runs.len()
                            ),
                        ));
                    }
                }
                Expect::Less {
                    lower,
                    higher,
                    margin,
                    ..
                } => {
                    check(lower)?;
                    check(higher)?;
                    if !margin.is_finite() {
                        return Err(err(
                            source,
                            key("margin"),
                            format!("value {margin} is not allowed: expected a finite number"),
                        ));
                    }
                }
                Expect::Ratio {
                    run,
                    base,
                    min,
                    max,
                    ..
                } => {
                    check(run)?;
                    check(base)?;
                    bounds(Some(*min), Some(*max))?;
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
        let text = sbw_hil::input::read_text(path).map_err(|e| err(&source, "", e.to_string()))?;
        Study::parse(&text, &source, path.parent().unwrap_or(Path::new(".")))
    }
}
