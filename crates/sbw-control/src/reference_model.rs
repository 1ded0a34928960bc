//! The `reference_model` law, beyond the paper: a chosen steering system's
//! model rendered on the SBW wheel. The system is the EPS reference the
//! studies compare against (`sbw_model::eps`, the preset's `[eps]`): its
//! column (torsion bar, assist boost curve, column inertia, damping and
//! friction) is stepped inside the controller, driven by the SBW wheel's
//! angle and rate (the controller passes the hand-torque observer's
//! estimate: the rendered torsion bar is too stiff for the raw encoder
//! counts, docs/control.md) and, in place of the EPS model's own tyres,
//! by the front-axle observer's road-torque estimate through a low-pass
//! filter. The wheel's feedback torque is the column's torsion-bar torque:
//! what the driver of that EPS would hold against.
//!
//! ```text
//! tau_d'    = LP(tau_d)                          observer road torque, 2nd-order Butterworth at road_torque_filter_hz
//! th_c, w_c = column(th_sw, w_sw, tau_d', V)     EpsParams::column_step (RK4, sub-steps <= 0.5 ms)
//! tau_total = k_tb (th_sw - th_c) + c_tb (w_sw - w_c)
//! ```
//!
//! In the reaction sense of `feedback.rs` (positive resists a positive
//! steer; the motor torque is its negative), through the controller's
//! envelope and end stop like every law. What the rendering leaves out:
//! the EPS rim's inertia and damping are the SBW wheel's own (the driver
//! holds the SBW wheel, not a model of the EPS rim), and the road torque is
//! the SBW axle's, through its rack friction and the observer's lag, not
//! the EPS model's tyre at the column's angle. Hands off, nothing changes:
//! the torsion bar pulls the free wheel towards the column, which the road
//! torque returns, as the EPS reference's own hands-off mode does.
//!
//! It owns the law's parameters, their validation, the design and one
//! step; it never allocates, never panics, does no I/O and never reads a
//! clock.

use crate::filter::{LowPass2Coeffs, LowPass2State};
use sbw_model::{
    eps::{ColumnState, EpsParams, WheelMotion, MAX_SUBSTEP},
    friction::LuGreParams,
    friction_fields, ParamError,
};

/// The column friction the law renders: the EPS column's (which lumps the
/// column's, the pinion's and the rack's, `[eps.friction]`) less the SBW
/// rack's own friction reflected to the column (`[friction.rack]` times
/// the steering arm over the ratio, N to Nm), never below zero. The SBW
/// rack's friction is in the road torque the observer estimates (a
/// disturbance like any other load), so rendering the EPS's whole column
/// friction on top would count the rack's twice: on `passenger-feel`'s
/// weave that showed as 3.2 Nm of torque hysteresis at 0 deg against the
/// reference's 1.1 (1.2 with the SBW rack's friction set to 0; docs/control.md).
/// With no Coulomb level left (below 1e-9 Nm: rounding) there is no
/// friction element (a LuGre element needs one); the viscous term is
/// kept, and the rack's viscous term is not subtracted (0 on every shipped
/// preset).
pub fn rendered_friction(
    column: &LuGreParams,
    rack: &LuGreParams,
    steering_arm: f64,
    ratio: f64,
) -> LuGreParams {
    let reflect = steering_arm / ratio;
    let coulomb = column.coulomb - rack.coulomb * reflect;
    let mut f = *column;
    if coulomb > 1e-9 {
        f.coulomb = coulomb;
        let stiction = column.stiction - rack.stiction * reflect;
        f.stiction = if stiction > coulomb {
            stiction
        } else {
            coulomb
        };
    } else {
        f.coulomb = 0.0;
        f.stiction = 0.0;
    }
    f
}

/// The `reference_model` law's parameters (`[control.reference_model]`).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct ReferenceModelParams {
    /// Cut-off of the road-torque low-pass, Hz (second-order Butterworth).
    pub road_torque_filter_hz: f64,
}

impl Default for ReferenceModelParams {
    /// `road_torque_filter_hz` 25: the `rack_force` law's, the issue's
    /// 20-30 Hz, above the 1-3 Hz of steering and the column's own mode
    /// (about 6 Hz on the shipped presets), below the observer's noise.
    fn default() -> Self {
        ReferenceModelParams {
            road_torque_filter_hz: 25.0,
        }
    }
}

impl ReferenceModelParams {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<(), ParamError> {
        ParamError::range(
            "reference_model.road_torque_filter_hz",
            self.road_torque_filter_hz,
            1.0,
            200.0,
        )
    }
}

/// The law's design: its parameters, the rendered system's parameters and
/// the filter's coefficients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceModelDesign {
    p: ReferenceModelParams,
    eps: EpsParams,
    lp: LowPass2Coeffs,
}

impl ReferenceModelDesign {
    /// Designs the law rendering `eps` at period `dt`, its column friction
    /// less the SBW rack's (`rack`, N, through `steering_arm`, m;
    /// [`rendered_friction`]). `check_coupling`: also refuse a column
    /// friction too stiff for the sub-step (the EPS reference's own check;
    /// the controller asks for it when this law is the one chosen).
    pub fn new(
        p: ReferenceModelParams,
        mut eps: EpsParams,
        rack: &LuGreParams,
        steering_arm: f64,
        dt: f64,
        check_coupling: bool,
    ) -> Result<Self, ParamError> {
        p.validate()?;
        eps.friction = rendered_friction(&eps.friction, rack, steering_arm, eps.steering_ratio);
        if check_coupling {
            eps.validate()?;
            // at the longest sub-step any step takes (a gap's included:
            // `column_step` never steps more than MAX_SUBSTEP)
            eps.friction.check_coupling(
                &friction_fields!("eps.friction"),
                eps.column_inertia,
                MAX_SUBSTEP.min(dt),
            )?;
        }
        Ok(ReferenceModelDesign {
            p,
            eps,
            lp: LowPass2Coeffs::new(
                p.road_torque_filter_hz,
                dt,
                "reference_model.road_torque_filter_hz",
            )?,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &ReferenceModelParams {
        &self.p
    }

    /// The rendered system's parameters (its column friction as rendered:
    /// [`rendered_friction`]).
    pub fn eps(&self) -> &EpsParams {
        &self.eps
    }
}

/// The law's state: the filter and the column.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ReferenceModelState {
    lp: LowPass2State,
    column: ColumnState,
    primed: bool,
}

/// What the law made this tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ReferenceModelTerms {
    /// The feedback torque, reaction sense, Nm: the torsion-bar torque
    /// (NaN when the column refused the step: the controller faults and
    /// reports 0).
    pub tau_total: f64,
    /// The rendered assist torque at the column, Nm.
    pub assist_torque: f64,
    /// The column angle, rad.
    pub column_angle: f64,
}

impl ReferenceModelState {
    /// Restarts the filter and the column (both prime on the next step).
    pub fn reset(&mut self) {
        self.lp.unprime();
        self.primed = false;
    }

    /// The column's state.
    pub fn column(&self) -> &ColumnState {
        &self.column
    }

    /// One step over `elapsed` seconds (one period, or the periods of a
    /// gap): `road_torque` the observer's `tau_d` (Nm), `angle` and `rate`
    /// the steering wheel's at the tick (rad, rad/s), `v_kmh` the speed.
    /// A fresh (or reset) state primes the column at rest under the
    /// filtered road torque with the wheel where it is: no start-up jolt.
    pub fn step(
        &mut self,
        d: &ReferenceModelDesign,
        road_torque: f64,
        angle: f64,
        rate: f64,
        v_kmh: f64,
        elapsed: f64,
    ) -> ReferenceModelTerms {
        let tau_d = self.lp.step(&d.lp, road_torque);
        let v = v_kmh / 3.6;
        if !self.primed {
            self.column = d.eps.column_at_rest(angle, tau_d, v);
            self.primed = true;
        }
        // the period's motion: from where the rate says the wheel was, to
        // the angle measured now
        let m = WheelMotion {
            angle: angle - rate * elapsed,
            rate,
            acceleration: 0.0,
        };
        match d.eps.column_step(&mut self.column, m, tau_d, v, elapsed) {
            Ok(o) => ReferenceModelTerms {
                tau_total: o.torsion_bar_torque,
                assist_torque: o.assist_torque,
                column_angle: self.column.angle,
            },
            Err(_) => ReferenceModelTerms {
                tau_total: f64::NAN,
                assist_torque: 0.0,
                column_angle: self.column.angle,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// No rack friction.
    const NONE: LuGreParams = LuGreParams::NONE;

    /// The rendered friction is the column's less the rack's reflected
    /// share (`passenger-feel`: 1.5 / 1.9 Nm less 150 / 200 N through
    /// 0.12 m / 15, 1.2 / 1.6 Nm: 0.3 / 0.3 Nm); none left, no element;
    /// the other fields kept.
    #[test]
    fn the_rendered_friction_leaves_out_the_racks_share() {
        let column = LuGreParams {
            coulomb: 1.5,
            stiction: 1.9,
            stribeck_velocity: 0.01,
            bristle_stiffness: 1000.0,
            bristle_damping: 1.0,
            viscous: 0.02,
        };
        let rack = LuGreParams {
            coulomb: 150.0,
            stiction: 200.0,
            ..column
        };
        let f = rendered_friction(&column, &rack, 0.12, 15.0);
        assert!((f.coulomb - 0.3).abs() < 1e-12, "{f:?}");
        assert!((f.stiction - 0.3).abs() < 1e-12, "{f:?}");
        assert_eq!(
            (f.stribeck_velocity, f.bristle_stiffness, f.viscous),
            (0.01, 1000.0, 0.02)
        );
        // no rack friction: the column's, unchanged
        assert_eq!(rendered_friction(&column, &NONE, 0.12, 15.0), column);
        // a rack whose share exceeds the column's: no element left
        let big = LuGreParams {
            coulomb: 300.0,
            ..rack
        };
        let f = rendered_friction(&column, &big, 0.12, 15.0);
        assert_eq!((f.coulomb, f.stiction, f.viscous), (0.0, 0.0, 0.02));
    }

    fn eps() -> EpsParams {
        // the `passenger` preset's [eps] (configs/presets/passenger.toml)
        EpsParams {
            steering_ratio: 15.0,
            wheel_inertia: 0.04,
            wheel_damping: 0.02,
            torsion_bar_stiffness: 115.0,
            torsion_bar_damping: 0.05,
            column_inertia: 0.09,
            column_damping: 0.4,
            assist_gain: 8.0,
            assist_speed_ref_kmh: 40.0,
            assist_deadband: 0.3,
            assist_limit: 60.0,
            assist_deadband_speed_rise: 0.0,
            friction: Default::default(),
        }
    }

    /// Held at a steer against a road torque that resists it (the
    /// aligning torque of a positive steer is negative), the law resists
    /// the steer: a positive reaction torque, the torsion bar's balance of
    /// the road torque through the ratio and the assist; with no road
    /// torque it renders nothing once the column has caught up.
    #[test]
    fn a_resisting_road_torque_gives_a_resisting_feedback_torque() {
        let d = ReferenceModelDesign::new(
            ReferenceModelParams::default(),
            eps(),
            &NONE,
            0.12,
            1e-3,
            true,
        )
        .unwrap();
        let mut s = ReferenceModelState::default();
        let mut t = ReferenceModelTerms::default();
        for _ in 0..2000 {
            t = s.step(&d, -60.0, 0.5, 0.0, 80.0, 1e-3);
        }
        assert!(t.tau_total > 0.0, "{t:?}");
        let e = d.eps();
        let balance = t.tau_total + t.assist_torque - 60.0 / e.steering_ratio;
        assert!(balance.abs() < 1e-9, "{t:?}: {balance}");
        let mut s = ReferenceModelState::default();
        for _ in 0..2000 {
            t = s.step(&d, 0.0, 0.5, 0.0, 80.0, 1e-3);
        }
        assert!(t.tau_total.abs() < 1e-12, "{t:?}");
    }

    #[test]
    fn bad_parameters_name_their_field() {
        let mut p = ReferenceModelParams::default();
        for v in [0.5, 250.0, f64::NAN] {
            p.road_torque_filter_hz = v;
            let e = ReferenceModelDesign::new(p, eps(), &NONE, 0.12, 1e-3, true).unwrap_err();
            assert_eq!(e.field, "reference_model.road_torque_filter_hz");
            assert!(e.value.is_nan() || e.value == v);
        }
        // the rendered column's friction is checked as the EPS reference
        // checks it, only when asked (the law chosen)
        let mut e = eps();
        e.friction.coulomb = 2.0;
        e.friction.stiction = 2.5;
        e.friction.stribeck_velocity = 0.01;
        e.friction.bristle_stiffness = 1e9;
        e.friction.bristle_damping = 1.0;
        assert!(ReferenceModelDesign::new(
            ReferenceModelParams::default(),
            e,
            &NONE,
            0.12,
            1e-3,
            false
        )
        .is_ok());
        let err =
            ReferenceModelDesign::new(ReferenceModelParams::default(), e, &NONE, 0.12, 1e-3, true)
                .unwrap_err();
        assert!(err.field.starts_with("eps.friction."), "{err:?}");
    }
}
