//! Signal conditioning: the current low-pass filter of Section 4.2 and the
//! filtered differentiator for the compensation torques (29)-(30).
//!
//! [`LowPass2`] is a second-order Butterworth low-pass, discretized by the
//! bilinear transform with the cut-off pre-warped, so its -3 dB point is at
//! the design frequency exactly at any period (5 Hz at 1 ms in the paper).
//!
//! [`Differentiator`] is a third-order state-variable filter, discretized
//! by exact ZOH, whose outputs are the filtered angle, rate and
//! acceleration (see its doc). A raw difference of a 500-line
//! encoder (2000 counts per turn with quadrature) at 1 ms jumps by 3.1 rad/s
//! per count; the filter does not.

use sbw_model::{linear::Discrete, ParamError, StateSpace};

/// Coefficients of a second-order Butterworth low-pass (direct form II
/// transposed): design data, never changed by a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowPass2Coeffs {
    b0: f64,
    b1: f64,
    b2: f64,
    a1: f64,
    a2: f64,
}

impl LowPass2Coeffs {
    /// Designs the filter for cut-off `fc` Hz at period `dt` s. `fc` must be
    /// below 0.45 of the sampling rate; `field` names it in the error.
    pub fn new(fc: f64, dt: f64, field: &'static str) -> Result<Self, ParamError> {
        ParamError::positive("period", dt)?;
        ParamError::range(field, fc, 1e-3, 0.45 / dt)?;
        let k = libm::tan(core::f64::consts::PI * fc * dt);
        let s2 = core::f64::consts::SQRT_2;
        let norm = 1.0 / (1.0 + s2 * k + k * k);
        let b0 = k * k * norm;
        Ok(LowPass2Coeffs {
            b0,
            b1: 2.0 * b0,
            b2: b0,
            a1: 2.0 * (k * k - 1.0) * norm,
            a2: (1.0 - s2 * k + k * k) * norm,
        })
    }
}

/// The dynamic state of a [`LowPass2`] (its delays and whether it is
/// primed), stepped with the coefficients it is given: a controller's state
/// holds this, its design the coefficients.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LowPass2State {
    z1: f64,
    z2: f64,
    primed: bool,
}

impl LowPass2State {
    /// Sets the filter to its steady state for a constant input `x`.
    pub fn reset(&mut self, c: &LowPass2Coeffs, x: f64) {
        // DF-II-T at rest with y = x (unit DC gain): z2 = (b2 - a2) x,
        // z1 = (b1 - a1) x + z2.
        self.z2 = x * (c.b2 - c.a2);
        self.z1 = x * (c.b1 - c.a1) + self.z2;
        self.primed = true;
    }

    /// Forgets the state; the next sample primes the filter again.
    pub fn unprime(&mut self) {
        self.primed = false;
    }

    /// Filters one sample. The first sample primes the filter at its steady
    /// state, so it starts without a transient.
    #[inline]
    pub fn step(&mut self, c: &LowPass2Coeffs, x: f64) -> f64 {
        if !self.primed {
            self.reset(c, x);
        }
        let y = c.b0 * x + self.z1;
        self.z1 = c.b1 * x - c.a1 * y + self.z2;
        self.z2 = c.b2 * x - c.a2 * y;
        y
    }
}

/// Second-order Butterworth low-pass (direct form II transposed): its
/// coefficients and its state together.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowPass2 {
    c: LowPass2Coeffs,
    s: LowPass2State,
}

impl LowPass2 {
    /// Designs the filter for cut-off `fc` Hz at period `dt` s. `fc` must be
    /// below 0.45 of the sampling rate; `field` names it in the error.
    pub fn new(fc: f64, dt: f64, field: &'static str) -> Result<Self, ParamError> {
        Ok(LowPass2 {
            c: LowPass2Coeffs::new(fc, dt, field)?,
            s: LowPass2State::default(),
        })
    }

    /// Sets the filter to its steady state for a constant input `x`.
    pub fn reset(&mut self, x: f64) {
        self.s.reset(&self.c, x);
    }

    /// Forgets the state; the next sample primes the filter again.
    pub fn unprime(&mut self) {
        self.s.unprime();
    }

    /// Takes over the dynamic state (delays, priming) of `old`, keeping
    /// this filter's coefficients: a retuned filter continues where the old
    /// one was instead of restarting.
    pub fn carry_state_from(&mut self, old: &LowPass2) {
        self.s = old.s;
    }

    /// Filters one sample. The first sample primes the filter at its steady
    /// state, so it starts without a transient.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        self.s.step(&self.c, x)
    }
}

/// Filtered angle, rate and acceleration of a measured angle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Derivatives {
    /// Filtered angle, rad.
    pub angle: f64,
    /// Filtered rate, rad/s.
    pub rate: f64,
    /// Filtered acceleration, rad/s^2.
    pub acceleration: f64,
}

/// Third-order state-variable differentiator: a second-order filter
/// `p'' = w^2 (theta - p) - 2 zeta w p'` gives the filtered angle `p` and
/// rate `v = p'`; a first-order lag `v_f' = w (v - v_f)` gives the
/// acceleration `v_f'`, i.e. `s^2 theta` through
/// `w^2/(s^2 + 2 zeta w s + w^2) * w/(s + w)`.
///
/// The outputs are period averages, exact for the held input:
/// rate `(p[k+1] - p[k]) / dt` and acceleration `(v_f[k+1] - v_f[k]) / dt`.
/// Sampling the continuous outputs at the period's end instead would pick
/// up the ripple that the held input's steps put inside every period (the
/// filter's `p''` jumps by `w^2` times each step); at 15 Hz and 1 ms that
/// ripple halved the acceleration of a parabola.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Differentiator {
    c: DifferentiatorCoeffs,
    s: DifferentiatorState,
}

/// The design of a [`Differentiator`]: the discretized filter, never
/// changed by a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DifferentiatorCoeffs {
    disc: Discrete<3, 1>,
    inv_dt: f64,
}

impl DifferentiatorCoeffs {
    /// Bandwidth `f_hz` (natural frequency) and damping `zeta` at period `dt`.
    pub fn new(f_hz: f64, zeta: f64, dt: f64) -> Result<Self, ParamError> {
        ParamError::positive("period", dt)?;
        ParamError::range("compensation.differentiator_hz", f_hz, 0.1, 0.3 / dt)?;
        ParamError::range("compensation.differentiator_zeta", zeta, 0.3, 2.0)?;
        let w = 2.0 * core::f64::consts::PI * f_hz;
        let ss = StateSpace {
            a: nalgebra::Matrix3::new(
                0.0,
                1.0,
                0.0, //
                -w * w,
                -2.0 * zeta * w,
                0.0, //
                0.0,
                w,
                -w,
            ),
            b: nalgebra::Vector3::new(0.0, w * w, 0.0),
        };
        let disc = ss.discretize(dt).map_err(|_| ParamError {
            field: "period",
            value: dt,
            requirement: sbw_model::Requirement::Positive,
        })?;
        Ok(DifferentiatorCoeffs {
            disc,
            inv_dt: 1.0 / dt,
        })
    }
}

/// The dynamic state of a [`Differentiator`], stepped with the
/// coefficients it is given.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct DifferentiatorState {
    x: nalgebra::Vector3<f64>,
    primed: bool,
}

impl DifferentiatorState {
    /// Forgets the state; the next sample primes it again.
    pub fn unprime(&mut self) {
        self.primed = false;
    }

    /// Resets to rest at angle `theta`.
    pub fn reset(&mut self, theta: f64) {
        self.x = nalgebra::Vector3::new(theta, 0.0, 0.0);
        self.primed = true;
    }

    /// Takes one angle sample (held over the period); returns the filtered
    /// derivatives at the end of the period.
    #[inline]
    pub fn step(&mut self, c: &DifferentiatorCoeffs, theta: f64) -> Derivatives {
        if !self.primed {
            self.reset(theta);
        }
        let prev = self.x;
        self.x = c.disc.ad * self.x + c.disc.bd * nalgebra::Vector1::new(theta);
        Derivatives {
            angle: self.x[0],
            rate: (self.x[0] - prev[0]) * c.inv_dt,
            acceleration: (self.x[2] - prev[2]) * c.inv_dt,
        }
    }
}

impl Differentiator {
    /// Bandwidth `f_hz` (natural frequency) and damping `zeta` at period `dt`.
    pub fn new(f_hz: f64, zeta: f64, dt: f64) -> Result<Self, ParamError> {
        Ok(Differentiator {
            c: DifferentiatorCoeffs::new(f_hz, zeta, dt)?,
            s: DifferentiatorState::default(),
        })
    }

    /// Forgets the state; the next sample primes it again.
    pub fn unprime(&mut self) {
        self.s.unprime();
    }

    /// Takes over the filter state of `old`, keeping this one's design.
    pub fn carry_state_from(&mut self, old: &Differentiator) {
        self.s = old.s;
    }

    /// Resets to rest at angle `theta`.
    pub fn reset(&mut self, theta: f64) {
        self.s.reset(theta);
    }

    /// Takes one angle sample (held over the period); returns the filtered
    /// derivatives at the end of the period.
    #[inline]
    pub fn step(&mut self, theta: f64) -> Derivatives {
        self.s.step(&self.c, theta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gain of the filter measured from its steady response to a sampled
    /// sine (amplitude after the transient, by least squares on sin/cos).
    fn measured_gain(f: f64, fc: f64, dt: f64) -> f64 {
        let mut lp = LowPass2::new(fc, dt, "fc").unwrap();
        let n_settle = (5.0 / fc / dt) as usize;
        let periods = 20.0;
        let n = (periods / f / dt).round() as usize;
        let w = 2.0 * core::f64::consts::PI * f;
        let (mut s, mut c) = (0.0, 0.0);
        for k in 0..n_settle + n {
            let t = k as f64 * dt;
            let y = lp.step(libm::sin(w * t));
            if k >= n_settle {
                s += y * libm::sin(w * t);
                c += y * libm::cos(w * t);
            }
        }
        2.0 * (s * s + c * c).sqrt() / n as f64
    }

    #[test]
    fn five_hz_at_one_ms_measured_from_sines() {
        let g = measured_gain(5.0, 5.0, 1e-3);
        let db = 20.0 * libm::log10(g);
        assert!((db + 3.0103).abs() < 0.02, "{db} dB at 5 Hz");
        // DC gain 1: a constant goes through unchanged
        let mut lp = LowPass2::new(5.0, 1e-3, "fc").unwrap();
        lp.step(0.0);
        let mut y = 0.0;
        for _ in 0..5000 {
            y = lp.step(2.5);
        }
        assert!((y - 2.5).abs() < 1e-9);
        // well below cut-off ~1, well above strongly attenuated (40 dB/dec)
        assert!((measured_gain(0.5, 5.0, 1e-3) - 1.0).abs() < 0.01);
        assert!(measured_gain(50.0, 5.0, 1e-3) < 0.011);
    }

    #[test]
    fn cutoff_holds_at_other_periods() {
        for dt in [0.5e-3, 2e-3, 4e-3] {
            let db = 20.0 * libm::log10(measured_gain(5.0, 5.0, dt));
            assert!((db + 3.0103).abs() < 0.03, "{dt}: {db}");
        }
        assert!(LowPass2::new(600.0, 1e-3, "fc").is_err());
    }

    #[test]
    fn differentiator_tracks_a_parabola() {
        // theta = 0.3 t^2 + 2 t: true rate 0.6 t + 2, acceleration 0.6. The
        // compensation torques need them to a few percent; demand 1 % once
        // the filter has settled (allowing the rate its known delay: the
        // filter's 2 zeta / w, half a period of hold, and the period
        // average centred half a period back).
        let dt = 1e-3;
        let f = 15.0;
        let w = 2.0 * core::f64::consts::PI * f;
        let mut d = Differentiator::new(f, 1.0, dt).unwrap();
        let mut out = Derivatives::default();
        let n = 4000;
        for k in 0..n {
            let t = k as f64 * dt;
            out = d.step(0.3 * t * t + 2.0 * t);
        }
        let t = n as f64 * dt;
        let delay = 2.0 / w + dt;
        let rate = 0.6 * (t - delay) + 2.0;
        assert!(
            (out.acceleration - 0.6).abs() < 0.006,
            "{}",
            out.acceleration
        );
        assert!(
            (out.rate - rate).abs() < 0.01 * rate,
            "{} vs {rate}",
            out.rate
        );
    }

    #[test]
    fn differentiator_beats_raw_differences_of_an_encoder() {
        // A 500-line encoder (2000 counts/turn) on a 1 Hz, 0.5 rad sine.
        let dt = 1e-3;
        let q = 2.0 * core::f64::consts::PI / 2000.0;
        let mut d = Differentiator::new(15.0, 1.0, dt).unwrap();
        let w = 2.0 * core::f64::consts::PI;
        let (mut e_raw, mut e_filt, mut prev) = (0.0, 0.0, 0.0);
        let delay = 2.0 / (2.0 * core::f64::consts::PI * 15.0) + dt;
        for k in 0..5000 {
            let t = k as f64 * dt;
            let theta = ((0.5 * libm::sin(w * t)) / q).round() * q;
            let o = d.step(theta);
            if k > 500 {
                let raw = (theta - prev) / dt;
                let er = raw - 0.5 * w * libm::cos(w * (t - dt / 2.0));
                e_raw += er * er;
                let ef = o.rate - 0.5 * w * libm::cos(w * (t - delay));
                e_filt += ef * ef;
            }
            prev = theta;
        }
        assert!(e_filt < 0.01 * e_raw, "filtered {e_filt} raw {e_raw}");
    }
}
