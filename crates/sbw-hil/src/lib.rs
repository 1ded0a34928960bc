//! The std side of `sbw`: loading presets and configurations, and (in later
//! issues) the deterministic 1 ms loop, its backends, telemetry and logging.
//!
//! This crate is where files, clocks and threads live; the physics
//! (`sbw-model`) and the control law (`sbw-control`) stay no_std and know
//! nothing of them.

pub mod backend;
pub mod clock;
pub mod config;
pub mod daemon;
pub mod engine;
pub mod histogram;
pub mod notify;
pub mod preset;
pub mod rt;
pub mod telemetry;

pub use preset::{load_preset, PresetError, BUILTIN_PRESETS};
