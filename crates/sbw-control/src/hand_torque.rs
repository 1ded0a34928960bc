//! The driver's hand torque, estimated: a steady-state Kalman filter on the
//! steering-wheel model with the hand torque as a disturbance state, and
//! hands-off detection on its estimate. An SBW wheel has no torque sensor;
//! this is what every law and safety function knows of the driver.
//!
//! It owns the observer model, its design (once, at construction: exact
//! discretization and a Riccati solve, as [`crate::observer`] does for the
//! front axle) and the per-tick estimator and hands-off state machine. It
//! never allocates, never panics in a step, does no I/O and never reads a
//! clock. It changes no torque: the paper law does not read it; the
//! `rack_force` law reads the hands-off state for its active return.
//!
//! # Model
//!
//! The mechanical part of the steering-wheel model
//! (`sbw_model::motor`, `J w' = k i - b w + tau_hand`), the current a known
//! input (the motor torque `k i_measured`), augmented with the hand torque
//! as a random walk. State `[angle, rate, tau_hand]` ([`hidx`]):
//!
//! ```text
//! angle'    = rate
//! rate'     = (tau_motor - b rate + tau_hand) / J
//! tau_hand' = w(t)     (white, intensity hand_rate^2: Var over h = hand_rate^2 h)
//! ```
//!
//! discretized exactly (zero-order hold over the period); the filter
//! measures the encoder angle. The motor torque held over a period is the
//! mean of the current samples at its two ends (trapezoid rule: exact for a
//! current that moves linearly across the period, as under our own voltage
//! loop and close to it under a drive's current loop).
//!
//! # Noise
//!
//! Process: the input error `k n_i` (current noise `current_noise_a` rms per
//! sample, variance `k^2 sigma_i^2 / 2` after the two-sample mean) through
//! the input column `Bd`, and the walk, `hand_rate^2 dt` on `tau_hand`.
//! Measurement: the encoder's quantization, `q^2 / 12` with `q = 2 pi /
//! counts`, plus `angle_noise_rad^2`.
//!
//! # Gain and estimate
//!
//! `P` solves the dual DARE on `(Ad^T, C^T, Q, R)`; the filter runs in the
//! current-estimator form `x- = Ad x + Bd u`, `x = x- + M (y - C x-)`,
//! `M = P C^T / (C P C^T + R)`, error dynamics `(I - M C) Ad`. The estimate
//! after a sample is the hand torque over the period that ended at it (the
//! one that moved the wheel to the measured angle). The design's
//! [`HandTorqueDesign::std_dev`] is its steady-state standard deviation;
//! [`HandTorqueDesign::time_constant`] the slowest error mode's time
//! constant.
//!
//! # Priming
//!
//! The first sample sets the angle, zero rate, and the hand torque that
//! holds the measured motor torque at rest (`-k i`).
//!
//! # Hands off
//!
//! [`HandsOff`]: hands on at start; hands off once `|tau_hand|` has stayed
//! below `off_below_nm` for `off_after_s`; back to hands on at once when
//! `|tau_hand|` exceeds `on_above_nm` (> `off_below_nm`: hysteresis). Between
//! the thresholds the state holds and the timer restarts, so the estimate's
//! noise near the lower threshold cannot toggle it.

use crate::lqr::{dare, spectral_radius, LqrError};
use nalgebra::{SMatrix, SVector};
use sbw_model::{motor::DcMotorParams, ParamError, StateSpace};

/// Observer state size.
pub const NH: usize = 3;

/// Indices into the hand-torque observer's state.
pub mod hidx {
    /// Steering-wheel angle, rad.
    pub const ANGLE: usize = 0;
    /// Steering-wheel rate, rad/s.
    pub const RATE: usize = 1;
    /// Driver hand torque, Nm (motor sign: positive turns the wheel
    /// positive).
    pub const HAND: usize = 2;
}

/// Hands-off detection settings.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct HandsOffParams {
    /// Below this |estimated hand torque| the hands-off timer runs, Nm.
    pub off_below_nm: f64,
    /// Above this |estimated hand torque| the hands are on at once, Nm.
    pub on_above_nm: f64,
    /// Time below `off_below_nm` before hands off, s.
    pub off_after_s: f64,
}

impl Default for HandsOffParams {
    /// - `off_below_nm` 0.5: over 3 times the default design's estimate
    ///   noise (0.15 Nm standard deviation with the `passenger` wheel and
    ///   the simulated sensors), so a released wheel reads hands off and
    ///   noise does not hold it on; a hand holding a wheel that the feel
    ///   law loads by 1-3 Nm (a curve, a crown) applies more. A hand
    ///   resting on a straight-running wheel may apply less: from torque
    ///   alone that is hands off (docs/control.md).
    /// - `on_above_nm` 1.0: twice the lower threshold, beyond the noise's
    ///   reach (6 standard deviations), the size of a deliberate
    ///   correction.
    /// - `off_after_s` 0.5: longer than the zero crossings of the hand
    ///   torque in a steering reversal (the shipped 0.2 Hz weave's 2.9 Nm
    ///   peak spends 0.28 s within +/-0.5 Nm), short enough that the
    ///   active return acts within the first second of a release.
    ///   (Lane-keeping warnings wait seconds; they would set a longer time.)
    fn default() -> Self {
        HandsOffParams {
            off_below_nm: 0.5,
            on_above_nm: 1.0,
            off_after_s: 0.5,
        }
    }
}

/// Hand-torque observer settings (sensors, noise model, hands off).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct HandTorqueTuning {
    /// Steering-wheel encoder counts per turn (quadrature edges).
    pub encoder_counts: u32,
    /// Angle noise beyond quantization, rad rms.
    pub angle_noise_rad: f64,
    /// Steering-wheel current noise, A rms per sample.
    pub current_noise_a: f64,
    /// Random-walk rate of the hand torque, Nm/sqrt(s): its change over a
    /// time `h` has an rms of this times `sqrt(h)`. It sets the bandwidth:
    /// higher follows faster and is noisier.
    pub hand_rate_nm_sqrt_s: f64,
    /// Hands-off detection.
    pub hands_off: HandsOffParams,
}

impl Default for HandTorqueTuning {
    /// - `encoder_counts` 2000 and `current_noise_a` 0.1: the simulated
    ///   steering-wheel drive's sensors (the paper's 500-line encoder in
    ///   quadrature; a drive's Iq noise at 1 kHz), `sim.steering_wheel`.
    /// - `angle_noise_rad` 0: the quantization is the encoder's noise.
    /// - `hand_rate_nm_sqrt_s` 1: the trade between lag and noise with a
    ///   2000-count encoder, whose quantization (0.9 mrad rms) twice
    ///   differentiated through the 0.045 kg m^2 wheel is the dominant
    ///   noise. With the `passenger` wheel: an error time constant of 22 ms
    ///   (the slowest mode) and a steady-state standard deviation of 0.15
    ///   Nm (the model's figure, walk included). Measured on the shipped
    ///   scenarios (docs/control.md, "Hand-torque observer"), 1 is within
    ///   0.05 Nm of the smallest RMS error on each of `sine_45`, the weave
    ///   and the release (rates 0.5 to 20 tried; the best is 2-5 on
    ///   `sine_45` and the release, 0.5 on the weave).
    fn default() -> Self {
        HandTorqueTuning {
            encoder_counts: 2000,
            angle_noise_rad: 0.0,
            current_noise_a: 0.1,
            hand_rate_nm_sqrt_s: 1.0,
            hands_off: HandsOffParams::default(),
        }
    }
}

impl HandTorqueTuning {
    /// Plausibility bounds, each with its reason:
    pub fn validate(&self) -> Result<(), ParamError> {
        // 16 counts is a toy; 2^24 the finest shaft encoder a steering
        // wheel carries (24 bit)
        ParamError::range(
            "hand_torque.encoder_counts",
            f64::from(self.encoder_counts),
            16.0,
            16_777_216.0,
        )?;
        // 0.1 rad (6 deg) of noise is no encoder at all
        ParamError::range(
            "hand_torque.angle_noise_rad",
            self.angle_noise_rad,
            0.0,
            0.1,
        )?;
        // a strictly positive floor keeps the Riccati problem regular; 100 A
        // rms is more than a hand-wheel motor carries
        ParamError::range(
            "hand_torque.current_noise_a",
            self.current_noise_a,
            1e-6,
            100.0,
        )?;
        // 0.1 Nm/sqrt(s) follows nothing a driver does within seconds;
        // 1e4 Nm/sqrt(s) gives a bandwidth beyond the 1 kHz sample rate
        ParamError::range(
            "hand_torque.hand_rate_nm_sqrt_s",
            self.hand_rate_nm_sqrt_s,
            0.1,
            1e4,
        )?;
        let h = &self.hands_off;
        // 0.01 Nm is below any estimate's noise; 10 Nm is a firm grip
        ParamError::range(
            "hand_torque.hands_off.off_below_nm",
            h.off_below_nm,
            0.01,
            10.0,
        )?;
        // strictly above the lower threshold (the hysteresis), at most 20 Nm
        ParamError::range(
            "hand_torque.hands_off.on_above_nm",
            h.on_above_nm,
            h.off_below_nm * (1.0 + 1e-9) + 1e-12,
            20.0,
        )?;
        // 10 ms is a few ticks; 60 s is longer than any warning timer
        ParamError::range(
            "hand_torque.hands_off.off_after_s",
            h.off_after_s,
            0.01,
            60.0,
        )?;
        Ok(())
    }
}

/// Why the hand-torque observer could not be designed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HandTorqueError {
    /// A parameter, the tuning or the period is out of range.
    Param(ParamError),
    /// The exact discretization failed (non-finite model).
    Discretize,
    /// The Riccati solve failed, or the error dynamics are not stable.
    Lqr(LqrError),
}

impl core::fmt::Display for HandTorqueError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            HandTorqueError::Param(e) => write!(f, "{e}"),
            HandTorqueError::Discretize => {
                f.write_str("hand-torque observer model could not be discretized (non-finite)")
            }
            HandTorqueError::Lqr(e) => write!(f, "hand-torque observer Riccati design failed: {e}"),
        }
    }
}

impl core::error::Error for HandTorqueError {}

impl From<ParamError> for HandTorqueError {
    fn from(e: ParamError) -> Self {
        HandTorqueError::Param(e)
    }
}

/// A designed hand-torque observer (plain data).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandTorqueDesign {
    /// Discrete model `Ad`.
    pub ad: SMatrix<f64, NH, NH>,
    /// Discrete input column `Bd` (motor torque, Nm).
    pub bd: SVector<f64, NH>,
    /// Filtered gain `M`.
    pub m: SVector<f64, NH>,
    /// Steady-state a-priori covariance `P`.
    pub p: SMatrix<f64, NH, NH>,
    /// Steady-state a-posteriori covariance `(I - M C) P`: the estimate's.
    pub p_post: SMatrix<f64, NH, NH>,
    /// Process noise per period `Q`.
    pub q: SMatrix<f64, NH, NH>,
    /// Measurement noise variance `R`, rad^2.
    pub r: f64,
    /// Spectral radius of the error dynamics `(I - M C) Ad`.
    pub rho: f64,
    /// Motor constant `k`, Nm/A.
    pub k: f64,
    /// Hands-off settings.
    pub hands_off: HandsOffParams,
    /// The period, s.
    pub dt: f64,
}

impl HandTorqueDesign {
    /// Error dynamics `(I - M C) Ad`.
    pub fn error_dynamics(&self) -> SMatrix<f64, NH, NH> {
        let mut mc = SMatrix::<f64, NH, NH>::zeros();
        for i in 0..NH {
            mc[(i, hidx::ANGLE)] = self.m[i];
        }
        (SMatrix::<f64, NH, NH>::identity() - mc) * self.ad
    }

    /// Steady-state standard deviation of the hand-torque estimate, Nm.
    pub fn std_dev(&self) -> f64 {
        libm::sqrt(self.p_post[(hidx::HAND, hidx::HAND)].max(0.0))
    }

    /// Time constant of the slowest error mode, s: `-dt / ln(rho)`.
    pub fn time_constant(&self) -> f64 {
        -self.dt / libm::log(self.rho)
    }
}

/// Designs the hand-torque observer for the steering wheel `sw` at period
/// `dt`.
pub fn design(
    sw: &DcMotorParams,
    tuning: &HandTorqueTuning,
    dt: f64,
) -> Result<HandTorqueDesign, HandTorqueError> {
    tuning.validate()?;
    ParamError::range("period", dt, 1e-6, 1.0)?;
    let (j, b, k) = (sw.inertia, sw.damping, sw.motor_constant);
    ParamError::range("steering_wheel.inertia", j, 1e-9, 1e3)?;
    let mut a = SMatrix::<f64, NH, NH>::zeros();
    a[(hidx::ANGLE, hidx::RATE)] = 1.0;
    a[(hidx::RATE, hidx::RATE)] = -b / j;
    a[(hidx::RATE, hidx::HAND)] = 1.0 / j;
    let mut bc = SMatrix::<f64, NH, 1>::zeros();
    bc[hidx::RATE] = 1.0 / j;
    let d = StateSpace { a, b: bc }
        .discretize(dt)
        .map_err(|_| HandTorqueError::Discretize)?;
    let (ad, bd): (SMatrix<f64, NH, NH>, SVector<f64, NH>) = (d.ad, d.bd);
    let mut c = SMatrix::<f64, 1, NH>::zeros();
    c[hidx::ANGLE] = 1.0;
    let si = tuning.current_noise_a;
    // the two-sample mean: (w^2 + (1 - w)^2) = 1/2
    let var_u = k * k * si * si * 0.5;
    let walk = tuning.hand_rate_nm_sqrt_s;
    let mut q = bd * bd.transpose() * var_u;
    q[(hidx::HAND, hidx::HAND)] += walk * walk * dt;
    let step = core::f64::consts::TAU / f64::from(tuning.encoder_counts);
    let r = step * step / 12.0 + tuning.angle_noise_rad * tuning.angle_noise_rad;
    let sol = dare(
        &ad.transpose(),
        &c.transpose(),
        &q,
        &SMatrix::<f64, 1, 1>::new(r),
    )
    .map_err(HandTorqueError::Lqr)?;
    let p = (sol.x + sol.x.transpose()) * 0.5;
    let s = p[(hidx::ANGLE, hidx::ANGLE)] + r;
    if !(s.is_finite() && s > 0.0) {
        return Err(HandTorqueError::Lqr(LqrError::Singular));
    }
    let m: SVector<f64, NH> = p * c.transpose() / s;
    let p_post = (SMatrix::<f64, NH, NH>::identity() - m * c) * p;
    let p_post = (p_post + p_post.transpose()) * 0.5;
    let mut out = HandTorqueDesign {
        ad,
        bd,
        m,
        p,
        p_post,
        q,
        r,
        rho: 0.0,
        k,
        hands_off: tuning.hands_off,
        dt,
    };
    let rho = spectral_radius(&out.error_dynamics())
        .ok_or(HandTorqueError::Lqr(LqrError::NotConverged))?;
    if !(rho.is_finite() && rho < 1.0 && m.iter().all(|v| v.is_finite())) {
        return Err(HandTorqueError::Lqr(LqrError::NotConverged));
    }
    out.rho = rho;
    Ok(out)
}

/// The hand-torque observer's output at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct HandTorque {
    /// Estimated driver hand torque, Nm, motor sign (positive turns the
    /// wheel positive).
    pub torque: f64,
    /// The hands-off state after this tick.
    pub hands_off: bool,
    /// The observer has been primed (before, `torque` is 0 and the hands
    /// count as on).
    pub primed: bool,
}

/// Hands-off state machine (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct HandsOff {
    off: bool,
    /// Time spent below the lower threshold while on, s.
    below_s: f64,
}

impl HandsOff {
    /// Hands on, timer at zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether the hands are off.
    pub fn is_off(&self) -> bool {
        self.off
    }

    /// Advances by `elapsed` seconds with the estimate `tau` (Nm); returns
    /// whether the hands are off. A non-finite `tau` counts as hands on
    /// (nothing is known; the safe side for an active return).
    pub fn step(&mut self, p: &HandsOffParams, tau: f64, elapsed: f64) -> bool {
        let a = libm::fabs(tau);
        if !a.is_finite() || a > p.on_above_nm {
            self.off = false;
            self.below_s = 0.0;
        } else if a < p.off_below_nm {
            if !self.off {
                self.below_s += elapsed;
                // the comparison tolerates the roundoff of a sum of periods
                if self.below_s >= p.off_after_s * (1.0 - 1e-9) {
                    self.off = true;
                }
            }
        } else if !self.off {
            // between the thresholds: the state holds, the timer restarts
            self.below_s = 0.0;
        }
        self.off
    }
}

/// Hand-torque observer state: the filter state, the previous torque
/// sample, the primed flag and the hands-off machine.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct HandTorqueObserver {
    x: SVector<f64, NH>,
    last_torque: f64,
    primed: bool,
    hands: HandsOff,
}

impl HandTorqueObserver {
    /// A fresh observer; the first sample primes it.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets everything (hands on).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// Whether primed.
    pub fn is_primed(&self) -> bool {
        self.primed
    }

    /// The filter state `[angle, rate, tau_hand]`.
    pub fn state(&self) -> &SVector<f64, NH> {
        &self.x
    }

    /// The observer's estimate of the steering wheel's angle and rate
    /// (rad, rad/s) after the last step, None until primed: the model's
    /// prediction corrected by each sample, between the encoder's counts
    /// where the sample alone steps by one count.
    pub fn angle_and_rate(&self) -> Option<(f64, f64)> {
        self.primed
            .then(|| (self.x[hidx::ANGLE], self.x[hidx::RATE]))
    }

    /// The present output.
    pub fn output(&self) -> HandTorque {
        HandTorque {
            torque: if self.primed { self.x[hidx::HAND] } else { 0.0 },
            hands_off: self.hands.is_off(),
            primed: self.primed,
        }
    }

    /// One period with a sample: `current` (A) and `angle` (rad) measured
    /// together at its end. `measured = false` predicts without a
    /// correction (a period without a sample in a gap). Non-finite inputs
    /// skip the update (state kept); a result that would not be finite is
    /// dropped. O(1), no allocation, no panic.
    pub fn step(
        &mut self,
        d: &HandTorqueDesign,
        current: f64,
        angle: f64,
        measured: bool,
    ) -> HandTorque {
        let tau_m = d.k * current;
        if !(tau_m.is_finite() && angle.is_finite()) {
            return self.output();
        }
        if !self.primed {
            if measured {
                self.x = SVector::<f64, NH>::new(angle, 0.0, -tau_m);
                self.last_torque = tau_m;
                self.primed = true;
                self.hands.step(&d.hands_off, self.x[hidx::HAND], d.dt);
            }
            return self.output();
        }
        let u = 0.5 * (tau_m + self.last_torque);
        let pred = d.ad * self.x + d.bd * u;
        let x = if measured {
            pred + d.m * (angle - pred[hidx::ANGLE])
        } else {
            pred
        };
        if x.iter().all(|v| v.is_finite()) {
            self.x = x;
            self.last_torque = tau_m;
        }
        self.hands.step(&d.hands_off, self.x[hidx::HAND], d.dt);
        self.output()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wheel() -> DcMotorParams {
        // the `passenger` preset's steering wheel
        DcMotorParams {
            resistance: 0.25,
            inductance: 0.00035,
            motor_constant: 0.6,
            inertia: 0.045,
            damping: 0.03,
            voltage_limit: 12.0,
        }
    }

    #[test]
    fn hands_off_state_machine_follows_its_table() {
        // threshold 0.3 off, 0.6 on, 0.5 s at 0.1 s per step: the fifth
        // step below the lower threshold turns the hands off
        let p = HandsOffParams {
            off_below_nm: 0.3,
            on_above_nm: 0.6,
            off_after_s: 0.5,
        };
        // (estimate, expected hands off after the step)
        let table: &[(f64, bool)] = &[
            (1.0, false),
            (0.2, false),
            (0.1, false),
            (-0.2, false),
            (0.0, false),
            (0.29, true), // 5 x 0.1 s below
            (0.5, true),  // between: holds off
            (-0.59, true),
            (0.61, false), // above the upper: on at once
            (0.1, false),
            (0.1, false),
            (0.4, false), // between while on: the timer restarts
            (0.1, false),
            (0.1, false),
            (0.1, false),
            (0.1, false),
            (0.1, true), // 5 x 0.1 s since the restart
            (f64::NAN, false),
        ];
        let mut h = HandsOff::new();
        for (i, &(tau, off)) in table.iter().enumerate() {
            assert_eq!(h.step(&p, tau, 0.1), off, "row {i}: {tau}");
        }
    }

    #[test]
    fn bad_tuning_is_named() {
        let t = HandTorqueTuning::default();
        let field = |t: HandTorqueTuning| match design(&wheel(), &t, 1e-3) {
            Err(HandTorqueError::Param(e)) => e.field,
            _ => "none",
        };
        let mut b = t;
        b.hands_off.on_above_nm = b.hands_off.off_below_nm;
        assert_eq!(field(b), "hand_torque.hands_off.on_above_nm");
        let mut b = t;
        b.hand_rate_nm_sqrt_s = 0.0;
        assert_eq!(field(b), "hand_torque.hand_rate_nm_sqrt_s");
        let mut b = t;
        b.encoder_counts = 4;
        assert_eq!(field(b), "hand_torque.encoder_counts");
        let mut b = t;
        b.hands_off.off_after_s = f64::NAN;
        assert_eq!(field(b), "hand_torque.hands_off.off_after_s");
        assert!(design(&wheel(), &t, 1e-3).is_ok());
    }

    #[test]
    fn a_constant_hand_torque_is_estimated_exactly_within_the_decay_of_its_error_modes() {
        // Closed form: from rest at angle 0 with no motor torque, a
        // constant hand torque T turns the wheel by
        //   theta(t) = (T / b) (t - (J / b) (1 - exp(-b t / J))).
        // The exact discretization is exact for a constant input, so with
        // exact angles the estimation error obeys e_k = Phi^k e_0 (Phi =
        // (I - M C) Ad, e_0 = [0, 0, T] after priming at rest), and
        // |est_k - T| <= ||Phi^k||_F T (Frobenius, >= the 2-norm): the bound from the design's own
        // error dynamics, whose decay is set by its eigenvalues (spectral
        // radius rho, time constant -dt / ln rho). Roundoff: the angle is
        // ~1e3 rad at most here, f64 rounding ~1e-13 rad, amplified by M's
        // hand-torque gain (~30 Nm/rad with the default design) over the
        // filter's memory: well under 1e-9 T, the allowance added.
        let sw = wheel();
        let d = design(&sw, &HandTorqueTuning::default(), 1e-3).unwrap();
        let (j, b, t_h) = (sw.inertia, sw.damping, 2.5);
        let theta = |t: f64| (t_h / b) * (t - (j / b) * (1.0 - libm::exp(-b * t / j)));
        let phi = d.error_dynamics();
        let mut o = HandTorqueObserver::new();
        assert_eq!(o.step(&d, 0.0, theta(0.0), true).torque, 0.0);
        let mut power = SMatrix::<f64, NH, NH>::identity();
        // 40 time constants: rho^n < e^-40, the error below 1e-17 T
        let n = (40.0 * d.time_constant() / d.dt).ceil() as usize;
        for k in 1..=n {
            power = phi * power;
            let e = o.step(&d, 0.0, theta(k as f64 * d.dt), true).torque - t_h;
            let bound = power.norm() * t_h + 1e-9 * t_h;
            assert!(e.abs() <= bound, "tick {k}: error {e} above {bound}");
        }
        let last = o.output().torque;
        assert!((last - t_h).abs() <= 1e-9 * t_h, "{last}");
        // the design's time constant is the slowest mode's: rho^(tc/dt) = 1/e
        assert!((libm::pow(d.rho, d.time_constant() / d.dt) - libm::exp(-1.0)).abs() < 1e-12);
    }

    #[test]
    fn non_finite_inputs_keep_the_state() {
        let d = design(&wheel(), &HandTorqueTuning::default(), 1e-3).unwrap();
        let mut o = HandTorqueObserver::new();
        assert!(!o.step(&d, f64::NAN, 0.0, true).primed);
        let e = o.step(&d, 1.0, 0.1, true);
        assert!(e.primed);
        assert_eq!(e.torque, -0.6);
        let before = o;
        o.step(&d, 0.0, f64::INFINITY, true);
        assert_eq!(o.state(), before.state());
    }
}
