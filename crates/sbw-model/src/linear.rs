//! Linear time-invariant state-space systems and their exact zero-order-hold
//! (ZOH) discretization.
//!
//! nalgebra's `Matrix::exp` needs `std`, so this module carries its own
//! exponential: scaling and squaring with a Taylor kernel that computes the
//! pair `E = exp(A h)` and `F = integral_0^h exp(A s) ds` together; doubling
//! uses `E(2h) = E(h)^2` and `F(2h) = (I + E(h)) F(h)`. Then `Ad = E(dt)` and
//! `Bd = F(dt) B`, which is the exact solution for inputs held constant over
//! a period. It runs once at construction, never per tick.

use core::fmt;
use nalgebra::{
    allocator::Allocator, Const, DefaultAllocator, DimDiff, DimSub, SMatrix, SVector, Schur, U1,
};

/// Continuous-time system `x' = A x + B u`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateSpace<const N: usize, const M: usize> {
    /// State matrix `A` (N x N).
    pub a: SMatrix<f64, N, N>,
    /// Input matrix `B` (N x M).
    pub b: SMatrix<f64, N, M>,
}

/// Discrete-time system `x[k+1] = Ad x[k] + Bd u[k]` at a fixed period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Discrete<const N: usize, const M: usize> {
    /// State transition matrix `Ad = exp(A dt)`.
    pub ad: SMatrix<f64, N, N>,
    /// Input matrix `Bd = integral_0^dt exp(A s) ds B`.
    pub bd: SMatrix<f64, N, M>,
    /// The period, seconds.
    pub dt: f64,
}

/// Why a discretization failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DiscretizeError {
    /// The period was not finite and positive.
    InvalidPeriod,
    /// `A` or `B` held a NaN or infinity, or the exponential overflowed.
    NonFinite,
}

impl fmt::Display for DiscretizeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DiscretizeError::InvalidPeriod => f.write_str("period must be finite and > 0"),
            DiscretizeError::NonFinite => {
                f.write_str("system matrices or their exponential are not finite")
            }
        }
    }
}

impl core::error::Error for DiscretizeError {}

/// Largest absolute column sum (the induced 1-norm).
pub fn norm1<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> f64 {
    let mut best = 0.0f64;
    for j in 0..C {
        let mut s = 0.0;
        for i in 0..R {
            s += libm::fabs(m[(i, j)]);
        }
        if s > best {
            best = s;
        }
    }
    best
}

fn all_finite<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> bool {
    m.iter().all(|v| v.is_finite())
}

/// Returns `(exp(A dt), integral_0^dt exp(A s) ds)`.
pub fn expm_with_integral<const N: usize>(
    a: &SMatrix<f64, N, N>,
    dt: f64,
) -> Result<(SMatrix<f64, N, N>, SMatrix<f64, N, N>), DiscretizeError> {
    if !(dt.is_finite() && dt > 0.0) {
        return Err(DiscretizeError::InvalidPeriod);
    }
    if !all_finite(a) {
        return Err(DiscretizeError::NonFinite);
    }
    // Scale so that ||A h||_1 <= 1/2; the Taylor tail after 20 terms is then
    // below 0.5^21 / 21! ~ 2e-26, far under f64 rounding.
    let norm = norm1(a) * dt;
    let mut squarings = 0u32;
    let mut h = dt;
    while norm / libm::pow(2.0, squarings as f64) > 0.5 && squarings < 200 {
        squarings += 1;
    }
    h /= libm::pow(2.0, squarings as f64);
    let ah = a * h;
    let eye = SMatrix::<f64, N, N>::identity();
    // E = sum (Ah)^k / k!,  F = h * sum (Ah)^k / (k+1)!
    let mut term = eye; // (Ah)^k / k!
    let mut e = eye;
    let mut f_sum = eye; // sum (Ah)^k/(k+1)!, starting with k = 0 term = I
    for k in 1..=20u32 {
        term = term * ah / (k as f64);
        e += term;
        f_sum += term / ((k + 1) as f64);
    }
    let mut f = f_sum * h;
    for _ in 0..squarings {
        f = f + e * f;
        e = e * e;
    }
    if all_finite(&e) && all_finite(&f) {
        Ok((e, f))
    } else {
        Err(DiscretizeError::NonFinite)
    }
}

impl<const N: usize, const M: usize> StateSpace<N, M> {
    /// Exact zero-order-hold discretization at period `dt` seconds.
    pub fn discretize(&self, dt: f64) -> Result<Discrete<N, M>, DiscretizeError> {
        if !all_finite(&self.b) {
            return Err(DiscretizeError::NonFinite);
        }
        let (ad, f) = expm_with_integral(&self.a, dt)?;
        let bd = f * self.b;
        if !all_finite(&bd) {
            return Err(DiscretizeError::NonFinite);
        }
        Ok(Discrete { ad, bd, dt })
    }

    /// `x' = A x + B u`.
    #[inline]
    pub fn derivative(&self, x: &SVector<f64, N>, u: &SVector<f64, M>) -> SVector<f64, N> {
        self.a * x + self.b * u
    }

    /// Eigenvalues of `A` as `(re, im)` pairs, or `None` if the Schur
    /// iteration did not converge.
    pub fn eigenvalues(&self) -> Option<[(f64, f64); N]>
    where
        Const<N>: DimSub<U1>,
        DefaultAllocator:
            Allocator<Const<N>, DimDiff<Const<N>, U1>> + Allocator<DimDiff<Const<N>, U1>>,
    {
        eigenvalues(&self.a)
    }
}

/// Eigenvalues of a square matrix as `(re, im)` pairs sorted by real part
/// then imaginary part, or `None` if the Schur iteration did not converge.
pub fn eigenvalues<const N: usize>(a: &SMatrix<f64, N, N>) -> Option<[(f64, f64); N]>
where
    Const<N>: DimSub<U1>,
    DefaultAllocator: Allocator<Const<N>, DimDiff<Const<N>, U1>> + Allocator<DimDiff<Const<N>, U1>>,
{
    if !all_finite(a) {
        return None;
    }
    let schur = Schur::try_new(*a, 1e-14, 10_000)?;
    let ev = schur.complex_eigenvalues();
    let mut out = [(0.0, 0.0); N];
    for (o, c) in out.iter_mut().zip(ev.iter()) {
        *o = (c.re, c.im);
    }
    out.sort_unstable_by(|p, q| p.0.total_cmp(&q.0).then_with(|| p.1.total_cmp(&q.1)));
    Some(out)
}

impl<const N: usize, const M: usize> Discrete<N, M> {
    /// One step: `Ad x + Bd u`.
    #[inline]
    pub fn step(&self, x: &SVector<f64, N>, u: &SVector<f64, M>) -> SVector<f64, N> {
        self.ad * x + self.bd * u
    }
}

/// One classical fourth-order Runge-Kutta step of `x' = f(x)` over `h`.
/// The plant models use exact ZOH; RK4 serves the nonlinear EPS reference
/// and, with a fine step, as the independent reference in tests.
#[inline]
pub fn rk4_step<const N: usize, F>(x: &SVector<f64, N>, h: f64, mut f: F) -> SVector<f64, N>
where
    F: FnMut(&SVector<f64, N>) -> SVector<f64, N>,
{
    let k1 = f(x);
    let k2 = f(&(x + k1 * (h / 2.0)));
    let k3 = f(&(x + k2 * (h / 2.0)));
    let k4 = f(&(x + k3 * h));
    x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix1, Matrix2, Vector2};

    #[test]
    fn scalar_matches_closed_form() {
        for &a in &[-1000.0, -3.0, -1e-6, 0.0, 2.5] {
            let ss = StateSpace {
                a: Matrix1::new(a),
                b: Matrix1::new(1.0),
            };
            let d = ss.discretize(1e-3).unwrap();
            let e = libm::exp(a * 1e-3);
            // expm1: (e - 1) / a would cancel catastrophically for tiny a
            let f = if a == 0.0 {
                1e-3
            } else {
                libm::expm1(a * 1e-3) / a
            };
            assert!((d.ad[0] - e).abs() <= 1e-15 * e.abs().max(1.0), "a={a}");
            assert!((d.bd[0] - f).abs() <= 1e-14 * f.abs(), "a={a}");
        }
    }

    #[test]
    fn oscillator_matches_rotation() {
        // x'' = -w^2 x: exp(A t) is a rotation with known entries.
        let w = 547.0; // the paper's rack mode, rad/s
        let ss = StateSpace {
            a: Matrix2::new(0.0, 1.0, -w * w, 0.0),
            b: Matrix2::<f64>::identity().column(1).into_owned(),
        };
        let dt = 1e-3;
        let d = ss.discretize(dt).unwrap();
        let (c, s) = (libm::cos(w * dt), libm::sin(w * dt));
        let want = Matrix2::new(c, s / w, -w * s, c);
        assert!((d.ad - want).norm() < 1e-10 * want.norm());
        // Bd = [ (1-c)/w^2, s/w ]
        let bd_want = Vector2::new((1.0 - c) / (w * w), s / w);
        assert!((d.bd - bd_want).norm() < 1e-12);
    }

    #[test]
    fn rejects_bad_period_and_nan() {
        let ss = StateSpace {
            a: Matrix1::new(-1.0),
            b: Matrix1::new(1.0),
        };
        assert_eq!(ss.discretize(0.0), Err(DiscretizeError::InvalidPeriod));
        assert_eq!(ss.discretize(f64::NAN), Err(DiscretizeError::InvalidPeriod));
        let bad = StateSpace {
            a: Matrix1::new(f64::NAN),
            b: Matrix1::new(1.0),
        };
        assert_eq!(bad.discretize(1e-3), Err(DiscretizeError::NonFinite));
    }
}
