//! `sbw model`: model inspection.

use anyhow::Result;
use core::fmt::Write as _;
use sbw_study::inspect::{model_report, Rows};

/// Arguments of `sbw model`.
#[derive(Debug, clap::Args)]
pub(crate) struct ModelArgs {
    /// Parameter preset: a built-in name (passenger, paper, paper-printed)
    /// or a path to a TOML file.
    #[arg(long, default_value = sbw_hil::preset::DEFAULT_PRESET)]
    preset: String,
    /// Vehicle speed, km/h.
    #[arg(long, default_value_t = 80.0)]
    speed: f64,
    /// Road friction coefficient.
    #[arg(long, default_value_t = 1.0)]
    mu: f64,
    /// Discretization period, ms.
    #[arg(long = "period-ms", default_value_t = 1.0)]
    period_ms: f64,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

fn print_matrix(out: &mut String, name: &str, m: &Rows) {
    let _ = writeln!(out, "  {name} =");
    for row in m {
        let cells: Vec<String> = row.iter().map(|v| format!("{v:>13.6e}")).collect();
        let _ = writeln!(out, "    [{}]", cells.join(" "));
    }
}

/// `--FLAG`'s value in `[lo, hi]` (in the flag's own unit), else an
/// error naming the flag, the value and the range (exit 2).
pub(crate) fn flag_range(flag: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<()> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(crate::coded(
            crate::exit::BAD_INPUT,
            format!("--{flag}: value {v} is out of range: expected a finite value in [{lo}, {hi}]{unit}"),
        ))
    }
}

pub(crate) fn run(a: &ModelArgs) -> Result<()> {
    // the flags in their own units (the model checks m/s and s)
    use sbw_hil::config::{MIN_KMH, V_MAX_KMH};
    flag_range("speed", a.speed, MIN_KMH, V_MAX_KMH, " km/h")?;
    flag_range("mu", a.mu, 0.05, 2.0, "")?;
    flag_range("period-ms", a.period_ms, 0.01, 100.0, " ms")?;
    let params = sbw_hil::load_preset(&a.preset)?;
    let report = model_report(&a.preset, &params, a.speed, a.mu, a.period_ms * 1e-3)?;
    if a.json {
        return crate::emit(&(serde_json::to_string_pretty(&report)? + "\n"));
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "preset {}  speed {} km/h  mu {}  period {} ms  steering ratio {}",
        report.preset, report.speed_kmh, report.mu, report.period_ms, report.steering_ratio
    );
    for (name, s) in &report.subsystems {
        let _ = writeln!(out, "\n== {name}");
        let _ = writeln!(
            out,
            "  params: {}",
            s.params.to_string().replace('\n', "\n          ")
        );
        let _ = writeln!(out, "  states: {}", s.states.join(", "));
        let _ = writeln!(out, "  inputs: {}", s.inputs.join(", "));
        print_matrix(&mut out, "A", &s.a);
        print_matrix(&mut out, "B", &s.b);
        print_matrix(&mut out, "Ad", &s.ad);
        print_matrix(&mut out, "Bd", &s.bd);
        let _ = writeln!(out, "  eigenvalues (1/s):");
        for [re, im] in &s.eigenvalues {
            let wn = (re * re + im * im).sqrt();
            let zeta = if wn > 0.0 { -re / wn } else { 0.0 };
            let _ = writeln!(
                out,
                "    {re:>14.6e} {im:>+14.6e}i   |{:>10.3} Hz|  zeta {zeta:.4}",
                wn / (2.0 * core::f64::consts::PI)
            );
        }
        let _ = writeln!(out, "  steady-state gains:");
        for (k, v) in &s.steady_state_gain {
            let _ = writeln!(out, "    {k:<45} {v:.6e}");
        }
    }
    crate::emit(&out)
}
