//! `rt::reserve_heap` keeps the non-real-time threads' allocations on
//! pages that are already resident: a logger-like allocation pattern on a
//! thread started after the reserve obtains no memory from the system and
//! touches no new page, where the same pattern in a process without the
//! reserve does both (the control, run in a child process of this test so
//! that the reserve, process-wide, is not yet made there). The control
//! also asks for a reserve from a thread that has an arena of its own:
//! the block cannot stay in the main heap, and it is refused, not
//! reported as made.
//!
//! No test harness (`harness = false`): the reserve must be made before
//! any other thread has an arena of its own, as `sbw daemon` makes it
//! before its threads start; libtest's threads would have.

use std::process::Command;

/// Heap reserved, bytes: well above what [`churn`] holds at its peak.
const RESERVE: usize = 64 << 20;

/// A log file's worth of allocations, as the MCAP writer makes them: a
/// buffer grown by doubling to 4 MiB, 20,000 small index entries of
/// 200 bytes, all written, held together, then freed. Returns the heap
/// obtained from the system (`mallinfo2`'s arenas and mapped blocks) at
/// the peak, while all of it is held.
fn churn() -> usize {
    let mut buf: Vec<u8> = Vec::new();
    for i in 0..(4usize << 20) {
        buf.push(i as u8);
    }
    let entries: Vec<Box<[u8; 200]>> = (0..20_000).map(|i| Box::new([i as u8; 200])).collect();
    let peak = sbw_hil::rt::heap_usage().expect("glibc").0;
    core::hint::black_box((&buf, &entries));
    peak
}

/// The calling thread's minor page faults so far.
fn thread_faults() -> u64 {
    // SAFETY: rusage is plain data; getrusage fills it for this thread.
    let mut ru: libc::rusage = unsafe { core::mem::zeroed() };
    // SAFETY: a valid pointer.
    assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut ru) }, 0);
    ru.ru_minflt as u64
}

/// On a new thread: a small churn first (its code paths and stack pages
/// touched once), then the measured one. Returns the heap obtained before
/// it, at its peak, and the thread's minor faults during it.
fn measured_churn() -> (usize, usize, u64) {
    std::thread::spawn(|| {
        let mut small: Vec<u8> = Vec::new();
        for i in 0..4096 {
            small.push(i as u8);
        }
        let b: Vec<Box<[u8; 200]>> = (0..64).map(|i| Box::new([i as u8; 200])).collect();
        drop((small, b));
        let before = sbw_hil::rt::heap_usage().expect("glibc").0;
        let f0 = thread_faults();
        let peak = churn();
        (before, peak, thread_faults() - f0)
    })
    .join()
    .expect("the churn thread")
}

fn main() {
    if std::env::args().any(|a| a == "--control") {
        // no transparent huge pages here, so that each new page of the
        // churn is one fault whatever the system's THP setting
        // SAFETY: prctl with constant arguments.
        let rc = unsafe { libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0) };
        assert_eq!(rc, 0, "PR_SET_THP_DISABLE");
        let (before, peak, faults) = measured_churn();
        println!("{} {faults}", peak.saturating_sub(before));
        // then a reserve asked for from a thread with an arena of its own
        // (the churn thread's, free again): the block cannot stay in the
        // main heap, and the reserve says so instead of reporting success
        let answer = std::thread::spawn(|| {
            core::hint::black_box(Box::new([1u8; 64]));
            sbw_hil::rt::reserve_heap(RESERVE)
        })
        .join()
        .expect("the reserving thread");
        println!("{answer:?}");
        return;
    }
    // libtest's flags (--list, --format, a filter) are accepted and ignored
    if std::env::args().any(|a| a == "--list") {
        println!("heap_reserve: test");
        return;
    }
    let reserved = sbw_hil::rt::reserve_heap(RESERVE).expect("the reserve");
    assert_eq!(reserved, RESERVE);
    let (before, peak, faults) = measured_churn();
    let out = Command::new(std::env::current_exe().expect("this test"))
        .arg("--control")
        .output()
        .expect("the control process");
    assert!(out.status.success(), "control: {out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    let mut it = text
        .lines()
        .next()
        .expect("the control's figures")
        .split_whitespace()
        .map(|w| w.parse::<u64>().expect("a figure"));
    let answer = text.lines().nth(1).expect("the control's reserve answer");
    assert!(
        answer.starts_with("Err(") && answer.contains("did not stay in the main heap"),
        "a reserve from a thread with its own arena: {answer}"
    );
    let (c_growth, c_faults) = (it.next().expect("growth"), it.next().expect("faults"));
    println!(
        "heap_reserve: with a {} MiB reserve the churn obtained {} bytes and faulted {faults} pages; \
         without, {c_growth} bytes and {c_faults} pages",
        RESERVE >> 20,
        peak - before
    );
    // the control: the churn holds at least its payloads, a 4 MiB buffer
    // and 20,000 entries of 200 bytes, all new memory, all written
    let payload = (4u64 << 20) + 20_000 * 200;
    // SAFETY: sysconf with a constant name.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as u64;
    assert!(
        c_growth >= payload,
        "control obtained only {c_growth} bytes"
    );
    assert!(
        c_faults >= payload / page,
        "control faulted only {c_faults} pages of {page} bytes"
    );
    // with the reserve: nothing obtained, no page touched for the first time
    assert_eq!(peak, before, "the reserved heap grew during the churn");
    assert_eq!(faults, 0, "the churn touched new pages despite the reserve");
    println!("test heap_reserve ... ok");
}
