//! LQR design: Bryson's rule (eqs. (32)-(33)) and the discrete algebraic
//! Riccati equation (DARE), for fixed-size nalgebra matrices.
//!
//! The paper writes the continuous cost (31); the controller runs at a fixed
//! period, so we minimise its discrete counterpart
//! `J = sum x' Q x + u' R u` on the exactly discretized plant and solve
//!
//! ```text
//! X = A' X A - A' X B (R + B' X B)^-1 B' X A + Q,   K = (R + B' X B)^-1 B' X A
//! ```
//!
//! with the structured doubling algorithm (SDA: Chu, Fan, Lin 2005), which
//! converges quadratically. Failure is a value: non-convergence, a singular
//! step, a non-finite result or a closed loop that is not stable (the plant
//! is not stabilizable, or the weights leave an unstable mode unobserved)
//! are [`LqrError`]s.

use core::fmt;
use nalgebra::{allocator::Allocator, Const, DefaultAllocator, DimDiff, DimSub, SMatrix, U1};

/// Why an LQR design failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LqrError {
    /// A weight was not finite and positive (Bryson's maximum values must be
    /// finite and > 0).
    InvalidWeight,
    /// The doubling iteration did not converge within its iteration budget.
    NotConverged,
    /// A matrix to invert was singular.
    Singular,
    /// The solution or gain contained NaN or infinity.
    NonFinite,
    /// The closed loop `A - B K` has a pole on or outside the unit circle:
    /// the plant is not stabilizable with these weights.
    NotStabilizing,
}

impl fmt::Display for LqrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LqrError::InvalidWeight => "Bryson maximum values must be finite and > 0",
            LqrError::NotConverged => "Riccati doubling iteration did not converge",
            LqrError::Singular => "singular matrix in the Riccati iteration",
            LqrError::NonFinite => "Riccati solution is not finite",
            LqrError::NotStabilizing => {
                "closed loop is not stable: plant not stabilizable with these weights"
            }
        })
    }
}

impl core::error::Error for LqrError {}

/// Bryson's rule (32): a diagonal matrix with `1 / max_i^2`. A maximum of
/// `f64::INFINITY` gives a zero weight (the state is not penalized).
pub fn bryson<const N: usize>(max: &[f64; N]) -> Result<SMatrix<f64, N, N>, LqrError> {
    let mut q = SMatrix::<f64, N, N>::zeros();
    for (i, &m) in max.iter().enumerate() {
        if m == f64::INFINITY {
            continue;
        }
        if !(m.is_finite() && m > 0.0) {
            return Err(LqrError::InvalidWeight);
        }
        q[(i, i)] = 1.0 / (m * m);
    }
    Ok(q)
}

/// A solved LQR design.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lqr<const N: usize, const M: usize> {
    /// Riccati solution `X`.
    pub x: SMatrix<f64, N, N>,
    /// Gain `K`; the control is `u = -K x`.
    pub k: SMatrix<f64, M, N>,
    /// Doubling iterations used.
    pub iterations: u32,
}

/// Largest modulus of the eigenvalues of `a`, or `None` if the eigenvalue
/// iteration did not converge.
pub fn spectral_radius<const N: usize>(a: &SMatrix<f64, N, N>) -> Option<f64>
where
    Const<N>: DimSub<U1>,
    DefaultAllocator: Allocator<Const<N>, DimDiff<Const<N>, U1>> + Allocator<DimDiff<Const<N>, U1>>,
{
    let ev = sbw_model::linear::eigenvalues(a)?;
    Some(
        ev.iter()
            .fold(0.0f64, |m, &(re, im)| m.max(libm::sqrt(re * re + im * im))),
    )
}

/// Solves the DARE for `(A, B, Q, R)` by doubling and returns the gain.
pub fn dare<const N: usize, const M: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, M>,
    q: &SMatrix<f64, N, N>,
    r: &SMatrix<f64, M, M>,
) -> Result<Lqr<N, M>, LqrError>
where
    Const<N>: DimSub<U1>,
    DefaultAllocator: Allocator<Const<N>, DimDiff<Const<N>, U1>> + Allocator<DimDiff<Const<N>, U1>>,
{
    let finite = |s: &[f64]| s.iter().all(|v| v.is_finite());
    if !(finite(a.as_slice())
        && finite(b.as_slice())
        && finite(q.as_slice())
        && finite(r.as_slice()))
    {
        return Err(LqrError::NonFinite);
    }
    let r_inv = r.try_inverse().ok_or(LqrError::Singular)?;
    let eye = SMatrix::<f64, N, N>::identity();
    let mut ak = *a;
    let mut gk = b * r_inv * b.transpose();
    let mut hk = *q;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < 100 {
        iterations += 1;
        let w = eye + gk * hk;
        let w_inv = w.try_inverse().ok_or(LqrError::Singular)?;
        let a_next = ak * w_inv * ak;
        let g_next = gk + ak * w_inv * gk * ak.transpose();
        let h_next = hk + ak.transpose() * hk * w_inv * ak;
        let h_next = (h_next + h_next.transpose()) * 0.5;
        if !finite(h_next.as_slice()) {
            return Err(LqrError::NonFinite);
        }
        let change = (h_next - hk).norm();
        let scale = h_next.norm().max(f64::MIN_POSITIVE);
        ak = a_next;
        gk = (g_next + g_next.transpose()) * 0.5;
        hk = h_next;
        if change <= 1e-13 * scale {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(LqrError::NotConverged);
    }
    let x = hk;
    let s = r + b.transpose() * x * b;
    let k = s.try_inverse().ok_or(LqrError::Singular)? * b.transpose() * x * a;
    if !finite(k.as_slice()) {
        return Err(LqrError::NonFinite);
    }
    let rho = spectral_radius(&(a - b * k)).ok_or(LqrError::NotConverged)?;
    if rho.is_nan() || rho >= 1.0 {
        return Err(LqrError::NotStabilizing);
    }
    Ok(Lqr { x, k, iterations })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix1, Matrix2, Vector2};

    #[test]
    fn scalar_closed_form() {
        // x+ = a x + b u: b^2 X^2 + (r - a^2 r - q b^2) X - q r = 0
        for &(a, b, q, r) in &[
            (1.2, 0.5, 1.0, 2.0),
            (0.9, 1.0, 3.0, 0.1),
            (-2.0, 0.3, 1.0, 1.0),
        ] {
            let lqr = dare(
                &Matrix1::new(a),
                &Matrix1::new(b),
                &Matrix1::new(q),
                &Matrix1::new(r),
            )
            .unwrap();
            let bb = r - a * a * r - q * b * b;
            let x = (-bb + (bb * bb + 4.0 * b * b * q * r).sqrt()) / (2.0 * b * b);
            assert!((lqr.x[0] - x).abs() < 1e-10 * x, "{} vs {x}", lqr.x[0]);
            let k = b * x * a / (r + b * b * x);
            assert!((lqr.k[0] - k).abs() < 1e-10 * k.abs());
        }
    }

    #[test]
    fn double_integrator_closed_form() {
        // A = [[1,1],[0,1]], B = [0,1]', Q = diag(1,0), R = 1. The DARE
        // reduces to x2^2 = 1 + x3, x1 = (x2 + x3)/x2 and the quartic
        // s^4 - s^3 - 2 s^2 - s + 1 = 0 for s = x2, which factors as
        // (s^2 + a s + 1)(s^2 + b s + 1), a, b = (-1 -/+ sqrt 17)/2; the
        // positive-definite root is s = (-a + sqrt(a^2 - 4))/2.
        let lqr = dare(
            &Matrix2::new(1.0, 1.0, 0.0, 1.0),
            &Vector2::new(0.0, 1.0),
            &Matrix2::new(1.0, 0.0, 0.0, 0.0),
            &Matrix1::new(1.0),
        )
        .unwrap();
        let a = (-1.0 - 17f64.sqrt()) / 2.0;
        let s = (-a + (a * a - 4.0).sqrt()) / 2.0;
        let x3 = s * s - 1.0;
        let x1 = (s + x3) / s;
        let want = Matrix2::new(x1, s, s, x3);
        assert!(
            (lqr.x - want).norm() < 1e-10 * want.norm(),
            "{} vs {want}",
            lqr.x
        );
    }

    #[test]
    fn agrees_with_riccati_difference_iteration() {
        // Second, independent method: iterate X <- A'XA - A'XB(R+B'XB)^-1 B'XA + Q
        // from X = Q until it stops changing.
        let a = Matrix2::new(1.0, 0.01, -0.5, 0.98);
        let b = Vector2::new(0.0, 0.01);
        let q = Matrix2::new(10.0, 0.0, 0.0, 0.1);
        let r = Matrix1::new(0.01);
        let lqr = dare(&a, &b, &q, &r).unwrap();
        let mut x = q;
        for _ in 0..200_000 {
            let s = r + b.transpose() * x * b;
            let next = a.transpose() * x * a
                - a.transpose() * x * b * s.try_inverse().unwrap() * b.transpose() * x * a
                + q;
            if (next - x).norm() < 1e-14 * next.norm() {
                x = next;
                break;
            }
            x = next;
        }
        assert!((lqr.x - x).norm() < 1e-8 * x.norm());
    }

    #[test]
    fn unstabilizable_plant_is_an_error() {
        // an unstable mode the input cannot reach
        let a = Matrix2::new(1.5, 0.0, 0.0, 0.5);
        let b = Vector2::new(0.0, 1.0);
        let q = Matrix2::identity();
        let r = Matrix1::new(1.0);
        assert!(matches!(
            dare(&a, &b, &q, &r),
            Err(LqrError::NotConverged | LqrError::NotStabilizing | LqrError::NonFinite)
        ));
        assert_eq!(bryson(&[1.0, f64::NAN]), Err(LqrError::InvalidWeight));
        assert_eq!(bryson(&[0.0, 1.0]), Err(LqrError::InvalidWeight));
    }
}
