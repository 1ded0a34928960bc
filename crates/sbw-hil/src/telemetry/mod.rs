//! What leaves the real-time thread: the per-tick [`TickRecord`] and the
//! state-transition [`Event`]s, pushed by the engine into preallocated
//! wait-free queues (`rtrb`) and read by non-real-time consumers. The
//! iceoryx2 publisher and the MCAP logger of later issues read these.
//!
//! A record is replay-ready: it holds the exact [`Inputs`] the controller
//! was given, the [`ControllerState`] the step started from and the
//! [`Outputs`] it produced, so `Controller::from_parts(design, before)`
//! stepped with `inputs` gives `outputs` to the bit; and the raw samples,
//! their health, the commands sent, the wake time and the tick's timing.

pub mod samples;

use crate::backend::{Command, DriveSample, Health, PlantTruth};
use crate::clock::Nanos;
use sbw_control::{ControllerState, Inputs, Outputs};

/// Timing of one tick, measured by the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Timing {
    /// Wake-up latency past the deadline, ns.
    pub latency_ns: u64,
    /// Compute time of the previous tick, ns.
    pub compute_ns: u64,
    /// Deadlines skipped before this tick (a late wake-up is never made up).
    pub skipped: u64,
}

/// One tick, as the engine saw and did it (plain data, `Copy`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// Tick number.
    pub tick: u64,
    /// The controller design this tick ran (0: the one the engine was
    /// built with; +1 per `Engine::swap_design`).
    pub design_generation: u32,
    /// Wake time on the loop's clock, ns.
    pub wake_ns: Nanos,
    /// Timing of this tick.
    pub timing: Timing,
    /// Engine state at the start of the tick (`State as u8`).
    pub state: u8,
    /// Engine state at its end.
    pub state_after: u8,
    /// The steering-wheel sample as read (the last good one when the read
    /// failed).
    pub wheel: DriveSample,
    /// The front-axle sample as read (the last good one when the read
    /// failed or the axle is no longer read).
    pub axle: DriveSample,
    /// Health of the steering-wheel sample.
    pub wheel_health: Health,
    /// Health of the front-axle sample.
    pub axle_health: Health,
    /// Whether the controller stepped this tick (it does not while
    /// enabling, nor on a stale steering-wheel sample).
    pub stepped: bool,
    /// The exact inputs of the step (when `stepped`).
    pub inputs: Inputs,
    /// The controller state the step started from (when `stepped`).
    pub before: ControllerState,
    /// The step's outputs (when `stepped`).
    pub outputs: Outputs,
    /// The command sent to the steering wheel.
    pub wheel_command: Command,
    /// The command sent to the front axle (`None`: nothing sent, the axle
    /// is lost or faulted).
    pub axle_command: Option<Command>,
    /// The simulated plant's truth at this tick's read
    /// ([`crate::backend::Drive::plant_truth`]; `None` on real hardware).
    pub plant: Option<PlantTruth>,
    /// The engine's counters at the end of the tick (the status stream
    /// reads them from here, off the real-time thread).
    pub counters: crate::engine::Counters,
}

/// Engine states, as numbers in [`TickRecord::state`].
pub use crate::engine::State;

/// A state transition, or an applied live-tuning change
/// ([`Event::is_retune`]: `from == to`, [`crate::engine::Reason::Retuned`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Event {
    /// Tick at which it happened.
    pub tick: u64,
    /// Old state.
    pub from: State,
    /// New state.
    pub to: State,
    /// Why.
    pub reason: crate::engine::Reason,
}

impl Event {
    /// Whether this is an applied live-tuning change, not a transition
    /// (every consumer asks this one question).
    pub fn is_retune(&self) -> bool {
        matches!(self.reason, crate::engine::Reason::Retuned { .. })
    }
}

/// Writes per-tick records as CSV (`sbw daemon --trace FILE`), on a
/// consumer thread, never the loop's. `motor_torque_nm` is the controller
/// step's output, 0 on a tick that did not step (`stepped` = 0: enabling,
/// a stale steering-wheel sample); `wheel_command_nm` is what was sent
/// (held over such ticks).
pub struct TraceWriter<W: std::io::Write> {
    out: W,
    /// Rows that could not be written (counted; the run goes on).
    pub failed: u64,
    t0: Option<Nanos>,
}

/// The trace's columns.
pub const TRACE_HEADER: &str = "tick,t_s,state,wheel_angle_rad,wheel_velocity_rad_s,wheel_current_a,\
motor_torque_nm,wheel_command_nm,axle_position_rad,axle_current_a,axle_command,wheel_health,axle_health,stepped";

fn health_name(h: Health) -> &'static str {
    match h {
        Health::Fresh => "fresh",
        Health::Stale(_) => "stale",
        Health::Lost => "lost",
        Health::DriveFault(_) => "drive_fault",
    }
}

fn command_value(c: Option<Command>) -> f64 {
    match c {
        Some(Command::Torque(v)) | Some(Command::Voltage(v)) => v,
        Some(Command::Position { position, .. }) => position,
        Some(Command::Idle) | None => 0.0,
    }
}

impl<W: std::io::Write> TraceWriter<W> {
    /// Writes the header.
    pub fn new(mut out: W) -> TraceWriter<W> {
        let failed = u64::from(writeln!(out, "{TRACE_HEADER}").is_err());
        TraceWriter {
            out,
            failed,
            t0: None,
        }
    }

    /// One row. Time is from the first record's wake time.
    pub fn row(&mut self, r: &TickRecord) {
        let t0 = *self.t0.get_or_insert(r.wake_ns);
        let state = State::from_u8(r.state_after)
            .map(|s| s.name())
            .unwrap_or("?");
        let res = writeln!(
            self.out,
            "{},{:.6},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.tick,
            r.wake_ns.saturating_sub(t0) as f64 * 1e-9,
            state,
            r.wheel.position,
            r.wheel.velocity,
            r.wheel.current,
            r.outputs.motor_torque,
            command_value(Some(r.wheel_command)),
            r.axle.position,
            r.axle.current,
            command_value(r.axle_command),
            health_name(r.wheel_health),
            health_name(r.axle_health),
            u8::from(r.stepped),
        );
        if res.is_err() {
            self.failed += 1;
        }
    }

    /// Flushes.
    pub fn flush(&mut self) {
        if self.out.flush().is_err() {
            self.failed += 1;
        }
    }
}
