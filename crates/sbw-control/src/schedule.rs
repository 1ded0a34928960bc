//! Gain scheduling, Table 4: the steering-feel gain `k_feel` and the torque
//! loop's Bryson weight by vehicle speed and steering-wheel angle.
//!
//! Table 4 pairs one steering-angle band with each speed band (0-30 km/h
//! with 180-405 deg, 31-100 km/h with 46-179 deg, 101-120 km/h with up to
//! 45 deg) and leaves the other six combinations undefined. The rule used
//! here reads the table as "a band's gains apply while both the speed and
//! the angle are in its range, and the lower band's gains take over when
//! either leaves it downwards in speed or upwards in angle": each variable
//! gives a continuous band coordinate (0, 1, 2, blended linearly across each
//! boundary), and the schedule uses the smaller of the two. So 120 km/h at
//! 30 deg is band 2, 120 km/h at 100 deg (a dangerous manoeuvre, the paper
//! says) gets band 1's gains, 80 km/h at 10 deg stays band 1, 10 km/h is
//! band 0 at any angle. Every Table 4 cell is selected where the paper says
//! (tested).
//!
//! Transitions: boundaries sit midway between the printed edges (30.5 and
//! 100.5 km/h; 45.5 and 179.5 deg); values are interpolated linearly over
//! `blend_kmh` and `blend_deg` centred on them, so the schedule is
//! continuous in both variables and a crossing causes no torque step. The
//! output slew limit ([`crate::envelope`]) bounds whatever remains.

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
    serde(deny_unknown_fields, default)
)]
pub struct Schedule {
    /// The three cells in ascending speed.
    pub cells: [ScheduleCell; CELLS],
    /// Width of the linear blend across each speed boundary, km/h.
    pub blend_kmh: f64,
    /// Width of the linear blend across each angle boundary, deg.
    pub blend_deg: f64,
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
            blend_deg: 4.0,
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
        const AN: [&str; CELLS] = [
            "schedule.cells[0].angle_deg",
            "schedule.cells[1].angle_deg",
            "schedule.cells[2].angle_deg",
        ];
        for (i, c) in self.cells.iter().enumerate() {
            ParamError::range(AN[i], c.angle_deg[0], 0.0, 3600.0)?;
            ParamError::range(AN[i], c.angle_deg[1], c.angle_deg[0], 3600.0)?;
            if i > 0 {
                // angle bands descend as speed bands ascend
                ParamError::range(AN[i], c.angle_deg[1], 0.0, self.cells[i - 1].angle_deg[0])?;
            }
        }
        let min_gap = self.boundary(0).min(self.boundary(1) - self.boundary(0));
        ParamError::range("schedule.blend_kmh", self.blend_kmh, 0.0, min_gap)?;
        let min_gap_a = self
            .angle_boundary(1)
            .min(self.angle_boundary(0) - self.angle_boundary(1));
        ParamError::range("schedule.blend_deg", self.blend_deg, 0.0, min_gap_a)?;
        Ok(())
    }

    /// Angle of the boundary between cell `i` and `i + 1`, deg: midway
    /// between the printed edges (179.5 and 45.5 deg).
    pub fn angle_boundary(&self, i: usize) -> f64 {
        0.5 * (self.cells[i].angle_deg[0] + self.cells[i + 1].angle_deg[1])
    }

    /// Speed of the boundary between cell `i` and `i + 1`: midway between
    /// the printed band edges (30.5 and 100.5 km/h).
    pub fn boundary(&self, i: usize) -> f64 {
        0.5 * (self.cells[i].speed_kmh[1] + self.cells[i + 1].speed_kmh[0])
    }

    /// The Table 4 cell in force without blending at `v_kmh` and `|angle|`
    /// `angle_deg` (the cell "the paper says").
    pub fn cell_at(&self, v_kmh: f64, angle_deg: f64) -> usize {
        let mut sv = 0;
        while sv + 1 < CELLS && v_kmh >= self.boundary(sv) {
            sv += 1;
        }
        let a = angle_deg.abs();
        let mut sa = CELLS - 1;
        while sa > 0 && a >= self.angle_boundary(sa - 1) {
            sa -= 1;
        }
        sv.min(sa)
    }

    /// Continuous band coordinate of a value against ascending boundaries
    /// `b[i]` with blend width `width`.
    fn coordinate(x: f64, b: [f64; CELLS - 1], width: f64) -> f64 {
        let mut c = 0.0;
        for &bi in &b {
            c += if width > 0.0 {
                ((x - (bi - 0.5 * width)) / width).clamp(0.0, 1.0)
            } else if x >= bi {
                1.0
            } else {
                0.0
            };
        }
        c
    }

    /// Blend weights at `v_kmh` and steering angle `angle_deg` (sign
    /// ignored).
    #[inline]
    pub fn at(&self, v_kmh: f64, angle_deg: f64) -> Scheduled {
        let v = if v_kmh.is_finite() { v_kmh } else { 0.0 };
        let a = if angle_deg.is_finite() {
            libm::fabs(angle_deg)
        } else {
            0.0
        };
        let sv = Self::coordinate(v, [self.boundary(0), self.boundary(1)], self.blend_kmh);
        // angle: coordinate 2 at small angles, falling across each boundary
        let sa = 2.0
            - Self::coordinate(
                a,
                [self.angle_boundary(1), self.angle_boundary(0)],
                self.blend_deg,
            );
        let c = sv.min(sa).clamp(0.0, (CELLS - 1) as f64);
        let lower = if c >= 1.0 { 1 } else { 0 };
        self.mix(lower, c - lower as f64)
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
        // the three printed cells, at their bands' interiors
        for (v, a, cell, kf) in [
            (10.0, 200.0, 0, 0.14),
            (80.0, 100.0, 1, 0.60),
            (120.0, 30.0, 2, 0.95),
            (0.0, 405.0, 0, 0.14),
        ] {
            assert_eq!(s.cell_at(v, a), cell, "{v} {a}");
            assert!((s.at(v, a).k_feel - kf).abs() < 1e-12, "{v} {a}");
        }
        // everywhere inside each printed (speed, angle) cell, away from blends
        for (vlo, vhi, alo, ahi, kf) in [
            (0.0, 28.4, 182.0, 405.0, 0.14),
            (32.6, 98.4, 48.0, 177.0, 0.60),
            (102.6, 120.0, 0.0, 43.0, 0.95),
        ] {
            let mut v = vlo;
            while v <= vhi {
                let mut a = alo;
                while a <= ahi {
                    assert!((s.at(v, a).k_feel - kf).abs() < 1e-12, "{v} {a}");
                    assert!((s.at(v, -a).k_feel - kf).abs() < 1e-12, "{v} -{a}");
                    a += 1.0;
                }
                v += 0.2;
            }
        }
        // the rule off the printed cells: the lower band takes over
        assert_eq!(s.cell_at(120.0, 100.0), 1);
        assert_eq!(s.cell_at(120.0, 300.0), 0);
        assert_eq!(s.cell_at(80.0, 10.0), 1);
        assert_eq!(s.cell_at(10.0, 10.0), 0);
    }

    #[test]
    fn schedule_is_continuous_in_speed_and_angle() {
        let s = Schedule::default();
        let max_dk = 0.95 - 0.14;
        let slope_v = max_dk / s.blend_kmh;
        let slope_a = max_dk / s.blend_deg;
        for a in [0.0, 30.0, 45.5, 100.0, 179.5, 300.0] {
            let mut prev = s.at(0.0, a).k_feel;
            let dv = 0.001;
            let mut v = dv;
            while v < 130.0 {
                let k = s.at(v, a).k_feel;
                assert!((k - prev).abs() <= slope_v * dv * 1.000001, "{v} {a}");
                prev = k;
                v += dv;
            }
        }
        for v in [10.0, 30.5, 80.0, 100.5, 120.0] {
            let mut prev = s.at(v, 0.0).k_feel;
            let da = 0.001;
            let mut a = da;
            while a < 420.0 {
                let k = s.at(v, a).k_feel;
                assert!((k - prev).abs() <= slope_a * da * 1.000001, "{v} {a}");
                prev = k;
                a += da;
            }
        }
    }
}
