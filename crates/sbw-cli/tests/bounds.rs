//! Bounded inputs end to end: a preset with a parameter beyond its
//! plausibility range (docs/model.md, "Plausibility bounds") is refused by
//! every command that takes it, with the bad-input exit code and the key,
//! the value and the range.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use sbw_tests::cli::{scratch, text};

/// The bad-input exit code (`sbw --help`, docs/daemon.md).
const BAD_INPUT: i32 = 2;

fn sbw() -> Command {
    sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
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
