//! The per-tick controller: sanitizes the measured inputs, runs the
//! feedback-torque law, the schedule, the envelope, the torque loop, the
//! front-axle observer and wheel synchronization, in that order, in O(1),
//! without allocation or panics.
//!
//! It is split in two, so that a retuned design can replace the running one
//! at a tick boundary without losing what the filters and integrators have
//! learnt:
//! - [`Design`]: everything computed from the parameters and the
//!   configuration (gains, tables, filter coefficients, the observer's
//!   steady-state Kalman gain). Built off the real-time thread by
//!   [`Design::new`]; never changes while it runs.
//! - [`ControllerState`]: filter delays, integrators, the observer's
//!   estimate, the envelope's output, latched faults, the last good inputs.
//!   `Copy`, so a tick record can hold the state a step started from.
//!
//! The step reads only measured signals ([`Inputs`]): the steering-wheel
//! encoder and current, the front-axle motor encoder and current, and the
//! vehicle speed. Everything else the front axle needs (rack, road wheels,
//! road torque) comes from the observer.
//!
//! Replay: [`Controller::from_parts`] with a recorded design and state,
//! stepped with the recorded inputs, gives the recorded outputs to the bit.

use crate::{
    config::{Actuation, ControlConfig, Law, Scheduling},
    envelope::{Envelope, EnvelopeReport, EnvelopeState, Faults},
    feedback::{FeedbackDesign, FeedbackState, Terms},
    hand_torque::{self, HandTorque, HandTorqueDesign, HandTorqueError, HandTorqueObserver},
    lqr::LqrError,
    observer::{self, Estimate, Observer, ObserverDesign, ObserverError},
    rack_force::{RackForceDesign, RackForceState, RackForceTerms},
    reference_model::{ReferenceModelDesign, ReferenceModelState, ReferenceModelTerms},
    schedule::CELLS,
    torque_loop::{self, TorqueLoop, TorqueLoopGains},
    wheel_sync::{self, WheelSync, WheelSyncDesign, WheelSyncError, NX},
};
use core::fmt;
use nalgebra::SVector;
use sbw_model::{ParamError, Params};

/// Why the controller could not be designed, or a design not swapped in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DesignError {
    /// A parameter or configuration value is out of range.
    Param(ParamError),
    /// An LQR design failed; `stage` names which.
    Lqr {
        /// Which design: `torque_loop[i]`, `torque_loop.fixed`, `wheel_sync`.
        stage: &'static str,
        /// The failure.
        error: LqrError,
    },
    /// The wheel-sync equilibrium is singular.
    SingularEquilibrium,
    /// The front-axle observer could not be designed.
    Observer(ObserverError),
    /// The hand-torque observer could not be designed.
    HandTorque(HandTorqueError),
    /// A new design differs from the running one in something that cannot
    /// change while running (named: `period`, `actuation`,
    /// `front_axle_actuation`).
    Incompatible(&'static str),
}

impl fmt::Display for DesignError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DesignError::Param(e) => write!(f, "{e}"),
            DesignError::Lqr { stage, error } => write!(f, "LQR design `{stage}` failed: {error}"),
            DesignError::SingularEquilibrium => {
                f.write_str("wheel-sync design model has a singular equilibrium")
            }
            DesignError::Observer(e) => write!(f, "front-axle observer design failed: {e}"),
            DesignError::HandTorque(e) => write!(f, "hand-torque observer design failed: {e}"),
            DesignError::Incompatible(what) => write!(
                f,
                "the new design changes `{what}`, which cannot change while running"
            ),
        }
    }
}

impl core::error::Error for DesignError {}

impl From<ParamError> for DesignError {
    fn from(e: ParamError) -> Self {
        DesignError::Param(e)
    }
}

/// Physical range (magnitude) of the front-axle motor angle, rad: about 16
/// turns of the pinion, beyond any rack travel.
pub const MAX_AXLE_MOTOR_ANGLE: f64 = 100.0;

/// Longest gap between two steps, in periods, that the controller bridges
/// by sub-stepping its filters and predicting with its observer. A longer
/// gap (a stall, a long-stale sample) restarts the filters and the
/// observer from the new measurement instead: after that long their state
/// says nothing about the present.
pub const MAX_GAP_TICKS: u32 = 20;

/// What the engine knows of this tick's front-axle sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum AxleStatus {
    /// A new measurement.
    #[default]
    Fresh,
    /// No new measurement this tick (a late frame): the values are the last
    /// ones, held; the observer predicts instead of updating, and the feel
    /// law's current filter sees the held current.
    Stale,
    /// The front axle is lost or faulted: no estimate update, no command;
    /// the feel law's current filter sees the last good current, held
    /// (the torque ramps to zero anyway: a lost axle is a fault).
    Lost,
}

/// Front-axle measurements: what the road-wheel drive reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct AxleInputs {
    /// Motor encoder angle at the pinion, rad.
    pub motor_angle: f64,
    /// Measured motor current (Iq), A.
    pub motor_current: f64,
    /// Whether the values are new.
    pub status: AxleStatus,
}

/// Measurements for one tick: only what sensors measure.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Inputs {
    /// Steering-wheel angle from the encoder, rad.
    pub steering_angle: f64,
    /// Steering-wheel motor current i_a1, A.
    pub steering_current: f64,
    /// The front-axle drive's measurements.
    pub front_axle: AxleInputs,
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Periods since the previous step (1 normally; more after skipped
    /// deadlines or ticks without a fresh steering-wheel sample).
    pub elapsed_ticks: u32,
    /// Ramp the feedback torque to zero (stop, or a fault upstream).
    pub ramp_down: bool,
    /// Scale on the torque demand before the envelope, clamped to [0, 1]
    /// (the daemon's fade-in at start; 1 otherwise).
    pub torque_scale: f64,
}

impl Default for Inputs {
    fn default() -> Self {
        Inputs {
            steering_angle: 0.0,
            steering_current: 0.0,
            front_axle: AxleInputs::default(),
            speed_kmh: 0.0,
            elapsed_ticks: 1,
            ramp_down: false,
            torque_scale: 1.0,
        }
    }
}

/// Commands and diagnostics of one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Outputs {
    /// Torque for the steering-wheel motor after the envelope, Nm, motor
    /// sign (positive turns the wheel positive). Sent as is in torque mode.
    pub motor_torque: f64,
    /// Steering-wheel motor voltage (voltage mode; zero in torque mode), V.
    pub steering_voltage: f64,
    /// Front-axle motor command: volts with `front_axle_actuation =
    /// voltage`, Nm at the pinion with `torque`; zero when the front axle
    /// is lost.
    pub front_axle_command: f64,
    /// Road-wheel angle target `steering angle / ratio`, rad.
    pub road_wheel_target: f64,
    /// The target after wheel sync's reference filter, rad.
    pub road_wheel_reference: f64,
    /// The observer's front-axle estimate after this tick's measurement.
    pub estimate: Estimate,
    /// The terms of eq. (24).
    pub terms: Terms,
    /// What the envelope did.
    pub envelope: EnvelopeReport,
    /// Latched faults (cleared only by [`Controller::clear_faults`]).
    pub faults: Faults,
    /// The torque loop's voltage saturated.
    pub torque_loop_saturated: bool,
    /// The wheel-sync command saturated.
    pub wheel_sync_saturated: bool,
    /// The gap was longer than [`MAX_GAP_TICKS`]: filters and observer
    /// restarted from this tick's measurement.
    pub restarted: bool,
    /// The end stop's torque demand this tick, Nm, motor sign (zero away
    /// from the lock); included in `motor_torque`.
    #[cfg_attr(feature = "serde", serde(default))]
    pub end_stop: f64,
    /// The driver's estimated hand torque and the hands-off state (every
    /// law; the `paper` law does not read them).
    #[cfg_attr(feature = "serde", serde(default))]
    pub hand_torque: HandTorque,
    /// The `rack_force` law's terms (zero under the `paper` law); its
    /// `tau_total` is the demand then, and `terms` the paper law's, not
    /// used.
    #[cfg_attr(feature = "serde", serde(default))]
    pub rack_force: RackForceTerms,
    /// The `reference_model` law's terms (zero under the other laws); its
    /// `tau_total` is the demand then.
    #[cfg_attr(feature = "serde", serde(default))]
    pub reference_model: ReferenceModelTerms,
}

/// Everything designed from the parameters and the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Design {
    cfg: ControlConfig,
    params: Params,
    dt: f64,
    law: FeedbackDesign,
    loops: [TorqueLoopGains; CELLS],
    fixed_loop: TorqueLoopGains,
    sync: WheelSyncDesign,
    observer: ObserverDesign,
    envelope: Envelope,
    hand: HandTorqueDesign,
    rack: RackForceDesign,
    reference: ReferenceModelDesign,
}

fn lqr_err(stage: &'static str) -> impl Fn(LqrError) -> DesignError {
    move |error| DesignError::Lqr { stage, error }
}

impl Design {
    /// Validates and designs everything for plant `params` at period `dt`.
    /// All design work (Riccati solves, discretization) happens here.
    pub fn new(params: &Params, cfg: &ControlConfig, dt: f64) -> Result<Self, DesignError> {
        params.validate()?;
        cfg.validate()?;
        ParamError::range("period", dt, 1e-5, 0.05)?;
        let sw = &params.steering_wheel;
        const STAGES: [&str; CELLS] = ["torque_loop[0]", "torque_loop[1]", "torque_loop[2]"];
        let mut loops =
            [torque_loop::design(sw, dt, 1.0, 0.01).map_err(lqr_err(STAGES[0]))?; CELLS];
        for (i, l) in loops.iter_mut().enumerate() {
            *l = torque_loop::design(
                sw,
                dt,
                cfg.schedule.cells[i].max_torque_error,
                cfg.torque_loop.integral_time,
            )
            .map_err(lqr_err(STAGES[i]))?;
        }
        let fixed_loop = torque_loop::design(
            sw,
            dt,
            cfg.fixed.max_torque_error,
            cfg.torque_loop.integral_time,
        )
        .map_err(lqr_err("torque_loop.fixed"))?;
        // the road-torque dead band, not given, from the preset's friction:
        // checked as a given value would be (a preset whose friction is
        // beyond its range must set it)
        let sync_tuning = wheel_sync::resolve_deadband(
            &cfg.wheel_sync,
            params.friction.rack.coulomb,
            params.front_axle.steering_arm,
        );
        sync_tuning.validate()?;
        let sync = wheel_sync::design(
            &params.front_axle,
            &params.vehicle,
            &params.tire,
            &sync_tuning,
            cfg.front_axle_actuation,
            dt,
        )
        .map_err(|e| match e {
            WheelSyncError::Lqr(error) => DesignError::Lqr {
                stage: "wheel_sync",
                error,
            },
            WheelSyncError::SingularEquilibrium => DesignError::SingularEquilibrium,
        })?;
        let observer = observer::design(&params.front_axle, &cfg.observer, dt)
            .map_err(DesignError::Observer)?;
        let law = FeedbackDesign::new(
            cfg.torque_map,
            cfg.compensation,
            sw.motor_constant,
            params.front_axle.motor.motor_constant,
            cfg.current_filter_hz,
            cfg.signed_rms_time,
            dt,
        )?;
        let hand = hand_torque::design(sw, &cfg.hand_torque, dt).map_err(|e| match e {
            HandTorqueError::Param(p) => DesignError::Param(p),
            e => DesignError::HandTorque(e),
        })?;
        let rack = RackForceDesign::new(cfg.rack_force, params.steering_ratio, dt)?;
        let reference = ReferenceModelDesign::new(
            cfg.reference_model,
            params.eps,
            &params.friction.rack,
            params.front_axle.steering_arm,
            dt,
            cfg.law == Law::ReferenceModel,
        )?;
        Ok(Design {
            cfg: *cfg,
            params: *params,
            dt,
            law,
            loops,
            fixed_loop,
            sync,
            observer,
            envelope: Envelope::new(cfg.envelope, dt)?,
            hand,
            rack,
            reference,
        })
    }

    /// The hand-torque observer design.
    pub fn hand_torque_design(&self) -> &HandTorqueDesign {
        &self.hand
    }

    /// The `reference_model` law's design.
    pub fn reference_model_design(&self) -> &ReferenceModelDesign {
        &self.reference
    }

    /// The `rack_force` law's design.
    pub fn rack_force_design(&self) -> &RackForceDesign {
        &self.rack
    }

    /// The configuration.
    pub fn config(&self) -> &ControlConfig {
        &self.cfg
    }

    /// The plant parameters designed for.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The period, s.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The torque-loop designs, one per Table 4 cell.
    pub fn torque_loop_designs(&self) -> &[TorqueLoopGains; CELLS] {
        &self.loops
    }

    /// The torque-loop design used with fixed gains.
    pub fn fixed_torque_loop_design(&self) -> &TorqueLoopGains {
        &self.fixed_loop
    }

    /// The wheel-sync design.
    pub fn wheel_sync_design(&self) -> &WheelSyncDesign {
        &self.sync
    }

    /// The observer design.
    pub fn observer_design(&self) -> &ObserverDesign {
        &self.observer
    }

    /// The envelope (parameters and limits).
    pub fn envelope(&self) -> &Envelope {
        &self.envelope
    }

    /// The front-axle command limit: the supply voltage in voltage mode,
    /// the torque limit in torque mode.
    pub fn front_axle_limit(&self) -> f64 {
        self.sync.command_limit()
    }
}

/// The controller's state: what a step reads and writes besides its inputs
/// (dynamic values only: every coefficient is the design's).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ControllerState {
    law: FeedbackState,
    torque_loop: TorqueLoop,
    sync: WheelSync,
    observer: Observer,
    envelope: EnvelopeState,
    faults: Faults,
    last_good: Inputs,
    stepped: bool,
    axle_command: f64,
    #[cfg_attr(feature = "serde", serde(default))]
    hand: HandTorqueObserver,
    #[cfg_attr(feature = "serde", serde(default))]
    rack: RackForceState,
    #[cfg_attr(feature = "serde", serde(default))]
    reference: ReferenceModelState,
}

impl ControllerState {
    /// The state at rest for `design`: filters unprimed, integrators zero,
    /// no torque, no fault.
    pub fn new(design: &Design) -> Self {
        ControllerState {
            law: FeedbackState::default(),
            torque_loop: TorqueLoop::default(),
            sync: WheelSync::default(),
            observer: Observer::default(),
            envelope: design.envelope.state(),
            faults: Faults::NONE,
            last_good: Inputs::default(),
            stepped: false,
            axle_command: 0.0,
            hand: HandTorqueObserver::default(),
            rack: RackForceState::default(),
            reference: ReferenceModelState::default(),
        }
    }

    /// Latched faults.
    pub fn faults(&self) -> Faults {
        self.faults
    }

    /// The observer's present estimate.
    pub fn estimate(&self) -> Estimate {
        self.observer.estimate()
    }

    /// The hand-torque observer's present output.
    pub fn hand_torque(&self) -> HandTorque {
        self.hand.output()
    }

    /// The envelope's present output, Nm.
    pub fn torque(&self) -> f64 {
        self.envelope.output()
    }
}

/// The controller: a design and the state it runs.
#[derive(Debug, Clone, Copy)]
pub struct Controller {
    design: Design,
    state: ControllerState,
    last: Outputs,
    /// The front-axle observer's `Ad x` from the last step, for the next
    /// (`Observer::advance_cached`): derived from the design and the state,
    /// so not part of either; emptied whenever one of them is replaced or
    /// the observer reset.
    observer_ad_x: Option<SVector<f64, { observer::NO }>>,
}

impl Controller {
    /// Validates and designs everything for plant `params` at period `dt`;
    /// the state starts at rest.
    pub fn new(params: &Params, cfg: &ControlConfig, dt: f64) -> Result<Self, DesignError> {
        Ok(Controller::from_design(Design::new(params, cfg, dt)?))
    }

    /// A controller at rest running `design`.
    pub fn from_design(design: Design) -> Self {
        let state = ControllerState::new(&design);
        Controller::from_parts(design, state)
    }

    /// A controller running `design` from `state` (replay: a recorded
    /// state and the recorded inputs reproduce the recorded outputs).
    ///
    /// The state holds dynamic values only (every coefficient is the
    /// design's), so a replay runs the design it is given, whatever design
    /// the state was recorded under.
    pub fn from_parts(design: Design, state: ControllerState) -> Self {
        Controller {
            design,
            state,
            last: Outputs::default(),
            observer_ad_x: None,
        }
    }

    /// The design in use.
    pub fn design(&self) -> &Design {
        &self.design
    }

    /// The state (before the next step).
    pub fn state(&self) -> &ControllerState {
        &self.state
    }

    /// Replaces the design at a tick boundary, keeping the state: filters,
    /// integrators, the observer's estimate and the envelope's output carry
    /// over, so the torque continues from where it was (the envelope still
    /// slews any change). Refused when the new design changes the period or
    /// an actuation mode. Returns the old design.
    pub fn swap_design(&mut self, new: Design) -> Result<Design, DesignError> {
        let old = &self.design;
        if new.dt != old.dt {
            return Err(DesignError::Incompatible("period"));
        }
        if new.cfg.actuation != old.cfg.actuation {
            return Err(DesignError::Incompatible("actuation"));
        }
        if new.cfg.front_axle_actuation != old.cfg.front_axle_actuation {
            return Err(DesignError::Incompatible("front_axle_actuation"));
        }
        self.observer_ad_x = None;
        Ok(core::mem::replace(&mut self.design, new))
    }

    /// The configuration in use.
    pub fn config(&self) -> &ControlConfig {
        &self.design.cfg
    }

    /// The period, s.
    pub fn dt(&self) -> f64 {
        self.design.dt
    }

    /// The torque-loop designs, one per Table 4 cell.
    pub fn torque_loop_designs(&self) -> &[TorqueLoopGains; CELLS] {
        &self.design.loops
    }

    /// The torque-loop design used with fixed gains.
    pub fn fixed_torque_loop_design(&self) -> &TorqueLoopGains {
        &self.design.fixed_loop
    }

    /// The wheel-sync design.
    pub fn wheel_sync_design(&self) -> &WheelSyncDesign {
        &self.design.sync
    }

    /// The envelope (parameters, limits and present output).
    pub fn envelope(&self) -> Envelope {
        self.design.envelope.with_state(self.state.envelope)
    }

    /// Last outputs.
    pub fn last(&self) -> &Outputs {
        &self.last
    }

    /// Latched faults.
    pub fn faults(&self) -> Faults {
        self.state.faults
    }

    /// Clears latched faults (an operator action, never automatic) and
    /// restarts every filter, integrator and the observer from rest, so
    /// nothing of the faulty period survives. The torque restarts from zero.
    pub fn clear_faults(&mut self) {
        let s = &mut self.state;
        s.faults = Faults::NONE;
        s.law.reset();
        s.torque_loop.reset();
        s.sync.reset();
        s.observer.reset();
        s.envelope.reset();
        s.hand.reset();
        s.rack.reset();
        s.reference.reset();
        self.observer_ad_x = None;
    }

    /// One period. O(1) (at most [`MAX_GAP_TICKS`] filter sub-steps),
    /// allocation-free, panic-free; every output finite.
    pub fn step(&mut self, raw: &Inputs) -> Outputs {
        *self.step_in_place(raw)
    }

    /// [`Controller::step`], the outputs left in place ([`Controller::last`])
    /// and lent instead of copied out: for a caller that copies them once
    /// into its own record (the engine). The same computation.
    pub fn step_in_place(&mut self, raw: &Inputs) -> &Outputs {
        let d = &self.design;
        let s = &mut self.state;
        let prev = s.last_good;
        let inp = sanitize(d, s, raw);
        let n = raw.elapsed_ticks.max(1);
        let restarted = s.stepped && n > MAX_GAP_TICKS;
        let ad_x = &mut self.observer_ad_x;
        if restarted {
            s.law.reset();
            s.observer.reset();
            *ad_x = None;
            s.hand.reset();
            s.rack.reset();
            s.reference.reset();
            // the re-primed observer's road torque: the feed-forward's
            // filter starts at it, not from the value before the gap
            s.sync.restart_road_torque();
        }
        // sub-steps that bridge a gap (none on a first step or a restart)
        let sub = if !s.stepped || restarted { 1 } else { n };
        let elapsed = d.dt * sub as f64;
        s.stepped = true;
        let v = inp.speed_kmh.clamp(0.0, 300.0);
        let sched = d.cfg.schedule.at(v, inp.steering_angle.to_degrees());
        let (k_feel, gains) = match d.cfg.scheduling {
            Scheduling::Table4 => {
                let a = &d.loops[sched.lower];
                let b = &d.loops[sched.lower + 1];
                let mut g = *a;
                g.k_i = a.k_i + sched.w * (b.k_i - a.k_i);
                g.k_z = a.k_z + sched.w * (b.k_z - a.k_z);
                (sched.k_feel, g)
            }
            Scheduling::Fixed => (d.cfg.fixed.k_feel, d.fixed_loop),
        };
        // the law's filters see the measurements between the two samples
        // linearly interpolated (a gap of n periods is not one period of
        // motion); the last sub-step is this tick's sample
        let axle_fresh = inp.front_axle.status == AxleStatus::Fresh;
        for k in 1..sub {
            let w = k as f64 / sub as f64;
            let lerp = |a: f64, b: f64| a + w * (b - a);
            let angle = lerp(prev.steering_angle, inp.steering_angle);
            let dk = s.law.derivatives(&d.law, angle);
            s.law.step(
                &d.law,
                &dk,
                angle,
                v,
                lerp(prev.steering_current, inp.steering_current),
                if axle_fresh {
                    lerp(prev.front_axle.motor_current, inp.front_axle.motor_current)
                } else {
                    inp.front_axle.motor_current
                },
                k_feel,
            );
        }
        // the driver's hand torque: the steering-wheel sample's current and
        // angle; the periods of a gap predicted with the current
        // interpolated as for the law's filters
        for k in 1..sub {
            let w = k as f64 / sub as f64;
            let i = prev.steering_current + w * (inp.steering_current - prev.steering_current);
            s.hand.step(&d.hand, i, inp.steering_angle, false);
        }
        let hand = s
            .hand
            .step(&d.hand, inp.steering_current, inp.steering_angle, true);
        // front axle (before the law: the rack_force law reads its road
        // torque; nothing here depends on the law): the observer turns the motor encoder and current into
        // the full mechanical state and the road torque
        let k2 = d.params.front_axle.motor.motor_constant;
        let torque_now = k2 * inp.front_axle.motor_current;
        let torque_prev = k2 * prev.front_axle.motor_current;
        // with torque actuation the torque over the period since the sample
        // is our own last command, known better than the (older) sample;
        // with voltage actuation the sample's torque is held
        // (the drive's own position loop: its torque, the measured one)
        let hold = match d.cfg.front_axle_actuation {
            Actuation::Torque if !d.cfg.observer.drive_loop => s.axle_command,
            _ => torque_now,
        };
        let (estimate, usable) = match inp.front_axle.status {
            AxleStatus::Fresh => {
                for _ in 1..sub {
                    s.observer
                        .advance_cached(&d.observer, torque_prev, None, hold, ad_x);
                }
                let e = s.observer.advance_cached(
                    &d.observer,
                    torque_now,
                    Some(inp.front_axle.motor_angle),
                    hold,
                    ad_x,
                );
                (e, true)
            }
            AxleStatus::Stale if s.observer.is_primed() => {
                let mut e = s.observer.estimate();
                for _ in 0..sub {
                    e = s
                        .observer
                        .advance_cached(&d.observer, torque_prev, None, hold, ad_x);
                }
                (e, true)
            }
            _ => (s.observer.estimate(), false),
        };
        let dr = s.law.derivatives(&d.law, inp.steering_angle);
        let mut terms = s.law.step(
            &d.law,
            &dr,
            inp.steering_angle,
            v,
            inp.steering_current,
            inp.front_axle.motor_current,
            k_feel,
        );
        if !terms.tau_total.is_finite() {
            s.faults.insert(Faults::NON_FINITE);
            terms.tau_total = 0.0;
        }
        let mut rack = RackForceTerms::default();
        let mut reference = ReferenceModelTerms::default();
        let mut demand = terms.tau_total;
        match d.cfg.law {
            Law::Paper => {}
            Law::RackForce => {
                rack = s.rack.step(
                    &d.rack,
                    estimate.road_torque,
                    inp.steering_angle,
                    dr.rate,
                    v,
                    hand.hands_off,
                    sub,
                );
                if !rack.tau_total.is_finite() {
                    s.faults.insert(Faults::NON_FINITE);
                    rack.tau_total = 0.0;
                }
                demand = rack.tau_total;
            }
            Law::ReferenceModel => {
                // the rendered torsion bar is stiff (115 Nm/rad on the
                // presets: 0.36 Nm a count of a 2000-count encoder), so
                // it is driven by the hand-torque observer's angle and
                // rate, not the raw sample's counts
                let (angle, rate) = s
                    .hand
                    .angle_and_rate()
                    .unwrap_or((inp.steering_angle, dr.rate));
                reference =
                    s.reference
                        .step(&d.reference, estimate.road_torque, angle, rate, v, elapsed);
                if !reference.tau_total.is_finite() {
                    s.faults.insert(Faults::NON_FINITE);
                    reference.tau_total = 0.0;
                }
                demand = reference.tau_total;
            }
        }
        if inp.ramp_down {
            s.faults.insert(Faults::RAMP_REQUESTED);
        }
        let ramp = !s.faults.is_empty();
        let scale = if raw.torque_scale.is_finite() {
            raw.torque_scale.clamp(0.0, 1.0)
        } else {
            0.0
        };
        // the end stop is not faded in: it holds from the first tick
        let stop = end_stop(d, inp.steering_angle, dr.rate);
        let (motor_torque, env) =
            s.envelope
                .step_with_hold(&d.envelope, -demand * scale, stop, v, ramp);
        let sw = &d.params.steering_wheel;
        let (steering_voltage, tl_sat) = match d.cfg.actuation {
            Actuation::Voltage => s.torque_loop.step(
                &gains,
                sw,
                elapsed,
                motor_torque,
                inp.steering_current,
                dr.rate,
            ),
            Actuation::Torque => (0.0, false),
        };
        let target = inp.steering_angle / d.params.steering_ratio;
        let (fa_cmd, ws_sat) = if usable {
            let x: SVector<f64, NX> = estimate.front_axle_state(inp.front_axle.motor_current);
            s.sync.step_with_road_torque(
                &d.sync,
                &x,
                target,
                v,
                d.front_axle_limit(),
                elapsed,
                Some(estimate.road_torque),
            )
        } else {
            (0.0, false)
        };
        let finite_or_zero = |v: f64| if v.is_finite() { v } else { 0.0 };
        s.axle_command = finite_or_zero(fa_cmd);
        self.last = Outputs {
            motor_torque,
            steering_voltage: finite_or_zero(steering_voltage),
            front_axle_command: finite_or_zero(fa_cmd),
            road_wheel_target: target,
            road_wheel_reference: s.sync.reference(),
            estimate,
            terms,
            envelope: env,
            faults: s.faults,
            torque_loop_saturated: tl_sat,
            wheel_sync_saturated: ws_sat,
            restarted,
            end_stop: stop,
            hand_torque: hand,
            rack_force: rack,
            reference_model: reference,
        };
        &self.last
    }
}

/// The virtual end stop's torque demand, Nm, motor sign, at the (clamped)
/// steering angle `angle` and rate `rate`, rad and rad/s: zero until
/// `max_torque / stiffness` before the lock; inside, a spring that reaches
/// `max_torque` at the lock plus a damper on the rate towards the lock
/// (both push towards centre, never away from it). Finite for finite
/// inputs; zero when disabled.
pub fn end_stop(d: &Design, angle: f64, rate: f64) -> f64 {
    let e = &d.cfg.end_stop;
    if !e.enabled {
        return 0.0;
    }
    let deg = 180.0 / core::f64::consts::PI;
    let max = d.cfg.envelope.max_torque;
    let lock = d.cfg.max_wheel_angle_deg / deg;
    let begin = lock - max / (e.stiffness_nm_per_deg * deg);
    let excess = libm::fabs(angle) - begin;
    if excess.is_nan() || excess <= 0.0 {
        return 0.0;
    }
    // the spring as a fraction of the zone: exactly max_torque at the lock
    let spring = max * (excess / (lock - begin));
    let c = e.damping_nm_s_per_deg * deg;
    // the damper resists motion towards the lock only: on the way back it
    // would push away from centre (and the filtered rate lags a reversal)
    let rate = if rate.is_finite() && rate * angle > 0.0 {
        rate
    } else {
        0.0
    };
    -libm::copysign(spring, angle) - c * rate
}

/// Checks and sanitizes inputs: a non-finite value is replaced by the last
/// good one and raises [`Faults::NON_FINITE`]; a finite value outside its
/// physical range is clamped to it and raises [`Faults::OUT_OF_RANGE`],
/// except the steering angle, which is clamped to the lock without a fault
/// (the end stop holds it; [`end_stop`]). A
/// front-axle sample that is not fresh is replaced by the last good one
/// without a fault (its status says so). Only sanitized values reach the
/// filters, the observer and the integrators, so one wild sample cannot
/// poison their state.
fn sanitize(d: &Design, s: &mut ControllerState, i: &Inputs) -> Inputs {
    let mut out = *i;
    let mut fault = Faults::NONE;
    let mut fix = |v: &mut f64, good: f64, lo: f64, hi: f64| {
        if !v.is_finite() {
            *v = good;
            fault.insert(Faults::NON_FINITE);
        } else if *v < lo || *v > hi {
            *v = v.clamp(lo, hi);
            fault.insert(Faults::OUT_OF_RANGE);
        }
    };
    let g = s.last_good;
    let max_angle = d.cfg.max_wheel_angle_deg.to_radians();
    let max_i = d.cfg.max_current;
    // the steering angle beyond the lock is clamped without a fault: the
    // end stop holds the wheel there (a jump is the engine's AngleJump)
    if out.steering_angle.is_finite() {
        out.steering_angle = out.steering_angle.clamp(-max_angle, max_angle);
    }
    fix(
        &mut out.steering_angle,
        g.steering_angle,
        -max_angle,
        max_angle,
    );
    fix(&mut out.steering_current, g.steering_current, -max_i, max_i);
    fix(&mut out.speed_kmh, g.speed_kmh, 0.0, 300.0);
    if out.front_axle.status == AxleStatus::Fresh {
        fix(
            &mut out.front_axle.motor_angle,
            g.front_axle.motor_angle,
            -MAX_AXLE_MOTOR_ANGLE,
            MAX_AXLE_MOTOR_ANGLE,
        );
        fix(
            &mut out.front_axle.motor_current,
            g.front_axle.motor_current,
            -max_i,
            max_i,
        );
    } else {
        out.front_axle.motor_angle = g.front_axle.motor_angle;
        out.front_axle.motor_current = g.front_axle.motor_current;
    }
    s.faults.insert(fault);
    s.last_good = out;
    out
}
