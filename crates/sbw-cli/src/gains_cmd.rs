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
    /// Instead of the designs: calibrate the k_feel of Table 4's bands 1
    /// and 2 against the EPS reference (equal RMS torque on a sine inside
    /// each band; sbw_study::calibrate) and print the values, as a scenario
    /// run's `k_feel_bands` and as a daemon configuration's
    /// `[control.schedule]`
    #[arg(long = "calibrate-k-feel")]
    calibrate_k_feel: bool,
    /// Instead of the designs: calibrate the rack_force law's gain and
    /// on-centre stiffness tables against the EPS reference (equal RMS
    /// torque on a sine and equal torque gradient at 0 g on a weave at 40,
    /// 80 and 120 km/h; sbw_study::calibrate) and print them as a
    /// daemon configuration's `[control.rack_force]`
    #[arg(long = "calibrate-rack-force", conflicts_with = "calibrate_k_feel")]
    calibrate_rack_force: bool,
}

fn calibrate_rack(a: &GainsArgs) -> Result<()> {
    let (params, points) = sbw_study::calibrate::calibrate_rack_force(&a.preset, a.period_ms)?;
    if a.json {
        return crate::emit(&(serde_json::to_string_pretty(&points)? + "\n"));
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "rack_force calibrated against the EPS reference, preset {}, period {} ms, map saturation {} Nm:",
        a.preset, a.period_ms, params.map_saturation_nm
    );
    for p in &points {
        let _ = writeln!(
            out,
            "  {} km/h: the defaults, gain {:.3} and stiffness {:.3} Nm/deg, give level {:.4}, gradient {:.4}; \
             gain {:.3}, stiffness {:.3} Nm/deg give {:.4}, {:.4} ({} runs)",
            p.speed_kmh,
            p.start_gain,
            p.start_stiffness_nm_per_deg,
            p.start_level_ratio,
            p.start_gradient_ratio,
            p.gain,
            p.stiffness_nm_per_deg,
            p.level_ratio,
            p.gradient_ratio,
            p.runs
        );
    }
    let table = |t: &sbw_control::rack_force::SpeedTable| {
        t.iter()
            .map(|[v, x]| format!("[{v:?}, {:?}]", (x * 1000.0).round() / 1000.0))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let _ = writeln!(
        out,
        "daemon configuration (the law's defaults otherwise):\n[control]\nlaw = \"rack_force\"\n\n[control.rack_force]\nmap_saturation_nm = {:?}\ngain = [{}]\nstiffness_nm_per_deg = [{}]",
        params.map_saturation_nm,
        table(&params.gain),
        table(&params.stiffness_nm_per_deg)
    );
    crate::emit(&out)
}

fn calibrate(a: &GainsArgs) -> Result<()> {
    let bands = sbw_study::calibrate::calibrate_k_feel(&a.preset, a.period_ms)?;
    if a.json {
        return crate::emit(&(serde_json::to_string_pretty(&bands)? + "\n"));
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "k_feel calibrated against the EPS reference, preset {}, period {} ms:",
        a.preset, a.period_ms
    );
    for b in &bands {
        let _ = writeln!(
            out,
            "  band {} ({} km/h): Table 4 {} gives sbw/eps RMS {:.4}; k_feel {:.3} gives {:.4} ({} runs)",
            b.band, b.speed_kmh, b.table4_k_feel, b.table4_ratio, b.k_feel, b.ratio, b.runs
        );
    }
    let mut k = sbw_control::schedule::Schedule::default()
        .cells
        .map(|c| c.k_feel);
    for b in &bands {
        k[b.band] = (b.k_feel * 1000.0).round() / 1000.0;
    }
    let _ = writeln!(
        out,
        "scenario run key: k_feel_bands = [{}, {}, {}]",
        k[0], k[1], k[2]
    );
    let _ = writeln!(
        out,
        "daemon configuration (Table 4 with these k_feel):\n[control.schedule]\ncells = ["
    );
    for (c, kf) in sbw_control::schedule::Schedule::default()
        .cells
        .iter()
        .zip(k)
    {
        let _ = writeln!(
            out,
            "  {{ speed_kmh = {:?}, angle_deg = {:?}, k_feel = {kf:?}, max_torque_error = {:?}, paper_gains = {:?} }},",
            c.speed_kmh, c.angle_deg, c.max_torque_error, c.paper_gains
        );
    }
    let _ = writeln!(out, "]");
    crate::emit(&out)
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
    if a.calibrate_k_feel {
        return calibrate(a);
    }
    if a.calibrate_rack_force {
        return calibrate_rack(a);
    }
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
    let rt = &rep.wheel_sync_road_torque;
    let _ = writeln!(
        out,
        "    road-torque feed-forward: {}, filter {} s, dead band {} Nm",
        if rt.feedforward { "on" } else { "off" },
        rt.filter_s,
        rt.deadband_nm
    );
    lqr(&mut out, &rep.wheel_sync);
    let rm = &rep.reference_model;
    let _ = writeln!(
        out,
        "\n== reference_model law (used when `[control] law = \"reference_model\"`)\n    \
         the preset's EPS column rendered; road-torque filter {} Hz; column friction \
         rendered {:.3} / {:.3} Nm sliding / breakaway (the EPS column's {:.3} / {:.3} Nm \
         less the SBW rack's share; --json has every digit)",
        rm.road_torque_filter_hz,
        rm.column_friction_coulomb_nm,
        rm.column_friction_stiction_nm,
        rm.eps_column_friction_nm[0],
        rm.eps_column_friction_nm[1],
    );
    crate::emit(&out)
}
