//! The daemon configuration: one TOML schema (serde, unknown keys
//! rejected), every value range-checked before the loop starts. An error
//! names the file, the key, the value and the allowed range. The schema is
//! documented in `docs/daemon.md`; `configs/default.toml` is the built-in
//! default (`sbw config default` prints it).

use crate::backend::can::{CanDriveConfig, CanMode};
use crate::backend::sim::{
    driver::{DriverParams, Profile},
    sensors::SensorConfig,
    SimDriveConfig,
};
use sbw_control::ControlConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Highest vehicle speed, km/h: the paper's V_max.
pub const V_MAX_KMH: f64 = 120.0;

/// Lowest vehicle speed, km/h: the single-track model's 0.5 m/s, rounded up.
pub const MIN_KMH: f64 = 2.0;

/// The built-in default configuration (both sides simulated, a virtual
/// driver weaving the wheel).
pub const DEFAULT_CONFIG: &str = include_str!("../../../configs/default.toml");

/// Which implementation drives an actuator side.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// The plant model of `sbw-model`.
    #[default]
    Sim,
    /// An ODrive-compatible drive on SocketCAN (CANSimple): the side's
    /// `can` table.
    Can,
}

impl BackendKind {
    /// The configuration's name of it (`"sim"`, `"can"`).
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Sim => "sim",
            BackendKind::Can => "can",
        }
    }
}

/// Real-time settings of the loop thread. Every key optional (the
/// defaults are those of `configs/default.toml`), as in every section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    /// SCHED_FIFO priority, 1-99.
    pub priority: i32,
    /// CPU to pin the loop thread to (`-1`: no pinning).
    pub cpu: i32,
    /// Lock all memory (`mlockall`) and prefault the stack.
    pub lock_memory: bool,
    /// Heap reserved, prefaulted and kept at start, MiB (0-1024; 0: the
    /// allocator's defaults). With glibc one arena serves every thread,
    /// large blocks are not mapped on their own and the heap is never
    /// trimmed, so the non-real-time threads' allocations (the MCAP
    /// writer's buffers and index, the publisher) reuse pages that are
    /// already resident: no page faults and no RSS growth while their
    /// working set fits (`rt::reserve_heap`).
    pub heap_reserve_mib: u32,
    /// Hold `/dev/cpu_dma_latency` at 0 while running.
    pub dma_latency: bool,
    /// Refuse to run without real-time scheduling.
    pub require_rt: bool,
}

impl Default for RtConfig {
    fn default() -> Self {
        RtConfig {
            priority: 80,
            cpu: -1,
            lock_memory: true,
            heap_reserve_mib: 64,
            dma_latency: true,
            require_rt: false,
        }
    }
}

/// Overrun detection and escalation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OverrunConfig {
    /// A tick whose wake-up latency plus compute exceeds this is an overrun, us.
    pub budget_us: f64,
    /// This many consecutive overruns are a fault.
    pub consecutive: u32,
    /// Window length for the rate criterion, ticks.
    pub window_ticks: u32,
    /// More overruns than this within one window are a fault.
    pub max_in_window: u32,
}

impl Default for OverrunConfig {
    fn default() -> Self {
        OverrunConfig {
            budget_us: 900.0,
            consecutive: 20,
            window_ticks: 1000,
            max_in_window: 100,
        }
    }
}

/// One actuator side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SideConfig {
    /// Implementation.
    pub backend: BackendKind,
    /// The CAN drive (required with `backend = "can"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub can: Option<CanDriveConfig>,
}

/// The virtual driver (with a simulated steering wheel).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "RawDriver")]
pub struct DriverConfig {
    /// The driver's arm.
    #[serde(flatten)]
    pub arm: DriverParams,
    /// What the driver does.
    pub input: Profile,
}

impl Default for DriverConfig {
    /// A 12 deg, 0.2 Hz weave from 0.5 s, faded in over 2 s, by the default
    /// arm (`configs/default.toml`).
    fn default() -> Self {
        DriverConfig {
            arm: DriverParams::default(),
            input: Profile::Sine {
                amplitude_deg: 12.0,
                frequency_hz: 0.2,
                start_s: 0.5,
                fade_s: 2.0,
            },
        }
    }
}

/// `[driver]` as a file gives it: every key optional (a flattened
/// [`DriverParams`] would need both of its keys).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDriver {
    bandwidth_hz: Option<f64>,
    zeta: Option<f64>,
    input: Option<Profile>,
}

impl From<RawDriver> for DriverConfig {
    fn from(r: RawDriver) -> Self {
        let d = DriverConfig::default();
        DriverConfig {
            arm: DriverParams {
                bandwidth_hz: r.bandwidth_hz.unwrap_or(d.arm.bandwidth_hz),
                zeta: r.zeta.unwrap_or(d.arm.zeta),
            },
            input: r.input.unwrap_or(d.input),
        }
    }
}

/// How the engine judges the drives' samples and handshakes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HealthConfig {
    /// A sample older than this many periods (or none new) is stale: held,
    /// not used as a new measurement.
    pub stale_after_ticks: u32,
    /// No new sample for more than this many periods: the drive is lost.
    pub lost_after_ticks: u32,
    /// Longest the drives may take to report closed loop after the enable
    /// request, s.
    pub enable_timeout_s: f64,
}

impl HealthConfig {
    /// `(stale_after_ticks, lost_after_ticks)`.
    pub fn thresholds(&self) -> (u32, u32) {
        (self.stale_after_ticks, self.lost_after_ticks)
    }
}

impl Default for HealthConfig {
    fn default() -> Self {
        HealthConfig {
            stale_after_ticks: 2,
            lost_after_ticks: 20,
            enable_timeout_s: 1.0,
        }
    }
}

/// Live telemetry and tuning over iceoryx2 shared memory (docs/telemetry.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryConfig {
    /// Publish the torque, angle and status streams and the events.
    pub enabled: bool,
    /// The services' prefix: `<prefix>/torque`, `<prefix>/angle`, ...
    /// (`sbw/<instance>`). One daemon per prefix.
    pub prefix: String,
    /// Period of the status stream, ms (it is also published at every
    /// state change).
    pub status_every_ms: f64,
    /// Accept live tuning requests on `<prefix>/tune` (docs/tuning.md).
    pub tuning: bool,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        TelemetryConfig {
            enabled: true,
            prefix: "sbw/default".to_string(),
            status_every_ms: 100.0,
            tuning: true,
        }
    }
}

/// The longest telemetry prefix: iceoryx2 service names are at most 255
/// bytes, and the longest suffix is short.
pub const MAX_PREFIX_LEN: usize = 200;

impl TelemetryConfig {
    /// `None` when `prefix` is a usable service prefix, else why not.
    pub fn prefix_problem(prefix: &str) -> Option<String> {
        let ok_char = |c: char| c.is_ascii_alphanumeric() || "_-./".contains(c);
        if prefix.is_empty() || prefix.len() > MAX_PREFIX_LEN {
            Some(format!(
                "value {prefix:?} has {} bytes: expected 1 to {MAX_PREFIX_LEN}",
                prefix.len()
            ))
        } else if let Some(c) = prefix.chars().find(|c| !ok_char(*c)) {
            Some(format!(
                "value {prefix:?} contains {c:?}: expected ASCII letters, digits, '_', '-', '.' and '/'"
            ))
        } else if prefix.starts_with('/') || prefix.ends_with('/') || prefix.contains("//") {
            Some(format!(
                "value {prefix:?}: expected no leading, trailing or doubled '/'"
            ))
        } else {
            None
        }
    }
}

/// The simulated drives' sensors and handshake (used by `backend = "sim"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SimSideConfig {
    /// Sensors.
    #[serde(flatten)]
    pub sensors: SensorConfig,
    /// Writes between the enable request and closed loop.
    pub enable_ticks: u32,
}

impl SimSideConfig {
    /// The backend's form.
    pub fn drive(&self) -> SimDriveConfig {
        SimDriveConfig {
            sensors: self.sensors,
            enable_ticks: self.enable_ticks,
        }
    }
}

/// The simulated plant's sensors, per side. A key a file leaves out keeps
/// that side's own default (the two sides' defaults differ).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SimConfig {
    /// Steering-wheel drive.
    pub steering_wheel: SimSideConfig,
    /// Front-axle drive.
    pub front_axle: SimSideConfig,
}

impl Default for SimConfig {
    /// Realistic sensors, matching the observer's default tuning
    /// (`control.observer`): the paper's 500-line encoder on the steering
    /// wheel (2000 counts with quadrature), an 8192-count encoder (a
    /// 2048-line encoder with quadrature, as on an ODrive) on the front-axle
    /// motor behind the passenger preset's 18:1 gear (147456 counts per turn
    /// of the motor angle as modelled, at the pinion), 0.1 A rms current noise on both (a drive's Iq measurement
    /// at 1 kHz: 4.5 mA/sqrt(Hz)), a one-period measurement delay on the
    /// front axle (a CAN round trip), and a two-tick enable handshake.
    fn default() -> Self {
        SimConfig {
            steering_wheel: SimSideConfig {
                sensors: SensorConfig {
                    encoder_counts: 2000,
                    current_noise_a: 0.1,
                    ..SensorConfig::default()
                },
                enable_ticks: 2,
            },
            front_axle: SimSideConfig {
                sensors: SensorConfig {
                    encoder_counts: 147_456,
                    current_noise_a: 0.1,
                    delay_ticks: 1,
                    ..SensorConfig::default()
                },
                enable_ticks: 2,
            },
        }
    }
}

/// One side as a file gives it: every key optional.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSimSide {
    encoder_counts: Option<u32>,
    current_noise_a: Option<f64>,
    velocity_bandwidth_hz: Option<f64>,
    delay_ticks: Option<u32>,
    enable_ticks: Option<u32>,
}

impl RawSimSide {
    fn over(self, d: SimSideConfig) -> SimSideConfig {
        SimSideConfig {
            sensors: SensorConfig {
                encoder_counts: self.encoder_counts.unwrap_or(d.sensors.encoder_counts),
                current_noise_a: self.current_noise_a.unwrap_or(d.sensors.current_noise_a),
                velocity_bandwidth_hz: self
                    .velocity_bandwidth_hz
                    .unwrap_or(d.sensors.velocity_bandwidth_hz),
                delay_ticks: self.delay_ticks.unwrap_or(d.sensors.delay_ticks),
            },
            enable_ticks: self.enable_ticks.unwrap_or(d.enable_ticks),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSim {
    #[serde(default)]
    steering_wheel: Option<RawSimSide>,
    #[serde(default)]
    front_axle: Option<RawSimSide>,
}

impl<'de> Deserialize<'de> for SimConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let raw = RawSim::deserialize(d)?;
        let def = SimConfig::default();
        Ok(SimConfig {
            steering_wheel: raw
                .steering_wheel
                .map_or(def.steering_wheel, |s| s.over(def.steering_wheel)),
            front_axle: raw
                .front_axle
                .map_or(def.front_axle, |s| s.over(def.front_axle)),
        })
    }
}

/// The default `[faults] max_wheel_rate_deg_s` (`configs/default.toml`),
/// also the studies' (`sbw sim`), deg/s.
pub const DEFAULT_MAX_WHEEL_RATE_DEG_S: f64 = 2000.0;

/// Sensor plausibility limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultConfig {
    /// Fastest the steering wheel can physically turn, deg/s; a larger
    /// angle change in one tick is a fault.
    pub max_wheel_rate_deg_s: f64,
}

impl Default for FaultConfig {
    fn default() -> Self {
        FaultConfig {
            max_wheel_rate_deg_s: 2000.0,
        }
    }
}

/// The daemon configuration. Every key and every section is optional: what
/// a file leaves out keeps the value of `configs/default.toml` (the
/// `Default`s here; `crates/sbw-cli/tests/cli.rs`
/// `a_configuration_may_give_part_of_any_section` checks that the two
/// agree), so a file may give only `preset` and the keys it changes; an
/// unknown key is still refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonConfig {
    /// Plant preset (built-in name or TOML path, relative to this file).
    pub preset: String,
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Road friction.
    pub mu: f64,
    /// Loop period, ms.
    pub period_ms: f64,
    /// Torque fade-in on entering Active, s.
    pub fade_in_s: f64,
    /// Real-time settings.
    pub rt: RtConfig,
    /// Overrun policy.
    pub overrun: OverrunConfig,
    /// Plausibility limits.
    pub faults: FaultConfig,
    /// Steering-wheel side.
    pub steering_wheel: SideConfig,
    /// Front-axle side.
    pub front_axle: SideConfig,
    /// Virtual driver (used when the steering wheel is simulated).
    pub driver: DriverConfig,
    /// Sample health thresholds and the enable timeout.
    pub health: HealthConfig,
    /// Sensors of the simulated drives.
    pub sim: SimConfig,
    /// Control law settings; every section optional (defaults: docs/control.md).
    pub control: ControlConfig,
    /// Live telemetry and tuning.
    pub telemetry: TelemetryConfig,
    /// The MCAP log (docs/logging.md).
    pub log: crate::log::LogConfig,
    /// Injected faults (`[[inject]]`, docs/safety.md): none unless given.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inject: Vec<crate::inject::InjectSpec>,
}

impl Default for DaemonConfig {
    /// The values of `configs/default.toml` (the preset by name, not yet
    /// resolved against a directory).
    fn default() -> Self {
        DaemonConfig {
            preset: crate::preset::DEFAULT_PRESET.to_string(),
            speed_kmh: 80.0,
            mu: 1.0,
            period_ms: 1.0,
            fade_in_s: 0.5,
            rt: RtConfig::default(),
            overrun: OverrunConfig::default(),
            faults: FaultConfig::default(),
            steering_wheel: SideConfig::default(),
            front_axle: SideConfig::default(),
            driver: DriverConfig::default(),
            health: HealthConfig::default(),
            sim: SimConfig::default(),
            control: ControlConfig::default(),
            telemetry: TelemetryConfig::default(),
            log: crate::log::LogConfig::default(),
            inject: Vec::new(),
        }
    }
}

/// A configuration error: file, key, and what is wrong. An error of the
/// whole file (it cannot be read, it does not parse) has an empty `key`:
/// `a.toml: line 4, column 1: ...`.
#[derive(Debug)]
pub struct ConfigError {
    /// File or `builtin:default`.
    pub source_name: String,
    /// Dotted key, or empty for the whole file.
    pub key: String,
    /// The value and the allowed range, or the parser's message.
    pub message: String,
}

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        if self.key.is_empty() {
            write!(f, "{}: {}", self.source_name, self.message)
        } else {
            write!(f, "{}: {}: {}", self.source_name, self.key, self.message)
        }
    }
}

impl core::error::Error for ConfigError {}

/// `None` when `v` is finite and in `[lo, hi]`, else the message that says
/// so (one wording for every range check of the configuration).
pub(crate) fn out_of_range(v: f64, lo: f64, hi: f64) -> Option<String> {
    (!(v.is_finite() && v >= lo && v <= hi))
        .then(|| format!("value {v} is out of range: expected a finite value in [{lo}, {hi}]"))
}

fn range(src: &str, key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    match out_of_range(v, lo, hi) {
        None => Ok(()),
        Some(message) => Err(ConfigError {
            source_name: src.to_string(),
            key: key.to_string(),
            message,
        }),
    }
}

impl DaemonConfig {
    /// The status stream's period in loop periods (at least 1): the
    /// publisher's and the log's.
    pub fn status_every_ticks(&self) -> u64 {
        ((self.telemetry.status_every_ms / self.period_ms).round() as u64).max(1)
    }

    /// The sides on CAN: `(section name, drive config, command kind is
    /// position)`.
    pub fn can_sides(&self) -> Vec<(&'static str, &CanDriveConfig, bool)> {
        let mut v = Vec::new();
        if let (BackendKind::Can, Some(c)) = (self.steering_wheel.backend, &self.steering_wheel.can)
        {
            v.push(("steering_wheel", c, false));
        }
        if let (BackendKind::Can, Some(c)) = (self.front_axle.backend, &self.front_axle.can) {
            v.push(("front_axle", c, c.mode == CanMode::Position));
        }
        v
    }

    /// A side's `(stale_after_ticks, lost_after_ticks)`: its CAN drive's
    /// own where set, else `[health]`'s.
    pub fn thresholds(&self, side: &SideConfig) -> (u32, u32) {
        let (stale, lost) = self.health.thresholds();
        match (&side.backend, &side.can) {
            (BackendKind::Can, Some(c)) => (
                c.stale_after_ticks.unwrap_or(stale),
                c.lost_after_ticks.unwrap_or(lost),
            ),
            _ => (stale, lost),
        }
    }

    /// The CAN sides: each table present and in range, the command kinds
    /// a CAN drive accepts, distinct nodes, one bit rate per interface, and
    /// each interface's traffic within its `max_bus_load`.
    fn validate_can(&self, src: &str) -> Result<(), ConfigError> {
        let err = |key: String, message: String| ConfigError {
            source_name: src.to_string(),
            key,
            message,
        };
        for (name, side) in [
            ("steering_wheel", &self.steering_wheel),
            ("front_axle", &self.front_axle),
        ] {
            match (side.backend, &side.can) {
                (BackendKind::Can, None) => {
                    return Err(err(
                        format!("{name}.can"),
                        "missing: backend = \"can\" needs a [".to_string()
                            + name
                            + ".can] table (interface, node_id, firmware, ...: docs/can.md)",
                    ))
                }
                (BackendKind::Sim, Some(_)) => {
                    return Err(err(
                        format!("{name}.can"),
                        "is set but the backend is \"sim\": remove it or set backend = \"can\""
                            .to_string(),
                    ))
                }
                (BackendKind::Can, Some(c)) => {
                    c.validate(self.period_ms)
                        .map_err(|e| err(format!("{name}.can.{}", e.key), e.message))?;
                    let (stale, lost) = self.thresholds(side);
                    range(
                        src,
                        &format!("{name}.can.stale_after_ticks"),
                        f64::from(stale),
                        1.0,
                        1000.0,
                    )?;
                    range(
                        src,
                        &format!("{name}.can.lost_after_ticks"),
                        f64::from(lost),
                        f64::from(stale),
                        10000.0,
                    )?;
                    // a stale sample is held (and the held command keeps
                    // feeding the drive's watchdog) until it is lost: that
                    // must not outlast the watchdog
                    let hold_ms = f64::from(lost) * self.period_ms;
                    if hold_ms > c.watchdog_timeout_ms {
                        return Err(err(
                            format!("{name}.can.watchdog_timeout_ms"),
                            format!(
                                "value {} ms is shorter than the {hold_ms} ms a stale sample is held \
                                 (lost_after_ticks {lost} x period_ms {}): expected at least {hold_ms}",
                                c.watchdog_timeout_ms, self.period_ms
                            ),
                        ));
                    }
                }
                (BackendKind::Sim, None) => {}
            }
        }
        use sbw_control::config::Actuation;
        if self.steering_wheel.backend == BackendKind::Can
            && self.control.actuation != Actuation::Torque
        {
            return Err(err(
                "control.actuation".to_string(),
                format!(
                    "value {:?} is not accepted by the CAN steering wheel: an ODrive takes \"torque\"",
                    self.control.actuation
                ),
            ));
        }
        if let (BackendKind::Can, Some(c)) = (self.steering_wheel.backend, &self.steering_wheel.can)
        {
            // the drive's own clamp is a hand-wheel actuator's too
            range(
                src,
                "steering_wheel.can.torque_limit_nm",
                c.torque_limit_nm,
                0.01,
                sbw_control::envelope::HAND_WHEEL_MAX_TORQUE,
            )?;
            if c.mode != CanMode::Torque {
                return Err(err(
                    "steering_wheel.can.mode".to_string(),
                    format!(
                        "value {:?} is not allowed: the steering wheel is torque controlled; \
                         expected \"torque\"",
                        c.mode
                    ),
                ));
            }
        }
        if self.front_axle.backend == BackendKind::Can
            && self.control.front_axle_actuation != Actuation::Torque
        {
            return Err(err(
                "control.front_axle_actuation".to_string(),
                format!(
                    "value {:?} is not accepted by the CAN front axle: an ODrive takes torque \
                     (front_axle.can.mode = \"torque\", the torque-mode wheel sync) or \
                     follows the torque design's reference in its own position loop \
                     (mode = \"position\"); expected \"torque\"",
                    self.control.front_axle_actuation
                ),
            ));
        }
        // the observer must know who closes the front axle's loop
        let position = self.front_axle.backend == BackendKind::Can
            && self
                .front_axle
                .can
                .as_ref()
                .is_some_and(|c| c.mode == CanMode::Position);
        if position != self.control.observer.drive_loop {
            return Err(err(
                "control.observer.drive_loop".to_string(),
                format!(
                    "value {} does not match front_axle.can.mode{}: expected {position} (the \
                     observer holds the drive's measured torque when the drive closes its own \
                     position loop, the wheel-sync command otherwise)",
                    self.control.observer.drive_loop,
                    if position {
                        " = \"position\""
                    } else {
                        " (torque, or no CAN front axle)"
                    }
                ),
            ));
        }
        let sides = self.can_sides();
        if let [(_, a, _), (_, b, _)] = sides.as_slice() {
            if a.interface == b.interface && a.node_id == b.node_id {
                return Err(err(
                    "front_axle.can.node_id".to_string(),
                    format!(
                        "value {} is the steering wheel's node on {} too: expected distinct nodes",
                        b.node_id, b.interface
                    ),
                ));
            }
            if a.interface == b.interface && a.bitrate != b.bitrate {
                return Err(err(
                    "front_axle.can.bitrate".to_string(),
                    format!(
                        "value {} differs from steering_wheel.can.bitrate = {} on the same \
                         interface {}",
                        b.bitrate, a.bitrate, b.interface
                    ),
                ));
            }
        }
        for (name, c, _) in &sides {
            let on_bus: Vec<_> = sides
                .iter()
                .filter(|(_, o, _)| o.interface == c.interface)
                .collect();
            let bits: f64 = on_bus
                .iter()
                .map(|(_, o, pos)| o.bus_bits_per_s(self.period_ms, *pos))
                .sum();
            let load = bits / f64::from(c.bitrate);
            if load > c.max_bus_load {
                return Err(err(
                    format!("{name}.can.max_bus_load"),
                    format!(
                        "the traffic on {} needs {:.1} % of {} bit/s (worst-case bit stuffing: {}), \
                         above max_bus_load = {:.1} %: lower the cyclic rates (iq_rate_hz, \
                         bus_voltage_rate_hz, torques_rate_hz), put each axis on its own bus, or \
                         raise the bit rate",
                        c.interface,
                        100.0 * load,
                        c.bitrate,
                        on_bus
                            .iter()
                            .map(|(n, _, _)| *n)
                            .collect::<Vec<_>>()
                            .join(" + "),
                        100.0 * c.max_bus_load
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The worst-case load of each CAN interface: `(interface, share of
    /// its bit rate)`.
    pub fn bus_loads(&self) -> Vec<(String, f64)> {
        let sides = self.can_sides();
        let mut out: Vec<(String, f64)> = Vec::new();
        for (_, c, pos) in &sides {
            let share = c.bus_bits_per_s(self.period_ms, *pos) / f64::from(c.bitrate);
            match out.iter_mut().find(|(i, _)| *i == c.interface) {
                Some((_, l)) => *l += share,
                None => out.push((c.interface.clone(), share)),
            }
        }
        out
    }

    /// Parses and validates; `source` names the file in errors, `dir`
    /// resolves a relative preset path.
    pub fn parse(text: &str, source: &str, dir: &Path) -> Result<DaemonConfig, ConfigError> {
        let mut cfg: DaemonConfig = toml::from_str(text).map_err(|e| ConfigError {
            source_name: source.to_string(),
            key: String::new(),
            message: crate::input::toml_error(text, &e),
        })?;
        if !crate::preset::BUILTIN_PRESETS
            .iter()
            .any(|(n, _)| *n == cfg.preset)
        {
            cfg.preset = dir.join(&cfg.preset).display().to_string();
        }
        cfg.validate(source)?;
        Ok(cfg)
    }

    /// Loads a file.
    pub fn load(path: &Path) -> Result<DaemonConfig, ConfigError> {
        let source = path.display().to_string();
        let text = crate::input::read_text(path).map_err(|e| ConfigError {
            source_name: source.clone(),
            key: String::new(),
            message: e.to_string(),
        })?;
        DaemonConfig::parse(&text, &source, path.parent().unwrap_or(Path::new(".")))
    }

    /// The built-in default.
    pub fn builtin_default() -> DaemonConfig {
        // The default is a shipped file validated by a test; failing here is
        // a build defect, caught before release.
        DaemonConfig::parse(DEFAULT_CONFIG, "builtin:default", Path::new("."))
            .unwrap_or_else(|e| panic!("built-in default config is invalid: {e}"))
    }

    /// Validates again after a change in code (`--scenario` overrides):
    /// every check of `parse`.
    pub fn check(&self, src: &str) -> Result<(), ConfigError> {
        self.validate(src)
    }

    /// The checked schedule of injected faults.
    pub fn inject_plan(&self, src: &str) -> Result<crate::inject::Plan, ConfigError> {
        crate::inject::Plan::check(&self.inject, src, "inject")
    }

    fn validate(&self, src: &str) -> Result<(), ConfigError> {
        self.inject_plan(src)?;
        range(src, "speed_kmh", self.speed_kmh, MIN_KMH, V_MAX_KMH)?;
        range(src, "mu", self.mu, 0.05, 2.0)?;
        range(src, "period_ms", self.period_ms, 0.1, 20.0)?;
        range(src, "fade_in_s", self.fade_in_s, 0.0, 10.0)?;
        range(src, "rt.priority", self.rt.priority as f64, 1.0, 99.0)?;
        range(src, "rt.cpu", self.rt.cpu as f64, -1.0, 1023.0)?;
        range(
            src,
            "rt.heap_reserve_mib",
            self.rt.heap_reserve_mib as f64,
            0.0,
            1024.0,
        )?;
        range(src, "overrun.budget_us", self.overrun.budget_us, 1.0, 1e6)?;
        range(
            src,
            "overrun.consecutive",
            self.overrun.consecutive as f64,
            1.0,
            1e6,
        )?;
        range(
            src,
            "overrun.window_ticks",
            self.overrun.window_ticks as f64,
            1.0,
            1e7,
        )?;
        range(
            src,
            "overrun.max_in_window",
            self.overrun.max_in_window as f64,
            0.0,
            self.overrun.window_ticks as f64,
        )?;
        range(
            src,
            "faults.max_wheel_rate_deg_s",
            self.faults.max_wheel_rate_deg_s,
            500.0,
            1e5,
        )?;
        range(
            src,
            "driver.bandwidth_hz",
            self.driver.arm.bandwidth_hz,
            0.1,
            50.0,
        )?;
        range(src, "driver.zeta", self.driver.arm.zeta, 0.1, 5.0)?;
        let h = &self.health;
        range(
            src,
            "health.stale_after_ticks",
            h.stale_after_ticks as f64,
            1.0,
            1000.0,
        )?;
        range(
            src,
            "health.lost_after_ticks",
            h.lost_after_ticks as f64,
            h.stale_after_ticks as f64,
            10000.0,
        )?;
        range(
            src,
            "health.enable_timeout_s",
            h.enable_timeout_s,
            0.001,
            60.0,
        )?;
        for (side, c) in [
            ("sim.steering_wheel", &self.sim.steering_wheel),
            ("sim.front_axle", &self.sim.front_axle),
        ] {
            let key = |f: &str| format!("{side}.{f}");
            // the angle-jump check reads the steering wheel's encoder only
            let jump = (side == "sim.steering_wheel")
                .then_some((self.faults.max_wheel_rate_deg_s, self.period_ms));
            crate::backend::sim::sensors::check_encoder_counts(
                src,
                &key("encoder_counts"),
                c.sensors.encoder_counts,
                jump,
            )?;
            range(
                src,
                &key("current_noise_a"),
                c.sensors.current_noise_a,
                0.0,
                100.0,
            )?;
            range(
                src,
                &key("velocity_bandwidth_hz"),
                c.sensors.velocity_bandwidth_hz,
                0.1,
                0.45e3 / self.period_ms,
            )?;
            range(
                src,
                &key("delay_ticks"),
                c.sensors.delay_ticks as f64,
                0.0,
                1.0,
            )?;
            range(
                src,
                &key("enable_ticks"),
                c.enable_ticks as f64,
                0.0,
                1000.0,
            )?;
        }
        range(
            src,
            "telemetry.status_every_ms",
            self.telemetry.status_every_ms,
            self.period_ms,
            10_000.0,
        )?;
        if let Some((key, message)) = self.log.problem() {
            return Err(ConfigError {
                source_name: src.to_string(),
                key: format!("log.{key}"),
                message,
            });
        }
        if let Some(message) = TelemetryConfig::prefix_problem(&self.telemetry.prefix) {
            return Err(ConfigError {
                source_name: src.to_string(),
                key: "telemetry.prefix".to_string(),
                message,
            });
        }
        self.validate_can(src)?;
        // the daemon runs until stopped: profiles may span the longest run
        self.driver.input.validate(src, "driver.input", 3600.0)?;
        // the observer must be told the age of the samples the simulated
        // front axle gives (a mismatch puts the estimate a period off)
        if self.front_axle.backend == BackendKind::Sim
            && u32::from(self.control.observer.delay_ticks)
                != self.sim.front_axle.sensors.delay_ticks
        {
            return Err(ConfigError {
                source_name: src.to_string(),
                key: "control.observer.delay_ticks".to_string(),
                message: format!(
                    "value {} does not match sim.front_axle.delay_ticks = {}: the observer must \
                     model the age of the samples the front axle delivers",
                    self.control.observer.delay_ticks, self.sim.front_axle.sensors.delay_ticks
                ),
            });
        }
        self.control.validate().map_err(|e| ConfigError {
            source_name: src.to_string(),
            key: format!("control.{}", e.field),
            message: format!(
                "value {} is out of range: expected {}",
                e.value, e.requirement
            ),
        })?;
        // the preset must load, and give a controller design and (for the
        // simulated sides) a plant: what the daemon builds before it runs
        let preset_err = |message: String| ConfigError {
            source_name: src.to_string(),
            key: "preset".to_string(),
            message,
        };
        let params = crate::load_preset(&self.preset).map_err(|e| preset_err(e.to_string()))?;
        sbw_control::Design::new(&params, &self.control, self.period_ms * 1e-3).map_err(|e| {
            preset_err(format!(
                "value {:?}: no controller design for it with this [control]: {e}",
                self.preset
            ))
        })?;
        if self.steering_wheel.backend == BackendKind::Sim
            || self.front_axle.backend == BackendKind::Sim
        {
            crate::daemon::sim_drives(self, &params).map_err(|e| {
                preset_err(format!(
                    "value {:?}: the simulated drives cannot be built: {e}",
                    self.preset
                ))
            })?;
        }
        Ok(())
    }
}
