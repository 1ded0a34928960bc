//! Live telemetry end to end: the real `sbw` binary publishing over
//! iceoryx2, subscribed by the Python example (the PyPI `iceoryx2` 0.10.0
//! bindings, installed into target/py-venv by scripts/python-env; never
//! skipped) and by `sbw telemetry`, checked value by value against the
//! daemon's own `--trace` CSV; the Python mirror of the layouts against
//! `sbw_msg`; docs/telemetry.md's tables against `sbw_msg::FIELDS`; and
//! the robustness cases: a stalled or killed subscriber changes nothing in
//! the loop's output, a daemon killed with SIGKILL restarts on its prefix
//! and a running `sbw telemetry` finds it again.
//!
//! Every test uses a prefix of its own (`sbw/test-<pid>-<name>`), so tests
//! run in parallel with each other and with other daemons.

use std::collections::HashMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;

use sbw_msg::Message;
use sbw_tests::cli::{lines, root, text, wait_for};

/// The binary in the test's own working directory (every path it is
/// given is absolute).
fn sbw() -> Command {
    Command::new(env!("CARGO_BIN_EXE_sbw"))
}

fn prefix(name: &str) -> String {
    format!("sbw/test-{}-{name}", std::process::id())
}

/// A file in this binary's scratch directory (one for all its tests).
fn tmp(name: &str) -> PathBuf {
    static DIR: std::sync::OnceLock<sbw_tests::cli::Scratch> = std::sync::OnceLock::new();
    DIR.get_or_init(|| sbw_tests::cli::scratch("telemetry"))
        .join(name)
}

/// The default configuration on `prefix` (overrun escalation relaxed),
/// written to a file.
fn config(name: &str, prefix: &str, extra: &str) -> PathBuf {
    // telemetry on the real clock, not timing: no overrun fault on a
    // loaded machine (the simulated clock has no overruns)
    let text = sbw_tests::cli::relax_overruns(&sbw_tests::cli::config_text(prefix));
    let p = tmp(&format!("{name}.toml"));
    std::fs::write(&p, text + extra).unwrap();
    p
}

/// The trace CSV: tick -> column -> value.
fn trace(path: &Path) -> HashMap<u64, HashMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    lines
        .map(|l| {
            let row: HashMap<String, String> = header
                .iter()
                .cloned()
                .zip(l.split(',').map(str::to_string))
                .collect();
            (row["tick"].parse().unwrap(), row)
        })
        .collect()
}

fn f(s: &str) -> f64 {
    s.parse().unwrap_or_else(|_| panic!("not a number: {s:?}"))
}

/// The steering-wheel motor constant of the default preset.
fn wheel_motor_constant() -> f64 {
    let cfg = sbw_hil::config::DaemonConfig::builtin_default();
    sbw_hil::load_preset(&cfg.preset)
        .unwrap()
        .steering_wheel
        .motor_constant
}

/// A child's stdout lines, read on a thread; waits for a line starting
/// with `ready` first.
fn lines_after(child: &mut Child, ready: &str) -> Receiver<String> {
    let rx = lines(child.stdout.take().unwrap());
    wait_for(
        &rx,
        |l| l.starts_with(ready),
        &format!("{ready:?} on stdout"),
    );
    rx
}

/// Waits for a stderr line containing `what`, returning the reader.
fn stderr_until(child: &mut Child, what: &str) -> Receiver<String> {
    let rx = lines(child.stderr.take().unwrap());
    wait_for(&rx, |l| l.contains(what), &format!("{what:?} on stderr"));
    rx
}

/// `sbw telemetry --prefix <p> --for 120 --until-stopped --json` (stdout
/// discarded), once it says it subscribed; its stderr lines.
fn telemetry_until_stopped(p: &str) -> (Child, Receiver<String>) {
    let mut tel = sbw()
        .args([
            "telemetry",
            "--prefix",
            p,
            "--for",
            "120",
            "--until-stopped",
            "--json",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let err = stderr_until(&mut tel, "subscribed");
    (tel, err)
}

/// `sbw daemon <args> --config <cfg>`, once a stderr line contains
/// `what`; its stderr lines.
fn daemon_until(args: &[&str], cfg: &Path, stdout: Stdio, what: &str) -> (Child, Receiver<String>) {
    let mut d = sbw()
        .arg("daemon")
        .args(args)
        .arg("--config")
        .arg(cfg)
        .stdout(stdout)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let err = stderr_until(&mut d, what);
    (d, err)
}

fn json_report(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "daemon failed: {}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("--json report")
}

/// The last JSON line of a `sbw telemetry --json` stderr.
fn summary(lines: &[String]) -> serde_json::Value {
    let l = lines
        .iter()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no JSON summary in {lines:?}"));
    serde_json::from_str(l).unwrap()
}

#[test]
fn the_python_mirror_matches_sbw_msg_field_by_field() {
    let py = sbw_tests::python();
    let script = r#"
import ctypes, json, sys
sys.path.insert(0, sys.argv[1])
import sbw_msg as m
out = {"streams": {}, "consts": {}}
for suffix, cls in m.STREAMS.items():
    out["streams"][suffix] = {
        "type_name": cls.type_name(),
        "size": ctypes.sizeof(cls),
        "fields": [[n, getattr(cls, n).offset, getattr(cls, n).size, ctypes.sizeof(t)] for n, t in cls._fields_],
    }
for k in ["VERSION", "SUBSCRIBER_BUFFER", "HISTORY", "MAX_SUBSCRIBERS", "MAX_PUBLISHERS", "MAX_NODES",
          "MAX_LISTENERS", "MAX_NOTIFIERS", "EVENT_ID_MAX", "STATE_BASE", "FAULT_BASE", "NEW_SAMPLES",
          "STEPPED", "MEASURED_BY_DRIVE", "SATURATED", "SLEW_LIMITED", "RAMPING", "PLANT_TRUTH",
          "ROAD_WHEEL_SENSOR", "AXLE_FRESH", "LOGGING", "LOG_STOPPED", "HANDS_OFF", "STATUS_HANDS_OFF", "RACK_FORCE_LAW",
          "REFERENCE_MODEL_LAW"]:
    out["consts"][k] = getattr(m, k)
out["names"] = {"state": m.STATE_NAMES, "health": m.HEALTH_NAMES,
                "suffix": [m.TORQUE, m.ANGLE, m.STATUS, m.EVENTS, m.SAMPLES]}
print(json.dumps(out))
"#;
    let out = Command::new(&py)
        .arg("-c")
        .arg(script)
        .arg(root().join("examples/python"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (suffix, type_name, fields, size) in sbw_msg::STREAMS {
        let s = &v["streams"][suffix];
        assert_eq!(s["type_name"], type_name, "{suffix}: type name");
        assert_eq!(s["size"], size, "{suffix}: size");
        let py_fields = s["fields"].as_array().unwrap();
        assert_eq!(py_fields.len(), fields.len(), "{suffix}: field count");
        for (p, r) in py_fields.iter().zip(fields) {
            assert_eq!(p[0], r.name, "{suffix}: field name");
            assert_eq!(p[1], r.offset, "{suffix}.{}: offset", r.name);
            assert_eq!(p[2], r.size, "{suffix}.{}: size", r.name);
            assert_eq!(p[3], r.size, "{suffix}.{}: ctype size", r.name);
        }
    }
    use sbw_msg::torque_flags as t;
    use sbw_msg::{angle_flags as a, event as e, service as s, status_flags as f};
    let c = &v["consts"];
    for (k, want) in [
        ("VERSION", sbw_msg::VERSION as usize),
        ("SUBSCRIBER_BUFFER", s::SUBSCRIBER_BUFFER),
        ("HISTORY", s::HISTORY),
        ("MAX_SUBSCRIBERS", s::MAX_SUBSCRIBERS),
        ("MAX_PUBLISHERS", s::MAX_PUBLISHERS),
        ("MAX_NODES", s::MAX_NODES),
        ("MAX_LISTENERS", s::MAX_LISTENERS),
        ("MAX_NOTIFIERS", s::MAX_NOTIFIERS),
        ("EVENT_ID_MAX", s::EVENT_ID_MAX),
        ("STATE_BASE", e::STATE_BASE),
        ("FAULT_BASE", e::FAULT_BASE),
        ("NEW_SAMPLES", e::NEW_SAMPLES),
        ("STEPPED", t::STEPPED as usize),
        ("MEASURED_BY_DRIVE", t::MEASURED_BY_DRIVE as usize),
        ("SATURATED", t::SATURATED as usize),
        ("SLEW_LIMITED", t::SLEW_LIMITED as usize),
        ("RAMPING", t::RAMPING as usize),
        ("PLANT_TRUTH", a::PLANT_TRUTH as usize),
        ("ROAD_WHEEL_SENSOR", a::ROAD_WHEEL_SENSOR as usize),
        ("AXLE_FRESH", a::AXLE_FRESH as usize),
        ("LOGGING", f::LOGGING as usize),
        ("LOG_STOPPED", f::LOG_STOPPED as usize),
        ("HANDS_OFF", t::HANDS_OFF as usize),
        ("STATUS_HANDS_OFF", f::HANDS_OFF as usize),
        ("RACK_FORCE_LAW", t::RACK_FORCE_LAW as usize),
        ("REFERENCE_MODEL_LAW", t::REFERENCE_MODEL_LAW as usize),
    ] {
        assert_eq!(c[k], want, "{k}");
    }
    assert_eq!(v["names"]["state"], serde_json::json!(sbw_msg::STATE_NAMES));
    assert_eq!(
        v["names"]["health"],
        serde_json::json!(sbw_msg::HEALTH_NAMES)
    );
    assert_eq!(
        v["names"]["suffix"],
        serde_json::json!([s::TORQUE, s::ANGLE, s::STATUS, s::EVENTS, s::SAMPLES])
    );
    // the hidden --layout-json prints the same tables
    let out = sbw().args(["telemetry", "--layout-json"]).output().unwrap();
    assert!(out.status.success());
    let l: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (i, (suffix, type_name, fields, size)) in sbw_msg::STREAMS.iter().enumerate() {
        let s = &l["streams"][i];
        assert_eq!(s["service"], *suffix);
        assert_eq!(s["type_name"], *type_name);
        assert_eq!(s["size"], *size);
        assert_eq!(s["fields"].as_array().unwrap().len(), fields.len());
    }
}

#[test]
fn the_docs_tables_match_the_layouts() {
    let doc = std::fs::read_to_string(root().join("docs/telemetry.md")).unwrap();
    for (suffix, type_name, fields, size) in sbw_msg::STREAMS {
        // the table follows a heading naming the type
        let head = format!("### `<prefix>/{suffix}`: `{type_name}`");
        let at = doc
            .find(&head)
            .unwrap_or_else(|| panic!("docs/telemetry.md names {type_name}"));
        let rows: Vec<Vec<String>> = doc[at..]
            .lines()
            .skip_while(|l| !l.starts_with("| offset"))
            .skip(2)
            .take_while(|l| l.starts_with('|'))
            .map(|l| {
                l.trim_matches('|')
                    .split('|')
                    .map(|c| c.trim().trim_matches('`').to_string())
                    .collect()
            })
            .collect();
        assert_eq!(
            rows.len(),
            fields.len(),
            "{suffix}: rows in the doc's table"
        );
        for (row, fl) in rows.iter().zip(fields) {
            assert_eq!(
                row[0],
                fl.offset.to_string(),
                "{suffix}.{}: offset",
                fl.name
            );
            assert_eq!(row[1], fl.name, "{suffix}: field at {}", fl.offset);
            assert_eq!(row[2], fl.kind.name(), "{suffix}.{}: type", fl.name);
        }
        assert!(
            doc[at..].contains(&format!("{size} bytes")),
            "{suffix}: the doc gives the size {size}"
        );
    }
    // every reason code is listed with its number
    for (code, name) in sbw_hil::engine::Reason::NAMES.iter().enumerate() {
        assert!(
            doc.contains(&format!("| {code} | `{name}`")),
            "docs/telemetry.md lists reason {code} {name}"
        );
    }
}

/// Checks torque and angle rows (field name -> value) against the trace.
/// Returns the ticks checked.
fn check_against_trace(
    rows: &[(String, HashMap<String, String>)],
    tr: &HashMap<u64, HashMap<String, String>>,
    who: &str,
) -> (usize, usize) {
    let k = wheel_motor_constant();
    let (mut torque, mut angle) = (0, 0);
    for (stream, r) in rows {
        let tick: u64 = r["tick"].parse().unwrap();
        let t = tr
            .get(&tick)
            .unwrap_or_else(|| panic!("{who}: tick {tick} is not in the trace"));
        let same = |field: &str, col: &str| {
            assert_eq!(
                f(&r[field]).to_bits(),
                f(&t[col]).to_bits(),
                "{who}: tick {tick}: {stream}.{field} = {} but the trace's {col} = {}",
                r[field],
                t[col]
            )
        };
        match stream.as_str() {
            "torque" => {
                torque += 1;
                let flags: u32 = r["flags"].parse().unwrap();
                let stepped = t["stepped"] == "1";
                assert_eq!(
                    flags & sbw_msg::torque_flags::STEPPED != 0,
                    stepped,
                    "{who}: tick {tick}: STEPPED"
                );
                if stepped {
                    same("tau_command", "motor_torque_nm");
                }
                same("wheel_current", "wheel_current_a");
                assert_eq!(flags & sbw_msg::torque_flags::MEASURED_BY_DRIVE, 0);
                assert_eq!(
                    f(&r["tau_measured"]).to_bits(),
                    (k * f(&t["wheel_current_a"])).to_bits(),
                    "{who}: tick {tick}: tau_measured = k i"
                );
            }
            "angle" => {
                angle += 1;
                same("steering_angle", "wheel_angle_rad");
                same("steering_rate", "wheel_velocity_rad_s");
                same("axle_motor_angle", "axle_position_rad");
                let flags: u32 = r["flags"].parse().unwrap();
                assert_ne!(
                    flags & sbw_msg::angle_flags::PLANT_TRUTH,
                    0,
                    "{who}: the simulated axle gives the plant's truth"
                );
                assert!(f(&r["yaw_rate"]).is_finite() && f(&r["sat_plant"]).is_finite());
                assert!(
                    f(&r["road_wheel_angle_sensor"]).is_nan(),
                    "no sensor configured"
                );
                assert_eq!(f(&r["speed_kmh"]), 80.0, "the default config's speed");
            }
            _ => {}
        }
    }
    (torque, angle)
}

#[test]
fn the_python_subscriber_and_sbw_telemetry_receive_the_daemons_values() {
    let py = sbw_tests::python();
    let p = prefix("values");
    let cfg = config("values", &p, "");
    let trace_path = tmp("values.csv");
    // both subscribers first: they create the services and wait
    let mut pysub = Command::new(&py)
        .arg(root().join("examples/python/subscribe.py"))
        .args(["--prefix", &p, "--for", "120", "--until-stopped"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let py_lines = lines_after(&mut pysub, "#ready");
    let mut tel = sbw()
        .args(["telemetry", "--prefix", &p, "--csv", "--stream", "angle"])
        .args(["--for", "120", "--until-stopped", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let tel_err = stderr_until(&mut tel, "subscribed");
    // read its stdout from the start: a full pipe would stall it
    let tel_stdout = tel.stdout.take().unwrap();
    let tel_reader = std::thread::spawn(move || {
        let mut text = String::new();
        std::io::Read::read_to_string(&mut BufReader::new(tel_stdout), &mut text).unwrap();
        text
    });
    let out = sbw()
        .args(["daemon", "--for", "2", "--json", "--config"])
        .arg(&cfg)
        .arg("--trace")
        .arg(&trace_path)
        .output()
        .unwrap();
    let report = json_report(&out);
    assert_eq!(report["telemetry"]["error"], serde_json::Value::Null);
    let ticks = report["counters"]["ticks"].as_u64().unwrap();
    assert!(ticks >= 1000);
    assert!(pysub.wait().unwrap().success());
    assert!(tel.wait().unwrap().success());
    let tel_text = tel_reader.join().unwrap();
    let tr = trace(&trace_path);
    assert_eq!(tr.len() as u64, ticks, "the trace has every tick");

    // Python: "<stream>,<values>" rows in the layout's order (its
    // "#<stream>,<names>" headers came before "#ready")
    let headers: HashMap<String, Vec<String>> = sbw_msg::STREAMS
        .iter()
        .map(|(suffix, _, fields, _)| {
            (
                suffix.to_string(),
                fields.iter().map(|f| f.name.to_string()).collect(),
            )
        })
        .collect();
    let mut rows = Vec::new();
    for l in py_lines.iter() {
        let mut cells = l.split(',');
        let stream = cells.next().unwrap().to_string();
        if stream.starts_with('#') {
            continue;
        }
        let names = &headers[&stream];
        let row: HashMap<String, String> = names
            .iter()
            .cloned()
            .zip(cells.map(str::to_string))
            .collect();
        rows.push((stream, row));
    }
    let (t, a) = check_against_trace(&rows, &tr, "python");
    // the subscribers were connected before the first tick: every sample
    // reaches them unless this machine stalled one for a whole second
    assert!(
        t as u64 >= ticks * 9 / 10 && a as u64 >= ticks * 9 / 10,
        "python received {t} torque and {a} angle samples of {ticks} ticks"
    );
    let status_rows = rows.iter().filter(|(s, _)| s == "status").count();
    assert!(
        status_rows >= 10,
        "status every 100 ms and at each change: {status_rows}"
    );

    // sbw telemetry --csv --stream angle
    let mut lines = tel_text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let expected: Vec<&str> = sbw_msg::AngleSample::FIELDS
        .iter()
        .map(|f| f.name)
        .chain(["recv_ns"])
        .collect();
    assert_eq!(header, expected, "the --csv columns");
    let rows: Vec<_> = lines
        .map(|l| {
            (
                "angle".to_string(),
                header
                    .iter()
                    .cloned()
                    .zip(l.split(',').map(str::to_string))
                    .collect::<HashMap<_, _>>(),
            )
        })
        .collect();
    let (_, a) = check_against_trace(&rows, &tr, "sbw telemetry");
    let err: Vec<String> = tel_err.try_iter().collect();
    let s = summary(&err);
    assert_eq!(s["angle"]["received"], a as u64);
    assert!(
        a as u64 >= ticks * 9 / 10,
        "sbw telemetry received {a} of {ticks}: {s}"
    );
    assert_eq!(
        s["angle"]["dropped"].as_u64().unwrap() + a as u64,
        ticks,
        "received + dropped = ticks (the first tick was received)"
    );
    assert_eq!(s["restarts"], 0);
    assert!(s["latency_publish_to_receive"]["count"].as_u64().unwrap() > 0);
    assert!(
        s["events"].as_u64().unwrap() >= 4,
        "enabling, active, stopping, stopped: {s}"
    );
}

/// A Python process that opens subscribers on every stream and never
/// reads; prints "ready" once connected.
fn stalled_subscriber(py: &Path, prefix: &str) -> Child {
    let script = r#"
import sys, time
sys.path.insert(0, sys.argv[1])
import iceoryx2 as iox2, sbw_msg
iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
subs = [sbw_msg.open_stream(node, iox2, sys.argv[2], s).subscriber_builder().create()
        for s in (sbw_msg.TORQUE, sbw_msg.ANGLE, sbw_msg.STATUS)]
print("ready", flush=True)
time.sleep(600)
"#;
    let mut c = Command::new(py)
        .arg("-c")
        .arg(script)
        .arg(root().join("examples/python"))
        .arg(prefix)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let _ = lines_after(&mut c, "ready");
    c
}

#[test]
fn a_stalled_or_killed_subscriber_changes_nothing_in_the_loop() {
    let py = sbw_tests::python();
    // simulated clock: the trace is bit-identical with and without a
    // subscriber that never reads
    let p = prefix("stall-sim");
    let cfg = config("stall-sim", &p, "");
    let run = |trace: &Path| {
        let out = sbw()
            .args(["daemon", "--sim-clock", "--for", "3", "--json", "--config"])
            .arg(&cfg)
            .arg("--trace")
            .arg(trace)
            .output()
            .unwrap();
        json_report(&out)
    };
    let (alone, stalled) = (tmp("alone.csv"), tmp("stalled.csv"));
    let r_alone = run(&alone);
    let mut sub = stalled_subscriber(&py, &p);
    let r_stalled = run(&stalled);
    assert_eq!(r_stalled["telemetry"]["error"], serde_json::Value::Null);
    assert!(
        r_stalled["telemetry"]["published"]["records"]
            .as_u64()
            .unwrap()
            >= 3000
    );
    assert_eq!(r_stalled["counters"]["publish_dropped"], 0);
    assert_eq!(r_alone["counters"], r_stalled["counters"]);
    assert_eq!(
        std::fs::read(&alone).unwrap(),
        std::fs::read(&stalled).unwrap(),
        "the trace with a stalled subscriber is the trace without"
    );
    sub.kill().unwrap();
    sub.wait().unwrap();

    // real clock: a stalled subscriber and one killed with SIGKILL mid-run;
    // the loop's queues drop nothing and another subscriber keeps
    // receiving every tick
    let p = prefix("stall-real");
    let cfg = config("stall-real", &p, "");
    let mut stalled = stalled_subscriber(&py, &p);
    let mut killed = stalled_subscriber(&py, &p);
    let (mut tel, tel_err) = telemetry_until_stopped(&p);
    let (daemon, daemon_err) =
        daemon_until(&["--for", "3", "--json"], &cfg, Stdio::piped(), "-> active");
    killed.kill().unwrap(); // SIGKILL
    killed.wait().unwrap();
    let out = daemon.wait_with_output().unwrap();
    let _: Vec<String> = daemon_err.try_iter().collect();
    let report = json_report(&out);
    assert_eq!(report["telemetry"]["error"], serde_json::Value::Null);
    assert_eq!(report["counters"]["publish_dropped"], 0, "{report}");
    assert_eq!(report["counters"]["telemetry_dropped"], 0);
    assert_eq!(report["telemetry"]["published"]["failed"], 0);
    let ticks = report["counters"]["ticks"].as_u64().unwrap();
    assert!(tel.wait().unwrap().success());
    let err: Vec<String> = tel_err.try_iter().collect();
    let s = summary(&err);
    assert_eq!(
        s["torque"]["received"].as_u64().unwrap() + s["torque"]["dropped"].as_u64().unwrap(),
        ticks,
        "{s}"
    );
    assert!(
        s["torque"]["received"].as_u64().unwrap() >= ticks * 9 / 10,
        "the other subscriber keeps receiving: {s}"
    );
    stalled.kill().unwrap();
    stalled.wait().unwrap();
}

#[test]
fn a_daemon_killed_with_sigkill_restarts_on_its_prefix_and_is_found_again() {
    let p = prefix("restart");
    let cfg = config("restart", &p, "");
    let (mut tel, tel_err) = telemetry_until_stopped(&p);
    let (mut first, first_err) = daemon_until(&["--for", "60"], &cfg, Stdio::null(), "-> active");
    // let it publish a while, then kill it without a chance to clean up
    sbw_hil::clock::idle_ms(500);
    first.kill().unwrap();
    first.wait().unwrap();
    let _: Vec<String> = first_err.try_iter().collect();
    // the running subscriber sees the killed daemon go (its dead node is
    // cleaned up, its publisher no longer counted): within 5 s, far more
    // than its 0.25 s check
    let mut seen = Vec::new();
    let gone = (0..50).any(|_| {
        tel_err
            .recv_timeout(core::time::Duration::from_millis(100))
            .is_ok_and(|l| {
                seen.push(l.clone());
                l.contains("is gone")
            })
    });
    assert!(gone, "no 'gone' after SIGKILL: {seen:?}");
    let out = sbw()
        .args(["daemon", "--for", "1.5", "--json", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let stderr = text(&out.stderr);
    let report = json_report(&out);
    assert_eq!(
        report["telemetry"]["error"],
        serde_json::Value::Null,
        "the stale publisher of the killed daemon was cleaned: {stderr}"
    );
    assert!(stderr.contains("telemetry: publishing"), "{stderr}");
    let ticks = report["counters"]["ticks"].as_u64().unwrap();
    assert!(
        report["telemetry"]["published"]["records"]
            .as_u64()
            .unwrap()
            >= ticks
    );
    assert!(tel.wait().unwrap().success());
    let err: Vec<String> = tel_err.try_iter().collect();
    let s = summary(&err);
    assert!(s["restarts"].as_u64().unwrap() >= 1, "{s}");
    assert!(
        s["torque"]["received"].as_u64().unwrap() > ticks,
        "both runs were received: {s}"
    );
    assert!(
        err.iter().any(|l| l.contains("a daemon publishes")),
        "the restarted daemon was found again: {err:?}"
    );
    assert_eq!(s["daemon_appearances"], 2, "{s}");
}

#[test]
fn a_second_daemon_on_a_taken_prefix_runs_without_telemetry() {
    let p = prefix("taken");
    let cfg = config("taken", &p, "");
    let (mut first, first_err) = daemon_until(
        &["--for", "60"],
        &cfg,
        Stdio::null(),
        "telemetry: publishing",
    );
    let out = sbw()
        .args(["daemon", "--for", "1", "--json", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let stderr = text(&out.stderr);
    let report = json_report(&out);
    assert_eq!(report["faulted"], false);
    assert!(
        report["telemetry"]["error"]
            .as_str()
            .unwrap()
            .contains("ExceedsMaxSupportedPublishers"),
        "{report}"
    );
    assert!(stderr.contains("WARNING: telemetry disabled"), "{stderr}");
    // the tuning service is taken too: a warning, not a failed run
    assert!(
        report["telemetry"]["tuning_error"]
            .as_str()
            .unwrap()
            .contains("ExceedsMaxSupportedServers"),
        "{report}"
    );
    assert!(stderr.contains("WARNING: live tuning disabled"), "{stderr}");
    assert_eq!(
        report["counters"]["publish_dropped"], 0,
        "no queue, no drops"
    );
    first.kill().unwrap();
    first.wait().unwrap();
    let _: Vec<String> = first_err.try_iter().collect();
    // and with telemetry off nothing is published
    let cfg = config("off", &prefix("off"), "");
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "enabled = true            # publish",
        "enabled = false           # publish",
    );
    std::fs::write(&cfg, text).unwrap();
    let out = sbw()
        .args(["daemon", "--sim-clock", "--for", "1", "--json", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let report = json_report(&out);
    assert_eq!(report["telemetry"]["enabled"], false);
    assert_eq!(report["telemetry"]["published"]["records"], 0);
}

/// `sbw bench ipc` runs every measurement end to end between real
/// processes (subscriber, back-to-back, paced and interleaved ping-pong,
/// the loop's cost) and prints each with its sample count and the goal's
/// ratios; its figures are printed, never asserted (docs/benchmarks.md).
#[test]
fn bench_ipc_runs_every_measurement_between_real_processes() {
    let out = sbw()
        .args(["bench", "ipc", "--samples", "200", "--gap-us", "200"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let s = text(&out.stdout);
    for (row, n) in [
        ("publish -> receive, busy-poll ", 200),
        ("publish -> receive, event-driven", 200),
        ("ping-pong one way (round trip / 2), busy-poll", 2_000),
        ("ping-pong one way, one ping per gap (paced)", 200),
        ("interleaved: publish -> receive, busy-poll", 200),
        ("interleaved: ping-pong one way", 200),
    ] {
        let line = s
            .lines()
            .find(|l| l.starts_with(row))
            .unwrap_or_else(|| panic!("no row {row:?} in\n{s}"));
        assert!(line.contains(&format!("n={n} ")), "{line}");
    }
    let ratios = s
        .lines()
        .find(|l| l.starts_with("publish -> receive p99 (busy-poll) / ping-pong p99"))
        .unwrap_or_else(|| panic!("no ratio line in\n{s}"));
    let xs: Vec<f64> = ratios
        .split_whitespace()
        .filter_map(|w| w.trim_end_matches(',').strip_suffix('x'))
        .filter_map(|w| w.parse().ok())
        .collect();
    assert_eq!(xs.len(), 3, "{ratios}");
    assert!(xs.iter().all(|x| x.is_finite() && *x > 0.0), "{ratios}");
    // a count out of range is refused, naming the flag, value and range
    let bad = sbw()
        .args(["bench", "ipc", "--samples", "50"])
        .output()
        .unwrap();
    assert_ne!(bad.status.code(), Some(0));
    let e = text(&bad.stderr);
    assert!(
        e.contains("--samples") && e.contains("50") && e.contains("[100, 1000000]"),
        "{e}"
    );
}
