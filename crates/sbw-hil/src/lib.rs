//! The std side of `sbw`, the real-time runtime: presets and
//! configurations, the deterministic 1 ms loop and its engine
//! ([`daemon`], [`engine`]), the clock, the hardware trait and the
//! simulated drives ([`backend`]), the per-tick records ([`telemetry`]),
//! real-time set-up and systemd notification. It never imports study code
//! (`sbw-study` depends on it, not the other way).
//!
//! This crate is where files, clocks and threads live; the physics
//! (`sbw-model`) and the control law (`sbw-control`) stay no_std and know
//! nothing of them.

pub mod backend;
pub mod clock;
pub mod config;
pub mod daemon;
pub mod describe;
pub mod engine;
pub mod histogram;
pub mod inject;
pub mod input;
pub mod ipc;
pub mod lock;
pub mod log;
pub mod notify;
pub mod preset;
pub mod rt;
pub mod telemetry;
pub mod tuning;

pub use preset::{load_preset, PresetError, BUILTIN_PRESETS};
