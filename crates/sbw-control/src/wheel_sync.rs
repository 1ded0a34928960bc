//! Wheel synchronization: the front-axle LQR drives the front-axle motor so
//! that the road-wheel angle follows the steering-wheel angle through the
//! steering ratio, rejecting the self-aligning torque.
//!
//! It feeds back the full 7-state front axle. In the paper's HIL set-up the
//! front axle is simulated, so every state is available; a real road-wheel
//! actuator measures only the motor angle and current, and
//! [`crate::observer`] estimates the rest.
//!
//! Two actuation modes ([`Actuation`]), one design type and one step:
//!
//! - Voltage: we command the motor voltage. Design model: the 7-state front
//!   axle of `sbw_model::front_axle`.
//! - Torque: the drive closes its own current loop and takes a motor torque
//!   (Nm). Design model: the mechanical part (6 states, the torque an
//!   input), kept in the 7-state layout with the current as a dummy state
//!   (row and column zero, no weight), so its gain on the current is zero
//!   and the step is the same code.
//!
//! Design model in both: the aligning stiffness `C_f (t_p + t_m) mu_design`
//! on the road wheels (the part of the aligning torque that depends on the
//! road-wheel angle; the part from yaw rate and sideslip is a disturbance),
//! discretized exactly and augmented with the integral of the road-wheel
//! angle error.
//!
//! Zero steady-state error comes from both: feed-forward of the front
//! axle's equilibrium for the target angle (`x_ref = N_x(V) d*`,
//! `V_ref = N_u(V) d*`), computed with the aligning stiffness the car shows
//! in steady cornering at the present speed (tabulated every 10 km/h,
//! interpolated), and integral action, which removes what the feed-forward
//! gets wrong (the vehicle's transient share of the aligning torque, a
//! friction other than `mu_design`, parameter error) *while the error is
//! inside the integral band*. The control is
//!
//! ```text
//! u = N_u(V) d* - K_x (x - N_x(V) d*) - K_z z,
//! z+ = z + dt (d_f - d*)   if |d_f - d*| <= band,   z+ = z otherwise
//! ```
//!
//! (integral separation). A load the feed-forward does not know that
//! holds the error outside the band is therefore not integrated away: on
//! the `passenger-feel` preset's brush tyre, whose aligning torque near
//! the limit is below the design's linear one, the road wheels run about
//! 0.6 deg past the target through a 120 km/h lane change (docs/control.md,
//! "Integral separation and loads the model does not know") without the
//! road-torque feed-forward. That feed-forward, on by default
//! ([`WheelSyncTuning::road_torque_feedforward`],
//! [`WheelSync::step_with_road_torque`]), holds against the road torque
//! the tables do not explain, from the front-axle observer's estimate,
//! beyond a dead band at the rack friction's level:
//! `u += N_ud(V) d_f`, the feedback on `x - N_x(V) d* - N_xd(V) d_f`. The
//! loop with it, the observer and the drive's one-tick delay, and the loop
//! without it (inside the dead band), are each stable around
//! straight-ahead in their linearization
//! (`crates/sbw-control/tests/observer.rs`,
//! `road_torque_feedforward_keeps_the_observed_loop_stable`); the switched
//! loop between them, saturation and the friction are covered by runs only.
//!
//! with `u` the voltage or the torque, `dt` the time since the previous
//! step (a multiple of the period after skipped deadlines), and `d*` the
//! target after an optional first-order reference filter
//! (`reference_time`; default 0, no filter, `d* = d_target`): a
//! two-degree-of-freedom design: with a filter set, the feedback stays
//! stiff against the road while a fast steer excites the lightly damped
//! wheel-on-linkage mode less.
//!
//! `u` is clamped to the command limit (the supply voltage, or the torque
//! limit [`WheelSyncDesign::command_limit`]); the integrator holds while the
//! command saturates in the direction it would push (no wind-up).
//!
//! Torque limit: the stall torque `k V_lim / R` times
//! `max_current_fraction`, the most torque the supply can produce at rest
//! (the voltage design already treats `max_current_fraction` of the stall
//! current as the largest acceptable current); a drive's own current limit,
//! when lower, belongs in that fraction.
//!
//! Torque mode, motor rate: a current-controlled drive takes away the
//! back-EMF damping `k^2 / R` the voltage design gets from the motor for
//! free, and it stays an ideal torque source only while it has voltage
//! headroom (`R i + k w < V_lim`). Its Bryson maximum motor rate is
//! therefore at most half the no-load speed, `V_lim / (2 k)`: the motor's
//! maximum-power point, where half the stall torque is still available.
//! With the voltage mode's 50 rad/s instead (the `passenger` preset's
//! no-load speed is 13 rad/s) a 5 deg road-wheel step saturates the torque
//! into a bang-bang limit cycle.

use crate::config::Actuation;
use crate::lqr::{bryson, dare, LqrError};
use nalgebra::{SMatrix, SVector};
use sbw_model::{
    front_axle::FrontAxleParams, tire::TireParams, vehicle::VehicleParams, StateSpace,
};

/// Front-axle state size.
pub const NX: usize = 7;
/// Augmented design size (state + integral).
pub const NA: usize = NX + 1;

/// Bryson maximum values for the wheel-synchronization LQR.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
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
    /// The integrator integrates the road-wheel error only while it is
    /// within +/- this (integral separation), deg.
    pub integral_band_deg: f64,
    /// Largest acceptable current, as a fraction of the stall current.
    pub max_current_fraction: f64,
    /// Road friction assumed in the design model.
    pub mu_design: f64,
    /// Feed the road torque the tables do not explain forward (see
    /// [`WheelSync::step_with_road_torque`]; docs/control.md, "Road-torque
    /// feed-forward"). Default `true`; `false` is wheel sync on its
    /// tables and integrator alone (configs/wheel-sync-no-feedforward.toml).
    pub road_torque_feedforward: bool,
    /// Time constant of the first-order filter on that torque, s: 0.03 by
    /// default; allowed 0.03-1. Unfiltered (the front-axle observer's
    /// estimate fed straight back) the loop was unstable, and with 5, 10
    /// and 20 ms a 15 deg step on `passenger-feel` oscillated or ended
    /// outside +/-0.5 % of its target (docs/control.md).
    pub road_torque_filter_s: f64,
    /// Dead band on that torque before the filter, Nm at the road wheels:
    /// the feed-forward holds only the part beyond +/- this (`d -
    /// clamp(d, -b, b)`); allowed 0-200. Not given (the default): the
    /// preset's rack sliding friction at the kingpins
    /// (`friction.rack.coulomb` times `front_axle.steering_arm`;
    /// `passenger-feel`: 150 N times 0.12 m, 18 Nm; 0 without friction),
    /// set by the controller's design ([`resolve_deadband`]). The
    /// observer's road torque includes the friction, and feeding it
    /// forward made the on-centre feel erratic (docs/control.md, "Friction
    /// and the dead band").
    pub road_torque_deadband_nm: Option<f64>,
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
            road_torque_feedforward: true,
            road_torque_filter_s: 0.03,
            road_torque_deadband_nm: None,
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
        E::range(
            "wheel_sync.road_torque_filter_s",
            self.road_torque_filter_s,
            0.03,
            1.0,
        )?;
        if let Some(b) = self.road_torque_deadband_nm {
            E::range("wheel_sync.road_torque_deadband_nm", b, 0.0, 200.0)?;
        }
        Ok(())
    }
}

/// The designed wheel-synchronization controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelSyncDesign {
    /// What the command is: volts or Nm.
    pub mode: Actuation,
    /// Discrete augmented design model `Ad` (torque mode: the current,
    /// index 2, is a dummy state with row and column zero).
    pub ad: SMatrix<f64, NA, NA>,
    /// Discrete augmented design model `Bd` (per V, or per Nm).
    pub bd: SMatrix<f64, NA, 1>,
    /// Bryson `Q`.
    pub q: SMatrix<f64, NA, NA>,
    /// Bryson `R`.
    pub r: SMatrix<f64, 1, 1>,
    /// LQR gain `[K_x, K_z]` (torque mode: zero on the current).
    pub k: SMatrix<f64, 1, NA>,
    /// Equilibrium state per radian of road-wheel target, at speeds
    /// `0, FF_STEP_KMH, 2 FF_STEP_KMH, ...` (index 2: the equilibrium
    /// current, in both modes).
    pub n_x: [SVector<f64, NX>; FF_SPEEDS],
    /// Equilibrium command (voltage, or motor torque) per radian of
    /// road-wheel target, same speeds.
    pub n_u: [f64; FF_SPEEDS],
    /// Steady aligning stiffness the tables assume, Nm/rad, same speeds
    /// ([`steady_aligning_stiffness`]).
    pub c_ss: [f64; FF_SPEEDS],
    /// Equilibrium state shift per Nm of road torque on the road wheels
    /// that the tables do not explain, the target held, same speeds:
    /// `[A B; C 0] [N_xd; N_ud] = [-b_road; 0]`.
    pub n_xd: [SVector<f64, NX>; FF_SPEEDS],
    /// Equilibrium command (voltage, or motor torque) per Nm of that
    /// torque, same speeds.
    pub n_ud: [f64; FF_SPEEDS],
    /// [`WheelSyncTuning::road_torque_feedforward`].
    pub road_torque_feedforward: bool,
    /// `1 - exp(-dt / road_torque_filter_s)` for one period.
    pub road_torque_alpha: f64,
    /// [`WheelSyncTuning::road_torque_filter_s`], s.
    pub road_torque_filter_s: f64,
    /// [`WheelSyncTuning::road_torque_deadband_nm`], Nm.
    pub road_torque_deadband: f64,
    /// Reference filter coefficient `1 - exp(-dt / reference_time)` for one
    /// period.
    pub reference_alpha: f64,
    /// Reference filter time constant, s (0: none).
    pub reference_time: f64,
    /// The integrator integrates the error only while it is within +/-
    /// this (integral separation), rad.
    pub integral_band: f64,
    /// Command limit: the supply voltage (V) or the torque limit (Nm).
    pub limit: f64,
    /// Motor constant `k`, Nm/A.
    pub motor_constant: f64,
    /// The period designed for, s.
    pub dt: f64,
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
    let mut rhs = SVector::<f64, NA>::zeros();
    rhs[NX] = 1.0;
    equilibrium_for(fa, c_per_inertia, &rhs)
}

/// The equilibrium under one Nm of external torque on the road wheels (the
/// plant's second input) with the road-wheel angle held at zero:
/// `[A B; C 0] [N_xd; N_ud] = [-b_road; 0]`.
fn disturbance_equilibrium(
    fa: &sbw_model::StateSpace<NX, 2>,
    c_per_inertia: f64,
) -> Result<(SVector<f64, NX>, f64), WheelSyncError> {
    let mut rhs = SVector::<f64, NA>::zeros();
    for i in 0..NX {
        rhs[i] = -fa.b[(i, 1)];
    }
    equilibrium_for(fa, c_per_inertia, &rhs)
}

fn equilibrium_for(
    fa: &sbw_model::StateSpace<NX, 2>,
    c_per_inertia: f64,
    rhs: &SVector<f64, NA>,
) -> Result<(SVector<f64, NX>, f64), WheelSyncError> {
    let mut e = SMatrix::<f64, NA, NA>::zeros();
    e.fixed_view_mut::<NX, NX>(0, 0).copy_from(&fa.a);
    e[(6, 5)] -= c_per_inertia;
    e.fixed_view_mut::<NX, 1>(0, NX)
        .copy_from(&fa.b.fixed_view::<NX, 1>(0, 0));
    e[(NX, 5)] = 1.0;
    let sol = e
        .lu()
        .solve(rhs)
        .ok_or(WheelSyncError::SingularEquilibrium)?;
    if !sol.iter().all(|v| v.is_finite()) {
        return Err(WheelSyncError::SingularEquilibrium);
    }
    Ok((sol.fixed_view::<NX, 1>(0, 0).into_owned(), sol[NX]))
}

impl WheelSyncDesign {
    /// The command limit to pass to [`WheelSync::step`]: the supply voltage
    /// in voltage mode, `k V_lim / R * max_current_fraction` (Nm) in torque
    /// mode.
    #[inline]
    pub fn command_limit(&self) -> f64 {
        self.limit
    }

    /// A first-order filter's coefficient over `dt`: `per_period` (the
    /// designed `1 - exp(-period / time)`) for one period, computed for any
    /// other elapsed time (after skipped deadlines; with a filter, 0 for a
    /// zero `dt`).
    #[inline]
    fn alpha_over(&self, per_period: f64, time: f64, dt: f64) -> f64 {
        if dt == self.dt {
            per_period
        } else {
            reference_alpha(time, dt)
        }
    }

    /// Interpolated `(c_ss, N_xd, N_ud)` at `v_kmh`: the steady aligning
    /// stiffness the tables assume and the equilibrium shift per Nm of road
    /// torque they do not explain.
    #[inline]
    pub fn disturbance_feedforward(&self, v_kmh: f64) -> (f64, SVector<f64, NX>, f64) {
        self.disturbance_at(speed_point(v_kmh))
    }

    /// Interpolated feed-forward `(N_x, N_u)` at `v_kmh`.
    #[inline]
    pub fn feedforward(&self, v_kmh: f64) -> (SVector<f64, NX>, f64) {
        self.feedforward_at(speed_point(v_kmh))
    }

    #[inline]
    fn feedforward_at(&self, (i, w): (usize, f64)) -> (SVector<f64, NX>, f64) {
        (
            self.n_x[i] + (self.n_x[i + 1] - self.n_x[i]) * w,
            self.n_u[i] + w * (self.n_u[i + 1] - self.n_u[i]),
        )
    }

    #[inline]
    fn disturbance_at(&self, (i, w): (usize, f64)) -> (f64, SVector<f64, NX>, f64) {
        (
            self.c_ss[i] + w * (self.c_ss[i + 1] - self.c_ss[i]),
            self.n_xd[i] + (self.n_xd[i + 1] - self.n_xd[i]) * w,
            self.n_ud[i] + w * (self.n_ud[i + 1] - self.n_ud[i]),
        )
    }
}

/// The tables' interval and weight at `v_kmh`: `(i, w)`, the value
/// `t[i] + w (t[i + 1] - t[i])`.
#[inline]
fn speed_point(v_kmh: f64) -> (usize, f64) {
    let f = (v_kmh / FF_STEP_KMH).clamp(0.0, (FF_SPEEDS - 1) as f64);
    let i = (f as usize).min(FF_SPEEDS - 2);
    (i, f - i as f64)
}

/// Designs the controller at period `dt` for actuation `mode`.
pub fn design(
    axle: &FrontAxleParams,
    vehicle: &VehicleParams,
    tire: &TireParams,
    tuning: &WheelSyncTuning,
    mode: Actuation,
    dt: f64,
) -> Result<WheelSyncDesign, WheelSyncError> {
    let fa = axle.state_space();
    let m = &axle.motor;
    let k_m = m.motor_constant;
    let c = vehicle.c_f * tire.total_trail() * tuning.mu_design;
    let mut a = fa.a;
    a[(6, 5)] -= c / axle.wheel_inertia;
    let stall_current = m.voltage_limit / m.resistance * tuning.max_current_fraction;
    let inf = f64::INFINITY;
    let bad = |_| WheelSyncError::Lqr(LqrError::NonFinite);
    let (d_ad, d_bd, max_current, max_rate, limit) = match mode {
        Actuation::Voltage => {
            let d = StateSpace { a, b: fa.b }.discretize(dt).map_err(bad)?;
            let bd = d.bd.fixed_view::<NX, 1>(0, 0).into_owned();
            (
                d.ad,
                bd,
                stall_current,
                tuning.max_motor_rate,
                m.voltage_limit,
            )
        }
        Actuation::Torque => {
            let mut d = torque_model(&a, k_m).discretize(dt).map_err(bad)?;
            drop_current(&mut d.ad, &mut d.bd);
            let max_rate = tuning.max_motor_rate.min(0.5 * m.voltage_limit / k_m);
            (d.ad, d.bd, inf, max_rate, k_m * stall_current)
        }
    };
    let mut ad = SMatrix::<f64, NA, NA>::zeros();
    ad.fixed_view_mut::<NX, NX>(0, 0).copy_from(&d_ad);
    ad[(NX, 5)] = dt;
    ad[(NX, NX)] = 1.0;
    let mut bd = SMatrix::<f64, NA, 1>::zeros();
    bd.fixed_view_mut::<NX, 1>(0, 0).copy_from(&d_bd);
    let q = bryson(&[
        inf,
        max_rate,
        max_current,
        inf,
        inf,
        tuning.max_road_wheel_error_deg.to_radians(),
        inf,
        tuning.max_integral_deg_s.to_radians(),
    ])
    .map_err(WheelSyncError::Lqr)?;
    let r = bryson(&[limit]).map_err(WheelSyncError::Lqr)?;
    let lqr = dare(&ad, &bd, &q, &r).map_err(WheelSyncError::Lqr)?;
    let mut k = lqr.k;
    if mode == Actuation::Torque {
        // exactly zero already (the dummy column of Ad is zero); say so
        k[(0, 2)] = 0.0;
    }
    // Feed-forward table: the steady state for a held target at each
    // tabulated speed, with the aligning stiffness the car really shows in
    // steady cornering at that speed. The mechanical equilibrium is the same
    // in both modes; at rest the voltage is `R i` and the torque `k i`.
    let mut n_x = [SVector::<f64, NX>::zeros(); FF_SPEEDS];
    let mut n_u = [0.0; FF_SPEEDS];
    let mut c_ss = [0.0; FF_SPEEDS];
    let mut n_xd = [SVector::<f64, NX>::zeros(); FF_SPEEDS];
    let mut n_ud = [0.0; FF_SPEEDS];
    for i in 0..FF_SPEEDS {
        let v = sbw_model::kmh_to_ms(i as f64 * FF_STEP_KMH);
        let c = steady_aligning_stiffness(vehicle, tire, tuning.mu_design, v);
        let (x, u) = equilibrium(&fa, c / axle.wheel_inertia)?;
        n_x[i] = x;
        n_u[i] = match mode {
            Actuation::Voltage => u,
            Actuation::Torque => k_m * x[2],
        };
        let (xd, ud) = disturbance_equilibrium(&fa, c / axle.wheel_inertia)?;
        c_ss[i] = c;
        n_xd[i] = xd;
        n_ud[i] = match mode {
            Actuation::Voltage => ud,
            Actuation::Torque => k_m * xd[2],
        };
    }
    Ok(WheelSyncDesign {
        mode,
        ad,
        bd,
        q,
        r,
        k,
        n_x,
        n_u,
        c_ss,
        n_xd,
        n_ud,
        road_torque_feedforward: tuning.road_torque_feedforward,
        road_torque_alpha: reference_alpha(tuning.road_torque_filter_s, dt),
        road_torque_filter_s: tuning.road_torque_filter_s,
        road_torque_deadband: tuning.road_torque_deadband_nm.unwrap_or(0.0),
        integral_band: tuning.integral_band_deg.to_radians(),
        reference_alpha: reference_alpha(tuning.reference_time, dt),
        reference_time: tuning.reference_time,
        limit,
        motor_constant: k_m,
        dt,
    })
}

/// `tuning` with its road-torque dead band set: as given, or (not given)
/// the rack's sliding friction at the kingpins, `coulomb` (N) times the
/// steering arm (m): the level of the friction the observer's road-torque
/// estimate carries.
pub fn resolve_deadband(
    tuning: &WheelSyncTuning,
    rack_coulomb_n: f64,
    steering_arm_m: f64,
) -> WheelSyncTuning {
    let mut t = *tuning;
    if t.road_torque_deadband_nm.is_none() {
        t.road_torque_deadband_nm = Some(rack_coulomb_n * steering_arm_m);
    }
    t
}

/// `1 - exp(-dt / time)`, 1 without a filter.
fn reference_alpha(time: f64, dt: f64) -> f64 {
    if time > 0.0 {
        1.0 - libm::exp(-dt / time)
    } else {
        1.0
    }
}

/// The model `a` (N states, current at index 2) with an ideal current
/// drive: the motor torque `tau = k i` is the input, the current a dummy
/// state (row and column zero).
fn torque_model<const N: usize>(a: &SMatrix<f64, N, N>, k: f64) -> StateSpace<N, 1> {
    let b = a.fixed_view::<N, 1>(0, 2) / k;
    let mut a = *a;
    a.row_mut(2).fill(0.0);
    a.column_mut(2).fill(0.0);
    StateSpace { a, b }
}

/// Zeros the dummy current's row and column of a discretized torque model
/// (its `exp(0) = 1` on the diagonal becomes 0: no dynamics at all).
fn drop_current<const N: usize>(ad: &mut SMatrix<f64, N, N>, bd: &mut SMatrix<f64, N, 1>) {
    ad.row_mut(2).fill(0.0);
    ad.column_mut(2).fill(0.0);
    bd[2] = 0.0;
}

/// Wheel-sync state (the integral and the reference filter).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct WheelSync {
    z: f64,
    reference: f64,
    primed: bool,
    /// The filtered road torque the tables do not explain, Nm (0 with
    /// the feed-forward off).
    #[cfg_attr(feature = "serde", serde(default))]
    dist: f64,
    /// The next step starts the road-torque filter at its input instead of
    /// filtering towards it ([`WheelSync::restart_road_torque`]).
    #[cfg_attr(feature = "serde", serde(default))]
    reprime: bool,
}

impl WheelSync {
    /// After the observer restarts (a gap in the samples longer than the
    /// controller bridges): the filtered road torque from before the gap is
    /// stale, so the next step starts the filter at the road torque it is
    /// given, as a freshly primed filter does. The integrator and the
    /// reference are kept.
    pub fn restart_road_torque(&mut self) {
        self.reprime = true;
    }

    /// One tick: the front-axle command for road-wheel target `raw_target`
    /// (rad) at speed `v_kmh`, given the front-axle state `x` (measured or
    /// estimated; index 2, the current, is unused in torque mode) and the
    /// command limit `limit` ([`WheelSyncDesign::command_limit`], or a lower
    /// one). `dt` is the time since the previous step, s: a multiple of the
    /// period after skipped deadlines; the integrator and the reference
    /// filter advance by it (a non-finite or negative `dt` advances them by
    /// nothing).
    /// The target first passes a first-order reference filter of time
    /// constant `d.reference_time` (two-degree-of-freedom design: the
    /// feedback stays stiff against the road, a fast steer does not excite
    /// the wheel-on-linkage mode). Returns `(command, saturated)`, the
    /// command in volts (voltage mode) or Nm (torque mode).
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
        self.step_with_road_torque(d, x, raw_target, v_kmh, limit, dt, None)
    }

    /// [`WheelSync::step`] with the road torque on the road wheels the
    /// caller estimates, `road_torque` (Nm, the sign of the plant's
    /// external-torque input: the front-axle observer's `road_torque`).
    /// With [`WheelSyncDesign::road_torque_feedforward`] set, the part of it
    /// the feed-forward tables do not explain, `d = tau + c_ss(V) delta`
    /// (`delta = x[5]`; the tables assume `-c_ss(V) delta`), filtered by a
    /// first-order lag, is held against: `u += N_ud(V) d_f`, and the
    /// feedback regulates to the shifted equilibrium, `x - N_x(V) d* -
    /// N_xd(V) d_f`. A non-finite estimate holds the filter. Off, or
    /// without an estimate, the same as [`WheelSync::step`].
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub fn step_with_road_torque(
        &mut self,
        d: &WheelSyncDesign,
        x: &SVector<f64, NX>,
        raw_target: f64,
        v_kmh: f64,
        limit: f64,
        dt: f64,
        road_torque: Option<f64>,
    ) -> (f64, bool) {
        let dt = if dt.is_finite() && dt > 0.0 { dt } else { 0.0 };
        if !self.primed {
            self.reference = raw_target;
            self.primed = true;
        }
        let alpha = d.alpha_over(d.reference_alpha, d.reference_time, dt);
        self.reference += alpha * (raw_target - self.reference);
        let target = self.reference;
        let at = speed_point(v_kmh);
        let (n_x, n_u) = d.feedforward_at(at);
        let mut xt = x - n_x * target;
        let mut u = n_u * target;
        if let (true, Some(tau)) = (d.road_torque_feedforward, road_torque) {
            let (c_ss, n_xd, n_ud) = d.disturbance_at(at);
            let d_all = tau + c_ss * x[5];
            // a non-finite estimate holds the filter
            if d_all.is_finite() {
                // the part beyond the dead band (the rack friction's level;
                // comparisons, not `clamp`, which panics on a NaN bound)
                let b = d.road_torque_deadband;
                let raw = if d_all > b {
                    d_all - b
                } else if d_all < -b {
                    d_all + b
                } else {
                    0.0
                };
                // the filter over the time since the previous step (after
                // skipped deadlines, several periods; none for a zero dt)
                let a = d.alpha_over(d.road_torque_alpha, d.road_torque_filter_s, dt);
                if self.reprime {
                    self.dist = raw;
                    self.reprime = false;
                } else {
                    self.dist += a * (raw - self.dist);
                }
            }
            xt -= n_xd * self.dist;
            u += n_ud * self.dist;
        }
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
        if libm::fabs(e) <= d.integral_band
            && dz.is_finite()
            && !(sat && -d.k[(0, NX)] * dz * u > 0.0)
        {
            self.z += dz;
        }
        (u.clamp(-limit, limit), sat)
    }

    /// Clears the integrator, the reference filter and the road-torque
    /// filter.
    pub fn reset(&mut self) {
        self.z = 0.0;
        self.primed = false;
        self.dist = 0.0;
        self.reprime = false;
    }

    /// The filtered road-wheel target, rad.
    pub fn reference(&self) -> f64 {
        self.reference
    }

    /// The integral of the road-wheel error `z`, rad s.
    pub fn integral(&self) -> f64 {
        self.z
    }
}

/// Closed loop of a voltage-mode design around the full 9-state road-wheel
/// plant (`sbw_model::plant`) at the plant's operating point, regulating to
/// zero: state `[plant x (9), z]`. Its spectral radius below 1 proves the
/// design stabilizes the real coupled plant, not just its design model.
/// The plant's first input is the voltage, so a torque-mode design needs
/// [`closed_loop_with_plant_torque`] (or [`closed_loop`], which picks).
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

/// Closed loop of a torque-mode design around the full 9-state road-wheel
/// plant `plant` (continuous, `sbw_model::plant::coupled_state_space`)
/// driven by an ideal current-controlled drive: the command `tau` held over
/// a period is the current `tau / k`, so the current is replaced by the
/// torque input (it becomes a dummy state, row and column zero). State
/// `[plant x (9), z]`, regulating to zero.
pub fn closed_loop_with_plant_torque(
    d: &WheelSyncDesign,
    plant: &StateSpace<{ sbw_model::plant::N }, 2>,
    dt: f64,
) -> Result<SMatrix<f64, 10, 10>, WheelSyncError> {
    const P: usize = sbw_model::plant::N;
    let mut disc = torque_model(&plant.a, d.motor_constant)
        .discretize(dt)
        .map_err(|_| WheelSyncError::Lqr(LqrError::NonFinite))?;
    drop_current(&mut disc.ad, &mut disc.bd);
    let mut cl = SMatrix::<f64, 10, 10>::zeros();
    cl.fixed_view_mut::<P, P>(0, 0).copy_from(&disc.ad);
    for i in 0..P {
        for j in 0..NX {
            cl[(i, j)] -= disc.bd[i] * d.k[(0, j)];
        }
        cl[(i, P)] = -disc.bd[i] * d.k[(0, NX)];
    }
    cl[(P, 5)] = dt;
    cl[(P, P)] = 1.0;
    Ok(cl)
}

/// Closed loop of `d` around the continuous 9-state road-wheel plant, in
/// the design's own mode ([`closed_loop_with_plant`] after an exact
/// discretization, or [`closed_loop_with_plant_torque`]).
pub fn closed_loop(
    d: &WheelSyncDesign,
    plant: &StateSpace<{ sbw_model::plant::N }, 2>,
    dt: f64,
) -> Result<SMatrix<f64, 10, 10>, WheelSyncError> {
    match d.mode {
        Actuation::Voltage => {
            let disc = plant
                .discretize(dt)
                .map_err(|_| WheelSyncError::Lqr(LqrError::NonFinite))?;
            Ok(closed_loop_with_plant(d, &disc, dt))
        }
        Actuation::Torque => closed_loop_with_plant_torque(d, plant, dt),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lqr::spectral_radius;
    use sbw_model::{
        plant::{coupled_state_space, Operating},
        Params,
    };

    fn preset(name: &str) -> Params {
        let path = std::format!(
            "{}/../../configs/presets/{name}.toml",
            env!("CARGO_MANIFEST_DIR")
        );
        let text = std::fs::read_to_string(path).expect("preset file");
        toml::from_str(&text).expect("preset parses")
    }

    /// The torque-mode design at 1 ms.
    fn torque_design(p: &Params, tuning: &WheelSyncTuning) -> WheelSyncDesign {
        design(
            &p.front_axle,
            &p.vehicle,
            &p.tire,
            tuning,
            Actuation::Torque,
            1e-3,
        )
        .expect("design")
    }

    #[test]
    fn both_modes_stabilize_the_full_coupled_plant() {
        let dt = 1e-3;
        for name in ["passenger", "paper"] {
            let p = preset(name);
            for mode in [Actuation::Voltage, Actuation::Torque] {
                let d = design(
                    &p.front_axle,
                    &p.vehicle,
                    &p.tire,
                    &WheelSyncTuning::default(),
                    mode,
                    dt,
                )
                .expect("design");
                assert_eq!(d.mode, mode);
                if mode == Actuation::Torque {
                    assert_eq!(d.k[(0, 2)], 0.0, "no gain on the current");
                    let m = &p.front_axle.motor;
                    let stall = m.motor_constant * m.voltage_limit / m.resistance;
                    assert!((d.command_limit() - stall).abs() <= 1e-12 * stall);
                } else {
                    assert_eq!(d.command_limit(), p.front_axle.motor.voltage_limit);
                }
                for kmh in [10.0, 80.0, 120.0] {
                    let op = Operating {
                        speed: sbw_model::kmh_to_ms(kmh),
                        mu: 1.0,
                    };
                    let plant = coupled_state_space(&p.front_axle, &p.vehicle, &p.tire, op);
                    let cl = closed_loop(&d, &plant, dt).expect("closed loop");
                    let rho = spectral_radius(&cl).expect("eigenvalues");
                    assert!(rho < 1.0, "{name} {mode:?} {kmh} km/h: rho {rho}");
                }
            }
        }
    }

    #[test]
    fn torque_feed_forward_is_the_static_torque_balance() {
        // At rest with the target held, the motor torque carries the aligning
        // torque through the linkage: k_s2 (th - y/r_p) = tau_m and the
        // wheel balances 2 k_lf (y/r_L - d) = c d, so tau_m = c d r_p / r_L
        // per radian of target, c the steady aligning stiffness.
        let p = preset("passenger");
        let d = torque_design(&p, &WheelSyncTuning::default());
        let fa = &p.front_axle;
        for (i, &n_u) in d.n_u.iter().enumerate() {
            let v = sbw_model::kmh_to_ms(i as f64 * FF_STEP_KMH);
            let c = steady_aligning_stiffness(&p.vehicle, &p.tire, 1.0, v);
            let want = c * fa.pinion_radius / fa.steering_arm;
            assert!(
                (n_u - want).abs() <= 1e-9 * want.abs().max(1.0),
                "{i}: {n_u} vs {want}"
            );
        }
    }

    #[test]
    fn integrator_advances_by_the_elapsed_time_and_ignores_a_bad_dt() {
        let p = preset("passenger");
        let d = torque_design(&p, &WheelSyncTuning::default());
        let mut x = SVector::<f64, NX>::zeros();
        x[5] = 1e-4; // inside the band
        let mut a = WheelSync::default();
        let mut b = WheelSync::default();
        let lim = d.command_limit();
        a.step(&d, &x, 0.0, 0.0, lim, 3e-3);
        for _ in 0..3 {
            b.step(&d, &x, 0.0, 0.0, lim, 1e-3);
        }
        assert!((a.integral() - 3e-7).abs() < 1e-20);
        assert!((a.integral() - b.integral()).abs() < 1e-20);
        a.step(&d, &x, 0.0, 0.0, lim, f64::NAN);
        a.step(&d, &x, 0.0, 0.0, lim, -1.0);
        assert!((a.integral() - 3e-7).abs() < 1e-20);
    }

    #[test]
    fn the_road_torque_feed_forward_holds_a_newton_metre_with_the_static_balance() {
        // As above with an extra torque T on the road wheels and the angle
        // held at zero: the linkage carries it to the pinion, so the motor
        // torque is -T r_p / r_L, and the road-wheel angle stays 0.
        let p = preset("passenger");
        let tuning = WheelSyncTuning {
            road_torque_feedforward: true,
            ..WheelSyncTuning::default()
        };
        let d = torque_design(&p, &tuning);
        let fa = &p.front_axle;
        let want = -fa.pinion_radius / fa.steering_arm;
        for i in 0..FF_SPEEDS {
            assert!(
                (d.n_ud[i] - want).abs() <= 1e-9,
                "{i}: {} vs {want}",
                d.n_ud[i]
            );
            assert!(d.n_xd[i][5].abs() <= 1e-15, "{i}: angle {}", d.n_xd[i][5]);
            let v = sbw_model::kmh_to_ms(i as f64 * FF_STEP_KMH);
            assert_eq!(
                d.c_ss[i],
                steady_aligning_stiffness(&p.vehicle, &p.tire, 1.0, v)
            );
        }
    }

    #[test]
    fn without_the_feed_forward_the_road_torque_changes_nothing_and_reset_clears_its_filter() {
        let p = preset("passenger");
        let off = torque_design(
            &p,
            &WheelSyncTuning {
                road_torque_feedforward: false,
                ..WheelSyncTuning::default()
            },
        );
        let on_tuning = WheelSyncTuning::default();
        assert!(on_tuning.road_torque_feedforward, "on by default");
        let on = torque_design(&p, &on_tuning);
        let lim = off.command_limit();
        let (mut a, mut b, mut c) = (
            WheelSync::default(),
            WheelSync::default(),
            WheelSync::default(),
        );
        for k in 0..50 {
            let mut x = SVector::<f64, NX>::zeros();
            x[5] = 1e-3 * f64::from(k);
            let plain = a.step(&off, &x, 0.01, 80.0, lim, 1e-3);
            let given = b.step_with_road_torque(&off, &x, 0.01, 80.0, lim, 1e-3, Some(-200.0));
            assert_eq!(plain, given, "step {k}");
            c.step_with_road_torque(&on, &x, 0.01, 80.0, lim, 1e-3, Some(-200.0));
        }
        assert_ne!(c.dist, 0.0, "the feed-forward filtered the torque");
        c.reset();
        let mut fresh = WheelSync::default();
        let x = SVector::<f64, NX>::zeros();
        assert_eq!(
            c.step_with_road_torque(&on, &x, 0.01, 80.0, lim, 1e-3, None),
            fresh.step_with_road_torque(&on, &x, 0.01, 80.0, lim, 1e-3, None),
        );
        // a zero or bad elapsed time does not move the filter
        let before = c.dist;
        c.step_with_road_torque(&on, &x, 0.01, 80.0, lim, 0.0, Some(-200.0));
        c.step_with_road_torque(&on, &x, 0.01, 80.0, lim, f64::NAN, Some(-200.0));
        assert_eq!(c.dist, before);
    }

    #[test]
    fn a_restart_starts_the_road_torque_filter_at_its_input() {
        let p = preset("passenger");
        let d = torque_design(&p, &WheelSyncTuning::default());
        assert!(d.road_torque_feedforward && d.road_torque_alpha < 1.0);
        let lim = d.command_limit();
        let x = SVector::<f64, NX>::zeros();
        let mut a = WheelSync::default();
        for _ in 0..5 {
            a.step_with_road_torque(&d, &x, 0.0, 80.0, lim, 1e-3, Some(-100.0));
        }
        let (z, before) = (a.integral(), a.dist);
        assert!(before < 0.0 && before > -100.0, "filtering: {before}");
        a.restart_road_torque();
        // a non-finite torque does not use up the restart
        a.step_with_road_torque(&d, &x, 0.0, 80.0, lim, 1e-3, Some(f64::NAN));
        assert_eq!(a.dist, before);
        a.step_with_road_torque(&d, &x, 0.0, 80.0, lim, 1e-3, Some(40.0));
        assert_eq!(a.dist, 40.0, "started at its input");
        assert_eq!(a.integral(), z, "the integrator kept (zero error here)");
        // and filters again from there
        a.step_with_road_torque(&d, &x, 0.0, 80.0, lim, 1e-3, Some(0.0));
        assert_eq!(a.dist, 40.0 - d.road_torque_alpha * 40.0);
    }

    #[test]
    fn the_dead_band_holds_only_the_road_torque_beyond_it() {
        let p = preset("passenger");
        let tuning = |b: f64| WheelSyncTuning {
            road_torque_feedforward: true,
            road_torque_deadband_nm: Some(b),
            ..WheelSyncTuning::default()
        };
        let (plain, banded) = (
            torque_design(&p, &tuning(0.0)),
            torque_design(&p, &tuning(18.0)),
        );
        let lim = plain.command_limit();
        let x = SVector::<f64, NX>::zeros();
        // x = 0: d is the road torque itself (c_ss x[5] = 0)
        for (tau, beyond) in [(10.0, 0.0), (-18.0, 0.0), (30.0, 12.0), (-50.0, -32.0)] {
            let (mut a, mut b) = (WheelSync::default(), WheelSync::default());
            let got = a.step_with_road_torque(&banded, &x, 0.0, 80.0, lim, 1e-3, Some(tau));
            let want = b.step_with_road_torque(&plain, &x, 0.0, 80.0, lim, 1e-3, Some(beyond));
            assert_eq!(got, want, "{tau} Nm");
            assert_eq!(a.dist, b.dist, "{tau} Nm");
        }
        // a non-finite torque is refused as without the band
        let mut a = WheelSync::default();
        a.step_with_road_torque(&banded, &x, 0.0, 80.0, lim, 1e-3, Some(f64::NAN));
        assert_eq!(a.dist, 0.0);
        assert!(tuning(-1.0).validate().is_err() && tuning(201.0).validate().is_err());
        assert!(tuning(200.0).validate().is_ok());
    }
}
