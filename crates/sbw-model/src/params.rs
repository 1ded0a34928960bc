//! The complete parameter set of one steer-by-wire system, as loaded from a
//! preset (`configs/presets/*.toml` on the std side), and the plausibility
//! range of every parameter.
//!
//! Every physical parameter has a lower and an upper bound ([`Bound`]):
//! wide enough for every shipped preset with margin (the `paper` presets'
//! printed Table 2 values are bench-scale, the `passenger` preset is a
//! mid-size car), narrow enough that a mistyped exponent (an inertia of
//! 1e30 or 1e-30, a motor constant of 1e30) is refused at load instead of
//! running to a finite but meaningless result. Each sub-model states the
//! reason for each of its bounds beside it; `docs/model.md` ("Plausibility
//! bounds") has the table, and a test checks that it matches
//! [`Params::bounds`].

use crate::{
    eps::EpsParams, friction::FrictionParams, front_axle::FrontAxleParams, motor::DcMotorParams,
    motor_fields, tire::TireParams, vehicle::VehicleParams, ParamError,
};

/// The plausibility range of one parameter: a finite value in
/// `[min, max]`, in the field's unit (the field's doc gives it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound {
    /// Dotted TOML path of the field (`vehicle.mass`); for a motor's field,
    /// its name inside the motor's table (`inertia`).
    pub field: &'static str,
    /// Smallest plausible value.
    pub min: f64,
    /// Largest plausible value.
    pub max: f64,
}

impl Bound {
    /// The range `[min, max]` of `field`.
    pub const fn new(field: &'static str, min: f64, max: f64) -> Bound {
        Bound { field, min, max }
    }

    /// Checks `value` against the range, naming the field on failure.
    pub fn check(&self, value: f64) -> Result<(), ParamError> {
        ParamError::range(self.field, value, self.min, self.max)
    }
}

/// Bound of [`Params::steering_ratio`]: 1 (a direct 1:1 ratio, which a
/// steer-by-wire system may offer at speed) to 100 (four times the slowest
/// production ratio, a heavy truck's 25:1; the presets use 15).
pub const STEERING_RATIO: Bound = Bound::new("steering_ratio", 1.0, 100.0);

/// All plant parameters. Every field documents its unit.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct Params {
    /// SBW steering ratio: steering-wheel angle per road-wheel angle
    /// (dimensionless; the paper uses 15).
    pub steering_ratio: f64,
    /// Steering-wheel feedback motor with the wheel rigidly attached
    /// (Table 1), referred to the steering-wheel shaft.
    pub steering_wheel: DcMotorParams,
    /// Front axle (Table 2).
    pub front_axle: FrontAxleParams,
    /// Single-track vehicle (Table 3).
    pub vehicle: VehicleParams,
    /// Tyre model, trails, relaxation and kingpin geometry (not in the
    /// paper).
    pub tire: TireParams,
    /// Column EPS reference model (not in the paper; its ref. [15]).
    pub eps: EpsParams,
    /// Friction of the SBW plant (not in the paper): the steering wheel's
    /// shaft and the rack. Absent from a preset: none.
    #[cfg_attr(feature = "serde", serde(default))]
    pub friction: FrictionParams,
}

impl Params {
    /// Checks every field against its [`Bound`] (and the tire's total
    /// trail against zero); the error names the first offending field, its
    /// value and the allowed range.
    pub fn validate(&self) -> Result<(), ParamError> {
        STEERING_RATIO.check(self.steering_ratio)?;
        self.steering_wheel
            .validate(&motor_fields!("steering_wheel"))?;
        self.front_axle.validate()?;
        self.vehicle.validate()?;
        self.tire.validate()?;
        self.eps.validate()?;
        self.friction.validate()?;
        Ok(())
    }

    /// The plausibility range of every parameter, in the order
    /// [`Params::validate`] checks them, each named by its dotted TOML
    /// path.
    pub fn bounds() -> impl Iterator<Item = Bound> {
        let motor = |names: crate::motor::MotorFieldNames| {
            names
                .all()
                .into_iter()
                .zip(DcMotorParams::BOUNDS)
                .map(|(field, b)| Bound { field, ..b })
        };
        core::iter::once(STEERING_RATIO)
            .chain(motor(motor_fields!("steering_wheel")))
            .chain(motor(motor_fields!("front_axle.motor")))
            .chain(FrontAxleParams::BOUNDS)
            .chain(VehicleParams::BOUNDS)
            .chain(TireParams::BOUNDS)
            .chain(EpsParams::bounds())
            .chain(FrictionParams::bounds())
    }

    /// The steering-wheel motor parameters.
    pub fn steering_wheel(&self) -> &DcMotorParams {
        &self.steering_wheel
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bound_is_a_finite_non_empty_range_and_every_field_is_named_once() {
        let mut n = 0;
        for (i, b) in Params::bounds().enumerate() {
            assert!(
                b.min.is_finite() && b.max.is_finite() && b.min < b.max,
                "{b:?}"
            );
            for (j, o) in Params::bounds().enumerate() {
                assert!(i == j || o.field != b.field, "{} twice", b.field);
            }
            n += 1;
        }
        // 1 ratio, 2 motors of 6, 8 front axle, 6 vehicle, 8 tire, 12 EPS
        // and its column friction of 6, the steering wheel's and the
        // rack's friction of 6
        assert_eq!(n, 1 + 2 * 6 + 8 + 6 + 8 + 12 + 6 + 2 * 6);
    }
}
