//! Linear single-track (bicycle) vehicle, paper eqs. (13)-(17), Table 3,
//! with the parameter estimation of eqs. (18)-(22).
//!
//! As implemented (state `[r, beta]` as in (16), input `delta_f`), from
//! `m V (beta' + r) = F_yf + F_yr`, `I r' = l_f F_yf - l_r F_yr`,
//! `F_y = -C alpha` and the slip angles of [`crate::tire`]:
//!
//! ```text
//! r'    = -(l_f^2 C_f + l_r^2 C_r)/(I V) r + (l_r C_r - l_f C_f)/I beta + l_f C_f/I delta_f
//! beta' = (-1 + (l_r C_r - l_f C_f)/(m V^2)) r - (C_f + C_r)/(m V) beta + C_f/(m V) delta_f
//! ```
//!
//! The paper's (13) has `+` on the yaw damping term (destabilizing), squares
//! the lever arms in the `beta` term, and writes `1 +` where `-1 +` belongs;
//! its (17) flips the sign of the `beta` term. See `docs/model.md`.

use crate::{params::Bound, ParamError, StateSpace, GRAVITY};
use nalgebra::{Matrix2, Vector2};

/// Single-track vehicle parameters (Table 3).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct VehicleParams {
    /// Vehicle mass m, kg.
    pub mass: f64,
    /// Yaw inertia I_s about the centre of gravity, kg m^2.
    pub yaw_inertia: f64,
    /// Distance l_f from the centre of gravity to the front axle, m.
    pub l_f: f64,
    /// Distance l_r from the centre of gravity to the rear axle, m.
    pub l_r: f64,
    /// Front axle cornering stiffness C_f, N/rad.
    pub c_f: f64,
    /// Rear axle cornering stiffness C_r, N/rad.
    pub c_r: f64,
}

/// Lowest speed at which the single-track model is used, m/s (it is
/// singular at standstill).
pub const MIN_SPEED: f64 = 0.5;
/// Highest speed accepted by the model, m/s (250 km/h).
pub const MAX_SPEED: f64 = 250.0 / 3.6;

impl VehicleParams {
    /// Plausibility ranges, in field order: from a go-kart with its
    /// driver to a heavy truck (the presets: a 1535 kg car).
    pub const BOUNDS: [Bound; 6] = [
        // 100 kg (a kart and driver) to 50 t (a 44 t truck with margin).
        Bound::new("vehicle.mass", 100.0, 5e4),
        // 10 kg m^2 (a kart: about 30) to 1e6 (a truck: 1e5-5e5; the
        // presets: 2149).
        Bound::new("vehicle.yaw_inertia", 10.0, 1e6),
        // 0.1 m (a kart's half wheelbase is 0.5 m) to 10 m (a bus's whole
        // wheelbase is 6-7 m); the presets: 1.0 and 1.4.
        Bound::new("vehicle.l_f", 0.1, 10.0),
        Bound::new("vehicle.l_r", 0.1, 10.0),
        // 1e3 N/rad (a kart axle: about 5e3) to 5e6 N/rad (a truck's twin-
        // tire axle: about 1e6); the presets: 35-90 kN/rad.
        Bound::new("vehicle.c_f", 1e3, 5e6),
        Bound::new("vehicle.c_r", 1e3, 5e6),
    ];

    /// Checks every field against [`VehicleParams::BOUNDS`], naming it as
    /// `vehicle.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        let v = [
            self.mass,
            self.yaw_inertia,
            self.l_f,
            self.l_r,
            self.c_f,
            self.c_r,
        ];
        for (b, v) in Self::BOUNDS.iter().zip(v) {
            b.check(v)?;
        }
        Ok(())
    }

    /// Wheelbase `l = l_f + l_r`, eq. (20), m.
    pub fn wheelbase(&self) -> f64 {
        self.l_f + self.l_r
    }

    /// Continuous model at speed `v` (m/s); state `[r, beta]`, input
    /// `delta_f`.
    pub fn state_space(&self, v: f64) -> StateSpace<2, 1> {
        let VehicleParams {
            mass: m,
            yaw_inertia: i,
            l_f,
            l_r,
            c_f,
            c_r,
        } = *self;
        let d = l_r * c_r - l_f * c_f;
        StateSpace {
            a: Matrix2::new(
                -(l_f * l_f * c_f + l_r * l_r * c_r) / (i * v),
                d / i,
                -1.0 + d / (m * v * v),
                -(c_f + c_r) / (m * v),
            ),
            b: Vector2::new(l_f * c_f / i, c_f / (m * v)),
        }
    }

    /// Understeer gradient `K = m (l_r C_r - l_f C_f) / (l C_f C_r)`,
    /// rad/(m/s^2). Positive: understeer; negative: oversteer.
    pub fn understeer_gradient(&self) -> f64 {
        self.mass * (self.l_r * self.c_r - self.l_f * self.c_f)
            / (self.wheelbase() * self.c_f * self.c_r)
    }

    /// For an understeering car the characteristic speed `sqrt(l / K)` (peak
    /// yaw-rate gain); for an oversteering one the critical speed
    /// `sqrt(-l / K)` (unstable above); m/s. `None` for neutral steer.
    pub fn characteristic_speed(&self) -> Option<f64> {
        let k = self.understeer_gradient();
        if k == 0.0 {
            None
        } else {
            Some(libm::sqrt(self.wheelbase() / libm::fabs(k)))
        }
    }

    /// Steady-state yaw-rate gain `r / delta_f = V / (l + K V^2)`, 1/s.
    pub fn yaw_rate_gain(&self, v: f64) -> f64 {
        v / (self.wheelbase() + self.understeer_gradient() * v * v)
    }

    /// Steady-state sideslip gain `beta / delta_f`, from the closed form
    /// `(l_r - m l_f V^2 / (l C_r)) / (l + K V^2)`.
    pub fn sideslip_gain(&self, v: f64) -> f64 {
        let l = self.wheelbase();
        (self.l_r - self.mass * self.l_f * v * v / (l * self.c_r))
            / (l + self.understeer_gradient() * v * v)
    }

    /// Lateral acceleration of the present state and input,
    /// `a_y = V (beta' + r)`, m/s^2.
    pub fn lateral_acceleration(&self, v: f64, yaw_rate: f64, beta: f64, delta_f: f64) -> f64 {
        let ss = self.state_space(v);
        let beta_dot = ss.a[(1, 0)] * yaw_rate + ss.a[(1, 1)] * beta + ss.b[1] * delta_f;
        v * (beta_dot + yaw_rate)
    }
}

/// Eq. (19)-(21) helpers: the static axle loads of a car with its centre of
/// gravity at `l_f` behind the front axle, as masses `(m_f, m_r)`, kg
/// (moment balance; the paper's (18) is `m = m_f + m_r`).
pub fn axle_masses(mass: f64, l_f: f64, l_r: f64) -> (f64, f64) {
    let l = l_f + l_r;
    (mass * l_r / l, mass * l_f / l)
}

/// Eq. (21): yaw inertia of two point masses at the axles,
/// `I = m_f l_f^2 + m_r l_r^2`, kg m^2 (equals `m l_f l_r` for static
/// axle loads).
pub fn two_mass_yaw_inertia(m_f: f64, m_r: f64, l_f: f64, l_r: f64) -> f64 {
    m_f * l_f * l_f + m_r * l_r * l_r
}

/// Eq. (22): axle cornering stiffness from the axle load, with the paper's
/// 0.165 per degree of slip; returned in N/rad (the paper's value is per
/// degree, so this multiplies by 180/pi).
pub fn cornering_stiffness_from_load(axle_mass: f64) -> f64 {
    axle_mass * GRAVITY * 0.165 * (180.0 / core::f64::consts::PI)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn printed() -> VehicleParams {
        VehicleParams {
            mass: 1535.0,
            yaw_inertia: 2149.0,
            l_f: 1.4,
            l_r: 1.0,
            c_f: 40000.0,
            c_r: 35000.0,
        }
    }

    #[test]
    fn issue_figures_for_table3() {
        let p = printed();
        assert!((p.understeer_gradient() - (-0.0096)).abs() < 0.00005);
        let vc = p.characteristic_speed().unwrap() * 3.6;
        assert!((vc - 57.0).abs() < 0.5, "critical speed {vc}");
        let s = VehicleParams {
            l_f: 1.0,
            l_r: 1.4,
            ..p
        };
        let vch = s.characteristic_speed().unwrap() * 3.6;
        assert!((vch - 87.0).abs() < 0.5, "characteristic speed {vch}");
        // I = m l_f l_r either way, and (21) with static loads gives it.
        let (mf, mr) = axle_masses(1535.0, 1.4, 1.0);
        assert!((two_mass_yaw_inertia(mf, mr, 1.4, 1.0) - 2149.0).abs() < 0.5);
    }
}
