//! `daemon::run`'s statistics callback sees the run live: at every call
//! the loop thread (`sbw-rt`) and the publisher thread (`sbw-pub`) are up.
//! A call after the loop ended (the consumer thread's last pass, after the
//! loop set `done`) would see them gone or going, and `sbw bench soak`,
//! which compares its first and last samples, would count their exit as
//! a change of the run's threads and descriptors (as a loaded CI machine
//! once did: 41 -> 25 descriptors, 5 -> 4 threads). The loop thread, after
//! its last tick, takes the lock the consumer thread holds while it
//! samples, so a sample cannot overlap the run's end either; this test
//! sees the last-pass case (it failed on the last call without the fix)
//! and cannot force the overlap, a window of one sample's duration.
//!
//! The callback is asked for at every pass of the consumer thread (every
//! 1 ms: more often than it wakes), so a call in the last pass, if the
//! daemon made one, is among those recorded. One test in this binary: the
//! process's threads are the daemon's.

use std::sync::{Arc, Mutex};

/// The names of this process's threads.
fn thread_names() -> Vec<String> {
    std::fs::read_dir("/proc/self/task")
        .unwrap()
        .filter_map(Result::ok)
        .filter_map(|t| std::fs::read_to_string(t.path().join("comm")).ok())
        .map(|s| s.trim().to_string())
        .collect()
}

#[test]
fn the_statistics_callback_is_called_only_while_the_loop_and_publisher_run() {
    let mut cfg = sbw_hil::config::DaemonConfig::builtin_default();
    cfg.telemetry.enabled = true;
    cfg.telemetry.prefix = format!("sbw/test-stats-{}", std::process::id());
    // a loaded machine's late wake-ups must not fault the run
    cfg.overrun.consecutive = u32::MAX;
    cfg.overrun.max_in_window = cfg.overrun.window_ticks;
    let seen: Arc<Mutex<Vec<Vec<String>>>> = Arc::new(Mutex::new(Vec::new()));
    let s = seen.clone();
    let f: sbw_hil::daemon::StatsCallback = Box::new(move |_| {
        s.lock().unwrap().push(thread_names());
    });
    let report = sbw_hil::daemon::run(
        &cfg,
        Some(1.0),
        |_| {},
        Some((0.001, f)),
        |_| Ok(()),
        None,
        |_| {},
        None,
        None,
    )
    .unwrap();
    assert_eq!(report.telemetry.error, None, "the publisher opened");
    let seen = seen.lock().unwrap();
    // the consumer thread wakes every 20 ms: about 50 passes in 1 s, far
    // fewer on a loaded machine; a few are enough (the last pass is the
    // one that saw the threads gone)
    assert!(seen.len() >= 3, "{} calls", seen.len());
    for (i, names) in seen.iter().enumerate() {
        for t in ["sbw-rt", "sbw-pub"] {
            assert!(
                names.iter().any(|n| n == t),
                "call {i} of {}: {t} not running ({names:?})",
                seen.len()
            );
        }
    }
}
