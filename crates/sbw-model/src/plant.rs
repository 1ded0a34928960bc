//! The road-wheel plant: front axle ([`crate::front_axle`]), single-track
//! vehicle ([`crate::vehicle`]) and self-aligning torque ([`crate::tire`])
//! coupled into one linear system, stepped by exact ZOH; with a nonlinear
//! tyre, a relaxation length or a jacking torque, plus the nonlinear part
//! as forces held over the period.
//!
//! State (9): `[motor angle, motor rate, motor current, rack position, rack
//! velocity, road-wheel angle, road-wheel rate, yaw rate, sideslip]`.
//! Inputs (2): `[motor voltage, external torque on the road wheels]`.
//! The vehicle is driven by the road-wheel angle; the aligning torque,
//! linear in `(delta_f, r, beta)`, loads the road wheels. Speed and friction
//! are constant for a plant (the paper's assumption); a new speed means a
//! new plant, built outside the real-time path.
//!
//! Beyond the paper's linear tyre ([`TireParams::is_paper_linear`] false),
//! a step is
//!
//! ```text
//! base    = Ad x[k] + Bd u[k]
//! x~      = base + Bn D(x[k], alpha[k])                      (predicted)
//! x[k+1]  = base + Bn (D(x[k], alpha[k]) + D(x~, alpha~)) / 2
//! ```
//!
//! where `Ad`, `Bd` are the linear plant's exact ZOH (the same bits as the
//! linear plant's), `D = F_nl - F_lin` the difference of `[tau_road, F_yf,
//! F_yr]` (road torque on the wheels, front and rear lateral force) between
//! the chosen tyre at the tyre slips `alpha` plus the jacking torque and the
//! linear tyre the matrix `A` holds at the kinematic slips, and `Bn =
//! integral_0^dt exp(A s) ds [e_wheel / I_f, (e_r l_f / I + e_beta / (m V)),
//! (-e_r l_r / I + e_beta / (m V))]` the ZOH input columns of those three,
//! discretized once at construction apart from `Bd`. The difference is held
//! over the period at the mean of its value at the start and at the
//! predicted end (Heun's trapezoid, second order for a smooth tyre; the
//! brush forces are only C1 at zero slip, and `tests/model_physics.rs`
//! measures between first and second order against RK4 of the full
//! nonlinear model). Holding the start value alone was tried first and was
//! too coarse in sliding, where `D` nearly cancels the linear force
//! (`docs/model.md`, section 5). The tyre slips follow the kinematic slips
//! through the relaxation lag ([`tire::Relaxation`]), exact for a kinematic
//! slip moving linearly across the period. A step costs two tyre
//! evaluations and a 9x3 product more than the linear one; it allocates
//! nothing.

use crate::{
    front_axle::FrontAxleParams,
    linear::Discrete,
    motor::STATE_BOUND,
    tire::{self, Relaxation, TireParams, Tires},
    vehicle::{VehicleParams, MAX_SPEED, MIN_SPEED},
    ParamError, StateSpace, StepError,
};
use nalgebra::{SMatrix, SVector, Vector2, Vector3};

/// Number of plant states.
pub const N: usize = 9;

/// Indices into the plant state.
pub mod idx {
    /// Front-axle motor angle, rad.
    pub const MOTOR_ANGLE: usize = 0;
    /// Front-axle motor rate, rad/s.
    pub const MOTOR_RATE: usize = 1;
    /// Front-axle motor current, A.
    pub const MOTOR_CURRENT: usize = 2;
    /// Rack position, m.
    pub const RACK_POSITION: usize = 3;
    /// Rack velocity, m/s.
    pub const RACK_VELOCITY: usize = 4;
    /// Road-wheel angle delta_f, rad.
    pub const ROAD_WHEEL_ANGLE: usize = 5;
    /// Road-wheel rate, rad/s.
    pub const ROAD_WHEEL_RATE: usize = 6;
    /// Yaw rate r, rad/s.
    pub const YAW_RATE: usize = 7;
    /// Sideslip beta, rad.
    pub const SIDESLIP: usize = 8;
}

/// The operating point of a plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Operating {
    /// Vehicle speed, m/s.
    pub speed: f64,
    /// Road friction coefficient mu (dimensionless).
    pub mu: f64,
}

impl Operating {
    /// Checks speed and friction, naming them `speed` and `mu`.
    pub fn validate(&self) -> Result<(), ParamError> {
        ParamError::range("speed", self.speed, MIN_SPEED, MAX_SPEED)?;
        ParamError::range("mu", self.mu, 0.05, 2.0)?;
        Ok(())
    }
}

/// Builds the coupled continuous model.
pub fn coupled_state_space(
    axle: &FrontAxleParams,
    vehicle: &VehicleParams,
    tire: &TireParams,
    op: Operating,
) -> StateSpace<N, 2> {
    let fa = axle.state_space();
    let vm = vehicle.state_space(op.speed);
    let mut a = SMatrix::<f64, N, N>::zeros();
    a.fixed_view_mut::<7, 7>(0, 0).copy_from(&fa.a);
    a.fixed_view_mut::<2, 2>(7, 7).copy_from(&vm.a);
    // vehicle driven by the road-wheel angle
    a[(7, idx::ROAD_WHEEL_ANGLE)] = vm.b[0];
    a[(8, idx::ROAD_WHEEL_ANGLE)] = vm.b[1];
    // aligning torque = c (beta + l_f r / V - delta_f) on the road wheels
    let c = vehicle.c_f * tire.total_trail() * op.mu / axle.wheel_inertia;
    a[(idx::ROAD_WHEEL_RATE, idx::SIDESLIP)] += c;
    a[(idx::ROAD_WHEEL_RATE, idx::YAW_RATE)] += c * vehicle.l_f / op.speed;
    a[(idx::ROAD_WHEEL_RATE, idx::ROAD_WHEEL_ANGLE)] -= c;
    let mut b = SMatrix::<f64, N, 2>::zeros();
    b.fixed_view_mut::<7, 2>(0, 0).copy_from(&fa.b);
    StateSpace { a, b }
}

/// Everything an observer of the road-wheel plant may want after a step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RoadWheelOutputs {
    /// Front-axle motor angle, rad.
    pub motor_angle: f64,
    /// Front-axle motor rate, rad/s.
    pub motor_rate: f64,
    /// Front-axle motor current i_a2, A.
    pub motor_current: f64,
    /// Rack position, m.
    pub rack_position: f64,
    /// Road-wheel angle delta_f, rad.
    pub road_wheel_angle: f64,
    /// Yaw rate r, rad/s.
    pub yaw_rate: f64,
    /// Sideslip beta, rad.
    pub sideslip: f64,
    /// Front slip angle alpha_f the tyre acts at (after the relaxation
    /// lag, if any), rad.
    pub front_slip: f64,
    /// Road torque on the road wheels about the kingpins, Nm: the
    /// self-aligning torque tau_a plus the jacking torque (if any).
    pub aligning_torque: f64,
    /// Lateral acceleration a_y = V (beta' + r), m/s^2.
    pub lateral_acceleration: f64,
}

/// Largest magnitude of the external road-wheel torque input, Nm; larger
/// inputs are clamped.
pub const WHEEL_TORQUE_LIMIT: f64 = 1.0e4;

/// The discrete road-wheel plant at a fixed period, speed and friction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadWheelPlant {
    axle: FrontAxleParams,
    vehicle: VehicleParams,
    tire: TireParams,
    op: Operating,
    ss: StateSpace<N, 2>,
    disc: Discrete<N, 2>,
    x: SVector<f64, N>,
    nl: Nonlinear,
}

/// What a plant beyond the paper's linear tyre adds: the tyres, the held
/// force columns and the relaxation states.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Nonlinear {
    /// False: the paper's linear tyre, stepped by `disc` alone.
    on: bool,
    tires: Tires,
    /// ZOH columns of `[road torque, F_yf, F_yr]`.
    bn: SMatrix<f64, N, 3>,
    /// Tyre slips `[alpha_f, alpha_r]` after the relaxation lag, rad.
    slip: [f64; 2],
    /// The exact relaxation lag.
    lag: Relaxation,
}

/// The held-force input columns `[road torque on the wheels, F_yf, F_yr]`
/// of the coupled continuous model.
pub fn force_columns(
    axle: &FrontAxleParams,
    vehicle: &VehicleParams,
    op: Operating,
) -> SMatrix<f64, N, 3> {
    let mut b = SMatrix::<f64, N, 3>::zeros();
    let mv = vehicle.mass * op.speed;
    b[(idx::ROAD_WHEEL_RATE, 0)] = 1.0 / axle.wheel_inertia;
    b[(idx::YAW_RATE, 1)] = vehicle.l_f / vehicle.yaw_inertia;
    b[(idx::SIDESLIP, 1)] = 1.0 / mv;
    b[(idx::YAW_RATE, 2)] = -vehicle.l_r / vehicle.yaw_inertia;
    b[(idx::SIDESLIP, 2)] = 1.0 / mv;
    b
}

impl RoadWheelPlant {
    /// Validates everything and discretizes at period `dt` seconds.
    pub fn new(
        axle: FrontAxleParams,
        vehicle: VehicleParams,
        tire: TireParams,
        op: Operating,
        dt: f64,
    ) -> Result<Self, ParamError> {
        axle.validate()?;
        vehicle.validate()?;
        tire.validate()?;
        op.validate()?;
        ParamError::positive("period", dt)?;
        let ss = coupled_state_space(&axle, &vehicle, &tire, op);
        let bad_period = |_| ParamError {
            field: "period",
            value: dt,
            requirement: crate::Requirement::Positive,
        };
        let disc = ss.discretize(dt).map_err(bad_period)?;
        let on = !tire.is_paper_linear();
        // a separate discretization, so that `disc` keeps its bits
        let bn = if on {
            StateSpace {
                a: ss.a,
                b: force_columns(&axle, &vehicle, op),
            }
            .discretize(dt)
            .map_err(bad_period)?
            .bd
        } else {
            SMatrix::zeros()
        };
        Ok(RoadWheelPlant {
            axle,
            vehicle,
            tire,
            op,
            ss,
            disc,
            x: SVector::zeros(),
            nl: Nonlinear {
                on,
                tires: Tires::new(&tire, &vehicle, op.mu),
                bn,
                slip: [0.0; 2],
                lag: Relaxation::new(tire.relaxation_length, op.speed, dt),
            },
        })
    }

    /// The tyres of this plant.
    pub fn tires(&self) -> &Tires {
        &self.nl.tires
    }

    /// Tyre parameters.
    pub fn tire(&self) -> &TireParams {
        &self.tire
    }

    /// The tyre slips `[alpha_f, alpha_r]` the forces act at (the kinematic
    /// slips through the relaxation lag; the kinematic ones without it),
    /// rad.
    pub fn tire_slip(&self) -> [f64; 2] {
        if self.nl.on {
            self.nl.slip
        } else {
            self.kinematic_slip(&self.x)
        }
    }

    /// The kinematic slips `[alpha_f, alpha_r]` of a state, rad.
    pub fn kinematic_slip(&self, x: &SVector<f64, N>) -> [f64; 2] {
        let v = self.op.speed;
        let (r, beta) = (x[idx::YAW_RATE], x[idx::SIDESLIP]);
        [
            tire::front_slip_angle(beta, r, self.vehicle.l_f, v, x[idx::ROAD_WHEEL_ANGLE]),
            tire::rear_slip_angle(beta, r, self.vehicle.l_r, v),
        ]
    }

    /// The held-force input columns after discretization (zero for the
    /// paper's linear tyre).
    pub fn force_columns_discrete(&self) -> &SMatrix<f64, N, 3> {
        &self.nl.bn
    }

    /// The continuous coupled model.
    pub fn state_space(&self) -> &StateSpace<N, 2> {
        &self.ss
    }

    /// The discrete coupled model.
    pub fn discrete(&self) -> &Discrete<N, 2> {
        &self.disc
    }

    /// Operating point.
    pub fn operating(&self) -> Operating {
        self.op
    }

    /// Front-axle parameters.
    pub fn axle(&self) -> &FrontAxleParams {
        &self.axle
    }

    /// Vehicle parameters.
    pub fn vehicle(&self) -> &VehicleParams {
        &self.vehicle
    }

    /// Raw state.
    pub fn state(&self) -> &SVector<f64, N> {
        &self.x
    }

    /// Sets the raw state (initial conditions, tests); the tyre slips are
    /// set to the state's kinematic slips (a relaxed tyre).
    pub fn set_state(&mut self, x: SVector<f64, N>) {
        self.x = x;
        self.nl.slip = self.kinematic_slip(&x);
    }

    /// Sets the tyre slips `[alpha_f, alpha_r]` (rad) the forces act at, a
    /// tyre not yet relaxed to its kinematic slip (tests). Without a
    /// relaxation length the next step replaces them by the kinematic ones;
    /// the paper's linear tyre has none.
    pub fn set_tire_slip(&mut self, slip: [f64; 2]) {
        self.nl.slip = slip;
    }

    /// Outputs of the present state.
    pub fn outputs(&self) -> RoadWheelOutputs {
        if self.nl.on {
            return self.nonlinear_outputs();
        }
        let x = &self.x;
        let v = self.op.speed;
        let d = x[idx::ROAD_WHEEL_ANGLE];
        let (r, beta) = (x[idx::YAW_RATE], x[idx::SIDESLIP]);
        let alpha = tire::front_slip_angle(beta, r, self.vehicle.l_f, v, d);
        RoadWheelOutputs {
            motor_angle: x[idx::MOTOR_ANGLE],
            motor_rate: x[idx::MOTOR_RATE],
            motor_current: x[idx::MOTOR_CURRENT],
            rack_position: x[idx::RACK_POSITION],
            road_wheel_angle: d,
            yaw_rate: r,
            sideslip: beta,
            front_slip: alpha,
            aligning_torque: tire::aligning_torque(
                self.vehicle.c_f,
                self.tire.total_trail(),
                self.op.mu,
                alpha,
            ),
            // a_y = V (beta' + r), beta' from the sideslip row of the plant
            lateral_acceleration: {
                let a = &self.ss.a;
                let beta_dot = a[(idx::SIDESLIP, idx::YAW_RATE)] * r
                    + a[(idx::SIDESLIP, idx::SIDESLIP)] * beta
                    + a[(idx::SIDESLIP, idx::ROAD_WHEEL_ANGLE)] * d;
                v * (beta_dot + r)
            },
        }
    }

    /// Advances one period with `voltage` (clamped to the motor's supply
    /// limit) and an external road-wheel torque (clamped to
    /// [`WHEEL_TORQUE_LIMIT`]) held constant.
    pub fn step(&mut self, voltage: f64, wheel_torque: f64) -> Result<RoadWheelOutputs, StepError> {
        if !(voltage.is_finite() && wheel_torque.is_finite()) {
            return Err(StepError::NonFiniteInput);
        }
        let lim = self.axle.motor.voltage_limit;
        let u = Vector2::new(
            voltage.clamp(-lim, lim),
            wheel_torque.clamp(-WHEEL_TORQUE_LIMIT, WHEEL_TORQUE_LIMIT),
        );
        if self.nl.on {
            return self.nonlinear_step(&u);
        }
        let next = self.disc.step(&self.x, &u);
        if next.iter().all(|s| s.is_finite() && s.abs() < STATE_BOUND) {
            self.x = next;
            Ok(self.outputs())
        } else {
            Err(StepError::Diverged)
        }
    }

    /// The tyre forces of the present state at the tyre slips.
    pub fn tire_forces(&self) -> tire::TireForces {
        let s = self.tire_slip();
        self.nl
            .tires
            .forces(s[0], s[1], self.x[idx::ROAD_WHEEL_ANGLE])
    }

    /// The difference `F_nl - F_lin` of `[road torque, F_yf, F_yr]` between
    /// the tyre (at the tyre slips `slip`, with the jacking torque) and the
    /// linear tyre the matrix `A` holds (at the kinematic slips of `x`).
    fn held_difference(&self, x: &SVector<f64, N>, slip: &[f64; 2]) -> Vector3<f64> {
        let [af, ar] = self.kinematic_slip(x);
        let f = self
            .nl
            .tires
            .forces(slip[0], slip[1], x[idx::ROAD_WHEEL_ANGLE]);
        let v = &self.vehicle;
        let lin_torque = tire::aligning_torque(v.c_f, self.tire.total_trail(), self.op.mu, af);
        Vector3::new(
            f.aligning + f.jacking - lin_torque,
            f.front_force + v.c_f * af,
            f.rear_force + v.c_r * ar,
        )
    }

    /// The tyre slips at the end of a period from `x0` to `x1`.
    fn lagged_slip(&self, x0: &SVector<f64, N>, x1: &SVector<f64, N>) -> [f64; 2] {
        let (k0, k1) = (self.kinematic_slip(x0), self.kinematic_slip(x1));
        let (lag, s) = (&self.nl.lag, &self.nl.slip);
        [lag.step(s[0], k0[0], k1[0]), lag.step(s[1], k0[1], k1[1])]
    }

    /// One period: the linear ZOH plus the held difference, trapezoidal
    /// (Heun): predicted with the difference at the start, then held at the
    /// mean of the start's and the prediction's.
    fn nonlinear_step(&mut self, u: &Vector2<f64>) -> Result<RoadWheelOutputs, StepError> {
        let base = self.disc.step(&self.x, u);
        let d0 = self.held_difference(&self.x, &self.nl.slip);
        let predicted = base + self.nl.bn * d0;
        let d1 = self.held_difference(&predicted, &self.lagged_slip(&self.x, &predicted));
        let next = base + self.nl.bn * ((d0 + d1) * 0.5);
        let slip = self.lagged_slip(&self.x, &next);
        let ok = |s: &f64| s.is_finite() && s.abs() < STATE_BOUND;
        if next.iter().all(ok) && slip.iter().all(ok) {
            self.x = next;
            self.nl.slip = slip;
            Ok(self.outputs())
        } else {
            Err(StepError::Diverged)
        }
    }

    fn nonlinear_outputs(&self) -> RoadWheelOutputs {
        let x = &self.x;
        let f = self.tire_forces();
        RoadWheelOutputs {
            motor_angle: x[idx::MOTOR_ANGLE],
            motor_rate: x[idx::MOTOR_RATE],
            motor_current: x[idx::MOTOR_CURRENT],
            rack_position: x[idx::RACK_POSITION],
            road_wheel_angle: x[idx::ROAD_WHEEL_ANGLE],
            yaw_rate: x[idx::YAW_RATE],
            sideslip: x[idx::SIDESLIP],
            front_slip: self.nl.slip[0],
            aligning_torque: f.aligning + f.jacking,
            lateral_acceleration: f.lateral_acceleration,
        }
    }

    /// Static gain from a held motor angle to the road-wheel angle, with
    /// the aligning torque of this operating point acting (`loaded`) or not.
    /// Solves the rack, wheel and vehicle equations at equilibrium; `None`
    /// if singular.
    pub fn held_motor_gain(&self, loaded: bool) -> Option<f64> {
        let ss = if loaded {
            self.ss
        } else {
            let tire0 = TireParams::linear(0.0, 0.0);
            coupled_state_space(&self.axle, &self.vehicle, &tire0, self.op)
        };
        // States 3..9 at equilibrium with motor angle = 1, rate = 0.
        let arr = ss.a.fixed_view::<6, 6>(3, 3).into_owned();
        let a_th = ss.a.fixed_view::<6, 1>(3, 0).into_owned();
        let x = arr.lu().solve(&(-a_th))?;
        let g = x[idx::ROAD_WHEEL_ANGLE - 3];
        g.is_finite().then_some(g)
    }
}
