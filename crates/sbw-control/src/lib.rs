//! The steer-by-wire control law of Fahami, Zamzuri and Mazlan (2015),
//! Section 3, eqs. (24)-(33) and Table 4, with the interpretations written
//! down in `docs/control.md`.
//!
//! This crate owns: LQR design by Bryson's rule with a discrete Riccati
//! solver ([`lqr`]); the 5 Hz current filter and the filtered differentiator
//! ([`filter`]); the torque map ([`torque_map`]); the Table 4 gain schedule
//! ([`schedule`]); the force-feedback torque law of eq. (24) ([`feedback`]);
//! the `rack_force` law beyond the paper ([`rack_force`]); the
//! `reference_model` law, the EPS reference's column rendered on the wheel
//! ([`reference_model`]); the driver's
//! hand-torque observer and hands-off detection ([`hand_torque`]);
//! the steering-wheel torque (current) loop ([`torque_loop`]); wheel
//! synchronization of the front axle ([`wheel_sync`]); the output safety
//! envelope ([`envelope`]); and the per-tick [`Controller`] that runs them in
//! order.
//!
//! What it must never do: allocate (it never links the `alloc` crate), perform I/O,
//! read a clock, or panic in a step. Time arrives as the period `dt`, fixed
//! at construction; design (Riccati solves, discretization) happens at
//! construction or on a parameter change, never inside
//! [`Controller::step`], which is O(1).
#![no_std]
#![forbid(unsafe_code)]

#[cfg(test)]
extern crate std;

pub mod config;
pub mod controller;
pub mod envelope;
pub mod feedback;
pub mod filter;
pub mod hand_torque;
pub mod lqr;
pub mod observer;
pub mod rack_force;
pub mod reference_model;
pub mod schedule;
pub mod torque_loop;
pub mod torque_map;
pub mod wheel_sync;

pub use config::{ControlConfig, Law};
pub use controller::{
    AxleInputs, AxleStatus, Controller, ControllerState, Design, DesignError, Inputs, Outputs,
};
pub use envelope::Faults;
pub use hand_torque::{HandTorque, HandTorqueDesign, HandTorqueObserver, HandTorqueTuning};
pub use observer::{Estimate, Observer, ObserverDesign, ObserverError, ObserverTuning};
