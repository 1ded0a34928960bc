//! Error values of the model crate: parameter validation and per-step faults.

use core::fmt;

/// What a parameter must satisfy. Part of [`ParamError`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Requirement {
    /// Finite and strictly greater than zero.
    Positive,
    /// Finite and greater than or equal to zero.
    NonNegative,
    /// Finite and within the closed interval `[min, max]`.
    Range {
        /// Smallest allowed value.
        min: f64,
        /// Largest allowed value.
        max: f64,
    },
    /// A value with which the model stays finite when discretized at the
    /// loop period (a valid period and a model that overflows: this
    /// parameter, the most extreme, is orders of magnitude off).
    Discretizable,
}

/// A number as the messages print it: plain decimals from 1e-4 to below
/// 1e9 (and 0, NaN, inf), the exponent form beyond (`1e30`, `1e-30`), so
/// that a mistyped exponent reads as one instead of as 31 digits.
struct Num(f64);

impl fmt::Display for Num {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let a = self.0.abs();
        if !self.0.is_finite() || a == 0.0 || (1e-4..1e9).contains(&a) {
            write!(f, "{}", self.0)
        } else {
            write!(f, "{:e}", self.0)
        }
    }
}

impl fmt::Display for Requirement {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Requirement::Positive => f.write_str("a finite value > 0"),
            Requirement::NonNegative => f.write_str("a finite value >= 0"),
            Requirement::Range { min, max } => {
                write!(f, "a finite value in [{}, {}]", Num(*min), Num(*max))
            }
            Requirement::Discretizable => f.write_str(
                "a value many orders of magnitude nearer a physical one: with this one the \
                 model overflows when discretized at the loop period",
            ),
        }
    }
}

/// A parameter was rejected at construction. Names the field (dotted path
/// as in the TOML presets), the offending value and what is allowed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamError {
    /// Dotted path of the field, e.g. `front_axle.rack_mass`.
    pub field: &'static str,
    /// The value that was given (may be NaN or infinite).
    pub value: f64,
    /// What the value must satisfy.
    pub requirement: Requirement,
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "parameter `{}` = {} is out of range: expected {}",
            self.field,
            Num(self.value),
            self.requirement
        )
    }
}

impl core::error::Error for ParamError {}

impl ParamError {
    /// Checks `value` against `requirement`, naming `field` on failure.
    pub fn check(field: &'static str, value: f64, requirement: Requirement) -> Result<(), Self> {
        let ok = value.is_finite()
            && match requirement {
                Requirement::Positive => value > 0.0,
                Requirement::NonNegative => value >= 0.0,
                Requirement::Range { min, max } => value >= min && value <= max,
                Requirement::Discretizable => true,
            };
        if ok {
            Ok(())
        } else {
            Err(ParamError {
                field,
                value,
                requirement,
            })
        }
    }

    /// Shorthand for [`Requirement::Positive`].
    pub fn positive(field: &'static str, value: f64) -> Result<(), Self> {
        Self::check(field, value, Requirement::Positive)
    }

    /// Shorthand for [`Requirement::NonNegative`].
    pub fn non_negative(field: &'static str, value: f64) -> Result<(), Self> {
        Self::check(field, value, Requirement::NonNegative)
    }

    /// Shorthand for [`Requirement::Range`].
    pub fn range(field: &'static str, value: f64, min: f64, max: f64) -> Result<(), Self> {
        Self::check(field, value, Requirement::Range { min, max })
    }
}

/// A plant step was refused. The stepper keeps its previous state, so the
/// caller can fault and ramp down without a NaN ever leaving the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepError {
    /// An input was NaN or infinite; the step was not taken.
    NonFiniteInput,
    /// The state left the finite range it is bounded by (an unstable plant,
    /// such as the printed Table 3 car above its critical speed). The state
    /// is held at its last finite value.
    Diverged,
}

impl fmt::Display for StepError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StepError::NonFiniteInput => f.write_str("plant input is NaN or infinite"),
            StepError::Diverged => f.write_str("plant state diverged beyond its sanity bound"),
        }
    }
}

impl core::error::Error for StepError {}

#[cfg(test)]
mod tests {
    use super::*;
    use std::string::ToString;

    #[test]
    fn messages_print_plain_decimals_and_exponents_beyond() {
        let msg = |v: f64| {
            ParamError::range("x", v, 1e-5, 1.0)
                .unwrap_err()
                .to_string()
        };
        assert_eq!(
            msg(1e30),
            "parameter `x` = 1e30 is out of range: expected a finite value in [1e-5, 1]"
        );
        assert!(msg(1e-30).contains("= 1e-30 "), "{}", msg(1e-30));
        assert!(msg(-0.001).contains("= -0.001 "), "{}", msg(-0.001));
        assert!(msg(2.5).contains("= 2.5 "), "{}", msg(2.5));
        assert!(msg(f64::NAN).contains("= NaN "), "{}", msg(f64::NAN));
        assert!(msg(-f64::INFINITY).contains("= -inf "));
        assert!(msg(0.0).contains("= 0 "));
        assert!(msg(123456789.0).contains("= 123456789 "));
        assert!(msg(1.24e34).contains("= 1.24e34 "));
    }
}
