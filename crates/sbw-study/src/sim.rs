//! The simulated closed loop: the steering-wheel motor and the road-wheel
//! plant of `sbw-model`, the controller of `sbw-control`, a virtual driver,
//! and the EPS reference driven by the same steering-wheel angle. One call
//! to [`ClosedLoop::step`] is one period on the simulated clock; the
//! scenario runner and the daemon's sim backend step exactly this.
//!
//! Deterministic: the same parameters and input sequence give bit-identical
//! records (plain `f64` arithmetic in a fixed order, no clock, no threads).

use sbw_control::{config::Actuation, ControlConfig, Controller, DesignError, Inputs, Outputs};
use sbw_model::{
    eps::{EpsOutputs, EpsReference, WheelMotion},
    motor::SteeringWheel,
    plant::{Operating, RoadWheelOutputs, RoadWheelPlant},
    ParamError, Params, StepError,
};

/// The virtual driver's hand: a PD "muscle" that tracks an angle profile,
/// tuned by bandwidth and damping on the steering-wheel inertia, plus the
/// inertial feed-forward of the profile's acceleration. The default 20 Hz
/// is a stiff, test-rig-like driver: against 10 Nm of feedback the wheel
/// lags its profile by under 1 deg, so the EPS reference (driven by the
/// profile itself) and the SBW wheel see nearly the same angle.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriverParams {
    /// Closed-loop bandwidth of the driver's arm on the wheel, Hz.
    pub bandwidth_hz: f64,
    /// Damping ratio.
    pub zeta: f64,
}

impl Default for DriverParams {
    fn default() -> Self {
        DriverParams {
            bandwidth_hz: 20.0,
            zeta: 0.9,
        }
    }
}

/// What the driver does this period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriverInput {
    /// Track this steering-wheel angle (rad), rate (rad/s), acceleration
    /// (rad/s^2).
    Angle(WheelMotion),
    /// Apply this hand torque, Nm (0 for hands off).
    HandTorque(f64),
}

/// Simulation options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Road friction.
    pub mu: f64,
    /// Period, s.
    pub dt: f64,
    /// Encoder counts per steering-wheel turn (0: ideal angle). The paper's
    /// 500-line encoder gives 2000 with quadrature.
    pub encoder_counts: u32,
    /// The virtual driver.
    pub driver: DriverParams,
    /// Whether to run the EPS reference alongside.
    pub eps: bool,
}

/// One period's record.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickRecord {
    /// Simulated time at the end of the period, s.
    pub t: f64,
    /// Driver's angle reference, rad (NaN-free: 0 in hand-torque mode).
    pub angle_ref: f64,
    /// True steering-wheel angle, rad.
    pub steering_angle: f64,
    /// Steering-wheel rate, rad/s.
    pub steering_rate: f64,
    /// Steering-wheel motor current, A.
    pub steering_current: f64,
    /// Driver's hand torque, Nm.
    pub hand_torque: f64,
    /// Controller outputs.
    pub control: Outputs,
    /// Road-wheel plant outputs.
    pub road: RoadWheelOutputs,
    /// EPS reference outputs (zero when disabled).
    pub eps: EpsOutputs,
}

/// Why a simulation could not be built or stepped.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A parameter is out of range.
    #[error("{0}")]
    Param(#[from] ParamError),
    /// The controller design failed.
    #[error("controller design: {0}")]
    Design(#[from] DesignError),
    /// A plant refused a step.
    #[error("plant step at t = {t} s: {error}")]
    Step {
        /// When.
        t: f64,
        /// What.
        error: StepError,
    },
}

/// The closed loop.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    params: Params,
    opts: SimOptions,
    controller: Controller,
    wheel: SteeringWheel,
    plant: RoadWheelPlant,
    eps: Option<EpsReference>,
    kp: f64,
    kd: f64,
    tick: u64,
    last: TickRecord,
}

impl ClosedLoop {
    /// Builds and designs everything.
    pub fn new(params: &Params, cfg: &ControlConfig, opts: SimOptions) -> Result<Self, SimError> {
        ParamError::range("driver.bandwidth_hz", opts.driver.bandwidth_hz, 0.1, 50.0)?;
        ParamError::range("driver.zeta", opts.driver.zeta, 0.1, 5.0)?;
        let op = Operating {
            speed: sbw_model::kmh_to_ms(opts.speed_kmh),
            mu: opts.mu,
        };
        let controller = Controller::new(params, cfg, opts.dt)?;
        let wheel = SteeringWheel::new(params.steering_wheel, opts.dt)?;
        let plant =
            RoadWheelPlant::new(params.front_axle, params.vehicle, params.tire, op, opts.dt)?;
        let eps = if opts.eps {
            Some(EpsReference::new(
                params.eps,
                params.vehicle,
                params.tire,
                op,
                opts.dt,
            )?)
        } else {
            None
        };
        let w = 2.0 * core::f64::consts::PI * opts.driver.bandwidth_hz;
        let j = params.steering_wheel.inertia;
        Ok(ClosedLoop {
            params: *params,
            opts,
            controller,
            wheel,
            plant,
            eps,
            kp: j * w * w,
            kd: 2.0 * opts.driver.zeta * j * w,
            tick: 0,
            last: TickRecord::default(),
        })
    }

    /// The controller (designs, faults).
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// The parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The options.
    pub fn options(&self) -> &SimOptions {
        &self.opts
    }

    /// Last record.
    pub fn last(&self) -> &TickRecord {
        &self.last
    }

    /// A current-controlled drive (an ODrive in torque mode) emulated as
    /// ideal: the voltage that brings the current to `torque / k` by the end
    /// of the period (deadbeat on the exact electrical model, back-EMF at
    /// the present rate), within the supply.
    fn ideal_drive(&self, torque: f64, current: f64, rate: f64) -> f64 {
        let m = &self.params.steering_wheel;
        let a = (-m.resistance * self.opts.dt / m.inductance).exp();
        let b = (1.0 - a) / m.resistance;
        let i_ref = torque / m.motor_constant;
        ((i_ref - a * current) / b + m.motor_constant * rate)
            .clamp(-m.voltage_limit, m.voltage_limit)
    }

    fn encoder(&self, angle: f64) -> f64 {
        if self.opts.encoder_counts == 0 {
            angle
        } else {
            let q = 2.0 * core::f64::consts::PI / self.opts.encoder_counts as f64;
            (angle / q).round() * q
        }
    }

    /// One period: sense, control, drive, advance the plants.
    pub fn step(&mut self, driver: DriverInput) -> Result<TickRecord, SimError> {
        let t = (self.tick + 1) as f64 * self.opts.dt;
        let sw = self.wheel.state();
        let fa = *self.plant.state();
        let inputs = Inputs {
            steering_angle: self.encoder(sw.angle),
            steering_current: sw.current,
            front_axle: [fa[0], fa[1], fa[2], fa[3], fa[4], fa[5], fa[6]],
            speed_kmh: self.opts.speed_kmh,
            ramp_down: false,
            torque_scale: 1.0,
        };
        let control = self.controller.step(&inputs);
        let (hand, angle_ref, motion) = match driver {
            DriverInput::Angle(m) => (
                self.kp * (m.angle - sw.angle)
                    + self.kd * (m.rate - sw.rate)
                    + self.params.steering_wheel.inertia * m.acceleration,
                m.angle,
                m,
            ),
            DriverInput::HandTorque(h) => (
                h,
                0.0,
                WheelMotion {
                    angle: sw.angle,
                    rate: sw.rate,
                    acceleration: 0.0,
                },
            ),
        };
        let err = |error| SimError::Step { t, error };
        let volts = match self.controller.config().actuation {
            Actuation::Voltage => control.steering_voltage,
            Actuation::Torque => self.ideal_drive(control.motor_torque, sw.current, sw.rate),
        };
        let s = self.wheel.step(volts, hand).map_err(err)?;
        let road = self
            .plant
            .step(control.front_axle_voltage, 0.0)
            .map_err(err)?;
        let eps = match &mut self.eps {
            Some(e) => e.step(motion).map_err(err)?,
            None => EpsOutputs::default(),
        };
        self.tick += 1;
        self.last = TickRecord {
            t,
            angle_ref,
            steering_angle: s.angle,
            steering_rate: s.rate,
            steering_current: s.current,
            hand_torque: hand,
            control,
            road,
            eps,
        };
        Ok(self.last)
    }
}
