//! Front-axle observer: a steady-state Kalman filter that estimates the
//! mechanical states of the front axle and the torque the road puts on the
//! road wheels, from the sensors a real drive has (an ODrive over CAN): the
//! motor encoder angle and the motor current.
//!
//! It owns the observer model, its design (once, at construction: exact
//! discretization and a Riccati solve) and the per-tick estimator. It never
//! allocates, never panics in a step, does no I/O and never reads a clock.
//!
//! # Model
//!
//! The mechanical part of `sbw_model::front_axle` (the current is not a
//! state: the motor torque `k i_measured` is a known input, so the same
//! observer serves a drive that closes its own current loop and our own
//! voltage loop), augmented with the road torque `tau_d` (the torque on the
//! road wheels about the kingpins: the self-aligning torque and anything
//! else) as a random walk. State ([`NO`] = 7, indices in [`idx`]):
//!
//! ```text
//! [motor angle, motor rate, rack position, rack velocity,
//!  road-wheel angle, road-wheel rate, tau_d]
//! ```
//!
//! discretized exactly (zero-order hold over the period) from the
//! continuous model. The filter measures the motor angle (`C = e_0`).
//!
//! # Measurement delay
//!
//! `delay_ticks` is the age of the *whole* sample, angle and current
//! together, when a tick delivers it: a drive on a bus (an ODrive over CAN)
//! reports the encoder estimate and the Iq it measured in the previous
//! period, in the same frames.
//!
//! - `delay_ticks = 0`: the sample was measured at the tick's time; the
//!   filter's state is the estimate.
//! - `delay_ticks = 1`: the sample was measured one period before the tick
//!   that delivers it. The filter runs at the sample's time, with the same
//!   model, measurement and gain as for delay 0 (its torque input is the
//!   torque samples as delivered: they are the sample-time torques), and
//!   its state stays at the sample's time, so the next tick continues from
//!   it. The estimate a tick returns is that state predicted one period
//!   forward, to the tick's time, with the last torque sample held over
//!   that period: `x_now = Ad x + Bd tau_last`. The torque over that period
//!   is not known yet (its sample comes with the next tick), so the
//!   prediction's error is `Ad e + Bd (tau_true - tau_last)`: the filter's
//!   error at the sample's time carried one period, plus the input column
//!   times the motor torque's change over a period (see
//!   [`ObserverDesign::p_now`]).
//!
//! The design ([`design`]) is the same for both delays except for
//! `delay_ticks` and [`ObserverDesign::p_now`].
//!
//! The held torque sample is what the observer knows, and it is right for
//! our own voltage loop, where the current over the coming period is not
//! commanded. Under torque actuation the caller knows better: the drive
//! holds over that period the command sent at the previous tick, while the
//! sample's torque is the command of the tick before. Holding the sample
//! then feeds the previous command back a tick late (the estimate moves
//! with `Bd tau_n-2` where the plant moves with `Bd tau_n-1`), and a stiff
//! torque-mode wheel-sync loop goes unstable with it (the `passenger`
//! preset at 80 km/h: spectral radius 1.20 against 0.994 with the command
//! held; crates/sbw-control/tests/observer.rs). [`Observer::step_with_hold`]
//! and [`Observer::predict_with_hold`] take the torque to hold from the
//! caller.
//!
//! # Input over a period
//!
//! The exact discretization assumes the motor torque constant over a period.
//! The torque held over the period that ends at a sample's time is taken
//! from the torque samples at its two ends, `u = w tau_k + (1 - w) tau_{k-1}`, with
//! `w` set by [`TorqueSample`]: `Mean` (`w = 1/2`, the default) is the
//! trapezoid rule, exact for a current that moves linearly across the period,
//! which is what our own voltage loop produces (the current is continuous,
//! `L/R` about one period); `End` (`w = 1`) is exact for a drive whose
//! current loop settles well within a period and reports the current it held
//! over the period just ended.
//!
//! # Noise
//!
//! Process noise: the motor-torque input error `k n_i` (the current noise,
//! `current_noise_a` rms per sample, with variance `k^2 sigma_i^2 (w^2 +
//! (1-w)^2)` after the two-sample weighting) enters through the input column
//! `Bd`; the road torque walks with `Var(tau_d(t+h) - tau_d(t)) =
//! disturbance_rate^2 h`, which over one period adds `disturbance_rate^2 dt`
//! to the variance of `tau_d` (the first-order form: the part of the walk
//! within the period that reaches the wheel rate before the period ends is
//! O(dt^2) and neglected). Measurement noise: the encoder's uniform
//! quantization step `q = 2 pi / (counts * gear)` has variance `q^2 / 12`,
//! plus `angle_noise_rad^2`.
//!
//! # Gain
//!
//! The steady-state a-priori covariance `P` solves the dual DARE on
//! `(Ad^T, C^T, Q, R)` ([`crate::lqr::dare`]). The filter runs in the
//! *current-estimator* (filtered) form with `M = P C^T (C P C^T + R)^-1`:
//!
//! ```text
//! x- = Ad x + Bd u,    x = x- + M (y - C x-)
//! ```
//!
//! so the filter's state at a sample's time already uses that sample: the
//! predictor form (`L = Ad M`, estimate one sample behind) would add a full
//! period of lag inside the wheel-sync loop. Error dynamics: `(I - M C) Ad`,
//! which has the eigenvalues of the predictor's `Ad - L C`. With
//! `delay_ticks = 1` the returned estimate is the filter's state carried one
//! period forward (see *Measurement delay*): the predictor's estimate of the
//! tick's state, with the held torque sample as its input.
//!
//! # Priming
//!
//! The first sample initializes the estimate to the model's static
//! solution for the measured angle and the measured motor torque, all rates
//! zero, with `tau_d` the road torque that holds that torque in balance
//! (zero when the motor torque is zero: the unloaded static equilibrium).
//! The static solution is an equilibrium of the model with that torque
//! held, so with `delay_ticks = 1` the priming tick returns it too, without
//! a forward prediction (which, holding the sample's torque, would leave it
//! unchanged up to rounding).

use crate::lqr::{dare, LqrError};
use nalgebra::{SMatrix, SVector};
use sbw_model::{front_axle::FrontAxleParams, ParamError, StateSpace};

/// Observer state size (mechanics and road torque).
pub const NO: usize = 7;

/// Front-axle (`sbw_model::front_axle`) state index of each mechanical
/// observer state.
const AXLE_INDEX: [usize; 6] = [0, 1, 3, 4, 5, 6];

/// Indices into the observer state.
pub mod idx {
    /// Motor angle, rad.
    pub const MOTOR_ANGLE: usize = 0;
    /// Motor rate, rad/s.
    pub const MOTOR_RATE: usize = 1;
    /// Rack position, m.
    pub const RACK_POSITION: usize = 2;
    /// Rack velocity, m/s.
    pub const RACK_VELOCITY: usize = 3;
    /// Road-wheel angle, rad.
    pub const ROAD_WHEEL_ANGLE: usize = 4;
    /// Road-wheel rate, rad/s.
    pub const ROAD_WHEEL_RATE: usize = 5;
    /// Road torque `tau_d` on the road wheels about the kingpins, Nm.
    pub const ROAD_TORQUE: usize = 6;
}

/// Which torque samples make the torque held over a period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "snake_case")
)]
pub enum TorqueSample {
    /// The mean of the samples at the period's two ends (trapezoid rule):
    /// right for a current that moves continuously, as under our own
    /// voltage loop.
    #[default]
    Mean,
    /// The sample at the period's end: right for a drive whose current loop
    /// settles within a period and reports the current it held.
    End,
}

/// Observer noise model and sensor description.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct ObserverTuning {
    /// Encoder counts per motor turn (quadrature edges; an ODrive with a
    /// 2048-line encoder reads 8192).
    pub encoder_counts: u32,
    /// Motor turns per turn of the model's motor angle: 1 when the model's
    /// motor is the encoder's rotor; the gear ratio when a preset refers a
    /// geared motor to the pinion (the `passenger` preset's 18:1).
    pub encoder_gear_ratio: f64,
    /// Angle noise beyond quantization (rms, on the model's motor angle),
    /// rad.
    pub angle_noise_rad: f64,
    /// Current measurement noise, A rms per sample.
    pub current_noise_a: f64,
    /// Random-walk rate of the road torque, Nm/sqrt(s): its change over a
    /// time `h` has an rms of this times `sqrt(h)`.
    pub disturbance_rate_nm_sqrt_s: f64,
    /// Age of the whole sample (the angle and the current, measured
    /// together) when a tick delivers it, ticks (0 or 1). With 1 the filter
    /// runs at the sample's time and the estimate is its state predicted one
    /// period forward to the tick's time, the last torque sample held (see
    /// the module doc, *Measurement delay*).
    pub delay_ticks: u8,
    /// Which torque samples make the torque held over a period.
    pub torque_sample: TorqueSample,
    /// The front-axle drive closes its own position loop (a CAN drive in
    /// position mode): the torque over the period since the sample is the
    /// drive's, not a wheel-sync command, so the last measured one is held
    /// (as with voltage actuation). Default `false`.
    #[cfg_attr(feature = "serde", serde(default))]
    pub drive_loop: bool,
}

impl Default for ObserverTuning {
    /// Defaults for a real drive on a mid-size car:
    ///
    /// - `encoder_counts` 8192: an ODrive with the usual 2048-line encoder.
    /// - `encoder_gear_ratio` 18: the `passenger` preset refers its
    ///   road-wheel motor to the pinion through an 18:1 gear, so the motor's
    ///   encoder reads 147456 counts per turn of the model's motor angle.
    /// - `angle_noise_rad` 2.2e-4 rad (`2 pi / 8192 / sqrt(12)`): not a
    ///   sensor noise but the model error the filter must not trust the
    ///   encoder beyond. The model lumps the vehicle's dynamic share of the
    ///   aligning torque into a random walk; with `R` from the fine encoder's
    ///   quantization alone (1.2e-5 rad rms) the filter's gain is so high
    ///   that wheel sync on its estimate, around the coupled plant, limit-
    ///   cycles into saturation (85 A rms of front-axle current with the
    ///   wheels at rest, the command at the supply). With this term the
    ///   loop settles (about 0.4 A rms with the wheels at rest). Chosen after seeing that result, as one pinion-side count
    ///   of a 2048-line encoder (docs/control.md).
    /// - `current_noise_a` 0.1 A: the rms Iq noise of an ODrive-class drive
    ///   at a 1 kHz sample rate.
    /// - `disturbance_rate_nm_sqrt_s` 100: the aligning torque of a mid-size
    ///   car at the kingpins (`C_f (t_p + t_m)` about 4400 Nm/rad, so 100 Nm
    ///   at 1.3 deg of front slip) sweeps about 100 Nm within a second in
    ///   brisk steering; a walk of 100 Nm/sqrt(s) changes by 100 Nm rms in
    ///   1 s and by 10 Nm rms in 10 ms, i.e. it also covers a 1000 Nm/s
    ///   ramp (a 1 Hz lane change of +/-150 Nm) on the filter's time scale.
    /// - `delay_ticks` 1: a drive on a bus reports the encoder estimate and
    ///   the Iq it measured in the previous period (a CAN round trip at
    ///   1 kHz), the whole sample one period old; the daemon's simulated
    ///   front axle does the same by default.
    /// - `torque_sample` `Mean`: our own voltage loop.
    fn default() -> Self {
        ObserverTuning {
            encoder_counts: 8192,
            encoder_gear_ratio: 18.0,
            angle_noise_rad: 2.0 * core::f64::consts::PI / 8192.0 / 3.464_101_615_137_754_6,
            current_noise_a: 0.1,
            disturbance_rate_nm_sqrt_s: 100.0,
            delay_ticks: 1,
            torque_sample: TorqueSample::Mean,
            drive_loop: false,
        }
    }
}

impl ObserverTuning {
    /// Checks every field, naming it as `observer.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        use sbw_model::ParamError as E;
        E::range(
            "observer.encoder_counts",
            f64::from(self.encoder_counts),
            16.0,
            16_777_216.0,
        )?;
        E::range(
            "observer.encoder_gear_ratio",
            self.encoder_gear_ratio,
            1e-3,
            1e3,
        )?;
        E::range("observer.angle_noise_rad", self.angle_noise_rad, 0.0, 0.1)?;
        E::range(
            "observer.current_noise_a",
            self.current_noise_a,
            1e-6,
            100.0,
        )?;
        E::range(
            "observer.disturbance_rate_nm_sqrt_s",
            self.disturbance_rate_nm_sqrt_s,
            1e-6,
            1e6,
        )?;
        E::range(
            "observer.delay_ticks",
            f64::from(self.delay_ticks),
            0.0,
            1.0,
        )?;
        Ok(())
    }

    /// The encoder's quantization step on the model's motor angle, rad.
    pub fn quantization_step(&self) -> f64 {
        core::f64::consts::TAU / (f64::from(self.encoder_counts) * self.encoder_gear_ratio)
    }
}

/// Why the observer design failed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ObserverError {
    /// A parameter, the tuning or the period is out of range.
    Param(ParamError),
    /// The exact discretization failed (non-finite model).
    Discretize,
    /// The Riccati solve failed (not converged, singular, non-finite, or the
    /// error dynamics are not stable: the road torque is not detectable).
    Lqr(LqrError),
    /// The model's static solution is singular.
    SingularStatics,
}

impl core::fmt::Display for ObserverError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ObserverError::Param(e) => write!(f, "{e}"),
            ObserverError::Discretize => {
                f.write_str("observer model could not be discretized (non-finite)")
            }
            ObserverError::Lqr(e) => write!(f, "observer Riccati design failed: {e}"),
            ObserverError::SingularStatics => {
                f.write_str("observer model has a singular static solution")
            }
        }
    }
}

impl core::error::Error for ObserverError {}

impl From<ParamError> for ObserverError {
    fn from(e: ParamError) -> Self {
        ObserverError::Param(e)
    }
}

/// A designed observer: model, gain and noise, plain data. Swap designs at
/// a tick boundary; the [`Observer`] state carries over.
///
/// Everything but [`ObserverDesign::p_now`] describes the filter at the
/// sample's time and is the same for both `delay_ticks`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserverDesign {
    /// Discrete model `Ad`.
    pub ad: SMatrix<f64, NO, NO>,
    /// Discrete input column `Bd` (motor torque, Nm).
    pub bd: SVector<f64, NO>,
    /// Measurement row `C` (picks the motor angle).
    pub c: SMatrix<f64, 1, NO>,
    /// Filtered (current-estimator) gain `M = P C^T (C P C^T + R)^-1`.
    pub m: SVector<f64, NO>,
    /// Predictor gain `L = Ad M` (for reports; the step uses `M`).
    pub l: SVector<f64, NO>,
    /// Steady-state a-priori error covariance `P` (the DARE solution).
    pub p: SMatrix<f64, NO, NO>,
    /// Steady-state a-posteriori error covariance `(I - M C) P`: the
    /// covariance of the filter's state at the sample's time (the estimate a
    /// step returns with `delay_ticks = 0`).
    pub p_post: SMatrix<f64, NO, NO>,
    /// Covariance of the estimate a step returns, at the tick's time:
    /// [`ObserverDesign::p_post`] with `delay_ticks = 0`; with
    /// `delay_ticks = 1` one period of the model's open-loop uncertainty on
    /// top, `Ad p_post Ad^T + Q` (the filter's error carried one period
    /// plus one period of process noise: the input noise through `Bd` and
    /// the road torque's walk), which is the a-priori `P` of the steady
    /// state. It is the model's figure: it counts the held torque sample's
    /// error as the model's input noise, not the motor torque's actual
    /// change over the period (`Bd` times that change adds to the error;
    /// the model cannot know it).
    pub p_now: SMatrix<f64, NO, NO>,
    /// Process noise covariance per period `Q`.
    pub q: SMatrix<f64, NO, NO>,
    /// Measurement noise variance `R`, rad^2.
    pub r: f64,
    /// Static solution per radian of measured angle (priming).
    pub static_per_angle: SVector<f64, NO>,
    /// Static solution per Nm of motor torque (priming).
    pub static_per_torque: SVector<f64, NO>,
    /// Weight of the period-end torque sample (see [`TorqueSample`]).
    pub end_weight: f64,
    /// Pinion stiffness `k_s2`, Nm/rad (for [`Estimate::pinion_torque`]).
    pub pinion_stiffness: f64,
    /// Pinion radius `r_p`, m.
    pub pinion_radius: f64,
    /// Age of the whole sample (angle and current), ticks: with 1 the
    /// estimate is the filter's state predicted one period forward.
    pub delay_ticks: u8,
    /// The period, s.
    pub dt: f64,
}

impl ObserverDesign {
    /// Error dynamics of the filter at the sample's time, `(I - M C) Ad`
    /// (the same for both delays: the forward prediction of `delay_ticks =
    /// 1` is outside the loop of the filter).
    pub fn error_dynamics(&self) -> SMatrix<f64, NO, NO> {
        (SMatrix::<f64, NO, NO>::identity() - self.m * self.c) * self.ad
    }

    /// Steady-state standard deviation of each state of the filter at the
    /// sample's time (square roots of the diagonal of
    /// [`ObserverDesign::p_post`]).
    pub fn std_dev(&self) -> SVector<f64, NO> {
        SVector::<f64, NO>::from_fn(|i, _| libm::sqrt(self.p_post[(i, i)].max(0.0)))
    }

    /// Steady-state standard deviation of each state of the returned
    /// estimate, at the tick's time (square roots of the diagonal of
    /// [`ObserverDesign::p_now`]).
    pub fn std_dev_now(&self) -> SVector<f64, NO> {
        SVector::<f64, NO>::from_fn(|i, _| libm::sqrt(self.p_now[(i, i)].max(0.0)))
    }
}

/// The continuous observer model: 6 mechanical states plus `tau_d`, input
/// the motor torque.
fn continuous_model(axle: &FrontAxleParams) -> StateSpace<NO, 1> {
    let fa = axle.state_space();
    let k = axle.motor.motor_constant;
    let mut a = SMatrix::<f64, NO, NO>::zeros();
    let mut b = SMatrix::<f64, NO, 1>::zeros();
    for (i, &ai) in AXLE_INDEX.iter().enumerate() {
        for (j, &aj) in AXLE_INDEX.iter().enumerate() {
            a[(i, j)] = fa.a[(ai, aj)];
        }
        // the current column over k: the motor torque's input column
        b[i] = fa.a[(ai, 2)] / k;
        // the road-torque column of the front axle's input matrix
        a[(i, idx::ROAD_TORQUE)] = fa.b[(ai, 1)];
    }
    StateSpace { a, b }
}

/// Designs the observer for `axle` at period `dt`.
pub fn design(
    axle: &FrontAxleParams,
    tuning: &ObserverTuning,
    dt: f64,
) -> Result<ObserverDesign, ObserverError> {
    axle.validate()?;
    tuning.validate()?;
    ParamError::range("period", dt, 1e-6, 1.0)?;
    let cm = continuous_model(axle);
    let d = cm.discretize(dt).map_err(|_| ObserverError::Discretize)?;
    let ad = d.ad;
    let bd = d.bd;
    let mut c = SMatrix::<f64, 1, NO>::zeros();
    c[idx::MOTOR_ANGLE] = 1.0;

    let w = match tuning.torque_sample {
        TorqueSample::Mean => 0.5,
        TorqueSample::End => 1.0,
    };
    let k = axle.motor.motor_constant;
    let sigma_i = tuning.current_noise_a;
    let var_u = k * k * sigma_i * sigma_i * (w * w + (1.0 - w) * (1.0 - w));
    let walk = tuning.disturbance_rate_nm_sqrt_s;
    let mut q = bd * bd.transpose() * var_u;
    q[(idx::ROAD_TORQUE, idx::ROAD_TORQUE)] += walk * walk * dt;
    let step = tuning.quantization_step();
    let r = step * step / 12.0 + tuning.angle_noise_rad * tuning.angle_noise_rad;
    let rm = SMatrix::<f64, 1, 1>::new(r);

    let sol = dare(&ad.transpose(), &c.transpose(), &q, &rm).map_err(ObserverError::Lqr)?;
    let p = (sol.x + sol.x.transpose()) * 0.5;
    let s = (c * p * c.transpose())[0] + r;
    if !(s.is_finite() && s > 0.0) {
        return Err(ObserverError::Lqr(LqrError::Singular));
    }
    let m = p * c.transpose() / s;
    let l = ad * m;
    let p_post = (SMatrix::<f64, NO, NO>::identity() - m * c) * p;
    let p_post = (p_post + p_post.transpose()) * 0.5;
    let p_now = if tuning.delay_ticks == 0 {
        p_post
    } else {
        let pn = ad * p_post * ad.transpose() + q;
        (pn + pn.transpose()) * 0.5
    };

    // Static solution: all rates zero, the motor angle given, the road
    // torque whatever balances the motor torque. Rows 0..6 of `A x + B u =
    // 0` (row 6, tau_d' = 0, is empty) with row 6 replaced by `x0 = angle`.
    let mut e = cm.a;
    e.row_mut(idx::ROAD_TORQUE).fill(0.0);
    e[(idx::ROAD_TORQUE, idx::MOTOR_ANGLE)] = 1.0;
    let lu = e.lu();
    let mut rhs_angle = SVector::<f64, NO>::zeros();
    rhs_angle[idx::ROAD_TORQUE] = 1.0;
    let mut rhs_torque = -cm.b;
    rhs_torque[idx::ROAD_TORQUE] = 0.0;
    let static_per_angle = lu.solve(&rhs_angle).ok_or(ObserverError::SingularStatics)?;
    let static_per_torque = lu
        .solve(&rhs_torque)
        .ok_or(ObserverError::SingularStatics)?;

    let finite = |s: &[f64]| s.iter().all(|v| v.is_finite());
    if !(finite(m.as_slice())
        && finite(p_post.as_slice())
        && finite(p_now.as_slice())
        && finite(static_per_angle.as_slice())
        && finite(static_per_torque.as_slice()))
    {
        return Err(ObserverError::Lqr(LqrError::NonFinite));
    }
    Ok(ObserverDesign {
        ad,
        bd,
        c,
        m,
        l,
        p,
        p_post,
        p_now,
        q,
        r,
        static_per_angle,
        static_per_torque,
        end_weight: w,
        pinion_stiffness: axle.pinion_stiffness,
        pinion_radius: axle.pinion_radius,
        delay_ticks: tuning.delay_ticks,
        dt,
    })
}

/// What the observer knows after a tick: the estimate at the tick's time
/// (with `delay_ticks = 1`, the filter's state predicted one period
/// forward).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Estimate {
    /// Motor angle, rad.
    pub motor_angle: f64,
    /// Motor rate, rad/s.
    pub motor_rate: f64,
    /// Rack position, m.
    pub rack_position: f64,
    /// Rack velocity, m/s.
    pub rack_velocity: f64,
    /// Road-wheel angle, rad.
    pub road_wheel_angle: f64,
    /// Road-wheel rate, rad/s.
    pub road_wheel_rate: f64,
    /// Road torque `tau_d` on the road wheels about the kingpins, Nm
    /// (the self-aligning torque and any other load).
    pub road_torque: f64,
    /// Torque in the pinion spring `k_s2 (theta - y / r_p)`, Nm: what a
    /// torque sensor on the pinion would read.
    pub pinion_torque: f64,
    /// Measured minus predicted angle this tick, at the sample's time, rad
    /// (0 without a sample): a fault monitor's input (encoder slip, a stuck
    /// axle).
    pub innovation: f64,
    /// This tick's angle sample was used.
    pub measured: bool,
    /// An input this tick was not finite and was refused.
    pub refused: bool,
}

impl Estimate {
    /// The estimate in the 7-state front-axle layout `[motor angle, rate,
    /// current, rack position, velocity, road-wheel angle, rate]` (as
    /// `crate::wheel_sync` takes it), at the tick's time, with `current`
    /// (A) at index 2 as the caller gives it (the observer does not estimate
    /// the current; with `delay_ticks = 1` the measured current is the
    /// sample's, one period old).
    pub fn front_axle_state(&self, current: f64) -> SVector<f64, 7> {
        SVector::<f64, 7>::from([
            self.motor_angle,
            self.motor_rate,
            current,
            self.rack_position,
            self.rack_velocity,
            self.road_wheel_angle,
            self.road_wheel_rate,
        ])
    }
}

/// Observer state: the filter's state (at the sample's time), the estimate
/// at the tick's time, the previous torque sample, the primed flag. The
/// design is passed to every call, so a new design (a parameter change)
/// takes over at the next tick with the estimate intact.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Observer {
    x: SVector<f64, NO>,
    now: SVector<f64, NO>,
    last_torque: f64,
    primed: bool,
    last: Estimate,
}

impl Observer {
    /// A fresh observer; the first [`Observer::step`] primes it.
    pub fn new() -> Self {
        Self::default()
    }

    /// One tick with a fresh sample: advances the filter over the period
    /// that ends at the sample's time, corrects it with
    /// `measured_motor_angle` (rad, multi-turn, the model's motor angle) and
    /// returns the estimate at the tick's time. O(1), no allocation, no
    /// panic.
    ///
    /// `motor_torque` is the sample's torque *sample*, `k i_measured` (Nm),
    /// measured with the angle (both `delay_ticks` old), not a period
    /// average: the observer keeps the previous sample and forms the torque
    /// held over the period itself, by the design's [`TorqueSample`] rule
    /// (averaging before the call would average twice). With
    /// `delay_ticks = 1` the filter's state stays at the sample's time and
    /// the estimate is that state predicted one period forward with this
    /// torque sample held, `Ad x + Bd motor_torque`.
    ///
    /// Refusals: a non-finite torque is replaced by the previous sample; a
    /// non-finite angle skips the correction (the result is the
    /// prediction); a result that would not be finite (absurd inputs) is
    /// dropped and the previous estimate kept. Each sets
    /// [`Estimate::refused`]. Until primed, a step with a finite sample
    /// primes (see the module doc) and one without does nothing.
    pub fn step(
        &mut self,
        d: &ObserverDesign,
        motor_torque: f64,
        measured_motor_angle: f64,
    ) -> Estimate {
        self.advance(d, motor_torque, Some(measured_motor_angle), None, &mut None)
    }

    /// [`Observer::step`] with the motor torque over the period from the
    /// sample's time to the tick's given by the caller, `hold_torque` (Nm),
    /// instead of the sample's torque held: for a caller that knows it
    /// better than the sample does. Torque actuation is the case: the drive
    /// holds the command sent at the previous tick over that period, and a
    /// forward prediction that holds the sample's torque (the command of
    /// two ticks ago) instead feeds the previous command back one tick late,
    /// which destabilizes a stiff torque-mode wheel-sync loop (see the
    /// module doc, *Measurement delay*). The filter itself is the same as in
    /// [`Observer::step`]; with `delay_ticks = 0` `hold_torque` is unused. A
    /// non-finite `hold_torque` is refused and the sample's torque held.
    pub fn step_with_hold(
        &mut self,
        d: &ObserverDesign,
        motor_torque: f64,
        measured_motor_angle: f64,
        hold_torque: f64,
    ) -> Estimate {
        self.advance(
            d,
            motor_torque,
            Some(measured_motor_angle),
            Some(hold_torque),
            &mut None,
        )
    }

    /// [`Observer::step_with_hold`] (`measured_motor_angle` Some) or
    /// [`Observer::predict_with_hold`] (None) with the caller's cache of
    /// `Ad x`: the product of the design's `Ad` and the filter's state,
    /// which the forward prediction to the tick's time computes and the next
    /// step's prediction needs again. The same bits as without the cache,
    /// one 7x7 product fewer a tick. The caller keeps the cache with this
    /// observer and this design only, and empties it (`None`) whenever
    /// either may have changed (a new design, a reset, a replayed state).
    pub(crate) fn advance_cached(
        &mut self,
        d: &ObserverDesign,
        motor_torque: f64,
        measured_motor_angle: Option<f64>,
        hold_torque: f64,
        ad_x: &mut Option<SVector<f64, NO>>,
    ) -> Estimate {
        self.advance(
            d,
            motor_torque,
            measured_motor_angle,
            Some(hold_torque),
            ad_x,
        )
    }

    /// One tick without a fresh sample (stale sample, skipped deadline): the
    /// filter advances one period without a correction (to the time the
    /// missing sample would have had) and the estimate is predicted from it
    /// as in [`Observer::step`]. Call it once per period without a sample,
    /// with the latest torque sample (the last one held when there is no
    /// new one). Refusals as in [`Observer::step`]; an unprimed observer
    /// stays unprimed.
    pub fn predict(&mut self, d: &ObserverDesign, motor_torque: f64) -> Estimate {
        self.advance(d, motor_torque, None, None, &mut None)
    }

    /// [`Observer::predict`] with the torque of the forward prediction
    /// given, as in [`Observer::step_with_hold`].
    pub fn predict_with_hold(
        &mut self,
        d: &ObserverDesign,
        motor_torque: f64,
        hold_torque: f64,
    ) -> Estimate {
        self.advance(d, motor_torque, None, Some(hold_torque), &mut None)
    }

    /// The latest estimate, at the tick's time.
    pub fn estimate(&self) -> Estimate {
        self.last
    }

    /// The filter's state vector, at the sample's time (indices in
    /// [`idx`]): the state the next step continues from. With
    /// `delay_ticks = 0` it is the estimate's.
    pub fn state(&self) -> &SVector<f64, NO> {
        &self.x
    }

    /// The estimate's state vector, at the tick's time (indices in
    /// [`idx`]): [`Observer::state`] predicted one period forward with
    /// `delay_ticks = 1`, the same with `delay_ticks = 0`.
    pub fn state_now(&self) -> &SVector<f64, NO> {
        &self.now
    }

    /// Whether the observer has been primed.
    pub fn is_primed(&self) -> bool {
        self.primed
    }

    /// Forgets everything: the next sample primes.
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    fn advance(
        &mut self,
        d: &ObserverDesign,
        motor_torque: f64,
        angle: Option<f64>,
        hold: Option<f64>,
        ad_x: &mut Option<SVector<f64, NO>>,
    ) -> Estimate {
        // `Ad x` of the state this step starts from, if the caller kept it
        let cached = ad_x.take();
        let torque_ok = motor_torque.is_finite();
        let angle_ok = angle.is_none_or(f64::is_finite);
        let hold_ok = d.delay_ticks == 0 || hold.is_none_or(f64::is_finite);
        let refused = !(torque_ok && angle_ok && hold_ok);
        if !self.primed {
            if let (Some(y), true, true) = (angle, torque_ok, angle_ok) {
                let x = d.static_per_angle * y + d.static_per_torque * motor_torque;
                if x.iter().all(|v| v.is_finite()) {
                    // an equilibrium with this torque held: the same at the
                    // tick's time
                    self.x = x;
                    self.now = x;
                    self.last_torque = motor_torque;
                    self.primed = true;
                    self.last = self.estimate_of(d, 0.0, true, false);
                    return self.last;
                }
            }
            self.last.refused = refused;
            self.last.measured = false;
            return self.last;
        }
        let tau = if torque_ok {
            motor_torque
        } else {
            self.last_torque
        };
        let u = d.end_weight * tau + (1.0 - d.end_weight) * self.last_torque;
        let predicted = cached.unwrap_or_else(|| d.ad * self.x) + d.bd * u;
        let (x, innovation, measured) = match angle {
            Some(y) if angle_ok => {
                let mut c_x = 0.0;
                for i in 0..NO {
                    c_x += d.c[i] * predicted[i];
                }
                let innovation = y - c_x;
                (predicted + d.m * innovation, innovation, true)
            }
            _ => (predicted, 0.0, false),
        };
        // to the tick's time: one period forward, the torque sample (or the
        // caller's torque) held
        let (now, next_ad_x) = if d.delay_ticks == 0 {
            (x, None)
        } else {
            let held = match hold {
                Some(h) if h.is_finite() => h,
                _ => tau,
            };
            let ax = d.ad * x;
            (ax + d.bd * held, Some(ax))
        };
        if x.iter().all(|v| v.is_finite())
            && now.iter().all(|v| v.is_finite())
            && innovation.is_finite()
        {
            *ad_x = next_ad_x;
            self.x = x;
            self.now = now;
            self.last_torque = tau;
            self.last = self.estimate_of(d, innovation, measured, refused);
        } else {
            self.last.refused = true;
            self.last.measured = false;
            self.last.innovation = 0.0;
        }
        self.last
    }

    fn estimate_of(
        &self,
        d: &ObserverDesign,
        innovation: f64,
        measured: bool,
        refused: bool,
    ) -> Estimate {
        let x = &self.now;
        Estimate {
            motor_angle: x[idx::MOTOR_ANGLE],
            motor_rate: x[idx::MOTOR_RATE],
            rack_position: x[idx::RACK_POSITION],
            rack_velocity: x[idx::RACK_VELOCITY],
            road_wheel_angle: x[idx::ROAD_WHEEL_ANGLE],
            road_wheel_rate: x[idx::ROAD_WHEEL_RATE],
            road_torque: x[idx::ROAD_TORQUE],
            pinion_torque: d.pinion_stiffness
                * (x[idx::MOTOR_ANGLE] - x[idx::RACK_POSITION] / d.pinion_radius),
            innovation,
            measured,
            refused,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axle() -> FrontAxleParams {
        // The `passenger` preset's front axle (configs/presets/passenger.toml).
        FrontAxleParams {
            motor: sbw_model::motor::DcMotorParams {
                resistance: 0.12,
                inductance: 0.00015,
                motor_constant: 0.9,
                inertia: 0.015,
                damping: 0.05,
                voltage_limit: 12.0,
            },
            pinion_stiffness: 2000.0,
            pinion_radius: 0.008,
            rack_mass: 8.0,
            rack_damping: 2000.0,
            linkage_stiffness: 15000.0,
            steering_arm: 0.12,
            kingpin_damping: 30.0,
            wheel_inertia: 1.2,
        }
    }

    #[test]
    fn static_solution_balances_the_motor_torque() {
        // Closed form: k_s2 (th - y/r_p) = tau_m, 2 k_lf (y/r_L - d) =
        // tau_m r_L / r_p, and the road torque is -tau_m r_L / r_p.
        let a = axle();
        let d = design(&a, &ObserverTuning::default(), 1e-3).unwrap();
        let (th, tau) = (0.7, 3.0);
        let x = d.static_per_angle * th + d.static_per_torque * tau;
        let (ks, rp, rl, k2) = (
            a.pinion_stiffness,
            a.pinion_radius,
            a.steering_arm,
            2.0 * a.linkage_stiffness,
        );
        let y = rp * (th - tau / ks);
        let delta = y / rl - tau * rl / rp / k2;
        assert!((x[idx::MOTOR_ANGLE] - th).abs() < 1e-14);
        assert!((x[idx::RACK_POSITION] - y).abs() < 1e-14);
        assert!((x[idx::ROAD_WHEEL_ANGLE] - delta).abs() < 1e-13);
        assert!((x[idx::ROAD_TORQUE] + tau * rl / rp).abs() < 1e-10);
        assert!(x[idx::MOTOR_RATE].abs() < 1e-14 && x[idx::ROAD_WHEEL_RATE].abs() < 1e-14);
    }

    #[test]
    fn refuses_non_finite_inputs_and_primes_again_after_reset() {
        let d = design(&axle(), &ObserverTuning::default(), 1e-3).unwrap();
        let mut o = Observer::new();
        assert!(o.step(&d, f64::NAN, 0.1).refused);
        assert!(!o.is_primed());
        assert!(!o.predict(&d, 0.0).measured);
        assert!(!o.is_primed());
        let e = o.step(&d, 0.0, 0.1);
        assert!(o.is_primed() && !e.refused);
        assert_eq!(e.motor_angle, 0.1);
        let before = *o.state();
        let e = o.step(&d, f64::INFINITY, f64::NAN);
        assert!(e.refused && !e.measured);
        // at rest with zero torque the prediction is the state itself, to
        // the roundoff of the static solve (its road torque is ~1e-13 Nm)
        assert!((o.state() - before).norm() < 1e-9, "{before} {}", o.state());
        let e = o.step(&d, 1e308, 1e308);
        assert!(e.refused && o.state().iter().all(|v| v.is_finite()));
        o.reset();
        assert!(!o.is_primed());
        assert_eq!(o.step(&d, 0.0, -0.2).motor_angle, -0.2);
    }

    #[test]
    fn delay_one_predicts_the_filter_state_one_period_forward() {
        let a = axle();
        let t1 = ObserverTuning::default();
        assert_eq!(t1.delay_ticks, 1);
        let t0 = ObserverTuning {
            delay_ticks: 0,
            ..t1
        };
        let (d1, d0) = (
            design(&a, &t1, 1e-3).unwrap(),
            design(&a, &t0, 1e-3).unwrap(),
        );
        let (mut o1, mut o0, mut oh) = (Observer::new(), Observer::new(), Observer::new());
        // priming returns the static solution at once
        let e = o1.step(&d1, 2.0, 0.3);
        assert_eq!(o1.state_now(), o1.state());
        assert_eq!(e.motor_angle, 0.3);
        o0.step(&d0, 2.0, 0.3);
        oh.step_with_hold(&d1, 2.0, 0.3, 5.0);
        for (n, (tau, y)) in [(2.5, 0.301), (3.0, 0.303), (1.0, 0.304)]
            .into_iter()
            .enumerate()
        {
            let hold = 4.0 + n as f64;
            let e1 = if n == 1 {
                o1.predict(&d1, tau)
            } else {
                o1.step(&d1, tau, y)
            };
            let eh = if n == 1 {
                oh.predict_with_hold(&d1, tau, hold)
            } else {
                oh.step_with_hold(&d1, tau, y, hold)
            };
            let e0 = if n == 1 {
                o0.predict(&d0, tau)
            } else {
                o0.step(&d0, tau, y)
            };
            // the same filter at the sample's time
            assert_eq!(o1.state(), o0.state());
            assert_eq!(oh.state(), o0.state());
            assert_eq!(e0.motor_angle, o0.state()[idx::MOTOR_ANGLE]);
            // the estimate one period forward, the sample's (or the given)
            // torque held
            let x1 = d1.ad * o0.state() + d1.bd * tau;
            let xh = d1.ad * o0.state() + d1.bd * hold;
            assert_eq!(*o1.state_now(), x1);
            assert_eq!(*oh.state_now(), xh);
            assert_eq!(e1.road_wheel_angle, x1[idx::ROAD_WHEEL_ANGLE]);
            assert_eq!(eh.road_torque, xh[idx::ROAD_TORQUE]);
            assert_eq!(e1.innovation, e0.innovation);
            assert!(!e1.refused && !eh.refused);
        }
        // a non-finite hold torque is refused: the sample's torque is held
        let before = oh;
        let e = oh.step_with_hold(&d1, 1.0, 0.304, f64::NAN);
        assert!(e.refused && e.measured);
        let mut plain = before;
        plain.step(&d1, 1.0, 0.304);
        assert_eq!(oh.state_now(), plain.state_now());
        // with delay 0 the hold torque is unused
        let mut a0 = o0;
        let mut b0 = o0;
        a0.step_with_hold(&d0, 1.0, 0.304, f64::NAN);
        assert!(!a0.estimate().refused);
        b0.step(&d0, 1.0, 0.304);
        assert_eq!(a0, b0);
        // the design: p_now is one period of open-loop uncertainty on top
        // of p_post with delay 1 (the a-priori P), p_post itself with 0
        assert_eq!(d0.p_now, d0.p_post);
        let pn = d1.ad * d1.p_post * d1.ad.transpose() + d1.q;
        assert!((pn - d1.p_now).norm() <= 1e-9 * pn.norm());
        assert!(d1.std_dev_now()[idx::ROAD_WHEEL_ANGLE] > d1.std_dev()[idx::ROAD_WHEEL_ANGLE]);
    }

    #[test]
    fn control_config_validates_the_observer() {
        let mut cfg = crate::ControlConfig::default();
        assert_eq!(cfg.validate(), Ok(()));
        cfg.observer.encoder_gear_ratio = 0.0;
        assert!(matches!(
            cfg.validate(),
            Err(ParamError {
                field: "observer.encoder_gear_ratio",
                ..
            })
        ));
    }

    #[cfg(feature = "serde")]
    #[test]
    fn tuning_and_actuation_parse_from_toml() {
        let cfg: crate::ControlConfig = toml::from_str(
            "front_axle_actuation = \"torque\"\n\
             [observer]\n\
             encoder_counts = 4096\n\
             encoder_gear_ratio = 18.0\n\
             angle_noise_rad = 0.0\n\
             current_noise_a = 0.2\n\
             disturbance_rate_nm_sqrt_s = 50.0\n\
             delay_ticks = 1\n\
             torque_sample = \"end\"\n",
        )
        .expect("parses");
        assert_eq!(cfg.front_axle_actuation, crate::config::Actuation::Torque);
        assert_eq!(cfg.observer.encoder_counts, 4096);
        assert_eq!(cfg.observer.delay_ticks, 1);
        assert_eq!(cfg.observer.torque_sample, TorqueSample::End);
        assert_eq!(cfg.validate(), Ok(()));
        let unknown: Result<crate::ControlConfig, _> =
            toml::from_str("[observer]\nencoder_cpr = 8192\n");
        assert!(unknown.is_err(), "unknown keys are rejected");
    }

    #[test]
    fn rejects_bad_tuning_naming_the_field() {
        let a = axle();
        let bad = |t: ObserverTuning| match design(&a, &t, 1e-3) {
            Err(ObserverError::Param(e)) => e.field,
            _ => "no parameter error",
        };
        let t = ObserverTuning::default();
        assert_eq!(
            bad(ObserverTuning {
                delay_ticks: 2,
                ..t
            }),
            "observer.delay_ticks"
        );
        assert_eq!(
            bad(ObserverTuning {
                encoder_counts: 0,
                ..t
            }),
            "observer.encoder_counts"
        );
        assert_eq!(
            bad(ObserverTuning {
                current_noise_a: f64::NAN,
                ..t
            }),
            "observer.current_noise_a"
        );
        assert_eq!(
            bad(ObserverTuning {
                disturbance_rate_nm_sqrt_s: -1.0,
                ..t
            }),
            "observer.disturbance_rate_nm_sqrt_s"
        );
        assert!(matches!(
            design(&a, &t, 0.0),
            Err(ObserverError::Param(ParamError {
                field: "period",
                ..
            }))
        ));
    }
}
