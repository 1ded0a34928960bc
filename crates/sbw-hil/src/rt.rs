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
        // SAFETY: cpu_set_t is plain data; zeroed is the empty set.
        let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
        // SAFETY: index checked against the set size by CPU_SET's contract (cpu < 1024).
        unsafe { libc::CPU_SET(cfg.cpu as usize, &mut set) };
        // SAFETY: valid set pointer and size; 0 is the calling thread.
        let rc =
            unsafe { libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) };
        if rc == 0 {
            st.pinned = true;
        } else {
            st.problems.push(format!(
                "pinning to CPU {} failed ({})",
                cfg.cpu,
                std::io::Error::last_os_error()
            ));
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

/// Names the calling thread for `top -H` and `perf` (at most 15 bytes).
pub fn name_current_thread(name: &str) {
    let mut buf = [0u8; 16];
    let n = name.len().min(15);
    buf[..n].copy_from_slice(&name.as_bytes()[..n]);
    // SAFETY: NUL-terminated buffer of 16 bytes; pthread_self is valid.
    unsafe { libc::pthread_setname_np(libc::pthread_self(), buf.as_ptr() as *const libc::c_char) };
}
