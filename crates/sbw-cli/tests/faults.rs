//! Every injected fault class (docs/safety.md), end to end: each run of
//! `tests/faults/classes.toml` through `sbw daemon --sim-clock --scenario
//! ... --run NAME --trace ... --json`, the same file and the same process
//! a user runs. For each class: the state it ends in and why, the ticks
//! from the fault to the reaction (a fault, or the documented hold), the
//! ticks to zero torque, and that the commanded torque never left the
//! envelope (within `max_torque`, at most one slew step a tick) in any run.
//!
//! `cargo test -p sbw-cli --test faults -- --nocapture` prints the table
//! that docs/safety.md quotes.

use sbw_tests::cli::{scratch, text};
use std::path::Path;

/// The reaction the docs promise for a class.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reaction {
    /// A fault with this reason (the JSON `reason.reason`), reached at most
    /// this many ticks after the fault was injected.
    Fault(&'static str, u64),
    /// The faulted side's samples are held as stale from at most 1 tick
    /// after the fault, then the side is lost (a fault with this reason)
    /// after `health.lost_after_ticks` (20).
    HoldThenFault(&'static str),
    /// Degraded, no fault: the run ends when its duration elapses.
    RunsOn,
}

use Reaction::*;

/// Where the fault removes the data the torque depends on, the reaction
/// (fault or hold) comes within this many ticks (issue 13).
const DATA_LOSS_REACTION_TICKS: u64 = 5;

/// `[health] lost_after_ticks` of the default configuration.
const LOST_AFTER: u64 = 20;

const CLASSES: &[(&str, Reaction)] = &[
    (
        "wheel_lost",
        Fault("steering_wheel_lost", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "axle_lost",
        Fault("front_axle_lost", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "wheel_drive_error",
        Fault("drive_fault", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "axle_drive_error",
        Fault("drive_fault", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "wheel_nan_angle",
        Fault("controller_fault", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "wheel_nan_current",
        Fault("controller_fault", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "axle_nan_current",
        Fault("controller_fault", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "wheel_angle_jump",
        Fault("angle_jump", DATA_LOSS_REACTION_TICKS),
    ),
    (
        "wheel_current_out_of_range",
        Fault("controller_fault", DATA_LOSS_REACTION_TICKS),
    ),
    ("wheel_frozen", HoldThenFault("steering_wheel_lost")),
    ("axle_frozen", HoldThenFault("front_axle_lost")),
    ("wheel_drop_one_in_three", RunsOn),
    ("wheel_delay_one", RunsOn),
    (
        "wheel_delay_beyond_lost",
        Fault("steering_wheel_lost", DATA_LOSS_REACTION_TICKS),
    ),
    ("wheel_duplicate", RunsOn),
    ("stall_5ms", RunsOn),
    // 25 ms of skipped deadlines: 20 consecutive overruns escalate (the
    // wake-up that ends the stall counts them all at once)
    ("stall_25ms", Fault("overrun_escalation", 1)),
    // one overrun a tick: the 20th in a row escalates
    ("overrun_burst", Fault("overrun_escalation", 20)),
];

/// One row of a `--trace` file.
#[derive(Debug)]
struct Row {
    tick: u64,
    state: String,
    torque: f64,
    wheel_health: String,
    axle_health: String,
    stepped: bool,
}

fn read_trace(p: &Path) -> Vec<Row> {
    let t = std::fs::read_to_string(p).unwrap();
    let mut lines = t.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| {
        head.iter()
            .position(|h| *h == n)
            .unwrap_or_else(|| panic!("{n}"))
    };
    let (tick, state, torque, wh, ah, st) = (
        col("tick"),
        col("state"),
        col("motor_torque_nm"),
        col("wheel_health"),
        col("axle_health"),
        col("stepped"),
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Row {
                tick: f[tick].parse().unwrap(),
                state: f[state].to_string(),
                torque: f[torque].parse().unwrap(),
                wheel_health: f[wh].to_string(),
                axle_health: f[ah].to_string(),
                stepped: f[st] == "1",
            }
        })
        .collect()
}

#[test]
fn every_fault_class_is_detected_reacted_to_in_time_and_stays_in_the_envelope() {
    let dir = scratch("faults");
    let root = sbw_tests::cli::root();
    let file = root.join("tests/faults/classes.toml");
    let study = sbw_study::scenario::Study::load(&file).unwrap();
    // the table covers the file, run for run
    let names: Vec<&str> = study.runs.iter().map(|r| r.name.as_str()).collect();
    let ours: Vec<&str> = CLASSES.iter().map(|c| c.0).collect();
    assert_eq!(names, ours, "tests/faults/classes.toml and CLASSES");
    // telemetry off: the runs are about the loop (and share no prefix)
    let cfg = dir.join("quiet.toml");
    let text_cfg = sbw_hil::config::DEFAULT_CONFIG.replacen(
        "enabled = true            # publish",
        "enabled = false           # publish",
        1,
    );
    assert_ne!(text_cfg, sbw_hil::config::DEFAULT_CONFIG);
    std::fs::write(&cfg, text_cfg).unwrap();
    let defaults = sbw_hil::config::DaemonConfig::builtin_default();
    let env = defaults.control.envelope;
    let dt = defaults.period_ms * 1e-3;
    let slew = env.slew_rate * dt;
    let ramp_ticks = (env.ramp_time / dt).ceil() as u64 + 1;
    println!("| run | reason | reaction, ticks | torque zero or not written, ticks after the fault | peak torque, Nm |");
    println!("|---|---|---|---|---|");
    for (spec, (name, want)) in study.runs.iter().zip(CLASSES) {
        let trace = dir.join(format!("{name}.csv"));
        let out = sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
            .args(["daemon", "--sim-clock", "--json", "--config"])
            .arg(&cfg)
            .arg("--scenario")
            .arg(&file)
            .args(["--run", name, "--trace"])
            .arg(&trace)
            .output()
            .unwrap();
        let report: serde_json::Value = serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("{name}: {e}: {}", text(&out.stderr)));
        let reason = report["reason"]["reason"].as_str().unwrap().to_string();
        let rows = read_trace(&trace);
        let at = (spec.inject[0].at_s / dt).round() as u64;
        // the envelope holds in every run, before and after the fault
        let mut prev: Option<f64> = None;
        let mut peak: f64 = 0.0;
        for r in rows.iter().filter(|r| r.stepped) {
            assert!(
                r.torque.abs() <= env.max_torque,
                "{name} tick {}: {}",
                r.tick,
                r.torque
            );
            if let Some(p) = prev {
                assert!(
                    (r.torque - p).abs() <= slew * (1.0 + 1e-9),
                    "{name} tick {}: slew",
                    r.tick
                );
            }
            prev = Some(r.torque);
            peak = peak.max(r.torque.abs());
        }
        let fault_tick = rows
            .iter()
            .find(|r| r.tick >= at && r.state != "active")
            .map(|r| r.tick);
        let (react, zero) = match *want {
            RunsOn => {
                assert_eq!(reason, "duration_elapsed", "{name}: {}", text(&out.stderr));
                assert_eq!(out.status.code(), Some(0), "{name}");
                // the torque kept being commanded after the fault
                assert!(
                    rows.iter()
                        .any(|r| r.tick > at + 100 && r.stepped && r.torque.abs() > 0.1),
                    "{name}: no torque after the fault"
                );
                println!("| `{name}` | runs on (`{reason}`) | - | - | {peak:.2} |");
                continue;
            }
            Fault(why, within) => {
                assert_eq!(reason, why, "{name}: {}", text(&out.stderr));
                let f = fault_tick.unwrap_or_else(|| panic!("{name}: no fault"));
                assert!(
                    f - at <= within,
                    "{name}: fault {} ticks after the injection",
                    f - at
                );
                (f - at, f)
            }
            HoldThenFault(why) => {
                assert_eq!(reason, why, "{name}: {}", text(&out.stderr));
                // held stale from the next tick: the controller does not
                // step on it (wheel) or the observer predicts (axle)
                let side_stale = |r: &Row| {
                    if name.starts_with("wheel") {
                        r.wheel_health != "fresh"
                    } else {
                        r.axle_health != "fresh"
                    }
                };
                let hold = rows
                    .iter()
                    .find(|r| r.tick >= at && side_stale(r))
                    .unwrap()
                    .tick;
                assert!(
                    hold - at <= 1,
                    "{name}: stale only {} ticks after",
                    hold - at
                );
                let f = fault_tick.unwrap_or_else(|| panic!("{name}: no fault"));
                assert!(
                    f - at <= LOST_AFTER + 1,
                    "{name}: lost {} ticks after the injection",
                    f - at
                );
                (hold - at, f)
            }
        };
        assert_ne!(
            out.status.code(),
            Some(0),
            "{name}: a fault is a failed run"
        );
        // from the fault on the torque only falls, and is zero (or no
        // longer written: the last row says stopped) within the ramp
        let from = rows.iter().position(|r| r.tick == zero).unwrap();
        let after: Vec<&Row> = rows[from..].iter().filter(|r| r.stepped).collect();
        for w in after.windows(2) {
            assert!(
                w[1].torque.abs() <= w[0].torque.abs(),
                "{name}: the torque grew in the ramp"
            );
        }
        let last = rows.last().unwrap();
        assert_eq!(last.state, "stopped", "{name}");
        assert!(
            last.tick - zero <= ramp_ticks,
            "{name}: {} ticks to stop",
            last.tick - zero
        );
        let zero_at = after
            .iter()
            .find(|r| r.torque == 0.0)
            .map_or(last.tick, |r| r.tick);
        println!(
            "| `{name}` | `{reason}` | {react} | {} | {peak:.2} |",
            zero_at - at
        );
    }
}
