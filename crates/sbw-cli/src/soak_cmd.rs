//! `sbw bench soak`: the daemon on the real clock for a long time, with
//! telemetry, live tuning and the MCAP log on, under a background load it
//! generates (CPU, memory churn and file writes in processes of normal
//! priority, so that what is measured is the daemon's own); reports
//! overruns, skipped ticks, the record queue's high-water mark, drops, and
//! the process's RSS, open file descriptors, threads, heap (`mallinfo2`)
//! and minor page faults at the start and at the end of the run. Figures,
//! not assertions (docs/benchmarks.md).

use anyhow::{Context, Result};
use core::sync::atomic::{AtomicBool, Ordering};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Arguments of `sbw bench soak`.
#[derive(Debug, clap::Args)]
pub(crate) struct SoakArgs {
    /// Seconds to run (1-604800).
    #[arg(long, default_value_t = 600.0)]
    seconds: f64,
    /// Background load processes (0-64; default: one per CPU).
    #[arg(long)]
    load_threads: Option<usize>,
    /// How often to sample RSS, descriptors, threads, the heap and page
    /// faults, s (0.1-3600; at most 1,000,000 samples in a run).
    #[arg(long, default_value_t = 1.0)]
    sample_every: f64,
    /// Log rotation period, s (1-3600).
    #[arg(long, default_value_t = 60.0)]
    rotate_s: f64,
    /// The daemon's heap reserve, MiB (0-1024; `rt.heap_reserve_mib`, 0:
    /// glibc's defaults).
    #[arg(long, default_value_t = 64)]
    heap_reserve_mib: u32,
    /// Directory in which a fresh `sbw-soak-<pid>` directory holds the
    /// logs and the load's files (that one removed afterwards, nothing
    /// else).
    #[arg(long, default_value = "target/bench-soak")]
    dir: PathBuf,
    /// JSON output.
    #[arg(long)]
    json: bool,
    /// Internal: be one load process writing to this file, until stdin
    /// closes (the soak starts these; the load runs in processes of its
    /// own so that the daemon's RSS and descriptors are the daemon's).
    #[arg(long, hide = true)]
    load_worker: Option<PathBuf>,
}

/// One sample of the process's resources.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
struct Resources {
    /// Seconds since the soak started.
    t_s: f64,
    /// Resident set, KiB (`VmRSS`).
    rss_kib: u64,
    /// Open file descriptors (`/proc/self/fd`).
    fds: u64,
    /// Threads (`Threads`).
    threads: u64,
    /// Minor page faults of the whole process so far (`getrusage`): pages
    /// touched for the first time, among them every page the heap grows by.
    minor_faults: u64,
    /// Heap obtained from the system, KiB (glibc's `mallinfo2`: arenas
    /// and separately mapped blocks; 0 without glibc).
    heap_kib: u64,
    /// Of it, allocated, KiB.
    heap_used_kib: u64,
}

fn status_field(status: &str, key: &str) -> u64 {
    status
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// The process's resources now (the load runs in processes of its own).
fn resources(t_s: f64) -> Resources {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let fds = std::fs::read_dir("/proc/self/fd").map_or(0, |d| d.count() as u64);
    let minor_faults = sbw_hil::rt::minor_page_faults().unwrap_or(0);
    let (heap, used) = sbw_hil::rt::heap_usage().unwrap_or((0, 0));
    Resources {
        minor_faults,
        heap_kib: (heap / 1024) as u64,
        heap_used_kib: (used / 1024) as u64,
        t_s,
        rss_kib: status_field(&status, "VmRSS:"),
        // (read_dir's own descriptor is counted in every sample alike)
        fds,
        threads: status_field(&status, "Threads:"),
    }
}

/// One load process's work: CPU, 4 MiB of memory filled and freed, and
/// every 16th round 1 MiB written to its own file (truncated each time),
/// until `stop`. Returns the rounds done.
fn load(stop: &AtomicBool, file: &Path) -> u64 {
    let mut rounds = 0u64;
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    while !stop.load(Ordering::Relaxed) {
        for _ in 0..200_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
        }
        // 4 MiB touched in a 48 MiB allocation: above glibc's largest
        // dynamic mmap threshold (32 MiB), so it is mapped and unmapped
        // each round and the load's churn never stays in the RSS that the
        // soak measures
        let mut v: Vec<u8> = Vec::with_capacity(48 << 20);
        v.resize(4 << 20, (x & 0xff) as u8);
        core::hint::black_box(&v);
        if rounds.is_multiple_of(16) {
            // a failed write only makes the load lighter
            let _ = std::fs::write(file, &v[..1 << 20]);
        }
        rounds += 1;
    }
    core::hint::black_box(x);
    rounds
}

/// A load process: [`load`] until its stdin closes (the soak holds the
/// other end; it closes when the soak ends or dies), then its rounds on
/// stdout.
fn load_worker(file: &Path) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    std::thread::spawn(move || {
        use std::io::Read;
        let mut buf = [0u8; 64];
        // end of file or an error: either way, stop
        while matches!(std::io::stdin().read(&mut buf), Ok(n) if n > 0) {}
        s.store(true, Ordering::Relaxed);
    });
    let rounds = load(&stop, file);
    crate::emit(&format!("{rounds}\n"))
}

pub(crate) fn run(a: &SoakArgs) -> Result<()> {
    if let Some(file) = &a.load_worker {
        return load_worker(file);
    }
    let check = |name: &str, v: f64, lo: f64, hi: f64| {
        if !(v.is_finite() && v >= lo && v <= hi) {
            anyhow::bail!(
                "{name}: value {v} is out of range: expected a finite value in [{lo}, {hi}]"
            );
        }
        Ok(())
    };
    check("--seconds", a.seconds, 1.0, 604_800.0)?;
    check("--sample-every", a.sample_every, 0.1, 3600.0)?;
    check("--rotate-s", a.rotate_s, 1.0, 3600.0)?;
    check("--heap-reserve-mib", a.heap_reserve_mib as f64, 0.0, 1024.0)?;
    let expected = (a.seconds / a.sample_every).ceil() as usize + 2;
    if expected > 1_000_002 {
        anyhow::bail!(
            "--seconds {} / --sample-every {}: {expected} samples; at most 1000000 (sample less often)",
            a.seconds,
            a.sample_every
        );
    }
    let cpus = std::thread::available_parallelism().map_or(1, usize::from);
    let threads = a.load_threads.unwrap_or(cpus);
    check("--load-threads", threads as f64, 0.0, 64.0)?;
    // a fresh directory of its own inside --dir, the only one removed
    let work = a.dir.join(format!("sbw-soak-{}", std::process::id()));
    let load_dir = work.join("load");
    std::fs::create_dir_all(&load_dir).with_context(|| format!("create {}", load_dir.display()))?;
    let mut cfg = crate::bench_cmd::measuring_config();
    cfg.telemetry.prefix = format!("sbw/bench-soak-{}", std::process::id());
    cfg.log.enabled = true;
    cfg.log.path = work.join("logs").display().to_string();
    // a new file every minute by default: rotation is part of what runs
    // for long
    cfg.log.rotate_s = a.rotate_s;
    cfg.rt.heap_reserve_mib = a.heap_reserve_mib;
    let exe = std::env::current_exe().context("the sbw executable")?;
    let mut workers = Vec::new();
    for i in 0..threads {
        workers.push(
            std::process::Command::new(&exe)
                .args(["bench", "soak", "--load-worker"])
                .arg(load_dir.join(format!("{i}.bin")))
                .stdin(std::process::Stdio::piped())
                .stdout(std::process::Stdio::piped())
                .spawn()
                .context("start a load process")?,
        );
    }
    let watch = sbw_hil::clock::Stopwatch::start();
    // sized for the whole run up front (before the daemon's heap reserve),
    // so that the soak's own record of its samples does not grow the heap
    // it measures
    let samples: Arc<Mutex<Vec<Resources>>> = Arc::new(Mutex::new(Vec::with_capacity(expected)));
    let s = samples.clone();
    let on_stats: sbw_hil::daemon::StatsCallback = Box::new(move |_| {
        let r = resources(watch.elapsed_s());
        if let Ok(mut v) = s.lock() {
            // never beyond the capacity reserved (a late sample is dropped)
            if v.len() < v.capacity() {
                v.push(r);
            }
        }
    });
    let before = resources(0.0);
    let report =
        crate::bench_cmd::run_real_clock(&cfg, a.seconds, Some((a.sample_every, on_stats)));
    let mut rounds = 0u64;
    for mut w in workers {
        // closing its stdin stops it; it prints its rounds
        drop(w.stdin.take());
        let out = w.wait_with_output().context("wait for a load process")?;
        rounds += String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse::<u64>()
            .unwrap_or(0);
    }
    let after = resources(watch.elapsed_s());
    let r = report?;
    let samples = samples.lock().map(|v| v.clone()).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&work);
    // start: the first sample inside the run (the loop up, the queues and
    // the log open); end: the last one
    let first = samples.first().copied().unwrap_or_default();
    let last = samples.last().copied().unwrap_or_default();
    let max_rss = samples.iter().map(|x| x.rss_kib).max().unwrap_or(0);
    let log = r.log.clone().unwrap_or_default();
    // the reason as the JSON report names it (`duration_elapsed`)
    let reason = serde_json::to_value(r.reason).unwrap_or_default();
    let reason_name = reason["reason"].as_str().unwrap_or("-").to_string();
    let doc = serde_json::json!({
        "seconds": a.seconds,
        "load_threads": threads,
        "load_rounds": rounds,
        "realtime": r.realtime,
        "rt_problems": r.rt_problems,
        "reason": reason,
        "ticks": r.counters.ticks,
        "overruns": r.counters.overruns,
        "skipped": r.counters.skipped,
        "wake_latency_p99_us": r.stats.wake_latency.p99_us,
        "wake_latency_max_us": r.stats.wake_latency.max_us,
        "compute_p99_us": r.stats.compute.p99_us,
        "compute_max_us": r.stats.compute.max_us,
        "record_queue_capacity": sbw_hil::engine::TELEMETRY_CAPACITY,
        "record_queue_high_water": r.telemetry_high_water,
        "records_dropped": r.counters.telemetry_dropped,
        "publish_dropped": r.counters.publish_dropped,
        "events_dropped": r.counters.events_dropped,
        "log_files": log.files.len(),
        "log_records": log.records,
        "log_error": log.error,
        "telemetry_error": r.telemetry.error,
        "before_run": before,
        "start": first,
        "end": last,
        "after_run": after,
        "rss_growth_kib": last.rss_kib as i64 - first.rss_kib as i64,
        "rss_max_kib": max_rss,
        "fd_growth": last.fds as i64 - first.fds as i64,
        "thread_growth": last.threads as i64 - first.threads as i64,
        "memory_locked": r.memory_locked,
        "heap_reserved_kib": r.heap_reserved / 1024,
        "heap_used_max_kib": samples.iter().map(|x| x.heap_used_kib).max().unwrap_or(0),
        "heap_growth_kib": last.heap_kib as i64 - first.heap_kib as i64,
        "minor_faults_during_run": last.minor_faults as i64 - first.minor_faults as i64,
        "samples": samples.len(),
        // RSS at the start, at each quarter of the run and at the end
        "rss_kib_quartiles": (0..=4)
            .map(|q| samples.get((samples.len().saturating_sub(1)) * q / 4).map_or(0, |x| x.rss_kib))
            .collect::<Vec<_>>(),
    });
    if a.json {
        return crate::emit(&(serde_json::to_string_pretty(&doc)? + "\n"));
    }
    crate::emit(&format!(
        "soak: {:.0} s on the real clock (SCHED_FIFO: {}), {} load threads ({} rounds); stopped: {}\n\
         loop: {} ticks, {} overruns, {} skipped; wake-up p99/max {:.0}/{:.0} us, compute p99/max {:.1}/{:.1} us\n\
         queues: records high-water {} of {}, dropped {}; publish dropped {}; events dropped {}\n\
         log: {} files, {} records, error: {}\n\
         resources (start -> end of the run, {} samples): RSS {} -> {} KiB ({:+} KiB, max {}), \
         descriptors {} -> {} ({:+}), threads {} -> {} ({:+})\n\
         heap: reserved {} KiB, obtained {} -> {} KiB, allocated at most {} KiB; minor page faults during the run {}\n",
        a.seconds,
        r.realtime,
        threads,
        rounds,
        reason_name,
        r.counters.ticks,
        r.counters.overruns,
        r.counters.skipped,
        r.stats.wake_latency.p99_us,
        r.stats.wake_latency.max_us,
        r.stats.compute.p99_us,
        r.stats.compute.max_us,
        r.telemetry_high_water,
        sbw_hil::engine::TELEMETRY_CAPACITY,
        r.counters.telemetry_dropped,
        r.counters.publish_dropped,
        r.counters.events_dropped,
        log.files.len(),
        log.records,
        log.error.as_deref().unwrap_or("none"),
        samples.len(),
        first.rss_kib,
        last.rss_kib,
        last.rss_kib as i64 - first.rss_kib as i64,
        max_rss,
        first.fds,
        last.fds,
        last.fds as i64 - first.fds as i64,
        first.threads,
        last.threads,
        last.threads as i64 - first.threads as i64,
        r.heap_reserved / 1024,
        first.heap_kib,
        last.heap_kib,
        samples.iter().map(|x| x.heap_used_kib).max().unwrap_or(0),
        last.minor_faults as i64 - first.minor_faults as i64,
    ))
}
