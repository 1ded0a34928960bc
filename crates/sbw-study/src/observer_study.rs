//! The front-axle observer against full-state feedback: a comparison that
//! varies only where wheel synchronization gets its state from.
//!
//! Two front axles, the same coupled road-wheel plant (`sbw-model`, with
//! the vehicle and the tyre's aligning torque), the same wheel-sync design
//! and the same road-wheel target sequence (a steering-wheel profile over
//! the steering ratio):
//! - *full state*: wheel sync reads the plant's true 7 front-axle states
//!   (what the paper's simulated HIL allowed, and what the daemon did before
//!   the observer);
//! - *observer*: the plant is measured by the daemon's simulated sensors
//!   (`sbw_hil::backend::sim::sensors`: quantized encoder, current noise,
//!   optional one-period delay of the whole sample) and commanded by a
//!   `Controller` (its observer and wheel sync, the daemon's code) fed those
//!   measurements and a steering-wheel angle of `target x ratio`; its
//!   steering-wheel outputs are not used.
//!
//! Figures: the observer arm's estimation error of the road-wheel angle,
//! the road torque (Nm about the kingpins) and the rack force it implies
//! (`road torque / r_L`), and both arms' road-wheel tracking error.

use sbw_control::{
    config::Actuation, wheel_sync::WheelSync, AxleInputs, AxleStatus, ControlConfig, Controller,
    Design, DesignError, Inputs,
};
use sbw_hil::backend::sim::{
    driver::{DriverCommand, Profile},
    sensors::{Sensor, SensorConfig},
    voltage_for_current,
};
use sbw_model::{
    plant::{idx, Operating, RoadWheelPlant},
    Params,
};

/// Error statistics of one signal after the settling time.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct ErrorStats {
    /// Root mean square.
    pub rms: f64,
    /// Largest magnitude.
    pub max: f64,
}

#[derive(Default)]
struct Acc {
    sum2: f64,
    max: f64,
    n: u64,
}

impl Acc {
    fn add(&mut self, e: f64) {
        self.sum2 += e * e;
        self.max = self.max.max(e.abs());
        self.n += 1;
    }
    fn stats(&self) -> ErrorStats {
        ErrorStats {
            rms: (self.sum2 / self.n.max(1) as f64).sqrt(),
            max: self.max,
        }
    }
}

/// The comparison's figures.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct ObserverFigures {
    /// Observer: road-wheel angle estimate error, deg.
    pub road_wheel_estimate_deg: ErrorStats,
    /// Observer: road-torque estimate error, Nm about the kingpins.
    pub road_torque_estimate_nm: ErrorStats,
    /// Observer: rack-force estimate error, N (road torque over r_L).
    pub rack_force_estimate_n: ErrorStats,
    /// Peak magnitude of the true road torque, Nm (for scale).
    pub road_torque_peak_nm: f64,
    /// Road-wheel tracking error with the observer, deg.
    pub tracking_observer_deg: ErrorStats,
    /// Road-wheel tracking error with full-state feedback, deg.
    pub tracking_full_state_deg: ErrorStats,
}

/// Why the comparison could not run.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    /// The controller (or a plant) could not be designed.
    #[error(transparent)]
    Design(#[from] DesignError),
    /// A plant refused a step (diverged or a non-finite command).
    #[error("{arm} plant step at t = {t} s: {error}")]
    Step {
        /// Which arm: `full state` or `observer`.
        arm: &'static str,
        /// When.
        t: f64,
        /// What.
        error: sbw_model::StepError,
    },
}

impl From<sbw_model::ParamError> for StudyError {
    fn from(e: sbw_model::ParamError) -> Self {
        StudyError::Design(e.into())
    }
}

/// One manoeuvre of the comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct Manoeuvre {
    /// The steering-wheel profile (its angle over the steering ratio is the
    /// road-wheel target).
    pub profile: Profile,
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Road friction.
    pub mu: f64,
    /// Period, s.
    pub dt: f64,
    /// Length, periods.
    pub ticks: u64,
    /// Statistics start after this many periods.
    pub settle_ticks: u64,
}

/// Runs both arms through `m`, with the observer arm measured by `sensors`.
pub fn compare(
    params: &Params,
    cfg: &ControlConfig,
    sensors: SensorConfig,
    m: &Manoeuvre,
) -> Result<ObserverFigures, StudyError> {
    let Manoeuvre {
        profile,
        speed_kmh,
        mu,
        dt,
        ticks,
        settle_ticks,
    } = m;
    let (speed_kmh, mu, dt, ticks, settle_ticks) = (*speed_kmh, *mu, *dt, *ticks, *settle_ticks);
    let design = Design::new(params, cfg, dt)?;
    let op = Operating {
        speed: sbw_model::kmh_to_ms(speed_kmh),
        mu,
    };
    let new_plant = || RoadWheelPlant::new(params.front_axle, params.vehicle, params.tire, op, dt);
    let mut full = new_plant()?;
    let mut obs_plant = new_plant()?;
    let mut sync_full = WheelSync::default();
    let mut controller = Controller::from_design(design);
    let mut sensor = Sensor::new(sensors, dt, 0x5eed_0002);
    let sd = *design.wheel_sync_design();
    let motor = params.front_axle.motor;
    let k = motor.motor_constant;
    let limit = design.front_axle_limit();
    let r_l = params.front_axle.steering_arm;
    let period = (dt * 1e9).round() as u64;
    let mode = cfg.front_axle_actuation;
    // the command as the drive executes it: volts, or an ideal current loop
    let volts = |cmd: f64, x: &nalgebra::SVector<f64, 9>| match mode {
        Actuation::Voltage => cmd,
        Actuation::Torque => voltage_for_current(
            &motor,
            cmd / k,
            x[idx::MOTOR_CURRENT],
            x[idx::MOTOR_RATE],
            dt,
        ),
    };
    let (mut e_angle, mut e_torque, mut e_force, mut t_obs, mut t_full) = (
        Acc::default(),
        Acc::default(),
        Acc::default(),
        Acc::default(),
        Acc::default(),
    );
    let mut peak = 0.0f64;
    let x0 = obs_plant.state();
    sensor.sample_with(0, x0[idx::MOTOR_ANGLE], x0[idx::MOTOR_CURRENT], 0.0);
    for n in 0..ticks {
        let t = n as f64 * dt;
        let steering = match profile.at(t) {
            DriverCommand::Angle(m) => m.angle,
            DriverCommand::Torque(_) => 0.0,
        };
        // the controller's own target, bit for bit
        let target = steering / params.steering_ratio;
        // full state
        let x = *full.state();
        let xs = x.fixed_rows::<7>(0).into_owned();
        let (u, _) = sync_full.step(&sd, &xs, target, speed_kmh, limit, dt);
        full.step(volts(u, &x), 0.0)
            .map_err(|error| StudyError::Step {
                arm: "full state",
                t,
                error,
            })?;
        // observer on the measured signals
        let m = sensor.measured();
        let out = controller.step(&Inputs {
            steering_angle: steering,
            front_axle: AxleInputs {
                motor_angle: m.position,
                motor_current: m.current,
                status: AxleStatus::Fresh,
            },
            speed_kmh,
            ..Inputs::default()
        });
        let est = out.estimate;
        let u = out.front_axle_command;
        let xo = *obs_plant.state();
        if n >= settle_ticks {
            let road = obs_plant.outputs();
            e_angle.add((est.road_wheel_angle - xo[idx::ROAD_WHEEL_ANGLE]).to_degrees());
            e_torque.add(est.road_torque - road.aligning_torque);
            e_force.add((est.road_torque - road.aligning_torque) / r_l);
            peak = peak.max(road.aligning_torque.abs());
            t_obs.add((xo[idx::ROAD_WHEEL_ANGLE] - target).to_degrees());
            t_full.add((x[idx::ROAD_WHEEL_ANGLE] - target).to_degrees());
        }
        obs_plant
            .step(volts(u, &xo), 0.0)
            .map_err(|error| StudyError::Step {
                arm: "observer",
                t,
                error,
            })?;
        let x1 = obs_plant.state();
        sensor.sample_with(
            (n + 1) * period,
            x1[idx::MOTOR_ANGLE],
            x1[idx::MOTOR_CURRENT],
            0.0,
        );
    }
    Ok(ObserverFigures {
        road_wheel_estimate_deg: e_angle.stats(),
        road_torque_estimate_nm: e_torque.stats(),
        rack_force_estimate_n: e_force.stats(),
        road_torque_peak_nm: peak,
        tracking_observer_deg: t_obs.stats(),
        tracking_full_state_deg: t_full.stats(),
    })
}
