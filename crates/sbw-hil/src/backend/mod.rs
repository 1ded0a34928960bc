//! Hardware traits for the two actuator sides, and their simulated
//! implementations.
//!
//! Contract shared by every implementation (tested once for all, see
//! `tests/daemon.rs`):
//! - control operations (`enable`, `disable`) are separate from the
//!   per-tick data path (`read`, `write`);
//! - `read` returns the latest measurement without blocking; `write` sends
//!   a command without blocking; neither allocates;
//! - after `disable` the actuator produces no torque (the bridge is open:
//!   no current, whatever the rotor does), and `write` is ignored until
//!   `enable`;
//! - a lost device is an `Err(BackendError::Lost)` from `read` or `write`,
//!   never a panic or a stale value passed off as fresh.

pub mod sim;

use sbw_model::{
    motor::SteeringWheel,
    plant::{Operating, RoadWheelPlant},
    ParamError, Params,
};
use sim::driver::{DriverCommand, DriverParams, Profile};

/// Why a backend call failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BackendError {
    /// The device stopped answering (bus off, timeout, disconnected).
    #[error("device lost")]
    Lost,
    /// The device refused a control operation.
    #[error("device refused the request")]
    Refused,
}

/// One steering-wheel measurement.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WheelSample {
    /// Encoder angle, rad.
    pub angle: f64,
    /// Motor current, A.
    pub current: f64,
}

/// One steering-wheel command. A voltage-driven backend uses `voltage`; a
/// drive with its own current loop uses `torque`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WheelCommand {
    /// Motor torque on the wheel, Nm.
    pub torque: f64,
    /// Motor voltage, V.
    pub voltage: f64,
}

/// The steering-wheel actuator (the driver's side).
pub trait SteeringWheelBackend: Send {
    /// Powers the motor stage; torque may follow.
    fn enable(&mut self) -> Result<(), BackendError>;
    /// Removes motor torque (and power) at once.
    fn disable(&mut self) -> Result<(), BackendError>;
    /// Latest measurement.
    fn read(&mut self) -> Result<WheelSample, BackendError>;
    /// Sends this period's command.
    fn write(&mut self, cmd: WheelCommand) -> Result<(), BackendError>;
}

/// The front-axle (road-wheel) actuator.
pub trait FrontAxleBackend: Send {
    /// Powers the motor stage.
    fn enable(&mut self) -> Result<(), BackendError>;
    /// Removes motor power.
    fn disable(&mut self) -> Result<(), BackendError>;
    /// Latest front-axle state `[motor angle, rate, current, rack position,
    /// rack velocity, road-wheel angle, road-wheel rate]`.
    fn read(&mut self) -> Result<[f64; 7], BackendError>;
    /// Sends this period's motor voltage.
    fn write(&mut self, voltage: f64) -> Result<(), BackendError>;
}

/// The voltage that brings a winding's current to `target` by the end of
/// the period (deadbeat on the exact electrical model, back-EMF at the
/// present rate), within the supply. With `target = 0` it models an open
/// bridge (a disabled drive: no current, whatever the rotor does); with
/// `target = torque / k` a drive closing its own current loop (an ODrive in
/// torque mode), emulated as ideal.
fn voltage_for_current(
    m: &sbw_model::motor::DcMotorParams,
    target: f64,
    current: f64,
    rate: f64,
    dt: f64,
) -> f64 {
    let a = (-m.resistance * dt / m.inductance).exp();
    let b = (1.0 - a) / m.resistance;
    ((target - a * current) / b + m.motor_constant * rate).clamp(-m.voltage_limit, m.voltage_limit)
}

/// Simulated steering wheel: the DC-motor model with the wheel rigidly on
/// it, turned by a virtual driver following a profile. Each `write`
/// advances it by one period.
pub struct SimWheel {
    model: SteeringWheel,
    profile: Profile,
    kp: f64,
    kd: f64,
    inertia: f64,
    encoder_q: f64,
    dt: f64,
    tick: u64,
    enabled: bool,
    /// Emulate a drive that closes its own current loop and takes the
    /// torque command (otherwise the voltage command drives the winding).
    pub torque_mode: bool,
    /// Seconds after which the device stops answering (fault injection).
    pub lose_after: Option<f64>,
}

impl SimWheel {
    /// Builds the simulated wheel.
    pub fn new(
        params: &Params,
        profile: Profile,
        driver: DriverParams,
        encoder_counts: u32,
        dt: f64,
    ) -> Result<Self, ParamError> {
        let w = 2.0 * core::f64::consts::PI * driver.bandwidth_hz;
        let j = params.steering_wheel.inertia;
        Ok(SimWheel {
            model: SteeringWheel::new(params.steering_wheel, dt)?,
            profile,
            kp: j * w * w,
            kd: 2.0 * driver.zeta * j * w,
            inertia: j,
            encoder_q: if encoder_counts == 0 {
                0.0
            } else {
                2.0 * core::f64::consts::PI / encoder_counts as f64
            },
            dt,
            tick: 0,
            enabled: false,
            torque_mode: false,
            lose_after: None,
        })
    }

    /// Whether the motor stage is enabled.
    pub fn is_enabled(&self) -> bool {
        self.enabled
    }

    /// The true (unquantized) state of the simulated wheel.
    pub fn true_state(&self) -> sbw_model::motor::MotorState {
        self.model.state()
    }

    fn lost(&self) -> bool {
        self.lose_after
            .is_some_and(|t| self.tick as f64 * self.dt >= t)
    }
}

impl SteeringWheelBackend for SimWheel {
    fn enable(&mut self) -> Result<(), BackendError> {
        self.enabled = true;
        Ok(())
    }

    fn disable(&mut self) -> Result<(), BackendError> {
        self.enabled = false;
        Ok(())
    }

    fn read(&mut self) -> Result<WheelSample, BackendError> {
        if self.lost() {
            return Err(BackendError::Lost);
        }
        let s = self.model.state();
        let angle = if self.encoder_q > 0.0 {
            (s.angle / self.encoder_q).round() * self.encoder_q
        } else {
            s.angle
        };
        Ok(WheelSample {
            angle,
            current: s.current,
        })
    }

    fn write(&mut self, cmd: WheelCommand) -> Result<(), BackendError> {
        if self.lost() {
            return Err(BackendError::Lost);
        }
        let t = self.tick as f64 * self.dt;
        let s = self.model.state();
        let hand = match self.profile.at(t) {
            DriverCommand::Angle(m) => {
                self.kp * (m.angle - s.angle)
                    + self.kd * (m.rate - s.rate)
                    + self.inertia * m.acceleration
            }
            DriverCommand::Torque(h) => h,
        };
        // disabled: the bridge is open, no current flows; torque mode: the
        // drive's own current loop delivers the torque
        let m = self.model.params();
        let v = if !self.enabled {
            voltage_for_current(m, 0.0, s.current, s.rate, self.dt)
        } else if self.torque_mode {
            voltage_for_current(m, cmd.torque / m.motor_constant, s.current, s.rate, self.dt)
        } else {
            cmd.voltage
        };
        self.tick += 1;
        // a refused step (non-finite command) leaves the wheel as it was; the
        // engine never sends one, and a plant error is not a device loss
        let _ = self.model.step(v, hand);
        Ok(())
    }
}

/// Simulated front axle: the coupled road-wheel plant.
pub struct SimAxle {
    plant: RoadWheelPlant,
    dt: f64,
    tick: u64,
    enabled: bool,
    /// Seconds after which the device stops answering (fault injection).
    pub lose_after: Option<f64>,
}

impl SimAxle {
    /// Builds the simulated axle at a speed (km/h) and friction.
    pub fn new(params: &Params, speed_kmh: f64, mu: f64, dt: f64) -> Result<Self, ParamError> {
        Ok(SimAxle {
            plant: RoadWheelPlant::new(
                params.front_axle,
                params.vehicle,
                params.tire,
                Operating {
                    speed: sbw_model::kmh_to_ms(speed_kmh),
                    mu,
                },
                dt,
            )?,
            dt,
            tick: 0,
            enabled: false,
            lose_after: None,
        })
    }

    /// Whether the motor stage is enabled.
    pub fn is_enabled(&self) -> bool {
        self.enabled
    }

    /// Plant outputs (yaw rate, lateral acceleration, aligning torque).
    pub fn outputs(&self) -> sbw_model::plant::RoadWheelOutputs {
        self.plant.outputs()
    }
}

impl FrontAxleBackend for SimAxle {
    fn enable(&mut self) -> Result<(), BackendError> {
        self.enabled = true;
        Ok(())
    }

    fn disable(&mut self) -> Result<(), BackendError> {
        self.enabled = false;
        Ok(())
    }

    fn read(&mut self) -> Result<[f64; 7], BackendError> {
        if self
            .lose_after
            .is_some_and(|t| self.tick as f64 * self.dt >= t)
        {
            return Err(BackendError::Lost);
        }
        let x = self.plant.state();
        Ok([x[0], x[1], x[2], x[3], x[4], x[5], x[6]])
    }

    fn write(&mut self, voltage: f64) -> Result<(), BackendError> {
        let v = if self.enabled {
            voltage
        } else {
            let x = self.plant.state();
            voltage_for_current(&self.plant.axle().motor, 0.0, x[2], x[1], self.dt)
        };
        self.tick += 1;
        let _ = self.plant.step(v, 0.0);
        Ok(())
    }
}
