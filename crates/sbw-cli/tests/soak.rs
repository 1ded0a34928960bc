//! `sbw bench soak`, short: the daemon on the real clock under the
//! command's own background load (two processes) ends when its duration
//! elapses, drops no record, holds no more descriptors or threads at the
//! end than at the start, grows neither its heap nor (with memory locked)
//! its RSS, and removes only the directory it made; without the heap
//! reserve the same soak grows its heap. The timing figures (overruns,
//! latency) and the page faults are printed, not asserted:
//! docs/benchmarks.md has a 10-minute run.

use sbw_tests::cli::{scratch, text};

/// `sbw bench soak` for 10 s in `dir` with the log rotated every second
/// and `extra` arguments: its JSON report (printed), after exit code 0.
fn soak_10s(dir: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let out = sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
        .args([
            "bench",
            "soak",
            "--seconds",
            "10",
            "--rotate-s",
            "1",
            "--json",
        ])
        .args(extra)
        .arg("--dir")
        .arg(dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{}", serde_json::to_string_pretty(&r).unwrap());
    r
}

#[test]
fn a_short_soak_under_load_ends_on_time_without_drops_or_leaks_and_removes_only_its_own_files() {
    let dir = scratch("soak");
    // a file of the user's in --dir: the soak removes only its own
    std::fs::write(dir.join("keep.txt"), "mine").unwrap();
    let r = soak_10s(&dir, &["--load-threads", "2"]);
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
    let (start, end) = (&r["start"], &r["end"]);
    assert_eq!(r["fd_growth"], 0, "descriptors: {start} -> {end}");
    assert_eq!(r["thread_growth"], 0, "threads: {start} -> {end}");
    // the heap reserve (`rt.heap_reserve_mib`, 64 MiB by default) holds
    // every allocation of the run, ten log rotations' worth included: the
    // heap obtained from the system does not move, and with memory locked
    // (every mapping populated) RSS cannot rise; the page faults are
    // printed, not asserted (compaction may migrate a locked page, and a
    // touch during the move counts as one)
    assert_eq!(r["heap_reserved_kib"], 64 * 1024);
    assert_eq!(r["heap_growth_kib"], 0, "heap: {start} -> {end}");
    if r["memory_locked"] == true {
        // (RSS may fall, a mapping released: never rise)
        assert!(
            r["rss_growth_kib"].as_i64().unwrap() <= 0,
            "RSS: {start} -> {end}"
        );
    } else {
        eprintln!(
            "WARNING: memory not locked here (rt_problems: {}): the soak's RSS growth is printed \
             above, NOT CHECKED",
            r["rt_problems"]
        );
    }
    // the command removes its own directory and nothing else
    let left: Vec<_> = std::fs::read_dir(&*dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, vec![std::ffi::OsString::from("keep.txt")]);
    assert_eq!(
        std::fs::read_to_string(dir.join("keep.txt")).unwrap(),
        "mine"
    );
    // no load process is left (one is `sbw bench soak --load-worker FILE`
    // with FILE under --dir)
    let marker = dir.display().to_string();
    for p in std::fs::read_dir("/proc").unwrap().filter_map(Result::ok) {
        let cmd = std::fs::read(p.path().join("cmdline")).unwrap_or_default();
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        assert!(
            !(cmd.contains("--load-worker") && cmd.contains(&marker)),
            "left running: {cmd}"
        );
    }
}

/// The control of the soak above: the same 10 s, the log rotated every
/// second, without the heap reserve (glibc's defaults): the heap grows, as
/// it did in every soak before the reserve (the logger's arena taking the
/// blocks the dynamic mmap threshold stops mapping on their own, and its
/// chunk index). Shows that the soak's heap check can fail.
#[test]
fn without_the_heap_reserve_the_same_soak_grows_its_heap() {
    let dir = scratch("soak-noreserve");
    let r = soak_10s(&dir, &["--load-threads", "0", "--heap-reserve-mib", "0"]);
    assert_eq!(r["heap_reserved_kib"], 0);
    assert!(
        r["log_files"].as_u64().unwrap() >= 5,
        "rotated: {}",
        r["log_files"]
    );
    assert!(
        r["heap_growth_kib"].as_i64().unwrap() > 0,
        "heap: {} -> {}",
        r["start"],
        r["end"]
    );
}

/// A soak stopped by hand (SIGINT, as Ctrl-C sends) ends early with the
/// daemon's ramp, still reports, and still removes its own directory.
#[test]
fn a_soak_stopped_by_sigint_reports_and_cleans_up() {
    let dir = scratch("soak-int");
    let child = sbw_tests::cli::sbw(env!("CARGO_BIN_EXE_sbw"))
        .args(["bench", "soak", "--seconds", "120", "--load-threads", "1"])
        .arg("--json")
        .arg("--dir")
        .arg(&*dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let work = dir.join(format!("sbw-soak-{}", child.id()));
    // running: its work directory exists (made before the loop starts)
    let t0 = sbw_hil::clock::Stopwatch::start();
    while !work.join("logs").exists() {
        assert!(t0.elapsed_s() < 60.0, "the soak never started");
        sbw_hil::clock::idle_ms(50);
    }
    sbw_hil::clock::idle_ms(2000);
    let ok = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok);
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["reason"]["reason"], "stop_requested", "{r}");
    assert!(r["ticks"].as_u64().unwrap() < 120_000, "it stopped early");
    assert!(!work.exists(), "{} left behind", work.display());
}
