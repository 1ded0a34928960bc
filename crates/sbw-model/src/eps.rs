//! Column-type electric power steering (EPS): the reference the paper judges
//! every result against (its ref. [15], Ancha et al. 2007).
//!
//! The driver's wheel angle is prescribed (the same angle input the SBW
//! system gets); the model returns the torque the driver would feel. A
//! torsion bar joins the steering wheel to the column; an assist motor on
//! the column adds torque along a speed-dependent boost curve; the column,
//! the reflected assist motor, the rack and the road wheels are one body at
//! the pinion (a rigid rack and pinion with overall ratio `G`); the road
//! wheels carry the self-aligning torque of the same single-track vehicle.
//!
//! ```text
//! tau_tb  = k_tb (th_sw - th_c) + c_tb (w_sw - w_c)
//! T_a     = T_max s(K(V) (tau_tb - tau_0 s(tau_tb / tau_0)) / T_max),  s(u) = u / sqrt(1 + u^2),  K(V) = K_0 / (1 + V / V_ref)
//! J_c w_c' = tau_tb + T_a - B_c w_c + tau_a / G,   delta_f = th_c / G
//! tau_driver = tau_tb + J_sw a_sw + B_sw w_sw
//! ```
//!
//! Two optional additions, both off in the shipped presets (so every
//! preset steps bit for bit as before them):
//!
//! - the dead band may grow with speed (`assist_deadband_speed_rise`,
//!   `d`): `tau_0(V) = tau_0 + d (V/V_ref) / (1 + V/V_ref)`, so a highway
//!   on-centre feel gets little assist below 1-2 Nm;
//! - LuGre friction at the column (`[eps.friction]`, the column's, the
//!   pinion's and the rack's lumped at the pinion, Nm): `- F` in the column
//!   equation, with `F` from [`crate::friction`] for the column rate at the
//!   start of each sub-step, held over it.
//!
//! Hands off ([`EpsReference::let_go`]): from then on the driver's angle is
//! not prescribed, the driver's torque is 0 and the steering wheel is a
//! body of its own, `J_sw a_sw = -tau_tb - B_sw w_sw`; the state grows by
//! `[th_sw, w_sw]` and the wheel returns by itself.
//!
//! The boost curve is nonlinear, so this model is integrated with
//! fourth-order Runge-Kutta on sub-steps of at most 0.5 ms, with the
//! driver's angle moving linearly inside a period (tested against a
//! fine-step reference).

use crate::{
    friction::{LuGreParams, LuGreState, ROTARY_BOUNDS},
    friction_fields,
    params::Bound,
    tire::{self, TireParams, Tires},
    vehicle::VehicleParams,
    ParamError, StepError,
};
use nalgebra::{SVector, Vector2, Vector4};

/// One RK4 sub-step of `h` seconds of a state `x` driven by the driver's
/// angle, which is `th0` at the sub-step's start and moves at `rate`
/// through it: `rk4_ramped!(x, th0, rate, h, |s, th| derivative)`, the
/// derivative an expression of the stage's state `s` and angle `th`. The
/// stages are evaluated explicitly (the angle at each stage's time). A
/// macro rather than a function taking a closure: the derivative is
/// expanded in place, where a closure called 8 times a tick was not
/// inlined (about 200 instructions a tick more for the EPS reference; with the
/// macro `sine_45` costs 19 more than the code it replaced, 6533).
macro_rules! rk4_ramped {
    ($x:expr, $th0:expr, $rate:expr, $h:expr, |$s:ident, $th:ident| $f:expr) => {{
        let (x0, th0, rate, h) = ($x, $th0, $rate, $h);
        let k1 = {
            let ($s, $th) = (&x0, th0);
            $f
        };
        let k2 = {
            let ($s, $th) = (&(x0 + k1 * (h / 2.0)), th0 + rate * h / 2.0);
            $f
        };
        let k3 = {
            let ($s, $th) = (&(x0 + k2 * (h / 2.0)), th0 + rate * h / 2.0);
            $f
        };
        let k4 = {
            let ($s, $th) = (&(x0 + k3 * h), th0 + rate * h);
            $f
        };
        let mut x = x0;
        x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
        x
    }};
}

/// Parameters of the EPS reference model.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct EpsParams {
    /// Overall steering ratio G: column angle per road-wheel angle.
    pub steering_ratio: f64,
    /// Steering-wheel (rim) inertia above the torsion bar J_sw, kg m^2.
    pub wheel_inertia: f64,
    /// Steering-wheel viscous damping B_sw, Nm s/rad.
    pub wheel_damping: f64,
    /// Torsion-bar stiffness k_tb, Nm/rad.
    pub torsion_bar_stiffness: f64,
    /// Torsion-bar damping c_tb, Nm s/rad.
    pub torsion_bar_damping: f64,
    /// Equivalent inertia at the pinion J_c (column, reflected assist motor,
    /// rack, road wheels), kg m^2.
    pub column_inertia: f64,
    /// Equivalent viscous damping at the pinion B_c, Nm s/rad.
    pub column_damping: f64,
    /// Assist gain K_0 at standstill (assist torque per torsion-bar torque
    /// beyond the dead band), dimensionless.
    pub assist_gain: f64,
    /// Speed V_ref at which the assist gain has halved, km/h.
    pub assist_speed_ref_kmh: f64,
    /// Assist dead band tau_0 of torsion-bar torque, Nm.
    pub assist_deadband: f64,
    /// Largest assist torque at the column T_max, Nm.
    pub assist_limit: f64,
    /// Growth d of the assist dead band with speed, Nm: the dead band is
    /// `tau_0 + d (V/V_ref) / (1 + V/V_ref)` (`d` at infinite speed, `d/2`
    /// at `V_ref`). 0 (the default): the dead band is `tau_0` at every
    /// speed.
    #[cfg_attr(feature = "serde", serde(default))]
    pub assist_deadband_speed_rise: f64,
    /// Friction of the column, the pinion and the rack lumped at the
    /// pinion (`[eps.friction]`), Nm and rad/s of the column. Absent: none.
    #[cfg_attr(feature = "serde", serde(default))]
    pub friction: LuGreParams,
}

impl EpsParams {
    /// Plausibility ranges, in field order, for a column EPS of a
    /// passenger car (the presets: the values of `configs/presets/*.toml`
    /// `[eps]`, the same in all three).
    pub const BOUNDS: [Bound; 12] = [
        // As the SBW ratio (`crate::params::STEERING_RATIO`).
        Bound::new(
            "eps.steering_ratio",
            crate::params::STEERING_RATIO.min,
            crate::params::STEERING_RATIO.max,
        ),
        // 1e-3 kg m^2 (a bare hub) to 1 kg m^2, 25 times a rim's 0.04.
        Bound::new("eps.wheel_inertia", 1e-3, 1.0),
        // 0 to 10 Nm s/rad: 500 times the presets' 0.02.
        Bound::new("eps.wheel_damping", 0.0, 10.0),
        // 10 Nm/rad (0.17 Nm/deg) to 1e4 Nm/rad (a near-rigid column);
        // torsion bars are 1-3 Nm/deg, the presets' 115 Nm/rad is 2.
        Bound::new("eps.torsion_bar_stiffness", 10.0, 1e4),
        // 0 to 10 Nm s/rad: 200 times the presets' 0.05.
        Bound::new("eps.torsion_bar_damping", 0.0, 10.0),
        // 1e-3 to 10 kg m^2 at the pinion, 100 times the presets' 0.09.
        Bound::new("eps.column_inertia", 1e-3, 10.0),
        // 0 to 100 Nm s/rad: 250 times the presets' 0.4.
        Bound::new("eps.column_damping", 0.0, 100.0),
        // 0 (unassisted) to 100; boost gains at standstill are 5-20, the
        // presets' 8.
        Bound::new("eps.assist_gain", 0.0, 100.0),
        // 1 km/h to 250 km/h, the model's top speed (the presets: 40).
        Bound::new("eps.assist_speed_ref_kmh", 1.0, 250.0),
        // 0 to 10 Nm of torsion-bar torque, more than a driver's whole
        // effort in normal driving (the presets: 0.3).
        Bound::new("eps.assist_deadband", 0.0, 10.0),
        // 0 to 1000 Nm at the column: 10 times a column EPS's 60-100 Nm
        // (the presets: 60).
        Bound::new("eps.assist_limit", 0.0, 1000.0),
        // 0 (a dead band independent of speed) to 10 Nm, as the dead band
        // itself; 1-2 Nm makes the highway on-centre feel of a production
        // boost curve.
        Bound::new("eps.assist_deadband_speed_rise", 0.0, 10.0),
    ];

    /// Every plausibility range, the column friction's
    /// (`eps.friction.*`, [`ROTARY_BOUNDS`]) included.
    pub fn bounds() -> impl Iterator<Item = Bound> {
        let names = friction_fields!("eps.friction");
        Self::BOUNDS.into_iter().chain(
            names
                .all()
                .into_iter()
                .zip(ROTARY_BOUNDS)
                .map(|(field, b)| Bound { field, ..b }),
        )
    }

    /// Checks every field against [`EpsParams::BOUNDS`], naming it as
    /// `eps.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        let v = [
            self.steering_ratio,
            self.wheel_inertia,
            self.wheel_damping,
            self.torsion_bar_stiffness,
            self.torsion_bar_damping,
            self.column_inertia,
            self.column_damping,
            self.assist_gain,
            self.assist_speed_ref_kmh,
            self.assist_deadband,
            self.assist_limit,
            self.assist_deadband_speed_rise,
        ];
        for (b, v) in Self::BOUNDS.iter().zip(v) {
            b.check(v)?;
        }
        self.friction
            .validate(&friction_fields!("eps.friction"), &ROTARY_BOUNDS)
    }

    /// The assist dead band at speed `v` (m/s), Nm:
    /// `tau_0 + d (V/V_ref) / (1 + V/V_ref)`.
    pub fn assist_deadband_at(&self, v: f64) -> f64 {
        let r = v * 3.6 / self.assist_speed_ref_kmh;
        self.assist_deadband + self.assist_deadband_speed_rise * (r / (1.0 + r))
    }

    /// Assist gain K(V) at speed `v` (m/s).
    pub fn assist_gain_at(&self, v: f64) -> f64 {
        self.assist_gain / (1.0 + v * 3.6 / self.assist_speed_ref_kmh)
    }

    /// The boost curve: assist torque for a torsion-bar torque at speed `v`.
    ///
    /// A smooth (C-infinity) form of the classic dead band, linear gain and
    /// limit, with the algebraic sigmoid `s(u) = u / sqrt(1 + u^2)`:
    /// `T_max s(K(V) (tau - tau_0 s(tau / tau_0)) / T_max)`. Near zero it
    /// grows as `tau^3`, well past the dead band it is
    /// `K(V) (tau - tau_0 sgn tau)`, and it never exceeds `T_max`. Smooth,
    /// because RK4 loses its order at a kink (a piecewise-linear curve cost
    /// two orders of magnitude of accuracy in the fine-step test); algebraic
    /// rather than `tanh` because it is evaluated 8 times a tick and a square
    /// root is one instruction.
    pub fn assist_torque(&self, torsion_bar_torque: f64, v: f64) -> f64 {
        // with no speed rise the dead band is `assist_deadband` exactly
        // (x + 0 = x)
        self.assist_torque_with(
            torsion_bar_torque,
            self.assist_deadband_at(v),
            self.assist_gain_at(v),
        )
    }

    /// [`EpsParams::assist_torque`] with the dead band and the gain at the
    /// speed given (the stepper's speed is fixed: it computes them once).
    fn assist_torque_with(&self, torsion_bar_torque: f64, deadband: f64, gain: f64) -> f64 {
        let s = |u: f64| u / libm::sqrt(1.0 + u * u);
        let tau = torsion_bar_torque;
        let excess = if deadband > 0.0 {
            tau - deadband * s(tau / deadband)
        } else {
            tau
        };
        let raw = gain * excess;
        if self.assist_limit > 0.0 {
            self.assist_limit * s(raw / self.assist_limit)
        } else {
            0.0
        }
    }
}

/// Driver input for one period: wheel angle, rate and acceleration at the
/// start of the period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WheelMotion {
    /// Steering-wheel angle, rad.
    pub angle: f64,
    /// Steering-wheel rate, rad/s.
    pub rate: f64,
    /// Steering-wheel acceleration, rad/s^2.
    pub acceleration: f64,
}

/// What the EPS reference reports after a step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpsOutputs {
    /// Torque the driver applies to the wheel, Nm.
    pub driver_torque: f64,
    /// Torsion-bar torque, Nm.
    pub torsion_bar_torque: f64,
    /// Assist torque at the column, Nm.
    pub assist_torque: f64,
    /// Column (pinion) angle, rad.
    pub column_angle: f64,
    /// Road-wheel angle, rad.
    pub road_wheel_angle: f64,
    /// Self-aligning torque on the road wheels, Nm.
    pub aligning_torque: f64,
    /// Lateral acceleration, m/s^2.
    pub lateral_acceleration: f64,
    /// Yaw rate of the reference's vehicle, rad/s.
    pub yaw_rate: f64,
    /// Steering-wheel angle, rad: the driver's (prescribed), or hands off
    /// the model's own.
    pub wheel_angle: f64,
    /// Steering-wheel rate, rad/s (as `wheel_angle`).
    pub wheel_rate: f64,
    /// Column friction held over the last sub-step, Nm (0 without).
    pub friction_torque: f64,
    /// Whether the driver has let go ([`EpsReference::let_go`]).
    pub hands_off: bool,
}

/// Sub-step length bound for the RK4 integration, s.
pub const MAX_SUBSTEP: f64 = 0.5e-3;

/// The EPS reference stepper. State `[column angle, column rate, r, beta]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpsReference {
    p: EpsParams,
    vehicle: VehicleParams,
    tire: TireParams,
    speed: f64,
    mu: f64,
    dt: f64,
    substeps: u32,
    /// The vehicle's continuous model at this speed (built once).
    vm: crate::StateSpace<2, 1>,
    /// Aligning stiffness `C_f (t_p + t_m) mu`, Nm/rad.
    c_align: f64,
    /// The tyres; used instead of `vm` and `c_align` when
    /// [`TireParams::has_nonlinear_forces`] (brush tyre, jacking torque).
    tires: Tires,
    x: Vector4<f64>,
    last: EpsOutputs,
    /// The column friction's bristle state.
    bristle: LuGreState,
    /// Hands off: the steering wheel's `[angle, rate]`, a state of the
    /// model; `None` while the driver's angle is prescribed.
    wheel: Option<[f64; 2]>,
    /// The friction held over the last sub-step, Nm.
    friction_torque: f64,
    /// The assist's dead band and gain at `speed`
    /// ([`EpsParams::assist_deadband_at`], [`EpsParams::assist_gain_at`]).
    assist_deadband: f64,
    assist_gain: f64,
    /// [`TireParams::has_nonlinear_forces`].
    nonlinear: bool,
}

impl EpsReference {
    /// Validates and builds the stepper at period `dt` seconds.
    pub fn new(
        p: EpsParams,
        vehicle: VehicleParams,
        tire: TireParams,
        op: crate::plant::Operating,
        dt: f64,
    ) -> Result<Self, ParamError> {
        p.validate()?;
        vehicle.validate()?;
        tire.validate()?;
        op.validate()?;
        ParamError::range("period", dt, 1e-6, 0.1)?;
        let substeps = libm::ceil(dt / MAX_SUBSTEP) as u32;
        p.friction.check_coupling(
            &friction_fields!("eps.friction"),
            p.column_inertia,
            dt / substeps.max(1) as f64,
        )?;
        Ok(EpsReference {
            p,
            vehicle,
            tire,
            speed: op.speed,
            mu: op.mu,
            dt,
            substeps: substeps.max(1),
            vm: vehicle.state_space(op.speed),
            c_align: vehicle.c_f * tire.total_trail() * op.mu,
            tires: Tires::new(&tire, &vehicle, op.mu),
            x: Vector4::zeros(),
            last: EpsOutputs::default(),
            bristle: LuGreState::default(),
            wheel: None,
            friction_torque: 0.0,
            assist_deadband: p.assist_deadband_at(op.speed),
            assist_gain: p.assist_gain_at(op.speed),
            nonlinear: tire.has_nonlinear_forces(),
        })
    }

    /// The driver lets go with the wheel at `angle` (rad) turning at
    /// `rate` (rad/s): from the next step on the wheel is a state of the
    /// model, the driver's torque is 0 and [`EpsReference::step_hands_off`]
    /// steps it. The angle and rate are those the last prescribed step
    /// ended with, for a continuous hand-over.
    pub fn let_go(&mut self, angle: f64, rate: f64) {
        self.wheel = Some([angle, rate]);
    }

    /// Whether the driver has let go.
    pub fn hands_off(&self) -> bool {
        self.wheel.is_some()
    }

    /// The column friction's bristle state.
    pub fn friction_state(&self) -> LuGreState {
        self.bristle
    }

    /// Raw state `[column angle, column rate, r, beta]`.
    pub fn state(&self) -> Vector4<f64> {
        self.x
    }

    /// Sets the raw state (initial conditions, tests).
    pub fn set_state(&mut self, x: Vector4<f64>) {
        self.x = x;
    }

    /// Derivative of the state for a driver wheel angle and rate (inlined:
    /// the call cost about a tenth of it, 8 times a tick).
    #[inline(always)]
    fn derivative(&self, x: &Vector4<f64>, th_sw: f64, w_sw: f64, friction: f64) -> Vector4<f64> {
        let p = &self.p;
        let tb = p.torsion_bar(th_sw, w_sw, x[0], x[1]);
        let ta = p.assist_torque_with(tb, self.assist_deadband, self.assist_gain);
        let delta = x[0] / p.steering_ratio;
        let alpha = tire::front_slip_angle(x[3], x[2], self.vehicle.l_f, self.speed, delta);
        if self.nonlinear {
            let (sat, r_dot, beta_dot) = self.nonlinear_vehicle(x, alpha, delta);
            let wdot = p.column_acceleration(tb, ta, x[1], sat / p.steering_ratio, friction);
            return Vector4::new(x[1], wdot, r_dot, beta_dot);
        }
        let sat = self.c_align * alpha;
        // `- friction` is `- 0.0` without friction: the same bits
        let wdot = p.column_acceleration(tb, ta, x[1], sat / p.steering_ratio, friction);
        let a = &self.vm.a;
        let b = &self.vm.b;
        Vector4::new(
            x[1],
            wdot,
            a[(0, 0)] * x[2] + a[(0, 1)] * x[3] + b[0] * delta,
            a[(1, 0)] * x[2] + a[(1, 1)] * x[3] + b[1] * delta,
        )
    }

    /// Derivative of the hands-off state `[column angle, column rate, r,
    /// beta, wheel angle, wheel rate]` (driver's torque 0).
    fn derivative_hands_off(&self, x: &SVector<f64, 6>, friction: f64) -> SVector<f64, 6> {
        let p = &self.p;
        let c = Vector4::new(x[0], x[1], x[2], x[3]);
        let d = self.derivative(&c, x[4], x[5], friction);
        let tb = p.torsion_bar(x[4], x[5], x[0], x[1]);
        let wheel_acc = (-tb - p.wheel_damping * x[5]) / p.wheel_inertia;
        SVector::<f64, 6>::from([d[0], d[1], d[2], d[3], x[5], wheel_acc])
    }

    /// The tyres' road torque on the wheels (aligning and jacking torque),
    /// `r'` and `beta'` from the tyre forces: `I r' = l_f F_yf - l_r F_yr`,
    /// `m V (beta' + r) = F_yf + F_yr`. No relaxation length here: the
    /// reference's tyres act at the kinematic slips (`docs/model.md`,
    /// section 4.3).
    fn nonlinear_vehicle(&self, x: &Vector4<f64>, alpha_f: f64, delta: f64) -> (f64, f64, f64) {
        let veh = &self.vehicle;
        let alpha_r = tire::rear_slip_angle(x[3], x[2], veh.l_r, self.speed);
        let f = self.tires.forces(alpha_f, alpha_r, delta);
        (
            f.aligning + f.jacking,
            (veh.l_f * f.front_force - veh.l_r * f.rear_force) / veh.yaw_inertia,
            f.lateral_acceleration / self.speed - x[2],
        )
    }

    fn outputs(&self, th_sw: f64, m: &WheelMotion) -> EpsOutputs {
        let p = &self.p;
        let x = &self.x;
        let tb = p.torsion_bar(th_sw, m.rate, x[0], x[1]);
        let delta = x[0] / p.steering_ratio;
        let alpha = tire::front_slip_angle(x[3], x[2], self.vehicle.l_f, self.speed, delta);
        let (aligning_torque, lateral_acceleration) = if self.nonlinear {
            let alpha_r = tire::rear_slip_angle(x[3], x[2], self.vehicle.l_r, self.speed);
            let f = self.tires.forces(alpha, alpha_r, delta);
            (f.aligning + f.jacking, f.lateral_acceleration)
        } else {
            (
                tire::aligning_torque(self.vehicle.c_f, self.tire.total_trail(), self.mu, alpha),
                self.vehicle
                    .lateral_acceleration(self.speed, x[2], x[3], delta),
            )
        };
        EpsOutputs {
            driver_torque: tb + p.wheel_inertia * m.acceleration + p.wheel_damping * m.rate,
            torsion_bar_torque: tb,
            assist_torque: p.assist_torque_with(tb, self.assist_deadband, self.assist_gain),
            column_angle: x[0],
            road_wheel_angle: delta,
            aligning_torque,
            lateral_acceleration,
            yaw_rate: x[2],
            wheel_angle: th_sw,
            wheel_rate: m.rate,
            friction_torque: self.friction_torque,
            hands_off: self.wheel.is_some(),
        }
    }

    /// Last outputs.
    pub fn last(&self) -> EpsOutputs {
        self.last
    }

    /// Advances one period from driver motion `m` (the angle moves at
    /// `m.rate` through the period). Returns the outputs at the end.
    ///
    /// Hands off ([`EpsReference::let_go`]) the motion is ignored and the
    /// step is [`EpsReference::step_hands_off`]'s.
    pub fn step(&mut self, m: WheelMotion) -> Result<EpsOutputs, StepError> {
        if self.wheel.is_some() {
            return self.step_hands_off();
        }
        if !(m.angle.is_finite() && m.rate.is_finite() && m.acceleration.is_finite()) {
            return Err(StepError::NonFiniteInput);
        }
        let h = self.dt / self.substeps as f64;
        let mut x = self.x;
        let mut bristle = self.bristle;
        let mut friction = 0.0;
        for k in 0..self.substeps {
            friction = self.p.column_friction(&mut bristle, x[1], h);
            let th0 = m.angle + m.rate * (k as f64 * h);
            x = rk4_ramped!(x, th0, m.rate, h, |s, th| self
                .derivative(s, th, m.rate, friction));
        }
        if !within_bound(&x, &bristle) {
            return Err(StepError::Diverged);
        }
        self.x = x;
        self.bristle = bristle;
        self.friction_torque = friction;
        let end = WheelMotion {
            angle: m.angle + m.rate * self.dt,
            ..m
        };
        self.last = self.outputs(end.angle, &end);
        Ok(self.last)
    }

    /// Advances one period hands off: the driver's torque is 0 and the
    /// steering wheel `[angle, rate]` is integrated with the rest (RK4 on
    /// the same sub-steps). Before [`EpsReference::let_go`] it lets go
    /// with the wheel where the last step left it.
    pub fn step_hands_off(&mut self) -> Result<EpsOutputs, StepError> {
        let [th, w] = self
            .wheel
            .unwrap_or([self.last.wheel_angle, self.last.wheel_rate]);
        let h = self.dt / self.substeps as f64;
        let mut x = SVector::<f64, 6>::from([self.x[0], self.x[1], self.x[2], self.x[3], th, w]);
        let mut bristle = self.bristle;
        let mut friction = 0.0;
        for _ in 0..self.substeps {
            friction = self.p.column_friction(&mut bristle, x[1], h);
            x = crate::linear::rk4_step(&x, h, |s| self.derivative_hands_off(s, friction));
        }
        if !within_bound(&x, &bristle) {
            return Err(StepError::Diverged);
        }
        self.x = Vector4::new(x[0], x[1], x[2], x[3]);
        self.wheel = Some([x[4], x[5]]);
        self.bristle = bristle;
        self.friction_torque = friction;
        let m = WheelMotion {
            angle: x[4],
            rate: x[5],
            acceleration: 0.0,
        };
        let mut out = self.outputs(x[4], &m);
        // nobody holds the wheel
        out.driver_torque = 0.0;
        self.last = out;
        Ok(out)
    }

    /// Small-signal hands-off model with assist gain `k` and no friction:
    /// state `[column angle, column rate, r, beta, wheel angle, wheel
    /// rate]`, no input (the driver's torque is 0).
    pub fn linearized_hands_off(&self, k: f64) -> crate::StateSpace<6, 1> {
        let p = &self.p;
        let held = self.linearized_with_assist(k);
        let mut a = nalgebra::SMatrix::<f64, 6, 6>::zeros();
        a.fixed_view_mut::<4, 4>(0, 0).copy_from(&held.a);
        // the wheel angle and rate were the held model's inputs
        a.fixed_view_mut::<4, 2>(0, 4).copy_from(&held.b);
        a[(4, 5)] = 1.0;
        let (ktb, ctb, j) = (
            p.torsion_bar_stiffness,
            p.torsion_bar_damping,
            p.wheel_inertia,
        );
        a[(5, 0)] = ktb / j;
        a[(5, 1)] = ctb / j;
        a[(5, 4)] = -ktb / j;
        a[(5, 5)] = (-ctb - p.wheel_damping) / j;
        crate::StateSpace {
            a,
            b: nalgebra::SMatrix::<f64, 6, 1>::zeros(),
        }
    }

    /// Small-signal model with the assist at its asymptotic gain `K(V)`
    /// (well past the dead band, below the limit): state `[column angle,
    /// column rate, r, beta]`, inputs `[wheel angle, wheel rate]`.
    pub fn linearized(&self) -> crate::StateSpace<4, 2> {
        self.linearized_with_assist(self.p.assist_gain_at(self.speed))
    }

    /// Small-signal model with assist gain `k` (0: inside the dead band,
    /// where the smooth boost curve gives no assist to first order).
    pub fn linearized_with_assist(&self, k: f64) -> crate::StateSpace<4, 2> {
        let p = &self.p;
        let g = p.steering_ratio;
        let k1 = 1.0 + k;
        let (ktb, ctb, j) = (
            p.torsion_bar_stiffness,
            p.torsion_bar_damping,
            p.column_inertia,
        );
        let veh = &self.vehicle;
        let v = self.speed;
        // aligning stiffness at zero slip (the jacking torque is not linearized)
        let cs = self.tires.aligning_stiffness();
        let vm = veh.state_space(v);
        let mut a = nalgebra::SMatrix::<f64, 4, 4>::zeros();
        a[(0, 1)] = 1.0;
        a[(1, 0)] = (-k1 * ktb - cs / (g * g)) / j;
        a[(1, 1)] = (-k1 * ctb - p.column_damping) / j;
        a[(1, 2)] = cs * veh.l_f / (v * g * j);
        a[(1, 3)] = cs / (g * j);
        a[(2, 0)] = vm.b[0] / g;
        a[(3, 0)] = vm.b[1] / g;
        a.fixed_view_mut::<2, 2>(2, 2).copy_from(&vm.a);
        let mut b = nalgebra::SMatrix::<f64, 4, 2>::zeros();
        b[(1, 0)] = k1 * ktb / j;
        b[(1, 1)] = k1 * ctb / j;
        crate::StateSpace { a, b }
    }

    /// Steady-state driver torque per steering-wheel angle with the assist
    /// at its asymptotic gain, Nm/rad, from the linearization. `None` if it
    /// is singular.
    pub fn small_angle_stiffness(&self) -> Option<f64> {
        self.stiffness_with_assist(self.p.assist_gain_at(self.speed))
    }

    /// Steady-state driver torque per steering-wheel angle at assist gain
    /// `k`, Nm/rad.
    pub fn stiffness_with_assist(&self, k: f64) -> Option<f64> {
        let ss = self.linearized_with_assist(k);
        let x = ss.a.lu().solve(&(-ss.b.column(0)))?;
        // tau_tb = k_tb (1 - th_c) per unit wheel angle
        Some(self.p.torsion_bar_stiffness * (1.0 - x[0]))
    }
}

/// The EPS column on its own, as a law renders it on the SBW wheel
/// (`sbw-control`'s `reference_model` law): the column equation of the
/// module doc, with the driver's angle the SBW wheel's measured one and
/// the road torque about the kingpins given (an estimate) instead of the
/// model's tyres and vehicle. State: the column angle and rate and the
/// column friction's bristle deflection; the parameters are passed to
/// every step ([`EpsParams::column_step`]), so the state holds dynamic
/// values only.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ColumnState {
    /// Column (pinion) angle `th_c`, rad.
    pub angle: f64,
    /// Column rate `w_c`, rad/s.
    pub rate: f64,
    /// The column friction's bristle deflection `z`, rad.
    pub bristle: f64,
}

/// What [`EpsParams::column_step`] returns, at the end of the period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ColumnOutputs {
    /// Torsion-bar torque `tau_tb`, Nm: what the EPS driver holds against
    /// (less the rim's own inertia and damping).
    pub torsion_bar_torque: f64,
    /// Assist torque at the column, Nm.
    pub assist_torque: f64,
    /// Column friction held over the last sub-step, Nm.
    pub friction_torque: f64,
}

impl EpsParams {
    /// The torsion-bar torque `k_tb (th_sw - th_c) + c_tb (w_sw - w_c)`, Nm.
    #[inline(always)]
    fn torsion_bar(&self, th_sw: f64, w_sw: f64, th_c: f64, w_c: f64) -> f64 {
        self.torsion_bar_stiffness * (th_sw - th_c) + self.torsion_bar_damping * (w_sw - w_c)
    }

    /// The column equation of the module doc solved for `w_c'`: torsion
    /// bar `tb`, assist `ta`, damping at rate `w_c`, the road torque at the
    /// column `road` (`tau_a / G`) and the friction held over the sub-step.
    #[inline(always)]
    fn column_acceleration(&self, tb: f64, ta: f64, w_c: f64, road: f64, friction: f64) -> f64 {
        (tb + ta - self.column_damping * w_c + road - friction) / self.column_inertia
    }

    /// The column friction for the sub-step that starts at column rate
    /// `w_c`, advancing the bristle copy `b` (0 and untouched without
    /// friction).
    fn column_friction(&self, b: &mut LuGreState, w_c: f64, h: f64) -> f64 {
        if self.friction.is_active() {
            b.step(&self.friction, w_c, h)
        } else {
            0.0
        }
    }

    /// Advances the column `s` one period of `dt` seconds (RK4 on the
    /// reference's sub-steps, at most [`MAX_SUBSTEP`]) from the driver's
    /// motion `m` (the angle moves at `m.rate` through the period, as in
    /// [`EpsReference::step`]) with the road torque `road_torque` (Nm about
    /// the kingpins, the sense of [`EpsOutputs::aligning_torque`]: it acts
    /// on the column as `road_torque / G`) held and the assist at speed
    /// `speed` (m/s). The same column equation, friction and RK4 sub-step
    /// as [`EpsReference`]'s (the functions both call); its vehicle and
    /// tyres are replaced by `road_torque`.
    ///
    /// A non-finite input is refused ([`StepError::NonFiniteInput`]) and a
    /// state that would leave the model's bound ([`StepError::Diverged`])
    /// is not taken; either way `s` is unchanged.
    pub fn column_step(
        &self,
        s: &mut ColumnState,
        m: WheelMotion,
        road_torque: f64,
        speed: f64,
        dt: f64,
    ) -> Result<ColumnOutputs, StepError> {
        if !(m.angle.is_finite()
            && m.rate.is_finite()
            && road_torque.is_finite()
            && speed.is_finite()
            && dt.is_finite()
            && dt > 0.0)
        {
            return Err(StepError::NonFiniteInput);
        }
        let (deadband, gain) = (self.assist_deadband_at(speed), self.assist_gain_at(speed));
        // the same sub-step rule as the reference's (at most MAX_SUBSTEP)
        let substeps = libm::ceil(dt / MAX_SUBSTEP).max(1.0);
        let h = dt / substeps;
        let road = road_torque / self.steering_ratio;
        let mut x = Vector2::new(s.angle, s.rate);
        let mut bristle = LuGreState { z: s.bristle };
        let mut friction = 0.0;
        for k in 0..substeps as u32 {
            friction = self.column_friction(&mut bristle, x[1], h);
            let th0 = m.angle + m.rate * (k as f64 * h);
            x = rk4_ramped!(x, th0, m.rate, h, |s, th_sw| {
                let tb = self.torsion_bar(th_sw, m.rate, s[0], s[1]);
                let ta = self.assist_torque_with(tb, deadband, gain);
                Vector2::new(s[1], self.column_acceleration(tb, ta, s[1], road, friction))
            });
        }
        if !within_bound(&x, &bristle) {
            return Err(StepError::Diverged);
        }
        *s = ColumnState {
            angle: x[0],
            rate: x[1],
            bristle: bristle.z,
        };
        let tb = self.torsion_bar(m.angle + m.rate * dt, m.rate, x[0], x[1]);
        Ok(ColumnOutputs {
            torsion_bar_torque: tb,
            assist_torque: self.assist_torque_with(tb, deadband, gain),
            friction_torque: friction,
        })
    }

    /// The column at rest under a steady road torque with the wheel held at
    /// `angle` (rad) and no friction: the column angle where the torsion
    /// bar and the assist balance `road_torque / G`
    /// (`tau_tb + T_a(tau_tb) = -road_torque / G`, solved by bisection on
    /// the monotone boost curve), for priming. `speed` in m/s.
    pub fn column_at_rest(&self, angle: f64, road_torque: f64, speed: f64) -> ColumnState {
        let (deadband, gain) = (self.assist_deadband_at(speed), self.assist_gain_at(speed));
        let want = -road_torque / self.steering_ratio;
        // tau + T_a(tau) is increasing; T_a is bounded by T_max
        let reach = libm::fabs(want) + 1.0;
        let (mut lo, mut hi) = (-reach, reach);
        for _ in 0..80 {
            let mid = 0.5 * (lo + hi);
            if mid + self.assist_torque_with(mid, deadband, gain) < want {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let tb = 0.5 * (lo + hi);
        ColumnState {
            angle: angle - tb / self.torsion_bar_stiffness,
            rate: 0.0,
            bristle: 0.0,
        }
    }
}

/// A stepped state the model may take: every value finite and inside
/// [`crate::motor::STATE_BOUND`], the friction's bristle finite.
fn within_bound<const N: usize>(x: &SVector<f64, N>, bristle: &LuGreState) -> bool {
    x.iter()
        .all(|v| v.is_finite() && v.abs() < crate::motor::STATE_BOUND)
        && bristle.z.is_finite()
}
