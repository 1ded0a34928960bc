//! The `sbw` binary end to end: exit codes, signals, configuration errors,
//! and the JSON interfaces other tools build on.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

/// Daemon tests spawn real-time processes; run them one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The default configuration with an overrun policy that never escalates
/// (these tests are about exits and signals; a loaded test machine stalls,
/// and overrun escalation is tested on the simulated clock), optionally
/// with a slower stop ramp. Returns the file's path.
fn lenient_config(tag: &str, ramp_time: f64) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("sbw-cli-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = sbw_hil::config::DEFAULT_CONFIG
        .replace("consecutive = 20", "consecutive = 1000000")
        .replace("max_in_window = 100", "max_in_window = 1000")
        .replace(
            "# [control.envelope]\n# max_torque = 15.0\n# speed_limit = [[0.0, 8.0], [60.0, 12.0], [120.0, 15.0]]\n# slew_rate = 500.0\n# ramp_time = 0.2",
            &format!("[control.envelope]\nmax_torque = 15.0\nspeed_limit = [[0.0, 8.0], [60.0, 12.0], [120.0, 15.0]]\nslew_rate = 500.0\nramp_time = {ramp_time:?}"),
        );
    assert!(text.contains("consecutive = 1000000") && text.contains("ramp_time ="));
    let p = dir.join("lenient.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn sbw() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sbw"));
    c.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    c
}

#[test]
fn daemon_runs_for_a_while_and_stops_cleanly() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = lenient_config("run", 0.2);
    let out = sbw()
        .args([
            "daemon",
            "--config",
            cfg.to_str().unwrap(),
            "--for",
            "0.5",
            "--json",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(
        err.contains("Ready -> Active") && err.contains("RampComplete"),
        "{err}"
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["state"], "stopped");
    assert_eq!(v["faulted"], false);
    assert!(v["counters"]["ticks"].as_u64().unwrap() >= 500);
    assert!(v["stats"]["wake_latency"]["p99_us"].as_f64().unwrap() >= 0.0);
}

fn wait_for_active(child: &mut std::process::Child) -> BufReader<std::process::ChildStderr> {
    let mut r = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    loop {
        line.clear();
        assert!(r.read_line(&mut line).unwrap() > 0, "daemon exited early");
        if line.contains("Ready -> Active") {
            return r;
        }
    }
}

fn signal(pid: u32, sig: &str) {
    assert!(Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success());
}

#[test]
fn sigint_ramps_to_zero_and_exits_0_a_second_stops_at_once() {
    // A slow (2 s) stop ramp, and signals sent once the weave has built up
    // torque, so the second signal surely lands inside the ramp.
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // ramp_time is the time from full torque: 10 s (the largest allowed)
    // makes the ramp from the weave's few Nm last about 2 s
    let cfg = lenient_config("sig", 10.0);
    for (sigs, want) in [(1, "RampComplete"), (2, "ImmediateStop")] {
        let mut child = sbw()
            .args(["daemon", "--config", cfg.to_str().unwrap()])
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let mut r = wait_for_active(&mut child);
        sbw_hil::clock::idle_ms(2500);
        for _ in 0..sigs {
            signal(child.id(), "-INT");
            sbw_hil::clock::idle_ms(50);
        }
        let mut rest = String::new();
        std::io::Read::read_to_string(&mut r, &mut rest).unwrap();
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(0), "{rest}");
        assert!(rest.contains(want), "{sigs} signal(s): {rest}");
    }
    // SIGTERM too
    let mut child = sbw()
        .args(["daemon", "--config", cfg.to_str().unwrap()])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut r = wait_for_active(&mut child);
    signal(child.id(), "-TERM");
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut r, &mut rest).unwrap();
    assert_eq!(child.wait().unwrap().code(), Some(0));
    assert!(rest.contains("StopRequested"), "{rest}");
}

#[test]
fn configuration_errors_exit_2_and_name_the_key() {
    let dir = std::env::temp_dir().join(format!("sbw-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    let text = sbw_hil::config::DEFAULT_CONFIG.replace("mu = 1.0", "mu = 9.0");
    std::fs::write(&bad, text).unwrap();
    for args in [
        vec!["daemon", "--config", bad.to_str().unwrap()],
        vec!["config", "check", bad.to_str().unwrap()],
    ] {
        let out = sbw().args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains("bad.toml") && err.contains("mu") && err.contains('9'),
            "{err}"
        );
    }
    let out = sbw()
        .args(["config", "check", "configs/can.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let out = sbw()
        .args(["config", "check", "configs/default.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    // `config default` prints a file that checks
    let out = sbw().args(["config", "default"]).output().unwrap();
    let p = dir.join("default.toml");
    std::fs::write(&p, &out.stdout).unwrap();
    let out = sbw()
        .args(["config", "check", p.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    let out = sbw().args(["daemon", "--for", "-1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn without_rt_privileges_it_warns_or_with_require_rt_refuses() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = lenient_config("nort", 0.2);
    // drop CAP_SYS_NICE (we may be root) and the RT rlimit
    let base = [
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
        cfg.to_str().unwrap(),
        "--for",
        "0.3",
    ];
    let run = |extra: &[&str]| {
        let mut c = Command::new("setpriv");
        c.args(base).args(extra);
        c.output()
            .expect("setpriv (util-linux) is part of the base system")
    };
    let out = run(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("no real-time privileges"), "{err}");
    let out = run(&["--require-rt"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{err}");
    assert!(err.contains("require-rt"), "{err}");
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
    let out = sbw()
        .args(["model", "--preset", "nonesuch"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn a_fault_stop_exits_3() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // an impossible overrun budget (1 us) escalating on the first overrun
    let dir = std::env::temp_dir().join(format!("sbw-cli-{}-fault", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = sbw_hil::config::DEFAULT_CONFIG
        .replace("budget_us = 900.0", "budget_us = 1.0")
        .replace("consecutive = 20", "consecutive = 1");
    let p = dir.join("fault.toml");
    std::fs::write(&p, text).unwrap();
    let out = sbw()
        .args(["daemon", "--config", p.to_str().unwrap(), "--for", "2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(
        err.contains("OverrunEscalation") && err.contains("RampComplete"),
        "{err}"
    );
    // and the same loop on the simulated clock: deterministic, clean
    let a = sbw()
        .args(["daemon", "--sim-clock", "--for", "3", "--json"])
        .output()
        .unwrap();
    let b = sbw()
        .args(["daemon", "--sim-clock", "--for", "3", "--json"])
        .output()
        .unwrap();
    assert_eq!(a.status.code(), Some(0));
    assert_eq!(a.stdout, b.stdout);
}
