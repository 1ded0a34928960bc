//! `sbw gains`: the LQR designs of every Table 4 band.

use anyhow::Result;
use core::fmt::Write as _;
use sbw_study::inspect::{gains_report, LqrReport, Rows};

/// Arguments of `sbw gains`.
#[derive(Debug, clap::Args)]
pub(crate) struct GainsArgs {
    /// Parameter preset: built-in name or TOML path.
    #[arg(long, default_value = sbw_hil::preset::DEFAULT_PRESET)]
    preset: String,
    /// Control period, ms.
    #[arg(long = "period-ms", default_value_t = 1.0)]
    period_ms: f64,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

fn matrix(out: &mut String, name: &str, m: &Rows) {
    let _ = writeln!(out, "    {name} =");
    for row in m {
        let cells: Vec<String> = row.iter().map(|v| format!("{v:>13.6e}")).collect();
        let _ = writeln!(out, "      [{}]", cells.join(" "));
    }
}

fn lqr(out: &mut String, r: &LqrReport) {
    let _ = writeln!(out, "    states: {}", r.states.join(", "));
    matrix(out, "Ad", &r.ad);
    matrix(out, "Bd", &r.bd);
    matrix(out, "Q", &r.q);
    matrix(out, "R", &r.r);
    matrix(out, "K", &r.k);
    let _ = writeln!(out, "    closed-loop poles (|z|):");
    for [re, im] in &r.closed_loop_poles {
        let _ = writeln!(
            out,
            "      {re:>13.6e} {im:>+13.6e}i  |{:.6}|",
            libm::hypot(*re, *im)
        );
    }
}

pub(crate) fn run(a: &GainsArgs) -> Result<()> {
    let params = sbw_hil::load_preset(&a.preset)?;
    let cfg = sbw_control::ControlConfig::default();
    let rep = gains_report(&a.preset, &params, &cfg, a.period_ms * 1e-3)?;
    if a.json {
        return crate::emit(&(serde_json::to_string_pretty(&rep)? + "\n"));
    }
    let mut out = String::new();
    let _ = writeln!(out, "preset {}  period {} ms", rep.preset, rep.period_ms);
    for (i, b) in rep.bands.iter().enumerate() {
        let _ = writeln!(
            out,
            "\n== band {i}: {}-{} km/h, |delta_sw| {}-{} deg: k_feel {}, max torque error {} Nm (paper k1..k3 {}, {}, {})",
            b.speed_kmh[0], b.speed_kmh[1], b.angle_deg[0], b.angle_deg[1], b.k_feel,
            b.max_torque_error, b.paper_gains[0], b.paper_gains[1], b.paper_gains[2]
        );
        let _ = writeln!(out, "  steering-wheel torque loop:");
        lqr(&mut out, &b.torque_loop);
        let _ = writeln!(
            out,
            "  wheel sync spectral radius on the full plant: {}",
            b.wheel_sync_spectral_radius_on_plant
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let _ = writeln!(
        out,
        "\n== fixed gains (LQR without scheduling): torque loop"
    );
    lqr(&mut out, &rep.fixed);
    let _ = writeln!(out, "\n== wheel synchronization (front axle)");
    lqr(&mut out, &rep.wheel_sync);
    crate::emit(&out)
}
