//! Fixed-size latency histogram: 1 us buckets up to 10 ms, one overflow
//! bucket, exact max. Recording is O(1), wait-free and never allocates (the
//! buckets are allocated once with the histogram); the buckets are atomics,
//! so a non-real-time thread can read a summary while the loop records
//! (telemetry), without a lock.

use core::sync::atomic::{AtomicU64, Ordering::Relaxed};

/// Number of 1 us buckets.
pub const BUCKETS: usize = 10_000;

/// A histogram of durations in nanoseconds.
pub struct Histogram {
    counts: Box<[AtomicU64]>,
    overflow: AtomicU64,
    total: AtomicU64,
    max_ns: AtomicU64,
    sum_ns: AtomicU64,
}

impl core::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Histogram")
            .field("total", &self.total.load(Relaxed))
            .field("max_ns", &self.max_ns.load(Relaxed))
            .finish()
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: (0..BUCKETS).map(|_| AtomicU64::new(0)).collect(),
            overflow: AtomicU64::new(0),
            total: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
        }
    }
}

/// Summary figures, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Summary {
    /// Samples.
    pub count: u64,
    /// Median, us (bucket upper edge, capped at the max).
    pub p50_us: f64,
    /// 99th percentile, us.
    pub p99_us: f64,
    /// 99.9th percentile, us.
    pub p999_us: f64,
    /// Largest sample, us (exact).
    pub max_us: f64,
    /// Mean, us.
    pub mean_us: f64,
}

impl Histogram {
    /// Records one duration (wait-free).
    #[inline]
    ///
    /// One writer only (the loop thread): each counter is read and stored
    /// back rather than incremented with a locked read-modify-write, which
    /// costs a bus lock per counter per tick; readers on other threads still
    /// see whole values (relaxed atomics), at most one tick behind.
    pub fn record(&self, ns: u64) {
        let bump = |c: &AtomicU64, by: u64| c.store(c.load(Relaxed).wrapping_add(by), Relaxed);
        let b = (ns / 1000) as usize;
        match self.counts.get(b) {
            Some(c) => bump(c, 1),
            None => bump(&self.overflow, 1),
        };
        bump(&self.total, 1);
        bump(&self.sum_ns, ns);
        if ns > self.max_ns.load(Relaxed) {
            self.max_ns.store(ns, Relaxed);
        }
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.total.load(Relaxed)
    }

    fn percentile(&self, q: f64, total: u64, max_us: f64) -> f64 {
        if total == 0 {
            return 0.0;
        }
        let rank = ((q * total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c.load(Relaxed);
            if seen >= rank {
                return ((i + 1) as f64).min(max_us);
            }
        }
        max_us
    }

    /// The summary (consistent enough while recording continues: each
    /// figure is read once).
    pub fn summary(&self) -> Summary {
        let total = self.total.load(Relaxed);
        let max_us = self.max_ns.load(Relaxed) as f64 / 1000.0;
        Summary {
            count: total,
            p50_us: self.percentile(0.5, total, max_us),
            p99_us: self.percentile(0.99, total, max_us),
            p999_us: self.percentile(0.999, total, max_us),
            max_us,
            mean_us: if total > 0 {
                (self.sum_ns.load(Relaxed) as f64 / total as f64) / 1000.0
            } else {
                0.0
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        let h = Histogram::default();
        for us in 1..=1000u64 {
            h.record(us * 1000 - 500); // 0.5, 1.5, ... us: one per bucket
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert_eq!(s.p50_us, 500.0);
        assert_eq!(s.p99_us, 990.0);
        assert_eq!(s.p999_us, 999.0);
        assert!((s.max_us - 999.5).abs() < 1e-9);
        h.record(50_000_000);
        assert_eq!(h.summary().max_us, 50_000.0);
        // a percentile never exceeds the exact maximum
        let h = Histogram::default();
        h.record(7_600);
        assert_eq!(h.summary().p999_us, 7.6);
    }
}
