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
//! Zero steady-state error comes from both: feed-forward of the front
//! axle's equilibrium for the target angle (`x_ref = N_x(V) d*`,
//! `V_ref = N_u(V) d*`), computed with the aligning stiffness the car shows
//! in steady cornering at the present speed (tabulated every 10 km/h,
//! interpolated), and integral action, which removes what the feed-forward
//! gets wrong (the vehicle's transient share of the aligning torque, a
//! friction other than `mu_design`, parameter error). The control is
//!
//! ```text
//! V = N_u(V) d* - K_x (x - N_x(V) d*) - K_z z,   z+ = z + dt clamp(d_f - d*, band)
//! ```
//!
//! where `d*` is the target after a first-order reference filter
//! (`reference_time`, 10 ms): a two-degree-of-freedom design that keeps the
//! feedback stiff against the road while a fast steer does not ring the
//! lightly damped wheel-on-linkage mode.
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
    /// Time constant of the reference filter on the target, s (0: none).
    pub reference_time: f64,
    /// The integrator's input is the road-wheel error clamped to +/- this,
    /// deg.
    pub integral_band_deg: f64,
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
            reference_time: 0.0,
            integral_band_deg: 0.1,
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
        E::range("wheel_sync.reference_time", self.reference_time, 0.0, 1.0)?;
        E::range(
            "wheel_sync.integral_band_deg",
            self.integral_band_deg,
            1e-4,
            90.0,
        )?;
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
    /// Equilibrium state per radian of road-wheel target, at speeds
    /// `0, FF_STEP_KMH, 2 FF_STEP_KMH, ...`.
    pub n_x: [SVector<f64, NX>; FF_SPEEDS],
    /// Equilibrium voltage per radian of road-wheel target, same speeds.
    pub n_u: [f64; FF_SPEEDS],
    /// Reference filter coefficient `1 - exp(-dt / reference_time)`.
    pub reference_alpha: f64,
    /// The integrator's input is the error clamped to +/- this, rad.
    pub integral_band: f64,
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

/// Number of speeds in the feed-forward table.
pub const FF_SPEEDS: usize = 26;
/// Spacing of the feed-forward table, km/h (0 to 250 km/h).
pub const FF_STEP_KMH: f64 = 10.0;

/// The aligning stiffness the road wheels feel in steady cornering at speed
/// `v` (m/s): `C_f (t_p + t_m) mu (1 - beta/delta - l_f (r/delta) / V)`,
/// from the single-track steady-state gains. Near zero at low speed (a car
/// turning slowly steers kinematically, without slip), growing with speed.
pub fn steady_aligning_stiffness(
    vehicle: &VehicleParams,
    tire: &TireParams,
    mu: f64,
    v: f64,
) -> f64 {
    let v = v.max(sbw_model::vehicle::MIN_SPEED);
    let slip_per_delta =
        vehicle.sideslip_gain(v) + vehicle.l_f * vehicle.yaw_rate_gain(v) / v - 1.0;
    -vehicle.c_f * tire.total_trail() * mu * slip_per_delta
}

/// Equilibrium `[A B; C 0] [N_x; N_u] = [0; 1]` of the front axle with an
/// aligning stiffness `c_per_inertia` (per wheel inertia) on the road
/// wheels; `C` picks the road-wheel angle.
fn equilibrium(
    fa: &sbw_model::StateSpace<NX, 2>,
    c_per_inertia: f64,
) -> Result<(SVector<f64, NX>, f64), WheelSyncError> {
    let mut e = SMatrix::<f64, NA, NA>::zeros();
    e.fixed_view_mut::<NX, NX>(0, 0).copy_from(&fa.a);
    e[(6, 5)] -= c_per_inertia;
    e.fixed_view_mut::<NX, 1>(0, NX)
        .copy_from(&fa.b.fixed_view::<NX, 1>(0, 0));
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
    Ok((sol.fixed_view::<NX, 1>(0, 0).into_owned(), sol[NX]))
}

impl WheelSyncDesign {
    /// Interpolated feed-forward `(N_x, N_u)` at `v_kmh`.
    #[inline]
    pub fn feedforward(&self, v_kmh: f64) -> (SVector<f64, NX>, f64) {
        let f = (v_kmh / FF_STEP_KMH).clamp(0.0, (FF_SPEEDS - 1) as f64);
        let i = (f as usize).min(FF_SPEEDS - 2);
        let w = f - i as f64;
        (
            self.n_x[i] + (self.n_x[i + 1] - self.n_x[i]) * w,
            self.n_u[i] + w * (self.n_u[i + 1] - self.n_u[i]),
        )
    }
}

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
    // Feed-forward table: the steady state for a held target at each
    // tabulated speed, with the aligning stiffness the car really shows in
    // steady cornering at that speed.
    let fa = axle.state_space();
    let mut n_x = [SVector::<f64, NX>::zeros(); FF_SPEEDS];
    let mut n_u = [0.0; FF_SPEEDS];
    for i in 0..FF_SPEEDS {
        let v = sbw_model::kmh_to_ms(i as f64 * FF_STEP_KMH);
        let c = steady_aligning_stiffness(vehicle, tire, tuning.mu_design, v);
        let (x, u) = equilibrium(&fa, c / axle.wheel_inertia)?;
        n_x[i] = x;
        n_u[i] = u;
    }
    Ok(WheelSyncDesign {
        ad,
        bd,
        q,
        r,
        k: lqr.k,
        n_x,
        n_u,
        integral_band: tuning.integral_band_deg.to_radians(),
        reference_alpha: if tuning.reference_time > 0.0 {
            1.0 - libm::exp(-dt / tuning.reference_time)
        } else {
            1.0
        },
    })
}

/// Wheel-sync state (the integral and the reference filter).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WheelSync {
    z: f64,
    reference: f64,
    primed: bool,
}

impl WheelSync {
    /// One tick: the front-axle voltage for road-wheel target `raw_target`
    /// (rad) at speed `v_kmh`, given the measured front-axle state `x` and
    /// the supply limit.
    /// The target first passes a first-order reference filter of time
    /// constant `d.reference_time` (two-degree-of-freedom design: the
    /// feedback stays stiff against the road, a fast steer does not excite
    /// the wheel-on-linkage mode). Returns `(voltage, saturated)`.
    #[inline]
    pub fn step(
        &mut self,
        d: &WheelSyncDesign,
        x: &SVector<f64, NX>,
        raw_target: f64,
        v_kmh: f64,
        limit: f64,
        dt: f64,
    ) -> (f64, bool) {
        if !self.primed {
            self.reference = raw_target;
            self.primed = true;
        }
        self.reference += d.reference_alpha * (raw_target - self.reference);
        let target = self.reference;
        let (n_x, n_u) = d.feedforward(v_kmh);
        let xt = x - n_x * target;
        let mut u = n_u * target;
        for i in 0..NX {
            u -= d.k[(0, i)] * xt[i];
        }
        u -= d.k[(0, NX)] * self.z;
        let sat = u.abs() > limit;
        let e = x[5] - target;
        let dz = dt * e;
        // Integrate only near the target (integral separation: during a fast
        // steer the error is large for a moment and would wind the
        // integrator up into an overshoot), and not while the voltage
        // saturates in the direction integrating would push (integrating dz
        // changes u by -K_z dz).
        if libm::fabs(e) <= d.integral_band && !(sat && -d.k[(0, NX)] * dz * u > 0.0) {
            self.z += dz;
        }
        (u.clamp(-limit, limit), sat)
    }

    /// Clears the integrator and the reference filter.
    pub fn reset(&mut self) {
        self.z = 0.0;
        self.primed = false;
    }

    /// The filtered road-wheel target, rad.
    pub fn reference(&self) -> f64 {
        self.reference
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
