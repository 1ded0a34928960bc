//! The `sbw` binary end to end: the exit-code table, configuration
//! errors, what `--scenario` overrides, real signals, and the JSON
//! interfaces other tools build on. What the loop does on a stop request,
//! a fault or a stall is tested on the simulated clock in
//! `tests/daemon.rs`; here only what needs the process.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use sbw_tests::cli::{path_str as s, scratch, text, write_file as write};

/// Real-clock daemon runs compete for the two CPUs; run them one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn sbw() -> Command {
    sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
}

/// The default configuration for runs on the real clock of a shared,
/// loaded test machine: overrun escalation off, and late samples neither
/// stale nor lost within 10 s (these tests are about exits and signals;
/// overruns and sample health are tested on the simulated clock).
fn lenient_config(dir: &Path) -> PathBuf {
    let text = sbw_hil::config::DEFAULT_CONFIG
        .replace("consecutive = 20", "consecutive = 1000000")
        .replace("max_in_window = 100", "max_in_window = 1000")
        + "\n[health]\nstale_after_ticks = 1000\nlost_after_ticks = 10000\n";
    assert!(text.contains("consecutive = 1000000") && text.contains("max_in_window = 1000"));
    write(dir, "lenient.toml", &text)
}

/// A short scenario file: one run of a 5 deg step at 80 km/h for 0.3 s,
/// with `expect` appended.
fn scenario(dir: &Path, name: &str, expect: &str) -> PathBuf {
    let text = format!(
        "description = \"cli fixture\"\n\
         [defaults]\nspeed_kmh = 80.0\nduration_s = 0.3\neps = false\n\
         input = {{ kind = \"step\", amplitude_deg = 5.0, start_s = 0.05, rise_s = 0.05 }}\n\
         [[run]]\nname = \"a\"\npreset = \"passenger\"\n{expect}"
    );
    write(dir, name, &text)
}

/// A preset that diverges at 120 km/h under the controller: the passenger
/// car with the printed (oversteering) Table 3 vehicle. The closed loop
/// faults on an out-of-range front-axle current after about 8 s
/// (`tests/daemon.rs`, `a_diverging_plant_is_a_fault_not_ignored`).
fn diverging_preset(dir: &Path) -> PathBuf {
    let text = |name: &str| {
        sbw_hil::BUILTIN_PRESETS
            .iter()
            .find(|(n, _)| *n == name)
            .unwrap()
            .1
    };
    let vehicle = |t: &'static str| {
        let from = t.find("[vehicle]").unwrap();
        let to = from + t[from..].find("\n[tire]").unwrap();
        &t[from..to]
    };
    let passenger = text("passenger");
    let out = passenger.replace(vehicle(passenger), vehicle(text("paper-printed")));
    assert!(out.contains("l_f = 1.4"));
    write(dir, "diverging.toml", &out)
}

#[test]
fn every_exit_code_of_the_table() {
    let dir = scratch("cli-codes");
    let ok = scenario(&dir, "ok.toml", "");
    // 0: a clean stop, a passing study, a valid file
    let out = sbw()
        .args(["daemon", "--sim-clock", "--for", "0.5", "--json"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["faulted"], false);
    assert_eq!(v["reason"]["reason"], "duration_elapsed");
    let out = sbw().args(["sim", s(&ok)]).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let out = sbw()
        .args(["config", "check", "configs/default.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    // 1: a runtime failure (the CSV cannot be created)
    let missing = dir.join("no-such-dir").join("x.csv");
    let out = sbw()
        .args(["sim", s(&ok), "--out", s(&missing)])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("x.csv"), "{}", text(&out.stderr));
    // 2: bad input: a value out of range in a config, a scenario, an
    // argument; an unknown preset
    let bad_cfg = write(
        &dir,
        "bad.toml",
        &sbw_hil::config::DEFAULT_CONFIG.replace("mu = 1.0", "mu = 9.0"),
    );
    let bad_scenario = write(
        &dir,
        "bad_scenario.toml",
        &std::fs::read_to_string(&ok)
            .unwrap()
            .replace("speed_kmh = 80.0", "speed_kmh = 500.0"),
    );
    for args in [
        vec!["daemon", "--config", s(&bad_cfg)],
        vec!["config", "check", s(&bad_cfg)],
        vec!["sim", s(&bad_scenario)],
        vec!["daemon", "--sim-clock", "--scenario", s(&bad_scenario)],
        // (`--for -1` would be a usage error: clap reads `-1` as a flag)
        vec!["daemon", "--for=-1"],
        vec!["model", "--preset", "nonesuch"],
    ] {
        let out = sbw().args(&args).output().unwrap();
        assert_eq!(
            out.status.code(),
            Some(2),
            "{args:?}: {}",
            text(&out.stderr)
        );
    }
    // 3: a fault stop, the daemon's and a study's
    let preset = diverging_preset(&dir);
    let fault_cfg = write(
        &dir,
        "fault.toml",
        &sbw_hil::config::DEFAULT_CONFIG
            .replace("preset = \"passenger\"", "preset = \"diverging.toml\"")
            .replace("speed_kmh = 80.0", "speed_kmh = 120.0"),
    );
    let out = sbw()
        .args([
            "daemon",
            "--sim-clock",
            "--config",
            s(&fault_cfg),
            "--for",
            "20",
        ])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(
        err.contains("active -> fault (controller fault: input out of range)")
            && err.contains("torque ramped to zero"),
        "{err}"
    );
    let diverging = write(
        &dir,
        "diverging_scenario.toml",
        &std::fs::read_to_string(&ok)
            .unwrap()
            .replace(
                "preset = \"passenger\"",
                &format!("preset = {:?}", s(&preset)),
            )
            .replace("speed_kmh = 80.0", "speed_kmh = 120.0")
            .replace("duration_s = 0.3", "duration_s = 20.0"),
    );
    let out = sbw().args(["sim", s(&diverging)]).output().unwrap();
    assert_eq!(out.status.code(), Some(3), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("fault"), "{}", text(&out.stderr));
    // 4: real-time required and not available
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = without_rt_privileges(&lenient_config(&dir), &["--require-rt"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{err}");
    assert!(err.contains("require-rt"), "{err}");
    // 5: a study's expectation failed (an RMS cannot be negative)
    let fails = scenario(
        &dir,
        "fails.toml",
        "[[expect]]\nkind = \"bound\"\nrun = \"a\"\nmetric = \"rms_feedback_torque_nm\"\nmax = -1.0\n",
    );
    let out = sbw().args(["sim", s(&fails)]).output().unwrap();
    assert_eq!(out.status.code(), Some(5), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("[FAIL]"));
    // 64: usage: an unknown flag, arguments that do not go together
    for args in [
        vec!["daemon", "--no-such-flag"],
        vec!["daemon", "--run", "a"],
        vec!["daemon", "--for", "-1"],
        vec!["daemon", "--sim-clock"],
        vec!["sim"],
    ] {
        let out = sbw().args(&args).output().unwrap();
        assert_eq!(
            out.status.code(),
            Some(64),
            "{args:?}: {}",
            text(&out.stderr)
        );
    }
}

/// `sbw daemon` on the real clock without CAP_SYS_NICE (we may be root)
/// and with a zero RT-priority rlimit.
fn without_rt_privileges(cfg: &Path, extra: &[&str]) -> Output {
    Command::new("setpriv")
        .args([
            "--bounding-set=-sys_nice,-ipc_lock",
            "--inh-caps=-sys_nice,-ipc_lock",
            "--",
            "prlimit",
            "--rtprio=0",
            "--memlock=65536",
            "--",
            env!("CARGO_BIN_EXE_sbw"),
            "daemon",
            "--config",
            s(cfg),
            "--for",
            "0.3",
        ])
        .args(extra)
        .output()
        .expect("setpriv and prlimit (util-linux) are part of the base system")
}

#[test]
fn without_rt_privileges_it_warns_and_runs() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("cli-nort");
    let out = without_rt_privileges(&lenient_config(&dir), &[]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("no real-time privileges"), "{err}");
}

#[test]
fn configuration_errors_name_the_file_and_the_key() {
    let dir = scratch("cli-cfg");
    let bad = write(
        &dir,
        "bad.toml",
        &sbw_hil::config::DEFAULT_CONFIG.replace("mu = 1.0", "mu = 9.0"),
    );
    for args in [
        vec!["daemon", "--config", s(&bad)],
        vec!["config", "check", s(&bad)],
    ] {
        let out = sbw().args(&args).output().unwrap();
        let err = text(&out.stderr);
        assert!(
            err.contains("bad.toml") && err.contains("mu") && err.contains("value 9"),
            "{err}"
        );
    }
    let health = write(
        &dir,
        "health.toml",
        &format!(
            "{}\n[health]\nlost_after_ticks = 1\n",
            sbw_hil::config::DEFAULT_CONFIG
        ),
    );
    let out = sbw()
        .args(["config", "check", s(&health)])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("health.lost_after_ticks") && err.contains("[2, 10000]"),
        "{err}"
    );
    let out = sbw()
        .args(["config", "check", "configs/can.toml"])
        .output()
        .unwrap();
    // the CAN example checks, and says each bus' worst-case load
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let checked = String::from_utf8(out.stdout).unwrap();
    assert!(
        checked.contains("can0: worst-case bus load")
            && checked.contains("can1: worst-case bus load"),
        "{checked}"
    );
    // `config default` prints a file that checks
    let out = sbw().args(["config", "default"]).output().unwrap();
    let p = write(
        &dir,
        "default.toml",
        &String::from_utf8(out.stdout).unwrap(),
    );
    let out = sbw().args(["config", "check", s(&p)]).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
}

#[test]
fn input_files_that_are_devices_fifos_or_too_large_are_refused_unread() {
    // each would block or grow without bound if it were read (issue 13,
    // item 3): refused at once with the path and why, exit 2
    let dir = scratch("cli-inputs");
    let fifo = dir.join("fifo.toml");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let big = write(
        &dir,
        "big.toml",
        &"#".repeat(sbw_hil::input::MAX_INPUT_BYTES as usize + 1),
    );
    let preset_dev = write(
        &dir,
        "preset-dev.toml",
        &sbw_hil::config::DEFAULT_CONFIG.replacen(
            "preset = \"passenger\"",
            "preset = \"/dev/zero\"",
            1,
        ),
    );
    assert!(std::fs::read_to_string(&preset_dev)
        .unwrap()
        .contains("/dev/zero"));
    for (args, want) in [
        (
            vec!["config", "check", "/dev/zero"],
            "not a regular file (a character device)",
        ),
        (
            vec!["config", "check", s(&fifo)],
            "not a regular file (a FIFO)",
        ),
        (
            vec!["daemon", "--sim-clock", "--for", "1", "--config", s(&fifo)],
            "a FIFO",
        ),
        (vec!["sim", s(&fifo)], "not a regular file (a FIFO)"),
        (
            vec!["config", "check", s(&big)],
            "too large: expected at most 1048576 bytes",
        ),
        (
            vec!["config", "check", s(&preset_dev)],
            "preset: unknown preset `/dev/zero`",
        ),
    ] {
        let out = sbw().args(&args).output().unwrap();
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn paths_and_files_are_not_trusted() {
    // issue 13, item 10: a run's name names output files, so a path in it
    // is refused; a file that is not TOML is reported by line and column,
    // never echoed (a preset path may name any file)
    let dir = scratch("cli-paths");
    let sc = write(
        &dir,
        "evil.toml",
        "[[run]]\nname = \"../../evil\"\nspeed_kmh = 80.0\nduration_s = 1.0\n\
         input = { kind = \"step\", amplitude_deg = 15.0, start_s = 0.5, rise_s = 0.05 }\n",
    );
    let out = sbw().args(["sim", s(&sc)]).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("run[0].name") && err.contains("../../evil"),
        "{err}"
    );
    let secret = write(&dir, "secret", "root:S3CRET-HASH:19000:0:99999:7:::\n");
    let cfg = write(
        &dir,
        "leak.toml",
        &sbw_hil::config::DEFAULT_CONFIG.replacen(
            "preset = \"passenger\"",
            &format!("preset = {:?}", secret.display().to_string()),
            1,
        ),
    );
    let out = sbw().args(["config", "check", s(&cfg)]).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("preset") && err.contains("line 1, column"),
        "{err}"
    );
    assert!(!err.contains("S3CRET") && !err.contains("19000"), "{err}");
}

#[test]
fn a_scenario_says_which_settings_it_overrides() {
    let dir = scratch("cli-overrides");
    let sc = scenario(&dir, "ok.toml", "");
    let cfg = write(&dir, "plain.toml", sbw_hil::config::DEFAULT_CONFIG);
    let fields = "preset, speed_kmh, mu, period_ms, sim.steering_wheel.encoder_counts, \
                  driver.input, inject and control.scheduling, control.compensation.enabled, \
                  control.schedule, control.fixed";
    for (with_config, prefix) in [(true, "overrides the config's "), (false, "overrides ")] {
        let mut c = sbw();
        c.args(["daemon", "--sim-clock", "--scenario", s(&sc), "--json"]);
        if with_config {
            c.args(["--config", s(&cfg)]);
        }
        let out = c.output().unwrap();
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(0), "{err}");
        let line = err
            .lines()
            .find(|l| l.contains("scenario") && l.contains("run a"))
            .unwrap_or_else(|| panic!("no override line in: {err}"));
        assert!(line.ends_with(&format!("{prefix}{fields}")), "{line}");
        // the scenario's duration (0.3 s) is the run's length
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["reason"]["reason"], "duration_elapsed");
        let stop = v["events"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["to"] == "stopping")
            .unwrap();
        assert_eq!(stop["tick"], 300);
    }
}

#[test]
fn the_daemon_runs_on_the_real_clock_and_stops_cleanly() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("cli-run");
    let cfg = lenient_config(&dir);
    let out = sbw()
        .args(["daemon", "--config", s(&cfg), "--for", "0.5", "--json"])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(
        err.contains("init -> enabling")
            && err.contains("enabling -> active")
            && err.contains("torque ramped to zero"),
        "{err}"
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["state"], "stopped");
    assert_eq!(v["faulted"], false);
    assert_eq!(v["reason"]["reason"], "duration_elapsed");
    // the run counts periods, skipped deadlines included: 500 before the
    // stop, then the ramp
    let ticks = v["counters"]["ticks"].as_u64().unwrap();
    let skipped = v["counters"]["skipped"].as_u64().unwrap();
    assert!(ticks + skipped > 500, "{ticks} + {skipped}");
    // every tick's wake-up and compute time reached the histograms
    assert_eq!(v["stats"]["wake_latency"]["count"].as_u64(), Some(ticks));
    assert_eq!(v["stats"]["compute"]["count"].as_u64(), Some(ticks));
}

fn signal(pid: u32, sig: &str) {
    assert!(Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success());
}

#[test]
fn sigint_and_sigterm_stop_cleanly() {
    // A real signal reaches the handler and the loop stops cleanly. What
    // a second request during the ramp does is tested on the simulated
    // clock (tests/daemon.rs): here its timing would be luck.
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("cli-sig");
    let cfg = lenient_config(&dir);
    for sig in ["-INT", "-TERM"] {
        let mut child = sbw()
            .args(["daemon", "--config", s(&cfg), "--json"])
            .stderr(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let r = sbw_tests::cli::lines(child.stderr.take().unwrap());
        sbw_tests::cli::wait_for(
            &r,
            |l| l.contains("enabling -> active"),
            "enabling -> active",
        );
        signal(child.id(), sig);
        let seen: String = r.iter().map(|l| l + "\n").collect();
        let mut stdout = Vec::new();
        child
            .stdout
            .take()
            .unwrap()
            .read_to_end(&mut stdout)
            .unwrap();
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(0), "{sig}: {seen}");
        assert!(
            seen.contains("active -> stopping (stop requested)"),
            "{sig}: {seen}"
        );
        let v: serde_json::Value = serde_json::from_slice(&stdout).unwrap();
        assert_eq!(v["reason"]["reason"], "stop_requested", "{sig}");
        assert_eq!(v["faulted"], false);
    }
}

#[test]
fn sim_clock_runs_are_deterministic() {
    let run = || {
        sbw()
            .args(["daemon", "--sim-clock", "--for", "3", "--json"])
            .output()
            .unwrap()
    };
    let (a, b) = (run(), run());
    assert_eq!(a.status.code(), Some(0), "{}", text(&a.stderr));
    // the whole report but its telemetry section: whether the default
    // prefix was free depends on the other tests running at the same time
    // (a taken prefix only disables publishing), not on the run
    let report = |o: &std::process::Output| {
        let mut v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let t = v.as_object_mut().unwrap().remove("telemetry");
        assert!(t.is_some(), "the report has a telemetry section");
        v
    };
    assert_eq!(report(&a), report(&b));
}

#[test]
fn model_and_gains_json_have_the_documented_keys() {
    let out = sbw()
        .args(["model", "--preset", "paper", "--speed", "80", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for name in [
        "steering_wheel",
        "front_axle",
        "vehicle",
        "road_wheel_plant",
        "eps",
    ] {
        let s = &v["subsystems"][name];
        for k in [
            "params",
            "A",
            "B",
            "Ad",
            "Bd",
            "eigenvalues",
            "steady_state_gain",
        ] {
            assert!(!s[k].is_null(), "{name}.{k}");
        }
    }
    let out = sbw().args(["gains", "--json"]).output().unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let bands = v["bands"].as_array().unwrap();
    assert_eq!(bands.len(), 3);
    for b in bands {
        for k in [
            "speed_kmh",
            "angle_deg",
            "Ad",
            "Bd",
            "Q",
            "R",
            "K",
            "closed_loop_poles",
        ] {
            assert!(!b[k].is_null(), "band {k}");
        }
    }
    // wheel sync's road-torque feed-forward as designed: on by default,
    // its dead band resolved from the preset's rack friction (passenger:
    // none; passenger-feel: 150 N x 0.12 m)
    let rt = &v["wheel_sync_road_torque"];
    assert_eq!(rt["feedforward"], true, "{rt}");
    assert_eq!(rt["filter_s"], 0.03, "{rt}");
    assert_eq!(rt["deadband_nm"], 0.0, "{rt}");
    let out = sbw()
        .args(["gains", "--json", "--preset", "passenger-feel"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        v["wheel_sync_road_torque"]["deadband_nm"].as_f64(),
        Some(150.0 * 0.12)
    );
    // the reference_model law's rendered column friction: the preset's EPS
    // column's (1.5 / 1.9 Nm) less its rack's (150 / 200 N) through the
    // 0.12 m steering arm over the ratio 15: 0.3 / 0.3 Nm
    let rm = &v["reference_model"];
    assert_eq!(rm["road_torque_filter_hz"], 25.0, "{rm}");
    assert_eq!(
        rm["eps_column_friction_nm"],
        serde_json::json!([1.5, 1.9]),
        "{rm}"
    );
    for (k, want) in [
        ("column_friction_coulomb_nm", 1.5 - 150.0 * 0.12 / 15.0),
        ("column_friction_stiction_nm", 1.9 - 200.0 * 0.12 / 15.0),
    ] {
        let got = rm[k].as_f64().unwrap();
        assert!((got - want).abs() < 1e-12, "{k}: {got} against {want}");
    }
    let out = sbw()
        .args(["gains", "--preset", "passenger-feel"])
        .output()
        .unwrap();
    assert!(
        text(&out.stdout).contains("== reference_model law"),
        "{}",
        text(&out.stdout)
    );
}

/// `sbw gains --calibrate-k-feel`: bands 1 and 2 at a ratio within the
/// calibration's tolerance of 1, and the text gives the values as a
/// scenario key and as a daemon configuration that `sbw config check`
/// accepts.
#[test]
fn gains_calibrate_k_feel_prints_a_schedule_that_loads() {
    let out = sbw()
        .args(["gains", "--calibrate-k-feel", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let bands = v.as_array().unwrap();
    assert_eq!(bands.len(), 2);
    for b in bands {
        let r = b["ratio"].as_f64().unwrap();
        assert!(
            (r - 1.0).abs() <= sbw_study::calibrate::RATIO_TOLERANCE,
            "{b}"
        );
        assert!(b["table4_ratio"].as_f64().unwrap() > 1.0 + sbw_study::calibrate::RATIO_TOLERANCE);
    }
    let out = sbw()
        .args(["gains", "--calibrate-k-feel"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let t = text(&out.stdout);
    assert!(t.contains("k_feel_bands = [0.14, "), "{t}");
    let cfg = &t[t
        .find("[control.schedule]")
        .expect("a [control.schedule] section")..];
    let dir = scratch("cli-calibrate");
    let path = dir.join("calibrated.toml");
    std::fs::write(&path, cfg).unwrap();
    let out = sbw().args(["config", "check"]).arg(&path).output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
}

#[test]
fn under_systemd_the_daemon_notifies_ready_watchdog_and_stopping() {
    // A real notification socket, as systemd gives a Type=notify service:
    // READY=1 once the drives are in closed loop, WATCHDOG=1 while the
    // loop ticks (WATCHDOG_USEC = 200 ms: a ping every 100 ms), STOPPING=1
    // when the stop ramp begins, in that order.
    use std::os::unix::net::UnixDatagram;
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("cli-notify");
    let cfg = lenient_config(&dir);
    let sock_path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&sock_path);
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(core::time::Duration::from_millis(200)))
        .unwrap();
    let mut child = sbw()
        .args(["daemon", "--config", s(&cfg), "--for", "1.0"])
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "200000")
        .env_remove("WATCHDOG_PID")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 2048];
    loop {
        match sock.recv(&mut buf) {
            Ok(n) => got.push(String::from_utf8_lossy(&buf[..n]).into_owned()),
            Err(_) => {
                if child.try_wait().unwrap().is_some() {
                    // drain what is left
                    while let Ok(n) = sock.recv(&mut buf) {
                        got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
                    }
                    break;
                }
            }
        }
    }
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "{got:?}");
    let pos = |m: &str| got.iter().position(|g| g == m);
    let ready = pos("READY=1").unwrap_or_else(|| panic!("no READY: {got:?}"));
    let stopping = pos("STOPPING=1").unwrap_or_else(|| panic!("no STOPPING: {got:?}"));
    assert!(ready < stopping, "{got:?}");
    // a 1 s run with a 100 ms ping period: several pings, all while running
    let pings: Vec<usize> = got
        .iter()
        .enumerate()
        .filter(|(_, g)| *g == "WATCHDOG=1")
        .map(|(i, _)| i)
        .collect();
    assert!(pings.len() >= 3, "{got:?}");
    assert!(got.iter().any(|g| g.starts_with("STATUS=")), "{got:?}");
}

/// A scenario's run is checked against the configuration it overrides:
/// 0.5 ms ticks need the CAN drives' encoder estimates at 2 kHz.
#[test]
fn a_scenario_is_checked_against_the_can_configuration() {
    let dir = scratch("cli-can-scenario");
    let sc = write(
        &dir,
        "fast.toml",
        "[[run]]\nname = \"fast\"\nspeed_kmh = 80.0\nduration_s = 1.0\nperiod_ms = 0.5\n\
         input = { kind = \"sine\", amplitude_deg = 10.0, frequency_hz = 0.5 }\n",
    );
    let out = sbw()
        .args([
            "daemon",
            "--config",
            "configs/can.toml",
            "--scenario",
            s(&sc),
        ])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("encoder_rate_hz") && err.contains("[2000"),
        "{err}"
    );
}

/// Nothing the daemon prints can stop it: with stderr on a full device
/// (every write fails) the real-clock loop runs, ramps and stops cleanly,
/// and counts the lines it could not write (issue 13, item 1; the rest of
/// that issue is still open).
#[test]
fn an_unwritable_stderr_does_not_stop_the_daemon() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("cli-full");
    let cfg = lenient_config(&dir);
    let full = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .unwrap();
    let out = sbw()
        .args(["daemon", "--config", s(&cfg), "--for", "0.5", "--json"])
        .args(["--report-every", "0.1"])
        .stderr(full)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["reason"]["reason"], "duration_elapsed");
    assert!(v["stderr_failures"].as_u64().unwrap() > 0, "{v}");
}

/// HUP and QUIT stop the daemon like TERM (a ramp, exit 0); USR1, USR2,
/// ALRM and PIPE are ignored; on the real clock and on the simulated one
/// (issue 13, item 2).
#[test]
fn every_signal_stops_the_daemon_with_its_ramp_or_is_ignored() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("cli-signals");
    let cfg = lenient_config(&dir);
    for (sim_clock, stop) in [
        (false, "-HUP"),
        (false, "-QUIT"),
        (true, "-QUIT"),
        (true, "-HUP"),
    ] {
        let mut c = sbw();
        c.args(["daemon", "--config", s(&cfg), "--json", "--for"]);
        // the simulated clock runs about 3000x real time: 1e5 s is long
        c.arg(if sim_clock { "100000" } else { "30" });
        if sim_clock {
            c.arg("--sim-clock");
        }
        let child = c
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        sbw_hil::clock::idle_ms(700);
        for ignored in ["-USR1", "-USR2", "-ALRM", "-PIPE"] {
            signal(child.id(), ignored);
        }
        sbw_hil::clock::idle_ms(200);
        signal(child.id(), stop);
        let out = child.wait_with_output().unwrap();
        let what = format!("sim clock {sim_clock}, {stop}: {}", text(&out.stderr));
        assert_eq!(out.status.code(), Some(0), "{what}");
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["reason"]["reason"], "stop_requested", "{what}");
        assert_eq!(v["state"], "stopped", "{what}");
    }
}

/// One refusal: the arguments, the exit code, what the message must say
/// (key, value, range) and what it must not (the wrong key, Rust's debug
/// form).
struct Refusal<'a> {
    args: Vec<String>,
    code: i32,
    says: &'a [&'a str],
    never: &'a [&'a str],
}

fn check_refusals(cases: &[Refusal<'_>]) {
    for c in cases {
        let out = sbw().args(&c.args).output().unwrap();
        let err = text(&out.stderr);
        let what = format!("{:?}: {err}", c.args);
        assert_eq!(out.status.code(), Some(c.code), "{what}");
        for w in c.says {
            assert!(err.contains(w), "wants {w:?}: {what}");
        }
        for w in c.never.iter().chain(&["Some(", "Os {", "(file)"]) {
            assert!(!err.contains(w), "must not say {w:?}: {what}");
        }
    }
}

/// A scenario of `runs` (names) sharing `defaults`, with `extra` appended.
fn study(dir: &Path, name: &str, defaults: &str, runs: &[&str], extra: &str) -> PathBuf {
    let mut t = format!(
        "[defaults]\nspeed_kmh = 80.0\nduration_s = 0.2\neps = false\n\
         input = {{ kind = \"step\", amplitude_deg = 5.0, start_s = 0.05, rise_s = 0.05 }}\n{defaults}\n"
    );
    for r in runs {
        t += &format!("[[run]]\nname = \"{r}\"\n");
    }
    write(dir, name, &(t + extra))
}

/// The passenger preset with one line changed, and a configuration using it.
fn preset_config(dir: &Path, tag: &str, from: &str, to: &str) -> PathBuf {
    let p = sbw_hil::BUILTIN_PRESETS[0].1;
    assert!(p.contains(from), "{from}");
    write(dir, &format!("{tag}-preset.toml"), &p.replacen(from, to, 1));
    write(
        dir,
        &format!("{tag}.toml"),
        &format!("preset = \"{tag}-preset.toml\"\n"),
    )
}

/// Issue 13, item 9: exit codes and errors that name the real key, the
/// value and the range, in words (never Rust's debug form), before
/// anything runs.
#[test]
fn errors_name_the_real_key_value_and_range_with_the_bad_input_code() {
    let dir = scratch("cli-keys");
    let sv = |v: &[&str]| v.iter().map(|a| a.to_string()).collect::<Vec<_>>();
    let bad_preset = study(
        &dir,
        "bad-preset.toml",
        "preset = \"no-such.toml\"",
        &["a"],
        "",
    );
    let lqr = preset_config(&dir, "lqr", "inductance = 0.00035", "inductance = 1e30");
    let damping = preset_config(&dir, "damping", "damping = 0.03 ", "damping = 1e308 ");
    let slew = write(&dir, "slew.toml", "[control.envelope]\nslew_rate = 0.001\n");
    let defaults_range = study(&dir, "defaults-range.toml", "mu = 9.0", &["a"], "");
    let defaults_type = study(&dir, "defaults-type.toml", "mu = \"dry\"", &["a", "b"], "");
    let expect = |name: &str, e: &str| {
        study(
            &dir,
            name,
            "",
            &["a"],
            &format!("[[expect]]\nkind = \"bound\"\nrun = \"a\"\n{e}\n"),
        )
    };
    let metric = expect("metric.toml", "metric = \"no_such_metric\"\nmin = 1.0");
    let empty = expect(
        "empty.toml",
        "metric = \"rms_torque_nm\"\nmin = 2.0\nmax = 1.0",
    );
    let nan = expect("nan.toml", "metric = \"rms_torque_nm\"\nmax = nan");
    let ok = study(&dir, "ok.toml", "", &["a"], "");
    let syntax = write(&dir, "syntax.toml", "speed_kmh = 80.0\n\n[rt\n");
    let cases = [
        Refusal {
            args: sv(&["daemon", "--sim-clock", "--scenario", s(&bad_preset)]),
            code: 2,
            says: &["bad-preset.toml: run[0].preset", "no-such.toml"],
            never: &["builtin:default"],
        },
        // an inductance of 1e30 H made the LQR design fail where `config
        // check` used to say ok; the plausibility bounds (item 11) now
        // refuse it first, by name
        Refusal {
            args: sv(&["config", "check", s(&lqr)]),
            code: 2,
            says: &[
                "lqr.toml: preset",
                "lqr-preset.toml",
                "steering_wheel.inductance",
                "[1e-6, 1]",
            ],
            never: &[],
        },
        Refusal {
            args: sv(&["bench", "loop", "--priority", "0", "--seconds", "1"]),
            code: 2,
            says: &["--priority: value 0", "[1, 99]"],
            never: &[],
        },
        Refusal {
            args: sv(&["bench", "loop", "--priority", "100", "--seconds", "1"]),
            code: 2,
            says: &["--priority: value 100", "[1, 99]"],
            never: &[],
        },
        Refusal {
            args: sv(&["model", "--speed", "1000"]),
            code: 2,
            says: &["--speed: value 1000", "[2, 120] km/h"],
            never: &["277.7", "69.4", "`speed`"],
        },
        Refusal {
            args: sv(&["model", "--preset", s(&dir.join("damping-preset.toml"))]),
            code: 2,
            says: &["steering_wheel.damping", "1e308"],
            never: &["`period`"],
        },
        Refusal {
            args: sv(&["config", "check", s(&damping)]),
            code: 2,
            says: &["damping.toml: preset", "steering_wheel.damping", "1e308"],
            never: &["`period`"],
        },
        Refusal {
            args: sv(&["config", "check", s(&slew)]),
            code: 2,
            says: &["control.envelope.slew_rate: value 0.001", "[1.5, 1000]"],
            never: &["ramp_time", "missing field"],
        },
        Refusal {
            args: sv(&["sim", s(&defaults_range)]),
            code: 2,
            says: &["defaults.mu: value 9", "[0.05, 2]"],
            never: &["run[0]"],
        },
        Refusal {
            args: sv(&["sim", s(&defaults_type)]),
            code: 2,
            says: &["defaults.mu: invalid type", "\"dry\""],
            never: &["run[0]"],
        },
        Refusal {
            args: sv(&["sim", s(&metric)]),
            code: 2,
            says: &["expect[0].metric: value `no_such_metric`", "rms_torque_nm"],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&empty)]),
            code: 2,
            says: &["expect[0].min: value 2", "max = 1", "min <= max"],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&nan)]),
            code: 2,
            says: &["expect[0].max: value NaN", "finite"],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&ok), "--plot", s(&dir.join("x.jpg"))]),
            code: 2,
            says: &["x.jpg", "`.jpg`", ".png or .svg"],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&ok), "--plot", s(&dir.join("none/x.png"))]),
            code: 1,
            says: &["x.png", "cannot create the file: No such file or directory"],
            never: &["ImageError", "IoError"],
        },
        Refusal {
            args: sv(&["config", "check", s(&syntax)]),
            code: 2,
            says: &["syntax.toml: line 3, column 4: unclosed table"],
            never: &[],
        },
    ];
    check_refusals(&cases);
    // refused before running: nothing of the run on stdout
    let out = sbw().args(["sim", s(&metric)]).output().unwrap();
    assert!(out.stdout.is_empty(), "{}", text(&out.stdout));
    // .PNG is a PNG
    let png = dir.join("fig.PNG");
    let out = sbw()
        .args(["sim", s(&ok), "--plot", s(&png)])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
}

/// Issue 13, item 9: every section and key of a daemon configuration is
/// optional (a file may give `preset` and what it changes), and an unknown
/// key is still refused.
#[test]
fn a_configuration_may_give_part_of_any_section() {
    let dir = scratch("cli-partial");
    for (name, body) in [
        ("empty.toml", ""),
        ("preset.toml", "preset = \"paper\"\nspeed_kmh = 60.0\n"),
        (
            "driver.toml",
            "[driver]\ninput = { kind = \"sine\", amplitude_deg = 10.0, frequency_hz = 0.5 }\n",
        ),
        ("driver-arm.toml", "[driver]\nzeta = 0.7\n"),
        ("rt.toml", "[rt]\npriority = 70\n"),
        ("overrun.toml", "[overrun]\nbudget_us = 800.0\n"),
        ("faults.toml", "[faults]\n"),
        ("side.toml", "[steering_wheel]\n[front_axle]\n"),
        ("envelope.toml", "[control.envelope]\nslew_rate = 500.0\n"),
        ("log.toml", "[log]\nzstd_level = 5\n"),
        ("telemetry.toml", "[telemetry]\nenabled = false\n"),
    ] {
        let p = write(&dir, name, body);
        let out = sbw().args(["config", "check", s(&p)]).output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{name}: {}", text(&out.stderr));
    }
    // what is left out is the default configuration's
    let empty = sbw_hil::config::DaemonConfig::parse("", "empty", Path::new(".")).unwrap();
    assert_eq!(empty, sbw_hil::config::DaemonConfig::builtin_default());
    let p = write(&dir, "unknown.toml", "[rt]\npriorty = 70\n");
    let out = sbw().args(["config", "check", s(&p)]).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("unknown field `priorty`") && err.contains("rt"),
        "{err}"
    );
    let p = write(&dir, "range.toml", "[driver]\nzeta = 9.0\n");
    let out = sbw().args(["config", "check", s(&p)]).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("driver.zeta: value 9") && err.contains("[0.1, 5]"),
        "{err}"
    );
}

/// Issue 13, item 9: the daemon says why it stopped in words.
#[test]
fn the_daemon_says_why_it_stopped_in_words() {
    let out = sbw()
        .args(["daemon", "--sim-clock", "--for", "0.2"])
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("stopped (run time elapsed), "), "{err}");
    assert!(
        err.contains("steering wheel sim, front axle sim")
            || err.contains("stopping (run time elapsed)"),
        "{err}"
    );
    assert!(
        !err.contains("Some(") && !err.contains("DurationElapsed") && !err.contains("Sim,"),
        "{err}"
    );
}

/// Issue 13, item 10: outputs that would overwrite each other, or per-run
/// files made from a device's name, are refused before anything runs or
/// is written.
#[test]
fn outputs_that_collide_or_cannot_hold_several_runs_are_refused_before_running() {
    let dir = scratch("cli-outputs");
    let sv = |v: &[&str]| v.iter().map(|a| a.to_string()).collect::<Vec<_>>();
    let two = study(&dir, "two.toml", "", &["a", "b"], "");
    let one = study(&dir, "one.toml", "", &["a"], "");
    let fig = dir.join("fig.svg");
    let same = dir.join(".").join("fig.svg");
    let csv = dir.join("x.csv");
    let real = write(&dir, "real.csv", "keep\n");
    let link = dir.join("link.svg");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    let cases = [
        Refusal {
            args: sv(&["sim", s(&two), "--out", "/dev/stdout"]),
            code: 64,
            says: &[
                "--out /dev/stdout: not a regular file",
                "2 runs",
                "--run NAME",
            ],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&two), "--out", "-"]),
            code: 64,
            says: &["--out -"],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&one), "--out", s(&fig), "--plot", s(&same)]),
            code: 64,
            says: &["are the same file", "fig.svg"],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&one), "--out", s(&csv), "--log", s(&csv)]),
            code: 64,
            says: &["--out", "--log", "are the same file"],
            never: &[],
        },
        Refusal {
            args: sv(&["sim", s(&one), "--out", s(&real), "--plot", s(&link)]),
            code: 64,
            says: &["are the same file"],
            never: &[],
        },
    ];
    check_refusals(&cases);
    assert!(!Path::new("/dev/stdout_a.csv").exists());
    assert!(!fig.exists() && !csv.exists());
    assert_eq!(std::fs::read_to_string(&real).unwrap(), "keep\n");
    // one run may go to a device
    let out = sbw()
        .args(["sim", s(&two), "--run", "a", "--out", "/dev/stdout"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(text(&out.stdout).starts_with("t_s,"));
    // several runs to per-run files beside --out
    let out = sbw()
        .args(["sim", s(&two), "--out", s(&csv)])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(dir.join("x_a.csv").exists() && dir.join("x_b.csv").exists());
}
