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
    /// A fault with this reason (the JSON `reason.reason`), reached exactly
    /// this many ticks after the fault was injected (derived from the
    /// design, not read off a run: a sample is judged in the tick it is
    /// read; the overrun escalation counts `overrun.consecutive`).
    Fault(&'static str, u64),
    /// The faulted side's samples are held as stale from the tick of the
    /// fault, then the side is lost (a fault with this reason) this many
    /// ticks after it.
    HoldThenFault(&'static str, u64),
    /// Degraded, no fault: the run ends when its duration elapses.
    RunsOn,
}

use Reaction::*;

/// Where the fault removes the data the torque depends on, the reaction
/// (fault or hold) comes within this many ticks (issue 13); each such
/// class below is held to its exact design value, all of them within it.
const DATA_LOSS_REACTION_TICKS: u64 = 5;

/// `[health] lost_after_ticks` of the default configuration: a side whose
/// sample is this old, or stale this many ticks in a row, is lost.
const LOST_AFTER: u64 = 20;

/// `[sim.front_axle] delay_ticks` of the default configuration: the front
/// axle's samples are one period old when read, so a frozen axle reaches
/// `LOST_AFTER` one tick sooner.
const AXLE_DELAY: u64 = 1;

/// `[overrun] consecutive` of the default configuration.
const CONSECUTIVE: u64 = 20;

const CLASSES: &[(&str, Reaction)] = &[
    ("wheel_lost", Fault("steering_wheel_lost", 0)),
    ("axle_lost", Fault("front_axle_lost", 0)),
    ("wheel_drive_error", Fault("drive_fault", 0)),
    ("axle_drive_error", Fault("drive_fault", 0)),
    ("wheel_nan_angle", Fault("controller_fault", 0)),
    ("wheel_nan_current", Fault("controller_fault", 0)),
    ("axle_nan_current", Fault("controller_fault", 0)),
    ("wheel_angle_jump", Fault("angle_jump", 0)),
    ("wheel_current_out_of_range", Fault("controller_fault", 0)),
    ("axle_nan_angle", Fault("controller_fault", 0)),
    // 100 rad is beyond any wheel travel and reached in one tick: a jump
    ("wheel_angle_out_of_range", Fault("angle_jump", 0)),
    // not an input of the controller
    ("wheel_nan_velocity", RunsOn),
    ("axle_angle_jump", Fault("axle_angle_jump", 0)),
    (
        "wheel_frozen",
        HoldThenFault("steering_wheel_lost", LOST_AFTER),
    ),
    (
        "axle_frozen",
        HoldThenFault("front_axle_lost", LOST_AFTER - AXLE_DELAY),
    ),
    ("wheel_drop_one_in_three", RunsOn),
    ("wheel_delay_one", RunsOn),
    ("wheel_delay_beyond_lost", Fault("steering_wheel_lost", 0)),
    ("wheel_duplicate", RunsOn),
    ("stall_5ms", RunsOn),
    // 25 ms of skipped deadlines: more than `consecutive` overruns, all
    // counted by the wake-up that ends the stall
    ("stall_25ms", Fault("overrun_escalation", 0)),
    // one overrun a tick: the `consecutive`-th in a row escalates
    (
        "overrun_burst",
        Fault("overrun_escalation", CONSECUTIVE - 1),
    ),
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
    command: f64,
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
    let (tick, state, torque, wh, ah, st, cmd) = (
        col("tick"),
        col("state"),
        col("motor_torque_nm"),
        col("wheel_health"),
        col("axle_health"),
        col("stepped"),
        col("wheel_command_nm"),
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
                command: f[cmd].parse().unwrap(),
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
    // the classes that remove data are held to the 5 ticks
    for (name, want) in CLASSES {
        if let Fault(_, t) | HoldThenFault(_, t) = want {
            let data = !name.starts_with("stall") && !name.starts_with("overrun");
            let react = if let HoldThenFault(..) = want { 0 } else { *t };
            assert!(!data || react <= DATA_LOSS_REACTION_TICKS, "{name}");
        }
    }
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
            Fault(why, ticks) => {
                assert_eq!(reason, why, "{name}: {}", text(&out.stderr));
                let f = fault_tick.unwrap_or_else(|| panic!("{name}: no fault"));
                assert_eq!(f - at, ticks, "{name}: fault ticks after the injection");
                (f - at, f)
            }
            HoldThenFault(why, lost) => {
                assert_eq!(reason, why, "{name}: {}", text(&out.stderr));
                // held stale from the fault's tick: the controller does not
                // step on it (wheel) or the observer predicts (axle)
                let wheel = name.starts_with("wheel");
                let side_stale = |r: &Row| {
                    if wheel {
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
                assert_eq!(hold, at, "{name}: stale from the fault's tick");
                let f = fault_tick.unwrap_or_else(|| panic!("{name}: no fault"));
                assert_eq!(f - at, lost, "{name}: lost ticks after the injection");
                if wheel {
                    // the hold: no step on a stale sample and the wheel's
                    // command unchanged until the wheel is lost
                    let held: Vec<&Row> =
                        rows.iter().filter(|r| r.tick >= at && r.tick < f).collect();
                    assert!(held.iter().all(|r| !r.stepped), "{name}: stepped");
                    assert!(
                        held.windows(2).all(|w| w[0].command == w[1].command),
                        "{name}: the held command changed"
                    );
                }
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

#[test]
fn sbw_sim_runs_the_same_file_and_ends_each_run_as_the_daemon_does() {
    // the file's own [[expect]] entries bound the ticks from the injection
    // to the fault; here each run's end must be the daemon's
    let file = sbw_tests::cli::root().join("tests/faults/classes.toml");
    let out = sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
        .args(["sim", "--json"])
        .arg(&file)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let expectations = doc["expectations"].as_array().unwrap();
    assert_eq!(expectations.len(), CLASSES.len(), "one expectation a run");
    for e in expectations {
        assert_eq!(e["ok"], true, "{e}");
    }
    let runs = doc["runs"].as_array().unwrap();
    assert_eq!(runs.len(), CLASSES.len());
    for (r, (name, want)) in runs.iter().zip(CLASSES) {
        assert_eq!(r["name"], *name);
        let reason = r["fault"]["reason"]["reason"].as_str();
        match want {
            Fault(why, _) | HoldThenFault(why, _) => assert_eq!(reason, Some(*why), "{name}: {r}"),
            RunsOn => assert!(r["fault"].is_null(), "{name}: {}", r["fault"]),
        }
    }
}

#[test]
fn injected_faults_run_on_the_real_clock_only_when_asked_and_always_say_so() {
    let dir = scratch("faults-optin");
    let cfg = dir.join("inject.toml");
    std::fs::write(
        &cfg,
        "[telemetry]\nenabled = false\n\n[[inject]]\nkind = \"lost\"\ntarget = \"front_axle\"\nat_s = 0.5\n",
    )
    .unwrap();
    let run = |extra: &[&str]| {
        sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
            .args(["daemon", "--for", "1", "--config"])
            .arg(&cfg)
            .args(extra)
            .output()
            .unwrap()
    };
    // the real clock without --inject-faults: refused before anything runs
    let out = run(&[]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("inject") && err.contains("--inject-faults"),
        "{err}"
    );
    assert!(
        !err.contains("Active") && !err.contains("active"),
        "it ran: {err}"
    );
    // on the simulated clock: runs, says so, ends in the injected fault
    let out = run(&["--sim-clock"]);
    let err = text(&out.stderr);
    assert!(err.contains("INJECTING 1 FAULT(S)"), "{err}");
    assert_eq!(out.status.code(), Some(3), "{err}");
}

#[test]
fn a_front_axle_encoder_too_coarse_for_the_axle_jump_check_is_refused() {
    // passenger preset: twice the no-load speed 12 V / 0.9 Nm/A is
    // 26.7 rad/s, 1528 deg/s; one count at most half of 1.528 deg: at
    // least ceil(720000 / 1528) = 472 counts per turn at 1 ms
    let dir = scratch("faults-axle-encoder");
    for (counts, code) in [(100u32, 2), (471, 2), (472, 0), (0, 0)] {
        let cfg = dir.join(format!("ax{counts}.toml"));
        std::fs::write(
            &cfg,
            format!("[telemetry]\nenabled = false\n[sim.front_axle]\nencoder_counts = {counts}\n"),
        )
        .unwrap();
        let out = sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
            .args(["config", "check"])
            .arg(&cfg)
            .output()
            .unwrap();
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{counts}: {err}");
        if code != 0 {
            assert!(
                err.contains("sim.front_axle.encoder_counts")
                    && err.contains(&format!("value {counts}"))
                    && err.contains("[472, 1073741824]"),
                "{err}"
            );
        }
    }
}
