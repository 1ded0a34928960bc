//! `sbw observer`: the front-axle observer against full-state feedback
//! (the figures of docs/control.md, "The front-axle observer").

use anyhow::Result;
use core::fmt::Write as _;
use sbw_control::{config::Actuation, ControlConfig};
use sbw_hil::{backend::sim::driver::Profile, config::SimConfig};
use sbw_study::observer_study::{compare, ErrorStats, Manoeuvre};

/// Arguments of `sbw observer`.
#[derive(Debug, clap::Args)]
pub(crate) struct ObserverArgs {
    /// Parameter preset: built-in name or TOML path.
    #[arg(long, default_value = sbw_hil::preset::DEFAULT_PRESET)]
    preset: String,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

fn cell(s: &ErrorStats, digits: usize) -> String {
    format!("{:.d$} / {:.d$}", s.rms, s.max, d = digits)
}

pub(crate) fn run(a: &ObserverArgs) -> Result<()> {
    let params = sbw_hil::load_preset(&a.preset)?;
    let dt = 1e-3;
    let realistic = SimConfig::default().front_axle.sensors;
    let mut ideal = realistic;
    ideal.encoder_counts = 0;
    ideal.current_noise_a = 0.0;
    ideal.delay_ticks = 0;
    let cases = [
        (
            "sine 45 deg 0.5 Hz, 80 km/h",
            80.0,
            Profile::Sine {
                amplitude_deg: 45.0,
                frequency_hz: 0.5,
                start_s: 0.0,
                fade_s: 0.5,
            },
        ),
        (
            "step 15 deg, 80 km/h",
            80.0,
            Profile::Step {
                amplitude_deg: 15.0,
                start_s: 0.5,
                rise_s: 0.05,
            },
        ),
        (
            "lane change 60 deg, 120 km/h",
            120.0,
            Profile::DoubleLaneChange {
                amplitude_deg: 60.0,
                period_s: 2.5,
                start_s: 0.5,
                dwell_s: 1.0,
            },
        ),
    ];
    let mut rows = Vec::new();
    for (name, kmh, profile) in &cases {
        for (mode_name, mode) in [
            ("voltage", Actuation::Voltage),
            ("torque", Actuation::Torque),
        ] {
            for (sensor_name, sensors, delay) in [
                ("ideal", ideal, 0u8),
                ("realistic", realistic, realistic.delay_ticks as u8),
            ] {
                let mut cfg = ControlConfig {
                    front_axle_actuation: mode,
                    ..Default::default()
                };
                // the observer is told the sample's age, as a configured
                // daemon would be
                cfg.observer.delay_ticks = delay;
                let m = Manoeuvre {
                    profile: profile.clone(),
                    speed_kmh: *kmh,
                    mu: 1.0,
                    dt,
                    ticks: 10_000,
                    settle_ticks: 500,
                };
                let f = compare(&params, &cfg, sensors, &m)?;
                rows.push((*name, mode_name, sensor_name, f));
            }
        }
    }
    if a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(c, m, s, f)| serde_json::json!({"case": c, "front_axle_actuation": m, "sensors": s, "figures": f}))
            .collect();
        return crate::emit(&(serde_json::to_string_pretty(&v)? + "\n"));
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "preset {}: errors rms / max after 0.5 s, 10 s runs at 1 ms\n",
        a.preset
    );
    let _ = writeln!(
        s,
        "| case | front axle | sensors | road-wheel estimate, deg | road torque estimate, Nm (peak) | rack force estimate, N | tracking, observer, deg | tracking, full state, deg |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for (c, m, sn, f) in &rows {
        let _ = writeln!(
            s,
            "| {c} | {m} | {sn} | {} | {} ({:.0}) | {} | {} | {} |",
            cell(&f.road_wheel_estimate_deg, 4),
            cell(&f.road_torque_estimate_nm, 2),
            f.road_torque_peak_nm,
            cell(&f.rack_force_estimate_n, 0),
            cell(&f.tracking_observer_deg, 4),
            cell(&f.tracking_full_state_deg, 4),
        );
    }
    crate::emit(&s)
}
