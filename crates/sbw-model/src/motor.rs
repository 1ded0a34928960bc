//! Permanent-magnet DC motor with a rigid load: the steering-wheel actuator
//! (paper eqs. (1)-(4), Table 1) and the electrical/mechanical core of the
//! front-axle actuator (eqs. (5)-(8), Table 2).
//!
//! As implemented (state `[angle, rate, current]`, inputs `[voltage, torque]`):
//!
//! ```text
//! angle'   = rate
//! rate'    = (k i - b rate + tau_ext) / J
//! current' = (V - R i - k rate) / L
//! ```
//!
//! One motor constant `k` serves as torque constant (Nm/A) and back-EMF
//! constant (V s/rad): in SI units they are the same number, and only then
//! does the energy balance close. The paper's (2) adds the back-EMF with a +
//! sign and its (1) uses the "lumped torque stiffness" as torque constant;
//! see `docs/model.md`.

use crate::{
    friction::{LuGreParams, LuGreState, ROTARY_BOUNDS},
    friction_fields,
    linear::StateSpace,
    params::Bound,
    ParamError, StepError,
};
use nalgebra::{Matrix3, Matrix3x2, SVector, Vector2, Vector3};

/// Parameters of a DC motor with its rigidly attached load, referred to the
/// motor shaft.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct DcMotorParams {
    /// Armature resistance R, ohm.
    pub resistance: f64,
    /// Armature inductance L, henry.
    pub inductance: f64,
    /// Motor constant k: torque per current, Nm/A, equal to back-EMF per
    /// speed, V s/rad.
    pub motor_constant: f64,
    /// Rotor plus rigid load inertia J, kg m^2.
    pub inertia: f64,
    /// Viscous damping b, Nm s/rad.
    pub damping: f64,
    /// Supply voltage limit: the drive can apply at most +/- this, V.
    pub voltage_limit: f64,
}

impl DcMotorParams {
    /// Plausibility ranges, in field order, for either motor of a
    /// passenger-car or bench steer-by-wire system, referred to the shaft
    /// the model uses (the steering-wheel shaft, the pinion), gear
    /// included. The presets span 0.12-5.64 ohm, 0.15-17 mH, 0.024-0.9
    /// Nm/A, 0.0036-0.045 kg m^2, 0.0036-0.05 Nm s/rad and 12-24 V.
    pub const BOUNDS: [Bound; 6] = [
        // 1 mohm is about the drive's cable and connectors alone, under the
        // 10-20 mohm of a 12 V EPS motor's winding; 100 ohm is a small
        // bench motor drawing 0.24 A at stall on 24 V.
        Bound::new("resistance", 1e-3, 100.0),
        // 1 uH is under the tens of uH of a low-voltage servo; 1 H is 60
        // times the paper's 17 mH.
        Bound::new("inductance", 1e-6, 1.0),
        // 1 mNm/A is a toy motor; 10 Nm/A is 11 times the passenger
        // preset's geared 0.9 Nm/A (a 0.1 Nm/A motor behind 100:1).
        Bound::new("motor_constant", 1e-3, 10.0),
        // 1e-5 kg m^2 is a bare 100 W servo rotor (a bench with no wheel);
        // 1 kg m^2 is 20 times a rim and rotor (0.045) and 15 times a
        // rotor reflected through an 18:1 gear.
        Bound::new("inertia", 1e-5, 1.0),
        // 0 is ideal bearings; 10 Nm s/rad asks 10 Nm of the hand at
        // 1 rad/s, 200 times the presets' largest.
        Bound::new("damping", 0.0, 10.0),
        // 5 V is a bench supply; 100 V is above the 60 V of automotive
        // voltage class A, which steering actuators stay within (12, 24,
        // 48 V).
        Bound::new("voltage_limit", 5.0, 100.0),
    ];

    /// The fields in the order of [`DcMotorParams::BOUNDS`].
    fn values(&self) -> [f64; 6] {
        [
            self.resistance,
            self.inductance,
            self.motor_constant,
            self.inertia,
            self.damping,
            self.voltage_limit,
        ]
    }

    /// Checks every field against [`DcMotorParams::BOUNDS`]; `fields` gives
    /// the dotted names used in errors (see
    /// [`motor_fields!`](crate::motor_fields)).
    pub fn validate(&self, fields: &MotorFieldNames) -> Result<(), ParamError> {
        for ((field, b), v) in fields
            .all()
            .into_iter()
            .zip(Self::BOUNDS)
            .zip(self.values())
        {
            ParamError::range(field, v, b.min, b.max)?;
        }
        Ok(())
    }

    /// The error for a model that cannot be discretized: the parameter
    /// furthest from 1 in orders of magnitude (the one that made it
    /// overflow), with [`crate::Requirement::Discretizable`].
    pub fn most_extreme(&self, names: &MotorFieldNames) -> ParamError {
        let fields = [
            (names.resistance, self.resistance),
            (names.inductance, self.inductance),
            (names.motor_constant, self.motor_constant),
            (names.inertia, self.inertia),
            (names.damping, self.damping),
        ];
        // a zero (no damping) is no extreme
        let decades = |v: f64| {
            if v == 0.0 {
                0.0
            } else {
                libm::fabs(libm::log10(libm::fabs(v)))
            }
        };
        let (field, value) =
            fields.iter().copied().fold(
                fields[0],
                |a, b| {
                    if decades(b.1) > decades(a.1) {
                        b
                    } else {
                        a
                    }
                },
            );
        ParamError {
            field,
            value,
            requirement: crate::Requirement::Discretizable,
        }
    }

    /// Continuous model, state `[angle, rate, current]`, inputs
    /// `[voltage, external torque]`.
    pub fn state_space(&self) -> StateSpace<3, 2> {
        let (r, l, k, j, b) = (
            self.resistance,
            self.inductance,
            self.motor_constant,
            self.inertia,
            self.damping,
        );
        StateSpace {
            a: Matrix3::new(
                0.0,
                1.0,
                0.0, //
                0.0,
                -b / j,
                k / j, //
                0.0,
                -k / l,
                -r / l,
            ),
            b: Matrix3x2::new(
                0.0,
                0.0, //
                0.0,
                1.0 / j, //
                1.0 / l,
                0.0,
            ),
        }
    }

    /// Steady state under a constant voltage with no external torque:
    /// `(rate, current)` per volt, from the closed form
    /// `rate = k V / (R b + k^2)`, `i = b V / (R b + k^2)`.
    pub fn steady_state_per_volt(&self) -> (f64, f64) {
        let den = self.resistance * self.damping + self.motor_constant * self.motor_constant;
        (self.motor_constant / den, self.damping / den)
    }

    /// Stall torque at the voltage limit, Nm: `k V_max / R`.
    pub fn stall_torque(&self) -> f64 {
        self.motor_constant * self.voltage_limit / self.resistance
    }

    /// Electrical time constant `L / R`, s.
    pub fn electrical_time_constant(&self) -> f64 {
        self.inductance / self.resistance
    }
}

/// Dotted field names used when validating a [`DcMotorParams`] in context.
#[derive(Debug, Clone, Copy)]
pub struct MotorFieldNames {
    /// Name of `resistance`.
    pub resistance: &'static str,
    /// Name of `inductance`.
    pub inductance: &'static str,
    /// Name of `motor_constant`.
    pub motor_constant: &'static str,
    /// Name of `inertia`.
    pub inertia: &'static str,
    /// Name of `damping`.
    pub damping: &'static str,
    /// Name of `voltage_limit`.
    pub voltage_limit: &'static str,
}

impl MotorFieldNames {
    /// The names in the order of [`DcMotorParams::BOUNDS`].
    pub fn all(&self) -> [&'static str; 6] {
        [
            self.resistance,
            self.inductance,
            self.motor_constant,
            self.inertia,
            self.damping,
            self.voltage_limit,
        ]
    }
}

/// Builds a [`MotorFieldNames`] with the fields under a literal prefix.
#[macro_export]
macro_rules! motor_fields {
    ($prefix:literal) => {
        $crate::motor::MotorFieldNames {
            resistance: concat!($prefix, ".resistance"),
            inductance: concat!($prefix, ".inductance"),
            motor_constant: concat!($prefix, ".motor_constant"),
            inertia: concat!($prefix, ".inertia"),
            damping: concat!($prefix, ".damping"),
            voltage_limit: concat!($prefix, ".voltage_limit"),
        }
    };
}

/// Largest magnitude of an external (driver hand) torque the steering-wheel
/// stepper accepts, Nm; larger inputs are clamped. No person steers with more.
pub const HAND_TORQUE_LIMIT: f64 = 200.0;

/// Sanity bound on any state of a stepper; beyond it the step reports
/// [`StepError::Diverged`] instead of marching towards infinity.
pub const STATE_BOUND: f64 = 1.0e12;

/// Discrete steering-wheel motor (the driver's wheel and its feedback motor
/// as one rigid body), stepped by exact ZOH at a fixed period, with
/// optional LuGre friction on the wheel's shaft ([`crate::friction`]): the
/// friction for the wheel's rate at the start of a period, averaged over
/// the period with the exact bristle update, is held as a torque against
/// the hand torque over that period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SteeringWheel {
    params: DcMotorParams,
    ss: StateSpace<3, 2>,
    disc: crate::linear::Discrete<3, 2>,
    x: Vector3<f64>,
    friction: LuGreParams,
    bristle: LuGreState,
    dt: f64,
    friction_torque: f64,
}

/// Snapshot of the steering-wheel motor state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorState {
    /// Angle, rad.
    pub angle: f64,
    /// Angular rate, rad/s.
    pub rate: f64,
    /// Armature current, A.
    pub current: f64,
}

impl SteeringWheel {
    /// Builds the stepper at period `dt`; validates the parameters. No
    /// friction.
    pub fn new(params: DcMotorParams, dt: f64) -> Result<Self, ParamError> {
        Self::with_friction(params, LuGreParams::NONE, dt)
    }

    /// Builds the stepper at period `dt` with `friction` on the wheel's
    /// shaft (validated as `friction.steering_wheel`, its coupling at this
    /// period and inertia checked by [`LuGreParams::check_coupling`]).
    pub fn with_friction(
        params: DcMotorParams,
        friction: LuGreParams,
        dt: f64,
    ) -> Result<Self, ParamError> {
        let names = motor_fields!("steering_wheel");
        params.validate(&names)?;
        ParamError::positive("period", dt)?;
        let ss = params.state_space();
        // a valid period and a model that does not discretize: a parameter
        // so extreme (1e308, 1e-30) that the model overflows; it is named
        let disc = ss.discretize(dt).map_err(|_| params.most_extreme(&names))?;
        let fnames = friction_fields!("friction.steering_wheel");
        friction.validate(&fnames, &ROTARY_BOUNDS)?;
        friction.check_coupling(&fnames, params.inertia, dt)?;
        Ok(SteeringWheel {
            params,
            ss,
            disc,
            x: Vector3::zeros(),
            friction,
            bristle: LuGreState::default(),
            dt,
            friction_torque: 0.0,
        })
    }

    /// The friction in use ([`LuGreParams::NONE`] without).
    pub fn friction(&self) -> &LuGreParams {
        &self.friction
    }

    /// The bristle state of the friction.
    pub fn friction_state(&self) -> LuGreState {
        self.bristle
    }

    /// Sets the bristle state (initial conditions, tests).
    pub fn set_friction_state(&mut self, s: LuGreState) {
        self.bristle = s;
    }

    /// The friction torque held over the last period (opposing the rate;
    /// 0 without friction), Nm.
    pub fn friction_torque(&self) -> f64 {
        self.friction_torque
    }

    /// The parameters in use.
    pub fn params(&self) -> &DcMotorParams {
        &self.params
    }

    /// The continuous model.
    pub fn state_space(&self) -> &StateSpace<3, 2> {
        &self.ss
    }

    /// The discrete model at the stepper's period.
    pub fn discrete(&self) -> &crate::linear::Discrete<3, 2> {
        &self.disc
    }

    /// Current state.
    pub fn state(&self) -> MotorState {
        MotorState {
            angle: self.x[0],
            rate: self.x[1],
            current: self.x[2],
        }
    }

    /// Raw state vector `[angle, rate, current]`.
    pub fn state_vector(&self) -> SVector<f64, 3> {
        self.x
    }

    /// Sets the state (for initial conditions and tests).
    pub fn set_state(&mut self, s: MotorState) {
        self.x = Vector3::new(s.angle, s.rate, s.current);
    }

    /// Acceleration `rate'` for the present state and inputs, rad/s^2
    /// (with the friction torque of the last period).
    pub fn acceleration(&self, hand_torque: f64) -> f64 {
        let p = &self.params;
        (p.motor_constant * self.x[2] - p.damping * self.x[1] + hand_torque - self.friction_torque)
            / p.inertia
    }

    /// Advances one period with `voltage` (clamped to the supply limit) and
    /// the driver's `hand_torque` (clamped to [`HAND_TORQUE_LIMIT`]) held
    /// constant. Non-finite inputs or a diverged state leave the state as it
    /// was and return an error.
    pub fn step(&mut self, voltage: f64, hand_torque: f64) -> Result<MotorState, StepError> {
        if !(voltage.is_finite() && hand_torque.is_finite()) {
            return Err(StepError::NonFiniteInput);
        }
        let v = voltage.clamp(-self.params.voltage_limit, self.params.voltage_limit);
        let t = hand_torque.clamp(-HAND_TORQUE_LIMIT, HAND_TORQUE_LIMIT);
        // friction off: the torque goes in untouched, bit for bit as
        // before friction existed
        let (t, bristle, f) = if self.friction.is_active() {
            let mut b = self.bristle;
            let f = b.step(&self.friction, self.x[1], self.dt);
            (t - f, b, f)
        } else {
            (t, self.bristle, 0.0)
        };
        let next = self.disc.step(&self.x, &Vector2::new(v, t));
        if f.is_finite()
            && bristle.z.is_finite()
            && next.iter().all(|s| s.is_finite() && s.abs() < STATE_BOUND)
        {
            self.x = next;
            self.bristle = bristle;
            self.friction_torque = f;
            Ok(self.state())
        } else {
            Err(StepError::Diverged)
        }
    }
}
