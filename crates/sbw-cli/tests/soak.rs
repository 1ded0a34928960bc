//! `sbw bench soak`, short: the daemon on the real clock under the
//! command's own background load ends when its duration elapses, drops no
//! record, and holds no more descriptors or threads at the end than at the
//! start. The figures (overruns, latency, RSS) are printed, not asserted:
//! docs/benchmarks.md has a 10-minute run.

use sbw_tests::cli::{scratch, text};

#[test]
fn a_short_soak_under_load_ends_on_time_without_drops_or_leaks() {
    let dir = scratch("soak");
    let out = sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
        .args([
            "bench",
            "soak",
            "--seconds",
            "10",
            "--load-threads",
            "2",
            "--json",
            "--dir",
        ])
        .arg(dir.join("soak"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{}", serde_json::to_string_pretty(&r).unwrap());
    assert_eq!(r["reason"]["reason"], "duration_elapsed");
    // 10 s of 1 ms deadlines: each a tick or skipped (a late wake-up
    // skips, it never catches up), and the stop ramp's ticks after them
    let deadlines = r["ticks"].as_u64().unwrap() + r["skipped"].as_u64().unwrap();
    assert!(deadlines >= 10_000, "{deadlines} deadlines in 10 s");
    assert!(r["load_rounds"].as_u64().unwrap() > 0, "the load ran");
    assert!(
        r["samples"].as_u64().unwrap() >= 5,
        "sampled through the run"
    );
    assert_eq!(r["records_dropped"], 0);
    assert_eq!(r["events_dropped"], 0);
    assert_eq!(r["log_error"], serde_json::Value::Null);
    assert_eq!(r["log_records"], r["ticks"]);
    assert_eq!(
        r["fd_growth"], 0,
        "descriptors: {} -> {}",
        r["start"], r["end"]
    );
    assert_eq!(
        r["thread_growth"], 0,
        "threads: {} -> {}",
        r["start"], r["end"]
    );
    // the command removes its directory
    assert!(!dir.join("soak").exists());
}
