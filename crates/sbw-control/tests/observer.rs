//! The front-axle observer against an exact simulation of the plant with
//! realistic sensors (a quantized encoder, a noisy current, and a drive on
//! a bus that delivers the whole sample, angle and current, one period
//! late), and wheel synchronization with the true state and with the
//! observer's estimate in the loop.
//!
//! Every tolerance is derived next to its assertion from the noise model,
//! the steady-state error covariance, the truth's own motion or the closed
//! loop's linear algebra, never fitted to the result. Independent of the
//! code under test: the plant simulations (the 7-state front axle with the
//! exact mean current per period; the 9-state coupled plant with an ideal
//! current drive or with the voltage), the Riccati residual, the error
//! decompositions.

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

/// `sum_j |h^T F^j g|`: the l1 norm of the impulse response from a scalar
/// input entering through `g` to the linear combination `h^T xi`, so a
/// bounded input `|v| <= b` moves it by at most this times `b`.
fn l1_gain<const N: usize>(
    f: &SMatrix<f64, N, N>,
    g: &SVector<f64, N>,
    h: &SVector<f64, N>,
) -> f64 {
    let mut v = *g;
    let mut sum = 0.0;
    for _ in 0..10_000_000 {
        sum += h.dot(&v).abs();
        v = f * v;
        if v.norm() < 1e-18 * g.norm() {
            return sum;
        }
    }
    f64::INFINITY
}

/// The unit vector `e_i`.
fn unit<const N: usize>(i: usize) -> SVector<f64, N> {
    let mut e = SVector::<f64, N>::zeros();
    e[i] = 1.0;
    e
}

/// The observer layout of a front-axle state (7, or 8 with the current's
/// integral) given the road torque.
fn to_observer<const N: usize>(x: &SVector<f64, N>, road_torque: f64) -> SVector<f64, NO> {
    SVector::<f64, NO>::from([x[0], x[1], x[3], x[4], x[5], x[6], road_torque])
}

/// The noise part of the estimate error, per state, derived from the
/// design alone (before any run):
///
/// - current noise: the filter at the sample's time sees the input error
///   `k (w n_j + (1 - w) n_j-1)` (the weighting of [`TorqueSample`], an
///   MA(1) sequence for `Mean`), so its error and the latest sample's noise
///   form a linear system driven by white noise, `z = [e (7), n_j]`,
///   `z+ = [Phi e - g_u k ((1-w) n_j + w n_j+1); n_j+1]`, `g_u = (I - M C)
///   Bd`, whose steady-state covariance is exact. The returned estimate is
///   `H z`: `e` with delay 0, `Ad e - Bd k n_j` with delay 1 (the forward
///   prediction holds the noisy latest sample). Bound: 4 sigma of `H z`.
/// - quantization: `e` takes `-M v` each sample and the estimate `Ad e`
///   (delay 1), so a bounded `|v| <= q/2` of any colour moves state `i` by
///   at most `sum_j |h^T Phi^j M| q/2`, `h = e_i` or row `i` of `Ad`.
///
/// Returns `(4 sigma of the current-noise part, quantization worst case)`.
fn noise_parts(
    d: &ObserverDesign,
    motor_constant: f64,
    sigma_i: f64,
    q_step: f64,
) -> (SVector<f64, NO>, SVector<f64, NO>) {
    let k = motor_constant;
    let w = d.end_weight;
    let eye = SMatrix::<f64, NO, NO>::identity();
    let i_mc = eye - d.m * d.c;
    let phi = i_mc * d.ad;
    let g_u = i_mc * d.bd;
    let mut f = SMatrix::<f64, 8, 8>::zeros();
    f.fixed_view_mut::<NO, NO>(0, 0).copy_from(&phi);
    f.fixed_view_mut::<NO, 1>(0, NO)
        .copy_from(&(-g_u * (k * (1.0 - w))));
    let mut g = SVector::<f64, 8>::zeros();
    g.fixed_rows_mut::<NO>(0).copy_from(&(-g_u * (k * w)));
    g[NO] = 1.0;
    let cov = lyapunov(&f, &(g * g.transpose() * (sigma_i * sigma_i)));
    let mut h = SMatrix::<f64, NO, 8>::zeros();
    if d.delay_ticks == 0 {
        h.fixed_view_mut::<NO, NO>(0, 0).copy_from(&eye);
    } else {
        h.fixed_view_mut::<NO, NO>(0, 0).copy_from(&d.ad);
        h.fixed_view_mut::<NO, 1>(0, NO).copy_from(&(-d.bd * k));
    }
    let cov_now = h * cov * h.transpose();
    let current = SVector::<f64, NO>::from_fn(|i, _| 4.0 * cov_now[(i, i)].sqrt());
    let quant = SVector::<f64, NO>::from_fn(|i, _| {
        let row = if d.delay_ticks == 0 {
            unit::<NO>(i)
        } else {
            d.ad.row(i).transpose()
        };
        l1_gain(&phi, &(-d.m), &row) * q_step / 2.0
    });
    (current, quant)
}

#[test]
fn error_dynamics_are_stable_for_both_presets_and_delays() {
    for name in ["passenger", "paper"] {
        let p = preset(name);
        let d0 = observer::design(&p.front_axle, &ObserverTuning::default(), DT).expect("design");
        for delay_ticks in [0, 1] {
            let t = ObserverTuning {
                delay_ticks,
                ..Default::default()
            };
            let d = observer::design(&p.front_axle, &t, DT).expect("design");
            // the filter runs at the sample's time with the same model,
            // measurement and gain whatever the delay
            assert_eq!(
                (d.ad, d.bd, d.c, d.m, d.p),
                (d0.ad, d0.bd, d0.c, d0.m, d0.p)
            );
            assert_eq!(d.c[idx::MOTOR_ANGLE], 1.0);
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
            let scaled = |m: &SMatrix<f64, NO, NO>, tol: f64, what: &str| {
                for i in 0..NO {
                    for j in 0..NO {
                        let scale = (pp[(i, i)] * pp[(j, j)]).sqrt();
                        assert!(
                            m[(i, j)].abs() <= tol * scale,
                            "{name} delay {delay_ticks}: {what} ({i},{j}) {} vs {scale}",
                            m[(i, j)]
                        );
                    }
                }
            };
            scaled(&res, 1e-8, "residual");
            assert!(pp.cholesky().is_some(), "P positive definite");
            // the filtered gain and covariance follow from P
            let m = pp * c.transpose() / s;
            assert!((m - d.m).norm() <= 1e-12 * m.norm());
            let p_post = (SMatrix::<f64, NO, NO>::identity() - m * c) * pp;
            scaled(&(p_post - d.p_post), 1e-10, "p_post");
            // the returned estimate's covariance: p_post at the sample's
            // time, one period of open-loop uncertainty on top with delay 1,
            // which is the a-priori P again (the Riccati equation's
            // time update)
            if delay_ticks == 0 {
                assert_eq!(d.p_now, d.p_post);
            } else {
                scaled(
                    &(a * d.p_post * a.transpose() + q - d.p_now),
                    1e-10,
                    "p_now",
                );
                scaled(&(d.p_now - pp), 1e-8, "p_now vs P");
            }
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
/// angle quantized at 8192 counts per turn, the current with 0.1 A rms
/// Gaussian noise, the whole sample (angle and current, measured together)
/// delivered `delay_ticks` after it was measured, as a drive on a bus does.
/// The estimate a tick returns is compared with the true state at the
/// tick's time.
fn observe_front_axle(delay_ticks: u8, seed: u64) -> Figures {
    let p = preset("passenger");
    let fa = p.front_axle;
    let tuning = ObserverTuning {
        delay_ticks,
        ..Default::default()
    };
    assert_eq!(tuning.torque_sample, TorqueSample::Mean, "our voltage loop");
    let d = observer::design(&fa, &tuning, DT).expect("design");
    // the same filter without the forward prediction, for a cross-check
    let d0 = observer::design(
        &fa,
        &ObserverTuning {
            delay_ticks: 0,
            ..tuning
        },
        DT,
    )
    .expect("design");

    // Truth: the 7-state front axle with the integral of the current as an
    // 8th state, so the exact mean current of each period is known. It does
    // not depend on the observer: simulated first.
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
    let n_ticks = 5000;
    let mut xs = Vec::with_capacity(n_ticks + 1);
    let mut x = SVector::<f64, 8>::zeros();
    for n in 0..=n_ticks {
        xs.push(x);
        x = truth.ad * x + truth.bd * nalgebra::Vector2::new(voltage(n), road_torque);
    }
    // the exact mean current over the period j -> j+1
    let mean_current = |j: usize| (xs[j + 1][7] - xs[j][7]) / DT;

    // --- Tolerance, derived before the run ---------------------------
    // The filter runs at the samples' times. Its error e = x - x_hat
    // (observer layout) at a sample's time is, for a linear filter, the sum
    // of three parts:
    // 1. the priming error e0 propagated by the error dynamics,
    //    Phi^j e0, Phi = (I - M C) Ad (deterministic, computed below);
    // 2. the response to the input error of the trapezoid rule (the
    //    observer holds k (i_j + i_j+1)/2 over a period, the truth applies
    //    the exact mean k i_bar_j): m+ = Phi m + (I - M C) Bd du_j, du_j from
    //    the truth alone (deterministic, computed below). The remaining
    //    model error, the torque's slope within a period acting on the
    //    mechanics (O(dt^3 |A B| |u'|) ~ 1e-7 rad of motor angle per period
    //    here, 1e-4 of a count), is neglected;
    // 3. the response to the noises, zero mean ([`noise_parts`]): 4 sigma
    //    of the exact covariance of the current noise's part (its MA(1)
    //    colouring included) plus the worst case of the quantization,
    //    bounded |v| <= q/2 of any colour (correlated where the motor turns
    //    slowly), l1 gain times q/2. Or 4 sqrt(p_now) from the design if
    //    larger: it includes the road torque's random walk, which the truth
    //    does not have. The noise bound is the larger of the two.
    // 4. With delay 1 the estimate is the filter's state at the sample's
    //    time j predicted one period forward, to the tick j + 1, with the
    //    sample's torque k i_meas_j held: its error is
    //    Ad e_j + Bd (k i_bar_j - k i_meas_j). Parts 1 and 2 arrive through
    //    Ad; the noise of i_meas_j is in part 3 (noise_parts carries the
    //    forward prediction); the rest, Bd k (i_bar_j - i_j), is the truth's
    //    own current change over a period, bounded by |Bd| k
    //    max_j |i_bar_j - i_j| computed from the truth here.
    let eye = SMatrix::<f64, NO, NO>::identity();
    let i_mc = eye - d.m * d.c;
    let phi = i_mc * d.ad;
    let g_u = i_mc * d.bd;
    let w_end = d.end_weight;
    let (current_part, quant_part) = noise_parts(&d, k, sigma_i, q_step);
    let hold_change = if delay_ticks == 0 {
        0.0
    } else {
        (0..n_ticks)
            .map(|j| (mean_current(j) - xs[j][2]).abs())
            .fold(0.0, f64::max)
    };
    let bound = |i: usize| {
        let p_bound = 4.0 * d.p_now[(i, i)].sqrt();
        let worst = current_part[i] + quant_part[i];
        let hold = d.bd[i].abs() * k * hold_change;
        println!(
            "  state {i}: 4 sqrt(p_now) {p_bound:.3e}, 4 sigma(current) + l1 q/2 \
             {worst:.3e}, held-torque term {hold:.3e}"
        );
        p_bound.max(worst) + hold
    };
    let bound_torque = bound(idx::ROAD_TORQUE);
    let bound_angle = bound(idx::ROAD_WHEEL_ANGLE);

    let mut rng = Rng(seed);
    let mut obs = Observer::new();
    let mut filter0 = Observer::new();
    let mut samples = Vec::with_capacity(n_ticks);
    let mut e_det = SVector::<f64, NO>::zeros();
    let mut e_model = SVector::<f64, NO>::zeros();
    let settle = 500;
    let (mut t2, mut tmax, mut a2, mut amax) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let delay = usize::from(delay_ticks);
    for n in 0..n_ticks {
        // the drive measures at the tick and delivers `delay` ticks later
        samples.push((
            quantize(xs[n][0], q_step),
            xs[n][2] + sigma_i * rng.normal(),
        ));
        if n < delay {
            continue;
        }
        let j = n - delay;
        let (angle, current) = samples[j];
        obs.step(&d, k * current, angle);
        // the filter is the delay-0 filter on the same samples, and the
        // estimate its state predicted one period with the torque held
        filter0.step(&d0, k * current, angle);
        assert_eq!(obs.state(), filter0.state());
        let forward = if delay == 0 {
            *obs.state()
        } else {
            d.ad * obs.state() + d.bd * (k * current)
        };
        assert!((obs.state_now() - forward).norm() <= 1e-12 * forward.norm());
        if j == 0 {
            e_det = to_observer(&xs[0], road_torque) - obs.state();
        }
        // the estimate against the truth at the tick's time
        let e = to_observer(&xs[n], road_torque) - obs.state_now();
        let (det, model) = if delay == 0 {
            (e_det, e_model)
        } else {
            (d.ad * e_det, d.ad * e_model)
        };
        for (i, bound) in [
            (idx::ROAD_TORQUE, bound_torque),
            (idx::ROAD_WHEEL_ANGLE, bound_angle),
        ] {
            let envelope = det[i].abs() + model[i].abs() + bound;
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
        // the period j -> j+1, from the truth alone
        let sample_rule = w_end * xs[j + 1][2] + (1.0 - w_end) * xs[j][2];
        let du = k * (mean_current(j) - sample_rule);
        e_det = phi * e_det;
        e_model = phi * e_model + g_u * du;
    }
    let count = (n_ticks - settle) as f64;
    assert!(
        e_det[idx::ROAD_TORQUE].abs() < 1e-6 * bound_torque,
        "the priming transient has died out"
    );
    println!(
        "  model-error part at the end: torque {:.3e} Nm, angle {:.3e} rad; \
         largest current change over a period (truth) {hold_change:.3e} A",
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
fn one_tick_delay_variant_converges_on_a_whole_sample_delay() {
    let f = observe_front_axle(1, 2);
    println!(
        "delay 1 (whole sample), after 0.5 s, against the truth at the tick: road torque \
         error rms {:.3} Nm max {:.3} Nm; road-wheel angle error rms {:.2e} deg max {:.2e} deg",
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

/// Joint loop state of the observer in the wheel-sync loop: `[plant (9),
/// filter state (7), z, tau_n-1, tau_n-2, motor angle at n-1]` (the last
/// three: the commands of the two previous ticks and the previous angle,
/// what a drive delivering the whole sample one tick late reports).
const NJ: usize = 20;

/// The observer in the wheel-sync loop, torque mode, on the coupled plant.
struct ObservedRun {
    /// Road-wheel angle per tick, rad.
    angle: Vec<f64>,
    /// Joint loop state per tick.
    xi: Vec<SVector<f64, NJ>>,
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
    /// Age of the whole sample (angle and current) the drive delivers,
    /// ticks.
    sensor_delay: usize,
    /// The observer's forward prediction holds the previous command
    /// ([`Observer::step_with_hold`]) instead of the sample's torque.
    hold_command: bool,
}

impl ObservedLoop<'_> {
    /// One step of the joint loop in its linear regime ([`NJ`]), inputs the
    /// target and the two noises of the delivered sample. The observer as
    /// its module doc states it: the filter at the sample's time (End
    /// rule), the estimate its state predicted one period with the sample's
    /// torque or the previous command held (delay 1).
    fn joint(&self, xi: &SVector<f64, NJ>, r: f64, n_i: f64, v: f64) -> SVector<f64, NJ> {
        let (od, wd, plant, k) = (self.od, self.wd, self.plant, self.motor_constant);
        let (n_x, n_u) = wd.feedforward(self.kmh);
        let xp = xi.fixed_rows::<9>(0).into_owned();
        let xh = xi.fixed_rows::<NO>(9).into_owned();
        let (z, tau1, tau2, angle1) = (xi[16], xi[17], xi[18], xi[19]);
        let (angle, tau_s) = if self.sensor_delay == 0 {
            (xp[0], tau1)
        } else {
            (angle1, tau2)
        };
        let tau_m = tau_s + k * n_i;
        let pred = od.ad * xh + od.bd * tau_m;
        let est = pred + od.m * (angle + v - (od.c * pred)[0]);
        let now = if od.delay_ticks == 0 {
            est
        } else if self.hold_command {
            od.ad * est + od.bd * tau1
        } else {
            od.ad * est + od.bd * tau_m
        };
        let x7 = [now[0], now[1], 0.0, now[2], now[3], now[4], now[5]];
        let mut tau = n_u * r - wd.k[(0, NX)] * z;
        for i in 0..NX {
            tau -= wd.k[(0, i)] * (x7[i] - n_x[i] * r);
        }
        let mut out = SVector::<f64, NJ>::zeros();
        out.fixed_rows_mut::<9>(0)
            .copy_from(&(plant.ad * xp + plant.bd * tau));
        out.fixed_rows_mut::<NO>(9).copy_from(&est);
        out[16] = z + DT * (now[4] - r);
        out[17] = tau;
        out[18] = tau1;
        out[19] = xp[0];
        out
    }
}

/// Runs the loop from rest; `sensors` = `(quantization step, current noise
/// rms, seed)`, `None` for ideal sensors. The drive measures the angle and
/// the current it held over the period just ended at each tick and
/// delivers them together `sensor_delay` ticks later; until the first
/// delivery the command is zero (nothing to estimate from).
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
    let (mut tau1, mut tau2, mut angle1) = (0.0, 0.0, 0.0);
    let mut pending = None;
    let mut out = ObservedRun {
        angle: Vec::with_capacity(n_ticks),
        xi: Vec::with_capacity(n_ticks),
        n0: 0,
    };
    for n in 0..n_ticks {
        let mut xi = SVector::<f64, NJ>::zeros();
        xi.fixed_rows_mut::<9>(0).copy_from(&x);
        xi.fixed_rows_mut::<NO>(9).copy_from(obs.state());
        xi[16] = ws.integral();
        xi[17] = tau1;
        xi[18] = tau2;
        xi[19] = angle1;
        out.xi.push(xi);
        // the drive reports the current it held over the period just ended
        let (mut current, mut angle) = (tau1 / k, x[0]);
        if let Some((q_step, sigma_i, _)) = sensors {
            current += sigma_i * rng.normal();
            angle = quantize(angle, q_step);
        }
        let delivered = if l.sensor_delay == 0 {
            Some((current, angle))
        } else {
            pending.replace((current, angle))
        };
        let was_primed = obs.is_primed();
        let tau = match delivered {
            Some((current, angle)) => {
                let e = if l.hold_command {
                    obs.step_with_hold(od, k * current, angle, tau1)
                } else {
                    obs.step(od, k * current, angle)
                };
                let (tau, sat) = ws.step(
                    wd,
                    &e.front_axle_state(current),
                    r,
                    kmh,
                    wd.command_limit(),
                    DT,
                );
                if !was_primed || sat || (e.road_wheel_angle - r).abs() > wd.integral_band {
                    out.n0 = n + 1;
                }
                tau
            }
            None => {
                out.n0 = n + 1;
                0.0
            }
        };
        angle1 = x[0];
        x = plant.ad * x + plant.bd * tau;
        tau2 = tau1;
        tau1 = tau;
        out.angle.push(x[5]);
    }
    out
}

/// The true-state loop's step transient, for reference.
fn true_state_step(
    wd: &WheelSyncDesign,
    plant: &Discrete<9, 1>,
    kmh: f64,
    r: f64,
    n: usize,
) -> Vec<f64> {
    let mut reference = Vec::with_capacity(n);
    let (mut x, mut ws) = (SVector::<f64, 9>::zeros(), WheelSync::default());
    for _ in 0..n {
        let (tau, _) = ws.step(
            wd,
            &x.fixed_rows::<NX>(0).into_owned(),
            r,
            kmh,
            wd.command_limit(),
            DT,
        );
        x = plant.ad * x + plant.bd * tau;
        reference.push(x[5]);
    }
    reference
}

/// The step test with the observer in the loop, the sensors and the
/// observer both `delay_ticks` (the whole sample), the forward prediction
/// holding the previous command when `hold_command`.
fn torque_mode_with_observer(delay_ticks: u8, hold_command: bool) {
    let p = preset("passenger");
    let kmh = 80.0;
    let r = 5f64.to_radians();
    let tuning = ObserverTuning {
        torque_sample: TorqueSample::End,
        delay_ticks,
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
    assert_eq!(
        od.end_weight, 1.0,
        "End: the torque over a period is its end sample"
    );
    assert_eq!(wd.k[(0, 2)], 0.0, "torque mode: no gain on the current");
    let plant = torque_plant(&p, kmh);
    let k = p.front_axle.motor.motor_constant;
    let (q_step, sigma_i) = (tuning.quantization_step(), tuning.current_noise_a);
    let l = ObservedLoop {
        od: &od,
        wd: &wd,
        plant: &plant,
        motor_constant: k,
        kmh,
        target: r,
        sensor_delay: usize::from(delay_ticks),
        hold_command,
    };

    let (f, g) = linearize::<NJ>(|xi, r| l.joint(xi, r, 0.0, 0.0));
    let zero = SVector::<f64, NJ>::zeros();
    let g_i = l.joint(&zero, 0.0, 1.0, 0.0);
    let g_v = l.joint(&zero, 0.0, 0.0, 1.0);
    let rho = spectral_radius(&f).expect("eigenvalues");
    assert!(rho < 1.0, "delay {delay_ticks}: joint loop {rho}");

    let n_ticks = 6000;
    let truth = run_with_observer(&l, n_ticks, None);
    let noisy = run_with_observer(&l, n_ticks, Some((q_step, sigma_i, 7)));
    assert!(truth.n0 < n_ticks / 2 && noisy.n0 < n_ticks / 2, "settles");

    // 1. Ideal sensors: the observer is exact in steady state (the road
    // torque state absorbs the constant aligning torque, and at rest the
    // held torque is the true one), so the loop has zero steady-state
    // error; bound as for the true-state loop.
    let beta = rounding_per_step(&f, &g, r, &truth.xi[truth.n0..]);
    let last = n_ticks - 1;
    let bound = steady_error_bound(&f, &g, r, 5, &truth.xi[truth.n0], last - truth.n0, &beta);
    let err = (truth.xi[last][5] - r).abs();
    println!(
        "delay {delay_ticks}, ideal sensors: final error {err:.2e} rad, bound {bound:.2e} rad"
    );
    assert!(err <= bound, "ideal sensors: {err} > {bound}");
    // zero to solver precision after 6 s: 1e-11 rad is ~1e-10 of the
    // target (the rounding part, 2 N eps per step over the slow integrator
    // mode's ~1/(1 - rho) = 180 steps, is ~1e-12 for the 20-state loop)
    assert!(bound <= 1e-11, "ideal sensors: bound {bound}");

    // 2. Realistic sensors: from the tick n1 both runs are linear, their
    // difference is F^(n - n1) (xi_noisy(n1) - xi_ideal(n1)) (computed)
    // plus the loop's response to the noises since n1: Gaussian current
    // noise (4 sigma of its steady-state covariance, which the partial sum
    // since n1 does not exceed) and the quantization error, bounded by
    // q/2 whatever its colour (l1 gain times q/2).
    let cov = lyapunov(&f, &(g_i * g_i.transpose() * (sigma_i * sigma_i)));
    let noise_bound = 4.0 * cov[(5, 5)].sqrt() + l1_gain(&f, &g_v, &unit(5)) * q_step / 2.0;
    let n1 = truth.n0.max(noisy.n0);
    let mut diff = noisy.xi[n1] - truth.xi[n1];
    let settle = 1000;
    let (mut e2, mut emax, mut count) = (0.0f64, 0.0f64, 0.0);
    for n in n1..n_ticks {
        let d_angle = noisy.xi[n][5] - truth.xi[n][5];
        assert!(
            d_angle.abs() <= diff[5].abs() + noise_bound,
            "delay {delay_ticks}, tick {n}: {d_angle} > {} + {noise_bound}",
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
    let reference = true_state_step(&wd, &plant, kmh, r, n_ticks);
    let peak = |a: &[f64]| a.iter().fold(f64::MIN, |m, &v| m.max(v));
    let rise = |a: &[f64]| a.iter().position(|&v| v >= 0.9 * r).unwrap_or(a.len()) as f64 * DT;
    println!(
        "torque mode, passenger, 80 km/h, 5 deg step, whole-sample delay {delay_ticks} \
         (hold command {hold_command}): true state rise(90%) {:.1} ms overshoot {:.2} %; \
         observer, ideal sensors rise {:.1} ms overshoot {:.2} %, final error {err:.1e} \
         rad; observer, realistic sensors rise {:.1} ms overshoot {:.2} %, after 1 s \
         error rms {:.2e} deg max {:.2e} deg (bound on the noise part {:.2e} deg), joint \
         spectral radius {rho:.5}",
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

#[test]
fn observer_in_the_loop_tracks_the_step_in_torque_mode() {
    torque_mode_with_observer(0, false);
}

#[test]
fn observer_in_the_loop_tracks_the_step_with_the_whole_sample_one_tick_old() {
    // The forward prediction holding the sample's torque, the command of
    // two ticks ago, feeds the previous command back one tick late: the
    // joint loop (the same linearization as the runs) is unstable with the
    // stiff torque-mode gains. Holding the command the drive holds over
    // that period (Observer::step_with_hold) restores the loop.
    let p = preset("passenger");
    let kmh = 80.0;
    let tuning = ObserverTuning {
        torque_sample: TorqueSample::End,
        ..Default::default()
    };
    assert_eq!(tuning.delay_ticks, 1);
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
    let mut l = ObservedLoop {
        od: &od,
        wd: &wd,
        plant: &plant,
        motor_constant: p.front_axle.motor.motor_constant,
        kmh,
        target: 0.0,
        sensor_delay: 1,
        hold_command: false,
    };
    let rho_sample =
        spectral_radius(&linearize::<NJ>(|xi, r| l.joint(xi, r, 0.0, 0.0)).0).expect("eigenvalues");
    l.hold_command = true;
    let rho_command =
        spectral_radius(&linearize::<NJ>(|xi, r| l.joint(xi, r, 0.0, 0.0)).0).expect("eigenvalues");
    println!(
        "torque mode, whole sample one tick old: joint spectral radius {rho_sample:.4} \
         holding the sample's torque, {rho_command:.5} holding the previous command"
    );
    assert!(rho_sample > 1.0 && rho_command < 1.0);
    torque_mode_with_observer(1, true);
}

/// The default (voltage) actuation in closed loop: wheel sync on the
/// observer's estimate, the 9-state coupled plant driven by the voltage at
/// 80 km/h, the road-wheel target a 45 deg steering-wheel sine at 0.5 Hz
/// (the driver input of configs/paper.toml; 3 deg at the road wheels
/// through the 15:1 ratio), the drive delivering the whole sample (angle
/// and current) one tick after it measured it.
struct SineRun {
    /// True plant state per tick.
    xs: Vec<SVector<f64, 9>>,
    /// The filter's state after each tick (zero before the first sample).
    filter: Vec<SVector<f64, NO>>,
    /// The estimate returned at each tick.
    now: Vec<SVector<f64, NO>>,
}

const SINE_TICKS: usize = 6000;

fn sine_with_delayed_sensors(
    p: &Params,
    od: &ObserverDesign,
    kmh: f64,
    sensors: Option<(f64, f64, u64)>,
) -> SineRun {
    let wd = wheel_sync::design(
        &p.front_axle,
        &p.vehicle,
        &p.tire,
        &WheelSyncTuning::default(),
        Actuation::Voltage,
        DT,
    )
    .expect("wheel sync");
    let op = Operating {
        speed: sbw_model::kmh_to_ms(kmh),
        mu: 1.0,
    };
    let plant = coupled_state_space(&p.front_axle, &p.vehicle, &p.tire, op)
        .discretize(DT)
        .expect("discretize");
    let k = p.front_axle.motor.motor_constant;
    let amplitude = 45f64.to_radians() / p.steering_ratio;
    let target = |n: usize| amplitude * libm::sin(TAU * 0.5 * n as f64 * DT);
    let mut rng = Rng(sensors.map_or(0, |s| s.2));
    let mut x = SVector::<f64, 9>::zeros();
    let mut obs = Observer::new();
    let mut ws = WheelSync::default();
    let mut pending: Option<(f64, f64)> = None;
    let mut run = SineRun {
        xs: Vec::with_capacity(SINE_TICKS),
        filter: Vec::with_capacity(SINE_TICKS),
        now: Vec::with_capacity(SINE_TICKS),
    };
    for n in 0..SINE_TICKS {
        run.xs.push(x);
        let (mut current, mut angle) = (x[2], x[0]);
        if let Some((q_step, sigma_i, _)) = sensors {
            current += sigma_i * rng.normal();
            angle = quantize(angle, q_step);
        }
        // measured now, delivered at the next tick
        let voltage = match pending.replace((current, angle)) {
            Some((current, angle)) => {
                let e = obs.step(od, k * current, angle);
                // as the controller does: the sample's current in the state
                ws.step(
                    &wd,
                    &e.front_axle_state(current),
                    target(n),
                    kmh,
                    wd.command_limit(),
                    DT,
                )
                .0
            }
            None => 0.0,
        };
        run.filter.push(*obs.state());
        run.now.push(*obs.state_now());
        x = plant.ad * x + plant.bd * nalgebra::Vector2::new(voltage, 0.0);
    }
    run
}

/// One tick of [`road_wheel_envelope`].
struct EnvelopeTick {
    /// The estimate's road-wheel angle error against the truth at the tick,
    /// rad.
    error: f64,
    /// Its bound, rad.
    bound: f64,
    /// The deterministic part of the error of an estimate of the tick's
    /// state from the sample one tick old (the bound without the noise
    /// part and with the truth's own one-period residual at this tick), rad.
    deterministic: f64,
    /// The truth's road-wheel motion over the last period, rad.
    motion: f64,
}

/// Per tick, the bound on the road-wheel angle error of an estimate of the
/// tick's state made by the filter `d` from the samples one tick old, and
/// the estimate's actual error against the truth at the tick. Derived from
/// the truth alone (the same decomposition as [`observe_front_axle`]): the
/// filter's error at the sample's time j is the priming error through
/// `Phi^j`, plus the truth's residual against the model, `w_j = X_j - Ad
/// X_j-1 - Bd k (w i_j + (1-w) i_j-1)` (the aligning torque moving with the
/// vehicle instead of walking, the current's curvature within a period)
/// through `m+ = Phi m + (I - M C) w`, plus the noise part `noise` (derived
/// before the run); the forward prediction carries the first two by `Ad`
/// and adds the truth's own change over the period not explained by the
/// held sample, `X_j+1 - Ad X_j - Bd k i_j`, bounded by its largest value
/// over the run. Rounding: 1e-12 rad, 1e-10 of the 3 deg amplitude, far
/// above the filter's (a few eps of the states per step through the stable
/// error dynamics).
fn road_wheel_envelope(
    p: &Params,
    d: &ObserverDesign,
    kmh: f64,
    run: &SineRun,
    noise: f64,
) -> Vec<EnvelopeTick> {
    let fa = &p.front_axle;
    let k = fa.motor.motor_constant;
    let v = sbw_model::kmh_to_ms(kmh);
    let c_align = p.vehicle.c_f * p.tire.total_trail();
    // the plant's aligning torque c (beta + l_f r / V - delta_f), mu = 1
    let truth =
        |x: &SVector<f64, 9>| to_observer(x, c_align * (x[8] + p.vehicle.l_f * x[7] / v - x[5]));
    let xs: Vec<SVector<f64, NO>> = run.xs.iter().map(truth).collect();
    let current = |j: usize| run.xs[j][2];
    let eye = SMatrix::<f64, NO, NO>::identity();
    let i_mc = eye - d.m * d.c;
    let phi = i_mc * d.ad;
    let w_end = d.end_weight;
    let i = idx::ROAD_WHEEL_ANGLE;
    let forward_residual = |j: usize| xs[j + 1] - d.ad * xs[j] - d.bd * (k * current(j));
    let hold = (0..SINE_TICKS - 1)
        .map(|j| forward_residual(j)[i].abs())
        .fold(0.0, f64::max);
    let rounding = 1e-12;
    // sample 0 primes at tick 1
    let mut e_det = xs[0] - run.filter[1];
    let mut e_model = SVector::<f64, NO>::zeros();
    let mut out = Vec::with_capacity(SINE_TICKS);
    for j in 0..SINE_TICKS - 1 {
        if j > 0 {
            let residual = xs[j]
                - d.ad * xs[j - 1]
                - d.bd * (k * (w_end * current(j) + (1.0 - w_end) * current(j - 1)));
            e_det = phi * e_det;
            e_model = phi * e_model + i_mc * residual;
        }
        let n = j + 1;
        let (det, model) = ((d.ad * e_det)[i], (d.ad * e_model)[i]);
        out.push(EnvelopeTick {
            error: (xs[n] - run.now[n])[i],
            bound: det.abs() + model.abs() + hold + noise + rounding,
            deterministic: det + model + forward_residual(j)[i],
            motion: xs[n][i] - xs[j][i],
        });
    }
    out
}

#[test]
fn whole_sample_delay_needs_the_forward_prediction_in_closed_loop() {
    let p = preset("passenger");
    let kmh = 80.0;
    let t1 = ObserverTuning::default();
    assert_eq!(t1.delay_ticks, 1);
    let t0 = ObserverTuning {
        delay_ticks: 0,
        ..t1
    };
    let d1 = observer::design(&p.front_axle, &t1, DT).expect("design");
    let d0 = observer::design(&p.front_axle, &t0, DT).expect("design");
    let k = p.front_axle.motor.motor_constant;
    let (q_step, sigma_i) = (t1.quantization_step(), t1.current_noise_a);
    // the noise part of an estimate of the tick's state from a sample one
    // tick old, derived before the runs ([`noise_parts`] for delay 1)
    let (current_part, quant_part) = noise_parts(&d1, k, sigma_i, q_step);
    let noise = current_part[idx::ROAD_WHEEL_ANGLE] + quant_part[idx::ROAD_WHEEL_ANGLE];
    let settle = 1000;
    for (ideal, sensors, noise) in [
        (true, None, 0.0),
        (false, Some((q_step, sigma_i, 11)), noise),
    ] {
        for (delay_ticks, od) in [(1, &d1), (0, &d0)] {
            let run = sine_with_delayed_sensors(&p, od, kmh, sensors);
            // the bound is the delay-1 filter's (the same filter as delay
            // 0's), on this run's truth
            let env = road_wheel_envelope(&p, &d1, kmh, &run, noise);
            let outside = env.iter().filter(|t| t.error.abs() > t.bound).count();
            let settled = &env[settle..];
            let rms = (settled.iter().map(|t| t.error * t.error).sum::<f64>()
                / settled.len() as f64)
                .sqrt();
            let max = settled.iter().fold(0.0f64, |m, t| m.max(t.error.abs()));
            let bound = settled.iter().fold(0.0f64, |m, t| m.max(t.bound));
            // how much of a period the estimate lags the tick: the least
            // squares slope of what the decomposition leaves (the noise
            // part, for an estimate at the tick's time) on the truth's
            // motion over the period (a diagnostic, not a bound)
            let (sxy, sxx) = settled.iter().fold((0.0, 0.0), |(a, b), t| {
                (
                    a + (t.error - t.deterministic) * t.motion,
                    b + t.motion * t.motion,
                )
            });
            println!(
                "{}, whole sample one tick old, delay-{delay_ticks} observer: road-wheel \
                 estimate error after 1 s rms {:.2e} deg max {:.2e} deg, bound up to {:.2e} \
                 deg, outside it at {outside} of {} ticks; lag {:.3} periods",
                if ideal {
                    "ideal sensors"
                } else {
                    "realistic sensors"
                },
                rms.to_degrees(),
                max.to_degrees(),
                bound.to_degrees(),
                env.len(),
                sxy / sxx
            );
            if delay_ticks == 1 {
                assert_eq!(outside, 0, "the delay-1 estimate is the tick's state");
            } else if ideal {
                // one period of motion the bound does not have: the
                // estimate is the sample's state
                assert!(outside > 0, "the delay-0 estimate is one tick old");
            }
            // with realistic sensors the delay-0 estimate's age (3 deg at
            // 0.5 Hz: at most 1.6e-4 rad a period) is inside the noise part
            // of the bound; the lag figure shows it
        }
    }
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

/// Joint state of the shipped loop with the road-torque feed-forward:
/// `[plant (9), tyre slips (2), sample (angle, current) measured at the
/// previous tick, filter state (7), previous torque sample, z, filtered
/// road torque, previous command]`.
const NF: usize = 24;

/// The daemon's default loop in its linear regime around straight-ahead:
/// the plant (`sbw_model::plant::RoadWheelPlant`, linearized at rest: the
/// preset's tyre, relaxation lag and jacking torque; no friction, which is
/// in the simulated axle, not in the plant), the drive delivering the whole
/// sample one tick late, the observer (delay 1, the torque-sample rule of
/// its design) and wheel sync with or without the feed-forward, each as its
/// module doc states it (independent of the code: written from the docs).
struct FeedforwardLoop {
    od: ObserverDesign,
    wd: WheelSyncDesign,
    /// Plant step `(x, slips) -> (x, slips)` under a command, linearized.
    plant_a: SMatrix<f64, 11, 11>,
    plant_b: SVector<f64, 11>,
    motor_constant: f64,
    kmh: f64,
    feedforward: bool,
    /// Road-torque filter coefficient per period (1: unfiltered).
    alpha: f64,
}

impl FeedforwardLoop {
    fn new(name: &str, mode: Actuation, kmh: f64, feedforward: bool) -> Self {
        let p = preset(name);
        let od = observer::design(&p.front_axle, &ObserverTuning::default(), DT).expect("observer");
        assert_eq!(
            od.delay_ticks, 1,
            "the shipped observer: the sample one tick old"
        );
        let tuning = WheelSyncTuning {
            road_torque_feedforward: feedforward,
            ..Default::default()
        };
        let wd = wheel_sync::design(&p.front_axle, &p.vehicle, &p.tire, &tuning, mode, DT)
            .expect("wheel sync");
        let op = Operating {
            speed: sbw_model::kmh_to_ms(kmh),
            mu: 1.0,
        };
        let k = p.front_axle.motor.motor_constant;
        let mut plant =
            sbw_model::plant::RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT)
                .expect("plant");
        // The plant's step as a function of (state, slips, command). In
        // torque mode the simulated drive's current loop (the daemon's
        // `voltage_for_current`, crates/sbw-hil/src/backend/sim): the
        // voltage that brings the current to `tau / k` by the period's end
        // on the exact electrical model, back-EMF at the present rate
        // (unclamped: the linear regime), so the current moves across the
        // period and the observer's `Mean` rule fits it.
        let m = p.front_axle.motor;
        let decay = libm::exp(-m.resistance * DT / m.inductance);
        let gain = (1.0 - decay) / m.resistance;
        let step = |plant: &mut sbw_model::plant::RoadWheelPlant,
                    s: &SVector<f64, 11>,
                    u: f64|
         -> SVector<f64, 11> {
            let x = SVector::<f64, 9>::from_fn(|i, _| s[i]);
            plant.set_state(x);
            plant.set_tire_slip([s[9], s[10]]);
            let voltage = match mode {
                Actuation::Voltage => u,
                Actuation::Torque => (u / k - decay * x[2]) / gain + k * x[1],
            };
            plant.step(voltage, 0.0).expect("plant step");
            let mut out = SVector::<f64, 11>::zeros();
            out.fixed_rows_mut::<9>(0).copy_from(plant.state());
            let slip = plant.tire_slip();
            out[9] = slip[0];
            out[10] = slip[1];
            out
        };
        // Central differences: the plant is linear plus the tyre's
        // difference, C1 at zero slip with an O(h) second-order part
        // (brush), so a step of 1e-7 of each state's scale gives the
        // Jacobian to about 1e-7 relative.
        let (mut plant_a, mut plant_b) =
            (SMatrix::<f64, 11, 11>::zeros(), SVector::<f64, 11>::zeros());
        let zero = SVector::<f64, 11>::zeros();
        let h = 1e-7;
        for j in 0..11 {
            let e = unit::<11>(j) * h;
            let col = (step(&mut plant, &e, 0.0) - step(&mut plant, &(-e), 0.0)) / (2.0 * h);
            plant_a.set_column(j, &col);
        }
        let hu = 1e-6;
        plant_b.copy_from(
            &((step(&mut plant, &zero, hu) - step(&mut plant, &zero, -hu)) / (2.0 * hu)),
        );
        let alpha = wd.road_torque_alpha;
        FeedforwardLoop {
            od,
            wd,
            plant_a,
            plant_b,
            motor_constant: k,
            kmh,
            feedforward,
            alpha,
        }
    }

    /// The observer's step on the sample the joint state `xi` holds: the
    /// filter's new state (at the sample's time), the estimate at the
    /// tick's time (the road torque at index 6), and the front-axle state
    /// wheel sync is given (the delivered current at index 2).
    fn observe(&self, xi: &SVector<f64, NF>) -> (SVector<f64, NO>, SVector<f64, NO>, [f64; NX]) {
        let (od, k) = (&self.od, self.motor_constant);
        let (angle1, current1) = (xi[11], xi[12]);
        let xh = xi.fixed_rows::<NO>(13).into_owned();
        let (last_torque, tau1) = (xi[20], xi[23]);
        let tau = k * current1;
        let u_obs = od.end_weight * tau + (1.0 - od.end_weight) * last_torque;
        let pred = od.ad * xh + od.bd * u_obs;
        let est = pred + od.m * (angle1 - (od.c * pred)[0]);
        let hold = match self.wd.mode {
            Actuation::Voltage => tau,
            // the command the drive holds over the coming period
            Actuation::Torque => tau1,
        };
        let now = od.ad * est + od.bd * hold;
        let x7 = [now[0], now[1], current1, now[2], now[3], now[4], now[5]];
        (est, now, x7)
    }

    fn joint(&self, xi: &SVector<f64, NF>, r: f64) -> SVector<f64, NF> {
        let wd = &self.wd;
        let xp = xi.fixed_rows::<11>(0).into_owned();
        let (z, dist) = (xi[21], xi[22]);
        // what the drive measures this tick (delivered at the next): in
        // both modes the winding's current (in torque mode the simulated
        // drive's current loop holds it)
        let current_now = xp[2];
        // the observer on the delivered sample
        let tau = self.motor_constant * xi[12];
        let (est, now, x7) = self.observe(xi);
        // wheel sync
        let (n_x, n_u) = wd.feedforward(self.kmh);
        let mut dist_next = 0.0;
        let mut u = n_u * r - wd.k[(0, NX)] * z;
        let mut shift = SVector::<f64, NX>::zeros();
        if self.feedforward {
            let (c_ss, n_xd, n_ud) = wd.disturbance_feedforward(self.kmh);
            dist_next = dist + self.alpha * (now[6] + c_ss * x7[5] - dist);
            u += n_ud * dist_next;
            shift = n_xd * dist_next;
        }
        for i in 0..NX {
            u -= wd.k[(0, i)] * (x7[i] - n_x[i] * r - shift[i]);
        }
        let mut out = SVector::<f64, NF>::zeros();
        out.fixed_rows_mut::<11>(0)
            .copy_from(&(self.plant_a * xp + self.plant_b * u));
        out[11] = xp[0];
        out[12] = current_now;
        out.fixed_rows_mut::<NO>(13).copy_from(&est);
        out[20] = tau;
        out[21] = z + DT * (x7[5] - r);
        out[22] = dist_next;
        out[23] = u;
        out
    }

    fn spectral_radius(&self) -> f64 {
        spectral_radius(&linearize::<NF>(|xi, r| self.joint(xi, r)).0).expect("eigenvalues")
    }
}

#[test]
fn road_torque_feedforward_keeps_the_observed_loop_stable() {
    // The shipped loops: voltage actuation (configs/default.toml) on every
    // preset, torque actuation (configs/can.toml, on the simulated drive)
    // on `passenger` (the `paper` axle cannot hold the road in torque
    // mode, see above), at the speeds the fixtures run, around
    // straight-ahead on dry road. The margin the assertion needs is far
    // above the Jacobian's error (about 1e-7 relative, see
    // FeedforwardLoop::new): the radii with the loop stable are 0.98-0.997.
    let cases: [(&str, Actuation); 4] = [
        ("paper", Actuation::Voltage),
        ("passenger", Actuation::Voltage),
        ("passenger-feel", Actuation::Voltage),
        ("passenger", Actuation::Torque),
    ];
    for (name, mode) in cases {
        for kmh in [10.0, 20.0, 40.0, 60.0, 80.0, 100.0, 120.0] {
            let off = FeedforwardLoop::new(name, mode, kmh, false);
            let on = FeedforwardLoop::new(name, mode, kmh, true);
            let mut raw = FeedforwardLoop::new(name, mode, kmh, true);
            raw.alpha = 1.0;
            let (rho_off, rho_on, rho_raw) = (
                off.spectral_radius(),
                on.spectral_radius(),
                raw.spectral_radius(),
            );
            println!(
                "{name} {mode:?} {kmh} km/h: joint spectral radius without the feed-forward \
                 {rho_off:.6}, with it (30 ms filter) {rho_on:.6}, unfiltered {rho_raw:.6}"
            );
            if name == "paper" {
                // A known difference, kept checked: the paper's Table 2
                // axle on the observer's estimate is the bang-bang of
                // docs/reproduction.md (Fig. 11, paper preset), with or
                // without the feed-forward. If it becomes stable, that
                // table and tests/scenarios/step_15.toml are out of date.
                assert!(
                    rho_off > 1.0,
                    "paper {kmh} km/h: now stable ({rho_off}): news"
                );
                continue;
            }
            assert!(
                rho_off < 1.0,
                "{name} {mode:?} {kmh} km/h without: {rho_off}"
            );
            assert!(rho_on < 1.0, "{name} {mode:?} {kmh} km/h with: {rho_on}");
            if name == "passenger" && mode == Actuation::Voltage && kmh >= 80.0 {
                // docs/control.md: unfiltered, the passenger step at
                // 80 km/h was unstable; the linear loop says why
                assert!(rho_raw > 1.0, "{kmh} km/h unfiltered: {rho_raw}");
            }
        }
    }
}

/// The harness's wheel-sync step (`FeedforwardLoop::joint`, written from
/// the docs) against the code's `WheelSync::step_with_road_torque`, from a
/// fresh state (integrator and filter at 0, as the harness's state vector
/// sets them here) over states, targets and road torques: the same command
/// and the same filtered torque, so the stability check's loop is the
/// shipped law's (the observer's part is checked by the estimate tests
/// above).
#[test]
fn the_stability_harness_computes_the_shipped_wheel_sync_command() {
    let mut rng = Rng(11);
    let mut inside = 0;
    for (name, mode) in [
        ("passenger", Actuation::Voltage),
        ("passenger", Actuation::Torque),
    ] {
        let l = FeedforwardLoop::new(name, mode, 80.0, true);
        for _ in 0..200 {
            let mut xi = SVector::<f64, NF>::zeros();
            for i in 0..NF {
                xi[i] = 1e-3 * rng.normal();
            }
            xi[21] = 0.0; // z
            xi[22] = 0.0; // filtered road torque
            let r = 1e-3 * rng.normal();
            let out = l.joint(&xi, r);
            // the estimate the harness forms, as the controller passes it
            let (_, now, x7) = l.observe(&xi);
            let x7 = SVector::<f64, NX>::from(x7);
            let mut ws = WheelSync::default();
            let (u, sat) =
                ws.step_with_road_torque(&l.wd, &x7, r, l.kmh, f64::INFINITY, DT, Some(now[6]));
            assert!(!sat);
            // the same terms summed in another order: rounding only, about
            // 2 N eps (N = 16 terms) times the largest term; the bound
            // allows terms up to about 1e2 times the command
            assert!(
                (u - out[23]).abs() <= 1e-12 * (1.0 + u.abs()),
                "{name} {mode:?}: code {u}, harness {}",
                out[23]
            );
            // the integrator: the harness is the linear regime, inside the
            // integral band (outside it the code holds z: separation)
            if (x7[5] - r).abs() <= l.wd.integral_band {
                inside += 1;
                assert!(
                    (ws.integral() - out[21]).abs() <= 1e-18,
                    "{name} {mode:?}: z"
                );
            } else {
                assert_eq!(ws.integral(), 0.0);
            }
        }
    }
    assert!(inside >= 100, "{inside} of 400 inside the band");
}
