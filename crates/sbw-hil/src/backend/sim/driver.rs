//! The virtual driver of the simulated steering wheel: input profiles
//! (angle or hand-torque programmes over time), the driver's arm that
//! tracks them, and their validation.
//!
//! Shared by the daemon's simulated backend and the offline studies (which
//! embed a profile in every scenario run); it lives in the runtime crate so
//! that the runtime never imports study code.

use crate::config::ConfigError;
use sbw_model::{deg_to_rad, eps::WheelMotion};
use serde::{Deserialize, Serialize};

/// The virtual driver's hand: a PD "muscle" that tracks an angle profile,
/// tuned by bandwidth and damping on the steering-wheel inertia, plus the
/// inertial feed-forward of the profile's acceleration. The default 20 Hz
/// is a stiff, test-rig-like driver: against 10 Nm of feedback the wheel
/// lags its profile by under 1 deg, so the EPS reference (driven by the
/// profile itself) and the SBW wheel see nearly the same angle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriverParams {
    /// Closed-loop bandwidth of the driver's arm on the wheel, Hz.
    pub bandwidth_hz: f64,
    /// Damping ratio.
    pub zeta: f64,
}

impl Default for DriverParams {
    fn default() -> Self {
        DriverParams {
            bandwidth_hz: 20.0,
            zeta: 0.9,
        }
    }
}

fn err(source: &str, key: impl Into<String>, message: impl Into<String>) -> ConfigError {
    ConfigError {
        source_name: source.to_string(),
        key: key.into(),
        message: message.into(),
    }
}

/// Checks that `v` is finite and in `[lo, hi]`; the error names `key`.
pub fn check_range(source: &str, key: String, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(err(
            source,
            key,
            format!("value {v} is out of range: expected a finite value in [{lo}, {hi}]"),
        ))
    }
}

/// A driver input profile. Angles in degrees, times in seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Profile {
    /// A smooth step (raised-cosine rise over `rise_s`).
    Step {
        /// Final angle.
        amplitude_deg: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
        /// Rise time of the raised-cosine edge.
        #[serde(default = "default_rise")]
        rise_s: f64,
    },
    /// A sine `A sin(2 pi f (t - start))` from `start_s` (0 before), its
    /// amplitude faded in over `fade_s` with a raised cosine so the wheel
    /// does not start with a jump in rate.
    Sine {
        /// Amplitude.
        amplitude_deg: f64,
        /// Frequency, Hz.
        frequency_hz: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
        /// Fade-in time of the amplitude.
        #[serde(default = "default_fade")]
        fade_s: f64,
    },
    /// A double lane change: a lane change of `period_s` (out to the next
    /// lane and straight), a dwell of `dwell_s`, then the mirror (back).
    /// Each lane change is `A (sin x - sin(2x)/2) / (3 sqrt(3)/4)`,
    /// `x = 2 pi t / period`: peak `A`, and angle, rate and acceleration
    /// all zero at its ends, so it starts and stops without a jerk.
    DoubleLaneChange {
        /// Amplitude.
        amplitude_deg: f64,
        /// Length of one lane change, s.
        period_s: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
        /// Straight driving between the two lane changes, s.
        #[serde(default)]
        dwell_s: f64,
    },
    /// A ramp at `rate_deg_s` from `start_s` until `max_deg`, then held.
    Ramp {
        /// Rate.
        rate_deg_s: f64,
        /// Final angle.
        max_deg: f64,
        /// Start time.
        #[serde(default)]
        start_s: f64,
    },
    /// Linear interpolation through `[t, deg]` points (held after the last).
    Table {
        /// The points, ascending time.
        points: Vec<[f64; 2]>,
    },
    /// Driver hand torque through `[t, Nm]` points (linear, held after).
    HandTorque {
        /// The points, ascending time.
        points: Vec<[f64; 2]>,
    },
    /// Steer to `angle_deg` with a smooth edge of `rise_s`, hold, then let
    /// go at `release_s` (hands off): returnability.
    Release {
        /// Angle held before release.
        angle_deg: f64,
        /// Rise time.
        #[serde(default = "default_rise")]
        rise_s: f64,
        /// Release time.
        release_s: f64,
    },
}

fn default_rise() -> f64 {
    0.05
}

fn default_fade() -> f64 {
    0.5
}

/// What the driver does at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriverCommand {
    /// Hold this wheel motion.
    Angle(WheelMotion),
    /// Apply this hand torque, Nm.
    Torque(f64),
}

/// Smooth step 0 -> 1 over `[0, rise]` (raised cosine) with derivatives.
fn smooth_step(t: f64, rise: f64) -> (f64, f64, f64) {
    if t <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if t >= rise || rise <= 0.0 {
        (1.0, 0.0, 0.0)
    } else {
        let w = core::f64::consts::PI / rise;
        let (s, c) = libm::sincos(w * t);
        (0.5 * (1.0 - c), 0.5 * w * s, 0.5 * w * w * c)
    }
}

/// The most points a `table` or `hand_torque` profile may have: 100 s of a
/// driver trace recorded at 1 kHz (and more than a 1 MiB input file holds
/// in the usual notation). It bounds the profile's memory (1.6 MB); the
/// per-tick lookup is a binary search whatever the size.
pub const MAX_TABLE_POINTS: usize = 100_000;

/// Linear interpolation through ascending `[t, y]` points, held beyond the
/// ends, with its slope: `(y, dy/dt)`. The segment is found by binary
/// search, O(log n) per call; the arithmetic is that of a scan for the
/// first point later than `t`. No panic: an empty table is 0, a NaN time
/// holds the last point.
fn interp(points: &[[f64; 2]], t: f64) -> (f64, f64) {
    let (Some(first), Some(last)) = (points.first(), points.last()) else {
        return (0.0, 0.0);
    };
    if points.len() == 1 || t <= first[0] {
        return (first[1], 0.0);
    }
    if t.is_nan() {
        return (last[1], 0.0);
    }
    // the first point later than t
    let i = points.partition_point(|p| p[0] <= t);
    match (i.checked_sub(1).and_then(|j| points.get(j)), points.get(i)) {
        (Some(a), Some(b)) => {
            let slope = (b[1] - a[1]) / (b[0] - a[0]);
            (a[1] + slope * (t - a[0]), slope)
        }
        _ => (last[1], 0.0),
    }
}

impl Profile {
    /// Checks the profile for a run of `duration_s`; errors name keys
    /// under `prefix` in file `source`.
    pub fn validate(&self, source: &str, prefix: &str, duration_s: f64) -> Result<(), ConfigError> {
        let ki = |f: &str| format!("{prefix}.{f}");
        let angle = |f: &str, v: f64| check_range(source, ki(f), v, -405.0, 405.0);
        let time = |f: &str, v: f64| check_range(source, ki(f), v, 0.0, 3600.0);
        match self {
            Profile::Step {
                amplitude_deg,
                start_s,
                rise_s,
            } => {
                angle("amplitude_deg", *amplitude_deg)?;
                time("start_s", *start_s)?;
                check_range(source, ki("rise_s"), *rise_s, 1e-3, 60.0)?;
            }
            Profile::Sine {
                amplitude_deg,
                frequency_hz,
                start_s,
                fade_s,
            } => {
                check_range(source, ki("fade_s"), *fade_s, 0.0, 3600.0)?;
                angle("amplitude_deg", *amplitude_deg)?;
                check_range(source, ki("frequency_hz"), *frequency_hz, 1e-3, 20.0)?;
                time("start_s", *start_s)?;
            }
            Profile::DoubleLaneChange {
                amplitude_deg,
                period_s,
                start_s,
                dwell_s,
            } => {
                angle("amplitude_deg", *amplitude_deg)?;
                check_range(source, ki("period_s"), *period_s, 0.1, 60.0)?;
                time("start_s", *start_s)?;
                time("dwell_s", *dwell_s)?;
            }
            Profile::Ramp {
                rate_deg_s,
                max_deg,
                start_s,
            } => {
                check_range(source, ki("rate_deg_s"), *rate_deg_s, -2000.0, 2000.0)?;
                angle("max_deg", *max_deg)?;
                time("start_s", *start_s)?;
                if rate_deg_s * max_deg < 0.0 {
                    return Err(err(
                        source,
                        ki("max_deg"),
                        "must have the sign of rate_deg_s".to_string(),
                    ));
                }
            }
            Profile::Table { points } | Profile::HandTorque { points } => {
                if points.is_empty() || points.len() > MAX_TABLE_POINTS {
                    return Err(err(
                        source,
                        ki("points"),
                        format!(
                            "value of {} [t, value] points is out of range: expected 1 to \
                             {MAX_TABLE_POINTS} points",
                            points.len()
                        ),
                    ));
                }
                let is_torque = matches!(self, Profile::HandTorque { .. });
                let mut prev = f64::NEG_INFINITY;
                for (j, p) in points.iter().enumerate() {
                    check_range(source, ki(&format!("points[{j}][0]")), p[0], 0.0, 3600.0)?;
                    if p[0] <= prev {
                        return Err(err(
                            source,
                            ki(&format!("points[{j}][0]")),
                            format!("time {} must be greater than the previous {prev}", p[0]),
                        ));
                    }
                    prev = p[0];
                    if is_torque {
                        check_range(source, ki(&format!("points[{j}][1]")), p[1], -100.0, 100.0)?;
                    } else {
                        angle(&format!("points[{j}][1]"), p[1])?;
                    }
                }
            }
            Profile::Release {
                angle_deg,
                rise_s,
                release_s,
            } => {
                angle("angle_deg", *angle_deg)?;
                check_range(source, ki("rise_s"), *rise_s, 1e-3, 60.0)?;
                check_range(source, ki("release_s"), *release_s, *rise_s, duration_s)?;
            }
        }
        Ok(())
    }

    /// The driver command at time `t` (analytic derivatives).
    pub fn at(&self, t: f64) -> DriverCommand {
        let motion = |a: f64, r: f64, acc: f64| {
            DriverCommand::Angle(WheelMotion {
                angle: deg_to_rad(a),
                rate: deg_to_rad(r),
                acceleration: deg_to_rad(acc),
            })
        };
        match self {
            Profile::Step {
                amplitude_deg,
                start_s,
                rise_s,
            } => {
                let (s, ds, dds) = smooth_step(t - start_s, *rise_s);
                motion(amplitude_deg * s, amplitude_deg * ds, amplitude_deg * dds)
            }
            Profile::Sine {
                amplitude_deg,
                frequency_hz,
                start_s,
                fade_s,
            } => {
                if t < *start_s {
                    return motion(0.0, 0.0, 0.0);
                }
                let w = 2.0 * core::f64::consts::PI * frequency_hz;
                let tau = t - start_s;
                let x = w * tau;
                let (e, de, dde) = smooth_step(tau, *fade_s);
                let a = *amplitude_deg;
                // one argument reduction for both: the same bits as
                // libm's sin and cos
                let (sx, cx) = libm::sincos(x);
                motion(
                    a * e * sx,
                    a * (de * sx + e * w * cx),
                    a * (dde * sx + 2.0 * de * w * cx - e * w * w * sx),
                )
            }
            Profile::DoubleLaneChange {
                amplitude_deg,
                period_s,
                start_s,
                dwell_s,
            } => {
                let w = 2.0 * core::f64::consts::PI / period_s;
                let tau = t - start_s;
                let (sign, x) = if tau < 0.0 {
                    (0.0, 0.0)
                } else if tau < *period_s {
                    (1.0, tau)
                } else if tau < period_s + dwell_s {
                    (0.0, 0.0)
                } else if tau < 2.0 * period_s + dwell_s {
                    (-1.0, tau - period_s - dwell_s)
                } else {
                    (0.0, 0.0)
                };
                // sin x - sin(2x)/2, normalized to a peak of 1
                let a = sign * amplitude_deg * 4.0 / (3.0 * 3f64.sqrt());
                let y = w * x;
                let (s1, c1) = libm::sincos(y);
                let (s2, c2) = libm::sincos(2.0 * y);
                motion(
                    a * (s1 - 0.5 * s2),
                    a * w * (c1 - c2),
                    a * w * w * (-s1 + 2.0 * s2),
                )
            }
            Profile::Ramp {
                rate_deg_s,
                max_deg,
                start_s,
            } => {
                let tau = t - start_s;
                if tau <= 0.0 {
                    motion(0.0, 0.0, 0.0)
                } else {
                    let a = rate_deg_s * tau;
                    if a.abs() >= max_deg.abs() {
                        motion(*max_deg, 0.0, 0.0)
                    } else {
                        motion(a, *rate_deg_s, 0.0)
                    }
                }
            }
            Profile::Table { points } => {
                let (a, r) = interp(points, t);
                motion(a, r, 0.0)
            }
            Profile::HandTorque { points } => DriverCommand::Torque(interp(points, t).0),
            Profile::Release {
                angle_deg,
                rise_s,
                release_s,
            } => {
                if t >= *release_s {
                    DriverCommand::Torque(0.0)
                } else {
                    let (s, ds, dds) = smooth_step(t, *rise_s);
                    motion(angle_deg * s, angle_deg * ds, angle_deg * dds)
                }
            }
        }
    }

    /// The release time, if the profile lets go of the wheel.
    pub fn release_time(&self) -> Option<f64> {
        match self {
            Profile::Release { release_s, .. } => Some(*release_s),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::sim::sensors::Noise;

    /// The lookup as it was: a scan for the first point later than `t`.
    fn interp_scan(points: &[[f64; 2]], t: f64) -> (f64, f64) {
        match points {
            [] => (0.0, 0.0),
            [p] => (p[1], 0.0),
            _ => {
                if t <= points[0][0] {
                    return (points[0][1], 0.0);
                }
                for w in points.windows(2) {
                    if t < w[1][0] {
                        let slope = (w[1][1] - w[0][1]) / (w[1][0] - w[0][0]);
                        return (w[0][1] + slope * (t - w[0][0]), slope);
                    }
                }
                (points[points.len() - 1][1], 0.0)
            }
        }
    }

    /// `n` points of strictly ascending time from `t0`, random gaps and
    /// values.
    fn random_table(noise: &mut Noise, n: usize, t0: f64) -> Vec<[f64; 2]> {
        let mut t = t0;
        (0..n)
            .map(|_| {
                let p = [t, 800.0 * noise.uniform() - 400.0];
                t += 1e-4 + noise.uniform();
                p
            })
            .collect()
    }

    fn same_bits(a: (f64, f64), b: (f64, f64)) -> bool {
        a.0.to_bits() == b.0.to_bits() && a.1.to_bits() == b.1.to_bits()
    }

    #[test]
    fn the_binary_search_gives_the_scans_bits_everywhere() {
        let mut noise = Noise::new(13);
        for n in [0, 1, 2, 3, 10, 1000] {
            let t0 = 0.5 * noise.uniform();
            let table = random_table(&mut noise, n, t0);
            let end = table.last().map_or(1.0, |p| p[0]);
            let mut times = vec![-1.0, 0.0, end, end + 1.0, 1e9, f64::NAN, -0.0];
            for p in &table {
                // on every point, and just either side of it
                times.extend([p[0], p[0] - 1e-9, p[0] + 1e-9]);
                times.push(f64::from_bits(p[0].to_bits() + 1));
            }
            for _ in 0..5000 {
                times.push((end + 2.0) * noise.uniform() - 1.0);
            }
            for t in times {
                let (fast, scan) = (interp(&table, t), interp_scan(&table, t));
                assert!(same_bits(fast, scan), "n {n} t {t}: {fast:?} vs {scan:?}");
            }
        }
    }

    #[test]
    fn a_table_holds_its_ends_and_interpolates_between() {
        let table = [[1.0, 10.0], [2.0, 30.0], [4.0, 10.0]];
        assert_eq!(interp(&table, 0.0), (10.0, 0.0));
        assert_eq!(interp(&table, 1.5), (20.0, 20.0));
        assert_eq!(interp(&table, 2.0), (30.0, -10.0));
        assert_eq!(interp(&table, 3.0), (20.0, -10.0));
        assert_eq!(interp(&table, 4.0), (10.0, 0.0));
        assert_eq!(interp(&table, 100.0), (10.0, 0.0));
    }

    #[test]
    fn a_table_of_the_largest_size_passes_and_one_point_more_is_refused() {
        let points =
            |n: usize| -> Vec<[f64; 2]> { (0..n).map(|i| [i as f64 * 1e-3, 0.0]).collect() };
        for angle in [true, false] {
            let profile = |n| {
                if angle {
                    Profile::Table { points: points(n) }
                } else {
                    Profile::HandTorque { points: points(n) }
                }
            };
            profile(MAX_TABLE_POINTS)
                .validate("x.toml", "driver.input", 3600.0)
                .unwrap();
            for n in [0, MAX_TABLE_POINTS + 1] {
                let e = profile(n)
                    .validate("x.toml", "driver.input", 3600.0)
                    .unwrap_err();
                assert_eq!(e.key, "driver.input.points");
                let m = e.to_string();
                assert!(
                    m.contains(&format!("{n} ")) && m.contains("expected 1 to 100000"),
                    "{m}"
                );
            }
        }
    }
}
