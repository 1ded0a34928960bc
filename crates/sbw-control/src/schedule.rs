//! Gain scheduling, Table 4: the steering-feel gain `k_feel` and the torque
//! loop's Bryson weight by speed band.
//!
//! Table 4 pairs one steering-angle band with each speed band (0-30 km/h
//! with 180-405 deg, 31-100 km/h with 46-179 deg, 101-120 km/h with up to
//! 45 deg) and leaves the other six combinations undefined; it describes
//! which angles occur at which speeds (the paper: more than 45 deg at high
//! speed "is very dangerous"). The schedule therefore runs on speed; each
//! cell keeps its angle band as documentation and for reporting. Every Table
//! 4 cell is selected where the paper says (tested).
//!
//! Transitions: inside a band the values are the band's; across each band
//! boundary (30.5 and 100.5 km/h) they are interpolated linearly over
//! `blend_kmh`, so the schedule is continuous in speed and a speed change
//! causes no step. The output slew limit (see [`crate::envelope`]) bounds
//! whatever remains.

use sbw_model::ParamError;

/// One row of Table 4.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct ScheduleCell {
    /// Speed band `[lo, hi]`, km/h.
    pub speed_kmh: [f64; 2],
    /// Steering-angle band `[lo, hi]` of |delta_sw|, deg, as printed.
    pub angle_deg: [f64; 2],
    /// Steering-feel gain k_feel, in the paper's range 0.1-1.
    pub k_feel: f64,
    /// Bryson maximum acceptable torque-tracking error of the steering-wheel
    /// torque loop in this band, Nm (our stand-in for the paper's k_1..k_3).
    pub max_torque_error: f64,
    /// The paper's printed LQR gains k_1, k_2, k_3 (reported, not used: see
    /// docs/control.md).
    pub paper_gains: [f64; 3],
}

/// Number of Table 4 cells.
pub const CELLS: usize = 3;

/// The schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct Schedule {
    /// The three cells in ascending speed.
    pub cells: [ScheduleCell; CELLS],
    /// Width of the linear blend across each band boundary, km/h.
    pub blend_kmh: f64,
}

impl Default for Schedule {
    /// Table 4 as printed.
    fn default() -> Self {
        Schedule {
            cells: [
                ScheduleCell {
                    speed_kmh: [0.0, 30.0],
                    angle_deg: [180.0, 405.0],
                    k_feel: 0.14,
                    max_torque_error: 0.5,
                    paper_gains: [0.03, 0.65, 0.001],
                },
                ScheduleCell {
                    speed_kmh: [31.0, 100.0],
                    angle_deg: [46.0, 179.0],
                    k_feel: 0.60,
                    max_torque_error: 0.3,
                    paper_gains: [0.03, 0.84, 0.001],
                },
                ScheduleCell {
                    speed_kmh: [101.0, 120.0],
                    angle_deg: [0.0, 45.0],
                    k_feel: 0.95,
                    max_torque_error: 0.2,
                    paper_gains: [0.05, 0.95, 0.001],
                },
            ],
            blend_kmh: 4.0,
        }
    }
}

/// The scheduled values at one operating point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scheduled {
    /// Interpolated k_feel.
    pub k_feel: f64,
    /// Blend position: cell `lower` with weight `1 - w`, `lower + 1` with `w`.
    pub lower: usize,
    /// Weight of cell `lower + 1`.
    pub w: f64,
}

impl Schedule {
    /// Checks every cell, naming fields as `schedule.cells[i].<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        const KF: [&str; CELLS] = [
            "schedule.cells[0].k_feel",
            "schedule.cells[1].k_feel",
            "schedule.cells[2].k_feel",
        ];
        const TE: [&str; CELLS] = [
            "schedule.cells[0].max_torque_error",
            "schedule.cells[1].max_torque_error",
            "schedule.cells[2].max_torque_error",
        ];
        const SP: [&str; CELLS] = [
            "schedule.cells[0].speed_kmh",
            "schedule.cells[1].speed_kmh",
            "schedule.cells[2].speed_kmh",
        ];
        for (i, c) in self.cells.iter().enumerate() {
            ParamError::range(KF[i], c.k_feel, 0.1, 1.0)?;
            ParamError::range(TE[i], c.max_torque_error, 1e-3, 100.0)?;
            ParamError::range(SP[i], c.speed_kmh[0], 0.0, 300.0)?;
            ParamError::range(SP[i], c.speed_kmh[1], c.speed_kmh[0], 300.0)?;
            if i > 0 {
                ParamError::range(SP[i], c.speed_kmh[0], self.cells[i - 1].speed_kmh[1], 300.0)?;
            }
        }
        let min_gap = self.boundary(0).min(self.boundary(1) - self.boundary(0));
        ParamError::range("schedule.blend_kmh", self.blend_kmh, 0.0, min_gap)?;
        Ok(())
    }

    /// Speed of the boundary between cell `i` and `i + 1`: midway between
    /// the printed band edges (30.5 and 100.5 km/h).
    pub fn boundary(&self, i: usize) -> f64 {
        0.5 * (self.cells[i].speed_kmh[1] + self.cells[i + 1].speed_kmh[0])
    }

    /// The cell index whose band contains `v_kmh` without blending (the
    /// cell "the paper says"), by the boundaries.
    pub fn cell_at(&self, v_kmh: f64) -> usize {
        let mut i = 0;
        while i + 1 < CELLS && v_kmh >= self.boundary(i) {
            i += 1;
        }
        i
    }

    /// Blend weights at `v_kmh`.
    #[inline]
    pub fn at(&self, v_kmh: f64) -> Scheduled {
        let v = if v_kmh.is_finite() { v_kmh } else { 0.0 };
        let half = 0.5 * self.blend_kmh;
        for i in 0..CELLS - 1 {
            let b = self.boundary(i);
            if v < b + half {
                let w = if half > 0.0 {
                    ((v - (b - half)) / self.blend_kmh).clamp(0.0, 1.0)
                } else if v < b {
                    0.0
                } else {
                    1.0
                };
                return self.mix(i, w);
            }
        }
        self.mix(CELLS - 2, 1.0)
    }

    fn mix(&self, lower: usize, w: f64) -> Scheduled {
        let a = &self.cells[lower];
        let b = &self.cells[lower + 1];
        Scheduled {
            k_feel: a.k_feel + w * (b.k_feel - a.k_feel),
            lower,
            w,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_selected_where_the_paper_says() {
        let s = Schedule::default();
        s.validate().unwrap();
        for (v, cell, kf) in [
            (10.0, 0, 0.14),
            (80.0, 1, 0.60),
            (120.0, 2, 0.95),
            (0.0, 0, 0.14),
        ] {
            assert_eq!(s.cell_at(v), cell);
            assert!((s.at(v).k_feel - kf).abs() < 1e-12, "{v}");
        }
        // inside each printed band, away from the blends, the printed value
        for (lo, hi, kf) in [(0.0, 28.4, 0.14), (32.6, 98.4, 0.60), (102.6, 120.0, 0.95)] {
            let mut v = lo;
            while v <= hi {
                assert!((s.at(v).k_feel - kf).abs() < 1e-12, "{v}");
                v += 0.1;
            }
        }
    }

    #[test]
    fn schedule_is_continuous_in_speed() {
        let s = Schedule::default();
        let mut prev = s.at(0.0).k_feel;
        let dv = 0.001;
        let max_slope = (0.95 - 0.60f64).max(0.60 - 0.14) / s.blend_kmh;
        let mut v = dv;
        while v < 130.0 {
            let k = s.at(v).k_feel;
            assert!((k - prev).abs() <= max_slope * dv * 1.000001, "{v}");
            prev = k;
            v += dv;
        }
    }
}
