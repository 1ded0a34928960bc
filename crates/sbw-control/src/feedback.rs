//! The force-feedback torque law, eq. (24), with its inputs (25)-(30).
//!
//! All torques here are in the *reaction* sense the paper's formulas use: a
//! positive value resists a positive (counter-clockwise) steer. The motor
//! torque command is its negative.
//!
//! ```text
//! tau_sm = k_sm LP(i_a1)                       (28)  steering-wheel motor, motor sign
//! tau_fm = k_fm LP(i_a2)                       (27)  front-axle motor
//! tau_map = tau_1(V) tau_2(delta_sw)           (25)-(26)
//! s = tau_sm + tau_fm + tau_map
//! M+ = M + a (s |s| - M)                       moving mean of the signed square
//! S = sgn(M) sqrt(|M|)                         signed RMS
//! tau_damp = k_damp w,  tau_inertia = k_inertia alpha   (29)-(30), filtered derivatives
//! tau_total = k_feel (S + tau_inertia + tau_damp)       (24)
//! ```
//!
//! Interpretation of `sqrt(mean(tau_sm + tau_fm + tau_map))`: the square
//! root of a signed torque is not defined and is not a torque; the paper
//! means an RMS-like smoothing. `S` is the signed RMS over an exponential
//! window: for a constant `s` it is `s` (units and sign kept), it weights
//! large excursions like an RMS, and it passes through zero continuously
//! when the road feel changes sign (a plain RMS would lose the sign; the
//! sign of the mean times the RMS would jump at every zero crossing).
//!
//! `tau_sm` is the steering-wheel motor's own torque with its physical sign
//! (positive current turns the wheel positive). The motor produces
//! `-tau_total`, so `tau_sm` closes a negative feedback loop on the
//! command through the 5 Hz filter; its loop gain is `k_feel`, which is why
//! `k_feel` well above 1 destabilizes the torque (the paper reports it at 5).

use crate::filter::{
    Derivatives, DifferentiatorCoeffs, DifferentiatorState, LowPass2Coeffs, LowPass2State,
};
use crate::torque_map::TorqueMapParams;
use sbw_model::ParamError;

/// Compensation-torque settings, eqs. (29)-(30).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct CompensationParams {
    /// Whether the compensation torques are added.
    pub enabled: bool,
    /// Damping gain k_damp, Nm s/rad.
    pub k_damp: f64,
    /// Inertia gain k_inertia, Nm s^2/rad.
    pub k_inertia: f64,
    /// Differentiator natural frequency, Hz.
    pub differentiator_hz: f64,
    /// Differentiator damping ratio.
    pub differentiator_zeta: f64,
}

impl Default for CompensationParams {
    fn default() -> Self {
        CompensationParams {
            enabled: true,
            k_damp: 0.08,
            k_inertia: 0.004,
            differentiator_hz: 15.0,
            differentiator_zeta: 1.0,
        }
    }
}

impl CompensationParams {
    /// Checks every field, naming it as `compensation.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        ParamError::range("compensation.k_damp", self.k_damp, 0.0, 10.0)?;
        ParamError::range("compensation.k_inertia", self.k_inertia, 0.0, 1.0)?;
        Ok(())
    }
}

/// Every term of eq. (24) at one tick, in the reaction sense (Nm).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Terms {
    /// tau_map, eqs. (25)-(26).
    pub tau_map: f64,
    /// tau_sm, eq. (28), filtered current.
    pub tau_sm: f64,
    /// tau_fm, eq. (27), filtered current.
    pub tau_fm: f64,
    /// Signed RMS `S` of their sum.
    pub tau_rms: f64,
    /// tau_damp, eq. (29).
    pub tau_damp: f64,
    /// tau_inertia, eq. (30).
    pub tau_inertia: f64,
    /// k_feel in force.
    pub k_feel: f64,
    /// tau_total, eq. (24), before the envelope.
    pub tau_total: f64,
    /// Filtered steering-wheel rate, rad/s.
    pub wheel_rate: f64,
    /// Filtered steering-wheel acceleration, rad/s^2.
    pub wheel_acceleration: f64,
}

/// The feedback law's design: the torque map, the compensation gains, the
/// motor constants, the filters' coefficients and the mean's weight. Never
/// changed by a step (a controller's design holds it; its state holds a
/// [`FeedbackState`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackDesign {
    map: TorqueMapParams,
    comp: CompensationParams,
    k_sm: f64,
    k_fm: f64,
    lp: LowPass2Coeffs,
    diff: DifferentiatorCoeffs,
    mean_a: f64,
}

impl FeedbackDesign {
    /// Builds the law. `k_sm`, `k_fm` are the motor constants (Nm/A),
    /// `filter_hz` the current filter cut-off, `rms_time` the mean's time
    /// constant (s).
    pub fn new(
        map: TorqueMapParams,
        comp: CompensationParams,
        k_sm: f64,
        k_fm: f64,
        filter_hz: f64,
        rms_time: f64,
        dt: f64,
    ) -> Result<Self, ParamError> {
        map.validate()?;
        comp.validate()?;
        ParamError::range("signed_rms_time", rms_time, 0.0, 1.0)?;
        Ok(FeedbackDesign {
            map,
            comp,
            k_sm,
            k_fm,
            // both current filters have the same design
            lp: LowPass2Coeffs::new(filter_hz, dt, "current_filter_hz")?,
            diff: DifferentiatorCoeffs::new(comp.differentiator_hz, comp.differentiator_zeta, dt)?,
            mean_a: if rms_time > 0.0 {
                1.0 - libm::exp(-dt / rms_time)
            } else {
                1.0
            },
        })
    }
}

/// The feedback law's dynamic state: the two current filters, the
/// differentiator and the signed mean. Stepped with a [`FeedbackDesign`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FeedbackState {
    lp1: LowPass2State,
    lp2: LowPass2State,
    diff: DifferentiatorState,
    mean: f64,
}

impl FeedbackState {
    /// Restarts the filters, the differentiator and the mean from rest;
    /// each primes itself on its next sample.
    pub fn reset(&mut self) {
        self.lp1.unprime();
        self.lp2.unprime();
        self.diff.unprime();
        self.mean = 0.0;
    }

    /// Filtered derivatives of the steering-wheel angle `angle` (one
    /// differentiator step).
    #[inline]
    pub fn derivatives(&mut self, d: &FeedbackDesign, angle: f64) -> Derivatives {
        self.diff.step(&d.diff, angle)
    }

    /// One tick of eq. (24) given the steering-wheel derivatives `dr`.
    #[inline]
    #[allow(clippy::too_many_arguments)] // the law's inputs, each a signal
    pub fn step(
        &mut self,
        d: &FeedbackDesign,
        dr: &Derivatives,
        angle: f64,
        v_kmh: f64,
        i_a1: f64,
        i_a2: f64,
        k_feel: f64,
    ) -> Terms {
        let tau_sm = d.k_sm * self.lp1.step(&d.lp, i_a1);
        let tau_fm = d.k_fm * self.lp2.step(&d.lp, i_a2);
        let tau_map = d.map.torque(v_kmh, angle);
        let s = tau_sm + tau_fm + tau_map;
        self.mean += d.mean_a * (s * libm::fabs(s) - self.mean);
        let tau_rms = libm::copysign(libm::sqrt(libm::fabs(self.mean)), self.mean);
        let (tau_damp, tau_inertia) = if d.comp.enabled {
            (d.comp.k_damp * dr.rate, d.comp.k_inertia * dr.acceleration)
        } else {
            (0.0, 0.0)
        };
        Terms {
            tau_map,
            tau_sm,
            tau_fm,
            tau_rms,
            tau_damp,
            tau_inertia,
            k_feel,
            tau_total: k_feel * (tau_rms + tau_inertia + tau_damp),
            wheel_rate: dr.rate,
            wheel_acceleration: dr.acceleration,
        }
    }
}

/// The feedback law, its design and its state together (for use on its
/// own; the controller keeps the two apart).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackLaw {
    design: FeedbackDesign,
    state: FeedbackState,
}

impl FeedbackLaw {
    /// Builds the law. `k_sm`, `k_fm` are the motor constants (Nm/A),
    /// `filter_hz` the current filter cut-off, `rms_time` the mean's time
    /// constant (s).
    pub fn new(
        map: TorqueMapParams,
        comp: CompensationParams,
        k_sm: f64,
        k_fm: f64,
        filter_hz: f64,
        rms_time: f64,
        dt: f64,
    ) -> Result<Self, ParamError> {
        Ok(FeedbackLaw {
            design: FeedbackDesign::new(map, comp, k_sm, k_fm, filter_hz, rms_time, dt)?,
            state: FeedbackState::default(),
        })
    }

    /// Restarts the filters, the differentiator and the mean from rest;
    /// each primes itself on its next sample.
    pub fn reset(&mut self) {
        self.state.reset();
    }

    /// Takes over the filter states and the mean of `old`, keeping this
    /// law's parameters (a retune at a tick boundary).
    pub fn carry_state_from(&mut self, old: &FeedbackLaw) {
        self.state = old.state;
    }

    /// Filtered derivatives of the last step (for the back-EMF feed-forward).
    pub fn derivatives(&mut self, angle: f64) -> Derivatives {
        self.state.derivatives(&self.design, angle)
    }

    /// One tick of eq. (24) given the steering-wheel derivatives `d`.
    #[inline]
    pub fn step(
        &mut self,
        d: &Derivatives,
        angle: f64,
        v_kmh: f64,
        i_a1: f64,
        i_a2: f64,
        k_feel: f64,
    ) -> Terms {
        self.state
            .step(&self.design, d, angle, v_kmh, i_a1, i_a2, k_feel)
    }
}
