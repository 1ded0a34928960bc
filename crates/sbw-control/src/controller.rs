//! The per-tick controller: sanitizes inputs, runs the feedback-torque law,
//! the schedule, the envelope, the torque loop and wheel synchronization,
//! in that order, in O(1), without allocation or panics.

use crate::{
    config::{Actuation, ControlConfig, Scheduling},
    envelope::{Envelope, EnvelopeReport, Faults},
    feedback::{FeedbackLaw, Terms},
    lqr::LqrError,
    schedule::CELLS,
    torque_loop::{self, TorqueLoop, TorqueLoopGains},
    wheel_sync::{self, WheelSync, WheelSyncDesign, WheelSyncError, NX},
};
use core::fmt;
use nalgebra::SVector;
use sbw_model::{ParamError, Params};

/// Why the controller could not be designed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DesignError {
    /// A parameter or configuration value is out of range.
    Param(ParamError),
    /// An LQR design failed; `stage` names which.
    Lqr {
        /// Which design: `torque_loop[i]`, `torque_loop.fixed`, `wheel_sync`.
        stage: &'static str,
        /// The failure.
        error: LqrError,
    },
    /// The wheel-sync equilibrium is singular.
    SingularEquilibrium,
}

impl fmt::Display for DesignError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DesignError::Param(e) => write!(f, "{e}"),
            DesignError::Lqr { stage, error } => write!(f, "LQR design `{stage}` failed: {error}"),
            DesignError::SingularEquilibrium => {
                f.write_str("wheel-sync design model has a singular equilibrium")
            }
        }
    }
}

impl core::error::Error for DesignError {}

impl From<ParamError> for DesignError {
    fn from(e: ParamError) -> Self {
        DesignError::Param(e)
    }
}

/// Physical range of each front-axle state (magnitude): motor angle rad,
/// rate rad/s, current (replaced by `max_current`), rack m, m/s, road-wheel
/// angle rad (about 57 deg), rate rad/s.
pub const FRONT_AXLE_RANGE: [f64; NX] = [100.0, 1.0e3, 0.0, 0.5, 10.0, 1.0, 50.0];

/// Measurements for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Steering-wheel angle from the encoder, rad.
    pub steering_angle: f64,
    /// Steering-wheel motor current i_a1, A.
    pub steering_current: f64,
    /// Front-axle state `[motor angle, rate, current, rack position,
    /// velocity, road-wheel angle, rate]`; index 2 is i_a2.
    pub front_axle: [f64; NX],
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Ramp the feedback torque to zero (stop, or a fault upstream).
    pub ramp_down: bool,
    /// Scale on the torque demand before the envelope, clamped to [0, 1]
    /// (the daemon's fade-in at start; 1 otherwise).
    pub torque_scale: f64,
}

impl Default for Inputs {
    fn default() -> Self {
        Inputs {
            steering_angle: 0.0,
            steering_current: 0.0,
            front_axle: [0.0; NX],
            speed_kmh: 0.0,
            ramp_down: false,
            torque_scale: 1.0,
        }
    }
}

/// Commands and diagnostics of one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Outputs {
    /// Torque for the steering-wheel motor after the envelope, Nm, motor
    /// sign (positive turns the wheel positive). Sent as is in torque mode.
    pub motor_torque: f64,
    /// Steering-wheel motor voltage (voltage mode; zero in torque mode), V.
    pub steering_voltage: f64,
    /// Front-axle motor voltage, V.
    pub front_axle_voltage: f64,
    /// Road-wheel angle target `steering angle / ratio`, rad.
    pub road_wheel_target: f64,
    /// The target after wheel sync's reference filter, rad.
    pub road_wheel_reference: f64,
    /// The terms of eq. (24).
    pub terms: Terms,
    /// What the envelope did.
    pub envelope: EnvelopeReport,
    /// Latched faults (cleared only by [`Controller::clear_faults`]).
    pub faults: Faults,
    /// The torque loop's voltage saturated.
    pub torque_loop_saturated: bool,
    /// The wheel-sync voltage saturated.
    pub wheel_sync_saturated: bool,
}

/// The controller: designed once, stepped every period.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControlConfig,
    params: Params,
    dt: f64,
    law: FeedbackLaw,
    loops: [TorqueLoopGains; CELLS],
    fixed_loop: TorqueLoopGains,
    torque_loop: TorqueLoop,
    sync_design: WheelSyncDesign,
    sync: WheelSync,
    envelope: Envelope,
    faults: Faults,
    last_good: Inputs,
    last: Outputs,
}

fn lqr_err(stage: &'static str) -> impl Fn(LqrError) -> DesignError {
    move |error| DesignError::Lqr { stage, error }
}

impl Controller {
    /// Validates and designs everything for plant `params` at period `dt`.
    pub fn new(params: &Params, cfg: &ControlConfig, dt: f64) -> Result<Self, DesignError> {
        params.validate()?;
        cfg.validate()?;
        ParamError::range("period", dt, 1e-5, 0.05)?;
        let sw = &params.steering_wheel;
        const STAGES: [&str; CELLS] = ["torque_loop[0]", "torque_loop[1]", "torque_loop[2]"];
        let mut loops =
            [torque_loop::design(sw, dt, 1.0, 0.01).map_err(lqr_err(STAGES[0]))?; CELLS];
        for (i, l) in loops.iter_mut().enumerate() {
            *l = torque_loop::design(
                sw,
                dt,
                cfg.schedule.cells[i].max_torque_error,
                cfg.torque_loop.integral_time,
            )
            .map_err(lqr_err(STAGES[i]))?;
        }
        let fixed_loop = torque_loop::design(
            sw,
            dt,
            cfg.fixed.max_torque_error,
            cfg.torque_loop.integral_time,
        )
        .map_err(lqr_err("torque_loop.fixed"))?;
        let sync_design = wheel_sync::design(
            &params.front_axle,
            &params.vehicle,
            &params.tire,
            &cfg.wheel_sync,
            dt,
        )
        .map_err(|e| match e {
            WheelSyncError::Lqr(error) => DesignError::Lqr {
                stage: "wheel_sync",
                error,
            },
            WheelSyncError::SingularEquilibrium => DesignError::SingularEquilibrium,
        })?;
        let law = FeedbackLaw::new(
            cfg.torque_map,
            cfg.compensation,
            sw.motor_constant,
            params.front_axle.motor.motor_constant,
            cfg.current_filter_hz,
            cfg.signed_rms_time,
            dt,
        )?;
        Ok(Controller {
            cfg: *cfg,
            params: *params,
            dt,
            law,
            loops,
            fixed_loop,
            torque_loop: TorqueLoop::default(),
            sync_design,
            sync: WheelSync::default(),
            envelope: Envelope::new(cfg.envelope, dt)?,
            faults: Faults::NONE,
            last_good: Inputs::default(),
            last: Outputs::default(),
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &ControlConfig {
        &self.cfg
    }

    /// The period, s.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The torque-loop designs, one per Table 4 cell.
    pub fn torque_loop_designs(&self) -> &[TorqueLoopGains; CELLS] {
        &self.loops
    }

    /// The torque-loop design used with fixed gains.
    pub fn fixed_torque_loop_design(&self) -> &TorqueLoopGains {
        &self.fixed_loop
    }

    /// The wheel-sync design.
    pub fn wheel_sync_design(&self) -> &WheelSyncDesign {
        &self.sync_design
    }

    /// The envelope.
    pub fn envelope(&self) -> &Envelope {
        &self.envelope
    }

    /// Last outputs.
    pub fn last(&self) -> &Outputs {
        &self.last
    }

    /// Latched faults.
    pub fn faults(&self) -> Faults {
        self.faults
    }

    /// Clears latched faults (an operator action, never automatic) and
    /// restarts every filter and integrator from rest, so nothing of the
    /// faulty period survives. The torque restarts from zero.
    pub fn clear_faults(&mut self) {
        self.faults = Faults::NONE;
        self.law.reset();
        self.torque_loop.reset();
        self.sync.reset();
        self.envelope.reset();
    }

    /// Checks and sanitizes inputs: a non-finite value is replaced by the
    /// last good one and raises [`Faults::NON_FINITE`]; a finite value
    /// outside its physical range is clamped to it and raises
    /// [`Faults::OUT_OF_RANGE`]. Only sanitized values reach the filters and
    /// integrators, so one wild sample cannot poison their state.
    fn sanitize(&mut self, i: &Inputs) -> Inputs {
        let mut s = *i;
        let mut fault = Faults::NONE;
        let mut fix = |v: &mut f64, good: f64, lo: f64, hi: f64| {
            if !v.is_finite() {
                *v = good;
                fault.insert(Faults::NON_FINITE);
            } else if *v < lo || *v > hi {
                *v = v.clamp(lo, hi);
                fault.insert(Faults::OUT_OF_RANGE);
            }
        };
        let g = self.last_good;
        let max_angle = self.cfg.max_wheel_angle_deg.to_radians();
        let max_i = self.cfg.max_current;
        fix(
            &mut s.steering_angle,
            g.steering_angle,
            -max_angle,
            max_angle,
        );
        fix(&mut s.steering_current, g.steering_current, -max_i, max_i);
        fix(&mut s.speed_kmh, g.speed_kmh, 0.0, 300.0);
        for (k, (v, range)) in s.front_axle.iter_mut().zip(FRONT_AXLE_RANGE).enumerate() {
            let m = if k == 2 { max_i } else { range };
            fix(v, g.front_axle[k], -m, m);
        }
        self.faults.insert(fault);
        self.last_good = s;
        s
    }

    /// One period. O(1), allocation-free, panic-free; every output finite.
    pub fn step(&mut self, raw: &Inputs) -> Outputs {
        let inp = self.sanitize(raw);
        let v = inp.speed_kmh.clamp(0.0, 300.0);
        let sched = self.cfg.schedule.at(v, inp.steering_angle.to_degrees());
        let (k_feel, gains) = match self.cfg.scheduling {
            Scheduling::Table4 => {
                let a = &self.loops[sched.lower];
                let b = &self.loops[sched.lower + 1];
                let mut g = *a;
                g.k_i = a.k_i + sched.w * (b.k_i - a.k_i);
                g.k_z = a.k_z + sched.w * (b.k_z - a.k_z);
                (sched.k_feel, g)
            }
            Scheduling::Fixed => (self.cfg.fixed.k_feel, self.fixed_loop),
        };
        let d = self.law.derivatives(inp.steering_angle);
        let mut terms = self.law.step(
            &d,
            inp.steering_angle,
            v,
            inp.steering_current,
            inp.front_axle[2],
            k_feel,
        );
        if !terms.tau_total.is_finite() {
            self.faults.insert(Faults::NON_FINITE);
            terms.tau_total = 0.0;
        }
        if inp.ramp_down {
            self.faults.insert(Faults::RAMP_REQUESTED);
        }
        let ramp = !self.faults.is_empty();
        let scale = if raw.torque_scale.is_finite() {
            raw.torque_scale.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (motor_torque, env) = self.envelope.step(-terms.tau_total * scale, v, ramp);
        let sw = &self.params.steering_wheel;
        let (steering_voltage, tl_sat) = match self.cfg.actuation {
            Actuation::Voltage => self.torque_loop.step(
                &gains,
                sw,
                self.dt,
                motor_torque,
                inp.steering_current,
                d.rate,
            ),
            Actuation::Torque => (0.0, false),
        };
        let target = inp.steering_angle / self.params.steering_ratio;
        let x = SVector::<f64, NX>::from_column_slice(&inp.front_axle);
        let (fa_v, ws_sat) = self.sync.step(
            &self.sync_design,
            &x,
            target,
            v,
            self.params.front_axle.motor.voltage_limit,
            self.dt,
        );
        let finite_or_zero = |v: f64| if v.is_finite() { v } else { 0.0 };
        self.last = Outputs {
            motor_torque,
            steering_voltage: finite_or_zero(steering_voltage),
            front_axle_voltage: finite_or_zero(fa_v),
            road_wheel_target: target,
            road_wheel_reference: self.sync.reference(),
            terms,
            envelope: env,
            faults: self.faults,
            torque_loop_saturated: tl_sat,
            wheel_sync_saturated: ws_sat,
        };
        self.last
    }
}
