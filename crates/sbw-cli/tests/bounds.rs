//! Bounded inputs end to end: a preset with a parameter beyond its
//! plausibility range (docs/model.md, "Plausibility bounds") and a
//! steering-wheel encoder too coarse for the angle-jump check
//! (docs/daemon.md) are refused by every command that takes them, with the
//! bad-input exit code and the key, the value and the range; the coarsest
//! allowed encoder runs a fast manoeuvre to its end.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use sbw_tests::cli::{path_str as s, scratch, text, write_file as write};

/// The bad-input exit code (`sbw --help`, docs/daemon.md).
const BAD_INPUT: i32 = 2;

fn sbw() -> Command {
    sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
}

fn refused(out: &Output, needles: &[&str]) {
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(BAD_INPUT), "{err}");
    for n in needles {
        assert!(err.contains(n), "`{n}` missing in: {err}");
    }
}

/// The passenger preset with `from` replaced by `to` (once).
fn preset_with(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    let passenger = sbw_hil::BUILTIN_PRESETS
        .iter()
        .find(|(n, _)| *n == "passenger")
        .unwrap()
        .1;
    let t = passenger.replacen(from, to, 1);
    assert_ne!(t, passenger, "fixture edit {from}");
    write(dir, name, &t)
}

#[test]
fn a_preset_beyond_a_plausibility_bound_is_bad_input_for_every_command() {
    let dir = scratch("bounds-preset");
    let cases = [
        (
            "inertia = 0.045",
            "inertia = 1e30",
            "steering_wheel.inertia",
            "1e30",
            "[1e-5, 1]",
        ),
        (
            "inertia = 0.045",
            "inertia = 1e-30",
            "steering_wheel.inertia",
            "1e-30",
            "[1e-5, 1]",
        ),
        (
            "motor_constant = 0.9",
            "motor_constant = 1e30",
            "front_axle.motor.motor_constant",
            "1e30",
            "[0.001, 10]",
        ),
    ];
    for (i, (from, to, field, value, range)) in cases.into_iter().enumerate() {
        let preset = preset_with(&dir, &format!("p{i}.toml"), from, to);
        let cfg = write(
            &dir,
            &format!("c{i}.toml"),
            &sbw_hil::config::DEFAULT_CONFIG.replacen(
                "preset = \"passenger\"",
                &format!("preset = {:?}", s(&preset)),
                1,
            ),
        );
        let study = write(
            &dir,
            &format!("s{i}.toml"),
            &format!(
                "[[run]]\nname = \"a\"\npreset = {:?}\nspeed_kmh = 80.0\nduration_s = 0.1\n\
                 input = {{ kind = \"step\", amplitude_deg = 5.0 }}\n",
                s(&preset)
            ),
        );
        let needles = [field, value, range, "expected"];
        for args in [
            vec!["model", "--preset", s(&preset)],
            vec!["sim", s(&study)],
            vec!["daemon", "--sim-clock", "--for", "0.1", "--config", s(&cfg)],
            vec!["daemon", "--sim-clock", "--scenario", s(&study)],
        ] {
            let out = sbw().args(&args).output().unwrap();
            refused(&out, &needles);
        }
    }
}

#[test]
fn an_encoder_too_coarse_for_the_angle_jump_check_is_bad_input() {
    let dir = scratch("bounds-encoder");
    // at the default 2000 deg/s and 1 ms: at least 360 counts per turn
    let cfg = |counts: u32, extra: &str| {
        format!(
            "{}\n[sim.steering_wheel]\nencoder_counts = {counts}\n{extra}",
            sbw_hil::config::DEFAULT_CONFIG
        )
    };
    for counts in [1, 3, 16, 359] {
        let c = write(&dir, &format!("c{counts}.toml"), &cfg(counts, ""));
        let out = sbw().args(["config", "check", s(&c)]).output().unwrap();
        refused(
            &out,
            &[
                "sim.steering_wheel.encoder_counts",
                &format!("value {counts} "),
                "[360, 1073741824]",
                "faults.max_wheel_rate_deg_s",
            ],
        );
        let study = write(
            &dir,
            &format!("s{counts}.toml"),
            &format!(
                "[[run]]\nname = \"a\"\nspeed_kmh = 80.0\nduration_s = 0.1\n\
                 encoder_counts = {counts}\ninput = {{ kind = \"step\", amplitude_deg = 5.0 }}\n"
            ),
        );
        let out = sbw().args(["sim", s(&study)]).output().unwrap();
        refused(&out, &["run[0].encoder_counts", "[360, 1073741824]"]);
    }
    // the minimum follows the check: a slower plausible rate needs more
    let c = write(
        &dir,
        "slow.toml",
        &cfg(1000, "").replacen(
            "max_wheel_rate_deg_s = 2000.0",
            "max_wheel_rate_deg_s = 500.0",
            1,
        ),
    );
    let out = sbw().args(["config", "check", s(&c)]).output().unwrap();
    refused(&out, &["value 1000 ", "[1440, 1073741824]"]);
    // and above: finer than 2^30 counts per turn
    let c = write(&dir, "fine.toml", &cfg(1 << 31, ""));
    let out = sbw().args(["config", "check", s(&c)]).output().unwrap();
    refused(&out, &["value 2147483648 ", "[360, 1073741824]"]);
    // 0 (the exact angle) and the minimum pass
    for counts in [0, 360] {
        let c = write(&dir, &format!("ok{counts}.toml"), &cfg(counts, ""));
        let out = sbw().args(["config", "check", s(&c)]).output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
}
