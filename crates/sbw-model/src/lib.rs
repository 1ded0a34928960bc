//! Plant models of a steer-by-wire (SBW) system, after Fahami, Zamzuri and
//! Mazlan (2015), corrected where the paper is physically wrong (see
//! `docs/model.md`).
//!
//! This crate owns the physics: the steering-wheel DC motor ([`motor`]), the
//! front axle with its DC motor, rack and pinion and lumped road wheels
//! ([`front_axle`]), the linear single-track vehicle ([`vehicle`]), the
//! self-aligning torque ([`tire`]), the road-wheel plant that couples the three
//! ([`plant`]), and a column-type electric power steering reference
//! ([`eps`]), with LuGre friction ([`friction`]) for the steering
//! wheel, the rack and the EPS column. Parameters live in [`params`]; exact zero-order-hold
//! discretization in [`linear`].
//!
//! What it must never do: allocate (the crate never links the `alloc` crate, so code
//! that allocates does not compile), perform I/O, or read a clock. Time
//! arrives as a period `dt` in seconds, fixed when a stepper is built. Step
//! functions never panic: bad input and numerical divergence are values
//! ([`StepError`]), bad parameters are rejected at construction
//! ([`ParamError`]).
#![no_std]
#![forbid(unsafe_code)]

#[cfg(test)]
extern crate std;

pub mod eps;
mod error;
pub mod friction;
pub mod front_axle;
pub mod linear;
pub mod motor;
pub mod params;
pub mod plant;
pub mod tire;
pub mod vehicle;

pub use error::{ParamError, Requirement, StepError};
pub use linear::{Discrete, DiscretizeError, StateSpace};
pub use params::{Bound, Params};

/// Standard gravity, m/s^2 (used by the parameter estimation of eq. (22)).
pub const GRAVITY: f64 = 9.80665;

/// Converts km/h to m/s.
#[inline]
pub fn kmh_to_ms(kmh: f64) -> f64 {
    kmh / 3.6
}

/// Converts degrees to radians.
#[inline]
pub fn deg_to_rad(deg: f64) -> f64 {
    deg * (core::f64::consts::PI / 180.0)
}

/// Converts radians to degrees.
#[inline]
pub fn rad_to_deg(rad: f64) -> f64 {
    rad * (180.0 / core::f64::consts::PI)
}
