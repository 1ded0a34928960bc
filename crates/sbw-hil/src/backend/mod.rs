//! The hardware boundary: one small trait, [`Drive`], for a motor drive as
//! a real one (an ODrive over CAN) measures and accepts, and its
//! implementations: [`sim`] (the plant models) and [`can`] (an ODrive over
//! CANSimple, on SocketCAN or an in-process emulated drive).
//!
//! Contract of every implementation (checked by the public suite in
//! [`contract`], which each backend's tests call):
//! - control operations ([`Drive::request_enable`], [`Drive::disable`])
//!   are separate from the per-tick data path ([`Drive::read`],
//!   [`Drive::write`]); none of them blocks or allocates;
//! - enabling is a handshake over ticks: `request_enable` asks, and the
//!   samples' [`DriveState`] says when the drive is in closed loop;
//! - a sample carries measured quantities only, each with the time it was
//!   measured ([`DriveSample::measured_at`]); the engine judges its age;
//! - a drive accepts only the [`Command`]s it lists in
//!   [`Drive::capabilities`]; any other is refused with
//!   [`BackendError::Unsupported`] and produces no torque;
//! - after `disable`, or before the drive reports closed loop, it produces
//!   no torque whatever it is sent;
//! - a lost device is `Err(BackendError::Lost)`, never a panic and never a
//!   stale value passed off as fresh.

pub mod can;
pub mod contract;
pub mod sim;

use crate::clock::Nanos;

/// Why a backend call failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BackendError {
    /// The device stopped answering (bus off, timeout, disconnected).
    #[error("device lost")]
    Lost,
    /// The device refused a control operation.
    #[error("device refused the request")]
    Refused,
    /// The command kind is not one this drive accepts.
    #[error("command not supported by this drive")]
    Unsupported,
}

/// What a drive says about itself (ODrive's axis state, reduced).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveState {
    /// Bridge open, no torque.
    #[default]
    Idle,
    /// Enable requested, not yet in closed loop.
    Starting,
    /// Closed loop: commands are executed.
    ClosedLoop,
    /// The drive stopped on an error of its own (see the sample's `error`).
    Fault,
}

/// One measurement of a motor drive: what its encoder and current sensor
/// report, and when.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveSample {
    /// When it was measured, on the loop's clock, ns.
    pub measured_at: Nanos,
    /// Encoder position at the drive's output, rad (steering-wheel shaft
    /// for the wheel, pinion for the front axle).
    pub position: f64,
    /// The drive's velocity estimate, rad/s.
    pub velocity: f64,
    /// Measured motor current (Iq), A.
    pub current: f64,
    /// Torque the drive reports, Nm, where it reports one (ODrive 0.6
    /// `Get_Torques`).
    pub torque: Option<f64>,
    /// DC bus voltage, V.
    pub bus_voltage: f64,
    /// The drive's state.
    pub state: DriveState,
    /// The drive's error code (0: none).
    pub error: u32,
    /// An optional road-wheel angle sensor, rad.
    pub road_wheel_angle: Option<f64>,
    /// An optional rack position sensor, m.
    pub rack_position: Option<f64>,
}

/// A command a drive may accept.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Command {
    /// No torque (bridge open or torque zero, as the drive does it).
    #[default]
    Idle,
    /// Motor torque, Nm at the drive's output; the drive closes the current
    /// loop.
    Torque(f64),
    /// Motor voltage, V; we close the current loop (the simulator, the
    /// paper's HIL).
    Voltage(f64),
    /// The drive's own cascaded position loop with feed-forward.
    Position {
        /// Position setpoint, rad.
        position: f64,
        /// Velocity feed-forward, rad/s.
        velocity_ff: f64,
        /// Torque feed-forward, Nm.
        torque_ff: f64,
    },
}

/// The command kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandKind {
    /// [`Command::Torque`].
    Torque,
    /// [`Command::Voltage`].
    Voltage,
    /// [`Command::Position`].
    Position,
}

impl CommandKind {
    /// The configuration spelling.
    pub fn name(self) -> &'static str {
        match self {
            CommandKind::Torque => "torque",
            CommandKind::Voltage => "voltage",
            CommandKind::Position => "position",
        }
    }
}

/// Which command kinds a drive accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Capabilities {
    /// Torque commands.
    pub torque: bool,
    /// Voltage commands.
    pub voltage: bool,
    /// Position commands with feed-forward.
    pub position: bool,
}

impl Capabilities {
    /// Whether `kind` is accepted.
    pub fn supports(self, kind: CommandKind) -> bool {
        match kind {
            CommandKind::Torque => self.torque,
            CommandKind::Voltage => self.voltage,
            CommandKind::Position => self.position,
        }
    }

    /// Whether `cmd` is accepted (`Idle` always is).
    pub fn accepts(self, cmd: &Command) -> bool {
        match cmd {
            Command::Idle => true,
            Command::Torque(_) => self.torque,
            Command::Voltage(_) => self.voltage,
            Command::Position { .. } => self.position,
        }
    }

    /// The accepted kinds, for messages (`"torque, voltage"`).
    pub fn describe(self) -> String {
        let mut v = Vec::new();
        for k in [
            CommandKind::Torque,
            CommandKind::Voltage,
            CommandKind::Position,
        ] {
            if self.supports(k) {
                v.push(k.name());
            }
        }
        if v.is_empty() {
            "no command at all".to_string()
        } else {
            v.join(", ")
        }
    }
}

/// A motor drive: the steering-wheel (force-feedback) actuator or the
/// front-axle (road-wheel) actuator. See the module doc for the contract.
pub trait Drive: Send {
    /// A short name for messages (`"sim wheel"`, `"can node 3"`).
    fn name(&self) -> &'static str;
    /// The command kinds accepted.
    fn capabilities(&self) -> Capabilities;
    /// Asks the drive to enter closed loop for commands of `kind`;
    /// returns at once. The samples' state reports progress.
    fn request_enable(&mut self, kind: CommandKind) -> Result<(), BackendError>;
    /// Removes torque at once (idle, bridge open); returns at once.
    fn disable(&mut self) -> Result<(), BackendError>;
    /// The latest measurement; `now` is the loop's time.
    fn read(&mut self, now: Nanos) -> Result<DriveSample, BackendError>;
    /// Sends this tick's command; `now` is the loop's time.
    fn write(&mut self, now: Nanos, cmd: Command) -> Result<(), BackendError>;
    /// A drive on a bus: its frame counters and sensor-to-command latency
    /// (read after a run, or from a non-real-time thread).
    fn bus_report(&self) -> Option<can::BusReport> {
        None
    }
    /// What a simulated plant really does (its yaw rate, sideslip and
    /// self-aligning torque), for telemetry; `None` for a real drive, which
    /// measures none of it. Called every tick: must not allocate or block.
    fn plant_truth(&self) -> Option<PlantTruth> {
        None
    }
}

/// The vehicle's truth a simulated front axle knows and a bench does not
/// measure.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantTruth {
    /// Yaw rate, rad/s.
    pub yaw_rate: f64,
    /// Sideslip at the centre of gravity, rad.
    pub sideslip: f64,
    /// Self-aligning torque on the road wheels, Nm.
    pub aligning_torque: f64,
}

impl<D: Drive + ?Sized> Drive for Box<D> {
    fn name(&self) -> &'static str {
        (**self).name()
    }
    fn capabilities(&self) -> Capabilities {
        (**self).capabilities()
    }
    fn request_enable(&mut self, kind: CommandKind) -> Result<(), BackendError> {
        (**self).request_enable(kind)
    }
    fn disable(&mut self) -> Result<(), BackendError> {
        (**self).disable()
    }
    fn read(&mut self, now: Nanos) -> Result<DriveSample, BackendError> {
        (**self).read(now)
    }
    fn write(&mut self, now: Nanos, cmd: Command) -> Result<(), BackendError> {
        (**self).write(now, cmd)
    }
    fn bus_report(&self) -> Option<can::BusReport> {
        (**self).bus_report()
    }
    fn plant_truth(&self) -> Option<PlantTruth> {
        (**self).plant_truth()
    }
}

/// How fresh a side's measurement is, judged by the engine each tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "health", content = "detail")]
pub enum Health {
    /// Measured within the last `stale_after_ticks` periods.
    #[default]
    Fresh,
    /// Older than that: the value is held, not used as new (age in
    /// periods).
    Stale(u32),
    /// Older than `lost_after_ticks`, or the device is gone.
    Lost,
    /// The drive reports an error of its own (its code).
    DriveFault(u32),
}

/// Judges a sample's health from its age: `stale_after` and `lost_after`
/// in periods of `period` ns.
pub fn health(
    read: &Result<DriveSample, BackendError>,
    now: Nanos,
    period: Nanos,
    stale_after: u32,
    lost_after: u32,
) -> Health {
    match read {
        Err(_) => Health::Lost,
        Ok(s) if s.state == DriveState::Fault || s.error != 0 => Health::DriveFault(s.error),
        Ok(s) => {
            let age = now.saturating_sub(s.measured_at) / period.max(1);
            let age = age.min(u32::MAX as u64) as u32;
            if age > lost_after {
                Health::Lost
            } else if age > stale_after {
                Health::Stale(age)
            } else {
                Health::Fresh
            }
        }
    }
}
