//! Tyre slip, lateral force, the self-aligning torque and the kingpin
//! jacking torque: paper eqs. (14), (15) and (23), and a nonlinear brush
//! tyre, a relaxation length and kingpin geometry beyond the paper.
//!
//! Owns the tyre's closed forms and their parameters; it keeps no state
//! (the relaxation states live in the steppers, [`crate::plant`] and
//! [`crate::eps`]). Nothing here allocates, panics or reads a clock.
//!
//! # Slip angles
//!
//! The paper's convention: `alpha_f = beta + l_f r / V - delta_f` (15),
//! `alpha_r = beta - l_r r / V` (the paper's (15) prints a `+`).
//!
//! # Linear tyre (`model = "linear"`, the paper's)
//!
//! `F_y = -C alpha` per axle (14). The aligning torque about the kingpins is
//! the lateral force acting at the total trail behind the steering axis:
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
//!
//! # Brush tyre (`model = "brush"`)
//!
//! The brush model with a parabolic contact pressure and one friction
//! coefficient for sticking and sliding (Fiala 1954; Pacejka, *Tire and
//! Vehicle Dynamics*, 3rd ed., ch. 3.2, "the brush model", pure side slip).
//! Per axle, with cornering stiffness `C` (the preset's `c_f`, `c_r`), the
//! static axle load `F_z` (`m g l_r / l` front, `m g l_f / l` rear) and the
//! contact half-length `a = 3 t_p0` (the pneumatic trail at small slip is
//! `a / 3` for a parabolic pressure), with
//!
//! ```text
//! theta = C / (3 mu F_z),   lambda = theta |alpha|   (lambda = 1: full sliding, alpha_sl = 3 mu F_z / C)
//! F_y   = -sgn(alpha) mu F_z (1 - (1 - lambda)^3)          lambda < 1
//!       = -sgn(alpha) mu F_z                                lambda >= 1
//! M_zp  =  sgn(alpha) mu F_z a lambda (1 - lambda)^3       lambda < 1,   0 beyond
//! t_p   =  M_zp / |F_y| = (a / 3) (1 - lambda)^3 / (1 - lambda + lambda^2 / 3)
//! ```
//!
//! (Pacejka's (3.19)-(3.22) in terms of `theta sigma_y`; we use the slip
//! angle for `sigma_y = tan alpha`, as the single-track model does, which
//! changes the force by less than 1 % below 10 deg of slip.) The force
//! expands as `-C alpha + C^2 alpha |alpha| / (3 mu F_z) - ...`: its
//! small-slip slope is `C` whatever `mu`, and `M_zp -> C t_p0 alpha`,
//! independent of `mu`; `mu` enters only the force limit. The pneumatic
//! moment peaks at `lambda = 1/4` (`alpha = 3 mu F_z / (4 C)`) at
//! `(81/256) mu F_z t_p0` and is zero at full sliding, where the pneumatic
//! trail has collapsed to zero. The mechanical (caster) trail `t_m` acts on
//! the whole lateral force, so the front axle's aligning torque is
//!
//! ```text
//! tau_a = M_zp(alpha_f) - t_m F_yf(alpha_f)
//! ```
//!
//! (for the linear tyre without `mu`, this is `C_f (t_p + t_m) alpha_f`).
//!
//! # Relaxation length (`relaxation_length`, sigma)
//!
//! The tyre's slip lags the kinematic slip with the first-order law
//! `(sigma / V) alpha' = alpha_kin - alpha` (Pacejka ch. 7, the
//! single-contact-point model); the forces use the lagged slip. `sigma = 0`
//! removes the lag. The steppers integrate it exactly.
//!
//! # Kingpin jacking torque
//!
//! The kingpin's inclination `lambda_k` and caster `nu` with the kingpin
//! axis meeting the ground at the lateral offset `d` lift the car as the
//! wheels steer (Gillespie, *Fundamentals of Vehicle Dynamics*, 1992, ch. 8,
//! "steering system", eq. (8-3)); the torque about the kingpins, both wheels:
//!
//! ```text
//! M_V = -(F_zl + F_zr) d sin(lambda_k) sin(delta) + (F_zl - F_zr) d sin(nu) cos(delta)
//! ```
//!
//! with `F_zl + F_zr` the static front load and, when `cg_height` and
//! `front_track` are given, the front axle's lateral load transfer by its
//! share of the static load, `F_zl - F_zr = -2 m_f a_y h / t_f` (a_y to the
//! left loads the right wheel); zero otherwise. Both terms restore: the
//! first for any steer, the second in a turn. With all three geometry
//! fields 0 (their default) there is no jacking torque.

use crate::{params::Bound, vehicle::VehicleParams, ParamError, GRAVITY};

/// Which tyre the plant and the EPS reference use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "lowercase")
)]
pub enum TireModel {
    /// The paper's linear tyre with its `mu`-scaled aligning torque (the
    /// default, so presets that do not say keep their results).
    #[default]
    Linear,
    /// The brush (Fiala) tyre with a parabolic contact pressure.
    Brush,
}

/// Tyre and kingpin geometry. The paper gives none; the presets use typical
/// passenger-car values (see `docs/model.md`). Every field added after the
/// paper has a default that reproduces the paper's linear tyre exactly.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct TireParams {
    /// Tyre model, `"linear"` (default) or `"brush"`.
    #[cfg_attr(feature = "serde", serde(default))]
    pub model: TireModel,
    /// Pneumatic trail t_p at small slip, m.
    pub pneumatic_trail: f64,
    /// Mechanical (caster) trail t_m, m.
    pub mechanical_trail: f64,
    /// Relaxation length sigma, m (0: none, the default).
    #[cfg_attr(feature = "serde", serde(default))]
    pub relaxation_length: f64,
    /// Kingpin inclination lambda_k, deg (0: none, the default).
    #[cfg_attr(feature = "serde", serde(default))]
    pub kingpin_inclination_deg: f64,
    /// Caster angle nu, deg (0: none, the default). Only the jacking torque
    /// uses it; the caster's trail is `mechanical_trail`.
    #[cfg_attr(feature = "serde", serde(default))]
    pub caster_angle_deg: f64,
    /// Lateral offset d of the kingpin axis from the wheel centre at the
    /// ground (scrub radius, positive outboard of the axis), m (0: default).
    #[cfg_attr(feature = "serde", serde(default))]
    pub kingpin_offset: f64,
    /// Height h of the centre of gravity for the front lateral load
    /// transfer of the caster jacking term, m (0: no load transfer, the
    /// default).
    #[cfg_attr(feature = "serde", serde(default))]
    pub cg_height: f64,
    /// Front track width t_f for the same term, m (0: no load transfer, the
    /// default; at least 0.5 m when `cg_height` is not 0).
    #[cfg_attr(feature = "serde", serde(default))]
    pub front_track: f64,
}

impl TireParams {
    /// The paper's linear tyre with the given trails and no relaxation or
    /// kingpin geometry.
    pub const fn linear(pneumatic_trail: f64, mechanical_trail: f64) -> Self {
        TireParams {
            model: TireModel::Linear,
            pneumatic_trail,
            mechanical_trail,
            relaxation_length: 0.0,
            kingpin_inclination_deg: 0.0,
            caster_angle_deg: 0.0,
            kingpin_offset: 0.0,
            cg_height: 0.0,
            front_track: 0.0,
        }
    }

    /// Plausibility ranges, in field order (the presets: 35 mm and 20 mm of
    /// trail; `passenger-feel`: 0.4 m, 13 deg, 4 deg, 30 mm, 0.55 m, 1.55 m).
    pub const BOUNDS: [Bound; 8] = [
        // 0 (a fully slid tire) to 0.2 m, 4 times a car tire's 20-50 mm at
        // small slip.
        Bound::new("tire.pneumatic_trail", 0.0, 0.2),
        // -50 mm (a little negative caster) to 0.2 m, beyond the largest
        // caster trail of a truck's axle.
        Bound::new("tire.mechanical_trail", -0.05, 0.2),
        // 0 (no lag) to 2 m: a car tyre's 0.3-0.5 m (about its radius), a
        // truck tyre's about 1 m, with margin.
        Bound::new("tire.relaxation_length", 0.0, 2.0),
        // 0 to 25 deg: cars have 8-16 deg, trucks 5-10 deg.
        Bound::new("tire.kingpin_inclination_deg", 0.0, 25.0),
        // -5 deg (a little negative caster) to 15 deg: cars 2-8 deg, some
        // sports cars and trucks up to 10.
        Bound::new("tire.caster_angle_deg", -5.0, 15.0),
        // -0.1 m to 0.15 m: front-drive cars' negative scrub radius of
        // -10 to -20 mm to older cars' +60-70 mm, with margin.
        Bound::new("tire.kingpin_offset", -0.1, 0.15),
        // 0 (no load transfer) to 3 m, above a loaded truck's 2 m (cars
        // 0.5-0.6 m).
        Bound::new("tire.cg_height", 0.0, 3.0),
        // 0 (no load transfer) to 3 m, above a truck's 2.1 m (cars 1.4-1.7).
        Bound::new("tire.front_track", 0.0, 3.0),
    ];

    /// Checks every field against [`TireParams::BOUNDS`], naming it as
    /// `tire.<field>`, that the total trail is positive, and that a load
    /// transfer has a track to act over.
    pub fn validate(&self) -> Result<(), ParamError> {
        let v = [
            self.pneumatic_trail,
            self.mechanical_trail,
            self.relaxation_length,
            self.kingpin_inclination_deg,
            self.caster_angle_deg,
            self.kingpin_offset,
            self.cg_height,
            self.front_track,
        ];
        for (b, v) in Self::BOUNDS.iter().zip(v) {
            b.check(v)?;
        }
        ParamError::positive(
            "tire.pneumatic_trail + tire.mechanical_trail",
            self.total_trail(),
        )?;
        if self.cg_height > 0.0 {
            ParamError::range("tire.front_track", self.front_track, 0.5, 3.0)?;
        }
        Ok(())
    }

    /// Total trail `t_p + t_m`, m.
    pub fn total_trail(&self) -> f64 {
        self.pneumatic_trail + self.mechanical_trail
    }

    /// True when the tyre forces are not the paper's linear ones: the brush
    /// tyre, or a jacking torque (the relaxation length aside).
    pub fn has_nonlinear_forces(&self) -> bool {
        self.model != TireModel::Linear || self.kingpin_offset != 0.0
    }

    /// True when these parameters are exactly the paper's linear tyre (no
    /// relaxation, no jacking torque): the steppers then run the paper's
    /// linear model bit for bit.
    pub fn is_paper_linear(&self) -> bool {
        !self.has_nonlinear_forces() && self.relaxation_length == 0.0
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

/// Self-aligning torque of the front axle, linear tyre, Nm (restoring sign,
/// see the module doc).
#[inline]
pub fn aligning_torque(c_f: f64, trail: f64, mu: f64, alpha_f: f64) -> f64 {
    c_f * trail * alpha_f * mu
}

/// Brush tyre lateral force of one axle, N: cornering stiffness `c`
/// (N/rad), friction limit `mu_fz = mu F_z` (N), slip `alpha` (rad).
#[inline]
pub fn brush_lateral_force(c: f64, mu_fz: f64, alpha: f64) -> f64 {
    let lambda = c * libm::fabs(alpha) / (3.0 * mu_fz);
    let mag = if lambda < 1.0 {
        let s = 1.0 - lambda;
        mu_fz * (1.0 - s * s * s)
    } else {
        mu_fz
    };
    if alpha < 0.0 {
        mag
    } else {
        -mag
    }
}

/// Brush tyre pneumatic aligning moment `M_zp` (without the caster trail),
/// Nm, restoring sign: `c`, `mu_fz` as [`brush_lateral_force`], `t_p0` the
/// pneumatic trail at small slip (m).
#[inline]
pub fn brush_pneumatic_moment(c: f64, mu_fz: f64, t_p0: f64, alpha: f64) -> f64 {
    let lambda = c * libm::fabs(alpha) / (3.0 * mu_fz);
    if lambda >= 1.0 {
        return 0.0;
    }
    let s = 1.0 - lambda;
    let mag = mu_fz * 3.0 * t_p0 * lambda * s * s * s;
    if alpha < 0.0 {
        -mag
    } else {
        mag
    }
}

/// Brush tyre pneumatic trail at slip `alpha`, m: `t_p0` at zero slip,
/// falling to 0 at full sliding.
#[inline]
pub fn brush_pneumatic_trail(c: f64, mu_fz: f64, t_p0: f64, alpha: f64) -> f64 {
    let lambda = c * libm::fabs(alpha) / (3.0 * mu_fz);
    if lambda >= 1.0 {
        return 0.0;
    }
    let s = 1.0 - lambda;
    t_p0 * s * s * s / (1.0 - lambda + lambda * lambda / 3.0)
}

/// Static axle loads `(F_zf, F_zr)` of a vehicle, N (moment balance about
/// the centre of gravity, [`crate::vehicle::axle_masses`] times g).
pub fn static_axle_loads(vehicle: &VehicleParams) -> (f64, f64) {
    let (m_f, m_r) = crate::vehicle::axle_masses(vehicle.mass, vehicle.l_f, vehicle.l_r);
    (m_f * GRAVITY, m_r * GRAVITY)
}

/// The exact discrete relaxation lag `(sigma / V) alpha' = alpha_kin -
/// alpha` at one speed and period, for a kinematic slip moving linearly from
/// `a0` to `a1` across the period:
///
/// ```text
/// alpha[k+1] = a1 + (alpha[k] - a0) e - (a1 - a0) (tau / dt) (1 - e),   tau = sigma / V,  e = exp(-dt / tau)
/// ```
///
/// Without relaxation (`sigma = 0`) `alpha[k+1] = a1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relaxation {
    /// `exp(-dt / tau)`.
    decay: f64,
    /// `(tau / dt) (1 - exp(-dt / tau))`.
    ramp: f64,
}

impl Relaxation {
    /// The lag of relaxation length `sigma` (m, 0: none) at speed `v`
    /// (m/s, positive) and period `dt` (s, positive).
    pub fn new(sigma: f64, v: f64, dt: f64) -> Self {
        if sigma > 0.0 {
            let tau = sigma / v;
            Relaxation {
                decay: libm::exp(-dt / tau),
                ramp: -libm::expm1(-dt / tau) * tau / dt,
            }
        } else {
            Relaxation {
                decay: 0.0,
                ramp: 0.0,
            }
        }
    }

    /// The tyre slip at the end of a period that started at `slip`, the
    /// kinematic slip moving from `a0` to `a1`.
    #[inline]
    pub fn step(&self, slip: f64, a0: f64, a1: f64) -> f64 {
        a1 + (slip - a0) * self.decay - (a1 - a0) * self.ramp
    }
}

/// The tyre forces of one instant: both axles' lateral force, the front
/// aligning torque, the jacking torque and the lateral acceleration they
/// give.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TireForces {
    /// Front axle lateral force F_yf, N.
    pub front_force: f64,
    /// Rear axle lateral force F_yr, N.
    pub rear_force: f64,
    /// Front axle aligning torque about the kingpins, pneumatic and caster
    /// trail (restoring sign), Nm.
    pub aligning: f64,
    /// Kingpin jacking torque M_V, Nm.
    pub jacking: f64,
    /// Lateral acceleration `(F_yf + F_yr) / m`, m/s^2.
    pub lateral_acceleration: f64,
}

/// The tyres of one vehicle at one friction, with everything that does not
/// change during a run computed once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tires {
    model: TireModel,
    c_f: f64,
    c_r: f64,
    mu: f64,
    mass: f64,
    /// `mu F_zf`, `mu F_zr`, N.
    mu_fz_f: f64,
    mu_fz_r: f64,
    t_p: f64,
    t_m: f64,
    /// `F_zf d sin(lambda_k)`, Nm per unit `sin(delta)`.
    jack_kpi: f64,
    /// `2 m_f h d sin(nu) / t_f`, Nm per m/s^2 of lateral acceleration.
    jack_caster: f64,
}

impl Tires {
    /// The tyres of `vehicle` with `tire` at friction `mu`.
    pub fn new(tire: &TireParams, vehicle: &VehicleParams, mu: f64) -> Self {
        let (fz_f, fz_r) = static_axle_loads(vehicle);
        let (m_f, _) = crate::vehicle::axle_masses(vehicle.mass, vehicle.l_f, vehicle.l_r);
        let d = tire.kingpin_offset;
        let jack_kpi = fz_f * d * libm::sin(crate::deg_to_rad(tire.kingpin_inclination_deg));
        let jack_caster = if tire.cg_height > 0.0 && tire.front_track > 0.0 {
            2.0 * m_f * tire.cg_height * d * libm::sin(crate::deg_to_rad(tire.caster_angle_deg))
                / tire.front_track
        } else {
            0.0
        };
        Tires {
            model: tire.model,
            c_f: vehicle.c_f,
            c_r: vehicle.c_r,
            mu,
            mass: vehicle.mass,
            mu_fz_f: mu * fz_f,
            mu_fz_r: mu * fz_r,
            t_p: tire.pneumatic_trail,
            t_m: tire.mechanical_trail,
            jack_kpi,
            jack_caster,
        }
    }

    /// Front lateral force at slip `alpha`, N.
    #[inline]
    pub fn front_force(&self, alpha: f64) -> f64 {
        match self.model {
            TireModel::Linear => -self.c_f * alpha,
            TireModel::Brush => brush_lateral_force(self.c_f, self.mu_fz_f, alpha),
        }
    }

    /// Rear lateral force at slip `alpha`, N.
    #[inline]
    pub fn rear_force(&self, alpha: f64) -> f64 {
        match self.model {
            TireModel::Linear => -self.c_r * alpha,
            TireModel::Brush => brush_lateral_force(self.c_r, self.mu_fz_r, alpha),
        }
    }

    /// Front aligning torque (pneumatic and caster trail) at slip `alpha`,
    /// Nm, restoring sign.
    #[inline]
    pub fn aligning(&self, alpha: f64) -> f64 {
        match self.model {
            TireModel::Linear => aligning_torque(self.c_f, self.t_p + self.t_m, self.mu, alpha),
            TireModel::Brush => {
                brush_pneumatic_moment(self.c_f, self.mu_fz_f, self.t_p, alpha)
                    - self.t_m * brush_lateral_force(self.c_f, self.mu_fz_f, alpha)
            }
        }
    }

    /// Kingpin jacking torque at road-wheel angle `delta` (rad) and lateral
    /// acceleration `a_y` (m/s^2), Nm.
    #[inline]
    pub fn jacking(&self, delta: f64, a_y: f64) -> f64 {
        if self.jack_kpi == 0.0 && self.jack_caster == 0.0 {
            return 0.0;
        }
        -self.jack_kpi * libm::sin(delta) - self.jack_caster * a_y * libm::cos(delta)
    }

    /// Small-slip aligning stiffness `d tau_a / d alpha_f` at zero slip,
    /// Nm/rad: `C_f (t_p + t_m) mu` for the linear tyre, `C_f (t_p + t_m)`
    /// for the brush tyre.
    pub fn aligning_stiffness(&self) -> f64 {
        match self.model {
            TireModel::Linear => self.c_f * (self.t_p + self.t_m) * self.mu,
            TireModel::Brush => self.c_f * (self.t_p + self.t_m),
        }
    }

    /// All forces at tyre slips `alpha_f`, `alpha_r` and road-wheel angle
    /// `delta`.
    #[inline]
    pub fn forces(&self, alpha_f: f64, alpha_r: f64, delta: f64) -> TireForces {
        let front_force = self.front_force(alpha_f);
        let rear_force = self.rear_force(alpha_r);
        let lateral_acceleration = (front_force + rear_force) / self.mass;
        TireForces {
            front_force,
            rear_force,
            aligning: self.aligning(alpha_f),
            jacking: self.jacking(delta, lateral_acceleration),
            lateral_acceleration,
        }
    }
}
