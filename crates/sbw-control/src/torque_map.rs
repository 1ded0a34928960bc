//! The torque map of eqs. (25)-(26) (after Oh et al., the paper's ref. [9]).
//!
//! ```text
//! tau_1(V)     = k_beta V^2 (V/3 - V_max/2) + T_in      (25), V in km/h, clamped to [0, V_max]
//! tau_2(delta) = k_alpha sqrt(|delta|) sgn(delta)       (26), delta in rad
//! tau_map      = tau_1(V) tau_2(delta)
//! ```
//!
//! The paper gives no values and no rule for combining the two. The
//! combination is a product: `tau_2` carries the angle and its sign (so the
//! map is zero and odd about the centre), `tau_1` is a dimensionless
//! speed-dependent gain. `V^2 (V/3 - V_max/2)` falls monotonically on
//! `[0, V_max]` from 0 to `-V_max^3/6`, so `k_beta < 0` makes `tau_1` rise
//! from `T_in` at standstill to `T_in - k_beta V_max^3/6` at `V_max`, with
//! zero slope at both ends: more torque at higher speed (Fig. 6).

use sbw_model::ParamError;

/// Torque-map parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct TorqueMapParams {
    /// k_beta, 1/(km/h)^3 (negative: torque rises with speed).
    pub k_beta: f64,
    /// T_in, the speed gain at standstill (dimensionless).
    pub t_in: f64,
    /// V_max, km/h (the paper's 120).
    pub v_max_kmh: f64,
    /// k_alpha, Nm/sqrt(rad).
    pub k_alpha: f64,
}

impl Default for TorqueMapParams {
    /// Gain 0.3 at standstill rising to 1.0 at 120 km/h; 2 Nm at 1 rad.
    fn default() -> Self {
        let v_max = 120.0;
        let t_in = 0.3;
        TorqueMapParams {
            k_beta: -(1.0 - t_in) * 6.0 / (v_max * v_max * v_max),
            t_in,
            v_max_kmh: v_max,
            k_alpha: 2.0,
        }
    }
}

impl TorqueMapParams {
    /// Checks every field, naming it as `torque_map.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        ParamError::range("torque_map.k_beta", self.k_beta, -1.0, 1.0)?;
        ParamError::range("torque_map.t_in", self.t_in, 0.0, 10.0)?;
        ParamError::range("torque_map.v_max_kmh", self.v_max_kmh, 10.0, 300.0)?;
        ParamError::range("torque_map.k_alpha", self.k_alpha, 0.0, 50.0)?;
        let top = self.speed_gain(self.v_max_kmh);
        ParamError::range("torque_map speed gain at v_max", top, 0.0, 10.0)?;
        Ok(())
    }

    /// `tau_1`, eq. (25), speed in km/h (clamped to `[0, V_max]`).
    #[inline]
    pub fn speed_gain(&self, v_kmh: f64) -> f64 {
        let x = v_kmh.clamp(0.0, self.v_max_kmh);
        self.k_beta * x * x * (x / 3.0 - self.v_max_kmh / 2.0) + self.t_in
    }

    /// `tau_2`, eq. (26), Nm.
    #[inline]
    pub fn angle_torque(&self, delta_sw: f64) -> f64 {
        libm::copysign(self.k_alpha * libm::sqrt(libm::fabs(delta_sw)), delta_sw)
    }

    /// `tau_map = tau_1 tau_2`, Nm (reaction sense: positive resists a
    /// positive steer).
    #[inline]
    pub fn torque(&self, v_kmh: f64, delta_sw: f64) -> f64 {
        self.speed_gain(v_kmh) * self.angle_torque(delta_sw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn more_torque_at_higher_speed_and_odd_in_angle() {
        let m = TorqueMapParams::default();
        m.validate().unwrap();
        assert!((m.speed_gain(0.0) - 0.3).abs() < 1e-12);
        assert!((m.speed_gain(120.0) - 1.0).abs() < 1e-12);
        let mut prev = m.torque(0.0, 0.5);
        for v in 1..=120 {
            let t = m.torque(v as f64, 0.5);
            assert!(t > prev, "{v}");
            prev = t;
        }
        assert_eq!(m.torque(80.0, 0.0), 0.0);
        assert_eq!(m.torque(80.0, -0.3), -m.torque(80.0, 0.3));
    }
}
