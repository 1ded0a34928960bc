//! Words for users: the engine's states, sides and transition reasons as
//! `Display`, for messages, stderr and systemd's status line. Their `Debug`
//! forms (`Some(AngleJump)`) are for developers and never reach a user;
//! the JSON report and the streams keep their serde names and codes.
//!
//! This module only formats; it sits apart from `engine.rs`, which owns the
//! types.

use crate::engine::{Reason, Side, State};
use core::fmt;
use sbw_control::envelope::Faults;

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::SteeringWheel => "steering-wheel",
            Side::FrontAxle => "front-axle",
        })
    }
}

/// The controller's fault flags in words: `out of range, non-finite value`.
pub fn fault_words(bits: u16) -> String {
    let known = [
        (Faults::NON_FINITE, "non-finite value"),
        (Faults::OUT_OF_RANGE, "input out of range"),
        (Faults::RAMP_REQUESTED, "ramp requested"),
    ];
    let mut words: Vec<String> = known
        .iter()
        .filter(|(f, _)| Faults(bits).contains(*f))
        .map(|(_, w)| (*w).to_string())
        .collect();
    let rest = known.iter().fold(bits, |b, (f, _)| b & !f.0);
    if rest != 0 || words.is_empty() {
        words.push(format!("flags {rest:#06x}"));
    }
    words.join(", ")
}

impl fmt::Display for Reason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Reason::EnableRequested => f.write_str("enable requested"),
            Reason::Started => f.write_str("drives in closed loop"),
            Reason::EnableTimeout => {
                f.write_str("enable timeout: the drives did not report closed loop in time")
            }
            Reason::StopRequested => f.write_str("stop requested"),
            Reason::DurationElapsed => f.write_str("run time elapsed"),
            Reason::ControllerFault(bits) => {
                write!(f, "controller fault: {}", fault_words(bits))
            }
            Reason::OverrunEscalation => f.write_str("too many overruns"),
            Reason::AngleJump => f.write_str(
                "steering-wheel angle jump: faster than the wheel can turn (a sensor fault)",
            ),
            Reason::AxleAngleJump => f.write_str(
                "front-axle motor angle jump: faster than the motor can turn (a sensor fault)",
            ),
            Reason::SteeringWheelLost => f.write_str("steering-wheel drive lost"),
            Reason::FrontAxleLost => f.write_str("front-axle drive lost"),
            Reason::DriveFault { side, code } => {
                write!(f, "{side} drive fault, error code {code:#x}")
            }
            Reason::RampComplete => f.write_str("torque ramped to zero"),
            Reason::ImmediateStop => f.write_str("immediate stop: zero torque at once"),
            Reason::Retuned { generation, key } => {
                write!(f, "tuned {key} (design generation {generation})")
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reasons_read_as_words_not_as_debug() {
        for (r, want) in [
            (Reason::AngleJump, "steering-wheel angle jump"),
            (
                Reason::ControllerFault(Faults::OUT_OF_RANGE.0),
                "controller fault: input out of range",
            ),
            (
                Reason::DriveFault {
                    side: Side::FrontAxle,
                    code: 0x40,
                },
                "front-axle drive fault, error code 0x40",
            ),
            (Reason::ControllerFault(0x100), "flags 0x0100"),
        ] {
            let s = r.to_string();
            assert!(s.contains(want), "{s}");
            assert!(!s.contains("Some(") && !s.contains("Fault("), "{s}");
        }
        assert_eq!(State::Active.to_string(), "active");
        assert_eq!(Side::SteeringWheel.to_string(), "steering-wheel");
    }
}
