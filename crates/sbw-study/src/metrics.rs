//! Steering-feel metrics of one run, the way vehicle-dynamics engineers
//! judge on-centre handling (Norman, SAE 840069; ISO 13674-1 weave test),
//! computed from the steering-torque / lateral-acceleration / steering-angle
//! cross plots, plus returnability, peak and RMS torque and the RMS error
//! against the EPS reference. Definitions: `docs/scenarios.md`.

use crate::sim::TickRecord;
use std::collections::BTreeMap;

/// 1 g, m/s^2.
pub const G: f64 = 9.80665;

/// Named metrics of one run (stable names, documented units).
pub type Metrics = BTreeMap<&'static str, f64>;

/// Zero crossings of `y` (linearly interpolated), returning the value of
/// `x` at each. A crossing counts only after `y` has been beyond
/// `threshold` (in magnitude) with the other sign since the last one, so
/// quantization chatter around zero is not counted many times.
pub fn crossings(y: &[f64], x: &[f64], threshold: f64) -> Vec<f64> {
    let mut out = Vec::new();
    let mut armed_sign = 0.0f64; // sign y must cross from
    for i in 1..y.len() {
        if y[i - 1].abs() >= threshold {
            armed_sign = y[i - 1].signum();
        }
        if armed_sign != 0.0 && y[i].signum() == -armed_sign && y[i] != y[i - 1] {
            let f = y[i - 1] / (y[i - 1] - y[i]);
            out.push(x[i - 1] + f * (x[i] - x[i - 1]));
            armed_sign = 0.0;
        }
    }
    out
}

/// Least-squares slope of `y` on `x` over the samples where `keep` holds
/// (`None` with fewer than 3 samples or no spread).
pub fn slope(x: &[f64], y: &[f64], keep: impl Fn(usize) -> bool) -> Option<f64> {
    let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..x.len() {
        if keep(i) {
            n += 1.0;
            sx += x[i];
            sy += y[i];
            sxx += x[i] * x[i];
            sxy += x[i] * y[i];
        }
    }
    let den = n * sxx - sx * sx;
    if n < 3.0 || den.abs() < 1e-300 {
        None
    } else {
        Some((n * sxy - sx * sy) / den)
    }
}

fn mean_abs(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        None
    } else {
        Some(v.iter().map(|x| x.abs()).sum::<f64>() / v.len() as f64)
    }
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0.0);
    for x in v {
        s += x * x;
        n += 1.0;
    }
    if n > 0.0 {
        (s / n).sqrt()
    } else {
        0.0
    }
}

/// The on-centre and cross-plot metrics of one steering-torque signal,
/// with the lateral acceleration (m/s^2) and steering angle (deg) it goes
/// with; names get `prefix`.
fn feel_metrics(
    m: &mut Metrics,
    prefix: &'static [&'static str; 9],
    tq: &[f64],
    ay: &[f64],
    ang: &[f64],
) {
    let peak_t = tq.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    let peak_ay = ay.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    let peak_ang = ang.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    m.insert(prefix[0], peak_t);
    m.insert(prefix[1], rms(tq.iter().copied()));
    if let Some(s) = slope(ang, tq, |_| true) {
        m.insert(prefix[2], s);
    }
    let ay_g: Vec<f64> = ay.iter().map(|a| a / G).collect();
    if peak_ay / G >= 0.12 {
        if let Some(s) = slope(&ay_g, tq, |i| ay_g[i].abs() <= 0.02) {
            m.insert(prefix[3], s);
        }
        // local slope at 0.1 g: fitted on each side (+0.1 g and -0.1 g)
        // separately and averaged; one fit over both sides would be the
        // secant between them, not the local gradient
        let pos = slope(&ay_g, tq, |i| (ay_g[i] - 0.1).abs() <= 0.02);
        let neg = slope(&ay_g, tq, |i| (ay_g[i] + 0.1).abs() <= 0.02);
        if let (Some(a), Some(b)) = (pos, neg) {
            m.insert(prefix[4], 0.5 * (a + b));
        }
        let shifted: Vec<f64> = ay_g.iter().map(|a| a.abs() - 0.1).collect();
        let tq_abs: Vec<f64> = tq.iter().map(|t| t.abs()).collect();
        if let Some(t) = mean_abs(&crossings(&shifted, &tq_abs, 0.005)) {
            m.insert(prefix[5], t);
        }
    }
    if peak_t > 0.0 {
        let thr = 0.05 * peak_t;
        if let Some(a) = mean_abs(&crossings(tq, &ay_g, thr)) {
            m.insert(prefix[6], a);
        }
        if let Some(a) = mean_abs(&crossings(tq, ang, thr)) {
            m.insert(prefix[7], 2.0 * a);
        }
    }
    if peak_ang > 0.0 {
        if let Some(t) = mean_abs(&crossings(ang, tq, 0.05 * peak_ang)) {
            m.insert(prefix[8], t);
        }
    }
}

const SBW_NAMES: [&str; 9] = [
    "peak_torque_nm",
    "rms_torque_nm",
    "steering_stiffness_nm_per_deg",
    "torque_gradient_0g_nm_per_g",
    "torque_gradient_0p1g_nm_per_g",
    "torque_at_0p1g_nm",
    "lateral_acc_at_zero_torque_g",
    "angle_hysteresis_deg",
    "torque_at_zero_angle_nm",
];

const EPS_NAMES: [&str; 9] = [
    "eps_peak_torque_nm",
    "eps_rms_torque_nm",
    "eps_steering_stiffness_nm_per_deg",
    "eps_torque_gradient_0g_nm_per_g",
    "eps_torque_gradient_0p1g_nm_per_g",
    "eps_torque_at_0p1g_nm",
    "eps_lateral_acc_at_zero_torque_g",
    "eps_angle_hysteresis_deg",
    "eps_torque_at_zero_angle_nm",
];

/// Every metric a run can have (which ones a run has depends on its input:
/// the step and release metrics, the EPS comparisons), for checking a
/// study's expectations before anything runs (docs/scenarios.md lists them).
pub const NAMES: &[&str] = &[
    "peak_torque_nm",
    "rms_torque_nm",
    "steering_stiffness_nm_per_deg",
    "torque_gradient_0g_nm_per_g",
    "torque_gradient_0p1g_nm_per_g",
    "torque_at_0p1g_nm",
    "lateral_acc_at_zero_torque_g",
    "angle_hysteresis_deg",
    "torque_at_zero_angle_nm",
    "eps_peak_torque_nm",
    "eps_rms_torque_nm",
    "eps_steering_stiffness_nm_per_deg",
    "eps_torque_gradient_0g_nm_per_g",
    "eps_torque_gradient_0p1g_nm_per_g",
    "eps_torque_at_0p1g_nm",
    "eps_lateral_acc_at_zero_torque_g",
    "eps_angle_hysteresis_deg",
    "eps_torque_at_zero_angle_nm",
    "peak_lateral_acc_g",
    "peak_angle_deg",
    "rms_feedback_torque_nm",
    "rms_tau_map_nm",
    "rms_tau_fm_nm",
    "rms_tau_sm_nm",
    "rms_tau_damp_nm",
    "rms_tau_inertia_nm",
    "rms_road_wheel_error_deg",
    "rms_aligning_torque_nm",
    "wheel_sync_saturated_fraction",
    "fault_ticks",
    "rms_error_vs_eps_nm",
    "sbw_over_eps_rms",
    "gradient_sbw_minus_eps_nm_per_g",
    "hysteresis_sbw_minus_eps_deg",
    "angle_at_release_deg",
    "returnability_overshoot_deg",
    "returnability_residual_deg",
    "returnability_fraction_left",
    "road_wheel_rise_time_s",
    "road_wheel_overshoot_pct",
    "road_wheel_steady_state_error_pct",
    "road_wheel_tracking_overshoot_pct",
    "motor_angle_per_steering_angle",
    "road_wheel_per_steering_angle",
    // a run with injected faults that ends in one (runner)
    "fault_t_s",
    "fault_after_injection_ticks",
];

/// Computes the metrics. `release` is the hands-off time of a release
/// profile; `settle` skips the first `settle` seconds (start-up).
pub fn compute(recs: &[TickRecord], release: Option<f64>, settle: f64) -> Metrics {
    let mut m = Metrics::new();
    let recs: Vec<&TickRecord> = recs.iter().filter(|r| r.t >= settle).collect();
    if recs.len() < 3 {
        return m;
    }
    // one pass over the records (they are large: each pass is a walk
    // through memory) gathers the columns and the sums; each sum adds its
    // terms in record order, as separate passes would
    let n = recs.len();
    let (mut tq, mut ay, mut ang) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let mut sq = [0.0f64; 8];
    let (mut saturated, mut faulted, mut has_eps) = (0usize, 0usize, false);
    for r in &recs {
        tq.push(r.hand_torque);
        ay.push(r.road.lateral_acceleration);
        ang.push(r.steering_angle.to_degrees());
        let c = &r.control;
        let terms = [
            c.terms.tau_total,
            c.terms.tau_map,
            c.terms.tau_fm,
            c.terms.tau_sm,
            c.terms.tau_damp,
            c.terms.tau_inertia,
            (r.road.road_wheel_angle - c.road_wheel_target).to_degrees(),
            r.road.aligning_torque,
        ];
        for (s, x) in sq.iter_mut().zip(terms) {
            *s += x * x;
        }
        saturated += usize::from(c.wheel_sync_saturated);
        faulted += usize::from(!c.faults.is_empty());
        has_eps |= r.eps.driver_torque != 0.0;
    }
    // `rms` over the same values: the count as f64 is exact
    let rms_of = |s: f64| (s / n as f64).sqrt();
    feel_metrics(&mut m, &SBW_NAMES, &tq, &ay, &ang);
    m.insert(
        "peak_lateral_acc_g",
        ay.iter().fold(0.0f64, |a, b| a.max(b.abs())) / G,
    );
    m.insert(
        "peak_angle_deg",
        ang.iter().fold(0.0f64, |a, b| a.max(b.abs())),
    );
    for (name, s) in [
        "rms_feedback_torque_nm",
        "rms_tau_map_nm",
        "rms_tau_fm_nm",
        "rms_tau_sm_nm",
        "rms_tau_damp_nm",
        "rms_tau_inertia_nm",
        "rms_road_wheel_error_deg",
        "rms_aligning_torque_nm",
    ]
    .into_iter()
    .zip(sq)
    {
        m.insert(name, rms_of(s));
    }
    m.insert("wheel_sync_saturated_fraction", saturated as f64 / n as f64);
    m.insert("fault_ticks", faulted as f64);
    if has_eps {
        let etq: Vec<f64> = recs.iter().map(|r| r.eps.driver_torque).collect();
        let eay: Vec<f64> = recs.iter().map(|r| r.eps.lateral_acceleration).collect();
        feel_metrics(&mut m, &EPS_NAMES, &etq, &eay, &ang);
        m.insert(
            "rms_error_vs_eps_nm",
            rms(recs.iter().map(|r| r.hand_torque - r.eps.driver_torque)),
        );
        let pairs: [(&str, &str, &str); 3] = [
            ("sbw_over_eps_rms", "rms_torque_nm", "eps_rms_torque_nm"),
            (
                "gradient_sbw_minus_eps_nm_per_g",
                "torque_gradient_0g_nm_per_g",
                "eps_torque_gradient_0g_nm_per_g",
            ),
            (
                "hysteresis_sbw_minus_eps_deg",
                "angle_hysteresis_deg",
                "eps_angle_hysteresis_deg",
            ),
        ];
        for (i, (name, a, b)) in pairs.iter().enumerate() {
            if let (Some(x), Some(y)) = (m.get(a).copied(), m.get(b).copied()) {
                m.insert(name, if i == 0 { x / y } else { x - y });
            }
        }
    }
    if let Some(tr) = release {
        let at = recs
            .iter()
            .rev()
            .find(|r| r.t <= tr)
            .map(|r| r.steering_angle);
        let end = recs.last().map(|r| r.steering_angle);
        if let (Some(a0), Some(a1)) = (at, end) {
            m.insert("angle_at_release_deg", a0.to_degrees());
            // how far the wheel swings past the centre after release
            let past = recs
                .iter()
                .filter(|r| r.t > tr)
                .map(|r| -r.steering_angle * a0.signum())
                .fold(0.0f64, f64::max);
            m.insert("returnability_overshoot_deg", past.to_degrees());
            m.insert("returnability_residual_deg", a1.to_degrees());
            if a0 != 0.0 {
                m.insert("returnability_fraction_left", a1 / a0);
            }
        }
    }
    m
}

/// Rise time (10-90 %), overshoot (%) and steady-state error (% of the
/// final target) of `y` following a step to `target` (last value).
pub fn step_response(t: &[f64], y: &[f64], target: f64, t0: f64) -> Option<(f64, f64, f64)> {
    if target == 0.0 || y.is_empty() {
        return None;
    }
    let norm: Vec<f64> = y.iter().map(|v| v / target).collect();
    let first = |lvl: f64| {
        t.iter()
            .zip(&norm)
            .find(|(tt, v)| **tt >= t0 && **v >= lvl)
            .map(|(tt, _)| *tt)
    };
    let rise = first(0.9)? - first(0.1)?;
    let peak = norm.iter().fold(f64::MIN, |a, b| a.max(*b));
    let last = *norm.last()?;
    Some((rise, (peak - 1.0).max(0.0) * 100.0, (1.0 - last) * 100.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crossings_and_slope_on_known_signals() {
        // y = sin(t), x = t: zero crossings at k pi
        let t: Vec<f64> = (0..10_000).map(|i| i as f64 * 1e-3).collect();
        let y: Vec<f64> = t.iter().map(|v| libm::sin(*v)).collect();
        let c = crossings(&y, &t, 0.1);
        assert_eq!(c.len(), 3);
        for (k, v) in c.iter().enumerate() {
            assert!((v - (k + 1) as f64 * core::f64::consts::PI).abs() < 1e-6);
        }
        let s = slope(
            &t,
            &t.iter().map(|v| 3.0 * v + 1.0).collect::<Vec<_>>(),
            |_| true,
        );
        assert!((s.unwrap() - 3.0).abs() < 1e-9);
        // an ellipse y = sin, x = sin(t + phi): x at y = 0 is +/- sin(phi)
        let phi = 0.3f64;
        let x: Vec<f64> = t.iter().map(|v| libm::sin(v + phi)).collect();
        let c = crossings(&y, &x, 0.1);
        assert!(c.iter().all(|v| (v.abs() - libm::sin(phi)).abs() < 1e-5));
    }

    #[test]
    fn step_response_of_a_first_order_lag() {
        // 1 - exp(-t/tau): rise 10-90 % = tau ln 9, no overshoot; after
        // 10 tau the residual is exp(-10) = 0.0045 %
        let tau = 0.1;
        let t: Vec<f64> = (0..=10_000).map(|i| i as f64 * 1e-4).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|v| 2.0 * (1.0 - libm::exp(-v / tau)))
            .collect();
        let (rise, os, ess) = step_response(&t, &y, 2.0, 0.0).unwrap();
        assert!((rise - tau * libm::log(9.0)).abs() < 2e-4);
        assert_eq!(os, 0.0);
        assert!(ess.abs() < 0.01);
    }
}
