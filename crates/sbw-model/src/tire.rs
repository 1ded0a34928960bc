//! Front-tire slip and the self-aligning torque, paper eqs. (14), (15) and
//! (23).
//!
//! As implemented, with the paper's slip-angle convention
//! `alpha_f = beta + l_f r / V - delta_f` (15) and lateral force
//! `F_yf = -C_f alpha_f` (14), the aligning torque about the kingpins is the
//! lateral force acting at the total trail behind the steering axis:
//!
//! ```text
//! tau_a = -(t_p + t_m) F_yf mu = C_f (t_p + t_m) alpha_f mu
//! ```
//!
//! It opposes the steer (restoring). The paper's (23) prints a leading minus
//! sign that, with its own (15), makes the torque push the wheels further
//! out; `docs/model.md` explains the correction. The factor `mu` is the
//! paper's, a simplification (in the linear range cornering stiffness
//! hardly depends on friction); it is kept because its Table 5 rests on it.

use crate::{params::Bound, ParamError};

/// Tire and kingpin geometry for the aligning torque. The paper gives none;
/// the presets use typical passenger-car values (see `docs/model.md`).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct TireParams {
    /// Pneumatic trail t_p at small slip, m.
    pub pneumatic_trail: f64,
    /// Mechanical (caster) trail t_m, m.
    pub mechanical_trail: f64,
}

impl TireParams {
    /// Plausibility ranges, in field order (the presets: 35 mm and 20 mm).
    pub const BOUNDS: [Bound; 2] = [
        // 0 (a fully slid tire) to 0.2 m, 4 times a car tire's 20-50 mm at
        // small slip.
        Bound::new("tire.pneumatic_trail", 0.0, 0.2),
        // -50 mm (a little negative caster) to 0.2 m, beyond the largest
        // caster trail of a truck's axle.
        Bound::new("tire.mechanical_trail", -0.05, 0.2),
    ];

    /// Checks every field against [`TireParams::BOUNDS`], naming it as
    /// `tire.<field>`, and that the total trail is positive.
    pub fn validate(&self) -> Result<(), ParamError> {
        Self::BOUNDS[0].check(self.pneumatic_trail)?;
        Self::BOUNDS[1].check(self.mechanical_trail)?;
        ParamError::positive(
            "tire.pneumatic_trail + tire.mechanical_trail",
            self.total_trail(),
        )?;
        Ok(())
    }

    /// Total trail `t_p + t_m`, m.
    pub fn total_trail(&self) -> f64 {
        self.pneumatic_trail + self.mechanical_trail
    }
}

/// Front slip angle, eq. (15): `beta + l_f r / V - delta_f`, rad.
#[inline]
pub fn front_slip_angle(beta: f64, yaw_rate: f64, l_f: f64, speed: f64, delta_f: f64) -> f64 {
    beta + l_f * yaw_rate / speed - delta_f
}

/// Rear slip angle, physically `beta - l_r r / V` (the paper's (15) prints a
/// `+`), rad.
#[inline]
pub fn rear_slip_angle(beta: f64, yaw_rate: f64, l_r: f64, speed: f64) -> f64 {
    beta - l_r * yaw_rate / speed
}

/// Self-aligning torque of the front axle, Nm (restoring sign, see the
/// module doc).
#[inline]
pub fn aligning_torque(c_f: f64, trail: f64, mu: f64, alpha_f: f64) -> f64 {
    c_f * trail * alpha_f * mu
}
