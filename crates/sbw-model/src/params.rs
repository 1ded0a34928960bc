//! The complete parameter set of one steer-by-wire system, as loaded from a
//! preset (`configs/presets/*.toml` on the std side).

use crate::{
    eps::EpsParams, front_axle::FrontAxleParams, motor::DcMotorParams, motor_fields,
    tire::TireParams, vehicle::VehicleParams, ParamError,
};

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
    /// Trail for the aligning torque (not in the paper).
    pub tire: TireParams,
    /// Column EPS reference model (not in the paper; its ref. [15]).
    pub eps: EpsParams,
}

impl Params {
    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), ParamError> {
        ParamError::range("steering_ratio", self.steering_ratio, 1.0, 100.0)?;
        self.steering_wheel
            .validate(&motor_fields!("steering_wheel"))?;
        self.front_axle.validate()?;
        self.vehicle.validate()?;
        self.tire.validate()?;
        self.eps.validate()?;
        Ok(())
    }

    /// The steering-wheel motor parameters.
    pub fn steering_wheel(&self) -> &DcMotorParams {
        &self.steering_wheel
    }
}
