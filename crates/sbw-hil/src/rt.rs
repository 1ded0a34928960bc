//! Real-time set-up of the loop thread: SCHED_FIFO, memory locking, stack
//! prefault, CPU pinning, `/dev/cpu_dma_latency`. Each step reports what it
//! achieved; without privileges the daemon says so and runs at normal
//! priority (or refuses, with `require_rt`).

use crate::config::RtConfig;
use std::io::Write;

/// What the set-up achieved.
#[derive(Debug, Default)]
pub struct RtStatus {
    /// SCHED_FIFO at the configured priority.
    pub fifo: bool,
    /// All memory locked.
    pub locked: bool,
    /// Pinned to the configured CPU.
    pub pinned: bool,
    /// `/dev/cpu_dma_latency` held at 0 (the file stays open while held).
    pub dma_latency: Option<std::fs::File>,
    /// What failed, in words.
    pub problems: Vec<String>,
}

impl RtStatus {
    /// Whether real-time scheduling is in force.
    pub fn is_rt(&self) -> bool {
        self.fifo
    }
}

/// Touches `bytes` of stack so its pages are resident before the loop.
#[inline(never)]
fn prefault_stack(bytes: usize) {
    let mut buf = [0u8; 256 * 1024];
    let n = bytes.min(buf.len());
    for i in (0..n).step_by(4096) {
        // SAFETY: in bounds; volatile so the compiler keeps the touch.
        unsafe { core::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
    }
    core::hint::black_box(&buf);
}

/// Applies the configuration to the *calling* thread (call it from the loop
/// thread before the first tick).
pub fn setup_current_thread(cfg: &RtConfig) -> RtStatus {
    let mut st = RtStatus::default();
    if cfg.lock_memory {
        // SAFETY: plain syscall with constant flags.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            st.locked = true;
            prefault_stack(256 * 1024);
        } else {
            st.problems.push(format!(
                "mlockall failed ({}): memory may page out",
                std::io::Error::last_os_error()
            ));
        }
    }
    if cfg.cpu >= 0 {
        match pin_current_thread(cfg.cpu as usize) {
            Ok(()) => st.pinned = true,
            Err(e) => st.problems.push(e),
        }
    }
    let param = libc::sched_param {
        sched_priority: cfg.priority,
    };
    // SAFETY: valid param; 0 is the calling thread.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        st.fifo = true;
    } else {
        st.problems.push(format!(
            "SCHED_FIFO priority {} refused ({}): running at normal priority",
            cfg.priority,
            std::io::Error::last_os_error()
        ));
    }
    if cfg.dma_latency {
        match std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/cpu_dma_latency")
        {
            Ok(mut f) => {
                if f.write_all(&0i32.to_ne_bytes()).is_ok() {
                    st.dma_latency = Some(f);
                } else {
                    st.problems
                        .push("writing /dev/cpu_dma_latency failed".to_string());
                }
            }
            Err(e) => st
                .problems
                .push(format!("/dev/cpu_dma_latency not held ({e})")),
        }
    }
    st
}

/// The process's heap reservation, made once (`reserve_heap`).
static HEAP_RESERVE: std::sync::OnceLock<Result<usize, String>> = std::sync::OnceLock::new();

/// Reserves `bytes` of heap for the process's non-real-time threads, the
/// recipe of the Linux real-time wiki ("Dynamic memory allocation"): with
/// glibc, one arena (`M_ARENA_MAX` 1), no separate mapping of large blocks
/// (`M_MMAP_MAX` 0) and no trimming (`M_TRIM_THRESHOLD` off), then one block
/// of `bytes` allocated, every page of it written, and freed: the main heap
/// keeps it, resident (and locked once `mlockall` runs). Later allocations
/// (the MCAP writer's buffers and chunk index, the publisher's, the status
/// output's) come from pages already touched, so a run whose working set
/// fits causes no page faults and no RSS growth, and the allocator's
/// dynamic mmap threshold cannot move a buffer between a mapping and the
/// heap at a log rotation.
///
/// Call it from the main thread before any other thread has allocated (the
/// daemon calls it first thing in [`crate::daemon::run`]): `M_ARENA_MAX`
/// only limits arenas made from then on, so a thread that already has an
/// arena of its own keeps it, and a block requested from such a thread
/// would not land in the main heap. The result is checked: the main heap
/// must have grown by `bytes` and no block may have been mapped on its own,
/// or it is an error. Process-wide and done once: the first call's size
/// holds, later calls return its result. Returns the bytes reserved, or why
/// not (not glibc, an option refused, no memory, the block not in the main
/// heap). The loop itself allocates and frees nothing (`tests/no_alloc.rs`),
/// so it never takes the one arena's lock while it runs (its thread's
/// set-up before the loop and its report after it do allocate).
pub fn reserve_heap(bytes: usize) -> Result<usize, String> {
    HEAP_RESERVE
        .get_or_init(|| reserve_heap_once(bytes))
        .clone()
}

#[cfg(target_env = "gnu")]
fn reserve_heap_once(bytes: usize) -> Result<usize, String> {
    for (name, option, value) in [
        ("M_ARENA_MAX", libc::M_ARENA_MAX, 1),
        ("M_MMAP_MAX", libc::M_MMAP_MAX, 0),
        ("M_TRIM_THRESHOLD", libc::M_TRIM_THRESHOLD, -1),
    ] {
        // SAFETY: mallopt takes any option and value; 1 is success.
        if unsafe { libc::mallopt(option, value) } != 1 {
            return Err(format!("mallopt({name}, {value}) refused"));
        }
    }
    // SAFETY: mallinfo2 reads the allocator's counters; no preconditions.
    let before = unsafe { libc::mallinfo2() };
    // SAFETY: malloc of a plain size; checked for null below.
    let p = unsafe { libc::malloc(bytes) } as *mut u8;
    if p.is_null() {
        return Err(format!("no memory for a {} MiB heap reserve", bytes >> 20));
    }
    for i in (0..bytes).step_by(4096) {
        // SAFETY: in bounds of the block; volatile so the touch is kept.
        unsafe { core::ptr::write_volatile(p.add(i), 0) };
    }
    // SAFETY: mallinfo2 as above.
    let held = unsafe { libc::mallinfo2() };
    // SAFETY: the block from malloc above, freed once.
    unsafe { libc::free(p as *mut libc::c_void) };
    // SAFETY: mallinfo2 as above.
    let after = unsafe { libc::mallinfo2() };
    // in the heap (not mapped on its own), and kept there after the free
    if held.hblkhd != before.hblkhd || after.arena < before.arena + bytes {
        return Err(format!(
            "the {} MiB block did not stay in the main heap (heap {} -> {} bytes, mapped blocks {} -> {}): \
             reserve from the main thread before other threads allocate",
            bytes >> 20,
            before.arena,
            after.arena,
            before.hblkhd,
            held.hblkhd
        ));
    }
    Ok(bytes)
}

#[cfg(not(target_env = "gnu"))]
fn reserve_heap_once(_bytes: usize) -> Result<usize, String> {
    Err("a heap reserve needs glibc's allocator".to_string())
}

/// The heap as glibc's `mallinfo2` reports it: bytes obtained from the
/// system (`arena`, the main heap and any other arena, with [`reserve_heap`]
/// the reserve in it, plus `hblkhd`, the blocks mapped on their own) and
/// bytes allocated (`uordblks` plus the same mapped blocks). `None` without
/// glibc.
pub fn heap_usage() -> Option<(usize, usize)> {
    #[cfg(target_env = "gnu")]
    {
        // SAFETY: mallinfo2 reads the allocator's counters; no preconditions.
        let m = unsafe { libc::mallinfo2() };
        Some((m.arena + m.hblkhd, m.uordblks + m.hblkhd))
    }
    #[cfg(not(target_env = "gnu"))]
    {
        None
    }
}

/// The process's minor page faults so far, all threads (`getrusage`):
/// pages touched for the first time, each page a heap growth maps among
/// them.
pub fn minor_page_faults() -> Option<u64> {
    // SAFETY: rusage is plain data; all zeroes is a valid value.
    let mut ru: libc::rusage = unsafe { core::mem::zeroed() };
    // SAFETY: a valid pointer to it, for getrusage to fill.
    (unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } == 0).then_some(ru.ru_minflt as u64)
}

/// Pins the calling thread to `cpu` (below 1024), or says why not.
pub fn pin_current_thread(cpu: usize) -> Result<(), String> {
    if cpu >= 1024 {
        return Err(format!("pinning to CPU {cpu} failed (at most CPU 1023)"));
    }
    // SAFETY: cpu_set_t is plain data; zeroed is the empty set.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    // SAFETY: cpu < 1024, checked above, within the set's size.
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: valid set pointer and size; 0 is the calling thread.
    let rc = unsafe { libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        Ok(())
    } else {
        Err(format!(
            "pinning to CPU {cpu} failed ({})",
            std::io::Error::last_os_error()
        ))
    }
}

/// Names the calling thread for `top -H` and `perf` (at most 15 bytes).
pub fn name_current_thread(name: &str) {
    let mut buf = [0u8; 16];
    let n = name.len().min(15);
    buf[..n].copy_from_slice(&name.as_bytes()[..n]);
    // SAFETY: NUL-terminated buffer of 16 bytes; pthread_self is valid.
    unsafe { libc::pthread_setname_np(libc::pthread_self(), buf.as_ptr() as *const libc::c_char) };
}
