//! A simulated run for studies: the daemon's own [`Engine`] and periodic
//! loop ([`sbw_hil::daemon::run_loop`]) on the simulated clock, over the
//! simulated drives (plant models, realistic sensors, the virtual driver),
//! with the EPS reference driven by the same driver motion alongside (and,
//! after a `release` profile lets go, hands off: the EPS wheel returns by
//! itself, its angle in [`TickRecord::eps`]`.wheel_angle`). There
//! is no second closed loop: what a scenario shows is what the daemon does,
//! state machine, handshake and fade-in included.
//!
//! Each tick gives a [`TickRecord`]: the engine's own record (measured
//! samples, controller inputs and outputs) joined with what the simulated
//! plant really did (the truth no sensor measures, for metrics and plots).
//!
//! Deterministic: the same parameters and profile give bit-identical
//! records (plain `f64` arithmetic in a fixed order, `libm`, seeded noise,
//! no clock, no threads).

use sbw_control::{ControlConfig, Design, DesignError, Outputs};
use sbw_hil::{
    backend::sim::{
        driver::{DriverParams, Profile},
        SimAxle, SimWheel,
    },
    clock::SimClock,
    config::{HealthConfig, OverrunConfig, SimConfig},
    daemon::{run_loop, LoopStats, UntilTick},
    engine::{Consumers, Engine, EngineError, EngineSettings, Reason, State},
    inject::{InjectClock, Injector, Plan, Target},
};
use sbw_model::{
    eps::{EpsOutputs, EpsReference},
    plant::{Operating, RoadWheelOutputs},
    ParamError, Params, StepError,
};

/// Simulation options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    /// Vehicle speed, km/h.
    pub speed_kmh: f64,
    /// Road friction.
    pub mu: f64,
    /// Period, s.
    pub dt: f64,
    /// The simulated drives' sensors.
    pub sensors: SimConfig,
    /// The virtual driver.
    pub driver: DriverParams,
    /// Whether to run the EPS reference alongside.
    pub eps: bool,
    /// Faults injected into the drives and the clock (none by default).
    pub inject: Plan,
}

impl SimOptions {
    /// Options with the daemon's default (realistic) sensors.
    pub fn new(speed_kmh: f64, mu: f64, dt: f64) -> SimOptions {
        SimOptions {
            speed_kmh,
            mu,
            dt,
            sensors: SimConfig::default(),
            driver: DriverParams::default(),
            eps: false,
            inject: Plan::default(),
        }
    }

    /// Ideal sensors: exact angles and currents, no delay (for closed-form
    /// checks).
    pub fn ideal_sensors(mut self) -> SimOptions {
        for s in [
            &mut self.sensors.steering_wheel,
            &mut self.sensors.front_axle,
        ] {
            s.sensors.encoder_counts = 0;
            s.sensors.current_noise_a = 0.0;
            s.sensors.delay_ticks = 0;
        }
        self
    }
}

/// One period's record.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickRecord {
    /// Simulated time at the end of the period, s.
    pub t: f64,
    /// Driver's angle reference, rad (0 in hand-torque mode).
    pub angle_ref: f64,
    /// True steering-wheel angle, rad.
    pub steering_angle: f64,
    /// True steering-wheel rate, rad/s.
    pub steering_rate: f64,
    /// True steering-wheel motor current, A.
    pub steering_current: f64,
    /// Driver's hand torque, Nm.
    pub hand_torque: f64,
    /// Controller outputs (default while the drives enable).
    pub control: Outputs,
    /// Road-wheel plant outputs (the truth).
    pub road: RoadWheelOutputs,
    /// True road-wheel rate, rad/s.
    pub road_wheel_rate: f64,
    /// EPS reference outputs (zero when disabled); `eps.wheel_angle` is
    /// the EPS steering-wheel angle (the driver's, or its own after a
    /// release).
    pub eps: EpsOutputs,
    /// Engine state (`State as u8`).
    pub state: u8,
}

/// Why a simulation could not be built or run.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A parameter is out of range.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The controller design failed.
    #[error("controller design: {0}")]
    Design(DesignError),
    /// The engine could not be built or started.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// The EPS reference refused a step.
    #[error("EPS reference step at t = {t} s: {error}")]
    Step {
        /// When.
        t: f64,
        /// What.
        error: StepError,
    },
    /// The engine stopped on a fault before the run's end.
    #[error("the engine stopped on a fault at t = {t} s: {reason}")]
    Fault {
        /// When.
        t: f64,
        /// Why.
        reason: Reason,
    },
}

/// A simulation in progress.
pub struct Simulation {
    engine: Engine<Injector<SimWheel>, Injector<SimAxle>>,
    consumers: Consumers,
    clock: InjectClock<SimClock>,
    stats: Box<LoopStats>,
    eps: Option<EpsReference>,
    dt: f64,
    events: Vec<sbw_hil::telemetry::Event>,
}

impl Simulation {
    /// Builds the drives and the engine, and asks the drives to enable.
    pub fn new(
        params: &Params,
        cfg: &ControlConfig,
        profile: Profile,
        opts: SimOptions,
    ) -> Result<Simulation, SimError> {
        let design = Design::new(params, cfg, opts.dt).map_err(SimError::Design)?;
        Simulation::with_design(design, profile, opts)
    }

    /// As [`Simulation::new`] with a ready design.
    pub fn with_design(
        design: Design,
        profile: Profile,
        opts: SimOptions,
    ) -> Result<Simulation, SimError> {
        let params = *design.params();
        let wheel = SimWheel::new(
            &params,
            profile,
            opts.driver,
            opts.sensors.steering_wheel.drive(),
            opts.dt,
        )?;
        let axle = SimAxle::new(
            &params,
            opts.speed_kmh,
            opts.mu,
            opts.sensors.front_axle.drive(),
            opts.dt,
        )?;
        let settings = EngineSettings {
            dt: opts.dt,
            speed_kmh: opts.speed_kmh,
            // studies measure the law, not the start-up: full authority
            // from the first active tick
            fade_in_s: 0.0,
            max_wheel_rate: sbw_hil::config::DEFAULT_MAX_WHEEL_RATE_DEG_S.to_radians(),
            // the daemon's policy: the simulated clock is never late unless
            // a run injects a stall or overruns, and then it reacts as the
            // daemon does
            overrun: OverrunConfig::default(),
            health: HealthConfig::default(),
            wheel_thresholds: HealthConfig::default().thresholds(),
            axle_thresholds: HealthConfig::default().thresholds(),
            run_for: None,
            axle_position: false,
            // no queue: the hook reads the engine's last record in place
            record_capacity: 0,
            // no publisher: a study publishes nothing
            publish_capacity: 0,
        };
        let wheel = Injector::new(wheel, &opts.inject, Target::SteeringWheel);
        let axle = Injector::new(axle, &opts.inject, Target::FrontAxle);
        let (mut engine, consumers) = Engine::new(design, settings, wheel, axle)?;
        engine.start()?;
        let op = Operating {
            speed: sbw_model::kmh_to_ms(opts.speed_kmh),
            mu: opts.mu,
        };
        let eps = if opts.eps {
            Some(EpsReference::new(
                params.eps,
                params.vehicle,
                params.tire,
                op,
                opts.dt,
            )?)
        } else {
            None
        };
        Ok(Simulation {
            engine,
            consumers,
            clock: InjectClock::new(SimClock::new(), &opts.inject),
            stats: Box::default(),
            eps,
            dt: opts.dt,
            events: Vec::new(),
        })
    }

    /// The engine (controller, drives, counters).
    pub fn engine(&self) -> &Engine<Injector<SimWheel>, Injector<SimAxle>> {
        &self.engine
    }

    /// Runs `ticks` ticks of the daemon's loop, calling `f` with each
    /// tick's record and the engine's own record. Fails if the engine
    /// stops on a fault.
    pub fn run_with(
        &mut self,
        ticks: u64,
        mut f: impl FnMut(&TickRecord, &sbw_hil::telemetry::TickRecord),
    ) -> Result<(), SimError> {
        let dt = self.dt;
        let mut eps_err = None;
        let eps = &mut self.eps;
        run_loop(
            &mut self.engine,
            &mut self.clock,
            &UntilTick(core::cell::Cell::new(0), ticks),
            &self.stats,
            &mut |e: &Engine<Injector<SimWheel>, Injector<SimAxle>>| {
                let Some(rec) = e.last_record() else {
                    return;
                };
                let w = e.wheel().inner().truth();
                let a = e.axle().inner().truth();
                let t = (rec.tick + 1) as f64 * dt;
                // after a release the EPS reference runs hands off too:
                // its wheel is then a state of its own (`eps.wheel_angle`)
                let eps_out = match eps.as_mut() {
                    Some(r) => match if w.released {
                        r.step_hands_off()
                    } else {
                        r.step(w.motion)
                    } {
                        Ok(o) => o,
                        Err(error) => {
                            eps_err.get_or_insert(SimError::Step { t, error });
                            EpsOutputs::default()
                        }
                    },
                    None => EpsOutputs::default(),
                };
                let out = TickRecord {
                    t,
                    angle_ref: w.angle_ref,
                    steering_angle: w.angle,
                    steering_rate: w.rate,
                    steering_current: w.current,
                    hand_torque: w.hand_torque,
                    control: rec.outputs,
                    road: a.road,
                    road_wheel_rate: a.road_wheel_rate,
                    eps: eps_out,
                    state: rec.state_after,
                };
                f(&out, rec);
            },
        );
        // the transitions are the engine's business here (a fault ends
        // the run below); drain them so the queue never fills
        while let Ok(e) = self.consumers.events.pop() {
            self.events.push(e);
        }
        if let Some(e) = eps_err {
            return Err(e);
        }
        if self.engine.faulted() || self.engine.state() == State::Stopped {
            let reason = self.engine.exit_reason().unwrap_or(Reason::ImmediateStop);
            return Err(SimError::Fault {
                t: self.engine.tick_count() as f64 * dt,
                reason,
            });
        }
        Ok(())
    }

    /// The transitions so far (taken: each is returned once). The engine's
    /// queue holds the last 256 of each `run_with`.
    pub fn take_events(&mut self) -> Vec<sbw_hil::telemetry::Event> {
        core::mem::take(&mut self.events)
    }

    /// Runs `ticks` ticks and returns their records.
    pub fn run(&mut self, ticks: u64) -> Result<Vec<TickRecord>, SimError> {
        let mut v = Vec::with_capacity(ticks as usize);
        self.run_with(ticks, |r, _| v.push(*r))?;
        Ok(v)
    }

    /// Runs `ticks` ticks and returns the last record.
    pub fn run_last(&mut self, ticks: u64) -> Result<TickRecord, SimError> {
        let mut last = TickRecord::default();
        self.run_with(ticks, |r, _| last = *r)?;
        Ok(last)
    }
}
