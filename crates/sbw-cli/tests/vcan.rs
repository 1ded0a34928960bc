//! The real-kernel CAN test: `sbw daemon` and `sbw motor-sim` close the
//! loop over a vcan interface. It needs a kernel with SocketCAN and vcan;
//! this machine's has neither, so `.ci/run` runs this binary inside the
//! throwaway VM of `scripts/vcan-vm` (which sets `SBW_CAN_REQUIRED=1`).
//! Under a plain `cargo test` without CAN it SKIPS, loudly; with
//! `SBW_CAN_REQUIRED=1` a missing CAN stack is a failure.
//!
//! One test function: the phases share the bus, so they run in order.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// Counts the allocations of the socket path's tick (phase 3).
#[global_allocator]
static A: sbw_tests::alloc_count::Counting = sbw_tests::alloc_count::Counting;

use sbw_tests::cli::root;

fn sbw() -> Command {
    sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
}

/// A file in this binary's scratch directory (one for all its tests).
fn tmp(name: &str) -> PathBuf {
    static DIR: std::sync::OnceLock<sbw_tests::cli::Scratch> = std::sync::OnceLock::new();
    DIR.get_or_init(|| sbw_tests::cli::scratch("vcan"))
        .join(name)
}

/// Whether vcan0 opens; `false` (after a loud notice) when the kernel has
/// no CAN and CAN is not required.
fn can_available() -> bool {
    match sbw_hil::backend::can::socket::SocketBus::open("vcan0", &[1]) {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("SBW_CAN_REQUIRED").as_deref() == Ok("1") {
                panic!("SBW_CAN_REQUIRED=1 but vcan0 does not open: {e}");
            }
            // straight to the process' stderr: the test harness captures
            // eprintln! of a passing test, and a skip must not be silent
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr().lock(),
                "\n=== SKIPPED: the vcan test (crates/sbw-cli/tests/vcan.rs) needs SocketCAN and \
                 a vcan0 interface: {e}.\n=== Run it in the VM: `scripts/vcan-vm -- <this test \
                 binary>` (.ci/run does).\n"
            );
            false
        }
    }
}

fn motor_sim(extra: &[&str]) -> Child {
    sbw()
        .args([
            "motor-sim",
            "--config",
            "tests/can/vcan.toml",
            "--side",
            "steering-wheel",
            "--scenario",
            "tests/can/sine_vcan.toml",
            "--for",
            "60",
        ])
        .args(extra)
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

struct Trace {
    tick: Vec<u64>,
    t: Vec<f64>,
    state: Vec<String>,
    angle: Vec<f64>,
    torque: Vec<f64>,
    command: Vec<f64>,
    health: Vec<String>,
}

fn read_trace(p: &Path) -> Trace {
    let text = std::fs::read_to_string(p).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap();
    let (ct, cs, ca, cm, cw, ch) = (
        col("t_s"),
        col("state"),
        col("wheel_angle_rad"),
        col("motor_torque_nm"),
        col("wheel_command_nm"),
        col("wheel_health"),
    );
    let ck = col("tick");
    let mut tr = Trace {
        tick: vec![],
        t: vec![],
        state: vec![],
        angle: vec![],
        torque: vec![],
        command: vec![],
        health: vec![],
    };
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        tr.tick.push(f[ck].parse().unwrap());
        tr.t.push(f[ct].parse().unwrap());
        tr.state.push(f[cs].to_string());
        tr.angle.push(f[ca].parse().unwrap());
        tr.torque.push(f[cm].parse().unwrap());
        tr.command.push(f[cw].parse().unwrap());
        tr.health.push(f[ch].to_string());
    }
    tr
}

/// The value of a trace at time `t` (the last row at or before it).
fn at(t_s: &[f64], x: &[f64], t: f64) -> f64 {
    let i = t_s.partition_point(|v| *v <= t).max(1) - 1;
    x[i]
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n.max(1) as f64).sqrt()
}

fn json(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "daemon --json: {e}\nstderr:\n{}",
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

#[test]
fn the_daemon_and_the_motor_emulator_close_the_loop_over_vcan() {
    if !can_available() {
        return;
    }
    // ---- the configurations of the comparison: the shipped CAN example
    // (configs/can.toml: both axes on CAN, one bus each, the front axle
    // behind its 18:1 gear) with only the interfaces renamed to the VM's,
    // and the reference: the same with both sides simulated (only those
    // sections differ); the emulators measure without delay and the bus
    // adds one period, which the reference models as its simulated
    // sensors' one-period delay (the front axle's default already)
    let shipped: toml::Table = std::fs::read_to_string(root().join("configs/can.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let mut on_vcan = shipped.clone();
    for (side, iface) in [("steering_wheel", "vcan0"), ("front_axle", "vcan1")] {
        on_vcan[side]["can"]["interface"] = iface.into();
    }
    let can_cfg = tmp("can-on-vcan.toml");
    std::fs::write(&can_cfg, toml::to_string(&on_vcan).unwrap()).unwrap();
    let mut reference = on_vcan.clone();
    for side in ["steering_wheel", "front_axle"] {
        reference.insert(
            side.into(),
            toml::Value::Table(toml::toml! { backend = "sim" }),
        );
    }
    let mut sim = toml::Table::new();
    sim.insert(
        "steering_wheel".into(),
        toml::Value::Table(toml::toml! { delay_ticks = 1 }),
    );
    reference.insert("sim".into(), toml::Value::Table(sim));
    let ref_cfg = tmp("reference.toml");
    // the preset is a built-in name: the file's directory does not matter
    std::fs::write(&ref_cfg, toml::to_string(&reference).unwrap()).unwrap();
    let scenario = "tests/scenarios/sine_45.toml";
    let ref_trace = tmp("reference.csv");
    let out = sbw()
        .args(["daemon", "--sim-clock", "--config"])
        .arg(&ref_cfg)
        .args(["--scenario", scenario, "--trace"])
        .arg(&ref_trace)
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // ---- phase 1: closed loop over vcan0, captured by candump, with
    // garbage on the bus
    let capture = tmp("capture.log");
    let mut dump = Command::new("candump")
        .args(["-L", "vcan0"])
        .stdout(std::fs::File::create(&capture).unwrap())
        .spawn()
        .expect("candump (can-utils; scripts/vcan-vm installs it)");
    let mut emu = motor_sim(&[]);
    sbw_hil::clock::idle_ms(500);
    // garbage from a third party, all on node 1's ids the daemon does not
    // consume, sent while the loop runs: an unknown command, a NaN torque
    // (a host-to-drive id), a wrong length on Get_Encoder_Error (0x04),
    // and one frame of another node (filtered out by the kernel: not seen)
    let garbage = std::thread::spawn(|| {
        use sbw_hil::backend::can::bus::CanBus;
        let mut b = sbw_hil::backend::can::socket::SocketBus::open("vcan0", &[]).unwrap();
        sbw_hil::clock::idle_ms(3000);
        let nan = f32::NAN.to_le_bytes();
        let frames = [
            (1u16 << 5 | 0x1E, &[1u8, 2, 3][..]),
            (1 << 5 | 0x0E, &nan[..]),
            (1 << 5 | 0x04, &[0u8; 3][..]),
            (5 << 5 | 0x09, &[0u8; 8][..]),
        ];
        let mut sent_node1 = 0u64;
        for _ in 0..10 {
            for (id, p) in frames {
                let f = sbw_cansimple::Frame::new(id, p).unwrap();
                b.send(0, &f).unwrap();
                if id >> 5 == 1 {
                    sent_node1 += 1;
                }
            }
            sbw_hil::clock::idle_ms(20);
        }
        sent_node1
    });
    // a second daemon on the same drive while the first runs: refused
    // (one master per drive), exit 6, the first unharmed
    let second = std::thread::spawn(|| {
        sbw_hil::clock::idle_ms(2000);
        sbw()
            .args(["daemon", "--config", "tests/can/vcan.toml", "--for", "1"])
            .output()
            .unwrap()
    });
    let can_trace = tmp("can.csv");
    let out = sbw()
        .args(["daemon", "--config", "tests/can/vcan.toml"])
        .args([
            "--scenario",
            "tests/can/sine_vcan.toml",
            "--json",
            "--trace",
        ])
        .arg(&can_trace)
        .output()
        .unwrap();
    let second = second.join().unwrap();
    let second_err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(6), "{second_err}");
    assert!(
        second_err.contains("already driven by another process"),
        "{second_err}"
    );
    let garbage_node1 = garbage.join().unwrap();
    sbw_hil::clock::idle_ms(200);
    let _ = dump.kill();
    let _ = dump.wait();
    let _ = emu.kill();
    let _ = emu.wait();
    let report = json(&out);
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(
        out.status.code(),
        Some(0),
        "the daemon over vcan ended {:?}: {}",
        report["reason"],
        String::from_utf8_lossy(&out.stderr)
    );
    let bus = &report["wheel_bus"]["counters"];
    // every garbage frame on the node's ids is counted, none faults
    assert_eq!(
        bus["rx_ignored"].as_u64(),
        Some(garbage_node1),
        "ignored frames: {bus}"
    );
    assert_eq!(bus["rx_bad"].as_u64(), Some(0), "{bus}");
    assert_eq!(bus["tx_failed"].as_u64(), Some(0), "{bus}");

    // the real-clock run's trace: the loop ran the whole scenario
    let rt = read_trace(&can_trace);
    assert!(
        rt.state.iter().any(|s| s == "active") && rt.t[rt.t.len() - 1] > 5.5,
        "the real-clock run over vcan did not run the scenario"
    );

    // ---- phase 1b: the shipped CAN example over vcan0 and vcan1 in
    // lockstep (the simulated clock on both sides of the real buses), both
    // axes emulated, the shipped sine_45 scenario: the comparison with the
    // simulated backend varies only the transport, not the machine's
    // timing (the VM's software-emulated loop misses deadlines, which the
    // simulated backend on the simulated clock never does)
    let lockstep = |name: &str| {
        let emu = |side: &str| {
            sbw()
                .args(["motor-sim", "--lockstep", "--config"])
                .arg(&can_cfg)
                .args(["--side", side, "--scenario", scenario])
                .stderr(Stdio::inherit())
                .spawn()
                .unwrap()
        };
        let mut emus = [emu("steering-wheel"), emu("front-axle")];
        let trace = tmp(name);
        let out = sbw()
            .args(["daemon", "--sim-clock", "--config"])
            .arg(&can_cfg)
            .args(["--scenario", scenario, "--trace"])
            .arg(&trace)
            .output()
            .unwrap();
        for e in &mut emus {
            let _ = e.kill();
            let _ = e.wait();
        }
        assert_eq!(
            out.status.code(),
            Some(0),
            "lockstep: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        trace
    };
    let lock_trace = lockstep("lockstep.csv");
    // deterministic over the real bus: a second run, byte for byte
    let again = lockstep("lockstep2.csv");
    assert!(
        std::fs::read(&lock_trace).unwrap() == std::fs::read(&again).unwrap(),
        "two lockstep runs over vcan differ"
    );

    // ---- the lockstep traces against the reference
    let r = read_trace(&ref_trace);
    let c = read_trace(&lock_trace);
    let active = |tr: &Trace| {
        tr.state
            .iter()
            .position(|s| s == "active")
            .map(|i| tr.t[i])
            .unwrap()
    };
    let (ra, ca) = (active(&r), active(&c));
    // The driver's profile starts with each drive's first command (the
    // emulator's: its first frame from the host), so the two runs' profile
    // clocks differ by the handshake's length, which over CAN depends on the
    // heartbeat's phase: align by the shift of the CAN run's angle trace
    // that best matches the reference, searched over +/-150 ms (more than a
    // heartbeat period, 100 ms), in 1 ms steps.
    let fade = 0.5;
    // within both runs: the window is cut where either trace ends
    let r_end = r.t[r.t.len() - 1] - (ra - ca);
    let (t0, t1) = (ca + fade + 0.2, c.t[c.t.len() - 1].min(r_end) - 0.3);
    let window: Vec<f64> =
        c.t.iter()
            .copied()
            .filter(|t| *t >= t0 && *t <= t1)
            .collect();
    let mut best = (f64::INFINITY, 0.0);
    for k in -150..=150 {
        let shift = ra - ca + k as f64 * 1e-3;
        let e = rms(window
            .iter()
            .map(|t| at(&c.t, &c.angle, *t) - at(&r.t, &r.angle, t + shift)));
        if e < best.0 {
            best = (e, shift);
        }
    }
    let shift = best.1;
    // Age of the steering-wheel data the CAN run acted on at each tick,
    // from the CAN run's own trace (not from the comparison): the time
    // since its last fresh steering-wheel sample (0 on a fresh tick), plus
    // the bus' one period (the emulator's frame of tick k carries the
    // plant after the command of tick k-1).
    let period = 1e-3;
    let mut last_fresh = f64::NEG_INFINITY;
    let mut age_at = Vec::with_capacity(c.t.len());
    for (t, h) in c.t.iter().zip(&c.health) {
        if h == "fresh" {
            last_fresh = *t;
        }
        age_at.push((t - last_fresh).max(0.0) + period);
    }
    let ages: Vec<f64> = window
        .iter()
        .map(|t| at(&c.t, &age_at, *t).min(0.1))
        .collect();
    let mut sorted = ages.clone();
    sorted.sort_by(f64::total_cmp);
    let age_p99 = sorted[(sorted.len() * 99 / 100).min(sorted.len() - 1)];
    // Tolerances, derived before the comparison:
    // - angle: the driver's arm imposes the angle (20 Hz bandwidth); the
    //   CAN run differs by acting on data `age(t)` older, i.e. by the
    //   reference's own change over `age(t)`, RMS, plus two encoder counts
    //   (2000 counts per turn) of quantization;
    // - torque (the command sent: a tick that does not step holds it): a
    //   law fed inputs `age(t)` older differs, to first order, by the
    //   reference's own change over `age(t)`; the same delay in the
    //   feedback through the wheel can add as much again: twice that, RMS.
    let counts = 2.0 * core::f64::consts::TAU / 2000.0;
    let change = |x: &[f64]| {
        rms(window
            .iter()
            .zip(&ages)
            .map(|(t, age)| at(&r.t, x, t + shift) - at(&r.t, x, t + shift - age)))
    };
    let angle_tol = change(&r.angle) + counts;
    let torque_tol = 2.0 * change(&r.command);
    let angle_err = best.0;
    let torque_err = rms(window
        .iter()
        .map(|t| at(&c.t, &c.command, *t) - at(&r.t, &r.command, t + shift)));
    let torque_rms = rms(window.iter().map(|t| at(&r.t, &r.command, t + shift)));
    eprintln!(
        "vcan (lockstep) vs simulated: shift {:.1} ms; data age p99 {:.1} ms; angle RMS difference \
         {:.3e} rad (tolerance {:.3e}); torque RMS difference {:.3e} Nm (tolerance {:.3e}; the \
         reference's RMS {:.4})",
        shift * 1e3,
        age_p99 * 1e3,
        angle_err,
        angle_tol,
        torque_err,
        torque_tol,
        torque_rms
    );
    if angle_err > angle_tol || torque_err > torque_tol {
        // the traces side by side, for the failure's investigation
        for t in window.iter().step_by(100) {
            eprintln!(
                "t {t:.3}: angle {:.5} / {:.5}, torque {:.4} / {:.4} (vcan / simulated)",
                at(&c.t, &c.angle, *t),
                at(&r.t, &r.angle, t + shift),
                at(&c.t, &c.command, *t),
                at(&r.t, &r.command, t + shift)
            );
        }
    }
    assert!(angle_err <= angle_tol, "angle: {angle_err} > {angle_tol}");
    assert!(
        torque_err <= torque_tol,
        "torque: {torque_err} > {torque_tol}"
    );

    // ---- the capture, decoded by cantools with the official DBC
    let py = root().join("target/py-venv/bin/python");
    assert!(
        py.exists(),
        "{} is missing: run scripts/python-env on the host first (.ci/run does)",
        py.display()
    );
    let out = Command::new(&py)
        .arg(root().join("tests/can/check_capture.py"))
        .arg(root().join("tests/can/peers/odrive-cansimple-0.5.6.dbc"))
        .arg(&capture)
        .args(["1", "10.0", "10"])
        .output()
        .unwrap();
    eprintln!("{}", String::from_utf8_lossy(&out.stdout));
    assert_eq!(
        out.status.code(),
        Some(0),
        "capture checks failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );

    // ---- phase 2: the emulator dies mid-run: Fault, zero torque, within
    // lost_after_ticks (100) of the last fresh sample, plus one tick to
    // act on it
    let mut emu = motor_sim(&[]);
    sbw_hil::clock::idle_ms(500);
    let kill_trace = tmp("kill.csv");
    let daemon = sbw()
        .args([
            "daemon",
            "--config",
            "tests/can/vcan.toml",
            "--for",
            "10",
            "--json",
        ])
        .arg("--trace")
        .arg(&kill_trace)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    sbw_hil::clock::idle_ms(3000);
    emu.kill().unwrap();
    let _ = emu.wait();
    let out = daemon.wait_with_output().unwrap();
    let report = json(&out);
    assert_eq!(out.status.code(), Some(3), "{report}");
    assert_eq!(
        report["reason"]["reason"], "steering_wheel_lost",
        "{report}"
    );
    let k = read_trace(&kill_trace);
    let last_fresh = k.health.iter().rposition(|h| h == "fresh").unwrap();
    let fault = k
        .state
        .iter()
        .position(|s| s == "fault" || s == "stopped")
        .unwrap();
    // by the tick column (a dropped record would shift row numbers)
    let ticks = k.tick[fault] - k.tick[last_fresh];
    assert!(
        fault > last_fresh && ticks <= 101,
        "fault {ticks} ticks after the last fresh sample"
    );
    // the torque before the loss was not zero; from the fault on the
    // command is zero (the wheel is disabled at once) and nothing follows
    // the stop
    assert!(
        k.command[..fault].iter().any(|c| c.abs() > 0.1),
        "no torque before the fault: the check below would be empty"
    );
    assert!(
        k.command[fault..].iter().all(|c| *c == 0.0),
        "torque after the fault: {:?}",
        &k.command[fault..]
    );
    assert_eq!(k.state.last().map(String::as_str), Some("stopped"));

    the_socket_path_allocates_nothing();
    the_bring_up_tools_see_the_drive();
}

/// Phase 4: `sbw can probe` finds the emulated node by its heartbeat, and
/// `sbw can monitor` decodes its traffic.
fn the_bring_up_tools_see_the_drive() {
    let mut emu = motor_sim(&[]);
    sbw_hil::clock::idle_ms(300);
    let probe = sbw()
        .args(["can", "probe", "--iface", "vcan0", "--wait", "1"])
        .output()
        .unwrap();
    let monitor = sbw()
        .args(["can", "monitor", "--iface", "vcan0", "--count", "50"])
        .output()
        .unwrap();
    let _ = emu.kill();
    let _ = emu.wait();
    let p = String::from_utf8_lossy(&probe.stdout);
    assert_eq!(probe.status.code(), Some(0), "{p}");
    // 10 Hz heartbeats for 1 s, idle, no error
    assert!(
        p.contains("node 1:") && p.contains("state Idle") && p.contains("axis error 0x0"),
        "{p}"
    );
    let m = String::from_utf8_lossy(&monitor.stdout);
    assert_eq!(monitor.status.code(), Some(0), "{m}");
    assert_eq!(m.lines().count(), 50, "{m}");
    assert!(m.contains("EncoderEstimates") && m.contains("Iq {"), "{m}");
    assert!(!m.contains("undecodable"), "{m}");
    // with nothing on the bus, probe says so and exits 6
    let silent = sbw()
        .args(["can", "probe", "--iface", "vcan1", "--wait", "0.3"])
        .output()
        .unwrap();
    assert_eq!(silent.status.code(), Some(6), "{silent:?}");
}

/// Phase 3 (called last by the test above): the SocketCAN path's tick
/// (drain with kernel timestamps, decode, send) allocates nothing, counted
/// on this thread while an `OdriveDrive<SocketBus>` runs 2000 ticks against
/// `sbw motor-sim`.
fn the_socket_path_allocates_nothing() {
    use sbw_hil::backend::{Command, CommandKind, Drive};
    use sbw_hil::clock::{Clock, RealClock};
    let mut emu = motor_sim(&[]);
    let cfg = sbw_hil::config::DaemonConfig::load(&root().join("tests/can/vcan.toml")).unwrap();
    let can = cfg.steering_wheel.can.clone().unwrap();
    let mut d =
        sbw_hil::daemon::can_drive(&can, "can steering wheel").unwrap_or_else(|e| panic!("{e}"));
    d.request_enable(CommandKind::Torque).unwrap();
    let mut clock = RealClock;
    let start = clock.now() + 1_000_000;
    let ((reads, writes), n) = sbw_tests::alloc_count::allocations(|| {
        let (mut reads, mut writes) = (0u64, 0u64);
        for k in 0..2000u64 {
            clock.sleep_until(start + k * 1_000_000);
            let now = clock.now();
            reads += u64::from(d.read(now).is_ok());
            writes += u64::from(d.write(now, Command::Torque(0.1)).is_ok());
        }
        (reads, writes)
    });
    let _ = d.disable();
    let _ = emu.kill();
    let _ = emu.wait();
    assert_eq!((reads, writes), (2000, 2000), "{:?}", d.counters());
    assert!(d.counters().rx_frames > 1000, "{:?}", d.counters());
    assert_eq!(n, 0, "allocations on the socket path's tick");
}

#[test]
fn the_shipped_and_the_test_can_configurations_pass_config_check() {
    // both parse and pass `config check` (the bus budget included)
    for f in ["configs/can.toml", "tests/can/vcan.toml"] {
        let out = sbw().args(["config", "check", f]).output().unwrap();
        assert_eq!(
            out.status.code(),
            Some(0),
            "{f}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
