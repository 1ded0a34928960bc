//! Wheel synchronization: the front-axle LQR drives the front-axle motor so
//! that the road-wheel angle follows the steering-wheel angle through the
//! steering ratio, rejecting the self-aligning torque.
//!
//! It feeds back the full 7-state front axle. In the paper's HIL set-up the
//! front axle is simulated, so every state is available; a real road-wheel
//! actuator would need an observer, which this crate does not provide.
//!
//! Design model: the 7-state front axle of `sbw_model::front_axle` with the
//! aligning stiffness `C_f (t_p + t_m) mu_design` on the road wheels (the
//! part of the aligning torque that depends on the road-wheel angle; the
//! part from yaw rate and sideslip is a disturbance), discretized exactly
//! and augmented with the integral of the road-wheel angle error.
//!
//! Zero steady-state error comes from both: feed-forward of the design
//! model's equilibrium for the target angle (`x_ref = N_x d*`,
//! `V_ref = N_u d*`) and integral action, which removes what the model gets
//! wrong (the vehicle's share of the aligning torque, friction, parameter
//! error). The control is
//!
//! ```text
//! V = N_u d* - K_x (x - N_x d*) - K_z z,    z+ = z + dt (d_f - d*)
//! ```
//!
//! clamped to the supply; the integrator holds while the voltage saturates
//! in the direction it would push (no wind-up).

use crate::lqr::{bryson, dare, LqrError};
use nalgebra::{SMatrix, SVector};
use sbw_model::{front_axle::FrontAxleParams, tire::TireParams, vehicle::VehicleParams};

/// Front-axle state size.
pub const NX: usize = 7;
/// Augmented design size (state + integral).
pub const NA: usize = NX + 1;

/// Bryson maximum values for the wheel-synchronization LQR.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct WheelSyncTuning {
    /// Largest acceptable road-wheel angle error, deg.
    pub max_road_wheel_error_deg: f64,
    /// Largest acceptable integral of that error, deg s.
    pub max_integral_deg_s: f64,
    /// Largest acceptable motor rate deviation, rad/s.
    pub max_motor_rate: f64,
    /// Largest acceptable current, as a fraction of the stall current.
    pub max_current_fraction: f64,
    /// Road friction assumed in the design model.
    pub mu_design: f64,
}

impl Default for WheelSyncTuning {
    fn default() -> Self {
        WheelSyncTuning {
            max_road_wheel_error_deg: 0.1,
            max_integral_deg_s: 0.005,
            max_motor_rate: 50.0,
            max_current_fraction: 1.0,
            mu_design: 1.0,
        }
    }
}

impl WheelSyncTuning {
    /// Checks every field, naming it as `wheel_sync.<field>`.
    pub fn validate(&self) -> Result<(), sbw_model::ParamError> {
        use sbw_model::ParamError as E;
        E::range(
            "wheel_sync.max_road_wheel_error_deg",
            self.max_road_wheel_error_deg,
            1e-4,
            10.0,
        )?;
        E::range(
            "wheel_sync.max_integral_deg_s",
            self.max_integral_deg_s,
            1e-6,
            10.0,
        )?;
        E::range("wheel_sync.max_motor_rate", self.max_motor_rate, 1e-3, 1e4)?;
        E::range(
            "wheel_sync.max_current_fraction",
            self.max_current_fraction,
            1e-3,
            10.0,
        )?;
        E::range("wheel_sync.mu_design", self.mu_design, 0.05, 2.0)?;
        Ok(())
    }
}

/// The designed wheel-synchronization controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelSyncDesign {
    /// Discrete augmented design model `Ad`.
    pub ad: SMatrix<f64, NA, NA>,
    /// Discrete augmented design model `Bd`.
    pub bd: SMatrix<f64, NA, 1>,
    /// Bryson `Q`.
    pub q: SMatrix<f64, NA, NA>,
    /// Bryson `R`.
    pub r: SMatrix<f64, 1, 1>,
    /// LQR gain `[K_x, K_z]`.
    pub k: SMatrix<f64, 1, NA>,
    /// Equilibrium state per radian of road-wheel target.
    pub n_x: SVector<f64, NX>,
    /// Equilibrium voltage per radian of road-wheel target.
    pub n_u: f64,
}

/// Why the wheel-sync design failed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WheelSyncError {
    /// The LQR failed.
    Lqr(LqrError),
    /// The design model's equilibrium is singular.
    SingularEquilibrium,
}

impl core::fmt::Display for WheelSyncError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            WheelSyncError::Lqr(e) => write!(f, "{e}"),
            WheelSyncError::SingularEquilibrium => {
                f.write_str("design model has a singular equilibrium")
            }
        }
    }
}

impl core::error::Error for WheelSyncError {}

/// Designs the controller at period `dt`.
pub fn design(
    axle: &FrontAxleParams,
    vehicle: &VehicleParams,
    tire: &TireParams,
    tuning: &WheelSyncTuning,
    dt: f64,
) -> Result<WheelSyncDesign, WheelSyncError> {
    let mut ss = axle.state_space();
    let c = vehicle.c_f * tire.total_trail() * tuning.mu_design;
    ss.a[(6, 5)] -= c / axle.wheel_inertia;
    let d = ss
        .discretize(dt)
        .map_err(|_| WheelSyncError::Lqr(LqrError::NonFinite))?;
    let mut ad = SMatrix::<f64, NA, NA>::zeros();
    ad.fixed_view_mut::<NX, NX>(0, 0).copy_from(&d.ad);
    ad[(NX, 5)] = dt;
    ad[(NX, NX)] = 1.0;
    let mut bd = SMatrix::<f64, NA, 1>::zeros();
    bd.fixed_view_mut::<NX, 1>(0, 0)
        .copy_from(&d.bd.fixed_view::<NX, 1>(0, 0));
    let m = &axle.motor;
    let inf = f64::INFINITY;
    let stall = m.voltage_limit / m.resistance * tuning.max_current_fraction;
    let q = bryson(&[
        inf,
        tuning.max_motor_rate,
        stall,
        inf,
        inf,
        tuning.max_road_wheel_error_deg.to_radians(),
        inf,
        tuning.max_integral_deg_s.to_radians(),
    ])
    .map_err(WheelSyncError::Lqr)?;
    let r = bryson(&[m.voltage_limit]).map_err(WheelSyncError::Lqr)?;
    let lqr = dare(&ad, &bd, &q, &r).map_err(WheelSyncError::Lqr)?;
    // Equilibrium: [A B; C 0] [N_x; N_u] = [0; 1], C picks the road-wheel angle.
    let mut e = SMatrix::<f64, NA, NA>::zeros();
    e.fixed_view_mut::<NX, NX>(0, 0).copy_from(&ss.a);
    e.fixed_view_mut::<NX, 1>(0, NX)
        .copy_from(&ss.b.fixed_view::<NX, 1>(0, 0));
    e[(NX, 5)] = 1.0;
    let mut rhs = SVector::<f64, NA>::zeros();
    rhs[NX] = 1.0;
    let sol = e
        .lu()
        .solve(&rhs)
        .ok_or(WheelSyncError::SingularEquilibrium)?;
    if !sol.iter().all(|v| v.is_finite()) {
        return Err(WheelSyncError::SingularEquilibrium);
    }
    Ok(WheelSyncDesign {
        ad,
        bd,
        q,
        r,
        k: lqr.k,
        n_x: sol.fixed_view::<NX, 1>(0, 0).into_owned(),
        n_u: sol[NX],
    })
}

/// Wheel-sync state (the integral).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WheelSync {
    z: f64,
}

impl WheelSync {
    /// One tick: the front-axle voltage for road-wheel target `target`
    /// (rad) given the measured front-axle state `x` and the supply limit.
    /// Returns `(voltage, saturated)`.
    #[inline]
    pub fn step(
        &mut self,
        d: &WheelSyncDesign,
        x: &SVector<f64, NX>,
        target: f64,
        limit: f64,
        dt: f64,
    ) -> (f64, bool) {
        let xt = x - d.n_x * target;
        let mut u = d.n_u * target;
        for i in 0..NX {
            u -= d.k[(0, i)] * xt[i];
        }
        u -= d.k[(0, NX)] * self.z;
        let sat = u.abs() > limit;
        let dz = dt * (x[5] - target);
        // integrating dz changes u by -K_z dz; hold if that pushes further out
        if !(sat && -d.k[(0, NX)] * dz * u > 0.0) {
            self.z += dz;
        }
        (u.clamp(-limit, limit), sat)
    }

    /// Clears the integrator.
    pub fn reset(&mut self) {
        self.z = 0.0;
    }
}

/// Closed loop of this controller around the full 9-state road-wheel plant
/// (`sbw_model::plant`) at the plant's operating point, regulating to zero:
/// state `[plant x (9), z]`. Its spectral radius below 1 proves the design
/// stabilizes the real coupled plant, not just its design model.
pub fn closed_loop_with_plant(
    d: &WheelSyncDesign,
    plant: &sbw_model::Discrete<{ sbw_model::plant::N }, 2>,
    dt: f64,
) -> SMatrix<f64, 10, 10> {
    const P: usize = sbw_model::plant::N;
    let mut cl = SMatrix::<f64, 10, 10>::zeros();
    cl.fixed_view_mut::<P, P>(0, 0).copy_from(&plant.ad);
    for i in 0..P {
        for j in 0..NX {
            cl[(i, j)] -= plant.bd[(i, 0)] * d.k[(0, j)];
        }
        cl[(i, P)] = -plant.bd[(i, 0)] * d.k[(0, NX)];
    }
    cl[(P, 5)] = dt;
    cl[(P, P)] = 1.0;
    cl
}
