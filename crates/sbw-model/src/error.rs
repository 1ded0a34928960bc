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

impl fmt::Display for Requirement {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Requirement::Positive => f.write_str("a finite value > 0"),
            Requirement::NonNegative => f.write_str("a finite value >= 0"),
            Requirement::Range { min, max } => write!(f, "a finite value in [{min}, {max}]"),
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
        write!(f, "parameter `{}` = ", self.field)?;
        // an extreme value in exponent form: 1e308, not 309 digits
        let v = self.value;
        if v.is_finite() && v != 0.0 && !(1e-6..1e16).contains(&v.abs()) {
            write!(f, "{v:e}")?;
        } else {
            write!(f, "{v}")?;
        }
        write!(f, " is out of range: expected {}", self.requirement)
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
