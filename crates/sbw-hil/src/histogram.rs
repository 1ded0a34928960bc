//! Fixed-size latency histogram: 1 us buckets up to 10 ms, one overflow
//! bucket, exact max. Recording is O(1) and never allocates (the buckets are
//! an inline array, allocated once with the owner).

/// Number of 1 us buckets.
pub const BUCKETS: usize = 10_000;

/// A histogram of durations in nanoseconds.
#[derive(Clone)]
pub struct Histogram {
    counts: [u64; BUCKETS],
    overflow: u64,
    total: u64,
    max_ns: u64,
    sum_ns: u128,
}

impl core::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Histogram")
            .field("total", &self.total)
            .field("max_ns", &self.max_ns)
            .finish()
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: [0; BUCKETS],
            overflow: 0,
            total: 0,
            max_ns: 0,
            sum_ns: 0,
        }
    }
}

/// Summary figures, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Summary {
    /// Samples.
    pub count: u64,
    /// Median, us (bucket upper edge).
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
    /// Records one duration.
    #[inline]
    pub fn record(&mut self, ns: u64) {
        let b = (ns / 1000) as usize;
        if b < BUCKETS {
            self.counts[b] += 1;
        } else {
            self.overflow += 1;
        }
        self.total += 1;
        self.sum_ns += ns as u128;
        if ns > self.max_ns {
            self.max_ns = ns;
        }
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.total
    }

    fn percentile(&self, q: f64) -> f64 {
        if self.total == 0 {
            return 0.0;
        }
        let rank = ((q * self.total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                // bucket upper edge, never above the exact maximum
                return ((i + 1) as f64).min(self.max_ns as f64 / 1000.0);
            }
        }
        self.max_ns as f64 / 1000.0
    }

    /// The summary.
    pub fn summary(&self) -> Summary {
        Summary {
            count: self.total,
            p50_us: self.percentile(0.5),
            p99_us: self.percentile(0.99),
            p999_us: self.percentile(0.999),
            max_us: self.max_ns as f64 / 1000.0,
            mean_us: if self.total > 0 {
                (self.sum_ns as f64 / self.total as f64) / 1000.0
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
        let mut h = Histogram::default();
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
    }
}
