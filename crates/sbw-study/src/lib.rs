//! Offline studies of the steer-by-wire loop: scenario files
//! ([`scenario`]), the runner that steps the daemon's own engine on the
//! simulated clock ([`runner`]), steering-feel metrics ([`metrics`]),
//! figures ([`plot`]), model and gain inspection ([`inspect`]) and the
//! calibration of the `k_feel` schedule against the EPS reference
//! ([`calibrate`]).
//!
//! This crate depends on the runtime (`sbw-hil`), never the other way: the
//! runtime (engine, loop, clock, backends) compiles without any study code,
//! and CI checks that `sbw-hil` does not depend on this crate.

pub mod calibrate;
pub mod hand_torque;
pub mod inspect;
pub mod metrics;
pub mod observer_study;
pub mod plot;
pub mod runner;
pub mod scenario;
pub mod sim;
