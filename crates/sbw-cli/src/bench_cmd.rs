//! `sbw bench`: benchmarks that print figures (never asserted in tests).

use anyhow::{Context, Result};
use sbw_study::{runner, scenario::Study};
use std::path::PathBuf;

/// Arguments of `sbw bench`.
#[derive(Debug, clap::Args)]
pub(crate) struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(Debug, clap::Subcommand)]
enum BenchWhat {
    /// iceoryx2 publishing: the cost of a publish and a notify, and the
    /// publish-to-receive latency to a subscriber process (busy-poll and
    /// event-driven).
    Ipc(crate::bench_ipc::IpcArgs),
    /// The real-time loop: run the daemon (default configuration, overrun
    /// escalation off) for `--seconds`, report wake-up latency and compute
    /// time, then run cyclictest at the same priority and period for the
    /// same number of cycles and report the ratio of the p99 wake-ups.
    Loop {
        /// Seconds to run each.
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        /// SCHED_FIFO priority for both.
        #[arg(long, default_value_t = 80)]
        priority: i32,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// CAN I/O cost per tick: the steering-wheel drive of `--config` (a
    /// real drive or `sbw motor-sim`) enabled at zero torque, `--ticks`
    /// ticks at the loop period; each tick's drain (`read`) and send
    /// (`write`) is timed.
    Can {
        /// Daemon configuration with a `[steering_wheel.can]` table.
        #[arg(long)]
        config: PathBuf,
        /// Ticks to time.
        #[arg(long, default_value_t = 10_000)]
        ticks: u64,
    },
    /// The MCAP logger: writer throughput (a `--sim-clock` run of
    /// `--throughput-s` with and without the log, best of `--repeat`),
    /// then a real-clock daemon run of `--seconds` with the log: the
    /// record queue's high-water mark, the drops and the file size.
    Log {
        /// Seconds of the real-clock run.
        #[arg(long, default_value_t = 600.0)]
        seconds: f64,
        /// Seconds of loop time of each throughput run.
        #[arg(long, default_value_t = 60.0)]
        throughput_s: f64,
        /// Throughput repetitions (the best of each arm).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Directory for the logs (removed afterwards unless `--keep`).
        #[arg(long, default_value = "target/bench-log")]
        dir: PathBuf,
        /// Keep the log files.
        #[arg(long)]
        keep: bool,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// A soak: the daemon on the real clock for `--seconds` with telemetry,
    /// tuning and the log on, under a background load; reports overruns,
    /// skipped ticks, queue high-water marks, drops, and RSS, descriptors
    /// and threads at the start and the end.
    Soak(crate::soak_cmd::SoakArgs),
    /// Simulation speed: run each scenario of a file `--repeat` times on one
    /// thread and report simulated seconds per wall-clock second.
    Sim {
        /// Scenario file.
        #[arg(default_value = "tests/scenarios/sine_45.toml")]
        scenario: PathBuf,
        /// Repetitions (the best is reported, with the median).
        #[arg(long, default_value_t = 5)]
        repeat: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
}

/// Percentiles from cyclictest's `-h` histogram (`NNNNNN CCCCCC` lines,
/// 1 us buckets) plus its reported overflows and maximum.
fn cyclictest_summary(text: &str) -> Option<serde_json::Value> {
    let mut counts: Vec<u64> = Vec::new();
    let mut overflows = 0u64;
    let mut max = 0.0f64;
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("# Histogram Overflows: ") {
            overflows = v.trim().parse().unwrap_or(0);
        } else if let Some(v) = line.strip_prefix("# Max Latencies: ") {
            max = v.trim().parse().unwrap_or(0.0);
        } else {
            let mut it = line.split_whitespace();
            if let (Some(b), Some(c), None) = (it.next(), it.next(), it.next()) {
                if let (Ok(b), Ok(c)) = (b.parse::<usize>(), c.parse::<u64>()) {
                    if counts.len() <= b {
                        counts.resize(b + 1, 0);
                    }
                    counts[b] += c;
                }
            }
        }
    }
    let total: u64 = counts.iter().sum::<u64>() + overflows;
    if total == 0 {
        return None;
    }
    let pct = |q: f64| {
        let rank = ((q * total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return i as f64 + 1.0;
            }
        }
        max
    };
    Some(serde_json::json!({
        "count": total, "p50_us": pct(0.5), "p99_us": pct(0.99), "p999_us": pct(0.999),
        "max_us": max, "overflows_over_400us": overflows,
    }))
}

/// The daemon's built-in configuration as the real-clock benchmarks run
/// it (`bench loop`, `bench log`, `bench soak`): overruns are measured and
/// reported, never escalated to a stop.
pub(crate) fn measuring_config() -> sbw_hil::config::DaemonConfig {
    let mut cfg = sbw_hil::config::DaemonConfig::builtin_default();
    cfg.overrun.consecutive = u32::MAX;
    cfg.overrun.max_in_window = cfg.overrun.window_ticks;
    cfg
}

/// `cfg` on the real clock for `seconds`, with nothing hooked in but the
/// statistics callback `on_stats` (events, real-time status, trace,
/// telemetry and log errors go to the run's report only). INT, TERM, HUP
/// and QUIT end the run early with the daemon's ramp (the report says
/// `stop_requested`), so a benchmark stopped by hand still cleans up.
pub(crate) fn run_real_clock(
    cfg: &sbw_hil::config::DaemonConfig,
    seconds: f64,
    on_stats: Option<(f64, sbw_hil::daemon::StatsCallback)>,
) -> Result<sbw_hil::daemon::RunReport> {
    sbw_hil::daemon::install_signal_handlers();
    Ok(sbw_hil::daemon::run(
        cfg,
        Some(seconds),
        |_| {},
        on_stats,
        |_| Ok(()),
        None,
        |_| {},
        None,
        None,
    )?)
}

fn bench_loop(seconds: f64, priority: i32, json: bool) -> Result<()> {
    crate::model_cmd::flag_range("seconds", seconds, 1.0, 86_400.0, " s")?;
    // SCHED_FIFO's priorities: without one the benchmark measures nothing
    // real-time (and cyclictest would be run without it too)
    crate::model_cmd::flag_range("priority", f64::from(priority), 1.0, 99.0, "")?;
    let mut cfg = measuring_config();
    cfg.rt.priority = priority;
    let report = run_real_clock(&cfg, seconds, None)?;
    let cycles = (seconds * 1000.0 / cfg.period_ms).round() as u64;
    let interval_us = (cfg.period_ms * 1000.0).round() as u64;
    let ct = std::process::Command::new("cyclictest")
        .args([
            "-m",
            "-p",
            &priority.to_string(),
            "-i",
            &interval_us.to_string(),
            "-l",
            &cycles.to_string(),
            "-h",
            "400",
            "-q",
        ])
        .output();
    let ct_summary = match &ct {
        Ok(o) => cyclictest_summary(&String::from_utf8_lossy(&o.stdout)),
        Err(_) => None,
    };
    let ours = report.stats;
    let ratio = ct_summary
        .as_ref()
        .and_then(|c| c["p99_us"].as_f64())
        .map(|p| ours.wake_latency.p99_us / p);
    let doc = serde_json::json!({
        "seconds": seconds,
        "priority": priority,
        "realtime": report.realtime,
        "sbw": { "wake_latency": ours.wake_latency, "compute": ours.compute,
                 "overruns": report.counters.overruns, "skipped": report.counters.skipped,
                 "ticks": report.counters.ticks },
        "cyclictest": ct_summary,
        "p99_wake_ratio_sbw_over_cyclictest": ratio,
    });
    if json {
        return crate::emit(&(serde_json::to_string_pretty(&doc)? + "\n"));
    }
    let mut s = format!(
        "sbw loop ({} s, SCHED_FIFO {}: {}): wake-up p50/p99/p99.9/max {:.0}/{:.0}/{:.0}/{:.0} us; compute p50/p99/p99.9/max {:.0}/{:.0}/{:.0}/{:.1} us; {} overruns, {} skipped ticks of {}\n",
        seconds, priority, report.realtime,
        ours.wake_latency.p50_us, ours.wake_latency.p99_us, ours.wake_latency.p999_us, ours.wake_latency.max_us,
        ours.compute.p50_us, ours.compute.p99_us, ours.compute.p999_us, ours.compute.max_us,
        report.counters.overruns, report.counters.skipped, report.counters.ticks,
    );
    match (&ct_summary, ratio) {
        (Some(c), Some(r)) => s.push_str(&format!(
            "cyclictest -m -p {priority} -i {interval_us} -l {cycles} -h 400 -q: p50/p99/p99.9/max {}/{}/{}/{} us, {} over 400 us\np99 wake-up ratio sbw/cyclictest: {r:.2}\n",
            c["p50_us"], c["p99_us"], c["p999_us"], c["max_us"], c["overflows_over_400us"]
        )),
        _ => s.push_str(&format!(
            "cyclictest: NOT RUN or no output ({}) -- no ratio\n",
            match &ct {
                Err(e) => format!("{e}; install Debian's rt-tests"),
                Ok(o) => format!("{}: {}", o.status, String::from_utf8_lossy(&o.stderr).trim()),
            }
        )),
    }
    crate::emit(&s)
}

pub(crate) fn run(a: &BenchArgs) -> Result<()> {
    match &a.what {
        BenchWhat::Ipc(a) => crate::bench_ipc::run(a),
        BenchWhat::Loop {
            seconds,
            priority,
            json,
        } => bench_loop(*seconds, *priority, *json),
        BenchWhat::Can { config, ticks } => bench_can(config, *ticks),
        BenchWhat::Soak(a) => crate::soak_cmd::run(a),
        BenchWhat::Log {
            seconds,
            throughput_s,
            repeat,
            dir,
            keep,
            json,
        } => bench_log(*seconds, *throughput_s, *repeat, dir, *keep, *json),
        BenchWhat::Sim {
            scenario,
            repeat,
            json,
        } => {
            let study = Study::load(scenario)?;
            let mut rows = Vec::new();
            for spec in &study.runs {
                let mut times = Vec::new();
                for _ in 0..(*repeat).max(1) {
                    let t0 = sbw_hil::clock::Stopwatch::start();
                    let out = runner::run(spec, &study.dir)?;
                    let dt = t0.elapsed_s();
                    core::hint::black_box(&out.records);
                    times.push(dt);
                }
                times.sort_by(f64::total_cmp);
                let best = times[0];
                let median = times[times.len() / 2];
                rows.push(serde_json::json!({
                    "run": spec.name,
                    "simulated_s": spec.duration_s,
                    "period_ms": spec.period_ms,
                    "best_wall_s": best,
                    "median_wall_s": median,
                    "speedup_best": spec.duration_s / best,
                    "speedup_median": spec.duration_s / median,
                    "us_per_tick_median": median / spec.ticks() as f64 * 1e6,
                }));
            }
            if *json {
                crate::emit(&(serde_json::to_string_pretty(&rows)? + "\n"))?;
            } else {
                let mut s = String::new();
                for r in &rows {
                    s.push_str(&format!(
                        "{}: {} s simulated at {} ms; wall best {:.4} s, median {:.4} s; {:.0}x (best) {:.0}x (median) real time; {:.2} us/tick\n",
                        r["run"].as_str().unwrap_or("?"),
                        r["simulated_s"],
                        r["period_ms"],
                        r["best_wall_s"].as_f64().unwrap_or(0.0),
                        r["median_wall_s"].as_f64().unwrap_or(0.0),
                        r["speedup_best"].as_f64().unwrap_or(0.0),
                        r["speedup_median"].as_f64().unwrap_or(0.0),
                        r["us_per_tick_median"].as_f64().unwrap_or(0.0),
                    ));
                }
                crate::emit(&s)?;
            }
            Ok(())
        }
    }
}

/// The size of the files a log report names, bytes.
fn log_bytes(r: &sbw_hil::log::LogReport) -> u64 {
    r.files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum()
}

/// `sbw bench log`.
fn bench_log(
    seconds: f64,
    throughput_s: f64,
    repeat: usize,
    dir: &std::path::Path,
    keep: bool,
    json: bool,
) -> Result<()> {
    use sbw_hil::clock::Stopwatch;
    for (name, v) in [("seconds", seconds), ("throughput-s", throughput_s)] {
        crate::model_cmd::flag_range(name, v, 1.0, 86_400.0, " s")?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    let mut cfg = measuring_config();
    cfg.telemetry.prefix = format!("sbw/bench-log-{}", std::process::id());
    // writer throughput: the same simulated-clock run with and without
    // the log (telemetry off in both): the difference is the writer's
    // encoding, compression and writes
    let mut sim = cfg.clone();
    sim.telemetry.enabled = false;
    let (mut best_off, mut best_on) = (f64::MAX, f64::MAX);
    let mut logged = None;
    for i in 0..repeat.max(1) {
        sim.log.enabled = false;
        let t = Stopwatch::start();
        let off = sbw_hil::daemon::run_simulated(&sim, throughput_s, None)?;
        best_off = best_off.min(t.elapsed_s());
        core::hint::black_box(&off);
        sim.log.enabled = true;
        sim.log.path = dir
            .join(format!("throughput-{i}.mcap"))
            .display()
            .to_string();
        let t = Stopwatch::start();
        let on = sbw_hil::daemon::run_simulated(&sim, throughput_s, None)?;
        best_on = best_on.min(t.elapsed_s());
        let l = on.log.clone().unwrap_or_default();
        if let Some(e) = &l.error {
            anyhow::bail!("the throughput log failed: {e}");
        }
        logged = Some((on.counters.ticks, l));
    }
    let (ticks, l) = logged.unwrap_or_default();
    let bytes = log_bytes(&l);
    let writer_s = (best_on - best_off).max(1e-9);
    let rate_records = 1e3 / cfg.period_ms;
    let loop_s = ticks as f64 / rate_records;
    let throughput = serde_json::json!({
        "loop_s": loop_s, "records": l.records, "messages": l.messages, "bytes": bytes,
        "best_wall_without_log_s": best_off, "best_wall_with_log_s": best_on,
        "writer_s": writer_s,
        "writer_us_per_record": writer_s / l.records.max(1) as f64 * 1e6,
        "writer_records_per_s": l.records as f64 / writer_s,
        "writer_messages_per_s": l.messages as f64 / writer_s,
        "writer_mb_per_s": bytes as f64 / 1e6 / writer_s,
        "daemon_records_per_s": rate_records,
        "daemon_messages_per_s": l.messages as f64 / loop_s,
        "daemon_mb_per_s": bytes as f64 / 1e6 / loop_s,
        "headroom": (l.records as f64 / writer_s) / rate_records,
    });
    // the real-clock run: the log queue's high-water mark and drops
    let mut live = cfg.clone();
    live.log.enabled = true;
    live.log.path = dir.join("live.mcap").display().to_string();
    let r = run_real_clock(&live, seconds, None)?;
    let lr = r.log.clone().unwrap_or_default();
    let live_bytes = log_bytes(&lr);
    let live_doc = serde_json::json!({
        "seconds": seconds, "realtime": r.realtime, "ticks": r.counters.ticks,
        "overruns": r.counters.overruns, "skipped": r.counters.skipped,
        "queue_capacity": sbw_hil::engine::TELEMETRY_CAPACITY,
        "queue_high_water": r.telemetry_high_water,
        "log_dropped": r.counters.telemetry_dropped,
        "records": lr.records, "messages": lr.messages, "bytes": live_bytes,
        "mb_per_hour": live_bytes as f64 / 1e6 / seconds * 3600.0,
        "error": lr.error,
        "telemetry_error": r.telemetry.error,
    });
    if !keep {
        let _ = std::fs::remove_dir_all(dir);
    }
    let doc = serde_json::json!({"throughput": throughput, "live": live_doc});
    if json {
        return crate::emit(&(serde_json::to_string_pretty(&doc)? + "\n"));
    }
    let t = &doc["throughput"];
    let v = &doc["live"];
    let f = |x: &serde_json::Value| x.as_f64().unwrap_or(f64::NAN);
    crate::emit(&format!(
        "writer ({:.0} s of loop time on the simulated clock, best of {}): {:.2} s with the log, {:.2} s without: \
         {:.1} us per record, {:.0} records/s, {:.0} messages/s, {:.1} MB/s; \
         the daemon at 1 kHz makes {:.0} records/s, {:.0} messages/s, {:.3} MB/s: {:.0}x headroom\n\
         real clock ({:.0} s, SCHED_FIFO: {}): {} ticks, {} overruns; record queue high-water {} of {}, {} dropped; \
         {} records, {} messages, {:.1} MB: {:.0} MB per hour; error: {}\n",
        f(&t["loop_s"]), repeat.max(1), f(&t["best_wall_with_log_s"]), f(&t["best_wall_without_log_s"]),
        f(&t["writer_us_per_record"]), f(&t["writer_records_per_s"]), f(&t["writer_messages_per_s"]),
        f(&t["writer_mb_per_s"]), f(&t["daemon_records_per_s"]), f(&t["daemon_messages_per_s"]),
        f(&t["daemon_mb_per_s"]), f(&t["headroom"]),
        seconds, r.realtime, r.counters.ticks, r.counters.overruns, r.telemetry_high_water,
        sbw_hil::engine::TELEMETRY_CAPACITY, r.counters.telemetry_dropped,
        lr.records, lr.messages, live_bytes as f64 / 1e6, f(&v["mb_per_hour"]),
        lr.error.as_deref().unwrap_or("none"),
    ))
}

/// `sbw bench can`.
fn bench_can(config: &std::path::Path, ticks: u64) -> Result<()> {
    use sbw_hil::backend::{Command, CommandKind, Drive};
    use sbw_hil::clock::{Clock, RealClock, Stopwatch};
    let cfg = sbw_hil::config::DaemonConfig::load(config)?;
    let Some(can) = &cfg.steering_wheel.can else {
        return Err(crate::coded(
            crate::exit::BAD_INPUT,
            format!("{}: steering_wheel.can: missing", config.display()),
        ));
    };
    let mut d = sbw_hil::daemon::can_drive(can, "can steering wheel")?;
    let period = (cfg.period_ms * 1e6).round() as u64;
    let status = sbw_hil::rt::setup_current_thread(&cfg.rt);
    let h = sbw_hil::histogram::Histogram::default();
    let (hr, hw) = (
        sbw_hil::histogram::Histogram::default(),
        sbw_hil::histogram::Histogram::default(),
    );
    let mut clock = RealClock;
    d.request_enable(CommandKind::Torque)
        .map_err(|e| anyhow::anyhow!("enable: {e}"))?;
    let start = clock.now() + period;
    for k in 0..ticks {
        clock.sleep_until(start + k * period);
        let now = clock.now();
        let sw = Stopwatch::start();
        let r = d.read(now);
        let t_read = sw.elapsed_s();
        let w = d.write(now, Command::Torque(0.0));
        let t_all = sw.elapsed_s();
        if r.is_err() || w.is_err() {
            return Err(anyhow::anyhow!("the drive was lost at tick {k}"));
        }
        hr.record((t_read * 1e9) as u64);
        hw.record(((t_all - t_read) * 1e9) as u64);
        h.record((t_all * 1e9) as u64);
    }
    // the drive's own watchdog removes the torque if this is lost: say so
    if let Err(e) = d.disable() {
        eprintln!(
            "sbw bench can: warning: disabling the drive failed ({e}): its watchdog must idle it"
        );
    }
    let c = d.counters();
    let line = |name: &str, s: sbw_hil::histogram::Summary| {
        format!(
            "{name:<14} p50 {:.1} us, p99 {:.1} us, max {:.1} us, mean {:.2} us\n",
            s.p50_us, s.p99_us, s.max_us, s.mean_us
        )
    };
    crate::emit(&format!(
        "sbw bench can: {ticks} ticks at {} ms on {} node {} (real-time: {}); {} frames received, {} sent\n{}{}{}",
        cfg.period_ms,
        can.interface,
        can.node_id,
        status.is_rt(),
        c.rx_frames + c.rx_ignored,
        c.tx_frames,
        line("drain (read)", hr.summary()),
        line("send (write)", hw.summary()),
        line("drain + send", h.summary()),
    ))
}
