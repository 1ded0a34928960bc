//! The MCAP log end to end (docs/logging.md): `sbw daemon --log` (the
//! simulated and the real clock) and `sbw sim --log` write logs that
//! `sbw replay` replays bit for bit; a changed gain is found with its tick
//! and signal; a live-tuning change replays exactly; rotation gives files
//! that each replay alone; an unwritable log, a full disk at the start and
//! a disk that fills mid-run stop logging, not control (and the live
//! status stream says so);
//! a bad `[log]` value is refused with its key, value and range.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use sbw_tests::cli::{logged_sim_run, scratch, text};

fn sbw() -> Command {
    sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
}

/// The default configuration with its own telemetry prefix, `extra`
/// appended (a `[log]` section).
fn config(d: &Path, tag: &str, telemetry: bool, extra: &str) -> (PathBuf, String) {
    let prefix = format!("sbw/test-log-{}-{tag}", std::process::id());
    let text = sbw_tests::cli::config_text(&prefix).replace(
        "enabled = true            # publish",
        &format!("enabled = {telemetry}            # publish"),
    );
    // the default's [log] section (the last one) replaced by `extra`'s
    let (head, tail) = text.split_once("\n[log]").expect("the default has [log]");
    assert!(!tail.contains("\n["), "[log] is the default's last section");
    let path = d.join("daemon.toml");
    std::fs::write(&path, format!("{head}\n[log]\n{extra}\n")).unwrap();
    (path, prefix)
}

fn run(c: &mut Command) -> Output {
    c.output().expect("sbw runs")
}

fn replay(file: &Path, extra: &[&str]) -> (Output, serde_json::Value) {
    let o = run(sbw().args(["replay", "--json"]).arg(file).args(extra));
    let v = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("{e}: {} {}", text(&o.stdout), text(&o.stderr)));
    (o, v)
}

/// Every message of a log: (topic, schema name, encoding) counts.
fn channels(file: &Path) -> std::collections::BTreeMap<String, (String, String, u64)> {
    let bytes = std::fs::read(file).unwrap();
    let mut m = std::collections::BTreeMap::new();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        let c = &msg.channel;
        let e = m.entry(c.topic.clone()).or_insert((
            c.schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            c.message_encoding.clone(),
            0,
        ));
        e.2 += 1;
    }
    m
}

fn assert_exact(file: &Path, min_steps: u64) -> serde_json::Value {
    let (o, v) = replay(file, &[]);
    assert!(
        o.status.success(),
        "{} {}",
        text(&o.stdout),
        text(&o.stderr)
    );
    assert!(v["first_difference"].is_null(), "{v}");
    assert!(v["truncated"].is_null(), "{v}");
    assert!(v["compared"].as_u64().unwrap() >= min_steps, "{v}");
    v
}

#[test]
fn a_sim_clock_daemon_log_replays_bit_exactly_and_a_changed_gain_is_found() {
    let d = scratch("log-simclock");
    let (cfg, _) = config(&d, "simclock", false, "");
    let log = d.join("run.mcap");
    let (report, ticks, steps) = logged_sim_run(sbw(), &cfg, "3", &log, None);
    assert!(report["log"]["error"].is_null(), "{report}");
    assert_eq!(report["log"]["records"].as_u64().unwrap(), ticks);
    // the channels, their schemas and encodings, one torque and angle
    // message per tick, one step message per controller step
    let ch = channels(&log);
    assert_eq!(
        ch["/sbw/torque"],
        ("sbw_msgs/msg/TorqueSample".into(), "cdr".into(), ticks)
    );
    assert_eq!(
        ch["/sbw/angle"],
        ("sbw_msgs/msg/AngleSample".into(), "cdr".into(), ticks)
    );
    assert_eq!(ch["/sbw/status"].0, "sbw_msgs/msg/StatusSample");
    assert_eq!(ch["/sbw/replay/step"].2, steps);
    assert_eq!(ch["/sbw/replay/design"].2, 1);
    assert!(ch["/sbw/replay/keyframe"].2 >= 3, "one a second: {ch:?}");
    assert!(
        ch["/sbw/events"].2 >= 3,
        "init -> enabling -> active -> ...: {ch:?}"
    );
    let v = assert_exact(&log, steps);
    assert_eq!(
        v["compared"].as_u64().unwrap(),
        steps,
        "every step replayed"
    );
    assert!(v["keyframes_checked"].as_u64().unwrap() >= 2, "{v}");
    // cut short (a crash): readable and replayable up to the cut
    let bytes = std::fs::read(&log).unwrap();
    let cut = d.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let (o, v) = replay(&cut, &[]);
    assert!(o.status.success(), "{v}");
    assert!(v["truncated"].is_string(), "{v}");
    assert!(v["first_difference"].is_null(), "{v}");
    let n = v["compared"].as_u64().unwrap();
    assert!(n > steps / 4 && n < steps, "{n} of {steps}: {v}");
    // the same log with another damping gain: found, with tick and signal
    let (o, v) = replay(&log, &["--set", "control.compensation.k_damp=0.2"]);
    assert_eq!(o.status.code(), Some(8), "{v}");
    let diff = &v["first_difference"];
    let signal = diff["signal"].as_str().unwrap();
    assert!(signal.starts_with("outputs."), "{v}");
    assert!(diff["tick"].as_u64().unwrap() > 0, "{v}");
    // the text form names them too
    let o = run(sbw()
        .args(["replay"])
        .arg(&log)
        .args(["--set", "control.compensation.k_damp=0.2"]));
    assert_eq!(o.status.code(), Some(8));
    let out = text(&o.stdout);
    assert!(
        out.contains(&format!("DIFFERS at tick {}: {signal}", diff["tick"])),
        "{out}"
    );
    // an optional number the log holds as not given (the road-torque dead
    // band, resolved from the preset at design) can be set too
    let (o, v) = replay(
        &log,
        &["--set", "control.wheel_sync.road_torque_deadband_nm=5"],
    );
    assert!(matches!(o.status.code(), Some(0) | Some(8)), "{v}");
    assert!(v["compared"].as_u64().unwrap() > 0, "{v}");
    // a key that is not a control value is refused
    let (o, _) = (
        run(sbw()
            .args(["replay"])
            .arg(&log)
            .args(["--set", "control.nope=1"])),
        (),
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(
        text(&o.stderr).contains("control.nope"),
        "{}",
        text(&o.stderr)
    );
}

/// `sbw sim tests/scenarios/step_15.toml --run passenger --log <log>
/// <extra>...`, which must succeed.
fn step_sim_logged(log: &Path, extra: &[&OsStr]) {
    let o = run(sbw()
        .args([
            "sim",
            "tests/scenarios/step_15.toml",
            "--run",
            "passenger",
            "--log",
        ])
        .arg(log)
        .args(extra));
    assert!(o.status.success(), "{}", text(&o.stderr));
}

/// A log of another format version (an `sbw.run` record with another
/// `log_format`), or one without the record, is refused before anything is
/// replayed, the error naming both formats: its messages are another
/// build's (format 2 logs lack the hand-torque estimate).
#[test]
fn a_log_of_another_format_is_refused_naming_both_formats() {
    let dir = scratch("log-format");
    for (name, format) in [("old.mcap", Some("2")), ("bare.mcap", None)] {
        let path = dir.join(name);
        let mut w = mcap::Writer::new(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
        if let Some(f) = format {
            w.write_metadata(&mcap::records::Metadata {
                name: "sbw.run".into(),
                metadata: [("log_format".to_string(), f.to_string())].into(),
            })
            .unwrap();
        }
        w.finish().unwrap();
        drop(w);
        let o = run(sbw().args(["replay"]).arg(&path));
        let err = text(&o.stderr);
        assert!(!o.status.success(), "{name}: {err}");
        let found = format!("log_format {}", format.unwrap_or("none"));
        let ours = format!("replays log_format {}", sbw_hil::log::LOG_FORMAT);
        assert!(err.contains(&found) && err.contains(&ours), "{name}: {err}");
    }
}

#[test]
fn a_sim_log_replays_bit_exactly() {
    let d = scratch("log-sim");
    let log = d.join("step.mcap");
    step_sim_logged(&log, &[]);
    let ch = channels(&log);
    let ticks = ch["/sbw/torque"].2;
    assert!(ticks >= 2900, "3 s at 1 kHz: {ch:?}");
    assert_exact(&log, ticks - 50);
}

/// Width and height of a PNG file (its IHDR chunk).
fn png_size(p: &Path) -> (u32, u32) {
    let b = std::fs::read(p).unwrap();
    assert_eq!(b[..8], *b"\x89PNG\r\n\x1a\n", "{}: a PNG", p.display());
    assert_eq!(&b[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    (be(16), be(20))
}

#[test]
fn log_plot_draws_the_sim_figures_from_a_log_and_refuses_bad_arguments() {
    let d = scratch("log-plot");
    let log = d.join("step.mcap");
    let sim_png = d.join("sim.png");
    step_sim_logged(&log, &[OsStr::new("--plot"), sim_png.as_os_str()]);
    // the same figure sizes as sbw sim --plot (crates/sbw-study/src/plot.rs)
    for (figure, size) in [
        ("torque_angle", (1800, 560)),
        ("wheel_sync", (1800, 560)),
        ("terms", (1500, 900)),
    ] {
        let png = d.join(format!("{figure}.png"));
        let o = run(sbw()
            .args(["log", "plot"])
            .arg(&log)
            .arg("-o")
            .arg(&png)
            .args(["--figure", figure]));
        assert!(o.status.success(), "{figure}: {}", text(&o.stderr));
        assert_eq!(png_size(&png), size, "{figure}");
    }
    assert_eq!(png_size(&sim_png), (1800, 560), "step_15 draws wheel_sync");
    let svg = d.join("log.svg");
    let o = run(sbw().args(["log", "plot"]).arg(&log).arg("-o").arg(&svg));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let s = std::fs::read_to_string(&svg).unwrap();
    assert!(
        s.contains("feedback torque tau_demand"),
        "the torque panel says what it plots"
    );
    let o = run(sbw()
        .args(["log", "plot"])
        .arg(&log)
        .args(["-o", "x.png", "--figure", "bode"]));
    assert_eq!(o.status.code(), Some(64));
    assert!(text(&o.stderr).contains("torque_angle, wheel_sync or terms"));
    let o = run(sbw().args(["log", "plot"]).arg(&log).args(["-o", "x.jpg"]));
    assert_eq!(o.status.code(), Some(64));
    assert!(text(&o.stderr).contains(".png or .svg"));
}

/// `sbw daemon --sim-clock --for SECONDS --config CFG --log LOG`, which
/// must succeed.
fn sim_daemon_logging(cfg: &Path, seconds: &str, log: &Path) {
    let o = run(sbw()
        .args(["daemon", "--sim-clock", "--for", seconds, "--config"])
        .arg(cfg)
        .arg("--log")
        .arg(log));
    assert!(o.status.success(), "{}", text(&o.stderr));
}

#[test]
fn rotated_files_each_replay_alone() {
    let d = scratch("log-rotate");
    let (cfg, _) = config(&d, "rotate", false, "rotate_s = 1.0\n");
    let log = d.join("rot.mcap");
    sim_daemon_logging(&cfg, "3.5", &log);
    let files: Vec<PathBuf> = (0..4)
        .map(|i| {
            if i == 0 {
                log.clone()
            } else {
                d.join(format!("rot.{i}.mcap"))
            }
        })
        .collect();
    for f in &files {
        assert!(f.exists(), "{} missing", f.display());
        // each starts with the design and a keyframe: replayable alone
        assert_exact(f, 400);
    }
}

/// Every chunk of a log holds whole tick records: as many torque as angle
/// messages, in a run whose chunks are small (4 KiB, the least allowed),
/// so that hundreds close by size mid-run (an mcap writer closing chunks
/// by itself would split records at many of them).
#[test]
fn every_chunk_holds_whole_records() {
    let d = scratch("log-chunks");
    let (cfg, _) = config(&d, "chunks", false, "chunk_kib = 4\n");
    let log = d.join("chunks.mcap");
    sim_daemon_logging(&cfg, "3", &log);
    let bytes = std::fs::read(&log).unwrap();
    let mut topics = std::collections::BTreeMap::new();
    let mut chunks = Vec::new();
    for rec in mcap::read::LinearReader::new(&bytes).unwrap() {
        match rec.unwrap() {
            mcap::records::Record::Channel(c) => {
                topics.insert(c.id, c.topic);
            }
            mcap::records::Record::Chunk { header, data } => {
                let mut counts: std::collections::BTreeMap<u16, u64> = Default::default();
                for r in mcap::read::ChunkReader::new(header, &data).unwrap() {
                    match r.unwrap() {
                        mcap::records::Record::Message { header, .. } => {
                            *counts.entry(header.channel_id).or_default() += 1;
                        }
                        mcap::records::Record::Channel(c) => {
                            topics.insert(c.id, c.topic);
                        }
                        _ => {}
                    }
                }
                chunks.push(counts);
            }
            _ => {}
        }
    }
    let id = |t: &str| *topics.iter().find(|(_, n)| n.as_str() == t).unwrap().0;
    let (torque, angle) = (id("/sbw/torque"), id("/sbw/angle"));
    assert!(chunks.len() > 100, "{} chunks", chunks.len());
    let mut total = 0;
    for (i, c) in chunks.iter().enumerate() {
        let (t, a) = (c.get(&torque).copied(), c.get(&angle).copied());
        assert_eq!(t, a, "chunk {i}: torque {t:?}, angle {a:?}");
        total += t.unwrap_or(0);
    }
    assert!(total >= 2900, "{total} torque messages");
}

#[test]
fn an_unwritable_log_stops_logging_not_control() {
    let d = scratch("log-unwritable");
    let (cfg, _) = config(&d, "unwritable", false, "");
    let o = run(sbw()
        .args(["daemon", "--sim-clock", "--for", "1", "--json", "--config"])
        .arg(&cfg)
        .args(["--log", "/proc/sbw-no-such-dir/x.mcap"]));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let err = text(&o.stderr);
    assert!(
        err.contains("WARNING: log") && err.contains("control goes on"),
        "{err}"
    );
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["state"], "stopped");
    assert!(report["counters"]["steps"].as_u64().unwrap() > 900);
}

#[test]
fn a_bad_log_value_is_refused_with_key_value_and_range() {
    let d = scratch("log-bad");
    let (cfg, _) = config(&d, "bad", false, "chunk_kib = 1\n");
    let o = run(sbw()
        .args(["daemon", "--sim-clock", "--for", "1", "--config"])
        .arg(&cfg));
    assert_eq!(o.status.code(), Some(2));
    let err = text(&o.stderr);
    assert!(
        err.contains("log.chunk_kib") && err.contains("value 1") && err.contains("[4, 16384]"),
        "{err}"
    );
}

#[test]
fn a_real_clock_run_with_a_live_tuning_change_replays_exactly() {
    let d = scratch("log-tuned");
    let (cfg, prefix) = config(&d, "tuned", true, "");
    relax_overruns(&cfg, &[]);
    let log = d.join("tuned.mcap");
    let mut daemon = sbw()
        .args(["daemon", "--json", "--for", "5", "--config"])
        .arg(&cfg)
        .arg("--log")
        .arg(&log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut tuned = false;
    for _ in 0..100 {
        let o = run(sbw().args(["tune", "--prefix", &prefix, "compensation.k_damp", "0.1"]));
        if o.status.success() {
            tuned = true;
            break;
        }
        assert!(
            daemon.try_wait().unwrap().is_none(),
            "the daemon ended early"
        );
        sbw_hil::clock::idle_ms(50);
    }
    assert!(tuned, "the tuning service never answered");
    let out = daemon.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{:?}: {}",
        out.status,
        text(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["tuning"].as_array().unwrap().len(), 1, "{report}");
    assert!(report["log"]["error"].is_null(), "{report}");
    let ch = channels(&log);
    assert_eq!(ch["/sbw/replay/design"].2, 2, "{ch:?}");
    let v = assert_exact(&log, 1000);
    assert_eq!(v["designs"], 2);
    assert_eq!(
        v["compared"].as_u64().unwrap(),
        ch["/sbw/replay/step"].2,
        "every step of both designs replayed"
    );
    // the tuned design is the one that ran: replaying every design with
    // the old gain differs after the change
    let (o, v) = replay(&log, &["--set", "control.compensation.k_damp=0.08"]);
    assert_eq!(o.status.code(), Some(8), "{v}");
    let change_tick = report["tuning"][0]["tick"].as_u64().unwrap();
    assert!(
        v["first_difference"]["tick"].as_u64().unwrap() >= change_tick,
        "{v}"
    );
}

#[test]
fn a_full_disk_stops_logging_not_control() {
    // /dev/full opens and fails every write with ENOSPC (here at the
    // header, which mcap writes and seeks past at creation: the daemon
    // then runs without a log)
    let d = scratch("log-full");
    let (cfg, _) = config(&d, "full", false, "");
    let log = d.join("full.mcap");
    std::os::unix::fs::symlink("/dev/full", &log).unwrap();
    let args = ["daemon", "--sim-clock", "--for", "3", "--json", "--config"];
    let o = run(sbw().args(args).arg(&cfg).arg("--log").arg(&log));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let err = text(&o.stderr);
    assert!(
        err.contains("WARNING: log") && err.contains("No space left on device"),
        "{err}"
    );
    let logged: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(logged["log"]["error"].is_string(), "{logged}");
    // control did exactly what it does without a log
    let o = run(sbw().args(args).arg(&cfg));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let plain: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(logged["counters"], plain["counters"]);
    assert_eq!(logged["events"], plain["events"]);
}

/// `sbw_tests::cli::relax_overruns` on the file `cfg`, and each `(from,
/// to)` of `more`, every one of which must be there.
fn relax_overruns(cfg: &Path, more: &[(&str, &str)]) {
    let mut text = sbw_tests::cli::relax_overruns(&std::fs::read_to_string(cfg).unwrap());
    for (from, to) in more {
        assert!(text.contains(from), "the default config has {from:?}");
        text = text.replacen(from, to, 1);
    }
    std::fs::write(cfg, text).unwrap();
}

/// `sbw telemetry --csv --stream status` on `prefix` until the daemon
/// stops, once subscribed: the child and its CSV lines.
fn status_subscriber(prefix: &str) -> (std::process::Child, std::sync::mpsc::Receiver<String>) {
    let mut tel = sbw()
        .args([
            "telemetry",
            "--prefix",
            prefix,
            "--csv",
            "--stream",
            "status",
        ])
        .args(["--for", "60", "--until-stopped"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let tel_err = sbw_tests::cli::lines(tel.stderr.take().unwrap());
    let tel_out = sbw_tests::cli::lines(tel.stdout.take().unwrap());
    sbw_tests::cli::wait_for(&tel_err, |l| l.contains("subscribed"), "the subscriber");
    (tel, tel_out)
}

/// The column `name` of CSV lines (the first is the header), as numbers.
fn csv_column(lines: &[String], name: &str) -> Vec<u64> {
    let head: Vec<&str> = lines[0].split(',').collect();
    let at = head
        .iter()
        .position(|h| *h == name)
        .unwrap_or_else(|| panic!("column {name} in {head:?}"));
    lines[1..]
        .iter()
        .map(|l| l.split(',').nth(at).unwrap().parse().unwrap())
        .collect()
}

/// Status rows of `sbw telemetry --csv --stream status`: (tick, state,
/// flags, log_files).
fn status_rows(lines: &[String]) -> Vec<(u64, u32, u32, u32)> {
    let [tick, state, flags, files] =
        ["tick", "state", "flags", "log_files"].map(|c| csv_column(lines, c));
    (0..tick.len())
        .map(|i| (tick[i], state[i] as u32, flags[i] as u32, files[i] as u32))
        .collect()
}

#[test]
fn a_disk_that_fills_mid_run_stops_logging_not_control_and_the_status_stream_says_so() {
    // A real full disk: a 640 KiB tmpfs, mounted in a user and mount
    // namespace of the daemon's own (`unshare -rm`, util-linux; no mount
    // outlives it). At about 0.5 MB/s of log (docs/logging.md) it fills
    // after some 1.3 s, and the writes that reach it then (a 256 KiB
    // buffer, a chunk closed every second) fail with ENOSPC by about
    // 2.5 s of the 6 s run.
    let d = scratch("log-fills");
    let (cfg, prefix) = config(&d, "fills", true, "");
    relax_overruns(&cfg, &[]);
    let mnt = d.join("small");
    std::fs::create_dir_all(&mnt).unwrap();
    let kept = d.join("kept.mcap");
    let (mut tel, tel_out) = status_subscriber(&prefix);
    // the file is copied out before the namespace (and its mount) ends
    let script = r#"mount -t tmpfs -o size=640k tmpfs "$1" || exit 90
"$2" daemon --for 6 --json --config "$3" --log "$1/run.mcap"; rc=$?
cp "$1/run.mcap" "$4" || exit 91
exit $rc"#;
    let o = run(Command::new("unshare")
        .args(["-rm", "sh", "-c", script, "sh"])
        .arg(&mnt)
        .arg(env!("CARGO_BIN_EXE_sbw"))
        .arg(&cfg)
        .arg(&kept)
        .current_dir(sbw_tests::cli::root()));
    let err = text(&o.stderr);
    assert!(o.status.success(), "{:?}: {err}", o.status);
    assert!(
        err.contains("WARNING: log") && err.contains("No space left on device"),
        "{err}"
    );
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["state"], "stopped", "{report}");
    assert_eq!(report["faulted"], false, "{report}");
    assert!(report["log"]["error"]
        .as_str()
        .is_some_and(|e| e.contains("No space left on device")));
    let status = tel.wait().unwrap();
    assert!(status.success(), "sbw telemetry: {status:?}");
    let rows = status_rows(&tel_out.try_iter().collect::<Vec<_>>());
    use sbw_msg::status_flags::{LOGGING, LOG_STOPPED};
    let active = sbw_msg::STATE_NAMES
        .iter()
        .position(|s| *s == "active")
        .unwrap() as u32;
    // the log's bits (the flags also carry HANDS_OFF, the driver's state)
    let log_bits = |r: &(u64, u32, u32, u32)| r.2 & (LOGGING | LOG_STOPPED);
    let logging: Vec<_> = rows.iter().filter(|r| log_bits(r) == LOGGING).collect();
    let stopped: Vec<_> = rows.iter().filter(|r| log_bits(r) == LOG_STOPPED).collect();
    assert!(!logging.is_empty() && !stopped.is_empty(), "{rows:?}");
    assert!(
        rows.iter()
            .all(|r| log_bits(r) == LOGGING || log_bits(r) == LOG_STOPPED),
        "{rows:?}"
    );
    assert!(rows.iter().all(|r| r.3 == 1), "one file: {rows:?}");
    // the flag turns once, and the loop steers on: active for at least
    // another second after the log stopped (about 3.5 s by the estimate)
    let (first_stop, last_logging) = (stopped[0].0, logging.last().unwrap().0);
    assert!(last_logging < first_stop, "{rows:?}");
    let active_after = stopped
        .iter()
        .filter(|r| r.1 == active)
        .map(|r| r.0)
        .max()
        .unwrap();
    assert!(active_after >= first_stop + 1000, "{rows:?}");
    // what reached the disk reads up to its last whole chunk
    let bytes = std::fs::read(&kept).unwrap();
    let torque = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map_while(Result::ok)
        .filter(|m| m.channel.topic == "/sbw/torque")
        .count();
    assert!(
        torque >= 500,
        "{torque} torque messages before the disk filled"
    );
}

#[test]
fn a_writer_that_falls_behind_drops_counted_records_and_replay_restarts_after_each_gap() {
    // 10 kHz (period_ms 0.1) with zstd level 19: a tick's messages are
    // about 1.6 KB before compression (a 1339 B step, two 132 B streams:
    // docs/benchmarks.md, "MCAP logging"), 16 MB/s at 10 kHz, and zstd's
    // level 19 compresses a few MB/s on one core (not measured here: if a
    // machine keeps up, this test fails on `dropped > 0` and says so), so
    // the writer falls behind and the record queue (4096 records, 0.4 s
    // here) overflows within the 3 s run
    let d = scratch("log-drops");
    let (cfg, prefix) = config(&d, "drops", true, "zstd_level = 19\n");
    relax_overruns(
        &cfg,
        &[
            ("period_ms = 1.0 ", "period_ms = 0.1 "),
            ("budget_us = 900.0 ", "budget_us = 90.0 "),
            // the coarsest wheel encoder the angle-jump check allows at
            // 0.1 ms (docs/daemon.md): 3600 counts, not the default 2000
            (
                "\n[log]\n",
                "\n[sim.steering_wheel]\nencoder_counts = 3600\n\n[log]\n",
            ),
        ],
    );
    let log = d.join("drops.mcap");
    let (mut tel, tel_out) = status_subscriber(&prefix);
    let o = run(sbw()
        .args(["daemon", "--for", "3", "--json", "--config"])
        .arg(&cfg)
        .arg("--log")
        .arg(&log));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["faulted"], false, "{report}");
    let c = &report["counters"];
    let dropped = c["telemetry_dropped"].as_u64().unwrap();
    assert!(dropped > 0, "the writer kept up: {report}");
    // every tick's record reached the log's thread or was counted lost
    let records = report["log"]["records"].as_u64().unwrap();
    assert_eq!(records + dropped, c["ticks"].as_u64().unwrap(), "{report}");
    assert!(report["telemetry_high_water"].as_u64().unwrap() <= 4096);
    // the live status stream counts them
    assert!(tel.wait().unwrap().success());
    let live = csv_column(&tel_out.try_iter().collect::<Vec<_>>(), "log_dropped");
    assert!(live.windows(2).all(|w| w[0] <= w[1]), "{live:?}");
    assert!(*live.last().unwrap() > 0, "{live:?}");
    // so does the log: its status messages and its log_dropped events
    let logged_total = report["log"]["dropped"].as_u64().unwrap();
    let o = run(sbw()
        .args(["log", "export", "--csv", "--topics", "/sbw/status"])
        .arg(&log));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let csv: Vec<String> = text(&o.stdout).lines().map(String::from).collect();
    let in_log = csv_column(&csv, "log_dropped");
    assert!(in_log.windows(2).all(|w| w[0] <= w[1]), "{in_log:?}");
    assert!(*in_log.last().unwrap() <= logged_total && logged_total <= dropped);
    let o = run(sbw().args(["log", "info", "--json"]).arg(&log));
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(info["log_dropped"], logged_total, "{info}");
    let gaps = info["drop_events"].as_u64().unwrap();
    assert!(gaps > 0, "{info}");
    // replay restarts at the keyframe the logger writes after each gap and
    // replays every logged step exactly
    let (o, v) = replay(&log, &[]);
    assert!(o.status.success(), "{v}");
    assert_eq!(v["gaps"], gaps, "{v}");
    assert_eq!(v["skipped_after_gap"], 0, "{v}");
    assert_eq!(
        v["compared"].as_u64().unwrap(),
        channels(&log)["/sbw/replay/step"].2,
        "{v}"
    );
    // and a gap hides no difference: a changed gain is still found
    let (o, v) = replay(&log, &["--set", "control.compensation.k_damp=0.2"]);
    assert_eq!(o.status.code(), Some(8), "{v}");
    assert!(v["first_difference"]["signal"].is_string(), "{v}");
}

#[test]
fn a_sim_clock_run_at_a_short_period_drops_nothing() {
    // the simulated clock's slices are at most the record queue's length:
    // at period_ms 0.2 one second of loop time is 5000 ticks, more than
    // the 4096-record queue (before the fix a review measured 2712 of 15020
    // records dropped in this run)
    let d = scratch("log-short-period");
    let (cfg, _) = config(&d, "short", false, "");
    relax_overruns(&cfg, &[("period_ms = 1.0 ", "period_ms = 0.2 ")]);
    let log = d.join("short.mcap");
    let (report, ticks, _) = logged_sim_run(sbw(), &cfg, "3", &log, None);
    assert_eq!(report["counters"]["telemetry_dropped"], 0, "{report}");
    assert_eq!(report["log"]["records"], ticks, "{report}");
    assert!(
        report["telemetry_high_water"].as_u64().unwrap() <= 4095,
        "{report}"
    );
    assert_exact(&log, ticks - 50);
}

#[test]
fn log_info_agrees_with_the_runs_report() {
    let d = scratch("log-info");
    let (cfg, _) = config(&d, "info", false, "");
    let log = d.join("run.mcap");
    let (report, ticks, steps) = logged_sim_run(sbw(), &cfg, "2", &log, None);
    let o = run(sbw().args(["log", "info", "--json"]).arg(&log));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let i: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(i["messages"], report["log"]["messages"], "{i} {report}");
    assert_eq!(
        i["channels"]["/sbw/torque"]["messages"].as_u64(),
        Some(ticks)
    );
    assert_eq!(
        i["channels"]["/sbw/angle"]["messages"].as_u64(),
        Some(ticks)
    );
    assert_eq!(
        i["channels"]["/sbw/replay/step"]["messages"].as_u64(),
        Some(steps)
    );
    assert_eq!(i["log_dropped"], report["log"]["dropped"], "{i}");
    assert!(i["has_summary"].as_bool().unwrap());
    assert!(i["truncated"].is_null(), "{i}");
    // the duration is the span of the messages' log times but the
    // events' and designs' (read here with the mcap crate), about a millisecond a tick
    let bytes = std::fs::read(&log).unwrap();
    let (mut lo, mut hi) = (u64::MAX, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic != "/sbw/events" && m.channel.topic != "/sbw/replay/design" {
            (lo, hi) = (lo.min(m.log_time), hi.max(m.log_time));
        }
    }
    assert_eq!(i["start_ns"].as_u64(), Some(lo), "{i}");
    assert_eq!(i["end_ns"].as_u64(), Some(hi), "{i}");
    let dur = i["duration_s"].as_f64().unwrap();
    assert_eq!(dur, (hi - lo) as f64 * 1e-9);
    assert!(
        (ticks - 1) * 1_000_000 <= hi - lo && hi - lo <= ticks * 1_000_000,
        "{dur} s for {ticks} ticks"
    );
    let rate = i["channels"]["/sbw/torque"]["rate_hz"].as_f64().unwrap();
    assert!((rate - ticks as f64 / dur).abs() < 1e-9, "{rate}");
    // the state changes are the run's transitions
    let changes = i["state_changes"].as_array().unwrap();
    assert!(changes.len() >= 2, "init -> enabling -> active: {i}");
    assert_eq!(
        changes.last().unwrap()["to"],
        report["state"],
        "{i} {report}"
    );
    assert_eq!(i["faults"].as_array().unwrap().len(), 0, "{i}");
    assert_eq!(i["metadata"]["sbw.run"]["source"], "daemon --sim-clock");
    assert!(i["metadata"]["sbw.config"].is_object());
    assert!(!i["metadata"]["sbw.preset"]["preset"]
        .as_str()
        .unwrap()
        .is_empty());
    // the text form says the same
    let o = run(sbw().args(["log", "info"]).arg(&log));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let t = text(&o.stdout);
    assert!(t.contains(&format!(" {ticks} msgs")), "{t}");
    assert!(t.contains("drops: 0 records"), "{t}");
}

#[test]
fn log_export_csv_equals_the_trace() {
    let d = scratch("log-export");
    let (cfg, _) = config(&d, "export", false, "");
    let log = d.join("run.mcap");
    let trace = d.join("run.csv");
    let (_, ticks, _) = logged_sim_run(sbw(), &cfg, "1", &log, Some(&trace));
    // one topic to stdout
    let o = run(sbw()
        .args(["log", "export", "--csv", "--topics", "/sbw/angle"])
        .arg(&log));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let angle = text(&o.stdout);
    // a reader that stops after the header (`| head -1`): a quiet end
    let mut c = sbw()
        .args(["log", "export", "--csv", "--topics", "/sbw/angle"])
        .arg(&log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(c.stdout.take().unwrap()),
        &mut first,
    )
    .unwrap();
    assert!(first.starts_with("log_time_ns,"), "{first}");
    let o = c.wait_with_output().unwrap();
    assert!(o.status.success(), "a closed stdout: {}", text(&o.stderr));
    assert!(text(&o.stderr).is_empty(), "{}", text(&o.stderr));
    // all three to a directory
    let out = d.join("csv");
    std::fs::create_dir_all(&out).unwrap();
    let o = run(sbw()
        .args(["log", "export", "--csv", "-o"])
        .arg(&out)
        .arg(&log));
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert_eq!(
        std::fs::read_to_string(out.join("angle.csv")).unwrap(),
        angle
    );
    let torque = std::fs::read_to_string(out.join("torque.csv")).unwrap();
    assert!(out.join("status.csv").is_file());
    // two topics without a directory, and a topic that is no stream, are refused
    let o = run(sbw()
        .args([
            "log",
            "export",
            "--csv",
            "--topics",
            "/sbw/angle,/sbw/torque",
        ])
        .arg(&log));
    assert_eq!(o.status.code(), Some(64), "{}", text(&o.stderr));
    let o = run(sbw()
        .args(["log", "export", "--csv", "--topics", "/sbw/events"])
        .arg(&log));
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o.stderr).contains("\"/sbw/events\""),
        "{}",
        text(&o.stderr)
    );

    let table = |s: &str| -> (Vec<String>, Vec<Vec<String>>) {
        let mut l = s.lines();
        let h = l.next().unwrap().split(',').map(String::from).collect();
        (
            h,
            l.map(|r| r.split(',').map(String::from).collect())
                .collect(),
        )
    };
    let (th, trows) = table(&std::fs::read_to_string(&trace).unwrap());
    let (ah, arows) = table(&angle);
    let (qh, qrows) = table(&torque);
    // the header is the layout, in order
    let names = |f: &[sbw_msg::Field]| {
        core::iter::once("log_time_ns".to_string())
            .chain(f.iter().map(|f| f.name.to_string()))
            .collect::<Vec<_>>()
    };
    use sbw_msg::Message;
    assert_eq!(ah, names(sbw_msg::AngleSample::FIELDS));
    assert_eq!(qh, names(sbw_msg::TorqueSample::FIELDS));
    assert_eq!(arows.len() as u64, ticks);
    assert_eq!(qrows.len() as u64, ticks);
    assert_eq!(trows.len() as u64, ticks);
    let c = |h: &[String], n: &str| h.iter().position(|x| x == n).unwrap();
    let bits = |s: &str| s.parse::<f64>().unwrap().to_bits();
    for ((t, a), q) in trows.iter().zip(&arows).zip(&qrows) {
        assert_eq!(t[c(&th, "tick")], a[c(&ah, "tick")]);
        assert_eq!(t[c(&th, "tick")], q[c(&qh, "tick")]);
        assert_eq!(a[0], a[c(&ah, "timestamp_ns")], "log time is the wake time");
        for (tc, h, r, f) in [
            ("wheel_angle_rad", &ah, a, "steering_angle"),
            ("wheel_velocity_rad_s", &ah, a, "steering_rate"),
            ("axle_position_rad", &ah, a, "axle_motor_angle"),
            ("wheel_current_a", &qh, q, "wheel_current"),
        ] {
            assert_eq!(
                bits(&t[c(&th, tc)]),
                bits(&r[c(h, f)]),
                "tick {}: {tc} {} {f} {}",
                t[0],
                t[c(&th, tc)],
                r[c(h, f)]
            );
        }
        if t[c(&th, "stepped")] == "1" {
            assert_eq!(
                bits(&t[c(&th, "motor_torque_nm")]),
                bits(&q[c(&qh, "tau_command")]),
                "tick {}",
                t[0]
            );
        }
    }
}
