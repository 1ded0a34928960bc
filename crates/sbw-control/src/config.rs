//! The controller configuration: every tunable of the control law, with
//! defaults, serde (behind the `serde` feature) and range checks that name
//! the field.

use crate::{
    envelope::EnvelopeParams, feedback::CompensationParams, hand_torque::HandTorqueTuning,
    observer::ObserverTuning, rack_force::RackForceParams, reference_model::ReferenceModelParams,
    schedule::Schedule, torque_map::TorqueMapParams, wheel_sync::WheelSyncTuning,
};
use sbw_model::ParamError;

/// How the steering-wheel motor is commanded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "snake_case")
)]
pub enum Actuation {
    /// We drive the motor voltage and close the torque (current) loop.
    #[default]
    Voltage,
    /// The drive closes its own current loop; we send the torque.
    Torque,
}

/// Which feedback-torque law makes the steering-wheel torque.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "snake_case")
)]
pub enum Law {
    /// The paper's eq. (24) with Table 4 (the default: today's behaviour).
    #[default]
    Paper,
    /// The rack-force law ([`crate::rack_force`]): the front-axle
    /// observer's road-torque estimate, a linear-on-centre map, damping,
    /// friction and active return.
    RackForce,
    /// The reference-model law ([`crate::reference_model`]): the preset's
    /// EPS column rendered on the wheel, driven by the front-axle
    /// observer's road-torque estimate.
    ReferenceModel,
}

/// Which gains the controller uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "snake_case")
)]
pub enum Scheduling {
    /// Table 4 gain scheduling by speed (LQR + GS).
    #[default]
    Table4,
    /// Fixed gains (the paper's "LQR" comparison).
    Fixed,
}

/// Gains used with [`Scheduling::Fixed`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct FixedGains {
    /// k_feel.
    pub k_feel: f64,
    /// Bryson maximum torque error of the torque loop, Nm.
    pub max_torque_error: f64,
}

impl Default for FixedGains {
    fn default() -> Self {
        FixedGains {
            k_feel: 1.0,
            max_torque_error: 0.3,
        }
    }
}

/// Torque-loop settings.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct TorqueLoopTuning {
    /// Horizon of the integral weight, s (Bryson: max integral =
    /// max error x this).
    pub integral_time: f64,
}

impl Default for TorqueLoopTuning {
    fn default() -> Self {
        TorqueLoopTuning {
            integral_time: 0.01,
        }
    }
}

/// The virtual end stop near the lock angle ([`ControlConfig::max_wheel_angle_deg`]):
/// a stiff, damped torque that rises from zero `max_torque / stiffness`
/// before the lock to the envelope's full `max_torque` at it, with the
/// envelope's `max_torque` as its authority whatever the speed-dependent
/// limit, and not faded in at start. An angle beyond the lock holds the
/// wheel at full torque instead of faulting (docs/safety.md).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct EndStop {
    /// Whether the end stop acts.
    pub enabled: bool,
    /// Stiffness, Nm/deg.
    pub stiffness_nm_per_deg: f64,
    /// Damping inside the stop zone, Nm s/deg.
    pub damping_nm_s_per_deg: f64,
}

impl Default for EndStop {
    /// 1 Nm/deg: the default 15 Nm in the last 15 deg before the lock.
    /// 0.04 Nm s/deg (2.3 Nm s/rad): a damping ratio of about 0.7 with the
    /// passenger preset's 0.045 kg m^2 wheel (`c = 2 zeta sqrt(k J)`).
    fn default() -> Self {
        EndStop {
            enabled: true,
            stiffness_nm_per_deg: 1.0,
            damping_nm_s_per_deg: 0.04,
        }
    }
}

/// The full controller configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct ControlConfig {
    /// Which feedback law (default `paper`).
    pub law: Law,
    /// How the steering-wheel motor is commanded.
    pub actuation: Actuation,
    /// Table 4 scheduling or fixed gains.
    pub scheduling: Scheduling,
    /// Gains for fixed scheduling.
    pub fixed: FixedGains,
    /// Table 4.
    pub schedule: Schedule,
    /// Current low-pass cut-off, Hz (Section 4.2: 5 Hz).
    pub current_filter_hz: f64,
    /// Time constant of the signed-RMS mean of eq. (24), s.
    pub signed_rms_time: f64,
    /// Torque map, eqs. (25)-(26).
    pub torque_map: TorqueMapParams,
    /// Compensation torques, eqs. (29)-(30).
    pub compensation: CompensationParams,
    /// Steering-wheel torque loop.
    pub torque_loop: TorqueLoopTuning,
    /// Front-axle wheel synchronization.
    pub wheel_sync: WheelSyncTuning,
    /// How the front-axle motor is commanded: voltage (our own loop, the
    /// wheel-sync command is volts) or torque (the drive closes its current
    /// loop, the wheel-sync command is Nm).
    pub front_axle_actuation: Actuation,
    /// Front-axle observer (sensors and noise model).
    pub observer: ObserverTuning,
    /// Output safety envelope.
    pub envelope: EnvelopeParams,
    /// The virtual end stop before the lock angle.
    pub end_stop: EndStop,
    /// The lock angle: the largest steering-wheel angle, deg (the paper's
    /// 405). The law sees the angle clamped to it; beyond it the end stop
    /// holds the wheel at full torque (not a fault).
    pub max_wheel_angle_deg: f64,
    /// Largest plausible motor current magnitude, A; beyond it a fault.
    pub max_current: f64,
    /// The driver's hand-torque observer and hands-off detection.
    pub hand_torque: HandTorqueTuning,
    /// The `rack_force` law's parameters (unused by the `paper` law).
    pub rack_force: RackForceParams,
    /// The `reference_model` law's parameters (unused by the others).
    pub reference_model: ReferenceModelParams,
}

/// The largest `max_current` a configuration may set, A: a plausibility
/// bound on measured currents (both motors), not an actuator limit; a
/// hand-wheel or rack motor of this size carries tens of amperes.
pub const MAX_PLAUSIBLE_CURRENT: f64 = 1000.0;

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            law: Law::Paper,
            actuation: Actuation::Voltage,
            scheduling: Scheduling::Table4,
            fixed: FixedGains::default(),
            schedule: Schedule::default(),
            current_filter_hz: 5.0,
            signed_rms_time: 0.01,
            torque_map: TorqueMapParams::default(),
            compensation: CompensationParams::default(),
            torque_loop: TorqueLoopTuning::default(),
            wheel_sync: WheelSyncTuning::default(),
            front_axle_actuation: Actuation::Voltage,
            observer: ObserverTuning::default(),
            envelope: EnvelopeParams::default(),
            end_stop: EndStop::default(),
            max_wheel_angle_deg: 450.0,
            max_current: 500.0,
            hand_torque: HandTorqueTuning::default(),
            rack_force: RackForceParams::default(),
            reference_model: ReferenceModelParams::default(),
        }
    }
}

impl ControlConfig {
    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), ParamError> {
        self.schedule.validate()?;
        ParamError::range("fixed.k_feel", self.fixed.k_feel, 0.1, 1.0)?;
        ParamError::range(
            "fixed.max_torque_error",
            self.fixed.max_torque_error,
            1e-3,
            100.0,
        )?;
        ParamError::range("current_filter_hz", self.current_filter_hz, 0.1, 200.0)?;
        ParamError::range("signed_rms_time", self.signed_rms_time, 0.0, 1.0)?;
        self.torque_map.validate()?;
        self.compensation.validate()?;
        ParamError::range(
            "torque_loop.integral_time",
            self.torque_loop.integral_time,
            1e-4,
            10.0,
        )?;
        self.wheel_sync.validate()?;
        self.observer.validate()?;
        self.envelope.validate()?;
        ParamError::range("max_wheel_angle_deg", self.max_wheel_angle_deg, 1.0, 3600.0)?;
        let e = &self.end_stop;
        // the stop zone (max_torque / stiffness) must fit inside the lock
        ParamError::range(
            "end_stop.stiffness_nm_per_deg",
            e.stiffness_nm_per_deg,
            self.envelope.max_torque / self.max_wheel_angle_deg,
            100.0,
        )?;
        ParamError::range(
            "end_stop.damping_nm_s_per_deg",
            e.damping_nm_s_per_deg,
            0.0,
            1.0,
        )?;
        ParamError::range("max_current", self.max_current, 1.0, MAX_PLAUSIBLE_CURRENT)?;
        self.hand_torque.validate()?;
        self.rack_force.validate()?;
        self.reference_model.validate()?;
        Ok(())
    }
}
