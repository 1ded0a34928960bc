//! The front-axle observer against an exact simulation of the plant with
//! realistic sensors (a quantized encoder, a noisy current), and wheel
//! synchronization in torque mode, with the true state and with the
//! observer's estimate in the loop.
//!
//! Every tolerance is derived next to its assertion from the noise model,
//! the steady-state error covariance or the closed loop's linear algebra,
//! never fitted to the result. Independent of the code under test: the
//! plant simulations (the 7-state front axle with the exact mean current
//! per period; the 9-state coupled plant with an ideal current drive), the
//! Riccati residual, the error decompositions.

use core::f64::consts::TAU;
use nalgebra::{SMatrix, SVector};
use proptest::prelude::*;
use sbw_control::{
    config::Actuation,
    lqr::spectral_radius,
    observer::{self, idx, Observer, ObserverDesign, ObserverTuning, TorqueSample, NO},
    wheel_sync::{self, WheelSync, WheelSyncDesign, WheelSyncTuning, NX},
};
use sbw_model::{
    plant::{coupled_state_space, Operating},
    Discrete, Params, StateSpace,
};

const DT: f64 = 1e-3;

fn preset(name: &str) -> Params {
    let path = format!(
        "{}/../../configs/presets/{name}.toml",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).expect("preset file");
    toml::from_str(&text).expect("preset parses")
}

/// SplitMix64: a small, seeded, portable generator.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1).
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller, libm for portability).
    fn normal(&mut self) -> f64 {
        let (a, b) = (self.uniform(), self.uniform());
        libm::sqrt(-2.0 * libm::log(a)) * libm::cos(TAU * b)
    }
}

/// The encoder: the centre of the count the angle falls in (error uniform
/// in `[-q/2, q/2]`).
fn quantize(angle: f64, step: f64) -> f64 {
    libm::round(angle / step) * step
}

/// Steady-state covariance `S = F S F^T + W` by doubling.
fn lyapunov<const N: usize>(f: &SMatrix<f64, N, N>, w: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    let (mut a, mut s) = (*f, *w);
    for _ in 0..64 {
        s += a * s * a.transpose();
        a = a * a;
        if a.norm() < 1e-40 {
            break;
        }
    }
    s
}

/// `sum_j |row^T F^j g|`: the l1 norm of the impulse response from a
/// scalar input entering through `g` to the linear combination `row`, so a
/// bounded input `|v| <= b` moves it by at most this times `b`.
fn l1_gain<const N: usize>(f: &SMatrix<f64, N, N>, g: &SVector<f64, N>, row: usize) -> f64 {
    let mut v = *g;
    let mut sum = 0.0;
    for _ in 0..10_000_000 {
        sum += v[row].abs();
        v = f * v;
        if v.norm() < 1e-18 * g.norm() {
            return sum;
        }
    }
    f64::INFINITY
}

/// The observer layout of a front-axle state (7) given the road torque and
/// the motor angle one tick ago.
fn to_observer(x: &SVector<f64, 8>, road_torque: f64, previous_angle: f64) -> SVector<f64, NO> {
    SVector::<f64, NO>::from([
        x[0],
        x[1],
        x[3],
        x[4],
        x[5],
        x[6],
        road_torque,
        previous_angle,
    ])
}

#[test]
fn error_dynamics_are_stable_for_both_presets_and_delays() {
    for name in ["passenger", "paper"] {
        let p = preset(name);
        for delay_ticks in [0, 1] {
            let t = ObserverTuning {
                delay_ticks,
                ..Default::default()
            };
            let d = observer::design(&p.front_axle, &t, DT).expect("design");
            // (I - M C) Ad and the predictor's Ad - L C, L = Ad M, formed here
            let eye = SMatrix::<f64, NO, NO>::identity();
            let filtered = (eye - d.m * d.c) * d.ad;
            let predictor = d.ad - (d.ad * d.m) * d.c;
            let rf = spectral_radius(&filtered).expect("eigenvalues");
            let rp = spectral_radius(&predictor).expect("eigenvalues");
            assert!(rf < 1.0, "{name} delay {delay_ticks}: rho {rf}");
            // similar matrices (A (I - M C) and (I - M C) A): same spectrum
            assert!((rf - rp).abs() < 1e-6, "{rf} vs {rp}");
            println!("{name} delay {delay_ticks}: spectral radius {rf:.6}");
        }
    }
}

#[test]
fn gain_solves_the_filter_riccati_equation() {
    for name in ["passenger", "paper"] {
        let p = preset(name);
        for delay_ticks in [0, 1] {
            let t = ObserverTuning {
                delay_ticks,
                ..Default::default()
            };
            let d = observer::design(&p.front_axle, &t, DT).expect("design");
            let (a, c, q, r, pp) = (d.ad, d.c, d.q, d.r, d.p);
            // residual of P = A P A' - A P C' (C P C' + R)^-1 C P A' + Q,
            // each entry against sqrt(P_ii P_jj) (the states span 10 orders
            // of magnitude); the solver stops at 1e-13 relative change, so
            // 1e-8 leaves room for the conditioning of the paper preset.
            let s = (c * pp * c.transpose())[0] + r;
            let res =
                a * pp * a.transpose() - a * pp * c.transpose() * (c * pp * a.transpose()) / s + q
                    - pp;
            for i in 0..NO {
                for j in 0..NO {
                    let scale = (pp[(i, i)] * pp[(j, j)]).sqrt();
                    assert!(
                        res[(i, j)].abs() <= 1e-8 * scale,
                        "{name} delay {delay_ticks}: residual ({i},{j}) {} vs {scale}",
                        res[(i, j)]
                    );
                }
            }
            assert!(pp.cholesky().is_some(), "P positive definite");
            // the filtered gain and covariance follow from P
            let m = pp * c.transpose() / s;
            assert!((m - d.m).norm() <= 1e-12 * m.norm());
            // A second, independent route: the time-varying Kalman filter's
            // covariance recursion from P = 0 converges to the same P.
            // It converges like rho^2n (rho the error dynamics' spectral
            // radius, 0.99977 for `paper`): 200 000 steps leave e^-90.
            let mut x = SMatrix::<f64, NO, NO>::zeros();
            for _ in 0..200_000 {
                let s = (c * x * c.transpose())[0] + r;
                x = a * x * a.transpose() - a * x * c.transpose() * (c * x * a.transpose()) / s + q;
            }
            for i in 0..NO {
                let rel = (x[(i, i)] - pp[(i, i)]).abs() / pp[(i, i)];
                assert!(rel < 1e-6, "{name} delay {delay_ticks}: P[{i}{i}] {rel}");
            }
        }
    }
}

/// Error figures after settling.
#[derive(Debug)]
struct Figures {
    torque_rms: f64,
    torque_max: f64,
    angle_rms: f64,
    angle_max: f64,
}

/// The observer on an exact simulation of the `passenger` front axle: a
/// voltage `v_hold + 3 V sin(2 pi 1 Hz t)` (`v_hold` holds the road torque
/// at rest, so the axle swings about +/-2 deg of road-wheel angle, the motor
/// up to 4 counts per tick) and a constant 60 Nm road torque; the encoder
/// angle quantized at 8192 counts per turn (`delay_ticks` old), the current
/// with 0.1 A rms Gaussian noise.
fn observe_front_axle(delay_ticks: u8, seed: u64) -> Figures {
    let p = preset("passenger");
    let fa = p.front_axle;
    let tuning = ObserverTuning {
        delay_ticks,
        ..Default::default()
    };
    assert_eq!(tuning.torque_sample, TorqueSample::Mean, "our voltage loop");
    let d = observer::design(&fa, &tuning, DT).expect("design");

    // Truth: the 7-state front axle with the integral of the current as an
    // 8th state, so the exact mean current of each period is known.
    let ss = fa.state_space();
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    a.fixed_view_mut::<7, 7>(0, 0).copy_from(&ss.a);
    a[(7, 2)] = 1.0;
    let mut b = SMatrix::<f64, 8, 2>::zeros();
    b.fixed_view_mut::<7, 2>(0, 0).copy_from(&ss.b);
    let truth = StateSpace { a, b }.discretize(DT).expect("discretize");

    let k = fa.motor.motor_constant;
    let road_torque = 60.0;
    // at rest the motor holds the road torque: k i r_L / r_p = -tau
    let i_hold = -road_torque * fa.pinion_radius / (fa.steering_arm * k);
    let v_hold = fa.motor.resistance * i_hold;
    let voltage = |n: usize| v_hold + 3.0 * libm::sin(TAU * n as f64 * DT);
    let q_step = tuning.quantization_step();
    let sigma_i = tuning.current_noise_a;

    // --- Tolerance, derived before the run ---------------------------
    // The error e = x - x_hat (observer layout) of a linear filter is the
    // sum of three parts:
    // 1. the priming error e0 propagated by the error dynamics,
    //    Phi^n e0, Phi = (I - M C) Ad (deterministic, computed below);
    // 2. the response to the input error of the trapezoid rule (the
    //    observer holds k (i_n + i_n+1)/2 over a period, the truth applies
    //    the exact mean k i_bar_n): m+ = Phi m + (I - M C) Bd du_n, du_n from
    //    the truth alone (deterministic, computed below). The remaining
    //    model error, the torque's slope within a period acting on the
    //    mechanics (O(dt^3 |A B| |u'|) ~ 1e-7 rad of motor angle per period
    //    here, 1e-4 of a count), is neglected;
    // 3. the response to the noises, zero mean. Its steady-state standard
    //    deviation is at most sqrt(P_post) if the noises were white: the
    //    design's P_post includes the road torque's random walk, which the
    //    truth does not have. Two colourings are not white: the two-sample
    //    mean of the current noise is MA(1) (at most twice the white
    //    model's low-frequency power) and the quantization error is
    //    correlated where the motor turns slowly. A bound that needs no
    //    whiteness for quantization: 4 sigma of the current noise alone
    //    (covariance with 2x its white power) plus the worst case of a
    //    bounded |v| <= q/2, l1 gain times q/2. The noise bound used is
    //    the larger of the two, 4 sqrt(P_post) and that one.
    let eye = SMatrix::<f64, NO, NO>::identity();
    let i_mc = eye - d.m * d.c;
    let phi = i_mc * d.ad;
    let g_u = i_mc * d.bd;
    let w_end = d.end_weight;
    let var_u = 2.0 * k * k * sigma_i * sigma_i * (w_end * w_end + (1.0 - w_end) * (1.0 - w_end));
    let cov_current = lyapunov(&phi, &(g_u * g_u.transpose() * var_u));
    let g_v = -d.m;
    let noise_bound = |i: usize| {
        let p_bound = 4.0 * d.p_post[(i, i)].sqrt();
        let worst = 4.0 * cov_current[(i, i)].sqrt() + l1_gain(&phi, &g_v, i) * q_step / 2.0;
        println!(
            "  state {i}: 4 sqrt(P_post) {p_bound:.3e}, 4 sigma(current) + l1 q/2 {worst:.3e}"
        );
        p_bound.max(worst)
    };
    let bound_torque = noise_bound(idx::ROAD_TORQUE);
    let bound_angle = noise_bound(idx::ROAD_WHEEL_ANGLE);

    let mut rng = Rng(seed);
    let mut obs = Observer::new();
    let mut x = SVector::<f64, 8>::zeros();
    let mut prev_angle = x[0];
    let mut e_det = SVector::<f64, NO>::zeros();
    let mut e_model = SVector::<f64, NO>::zeros();
    let settle = 500;
    let n_ticks = 5000;
    let (mut t2, mut tmax, mut a2, mut amax) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for n in 0..n_ticks {
        let angle = if delay_ticks == 0 { x[0] } else { prev_angle };
        let current = x[2] + sigma_i * rng.normal();
        obs.step(&d, k * current, quantize(angle, q_step));
        let truth_obs = to_observer(&x, road_torque, prev_angle);
        if n == 0 {
            e_det = truth_obs - obs.state();
        }
        let e = truth_obs - obs.state();
        for (i, bound) in [
            (idx::ROAD_TORQUE, bound_torque),
            (idx::ROAD_WHEEL_ANGLE, bound_angle),
        ] {
            let envelope = e_det[i].abs() + e_model[i].abs() + bound;
            assert!(
                e[i].abs() <= envelope,
                "delay {delay_ticks}, tick {n}, state {i}: error {} > {envelope}",
                e[i]
            );
        }
        if n >= settle {
            let (et, ea) = (e[idx::ROAD_TORQUE], e[idx::ROAD_WHEEL_ANGLE]);
            t2 += et * et;
            a2 += ea * ea;
            tmax = tmax.max(et.abs());
            amax = amax.max(ea.abs());
        }
        let next = truth.ad * x + truth.bd * nalgebra::Vector2::new(voltage(n), road_torque);
        let mean_current = (next[7] - x[7]) / DT;
        let sample_rule = w_end * next[2] + (1.0 - w_end) * x[2];
        let du = k * (mean_current - sample_rule);
        e_det = phi * e_det;
        e_model = phi * e_model + g_u * du;
        prev_angle = x[0];
        x = next;
    }
    let count = (n_ticks - settle) as f64;
    assert!(
        e_det[idx::ROAD_TORQUE].abs() < 1e-6 * bound_torque,
        "the priming transient has died out"
    );
    println!(
        "  model-error part at the end: torque {:.3e} Nm, angle {:.3e} rad",
        e_model[idx::ROAD_TORQUE],
        e_model[idx::ROAD_WHEEL_ANGLE]
    );
    println!("  bounds: torque {bound_torque:.3} Nm, road-wheel angle {bound_angle:.3e} rad");
    Figures {
        torque_rms: (t2 / count).sqrt(),
        torque_max: tmax,
        angle_rms: (a2 / count).sqrt(),
        angle_max: amax,
    }
}

#[test]
fn road_torque_estimate_converges_on_the_simulated_front_axle() {
    let f = observe_front_axle(0, 1);
    println!(
        "delay 0, after 0.5 s: road torque error rms {:.3} Nm max {:.3} Nm; \
         road-wheel angle error rms {:.2e} deg max {:.2e} deg",
        f.torque_rms,
        f.torque_max,
        f.angle_rms.to_degrees(),
        f.angle_max.to_degrees()
    );
}

#[test]
fn one_tick_delay_variant_converges_on_a_delayed_measurement() {
    let f = observe_front_axle(1, 2);
    println!(
        "delay 1, after 0.5 s: road torque error rms {:.3} Nm max {:.3} Nm; \
         road-wheel angle error rms {:.2e} deg max {:.2e} deg",
        f.torque_rms,
        f.torque_max,
        f.angle_rms.to_degrees(),
        f.angle_max.to_degrees()
    );
}

/// The 9-state coupled plant with an ideal current-controlled drive: the
/// current follows the torque command at once (`i = tau / k` held over the
/// period), so the current column of `A` over `k` is the torque input and
/// the current state is dropped (kept as a dummy with zero row and column).
fn torque_plant(p: &Params, kmh: f64) -> Discrete<9, 1> {
    let op = Operating {
        speed: sbw_model::kmh_to_ms(kmh),
        mu: 1.0,
    };
    let ss = coupled_state_space(&p.front_axle, &p.vehicle, &p.tire, op);
    let mut a = ss.a;
    let b: SVector<f64, 9> = a.column(2) / p.front_axle.motor.motor_constant;
    a.row_mut(2).fill(0.0);
    a.column_mut(2).fill(0.0);
    let mut d = StateSpace { a, b }.discretize(DT).expect("discretize");
    d.ad[(2, 2)] = 0.0;
    d
}

/// A linear step `xi+ = F xi + g r` built from a closure by evaluating it on
/// the unit vectors.
fn linearize<const N: usize>(
    step: impl Fn(&SVector<f64, N>, f64) -> SVector<f64, N>,
) -> (SMatrix<f64, N, N>, SVector<f64, N>) {
    let mut f = SMatrix::<f64, N, N>::zeros();
    for j in 0..N {
        let mut e = SVector::<f64, N>::zeros();
        e[j] = 1.0;
        f.set_column(j, &step(&e, 0.0));
    }
    (f, step(&SVector::zeros(), 1.0))
}

/// Largest rounding error per step of `xi+ = F xi + g r` over the states
/// `xis`, elementwise: a length-N dot product is off by at most `N eps`
/// times the sum of the magnitudes of its terms (Higham, Accuracy and
/// Stability, 3.1), and a step chains two (the command, then the plant).
fn rounding_per_step<const N: usize>(
    f: &SMatrix<f64, N, N>,
    g: &SVector<f64, N>,
    r: f64,
    xis: &[SVector<f64, N>],
) -> SVector<f64, N> {
    let gamma = 2.0 * N as f64 * f64::EPSILON;
    let fa = f.abs();
    let mut out = SVector::<f64, N>::zeros();
    for xi in xis {
        let m = (fa * xi.abs() + g.abs() * r.abs()) * gamma;
        out = out.sup(&m);
    }
    out
}

/// Zero steady-state error, with its bound: once a loop stays linear from
/// tick `n0` (unsaturated, error inside the integrator's band), its state
/// deviation from the equilibrium `xi_ss = (I - F)^-1 g r`, whose integrator
/// row forces the road-wheel angle (`row`) to equal `r` exactly, evolves as
/// `F^m (xi(n0) - xi_ss)` plus the rounding of every step since, each at
/// most `beta` ([`rounding_per_step`]) and propagated by `F^k`. So `m`
/// ticks after `n0` the error is at most
/// `|[F^m (xi(n0) - xi_ss)]_row| + sum_k |row of F^k| beta`.
fn steady_error_bound<const N: usize>(
    f: &SMatrix<f64, N, N>,
    g: &SVector<f64, N>,
    r: f64,
    row: usize,
    xi_n0: &SVector<f64, N>,
    m: usize,
    beta: &SVector<f64, N>,
) -> f64 {
    let eye = SMatrix::<f64, N, N>::identity();
    let xi_ss = (eye - f).try_inverse().expect("equilibrium") * (g * r);
    assert!(
        (xi_ss[row] - r).abs() <= 1e-12 * r.abs(),
        "the equilibrium has zero error: {} vs {r}",
        xi_ss[row]
    );
    let mut deviation = xi_n0 - xi_ss;
    let mut f_row = SMatrix::<f64, 1, N>::zeros();
    f_row[row] = 1.0;
    let mut rounding = 0.0;
    for _ in 0..m {
        rounding += f_row.abs().dot(&beta.transpose());
        f_row *= f;
        deviation = f * deviation;
    }
    deviation[row].abs() + rounding
}

#[test]
fn torque_mode_tracks_a_road_wheel_step_with_zero_steady_state_error() {
    // `passenger` only: the `paper` axle's stall torque (0.17 Nm, at a
    // motor geared 69:1 slower than its road wheels) cannot hold a degree
    // of road-wheel angle against a real tyre; its torque-mode design is
    // checked for stability on the coupled plant in `wheel_sync`'s tests.
    let kmh = 80.0;
    for name in ["passenger"] {
        let p = preset(name);
        let d = wheel_sync::design(
            &p.front_axle,
            &p.vehicle,
            &p.tire,
            &WheelSyncTuning::default(),
            Actuation::Torque,
            DT,
        )
        .expect("design");
        let plant = torque_plant(&p, kmh);
        let r = 5f64.to_radians();
        let (n_x, n_u) = d.feedforward(kmh);
        // the linear loop, state [plant (9), z]
        let (f, g) = linearize::<10>(|xi, r| {
            let x = xi.fixed_rows::<9>(0);
            let mut tau = n_u * r - d.k[(0, NX)] * xi[9];
            for i in 0..NX {
                tau -= d.k[(0, i)] * (x[i] - n_x[i] * r);
            }
            let mut out = SVector::<f64, 10>::zeros();
            out.fixed_rows_mut::<9>(0)
                .copy_from(&(plant.ad * x + plant.bd * tau));
            out[9] = xi[9] + DT * (x[5] - r);
            out
        });
        let rho = spectral_radius(&f).expect("eigenvalues");
        assert!(rho < 1.0);
        let mut x = SVector::<f64, 9>::zeros();
        let mut ws = WheelSync::default();
        let n_ticks = 10_000;
        let (mut n0, mut peak) = (0, 0.0f64);
        let mut xis = Vec::with_capacity(n_ticks + 1);
        for n in 0..n_ticks {
            let xi = SVector::<f64, 10>::from_fn(|i, _| if i < 9 { x[i] } else { ws.integral() });
            xis.push(xi);
            let x7 = x.fixed_rows::<NX>(0).into_owned();
            let (tau, sat) = ws.step(&d, &x7, r, kmh, d.command_limit(), DT);
            if sat || (x[5] - r).abs() > d.integral_band || n == 0 {
                n0 = n + 1;
            }
            x = plant.ad * x + plant.bd * tau;
            peak = peak.max(x[5]);
        }
        assert!(n0 < n_ticks, "{name}: the loop never became linear");
        let beta = rounding_per_step(&f, &g, r, &xis[n0..]);
        let bound = steady_error_bound(&f, &g, r, 5, &xis[n0], n_ticks - n0, &beta);
        let err = (x[5] - r).abs();
        println!(
            "{name} torque mode, true state: linear from {:.3} s, overshoot {:.2} %, \
             final error {err:.2e} rad, bound {bound:.2e} rad, spectral radius {rho:.5}",
            n0 as f64 * DT,
            100.0 * (peak - r) / r
        );
        assert!(err <= bound, "{name}: {err} > {bound}");
        // zero to solver precision: 1e-12 rad is ~1e-11 of the target
        assert!(bound <= 1e-12, "{name}: bound {bound}");
    }
}

/// The observer in the wheel-sync loop, torque mode, on the coupled plant.
struct ObservedRun {
    /// Road-wheel angle per tick, rad.
    angle: Vec<f64>,
    /// Joint loop state per tick: `[plant (9), previous estimate (8), z,
    /// previous torque command]`.
    xi: Vec<SVector<f64, 19>>,
    /// First tick from which the loop stayed linear.
    n0: usize,
}

/// The loop under test.
struct ObservedLoop<'a> {
    od: &'a ObserverDesign,
    wd: &'a WheelSyncDesign,
    plant: &'a Discrete<9, 1>,
    motor_constant: f64,
    kmh: f64,
    target: f64,
}

/// Runs the loop from rest; `sensors` = `(quantization step, current noise
/// rms, seed)`, `None` for ideal sensors.
fn run_with_observer(
    l: &ObservedLoop<'_>,
    n_ticks: usize,
    sensors: Option<(f64, f64, u64)>,
) -> ObservedRun {
    let (od, wd, plant, k, kmh, r) = (l.od, l.wd, l.plant, l.motor_constant, l.kmh, l.target);
    let mut rng = Rng(sensors.map_or(0, |s| s.2));
    let mut x = SVector::<f64, 9>::zeros();
    let mut obs = Observer::new();
    let mut ws = WheelSync::default();
    let mut tau_prev = 0.0;
    let mut out = ObservedRun {
        angle: Vec::with_capacity(n_ticks),
        xi: Vec::with_capacity(n_ticks),
        n0: 0,
    };
    for n in 0..n_ticks {
        let mut xi = SVector::<f64, 19>::zeros();
        xi.fixed_rows_mut::<9>(0).copy_from(&x);
        xi.fixed_rows_mut::<NO>(9).copy_from(obs.state());
        xi[17] = ws.integral();
        xi[18] = tau_prev;
        out.xi.push(xi);
        // the drive reports the current it held over the period just ended
        let (mut current, mut angle) = (tau_prev / k, x[0]);
        if let Some((q_step, sigma_i, _)) = sensors {
            current += sigma_i * rng.normal();
            angle = quantize(angle, q_step);
        }
        let e = obs.step(od, k * current, angle);
        let (tau, sat) = ws.step(
            wd,
            &e.front_axle_state(current),
            r,
            kmh,
            wd.command_limit(),
            DT,
        );
        if n == 0 || sat || (e.road_wheel_angle - r).abs() > wd.integral_band {
            out.n0 = n + 1;
        }
        x = plant.ad * x + plant.bd * tau;
        tau_prev = tau;
        out.angle.push(x[5]);
    }
    out
}

#[test]
fn observer_in_the_loop_tracks_the_step_in_torque_mode() {
    let p = preset("passenger");
    let kmh = 80.0;
    let r = 5f64.to_radians();
    let tuning = ObserverTuning {
        torque_sample: TorqueSample::End,
        ..Default::default()
    };
    let od = observer::design(&p.front_axle, &tuning, DT).expect("observer");
    let wd = wheel_sync::design(
        &p.front_axle,
        &p.vehicle,
        &p.tire,
        &WheelSyncTuning::default(),
        Actuation::Torque,
        DT,
    )
    .expect("wheel sync");
    let plant = torque_plant(&p, kmh);
    let k = p.front_axle.motor.motor_constant;
    let (q_step, sigma_i) = (tuning.quantization_step(), tuning.current_noise_a);
    let (n_x, n_u) = wd.feedforward(kmh);

    // The joint loop in its linear regime, state [plant (9), previous
    // estimate (8), z, previous torque], inputs r and the two noises.
    let joint = |xi: &SVector<f64, 19>, r: f64, n_i: f64, v: f64| {
        let xp = xi.fixed_rows::<9>(0).into_owned();
        let xh = xi.fixed_rows::<NO>(9).into_owned();
        let pred = od.ad * xh + od.bd * (xi[18] + k * n_i);
        let est = pred + od.m * (xp[0] + v - (od.c * pred)[0]);
        let x7 = [est[0], est[1], 0.0, est[2], est[3], est[4], est[5]];
        let mut tau = n_u * r - wd.k[(0, NX)] * xi[17];
        for i in 0..NX {
            tau -= wd.k[(0, i)] * (x7[i] - n_x[i] * r);
        }
        let mut out = SVector::<f64, 19>::zeros();
        out.fixed_rows_mut::<9>(0)
            .copy_from(&(plant.ad * xp + plant.bd * tau));
        out.fixed_rows_mut::<NO>(9).copy_from(&est);
        out[17] = xi[17] + DT * (est[4] - r);
        out[18] = tau;
        out
    };
    let (f, g) = linearize::<19>(|xi, r| joint(xi, r, 0.0, 0.0));
    let zero = SVector::<f64, 19>::zeros();
    let g_i = joint(&zero, 0.0, 1.0, 0.0);
    let g_v = joint(&zero, 0.0, 0.0, 1.0);
    let rho = spectral_radius(&f).expect("eigenvalues");
    assert!(rho < 1.0, "joint loop: {rho}");

    let n_ticks = 6000;
    let l = ObservedLoop {
        od: &od,
        wd: &wd,
        plant: &plant,
        motor_constant: k,
        kmh,
        target: r,
    };
    let truth = run_with_observer(&l, n_ticks, None);
    let noisy = run_with_observer(&l, n_ticks, Some((q_step, sigma_i, 7)));
    assert!(truth.n0 < n_ticks / 2 && noisy.n0 < n_ticks / 2, "settles");

    // 1. Ideal sensors: the observer is exact in steady state (the road
    // torque state absorbs the constant aligning torque), so the loop has
    // zero steady-state error; bound as for the true-state loop.
    let beta = rounding_per_step(&f, &g, r, &truth.xi[truth.n0..]);
    let last = n_ticks - 1;
    let bound = steady_error_bound(&f, &g, r, 5, &truth.xi[truth.n0], last - truth.n0, &beta);
    let err = (truth.xi[last][5] - r).abs();
    println!("ideal sensors: final error {err:.2e} rad, bound {bound:.2e} rad");
    assert!(err <= bound, "ideal sensors: {err} > {bound}");
    // zero to solver precision after 6 s
    assert!(bound <= 1e-12, "ideal sensors: bound {bound}");

    // 2. Realistic sensors: from the tick n1 both runs are linear, their
    // difference is F^(n - n1) (xi_noisy(n1) - xi_ideal(n1)) (computed)
    // plus the loop's response to the noises since n1: Gaussian current
    // noise (4 sigma of its steady-state covariance, which the partial sum
    // since n1 does not exceed) and the quantization error, bounded by
    // q/2 whatever its colour (l1 gain times q/2).
    let cov = lyapunov(&f, &(g_i * g_i.transpose() * (sigma_i * sigma_i)));
    let noise_bound = 4.0 * cov[(5, 5)].sqrt() + l1_gain(&f, &g_v, 5) * q_step / 2.0;
    let n1 = truth.n0.max(noisy.n0);
    let mut diff = noisy.xi[n1] - truth.xi[n1];
    let settle = 1000;
    let (mut e2, mut emax, mut count) = (0.0f64, 0.0f64, 0.0);
    for n in n1..n_ticks {
        let d_angle = noisy.xi[n][5] - truth.xi[n][5];
        assert!(
            d_angle.abs() <= diff[5].abs() + noise_bound,
            "tick {n}: {d_angle} > {} + {noise_bound}",
            diff[5].abs()
        );
        diff = f * diff;
        if n >= settle {
            let e = noisy.xi[n][5] - r;
            e2 += e * e;
            emax = emax.max(e.abs());
            count += 1.0;
        }
    }
    // the transient of the step with the true state fed back, for reference
    let mut reference = Vec::with_capacity(n_ticks);
    let (mut x, mut ws) = (SVector::<f64, 9>::zeros(), WheelSync::default());
    for _ in 0..n_ticks {
        let (tau, _) = ws.step(
            &wd,
            &x.fixed_rows::<NX>(0).into_owned(),
            r,
            kmh,
            wd.command_limit(),
            DT,
        );
        x = plant.ad * x + plant.bd * tau;
        reference.push(x[5]);
    }
    let peak = |a: &[f64]| a.iter().fold(f64::MIN, |m, &v| m.max(v));
    let rise = |a: &[f64]| a.iter().position(|&v| v >= 0.9 * r).unwrap_or(a.len()) as f64 * DT;
    println!(
        "torque mode, passenger, 80 km/h, 5 deg step: true state rise(90%) {:.1} ms \
         overshoot {:.2} %; observer, ideal sensors rise {:.1} ms overshoot {:.2} %, \
         final error {err:.1e} rad; observer, realistic sensors rise {:.1} ms overshoot \
         {:.2} %, after 1 s error rms {:.2e} deg max {:.2e} deg (bound on the noise \
         part {:.2e} deg), joint spectral radius {rho:.5}",
        rise(&reference) * 1e3,
        100.0 * (peak(&reference) - r) / r,
        rise(&truth.angle) * 1e3,
        100.0 * (peak(&truth.angle) - r) / r,
        rise(&noisy.angle) * 1e3,
        100.0 * (peak(&noisy.angle) - r) / r,
        (e2 / count).sqrt().to_degrees(),
        emax.to_degrees(),
        noise_bound.to_degrees()
    );
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 128,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Any finite inputs give a finite estimate (absurd ones are refused).
    #[test]
    fn estimate_is_finite_for_any_finite_input(
        samples in proptest::collection::vec((-1e6f64..1e6, -1e3f64..1e3, any::<bool>()), 1..200),
        delay_ticks in 0u8..=1,
    ) {
        let p = preset("passenger");
        let t = ObserverTuning { delay_ticks, ..Default::default() };
        let d = observer::design(&p.front_axle, &t, DT).expect("design");
        let mut o = Observer::new();
        for (torque, angle, fresh) in samples {
            let e = if fresh { o.step(&d, torque, angle) } else { o.predict(&d, torque) };
            prop_assert!(e.road_torque.is_finite() && e.road_wheel_angle.is_finite());
            prop_assert!(o.state().iter().all(|v| v.is_finite()));
        }
    }
}
