//! Shared helpers for the workspace-level tests: preset loading and an
//! independent fine-step reference integrator.

use nalgebra::SVector;
use sbw_model::{linear::rk4_step, Params, StateSpace};

/// Loads a built-in preset or panics with the loader's message (tests only).
pub fn preset(name: &str) -> Params {
    sbw_hil::load_preset(name).unwrap_or_else(|e| panic!("preset {name}: {e}"))
}

/// The built-in preset names.
pub fn preset_names() -> Vec<&'static str> {
    sbw_hil::BUILTIN_PRESETS.iter().map(|(n, _)| *n).collect()
}

/// Integrates `x' = A x + B u` over `[0, dt]` with `u` held, by classical
/// RK4 with `sub` sub-steps: an integration independent of the ZOH
/// exponential, used as the reference.
pub fn rk4_reference<const N: usize, const M: usize>(
    ss: &StateSpace<N, M>,
    x: &SVector<f64, N>,
    u: &SVector<f64, M>,
    dt: f64,
    sub: usize,
) -> SVector<f64, N> {
    let h = dt / sub as f64;
    let mut x = *x;
    for _ in 0..sub {
        x = rk4_step(&x, h, |s| ss.a * s + ss.b * u);
    }
    x
}

/// Largest absolute entry.
pub fn max_abs<const N: usize>(x: &SVector<f64, N>) -> f64 {
    x.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// A drive that corrupts its reading once, at read number `at` (fault
/// injection for the daemon tests).
pub struct GlitchDrive<B> {
    /// The wrapped drive.
    pub inner: B,
    /// Which read to corrupt (0-based).
    pub at: u64,
    /// Reads so far.
    pub n: u64,
    /// The corruption.
    pub f: fn(&mut sbw_hil::backend::DriveSample),
}

impl<B: sbw_hil::backend::Drive> sbw_hil::backend::Drive for GlitchDrive<B> {
    fn name(&self) -> &'static str {
        "glitching drive"
    }
    fn capabilities(&self) -> sbw_hil::backend::Capabilities {
        self.inner.capabilities()
    }
    fn request_enable(
        &mut self,
        kind: sbw_hil::backend::CommandKind,
    ) -> Result<(), sbw_hil::backend::BackendError> {
        self.inner.request_enable(kind)
    }
    fn disable(&mut self) -> Result<(), sbw_hil::backend::BackendError> {
        self.inner.disable()
    }
    fn read(
        &mut self,
        now: u64,
    ) -> Result<sbw_hil::backend::DriveSample, sbw_hil::backend::BackendError> {
        let mut s = self.inner.read(now)?;
        if self.n == self.at {
            (self.f)(&mut s);
        }
        self.n += 1;
        Ok(s)
    }
    fn write(
        &mut self,
        now: u64,
        c: sbw_hil::backend::Command,
    ) -> Result<(), sbw_hil::backend::BackendError> {
        self.inner.write(now, c)
    }
}
