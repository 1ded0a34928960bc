//! Front axle: DC motor, pinion torsion spring, rack, tie-rod linkage and the
//! two road wheels lumped about their kingpins (paper eqs. (5)-(12),
//! Table 2), coupled both ways.
//!
//! As implemented (state `[motor angle, motor rate, current, rack position,
//! rack velocity, road-wheel angle, road-wheel rate]`, inputs `[voltage,
//! torque on the road wheels]`):
//!
//! ```text
//! J_m w'   = k i - b_m w - k_s2 (th - y / r_p)
//! L i'     = V - R i - k w
//! M y''    = (k_s2 / r_p)(th - y / r_p) - B_r y' - (2 k_lf / r_L)(y / r_L - d)
//! I_f d''  = 2 k_lf (y / r_L - d) - B_kp d' + tau
//! ```
//!
//! Every spring acts on both bodies it joins (energy-conserving coupling):
//! the pinion spring loads the motor back and the linkage loads the rack
//! back, so the road load reaches the motor current (paper eq. (27)). The
//! paper's (5)-(12) are one-way and use `k_lf` on the wheel but `2 k_lf` on
//! the rack; here the two wheels are one lumped body with the two linkages
//! (`2 k_lf`) in both places. `tau` is the self-aligning torque of the axle
//! (see [`crate::tire`]) plus any external disturbance.

use crate::{motor::DcMotorParams, motor_fields, params::Bound, ParamError, StateSpace};
use nalgebra::{SMatrix, Vector2};

/// Parameters of the front-axle mechanism. Values refer to the motor shaft
/// (motor), the rack (linear) and the kingpin axis (road wheels).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct FrontAxleParams {
    /// The front-axle (road-wheel actuator) DC motor.
    pub motor: DcMotorParams,
    /// Pinion torsion stiffness k_s2 between motor and pinion, Nm/rad.
    pub pinion_stiffness: f64,
    /// Pinion pitch radius r_p, m.
    pub pinion_radius: f64,
    /// Rack lumped mass M_rack, kg.
    pub rack_mass: f64,
    /// Rack viscous damping B_rack, N s/m.
    pub rack_damping: f64,
    /// Tie-rod linkage torsional stiffness k_lf per wheel, about the
    /// kingpin, Nm/rad.
    pub linkage_stiffness: f64,
    /// Steering-arm length r_L (the paper's "offset of king pin axis"):
    /// rack travel per radian of road-wheel angle, m.
    pub steering_arm: f64,
    /// Kingpin viscous damping B_kp of the lumped wheels, Nm s/rad.
    pub kingpin_damping: f64,
    /// Inertia I_f of both road wheels about their kingpins, kg m^2.
    pub wheel_inertia: f64,
}

impl FrontAxleParams {
    /// Plausibility ranges of the mechanism's own fields, in field order
    /// (the motor's are [`DcMotorParams::BOUNDS`]). The lower ends admit
    /// the paper's printed Table 2, which is bench-scale (0.025 Nm/rad of
    /// pinion, 32 g of rack, a 0.36 mm steering arm); the upper ends lie
    /// beyond a heavy vehicle's.
    pub const BOUNDS: [Bound; 8] = [
        // 1e-3 is 25 times under the paper's printed 0.025; a solid steel
        // shaft of 25 mm by 50 mm is about 6e4 Nm/rad, and 1e6 is 16 times
        // that (the passenger preset: 2000).
        Bound::new("front_axle.pinion_stiffness", 1e-3, 1e6),
        // A 1 mm bench gear to 4 times the paper's 25 mm (cars: 5-12 mm).
        Bound::new("front_axle.pinion_radius", 1e-3, 0.1),
        // 1 g (a bench slider; the paper's printed 32 g) to 100 kg, 12
        // times a car's rack and tie rods (8 kg).
        Bound::new("front_axle.rack_mass", 1e-3, 100.0),
        // 0 to 1e5 N s/m: 10 kN, a car's largest rack force, at a fast
        // 0.1 m/s (the presets: 0.015 and 2000).
        Bound::new("front_axle.rack_damping", 0.0, 1e5),
        // 1e-5 is 60 times under the paper's printed 6.2e-4; a tie rod of
        // 1e7 N/m on a 0.15 m arm is 2.3e5 Nm/rad, and 1e6 is 4 times
        // that (the passenger preset: 15000).
        Bound::new("front_axle.linkage_stiffness", 1e-5, 1e6),
        // 0.1 mm (the paper's printed 0.36 mm) to 0.5 m, beyond a truck's
        // arm (cars: 0.1-0.2 m).
        Bound::new("front_axle.steering_arm", 1e-4, 0.5),
        // 0 to 1e4 Nm s/rad: 10 kNm at 1 rad/s, 5 times a heavy vehicle's
        // largest aligning torque (the presets: 6.2e-4 and 30).
        Bound::new("front_axle.kingpin_damping", 0.0, 1e4),
        // 1e-5 (30 times under the paper's printed 3.6e-4) to 100 kg m^2,
        // beyond a truck's front wheels (a car's: 1.2).
        Bound::new("front_axle.wheel_inertia", 1e-5, 100.0),
    ];

    /// The own fields in the order of [`FrontAxleParams::BOUNDS`].
    fn values(&self) -> [f64; 8] {
        [
            self.pinion_stiffness,
            self.pinion_radius,
            self.rack_mass,
            self.rack_damping,
            self.linkage_stiffness,
            self.steering_arm,
            self.kingpin_damping,
            self.wheel_inertia,
        ]
    }

    /// Checks every field against its bound, naming it as
    /// `front_axle.<field>` (the motor's as `front_axle.motor.<field>`).
    pub fn validate(&self) -> Result<(), ParamError> {
        self.motor.validate(&motor_fields!("front_axle.motor"))?;
        for (b, v) in Self::BOUNDS.iter().zip(self.values()) {
            b.check(v)?;
        }
        Ok(())
    }

    /// Continuous model (7 states, inputs `[voltage, road-wheel torque]`).
    pub fn state_space(&self) -> StateSpace<7, 2> {
        let m = &self.motor;
        let (r, l, k, jm, bm) = (
            m.resistance,
            m.inductance,
            m.motor_constant,
            m.inertia,
            m.damping,
        );
        let (ks, rp, mr, br) = (
            self.pinion_stiffness,
            self.pinion_radius,
            self.rack_mass,
            self.rack_damping,
        );
        let (klf2, rl, bkp, jf) = (
            2.0 * self.linkage_stiffness,
            self.steering_arm,
            self.kingpin_damping,
            self.wheel_inertia,
        );
        let mut a = SMatrix::<f64, 7, 7>::zeros();
        // motor angle
        a[(0, 1)] = 1.0;
        // motor rate
        a[(1, 0)] = -ks / jm;
        a[(1, 1)] = -bm / jm;
        a[(1, 2)] = k / jm;
        a[(1, 3)] = ks / (jm * rp);
        // current
        a[(2, 1)] = -k / l;
        a[(2, 2)] = -r / l;
        // rack position
        a[(3, 4)] = 1.0;
        // rack velocity
        a[(4, 0)] = ks / (rp * mr);
        a[(4, 3)] = -(ks / (rp * rp) + klf2 / (rl * rl)) / mr;
        a[(4, 4)] = -br / mr;
        a[(4, 5)] = klf2 / (rl * mr);
        // road-wheel angle
        a[(5, 6)] = 1.0;
        // road-wheel rate
        a[(6, 3)] = klf2 / (rl * jf);
        a[(6, 5)] = -klf2 / jf;
        a[(6, 6)] = -bkp / jf;
        let mut b = SMatrix::<f64, 7, 2>::zeros();
        b[(2, 0)] = 1.0 / l;
        b[(6, 1)] = 1.0 / jf;
        StateSpace { a, b }
    }

    /// Kinematic ratio of road-wheel angle to motor angle with rigid
    /// springs: `r_p / r_L`.
    pub fn kinematic_ratio(&self) -> f64 {
        self.pinion_radius / self.steering_arm
    }

    /// Natural frequency (rad/s) and damping ratio of the rack alone with
    /// the motor and the wheels held, as in the paper's eq. (10).
    pub fn rack_mode(&self) -> (f64, f64) {
        let k = self.pinion_stiffness / (self.pinion_radius * self.pinion_radius)
            + 2.0 * self.linkage_stiffness / (self.steering_arm * self.steering_arm);
        let wn = libm::sqrt(k / self.rack_mass);
        (
            wn,
            self.rack_damping / (2.0 * libm::sqrt(k * self.rack_mass)),
        )
    }

    /// Paper eq. (9)-(12) as printed (one-way, no reaction on the rack):
    /// static gain from motor angle to road-wheel angle, for comparison in
    /// the docs: `(k_s2 / r_p) / (2 k_lf / r_L^2 + k_s2 / r_p^2) / r_L`.
    pub fn paper_static_gain(&self) -> f64 {
        let (ks, rp, rl) = (self.pinion_stiffness, self.pinion_radius, self.steering_arm);
        let y = (ks / rp) / (2.0 * self.linkage_stiffness / (rl * rl) + ks / (rp * rp));
        y / rl
    }
}

/// Input vector helper: `[voltage, road-wheel torque]`.
pub fn inputs(voltage: f64, wheel_torque: f64) -> Vector2<f64> {
    Vector2::new(voltage, wheel_torque)
}
