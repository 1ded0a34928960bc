//! The daemon's per-tick engine: the state machine, fault detection, and
//! the hand-off of telemetry and events to non-real-time consumers.
//!
//! States: `Init -> Ready -> Active -> (Fault | Stopping) -> Stopped`.
//! `Active` starts with a torque fade-in. `Fault` (latched) and `Stopping`
//! ramp the torque to zero within the envelope's ramp time, then disable
//! the motors and go to `Stopped`. Every transition carries a [`Reason`]
//! and is queued as an [`Event`].
//!
//! A tick ([`Engine::tick`]) never allocates, blocks, locks, formats text
//! or panics: backends are boxed once at construction, the queues are
//! `rtrb` wait-free ring buffers allocated at construction, and a full
//! queue drops the record and counts it.

use crate::backend::{BackendError, FrontAxleBackend, SteeringWheelBackend, WheelCommand};
use crate::config::DaemonConfig;
use sbw_control::{config::Actuation, envelope::Faults, Controller, Inputs, Outputs};

/// Loop states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// Built, backends not enabled.
    Init,
    /// Backends enabled, no torque yet.
    Ready,
    /// Running, fading the torque in and then at full authority.
    Active,
    /// A fault was latched: ramping to zero, then disabling.
    Fault,
    /// A clean stop was requested: ramping to zero, then disabling.
    Stopping,
    /// Motors disabled; the loop ends.
    Stopped,
}

/// Why a transition happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "reason", content = "detail")]
pub enum Reason {
    /// The backends were enabled.
    BackendsEnabled,
    /// The first tick ran: torque fades in.
    Started,
    /// A signal (SIGINT/SIGTERM) or the operator asked for a stop.
    StopRequested,
    /// The configured run time elapsed.
    DurationElapsed,
    /// The controller latched faults (the `Faults` bitset).
    ControllerFault(u16),
    /// Too many overruns.
    OverrunEscalation,
    /// The steering-wheel angle jumped further than the wheel can turn in
    /// one tick.
    AngleJump,
    /// The steering-wheel backend was lost.
    SteeringWheelLost,
    /// The front-axle backend was lost.
    FrontAxleLost,
    /// The torque reached zero after a ramp.
    RampComplete,
    /// A second signal: stop now, zero torque.
    ImmediateStop,
}

/// A state transition, for the log.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Event {
    /// Tick at which it happened.
    pub tick: u64,
    /// Old state.
    pub from: State,
    /// New state.
    pub to: State,
    /// Why.
    pub reason: Reason,
}

/// Timing of one tick, measured by the loop.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Timing {
    /// Wake-up latency past the deadline, ns.
    pub latency_ns: u64,
    /// Compute time of the previous tick, ns.
    pub compute_ns: u64,
    /// Deadlines skipped before this tick (a late wake-up is never made up).
    pub skipped: u64,
}

/// One tick's telemetry record (plain data, `Copy`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TelemetryRecord {
    /// Tick number.
    pub tick: u64,
    /// Simulated (loop) time, s: tick x period.
    pub t: f64,
    /// State code (`State as u8`).
    pub state: u8,
    /// Measured steering-wheel angle, rad.
    pub steering_angle: f64,
    /// Measured steering-wheel current, A.
    pub steering_current: f64,
    /// Front-axle state as read.
    pub front_axle: [f64; 7],
    /// Fade-in scale applied.
    pub torque_scale: f64,
    /// Controller outputs.
    pub control: Outputs,
    /// Timing of this tick.
    pub timing: Timing,
}

/// Counters kept by the engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Counters {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks skipped after late wake-ups.
    pub skipped: u64,
    /// Overruns (late wake-up or compute over budget).
    pub overruns: u64,
    /// Telemetry records dropped because the queue was full.
    pub telemetry_dropped: u64,
    /// Events dropped because the queue was full.
    pub events_dropped: u64,
}

/// What the loop should do after a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Keep going.
    Continue,
    /// The engine is stopped.
    Done,
}

/// The consumer ends of the engine's queues, for non-real-time threads.
pub struct Consumers {
    /// Per-tick telemetry.
    pub telemetry: rtrb::Consumer<TelemetryRecord>,
    /// State transitions.
    pub events: rtrb::Consumer<Event>,
}

/// The engine.
pub struct Engine {
    controller: Controller,
    wheel: Box<dyn SteeringWheelBackend>,
    axle: Box<dyn FrontAxleBackend>,
    actuation: Actuation,
    speed_kmh: f64,
    dt: f64,
    fade_ticks: f64,
    max_step: f64,
    state: State,
    tick: u64,
    active_since: u64,
    last_angle: Option<f64>,
    consecutive_overruns: u32,
    window_overruns: u32,
    window_start: u64,
    overrun: crate::config::OverrunConfig,
    stop_at_tick: Option<u64>,
    telemetry: rtrb::Producer<TelemetryRecord>,
    events: rtrb::Producer<Event>,
    counters: Counters,
    exit_reason: Option<Reason>,
}

/// Telemetry queue length: 4 s at 1 kHz.
pub const TELEMETRY_CAPACITY: usize = 4096;
/// Event queue length.
pub const EVENT_CAPACITY: usize = 256;

/// Why the engine could not be built.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// Controller design failed.
    #[error("controller: {0}")]
    Design(#[from] sbw_control::DesignError),
    /// A backend refused to enable.
    #[error("enabling the {side} backend: {error}")]
    Enable {
        /// Which side.
        side: &'static str,
        /// The error.
        error: BackendError,
    },
}

impl Engine {
    /// Designs the controller and takes the backends. `run_for` (s) stops
    /// the run cleanly after that long.
    pub fn new(
        cfg: &DaemonConfig,
        params: &sbw_model::Params,
        wheel: Box<dyn SteeringWheelBackend>,
        axle: Box<dyn FrontAxleBackend>,
        run_for: Option<f64>,
    ) -> Result<(Engine, Consumers), EngineError> {
        let dt = cfg.period_ms * 1e-3;
        let controller = Controller::new(params, &cfg.control, dt)?;
        let (tp, tc) = rtrb::RingBuffer::new(TELEMETRY_CAPACITY);
        let (ep, ec) = rtrb::RingBuffer::new(EVENT_CAPACITY);
        Ok((
            Engine {
                actuation: cfg.control.actuation,
                controller,
                wheel,
                axle,
                speed_kmh: cfg.speed_kmh,
                dt,
                fade_ticks: (cfg.fade_in_s / dt).max(1.0),
                max_step: cfg.faults.max_wheel_rate_deg_s.to_radians() * dt,
                state: State::Init,
                tick: 0,
                active_since: 0,
                last_angle: None,
                consecutive_overruns: 0,
                window_overruns: 0,
                window_start: 0,
                overrun: cfg.overrun.clone(),
                stop_at_tick: run_for.map(|s| (s / dt).round() as u64),
                telemetry: tp,
                events: ep,
                counters: Counters::default(),
                exit_reason: None,
            },
            Consumers {
                telemetry: tc,
                events: ec,
            },
        ))
    }

    /// The state.
    pub fn state(&self) -> State {
        self.state
    }

    /// Counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The reason of the last transition into `Fault`/`Stopping`/`Stopped`.
    pub fn exit_reason(&self) -> Option<Reason> {
        self.exit_reason
    }

    /// Whether the run ended on a fault.
    pub fn faulted(&self) -> bool {
        matches!(
            self.exit_reason,
            Some(
                Reason::ControllerFault(_)
                    | Reason::OverrunEscalation
                    | Reason::AngleJump
                    | Reason::SteeringWheelLost
                    | Reason::FrontAxleLost
            )
        )
    }

    /// The period, s.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    fn transition(&mut self, to: State, reason: Reason) {
        if self.state == to {
            return;
        }
        let e = Event {
            tick: self.tick,
            from: self.state,
            to,
            reason,
        };
        if self.events.push(e).is_err() {
            self.counters.events_dropped += 1;
        }
        if matches!(to, State::Fault | State::Stopping) {
            self.exit_reason = Some(reason);
        }
        self.state = to;
    }

    /// Latches a fault (from the loop or a tick).
    pub fn fault(&mut self, reason: Reason) {
        if matches!(self.state, State::Stopped | State::Fault) {
            return;
        }
        self.transition(State::Fault, reason);
    }

    /// Asks for a clean stop (ramp to zero, disable).
    pub fn request_stop(&mut self, reason: Reason) {
        if matches!(self.state, State::Init | State::Ready | State::Active) {
            self.transition(State::Stopping, reason);
        }
    }

    /// Stops now: zero torque, motors disabled.
    pub fn stop_now(&mut self) {
        let _ = self.wheel.write(WheelCommand::default());
        let _ = self.wheel.disable();
        let _ = self.axle.write(0.0);
        let _ = self.axle.disable();
        if self.exit_reason.is_none() {
            self.exit_reason = Some(Reason::ImmediateStop);
        }
        self.transition(State::Stopped, Reason::ImmediateStop);
    }

    /// Enables the backends: `Init -> Ready`.
    pub fn start(&mut self) -> Result<(), EngineError> {
        self.axle.enable().map_err(|error| EngineError::Enable {
            side: "front_axle",
            error,
        })?;
        self.wheel.enable().map_err(|error| EngineError::Enable {
            side: "steering_wheel",
            error,
        })?;
        self.transition(State::Ready, Reason::BackendsEnabled);
        Ok(())
    }

    /// Records a tick's timing against the overrun policy.
    pub fn account(&mut self, timing: &Timing) {
        let budget = (self.overrun.budget_us * 1e3) as u64;
        self.counters.skipped += timing.skipped;
        // late wake-up (with or without skipped deadlines), or the previous
        // tick's compute plus this wake-up's latency over budget
        let over = timing.skipped > 0 || timing.latency_ns + timing.compute_ns > budget;
        if self.tick >= self.window_start + self.overrun.window_ticks as u64 {
            self.window_start = self.tick;
            self.window_overruns = 0;
        }
        if over {
            // a stall counts once for the late tick and once for every
            // deadline it swallowed: a long stall (the drive holding its
            // last command all the while) escalates like that many overruns
            let n = 1 + timing.skipped.min(u32::MAX as u64) as u32;
            self.counters.overruns += n as u64;
            self.consecutive_overruns = self.consecutive_overruns.saturating_add(n);
            self.window_overruns = self.window_overruns.saturating_add(n);
            if self.consecutive_overruns >= self.overrun.consecutive
                || self.window_overruns > self.overrun.max_in_window
            {
                self.fault(Reason::OverrunEscalation);
            }
        } else {
            self.consecutive_overruns = 0;
        }
    }

    /// One period. Never allocates, blocks, locks, formats or panics.
    pub fn tick(&mut self, timing: Timing) -> Flow {
        if self.state == State::Stopped {
            return Flow::Done;
        }
        if self.state == State::Init {
            // not started: nothing may move
            return Flow::Continue;
        }
        if self.stop_at_tick.is_some_and(|n| self.tick >= n) {
            self.request_stop(Reason::DurationElapsed);
        }
        // sense
        let wheel = match self.wheel.read() {
            Ok(s) => s,
            Err(_) => {
                self.fault(Reason::SteeringWheelLost);
                self.stop_now();
                return Flow::Done;
            }
        };
        let fa = match self.axle.read() {
            Ok(x) => x,
            Err(_) => {
                self.fault(Reason::FrontAxleLost);
                [0.0; 7]
            }
        };
        if let Some(prev) = self.last_angle {
            if wheel.angle.is_finite() && (wheel.angle - prev).abs() > self.max_step {
                self.fault(Reason::AngleJump);
            }
        }
        if wheel.angle.is_finite() {
            self.last_angle = Some(wheel.angle);
        }
        if self.state == State::Ready {
            self.active_since = self.tick;
            self.transition(State::Active, Reason::Started);
        }
        let scale = if self.state == State::Active {
            (((self.tick - self.active_since) as f64 + 1.0) / self.fade_ticks).min(1.0)
        } else {
            1.0
        };
        let ramp = matches!(self.state, State::Fault | State::Stopping);
        let out = self.controller.step(&Inputs {
            steering_angle: wheel.angle,
            steering_current: wheel.current,
            front_axle: fa,
            speed_kmh: self.speed_kmh,
            ramp_down: ramp,
            torque_scale: scale,
        });
        let f = out.faults.0 & !Faults::RAMP_REQUESTED.0;
        if f != 0 {
            self.fault(Reason::ControllerFault(f));
        }
        // actuate
        let cmd = WheelCommand {
            torque: out.motor_torque,
            voltage: match self.actuation {
                Actuation::Voltage => out.steering_voltage,
                Actuation::Torque => 0.0,
            },
        };
        if self.wheel.write(cmd).is_err() {
            self.fault(Reason::SteeringWheelLost);
            self.stop_now();
            return Flow::Done;
        }
        if self.axle.write(out.front_axle_voltage).is_err() {
            self.fault(Reason::FrontAxleLost);
        }
        // telemetry
        let rec = TelemetryRecord {
            tick: self.tick,
            t: self.tick as f64 * self.dt,
            state: self.state as u8,
            steering_angle: wheel.angle,
            steering_current: wheel.current,
            front_axle: fa,
            torque_scale: scale,
            control: out,
            timing,
        };
        if self.telemetry.push(rec).is_err() {
            self.counters.telemetry_dropped += 1;
        }
        self.tick += 1;
        self.counters.ticks += 1;
        // ramp complete: disable and stop
        if ramp && out.motor_torque == 0.0 {
            let _ = self.wheel.disable();
            let _ = self.axle.write(0.0);
            let _ = self.axle.disable();
            self.transition(State::Stopped, Reason::RampComplete);
            return Flow::Done;
        }
        Flow::Continue
    }
}
