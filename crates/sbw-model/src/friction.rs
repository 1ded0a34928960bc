//! LuGre friction (Canudas de Wit, Olsson, Astrom and Lischinsky 1995): a
//! smooth model that behaves like Coulomb friction with a stiction
//! transition. The one friction model of the crate: the steering-wheel
//! stepper ([`crate::motor::SteeringWheel`]), the simulated front axle's
//! rack and the EPS reference's column all call [`LuGreState::step`].
//!
//! ```text
//! g(v)  = F_c + (F_s - F_c) exp(-(v / v_s)^2)        Stribeck curve
//! z'    = v - sigma0 |v| / g(v) z                    bristle deflection
//! F     = sigma0 z + sigma1 z' + sigma2 v            friction (opposes v)
//! ```
//!
//! Units are those of the body it acts on: torque (Nm), angle and rate
//! (rad, rad/s) on a rotating shaft; force (N), position and velocity (m,
//! m/s) on the rack. In steady sliding `z = sgn(v) g(v) / sigma0`, so
//! `F = sgn(v) g(v) + sigma2 v`: the Stribeck curve.
//!
//! The bristle ODE is stiff (`sigma0 |v| / g` reaches 1e5 1/s at 0.1 rad/s),
//! so it is not integrated numerically. For a velocity held over a step of
//! length `h` it is linear in `z` with the constant rate `a = sigma0 |v| /
//! g(v)`, and its solution is exact:
//!
//! ```text
//! z(t) = z0 + (v - a z0) phi(t),   phi(t) = (1 - exp(-a t)) / a   (= t at a = 0)
//! ```
//!
//! unconditionally stable at any step. [`LuGreState::step`] returns the
//! friction averaged over the step (`sigma0` times the mean of `z`,
//! `sigma1` times the mean of `z'`, `sigma2 v`), known at the start of the
//! step, so a caller holds it as a torque over its own exact step of the
//! body. The coupling with the body is then explicit; in stick (`a = 0`)
//! the pair body + bristle with the averaged force is a discrete
//! oscillator that is stable for `kappa + 2 gamma < 4` (`kappa = sigma0 h^2
//! / J`, `gamma = (sigma1 + sigma2) h / J`, `J` the inertia, Jury's test,
//! derived in `docs/model.md`); [`LuGreParams::check_coupling`] refuses
//! parameters that do not meet half that.
//!
//! Never allocates, never panics, reads no clock: the step length arrives
//! as an argument.

use crate::{params::Bound, ParamError};

/// Parameters of one LuGre friction element.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct LuGreParams {
    /// Coulomb (sliding) level F_c, Nm (or N on the rack).
    pub coulomb: f64,
    /// Static (breakaway) level F_s >= F_c, Nm (or N).
    pub stiction: f64,
    /// Stribeck velocity v_s, rad/s (or m/s).
    pub stribeck_velocity: f64,
    /// Bristle stiffness sigma0, Nm/rad (or N/m).
    pub bristle_stiffness: f64,
    /// Bristle damping sigma1, Nm s/rad (or N s/m).
    pub bristle_damping: f64,
    /// Viscous friction sigma2, Nm s/rad (or N s/m).
    pub viscous: f64,
}

impl Default for LuGreParams {
    fn default() -> Self {
        LuGreParams::NONE
    }
}

/// Dotted field names used when validating a [`LuGreParams`] in context.
#[derive(Debug, Clone, Copy)]
pub struct FrictionFieldNames {
    /// Name of `coulomb`.
    pub coulomb: &'static str,
    /// Name of `stiction`.
    pub stiction: &'static str,
    /// Name of `stribeck_velocity`.
    pub stribeck_velocity: &'static str,
    /// Name of `bristle_stiffness`.
    pub bristle_stiffness: &'static str,
    /// Name of `bristle_damping`.
    pub bristle_damping: &'static str,
    /// Name of `viscous`.
    pub viscous: &'static str,
}

impl FrictionFieldNames {
    /// The names in field order.
    pub fn all(&self) -> [&'static str; 6] {
        [
            self.coulomb,
            self.stiction,
            self.stribeck_velocity,
            self.bristle_stiffness,
            self.bristle_damping,
            self.viscous,
        ]
    }
}

/// Builds a [`FrictionFieldNames`] with the fields under a literal prefix.
#[macro_export]
macro_rules! friction_fields {
    ($prefix:literal) => {
        $crate::friction::FrictionFieldNames {
            coulomb: concat!($prefix, ".coulomb"),
            stiction: concat!($prefix, ".stiction"),
            stribeck_velocity: concat!($prefix, ".stribeck_velocity"),
            bristle_stiffness: concat!($prefix, ".bristle_stiffness"),
            bristle_damping: concat!($prefix, ".bristle_damping"),
            viscous: concat!($prefix, ".viscous"),
        }
    };
}

/// Plausibility ranges, in field order, of friction on a rotating shaft
/// (the steering wheel, the EPS column), in Nm and rad/s. Every lower end is
/// 0: friction off.
pub const ROTARY_BOUNDS: [Bound; 6] = [
    // 0 (none) to 20 Nm: 10 times the 1-2 Nm a column EPS shows at the
    // wheel; more is a seized column.
    Bound::new("coulomb", 0.0, 20.0),
    // as the Coulomb level: breakaway is 1-1.5 times it on steering systems
    Bound::new("stiction", 0.0, 20.0),
    // 0 (unused without friction) to 10 rad/s; the Stribeck dip of a
    // greased bearing or gear ends at 0.01-0.1 rad/s.
    Bound::new("stribeck_velocity", 0.0, 10.0),
    // 0 (unused without friction) to 1e6 Nm/rad: a presliding deflection
    // of 1 urad at 1 Nm; the coupling check below bounds it further by the
    // period and the inertia.
    Bound::new("bristle_stiffness", 0.0, 1e6),
    // 0 to 1e3 Nm s/rad; the usual critical bristle damping 2 sqrt(sigma0
    // J) is 2-20 Nm s/rad on a 0.045 kg m^2 wheel.
    Bound::new("bristle_damping", 0.0, 1e3),
    // 0 to 10 Nm s/rad, as the motors' viscous `damping`.
    Bound::new("viscous", 0.0, 10.0),
];

/// Plausibility ranges, in field order, of friction on the rack, in N and
/// m/s. Every lower end is 0: friction off.
pub const RACK_BOUNDS: [Bound; 6] = [
    // 0 (none) to 5 kN: half a car's largest rack force; rack and
    // pinion friction is 100-500 N on a passenger car.
    Bound::new("coulomb", 0.0, 5e3),
    // as the Coulomb level
    Bound::new("stiction", 0.0, 5e3),
    // 0 (unused without friction) to 1 m/s (the rack's fastest is about
    // 0.2 m/s); the Stribeck dip ends at about 1 mm/s.
    Bound::new("stribeck_velocity", 0.0, 1.0),
    // 0 (unused without friction) to 1e9 N/m: a presliding deflection of
    // 0.1 um at 100 N.
    Bound::new("bristle_stiffness", 0.0, 1e9),
    // 0 to 1e6 N s/m
    Bound::new("bristle_damping", 0.0, 1e6),
    // 0 to 1e5 N s/m, as `front_axle.rack_damping`.
    Bound::new("viscous", 0.0, 1e5),
];

impl LuGreParams {
    /// No friction: every level 0 (the default, and the presets' value:
    /// a model with it steps bit for bit as one without friction).
    pub const NONE: LuGreParams = LuGreParams {
        coulomb: 0.0,
        stiction: 0.0,
        stribeck_velocity: 0.0,
        bristle_stiffness: 0.0,
        bristle_damping: 0.0,
        viscous: 0.0,
    };

    /// The fields in field order.
    fn values(&self) -> [f64; 6] {
        [
            self.coulomb,
            self.stiction,
            self.stribeck_velocity,
            self.bristle_stiffness,
            self.bristle_damping,
            self.viscous,
        ]
    }

    /// Whether the element exerts any force at all. A caller that finds
    /// it inactive skips it, so a model without friction is bit-identical
    /// to one that never had it.
    pub fn is_active(&self) -> bool {
        self.coulomb > 0.0 || self.stiction > 0.0 || self.viscous > 0.0
    }

    /// Whether it has bristles (a Coulomb or static level).
    fn has_bristles(&self) -> bool {
        self.coulomb > 0.0 || self.stiction > 0.0
    }

    /// Checks every field against `bounds` (named by `names`), then the
    /// relations: a static level at least the Coulomb level; with
    /// bristles, a Coulomb level, a Stribeck velocity and a bristle
    /// stiffness above 0. The error names the field, its value and the
    /// allowed range.
    pub fn validate(
        &self,
        names: &FrictionFieldNames,
        bounds: &[Bound; 6],
    ) -> Result<(), ParamError> {
        for ((field, b), v) in names.all().into_iter().zip(bounds).zip(self.values()) {
            ParamError::range(field, v, b.min, b.max)?;
        }
        if self.has_bristles() {
            // F_c > 0: without it the bristle rate sigma0 |v| / g grows
            // without bound at speed (g -> 0)
            ParamError::range(
                names.coulomb,
                self.coulomb,
                f64::MIN_POSITIVE,
                bounds[0].max,
            )?;
            ParamError::range(names.stiction, self.stiction, self.coulomb, bounds[1].max)?;
            ParamError::range(
                names.stribeck_velocity,
                self.stribeck_velocity,
                f64::MIN_POSITIVE,
                bounds[2].max,
            )?;
            ParamError::range(
                names.bristle_stiffness,
                self.bristle_stiffness,
                f64::MIN_POSITIVE,
                bounds[3].max,
            )?;
        }
        Ok(())
    }

    /// Checks that the element, held as a torque over steps of `h` on a
    /// body of inertia `inertia` (kg m^2, or kg on the rack), is well
    /// inside the stability region of the explicit coupling (module doc):
    /// `sigma0 h^2 / J + 2 (sigma1 + sigma2) h / J <= 2`, half the limit 4.
    /// The error names the bristle stiffness (or, without bristles, the
    /// viscous coefficient) with the largest value that passes.
    pub fn check_coupling(
        &self,
        names: &FrictionFieldNames,
        inertia: f64,
        h: f64,
    ) -> Result<(), ParamError> {
        if !self.is_active() {
            return Ok(());
        }
        let damping = 2.0 * (self.bristle_damping + self.viscous) * h / inertia;
        let budget = 2.0 - damping;
        if self.has_bristles() {
            let max = budget * inertia / (h * h);
            ParamError::range(
                names.bristle_stiffness,
                self.bristle_stiffness,
                0.0,
                max.max(0.0),
            )
        } else {
            let max = inertia / h - self.bristle_damping;
            ParamError::range(names.viscous, self.viscous, 0.0, max.max(0.0))
        }
    }

    /// The Stribeck curve `g(v) = F_c + (F_s - F_c) exp(-(v/v_s)^2)`.
    pub fn stribeck(&self, v: f64) -> f64 {
        if self.stribeck_velocity > 0.0 {
            let r = v / self.stribeck_velocity;
            self.coulomb + (self.stiction - self.coulomb) * libm::exp(-(r * r))
        } else {
            self.coulomb
        }
    }

    /// Friction in steady sliding at velocity `v`: `sgn(v) g(v) + sigma2
    /// v` (0 at rest).
    pub fn steady_state(&self, v: f64) -> f64 {
        let c = if v > 0.0 {
            self.stribeck(v)
        } else if v < 0.0 {
            -self.stribeck(v)
        } else {
            0.0
        };
        if self.has_bristles() {
            c + self.viscous * v
        } else {
            self.viscous * v
        }
    }
}

/// The SBW plant's friction (preset table `[friction]`): on the
/// steering-wheel shaft and on the rack. One table so that a preset says
/// in one place whether its plant has friction, and so that the front
/// axle's and the tyre's own parameters stay as the paper has them; the
/// EPS reference's column friction is its own (`[eps.friction]`), because
/// the reference is a different steering system.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct FrictionParams {
    /// Friction of the steering-wheel actuator (bearings, belt, motor),
    /// referred to the steering-wheel shaft: Nm, rad/s.
    pub steering_wheel: LuGreParams,
    /// Rack-and-pinion and tie-rod friction at the rack: N, m/s. Applied
    /// to the simulated plant as a torque about the kingpins (force times
    /// the steering arm), from the road-wheel rate times the steering arm.
    pub rack: LuGreParams,
}

impl FrictionParams {
    /// The plausibility ranges, named by their dotted TOML paths.
    pub fn bounds() -> impl Iterator<Item = Bound> {
        let named = |names: FrictionFieldNames, bounds: [Bound; 6]| {
            names
                .all()
                .into_iter()
                .zip(bounds)
                .map(|(field, b)| Bound { field, ..b })
        };
        named(
            crate::friction_fields!("friction.steering_wheel"),
            ROTARY_BOUNDS,
        )
        .chain(named(crate::friction_fields!("friction.rack"), RACK_BOUNDS))
    }

    /// Checks both elements (the bounds and the relations of
    /// [`LuGreParams::validate`]).
    pub fn validate(&self) -> Result<(), ParamError> {
        self.steering_wheel.validate(
            &crate::friction_fields!("friction.steering_wheel"),
            &ROTARY_BOUNDS,
        )?;
        self.rack
            .validate(&crate::friction_fields!("friction.rack"), &RACK_BOUNDS)
    }
}

/// The state of one LuGre element: the bristle deflection `z`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LuGreState {
    /// Mean bristle deflection z, rad (or m).
    pub z: f64,
}

/// Below this `a h` the mean of `phi` is taken from its series (the closed
/// form loses digits to cancellation).
const SERIES_BELOW: f64 = 1e-3;

impl LuGreState {
    /// Advances the bristle deflection exactly over a step of `h` seconds
    /// with the velocity `v` held, and returns the friction averaged over
    /// the step (it opposes `v`; subtract it from the body's torque). An
    /// element without bristles returns `sigma2 v` and leaves `z` at 0.
    /// Finite inputs give a finite result (`z` moves towards the finite
    /// `sgn(v) g(v) / sigma0`); no panic.
    pub fn step(&mut self, p: &LuGreParams, v: f64, h: f64) -> f64 {
        if !p.has_bristles() {
            return p.viscous * v;
        }
        let s0 = p.bristle_stiffness;
        let z0 = self.z;
        let g = p.stribeck(v);
        let a = s0 * libm::fabs(v) / g;
        let ah = a * h;
        if !ah.is_finite() {
            // a rate beyond f64 (a tiny Coulomb level at a huge speed):
            // the limit a -> inf of the exact update, z at its steady
            // state for the whole step
            let z1 = if v > 0.0 { g / s0 } else { -g / s0 };
            self.z = z1;
            return s0 * z1 + p.bristle_damping * ((z1 - z0) / h) + p.viscous * v;
        }
        // phi(h) = (1 - e^{-ah}) / a and its mean over the step
        // psi = (1/h) int_0^h phi = (h - phi(h)) / (a h)
        let (phi, psi) = if ah < SERIES_BELOW {
            // series: phi = h (1 - ah/2 + (ah)^2/6 - (ah)^3/24),
            // psi = h/2 (1 - ah/3 + (ah)^2/12 - (ah)^3/60); the first
            // omitted terms are below 1e-14 relative at ah = 1e-3
            let phi = h * (1.0 - ah * (0.5 - ah * (1.0 / 6.0 - ah / 24.0)));
            let psi = 0.5 * h * (1.0 - ah * (1.0 / 3.0 - ah * (1.0 / 12.0 - ah / 60.0)));
            (phi, psi)
        } else {
            let phi = -libm::expm1(-ah) / a;
            (phi, (h - phi) / ah)
        };
        let drive = v - a * z0;
        let z1 = z0 + drive * phi;
        let z_mean = z0 + drive * psi;
        self.z = z1;
        s0 * z_mean + p.bristle_damping * ((z1 - z0) / h) + p.viscous * v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn any_finite_input_gives_a_finite_friction_and_state() {
        // the extremes of the bounds, and beyond what a plant reaches
        let p = LuGreParams {
            coulomb: f64::MIN_POSITIVE,
            stiction: 20.0,
            stribeck_velocity: 1e-300,
            bristle_stiffness: 1e6,
            bristle_damping: 1e3,
            viscous: 10.0,
        };
        for v in [0.0, -0.0, 1e-300, -1e-12, 1.0, -1e6, 1e12, -1e12] {
            for z in [0.0, 1e-3, -20.0] {
                for h in [1e-6, 1e-3, 0.1] {
                    let mut s = LuGreState { z };
                    let f = s.step(&p, v, h);
                    assert!(
                        f.is_finite() && s.z.is_finite(),
                        "v {v} z {z} h {h}: {f} {}",
                        s.z
                    );
                }
            }
        }
    }

    #[test]
    fn the_series_and_the_closed_form_agree_with_the_exponential_on_both_sides_of_the_switch() {
        // sigma0 = 1, g = 1: a = |v|, so a h = 1e-3 at v = 1 (h = 1 ms).
        // Just below and just above the switch each form against the
        // solution written directly, z = z_ss + (z0 - z_ss) e^{-a h} and
        // mean z = z_ss + (z0 - z_ss) (1 - e^{-a h}) / (a h), z_ss = 1: the
        // series' truncation is (ah)^4 / 120 ~ 1e-14 relative, the
        // reference's own cancellation in 1 - e^{-ah} eps / (ah) ~ 2e-13
        // of |z0 - z_ss| = 0.7; so 1e-13 on z (no cancellation) and 5e-13
        // on the mean friction.
        let p = LuGreParams {
            coulomb: 1.0,
            stiction: 1.0,
            stribeck_velocity: 0.1,
            bristle_stiffness: 1.0,
            bristle_damping: 0.0,
            viscous: 0.0,
        };
        let h = 1e-3;
        let z0 = 0.3;
        for v in [1.0 - 1e-9, 1.0 + 1e-9, 0.5, 2.0] {
            let mut st = LuGreState { z: z0 };
            let f = st.step(&p, v, h);
            let ah = v * h;
            let e = libm::exp(-ah);
            let z_ref = 1.0 + (z0 - 1.0) * e;
            let mean_ref = 1.0 + (z0 - 1.0) * (1.0 - e) / ah;
            assert!(
                (st.z - z_ref).abs() < 1e-13,
                "v {v}: z {} ref {z_ref}",
                st.z
            );
            assert!((f - mean_ref).abs() < 5e-13, "v {v}: F {f} ref {mean_ref}");
        }
    }
}
