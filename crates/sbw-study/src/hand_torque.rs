//! The hand-torque observer's accuracy against the virtual driver's true
//! hand torque (`sbw_control::hand_torque`; docs/control.md, "Hand-torque
//! observer"). Reads a run's records only; never runs anything.
//!
//! Alignment: a record's [`TickRecord::hand_torque`] is the driver's torque
//! over the period *after* that tick's sample (the simulated wheel advances
//! when the tick writes its command), while the tick's estimate is the hand
//! torque over the period that *ended* at the sample. So the estimate of
//! record `k` is compared with the truth of record `k - 1`.

use crate::sim::TickRecord;

/// Estimate against truth over a run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HandTorqueAccuracy {
    /// Compared ticks.
    pub samples: usize,
    /// RMS of estimate minus truth, Nm.
    pub rms_error_nm: f64,
    /// Largest |estimate minus truth|, Nm.
    pub max_error_nm: f64,
    /// Mean of estimate minus truth (bias), Nm.
    pub mean_error_nm: f64,
    /// RMS of the true hand torque, Nm (the scale).
    pub rms_truth_nm: f64,
}

/// Compares each primed estimate from `from_s` on with the true hand
/// torque of the same period (see the module doc). Zero samples: all zero.
pub fn accuracy(recs: &[TickRecord], from_s: f64) -> HandTorqueAccuracy {
    let (mut n, mut se, mut st, mut sum, mut max) = (0usize, 0.0, 0.0, 0.0, 0.0f64);
    for w in recs.windows(2) {
        let (before, now) = (&w[0], &w[1]);
        let h = now.control.hand_torque;
        if now.t < from_s || !h.primed {
            continue;
        }
        let e = h.torque - before.hand_torque;
        n += 1;
        se += e * e;
        sum += e;
        st += before.hand_torque * before.hand_torque;
        max = max.max(e.abs());
    }
    if n == 0 {
        return HandTorqueAccuracy::default();
    }
    let nf = n as f64;
    HandTorqueAccuracy {
        samples: n,
        rms_error_nm: (se / nf).sqrt(),
        max_error_nm: max,
        mean_error_nm: sum / nf,
        rms_truth_nm: (st / nf).sqrt(),
    }
}
