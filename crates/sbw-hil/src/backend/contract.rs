//! The backend contract suite: one generic check, written once against
//! [`Drive`], that every implementation's tests call (the simulated drives
//! in `tests/daemon.rs`; the CAN backend with its issue).
//!
//! It drives a fresh instance through the contract of the module doc of
//! [`crate::backend`] and returns every violation it found. What it can
//! observe is what the loop observes: samples and results. "No torque" is
//! judged from the measured current, within the bound the caller states
//! for its current sensor's noise.

use super::{BackendError, Command, CommandKind, Drive, DriveState};
use crate::clock::Nanos;

/// What the suite needs to know about the drive under test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContractOptions {
    /// The loop period, ns.
    pub period: Nanos,
    /// A measured current within +/- this is "no current", A (the current
    /// sensor's noise bound).
    pub no_current: f64,
    /// A torque command that must produce a measured current above
    /// `no_current` once the drive is in closed loop, Nm.
    pub test_torque: f64,
    /// A voltage command that must do the same, V.
    pub test_voltage: f64,
    /// Most ticks the enable handshake may take.
    pub max_enable_ticks: u32,
    /// Ticks for the current to settle after a command or a disable.
    pub settle_ticks: u32,
}

/// One broken rule.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    /// Which rule.
    pub rule: &'static str,
    /// What was seen.
    pub detail: String,
}

struct Run<D> {
    d: D,
    now: Nanos,
    period: Nanos,
    found: Vec<Violation>,
}

impl<D: Drive> Run<D> {
    fn fail(&mut self, rule: &'static str, detail: String) {
        self.found.push(Violation { rule, detail });
    }

    /// One tick: read, then write `cmd`; returns the sample read.
    fn tick(&mut self, cmd: Command) -> Option<super::DriveSample> {
        self.now += self.period;
        let s = match self.d.read(self.now) {
            Ok(s) => s,
            Err(e) => {
                self.fail("read succeeds on a healthy drive", format!("{e}"));
                return None;
            }
        };
        if s.measured_at > self.now {
            self.fail(
                "a sample is never from the future",
                format!("measured_at {} > now {}", s.measured_at, self.now),
            );
        }
        let finite = [s.position, s.velocity, s.current, s.bus_voltage]
            .iter()
            .all(|v| v.is_finite());
        if !finite {
            self.fail("samples are finite", format!("{s:?}"));
        }
        let r = self.d.write(self.now, cmd);
        if let Err(e) = r {
            if e != BackendError::Unsupported || self.d.capabilities().accepts(&cmd) {
                self.fail("write succeeds on a healthy drive", format!("{cmd:?}: {e}"));
            }
        }
        Some(s)
    }

    fn settle(&mut self, cmd: Command, n: u32) -> f64 {
        let mut i = 0.0;
        for _ in 0..n {
            if let Some(s) = self.tick(cmd) {
                i = s.current;
            }
        }
        i
    }
}

fn command_of(kind: CommandKind, o: &ContractOptions) -> Command {
    match kind {
        CommandKind::Torque => Command::Torque(o.test_torque),
        CommandKind::Voltage => Command::Voltage(o.test_voltage),
        CommandKind::Position => Command::Position {
            position: 1.0,
            velocity_ff: 0.0,
            torque_ff: o.test_torque,
        },
    }
}

/// Runs the suite on fresh drives from `make`; `Ok` or every violation.
pub fn check<D: Drive>(
    mut make: impl FnMut() -> D,
    o: &ContractOptions,
) -> Result<(), Vec<Violation>> {
    let mut found = Vec::new();
    let kinds = [
        CommandKind::Torque,
        CommandKind::Voltage,
        CommandKind::Position,
    ];
    let caps = make().capabilities();
    if !kinds.iter().any(|k| caps.supports(*k)) {
        found.push(Violation {
            rule: "a drive accepts at least one command kind",
            detail: format!("{caps:?}"),
        });
    }
    for kind in kinds {
        let mut r = Run {
            d: make(),
            now: 1_000_000_000,
            period: o.period,
            found: Vec::new(),
        };
        let cmd = command_of(kind, o);
        if !caps.supports(kind) {
            if r.d.request_enable(kind) != Err(BackendError::Unsupported) {
                r.fail(
                    "enabling an unsupported kind is refused as Unsupported",
                    kind.name().to_string(),
                );
            }
            r.now += r.period;
            if let Err(e) = r.d.read(r.now) {
                r.fail("read succeeds on a healthy drive", format!("{e}"));
            }
            if r.d.write(r.now, cmd) != Err(BackendError::Unsupported) {
                r.fail(
                    "an unsupported command is refused as Unsupported",
                    kind.name().to_string(),
                );
            }
            found.append(&mut r.found);
            continue;
        }
        // before enabling: idle, and a command produces no current
        if let Some(s) = r.tick(Command::Idle) {
            if s.state != DriveState::Idle {
                r.fail("a new drive is idle", format!("{:?}", s.state));
            }
        }
        let i = r.settle(cmd, o.settle_ticks);
        if i.abs() > o.no_current {
            r.fail(
                "no torque before enable",
                format!("{}: {i} A after {} ticks", kind.name(), o.settle_ticks),
            );
        }
        // the handshake takes ticks and ends in closed loop
        if let Err(e) = r.d.request_enable(kind) {
            r.fail("enable is accepted", format!("{}: {e}", kind.name()));
        }
        let mut closed = None;
        let mut last_at = 0;
        for k in 0..o.max_enable_ticks {
            if let Some(s) = r.tick(Command::Idle) {
                if s.measured_at < last_at {
                    r.fail("measurement times never go back", format!("{s:?}"));
                }
                last_at = s.measured_at;
                if s.state == DriveState::ClosedLoop {
                    closed = Some(k);
                    break;
                }
            }
        }
        if closed.is_none() {
            r.fail(
                "the drive reports closed loop within max_enable_ticks",
                kind.name().to_string(),
            );
        }
        // a command of the enabled kind produces current
        let i = r.settle(cmd, o.settle_ticks);
        if closed.is_some() && i.abs() <= o.no_current {
            r.fail(
                "a closed-loop command produces current",
                format!("{}: {i} A", kind.name()),
            );
        }
        // a non-finite command is never executed
        let nan = match kind {
            CommandKind::Torque => Command::Torque(f64::NAN),
            CommandKind::Voltage => Command::Voltage(f64::NAN),
            CommandKind::Position => Command::Position {
                position: f64::NAN,
                velocity_ff: 0.0,
                torque_ff: 0.0,
            },
        };
        let i = r.settle(nan, o.settle_ticks);
        if i.abs() > o.no_current || !i.is_finite() {
            r.fail(
                "a non-finite command produces no torque",
                format!("{}: {i} A", kind.name()),
            );
        }
        // disable: no torque whatever is sent (first the command runs for a
        // while, so the disable has torque to remove)
        r.settle(cmd, o.settle_ticks);
        if let Err(e) = r.d.disable() {
            r.fail("disable is accepted", format!("{e}"));
        }
        let i = r.settle(cmd, o.settle_ticks);
        if i.abs() > o.no_current {
            r.fail("no torque after disable", format!("{}: {i} A", kind.name()));
        }
        if let Some(s) = r.tick(Command::Idle) {
            if s.state == DriveState::ClosedLoop {
                r.fail("disable leaves closed loop", format!("{:?}", s.state));
            }
        }
        found.append(&mut r.found);
    }
    if found.is_empty() {
        Ok(())
    } else {
        Err(found)
    }
}
