//! The steering-wheel torque loop: LQR on the steering-wheel motor's
//! electrical dynamics, so that the motor delivers the commanded torque.
//!
//! The paper feeds a torque as a voltage (`u_sm = tau_total = V_s1`, eq.
//! (4)). Here units are consistent: the commanded motor torque becomes a
//! current reference `i_ref = tau / k`, and the loop computes the voltage
//!
//! ```text
//! V = R i_ref + k w  -  K_i (i - i_ref)  +  K_z z,     z+ = z + dt (i_ref - i)
//! ```
//!
//! with feed-forward of the resistive drop and the back-EMF (`w` from the
//! filtered differentiator), and `[K_i, K_z]` from a discrete LQR on the
//! exactly discretized electrical model `L i' = V - R i - k w` augmented
//! with the integral of the current error (zero steady-state error). Bryson
//! weights: the band's maximum torque error (as a current, divided by `k`),
//! the integral of it over `integral_time`, and the supply voltage. The
//! integrator does not wind up: it holds while the voltage saturates in the
//! direction it would push.
//!
//! When a motor drive closes its own current loop (an ODrive in torque
//! mode), this loop is bypassed and the torque is sent as is: the
//! feedback-torque law upstream is the same for both.

use crate::lqr::{bryson, dare, LqrError};
use nalgebra::{Matrix1, Matrix2, Vector2};
use sbw_model::motor::DcMotorParams;

/// A designed torque-loop gain pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueLoopGains {
    /// Gain on the current error, V/A.
    pub k_i: f64,
    /// Gain on the integral of the current error, V/(A s).
    pub k_z: f64,
    /// Discrete design model `Ad` (for reports).
    pub ad: Matrix2<f64>,
    /// Discrete design model `Bd` (for reports).
    pub bd: Vector2<f64>,
    /// Bryson `Q`.
    pub q: Matrix2<f64>,
    /// Bryson `R`.
    pub r: Matrix1<f64>,
}

/// Designs the loop for motor `m` at period `dt` with Bryson maximum torque
/// error `max_torque_error` (Nm) and integral horizon `integral_time` (s).
pub fn design(
    m: &DcMotorParams,
    dt: f64,
    max_torque_error: f64,
    integral_time: f64,
) -> Result<TorqueLoopGains, LqrError> {
    let a = libm::exp(-m.resistance * dt / m.inductance);
    let b = (1.0 - a) / m.resistance;
    // state [e = i - i_ref, z]; i_ref held: e+ = a e + b (V - V_ff), z+ = z - dt e
    let ad = Matrix2::new(a, 0.0, -dt, 1.0);
    let bd = Vector2::new(b, 0.0);
    let max_i = max_torque_error / m.motor_constant;
    let q = bryson(&[max_i, max_i * integral_time])?;
    let r = bryson(&[m.voltage_limit])?;
    let lqr = dare(&ad, &bd, &q, &r)?;
    Ok(TorqueLoopGains {
        k_i: lqr.k[(0, 0)],
        k_z: -lqr.k[(0, 1)],
        ad,
        bd,
        q,
        r,
    })
}

/// Torque-loop state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TorqueLoop {
    z: f64,
}

impl TorqueLoop {
    /// One tick: the voltage for torque `tau` (Nm on the wheel), measured
    /// current `i` (A) and rate `w` (rad/s), with gains `g` and the supply
    /// limit. Returns `(voltage, saturated)`.
    #[inline]
    pub fn step(
        &mut self,
        g: &TorqueLoopGains,
        m: &DcMotorParams,
        dt: f64,
        tau: f64,
        i: f64,
        w: f64,
    ) -> (f64, bool) {
        let i_ref = tau / m.motor_constant;
        let e = i - i_ref;
        let v_ff = m.resistance * i_ref + m.motor_constant * w;
        let v = v_ff - g.k_i * e + g.k_z * self.z;
        let lim = m.voltage_limit;
        let sat = v.abs() > lim;
        let v_out = v.clamp(-lim, lim);
        // integrate unless saturated and the integral would push further out
        // (integrating dz changes v by k_z dz)
        let dz = -dt * e;
        if !(sat && g.k_z * dz * v > 0.0) {
            self.z += dz;
        }
        (v_out, sat)
    }

    /// Clears the integrator.
    pub fn reset(&mut self) {
        self.z = 0.0;
    }
}
