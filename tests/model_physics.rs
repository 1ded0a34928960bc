//! Physics of the plant models, checked against closed forms and against an
//! independent fine-step integration, never against the code's own output.

use nalgebra::{SVector, Vector1, Vector2};
use sbw_model::{
    eps::{EpsReference, WheelMotion},
    kmh_to_ms,
    motor::{MotorState, SteeringWheel},
    plant::{Operating, RoadWheelPlant},
    vehicle::VehicleParams,
    ParamError, StateSpace, StepError,
};
use sbw_tests::{max_abs, preset, preset_names, rk4_reference};

const DT: f64 = 1e-3;

// ---------------------------------------------------------------- vehicle

#[test]
fn yaw_rate_gain_matches_closed_form() {
    // Closed form r/delta = V / (L + K V^2), with K from the parameters
    // (written out here, not taken from the crate), against the simulated
    // steady state of the discrete model under a held road-wheel angle.
    for name in ["passenger", "paper"] {
        let p = preset(name).vehicle;
        let l = p.l_f + p.l_r;
        let k = p.mass * (p.l_r * p.c_r - p.l_f * p.c_f) / (l * p.c_f * p.c_r);
        for kmh in [10.0, 50.0, 80.0, 120.0] {
            let v = kmh_to_ms(kmh);
            let d = p.state_space(v).discretize(DT).unwrap();
            let delta = 0.01;
            let mut x = Vector2::zeros();
            for _ in 0..30_000 {
                x = d.step(&x, &Vector1::new(delta));
            }
            let want = v / (l + k * v * v) * delta;
            let rel = (x[0] - want).abs() / want.abs();
            // 30 s is > 20 time constants of the slowest pole; the remaining
            // transient and rounding are far below 1e-6.
            assert!(rel < 1e-6, "{name} {kmh} km/h: r = {} want {want}", x[0]);
        }
    }
}

#[test]
fn default_presets_are_stable_at_paper_speeds() {
    for name in ["passenger", "paper"] {
        let p = preset(name).vehicle;
        for kmh in [10.0, 80.0, 120.0] {
            let ev = p.state_space(kmh_to_ms(kmh)).eigenvalues().unwrap();
            assert!(
                ev.iter().all(|&(re, _)| re < 0.0),
                "{name} at {kmh} km/h: {ev:?}"
            );
        }
    }
}

#[test]
fn printed_table3_is_unstable_above_critical_speed() {
    let p = preset("paper-printed").vehicle;
    // Critical speed sqrt(-L/K) from the raw numbers: 56.9 km/h.
    let l = p.l_f + p.l_r;
    let k = p.mass * (p.l_r * p.c_r - p.l_f * p.c_f) / (l * p.c_f * p.c_r);
    assert!(k < 0.0, "printed Table 3 oversteers");
    let vcrit = (-l / k).sqrt();
    assert!((vcrit * 3.6 - 56.9).abs() < 0.2);
    let max_re = |v: f64| {
        p.state_space(v)
            .eigenvalues()
            .unwrap()
            .iter()
            .fold(f64::MIN, |m, e| m.max(e.0))
    };
    assert!(max_re(vcrit * 0.95) < 0.0);
    assert!(max_re(vcrit * 1.05) > 0.0);
    for kmh in [80.0, 120.0] {
        assert!(max_re(kmh_to_ms(kmh)) > 0.0, "{kmh} km/h must be unstable");
    }
    // The crate reports the same critical speed.
    assert!((p.characteristic_speed().unwrap() - vcrit).abs() < 1e-9);
}

#[test]
fn sideslip_and_lateral_acceleration_steady_state() {
    // In steady cornering a_y = V r (beta' = 0), and beta follows the
    // textbook closed form (Gillespie): beta/delta = (l_r - m l_f V^2/(L C_r)) / (L + K V^2).
    let p = preset("passenger").vehicle;
    let v = kmh_to_ms(80.0);
    let d = p.state_space(v).discretize(DT).unwrap();
    let delta = 0.01;
    let mut x = Vector2::zeros();
    for _ in 0..30_000 {
        x = d.step(&x, &Vector1::new(delta));
    }
    let l = p.l_f + p.l_r;
    let k = p.mass * (p.l_r * p.c_r - p.l_f * p.c_f) / (l * p.c_f * p.c_r);
    let beta = (p.l_r - p.mass * p.l_f * v * v / (l * p.c_r)) / (l + k * v * v) * delta;
    assert!((x[1] - beta).abs() < 1e-6 * beta.abs().max(1e-6));
    let ay = p.lateral_acceleration(v, x[0], x[1], delta);
    assert!((ay - v * x[0]).abs() < 1e-6 * ay.abs());
}

#[test]
fn estimation_helpers_of_eqs_18_to_22() {
    // (21) with static axle loads is m l_f l_r; (22) is proportional to axle
    // load, which makes any car neutral-steer (K = 0): a property of (22).
    let (mf, mr) = sbw_model::vehicle::axle_masses(1535.0, 1.0, 1.4);
    assert!((mf + mr - 1535.0).abs() < 1e-9);
    assert!((mf * 1.0 - mr * 1.4).abs() < 1e-9); // moment balance about the CoG
    let i = sbw_model::vehicle::two_mass_yaw_inertia(mf, mr, 1.0, 1.4);
    assert!((i - 1535.0 * 1.4).abs() < 1e-9);
    let cf = sbw_model::vehicle::cornering_stiffness_from_load(mf);
    let cr = sbw_model::vehicle::cornering_stiffness_from_load(mr);
    // 0.165 N/deg per N of load: 895.4 kg * 9.80665 * 0.165 * 57.2958
    assert!((cf - 895.416_666 * 9.80665 * 0.165 * 57.295_779_5).abs() < 1.0);
    let car = VehicleParams {
        mass: 1535.0,
        yaw_inertia: i,
        l_f: 1.0,
        l_r: 1.4,
        c_f: cf,
        c_r: cr,
    };
    assert!(car.understeer_gradient().abs() < 1e-12);
}

// ---------------------------------------------------------------- DC motor

#[test]
fn motor_steady_state_matches_closed_form() {
    for name in ["passenger", "paper"] {
        let m = preset(name).steering_wheel;
        let mut sw = SteeringWheel::new(m, DT).unwrap();
        let v = 0.5 * m.voltage_limit;
        // slowest mechanical time constant J R / (R b + k^2)
        let tau = m.inertia * m.resistance
            / (m.resistance * m.damping + m.motor_constant * m.motor_constant);
        let steps = ((30.0 * tau) / DT).ceil() as usize;
        let mut s = MotorState::default();
        for _ in 0..steps {
            s = sw.step(v, 0.0).unwrap();
        }
        let den = m.resistance * m.damping + m.motor_constant * m.motor_constant;
        let w = m.motor_constant * v / den;
        let i = m.damping * v / den;
        assert!(
            (s.rate - w).abs() < 1e-9 * w,
            "{name}: rate {} want {w}",
            s.rate
        );
        assert!(
            (s.current - i).abs() < 1e-9 * i,
            "{name}: current {} want {i}",
            s.current
        );
    }
}

#[test]
fn motor_energy_balance_closes() {
    // Input energy = copper loss + friction loss + change of stored energy.
    // The state is exact at the samples (ZOH); the power integrals are taken
    // by Simpson's rule on 64 exact sub-samples per period, so the balance
    // closes to the quadrature error, far below 1e-6 of the input energy.
    for name in ["passenger", "paper"] {
        let m = preset(name).steering_wheel;
        let sub = 64;
        let h = DT / sub as f64;
        let fine = m.state_space().discretize(h).unwrap();
        let mut x = SVector::<f64, 3>::zeros();
        let stored =
            |x: &SVector<f64, 3>| 0.5 * m.inertia * x[1] * x[1] + 0.5 * m.inductance * x[2] * x[2];
        let e0 = stored(&x);
        let (mut e_in, mut e_cu, mut e_fr) = (0.0, 0.0, 0.0);
        for k in 0..2000 {
            let t = k as f64 * DT;
            let v = m.voltage_limit * 0.7 * libm::sin(2.0 * core::f64::consts::PI * 3.0 * t);
            let u = Vector2::new(v, 0.0);
            let mut pts = Vec::with_capacity(sub + 1);
            pts.push(x);
            for _ in 0..sub {
                x = fine.step(&x, &u);
                pts.push(x);
            }
            let simpson = |f: &dyn Fn(&SVector<f64, 3>) -> f64| {
                let mut s = f(&pts[0]) + f(&pts[sub]);
                for (j, p) in pts.iter().enumerate().take(sub).skip(1) {
                    s += if j % 2 == 1 { 4.0 } else { 2.0 } * f(p);
                }
                s * h / 3.0
            };
            e_in += simpson(&|p| v * p[2]);
            e_cu += simpson(&|p| m.resistance * p[2] * p[2]);
            e_fr += simpson(&|p| m.damping * p[1] * p[1]);
        }
        let residual = e_in - e_cu - e_fr - (stored(&x) - e0);
        assert!(
            residual.abs() < 1e-6 * e_in.abs(),
            "{name}: in {e_in} cu {e_cu} fr {e_fr} residual {residual}"
        );
    }
}

// ---------------------------------------------------------- discretization

/// Runs the ZOH model and the RK4 reference side by side for 10 s under a
/// piecewise-constant input sequence and returns the worst error relative
/// to the largest state magnitude seen.
fn zoh_vs_rk4<const N: usize, const M: usize>(
    ss: &StateSpace<N, M>,
    input: impl Fn(usize) -> SVector<f64, M>,
    sub: usize,
) -> f64 {
    let d = ss.discretize(DT).unwrap();
    let (mut xz, mut xr) = (SVector::<f64, N>::zeros(), SVector::<f64, N>::zeros());
    let (mut worst, mut scale) = (0.0f64, 0.0f64);
    for k in 0..10_000 {
        let u = input(k);
        xz = d.step(&xz, &u);
        xr = rk4_reference(ss, &xr, &u, DT, sub);
        scale = scale.max(max_abs(&xr));
        worst = worst.max(max_abs(&(xz - xr)));
    }
    worst / scale
}

/// Per-state relative error: each state scaled by its own peak, since the
/// states differ by orders of magnitude (rack metres vs motor radians).
fn zoh_vs_rk4_per_state<const N: usize, const M: usize>(
    ss: &StateSpace<N, M>,
    input: impl Fn(usize) -> SVector<f64, M>,
    sub: usize,
) -> [f64; N] {
    let d = ss.discretize(DT).unwrap();
    let (mut xz, mut xr) = (SVector::<f64, N>::zeros(), SVector::<f64, N>::zeros());
    let mut err = [0.0f64; N];
    let mut peak = [0.0f64; N];
    for k in 0..10_000 {
        let u = input(k);
        xz = d.step(&xz, &u);
        xr = rk4_reference(ss, &xr, &u, DT, sub);
        for i in 0..N {
            peak[i] = peak[i].max(xr[i].abs());
            err[i] = err[i].max((xz[i] - xr[i]).abs());
        }
    }
    let mut out = [0.0; N];
    for i in 0..N {
        out[i] = if peak[i] > 0.0 {
            err[i] / peak[i]
        } else {
            err[i]
        };
    }
    out
}

fn square_wave(k: usize, period_ticks: usize, amp: f64) -> f64 {
    if (k / period_ticks).is_multiple_of(2) {
        amp
    } else {
        -amp
    }
}

// Tolerance for ZOH vs RK4 at 1/50 of the period: RK4's own error at
// |lambda h| <= 0.05 is ~1e-7 per unit time in the worst mode, so the two
// must agree to 1e-5 of the peak over 10 s; a wrong exponential (or Euler)
// misses this by orders of magnitude.
const ZOH_TOL: f64 = 1e-5;

#[test]
fn zoh_matches_fine_reference_for_every_subsystem() {
    for name in preset_names() {
        let p = preset(name);
        let sw = p.steering_wheel.state_space();
        let e = zoh_vs_rk4(
            &sw,
            |k| Vector2::new(square_wave(k, 700, 3.0), square_wave(k, 1300, 0.5)),
            50,
        );
        assert!(e < ZOH_TOL, "{name} steering wheel: {e}");

        let fa = p.front_axle.state_space();
        let e = zoh_vs_rk4_per_state(
            &fa,
            |k| Vector2::new(square_wave(k, 900, 2.0), square_wave(k, 2100, 1.0)),
            100,
        );
        assert!(e.iter().all(|&v| v < ZOH_TOL), "{name} front axle: {e:?}");

        for kmh in [10.0, 80.0, 120.0] {
            let v = kmh_to_ms(kmh);
            if name == "paper-printed" && kmh > 56.0 {
                continue; // diverges by design; stability is tested above
            }
            let vm = p.vehicle.state_space(v);
            let e = zoh_vs_rk4(&vm, |k| Vector1::new(square_wave(k, 1500, 0.02)), 50);
            assert!(e < ZOH_TOL, "{name} vehicle {kmh}: {e}");

            let plant = RoadWheelPlant::new(
                p.front_axle,
                p.vehicle,
                p.tire,
                Operating { speed: v, mu: 1.0 },
                DT,
            )
            .unwrap();
            let e = zoh_vs_rk4_per_state(
                plant.state_space(),
                |k| Vector2::new(square_wave(k, 900, 2.0), 0.0),
                100,
            );
            assert!(
                e.iter().all(|&v| v < ZOH_TOL),
                "{name} road-wheel plant {kmh}: {e:?}"
            );
        }
    }
}

#[test]
fn explicit_euler_would_fail_the_rack_mode() {
    // The paper's rack mode (87 Hz, zeta 0.0004) under explicit Euler at
    // 1 ms grows by |1 + lambda dt| = 1.14 per step: the test above is able
    // to tell an unfit integrator apart. Closed-form check of that claim.
    let p = preset("paper").front_axle;
    let (wn, zeta) = p.rack_mode();
    assert!((wn / (2.0 * core::f64::consts::PI) - 87.2).abs() < 0.1);
    assert!((zeta - 0.00043).abs() < 0.00001);
    let re = -zeta * wn * DT;
    let im = wn * (1.0 - zeta * zeta).sqrt() * DT;
    let growth = ((1.0 + re) * (1.0 + re) + im * im).sqrt();
    assert!(growth > 1.1);
}

#[test]
fn eps_rk4_matches_fine_step_reference() {
    // The EPS reference integrates RK4 on 0.5 ms sub-steps; against the
    // same model stepped at 1/16 of that, a weave input, 10 s.
    let p = preset("passenger");
    for kmh in [10.0, 80.0, 120.0] {
        let op = Operating {
            speed: kmh_to_ms(kmh),
            mu: 1.0,
        };
        let mut coarse = EpsReference::new(p.eps, p.vehicle, p.tire, op, DT).unwrap();
        let mut fine = EpsReference::new(p.eps, p.vehicle, p.tire, op, DT / 64.0).unwrap();
        let (mut worst, mut peak) = (0.0f64, 0.0f64);
        for k in 0..10_000 {
            let t = k as f64 * DT;
            let w = 2.0 * core::f64::consts::PI * 0.5;
            let amp = 0.8;
            let m = WheelMotion {
                angle: amp * libm::sin(w * t),
                rate: amp * w * libm::cos(w * t),
                acceleration: -amp * w * w * libm::sin(w * t),
            };
            let c = coarse.step(m).unwrap();
            // the fine model follows the same linear-in-period angle
            let mut f = Default::default();
            for j in 0..64 {
                let tj = j as f64 * DT / 64.0;
                f = fine
                    .step(WheelMotion {
                        angle: m.angle + m.rate * tj,
                        ..m
                    })
                    .unwrap();
            }
            let f: sbw_model::eps::EpsOutputs = f;
            peak = peak.max(f.driver_torque.abs());
            worst = worst.max((c.driver_torque - f.driver_torque).abs());
        }
        assert!(worst < 1e-6 * peak, "{kmh} km/h: {worst} of {peak}");
    }
}

/// The EPS column alone (`EpsParams::column_step`, the `reference_model`
/// law's column), without assist and friction, is linear: against the
/// exact zero-order-hold solution of its two-state model (`expm`, inputs
/// held over each period: the wheel at rest at a square-wave angle, the
/// road torque a square wave of another period), 4 s. The bound is RK4's:
/// a local error of `(rho h)^5 / 120` of the state per sub-step (`rho` the
/// eigenvalues' magnitude, `h` 0.5 ms; the leading term of `e^z - R(z)`),
/// summed over the sub-steps (the model is stable: an error carried on
/// does not grow), on the state scaled to `[angle, rate / rho]`, where the
/// model's matrix is nearly normal (damping ratio 0.07, so the
/// eigenvectors' conditioning is about 1). Held inputs add no error of
/// their own (the model is affine in them).
#[test]
fn eps_column_alone_matches_the_exact_solution_of_its_linear_model() {
    let p = preset("passenger");
    let mut eps = p.eps;
    eps.assist_gain = 0.0;
    eps.friction = Default::default();
    assert!(!eps.friction.is_active());
    let (k, c, j, b, g) = (
        eps.torsion_bar_stiffness,
        eps.torsion_bar_damping,
        eps.column_inertia,
        eps.column_damping,
        eps.steering_ratio,
    );
    let ss = StateSpace::<2, 2> {
        a: nalgebra::Matrix2::new(0.0, 1.0, -k / j, -(c + b) / j),
        b: nalgebra::Matrix2::new(0.0, 0.0, k / j, 1.0 / (g * j)),
    };
    let zoh = ss.discretize(DT).unwrap();
    let rho = libm::sqrt(k / j);
    let h = sbw_model::eps::MAX_SUBSTEP;
    let ticks = 4000;
    let substeps = ticks as f64 * libm::ceil(DT / h);
    // RK4's own propagator for this affine model, two 0.5 ms sub-steps a
    // tick (x+ = R(Ah) x + h S(Ah) B u, R = 1 + z + z^2/2 + z^3/6 +
    // z^4/24, S = 1 + z/2 + z^2/6 + z^3/24)
    let z = ss.a * h;
    let i2 = nalgebra::Matrix2::identity();
    let r = i2 + z + z * z / 2.0 + z * z * z / 6.0 + z * z * z * z / 24.0;
    let sh = (i2 + z / 2.0 + z * z / 6.0 + z * z * z / 24.0) * h;
    // three columns on the same inputs: against the exact solution, against
    // RK4's propagator, and (the control) with the road torque's sign
    // flipped against the exact solution
    let mut col = [sbw_model::eps::ColumnState::default(); 3];
    let (mut exact, mut rk4) = (Vector2::zeros(), Vector2::zeros());
    let (mut worst, mut peak, mut far, mut off) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for t in 0..ticks {
        let angle = if (t / 150) % 2 == 0 { 0.2 } else { -0.1 };
        let road = if (t / 410) % 2 == 0 { -40.0 } else { 25.0 };
        let m = WheelMotion {
            angle,
            rate: 0.0,
            acceleration: 0.0,
        };
        for (c, sign) in col.iter_mut().zip([1.0, 1.0, -1.0]) {
            eps.column_step(c, m, sign * road, 22.2, DT).unwrap();
        }
        let u = Vector2::new(angle, road);
        exact = zoh.ad * exact + zoh.bd * u;
        for _ in 0..2 {
            rk4 = r * rk4 + sh * (ss.b * u);
        }
        let err = |c: &sbw_model::eps::ColumnState, x: &Vector2<f64>| {
            (c.angle - x[0]).abs().max((c.rate - x[1]).abs() / rho)
        };
        worst = worst.max(err(&col[0], &exact));
        peak = peak.max(exact[0].abs().max(exact[1].abs() / rho));
        far = far.max(err(&col[1], &rk4));
        off = off.max((col[2].angle - exact[0]).abs());
    }
    let bound = substeps * libm::pow(rho * h, 5.0) / 120.0 * peak;
    println!("column vs exact ZOH: worst {worst:.3e} (scaled), bound {bound:.3e}, peak {peak:.3}");
    assert!(worst <= bound, "{worst} > {bound}");
    // the same to rounding (1e-12 of the peak) as RK4's propagator, which
    // pins the sub-step count and the RK4 stages (one 1 ms sub-step
    // differs by about 1e-8 here)
    assert!(far <= 1e-12 * peak, "against RK4's propagator: {far}");
    // the control: the sign-flipped road torque is far from the exact
    // solution (the test sees the road torque's effect)
    assert!(off > 1000.0 * bound, "{off}");
}

/// `EpsParams::column_at_rest` is the column's equilibrium under a steady
/// road torque, the assist on (its nonlinear boost curve at 80 km/h) and
/// no friction: stepping from it with the same inputs does not move it
/// beyond rounding (1e-12 rad over 1 s), and its torsion-bar torque with
/// the assist balances the road torque through the ratio.
#[test]
fn eps_column_at_rest_is_the_columns_equilibrium() {
    let p = preset("passenger");
    let mut eps = p.eps;
    eps.friction = Default::default();
    let v = kmh_to_ms(80.0);
    for road in [-60.0, -3.0, 0.0, 0.5, 45.0] {
        let angle = 0.3;
        let rest = eps.column_at_rest(angle, road, v);
        let mut s = rest;
        let mut out = Default::default();
        for _ in 0..1000 {
            out = eps
                .column_step(
                    &mut s,
                    WheelMotion {
                        angle,
                        rate: 0.0,
                        acceleration: 0.0,
                    },
                    road,
                    v,
                    DT,
                )
                .unwrap();
        }
        let out: sbw_model::eps::ColumnOutputs = out;
        assert!(
            (s.angle - rest.angle).abs() < 1e-12,
            "{road}: {s:?} from {rest:?}"
        );
        let balance = out.torsion_bar_torque + out.assist_torque + road / eps.steering_ratio;
        assert!(balance.abs() < 1e-9, "{road}: {balance}");
    }
}

#[test]
fn eps_linear_stiffness_matches_static_closed_form() {
    // Static balance written out by hand: the steady-state front slip per
    // road-wheel angle from the bicycle closed forms, the aligning torque
    // reflected through G, and the torsion bar with (1 + K) assist in series.
    let p = preset("passenger");
    for kmh in [10.0, 80.0, 120.0] {
        let v = kmh_to_ms(kmh);
        let op = Operating { speed: v, mu: 1.0 };
        let eps = EpsReference::new(p.eps, p.vehicle, p.tire, op, DT).unwrap();
        let veh = &p.vehicle;
        let l = veh.l_f + veh.l_r;
        let k = veh.mass * (veh.l_r * veh.c_r - veh.l_f * veh.c_f) / (l * veh.c_f * veh.c_r);
        let yaw = v / (l + k * v * v);
        let beta = (veh.l_r - veh.mass * veh.l_f * v * v / (l * veh.c_r)) / (l + k * v * v);
        let alpha_per_delta = beta + veh.l_f * yaw / v - 1.0;
        let g = p.eps.steering_ratio;
        let kr = -veh.c_f * p.tire.total_trail() * alpha_per_delta / (g * g);
        let boost = 1.0 + p.eps.assist_gain / (1.0 + kmh / p.eps.assist_speed_ref_kmh);
        let ktb = p.eps.torsion_bar_stiffness;
        // series springs: ktb and kr / boost
        let want = ktb * (kr / boost) / (ktb + kr / boost);
        let got = eps.small_angle_stiffness().unwrap();
        assert!((got - want).abs() < 1e-9 * want, "{kmh}: {got} vs {want}");
    }
}

// ------------------------------------------------------------- coupling

#[test]
fn road_load_reaches_the_front_axle_motor_current() {
    // Under a constant voltage the plant settles with the motor at rest, so
    // i = V / R, and the static torque balance through pinion and linkage
    // (written out by hand) says the aligning torque carries it all:
    //   k i = k_s2 (th - y / r_p) = -(r_p / r_L) tau_a.
    // This only holds if the springs load the motor back (two-way coupling).
    // The current needed per degree of road-wheel angle rises with speed:
    // the road load is in the motor current (the premise of eq. (27)).
    let p = preset("passenger");
    let fa = &p.front_axle;
    let volts = 0.5;
    let mut prev = 0.0;
    for kmh in [40.0, 80.0, 120.0] {
        let op = Operating {
            speed: kmh_to_ms(kmh),
            mu: 1.0,
        };
        let mut plant = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT).unwrap();
        let mut out = plant.outputs();
        for _ in 0..60_000 {
            out = plant.step(volts, 0.0).unwrap();
        }
        let i = volts / fa.motor.resistance;
        assert!(
            (out.motor_current - i).abs() < 1e-6 * i,
            "{kmh}: {}",
            out.motor_current
        );
        let tau_a = -fa.motor.motor_constant * i * fa.steering_arm / fa.pinion_radius;
        assert!(
            (out.aligning_torque - tau_a).abs() < 1e-6 * tau_a.abs(),
            "{kmh}: tau_a {} want {tau_a}",
            out.aligning_torque
        );
        // restoring: opposes the steer
        assert!(out.aligning_torque * out.road_wheel_angle < 0.0);
        let amps_per_deg = i / out.road_wheel_angle.to_degrees();
        assert!(amps_per_deg > prev, "{kmh}: {amps_per_deg} A/deg");
        prev = amps_per_deg;
    }
}

// ------------------------------------------------------------- robustness

#[test]
fn bad_parameters_are_rejected_with_the_field_name() {
    let p = preset("passenger");
    let mut m = p.steering_wheel;
    m.resistance = -1.0;
    let e = SteeringWheel::new(m, DT).unwrap_err();
    assert_eq!(e.field, "steering_wheel.resistance");
    m = p.steering_wheel;
    m.inductance = 0.0;
    assert_eq!(
        SteeringWheel::new(m, DT).unwrap_err().field,
        "steering_wheel.inductance"
    );
    m = p.steering_wheel;
    m.inertia = f64::NAN;
    let e = SteeringWheel::new(m, DT).unwrap_err();
    assert_eq!(e.field, "steering_wheel.inertia");
    assert!(e.to_string().contains("NaN"), "{e}");
    let mut v = p.vehicle;
    v.mass = 0.0;
    let op = Operating {
        speed: 20.0,
        mu: 1.0,
    };
    let e = RoadWheelPlant::new(p.front_axle, v, p.tire, op, DT).unwrap_err();
    assert_eq!(e.field, "vehicle.mass");
    let mut fa = p.front_axle;
    fa.motor.resistance = 0.0;
    let e = RoadWheelPlant::new(fa, p.vehicle, p.tire, op, DT).unwrap_err();
    assert_eq!(e.field, "front_axle.motor.resistance");
    let mut fa = p.front_axle;
    fa.wheel_inertia = -3.0;
    let e = RoadWheelPlant::new(fa, p.vehicle, p.tire, op, DT).unwrap_err();
    assert_eq!(e.field, "front_axle.wheel_inertia");
    let e = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, 0.0).unwrap_err();
    assert_eq!(e.field, "period");
    let bad_op = Operating {
        speed: f64::INFINITY,
        mu: 1.0,
    };
    let e = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, bad_op, DT).unwrap_err();
    assert_eq!(e.field, "speed");
    let mut eps = p.eps;
    eps.column_inertia = -0.1;
    let e = EpsReference::new(eps, p.vehicle, p.tire, op, DT).unwrap_err();
    assert_eq!(e.field, "eps.column_inertia");
    assert!(matches!(
        ParamError::positive("x", -0.0),
        Err(ParamError { field: "x", .. })
    ));
}

#[test]
fn non_finite_inputs_are_refused_and_state_kept() {
    let p = preset("passenger");
    let mut sw = SteeringWheel::new(p.steering_wheel, DT).unwrap();
    sw.step(1.0, 0.0).unwrap();
    let before = sw.state();
    assert_eq!(sw.step(f64::NAN, 0.0), Err(StepError::NonFiniteInput));
    assert_eq!(sw.step(0.0, f64::INFINITY), Err(StepError::NonFiniteInput));
    assert_eq!(sw.state(), before);
    let op = Operating {
        speed: 20.0,
        mu: 1.0,
    };
    let mut plant = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT).unwrap();
    let x0 = *plant.state();
    assert_eq!(plant.step(f64::NAN, 0.0), Err(StepError::NonFiniteInput));
    assert_eq!(*plant.state(), x0);
}

#[test]
fn unstable_printed_car_reports_divergence_instead_of_infinity() {
    // With the steering held (the EPS column ties the road wheels to the
    // driver's fixed wheel) the printed Table 3 car at 120 km/h diverges;
    // the stepper must say so rather than return an infinity. (With free
    // castoring road wheels, as in the SBW road-wheel plant without
    // control, the same car is stable: the wheels align with the flow.)
    let p = preset("paper-printed");
    let op = Operating {
        speed: kmh_to_ms(120.0),
        mu: 1.0,
    };
    let mut eps = EpsReference::new(p.eps, p.vehicle, p.tire, op, DT).unwrap();
    eps.set_state(nalgebra::Vector4::new(0.0, 0.0, 0.0, 1e-3));
    let mut diverged = false;
    for _ in 0..200_000 {
        match eps.step(WheelMotion::default()) {
            Ok(o) => assert!(o.driver_torque.is_finite()),
            Err(StepError::Diverged) => {
                diverged = true;
                break;
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(
        diverged,
        "the printed car at 120 km/h must diverge with the wheel held"
    );
    assert!(eps.state().iter().all(|v| v.is_finite()));
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn steps_stay_finite_for_any_finite_input(
            volts in proptest::collection::vec(-1e300f64..1e300, 1..400),
            torques in proptest::collection::vec(-1e300f64..1e300, 1..400),
            kmh in 2.0f64..200.0,
            mu in 0.1f64..1.9,
            preset_ix in 0usize..3,
        ) {
            let p = preset(["passenger", "paper", "passenger-feel"][preset_ix]);
            let mut sw = SteeringWheel::new(p.steering_wheel, DT).unwrap();
            let op = Operating { speed: kmh_to_ms(kmh), mu };
            let mut plant = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT).unwrap();
            let mut eps = EpsReference::new(p.eps, p.vehicle, p.tire, op, DT).unwrap();
            for (k, v) in volts.iter().enumerate() {
                let t = torques[k % torques.len()];
                let s = sw.step(*v, t).unwrap();
                prop_assert!(s.angle.is_finite() && s.rate.is_finite() && s.current.is_finite());
                let o = plant.step(*v, t).unwrap();
                prop_assert!(o.road_wheel_angle.is_finite() && o.aligning_torque.is_finite()
                    && o.motor_current.is_finite() && o.lateral_acceleration.is_finite());
                let angle = (v / 1e300).clamp(-1.0, 1.0) * 7.0; // any wheel angle within +/- 405 deg
                let rate = (t / 1e300).clamp(-1.0, 1.0) * 20.0; // any rate within +/- 20 rad/s
                let e = eps.step(WheelMotion { angle, rate, acceleration: rate }).unwrap();
                prop_assert!(e.driver_torque.is_finite());
            }
        }
    }
}

// ---------------------------------------------------------------- friction

mod friction {
    //! LuGre friction (`sbw_model::friction`) and its use in the
    //! steering-wheel stepper, the simulated rack and the EPS reference,
    //! against closed forms and a fine explicit integration.

    use super::DT;
    use sbw_model::{
        eps::{EpsReference, WheelMotion},
        friction::{LuGreParams, LuGreState},
        kmh_to_ms,
        motor::{DcMotorParams, MotorState, SteeringWheel},
        plant::Operating,
    };
    use sbw_tests::preset;

    /// A steering-wheel friction of the order a column EPS shows at the
    /// wheel: 1 Nm sliding, 1.5 Nm breakaway, the Stribeck dip over 0.02
    /// rad/s, 2000 Nm/rad of bristle (0.75 mrad of presliding at 1.5 Nm),
    /// bristle damping near sqrt(sigma0 J) on a 0.045 kg m^2 wheel.
    const WHEEL: LuGreParams = LuGreParams {
        coulomb: 1.0,
        stiction: 1.5,
        stribeck_velocity: 0.02,
        bristle_stiffness: 2000.0,
        bristle_damping: 10.0,
        viscous: 0.0,
    };

    /// The Stribeck curve written out here (not taken from the crate).
    fn stribeck(p: &LuGreParams, v: f64) -> f64 {
        p.coulomb
            + (p.stiction - p.coulomb)
                * libm::exp(-(v / p.stribeck_velocity) * (v / p.stribeck_velocity))
    }

    #[test]
    fn lugre_steady_state_is_the_stribeck_curve() {
        // Held velocity v: z -> sgn(v) g(v) / sigma0 at the rate a = sigma0
        // |v| / g(v), so after t the transient is exp(-a t) of the start
        // (z0 = 0). Holding for t = 40 / a leaves e^-40 = 4e-18 of it; the
        // rest is rounding of a handful of operations: 1e-12 relative.
        let p = LuGreParams {
            viscous: 0.3,
            ..WHEEL
        };
        for v in [
            -2.0, -0.3, -0.05, -0.02, -0.004, 0.001, 0.01, 0.02, 0.035, 0.3, 5.0,
        ] {
            let g = stribeck(&p, v);
            let want = v.signum() * g + p.viscous * v;
            let a = p.bristle_stiffness * v.abs() / g;
            let n = (40.0 / (a * DT)).ceil() as usize;
            let mut s = LuGreState::default();
            let mut f = 0.0;
            for _ in 0..n {
                f = s.step(&p, v, DT);
            }
            assert!(
                (f - want).abs() <= 1e-12 * want.abs(),
                "v = {v}: F = {f}, Stribeck {want}"
            );
            assert!((p.steady_state(v) - want).abs() <= 1e-14 * want.abs());
        }
    }

    #[test]
    fn lugre_exact_bristle_update_matches_a_fine_explicit_reference() {
        // A velocity sequence held per 1 ms step (through zero, into
        // sliding and back), stepped exactly and, independently, with RK4
        // on 1000 sub-steps of 1 us of z' = v - sigma0 |v| / g(v) z; the
        // mean friction of the step by Simpson's rule on that grid. The
        // fastest bristle rate here is a = sigma0 |v| / g = 2000 * 0.5 /
        // 1.0 = 1000 1/s, a h_f = 1e-3: RK4's local error (a h_f)^5 / 120
        // ~ 1e-17 relative, Simpson's (h_f^4 z'''') likewise; over 400
        // steps of 1000 sub-steps the reference is good to about 1e-12 of
        // the deflection (<= 7.5e-4 rad). Tolerances: 1e-12 rad on z,
        // sigma0 * 1e-12 + sigma1 * 1e-12 / 1e-6 ~ 1e-8 Nm on F (the mean
        // of z' divides the deflection error by the sub-step).
        let p = WHEEL;
        let g = |v: f64| stribeck(&p, v);
        let zdot = |z: f64, v: f64| v - p.bristle_stiffness * v.abs() / g(v) * z;
        let mut s = LuGreState::default();
        let mut z = 0.0f64;
        let nf = 1000;
        let hf = DT / nf as f64;
        for k in 0..400 {
            let t = k as f64 * DT;
            let v = 0.5 * libm::sin(2.0 * core::f64::consts::PI * 2.5 * t) * (1.0 + t);
            let f = s.step(&p, v, DT);
            // reference
            let z0 = z;
            let mut zs = Vec::with_capacity(nf + 1);
            zs.push(z);
            for _ in 0..nf {
                let k1 = zdot(z, v);
                let k2 = zdot(z + k1 * hf / 2.0, v);
                let k3 = zdot(z + k2 * hf / 2.0, v);
                let k4 = zdot(z + k3 * hf, v);
                z += (k1 + 2.0 * k2 + 2.0 * k3 + k4) * hf / 6.0;
                zs.push(z);
            }
            let simpson: f64 = (0..nf / 2)
                .map(|i| zs[2 * i] + 4.0 * zs[2 * i + 1] + zs[2 * i + 2])
                .sum::<f64>()
                * hf
                / 3.0;
            let z_mean = simpson / DT;
            let f_ref =
                p.bristle_stiffness * z_mean + p.bristle_damping * (z - z0) / DT + p.viscous * v;
            assert!((s.z - z).abs() < 1e-12, "step {k}: z {} ref {z}", s.z);
            assert!((f - f_ref).abs() < 1e-8, "step {k}: F {f} ref {f_ref}");
        }
    }

    #[test]
    fn lugre_friction_dissipates_over_every_cycle() {
        // Without bristle damping the discrete scheme dissipates exactly:
        // with v held, z1 - z0 = v h - a h z_mean, so the step's work is
        // F v h = sigma0 z_mean (z1 - z0) + sigma0 a h z_mean^2 + sigma2 v^2
        // h, and z moves monotonically towards its target over a step, so
        // z_mean lies on the far side of the midpoint and sigma0 z_mean
        // (z1 - z0) >= sigma0 (z1^2 - z0^2) / 2: the work of every step is
        // at least the change of the bristle energy sigma0 z^2 / 2 (checked
        // per step, up to rounding of 1e-15 J). With bristle damping the
        // work over each whole cycle of a periodic velocity is checked
        // positive (the hysteresis loop), at amplitudes inside presliding
        // and well into sliding.
        for sigma1 in [0.0, WHEEL.bristle_damping] {
            let p = LuGreParams {
                bristle_damping: sigma1,
                ..WHEEL
            };
            for amp in [1e-4, 0.005, 0.05, 1.0] {
                let f_hz = 1.5;
                let per_cycle = (1.0 / (f_hz * DT)).round() as usize;
                let mut s = LuGreState::default();
                for cycle in 0..6 {
                    let mut work = 0.0;
                    for k in 0..per_cycle {
                        let t = (cycle * per_cycle + k) as f64 * DT;
                        let v = amp * libm::sin(2.0 * core::f64::consts::PI * f_hz * t);
                        let e0 = 0.5 * p.bristle_stiffness * s.z * s.z;
                        let f = s.step(&p, v, DT);
                        let e1 = 0.5 * p.bristle_stiffness * s.z * s.z;
                        let w = f * v * DT;
                        if sigma1 == 0.0 {
                            assert!(w >= e1 - e0 - 1e-15, "amp {amp}: {w} < {}", e1 - e0);
                        }
                        work += w;
                    }
                    assert!(
                        work >= 0.0,
                        "sigma1 {sigma1} amp {amp} cycle {cycle}: {work}"
                    );
                }
            }
        }
    }

    /// A bare wheel: the passenger preset's inertia, no damping, and a
    /// motor too weak to matter (1 mNm/A: with the winding shorted its
    /// electrical damping k^2 / R is 4e-6 Nm s/rad).
    fn bare_wheel(friction: LuGreParams) -> SteeringWheel {
        let m = DcMotorParams {
            motor_constant: 1e-3,
            damping: 0.0,
            ..preset("passenger").steering_wheel
        };
        SteeringWheel::with_friction(m, friction, DT).unwrap()
    }

    #[test]
    fn breakaway_under_a_slow_torque_ramp_is_near_the_static_level() {
        // A hand torque ramp at r = 0.1 Nm/s. Quasi-statically (inertia
        // and sigma1 z' ~ sigma1 r / sigma0 = 5e-4 Nm negligible) sigma0 z
        // = tau, and the bristle law z' = v (1 - tau / g(v)) with z' = r /
        // sigma0 has a creep solution only while r / sigma0 is below the
        // peak of v (1 - tau / g(v)). With tau = F_s (1 - eps) and g =
        // F_s (1 - c (v/v_s)^2), c = 1 - F_c / F_s, that peak is (2/3) eps
        // v_s sqrt(eps / (3c)); creep ends, and the wheel breaks away,
        // at eps = (1.5 (r / (sigma0 v_s)) sqrt(3c))^(2/3). Breakaway is
        // taken as the rate first passing v_s; creep stays below v_s
        // sqrt(eps / (3c)) < v_s, and after it the wheel needs J v_s /
        // (tau - F_c) ~ 2 ms to reach v_s, in which the ramp adds 2e-4 Nm.
        // So the torque at breakaway lies in [F_s (1 - eps), F_s + 0.01].
        let p = WHEEL;
        let r = 0.1;
        let c = 1.0 - p.coulomb / p.stiction;
        let eps = libm::pow(
            1.5 * (r / (p.bristle_stiffness * p.stribeck_velocity)) * libm::sqrt(3.0 * c),
            2.0 / 3.0,
        );
        let mut w = bare_wheel(p);
        let mut breakaway = None;
        for k in 0..40_000 {
            let tau = r * k as f64 * DT;
            let s = w.step(0.0, tau).unwrap();
            if s.rate > p.stribeck_velocity {
                breakaway = Some(tau);
                break;
            }
        }
        let tau_b = breakaway.expect("the wheel breaks away");
        let lo = p.stiction * (1.0 - eps);
        eprintln!(
            "breakaway at {tau_b:.4} Nm; band [{lo:.4}, {:.4}]",
            p.stiction + 0.01
        );
        assert!(
            tau_b >= lo && tau_b <= p.stiction + 0.01,
            "breakaway at {tau_b} Nm, want [{lo}, {}] (F_s {})",
            p.stiction + 0.01,
            p.stiction
        );
    }

    #[test]
    fn a_torque_below_the_coulomb_level_moves_the_wheel_only_by_the_bristle_deflection() {
        // Ramp the hand torque to tau = F_c / 2 over 1 s and hold it 2 s.
        // Quasi-statically sigma0 z = tau and d(angle) = dz / (1 - sigma0
        // z / g), with g = F_s to within (v / v_s)^2 ~ 1e-3 (the creep is v
        // ~ (tau' / sigma0) / (1 - tau / F_s) = 4e-4 rad/s): the angle
        // moved is -(F_s / sigma0) ln(1 - tau / F_s), 0.304 mrad, a
        // presliding deflection (a frictionless wheel would have turned
        // 0.5 * tau / J * t^2 / ... hundreds of radians). Tolerance 1 %:
        // the (v/v_s)^2 term and the hold's decaying bristle transient.
        let p = WHEEL;
        let tau = 0.5 * p.coulomb;
        let mut w = bare_wheel(p);
        let mut s = MotorState::default();
        for k in 0..3000 {
            let t = k as f64 * DT;
            s = w.step(0.0, tau * t.min(1.0)).unwrap();
        }
        let want = -(p.stiction / p.bristle_stiffness) * libm::log(1.0 - tau / p.stiction);
        eprintln!("stuck at {:.6e} rad, closed form {want:.6e} rad", s.angle);
        assert!(
            (s.angle - want).abs() < 0.01 * want,
            "angle {} rad, presliding closed form {want}",
            s.angle
        );
        assert!(s.rate.abs() < 1e-6, "the wheel sticks: rate {}", s.rate);
    }

    #[test]
    fn friction_off_steps_bit_for_bit_as_without_friction() {
        // Levels 0 (with bristle values that would matter if any level were
        // not): the stepper takes exactly the path it took before friction
        // existed. Every preset, random-ish voltage and hand torque.
        let off = LuGreParams {
            coulomb: 0.0,
            stiction: 0.0,
            viscous: 0.0,
            ..WHEEL
        };
        for name in sbw_tests::preset_names() {
            let m = preset(name).steering_wheel;
            let mut a = SteeringWheel::new(m, DT).unwrap();
            let mut b = SteeringWheel::with_friction(m, off, DT).unwrap();
            for k in 0..5000 {
                let t = k as f64 * DT;
                let v = 6.0 * libm::sin(7.0 * t) + 3.0 * libm::cos(31.0 * t);
                let h = 4.0 * libm::sin(3.0 * t);
                let (sa, sb) = (a.step(v, h).unwrap(), b.step(v, h).unwrap());
                assert_eq!(sa.angle.to_bits(), sb.angle.to_bits(), "{name} {k}");
                assert_eq!(sa.rate.to_bits(), sb.rate.to_bits(), "{name} {k}");
                assert_eq!(sa.current.to_bits(), sb.current.to_bits(), "{name} {k}");
            }
        }
    }

    #[test]
    fn friction_that_the_period_cannot_couple_is_refused_by_name() {
        // kappa + 2 gamma <= 2 (friction.rs): at 1 ms on 0.045 kg m^2,
        // sigma0 <= 2 J / h^2 = 9e4 Nm/rad without bristle damping.
        let m = preset("passenger").steering_wheel;
        let stiff = LuGreParams {
            bristle_stiffness: 1e5,
            bristle_damping: 0.0,
            ..WHEEL
        };
        let e = SteeringWheel::with_friction(m, stiff, DT).unwrap_err();
        assert_eq!(e.field, "friction.steering_wheel.bristle_stiffness");
        let bad = LuGreParams {
            stiction: 0.5,
            ..WHEEL
        };
        let e = SteeringWheel::with_friction(m, bad, DT).unwrap_err();
        assert_eq!(e.field, "friction.steering_wheel.stiction");
        assert_eq!(
            e.requirement,
            sbw_model::Requirement::Range {
                min: 1.0,
                max: 20.0
            }
        );
    }

    // ------------------------------------------------------------ EPS

    fn eps_at(kmh: f64, eps: sbw_model::eps::EpsParams) -> EpsReference {
        let p = preset("passenger");
        EpsReference::new(
            eps,
            p.vehicle,
            p.tire,
            Operating {
                speed: kmh_to_ms(kmh),
                mu: 1.0,
            },
            DT,
        )
        .unwrap()
    }

    #[test]
    fn eps_hands_off_matches_its_linearisation_and_ends_at_centre() {
        // Unassisted (the model is then linear, the tyre at 0.06 deg of
        // road-wheel angle too), no friction, let go at 1 deg. The hands-off
        // trajectory (RK4 on 0.5 ms sub-steps) against the exact solution
        // of the linearised hands-off model, exp(A t) x0 by the exact ZOH
        // of `linear.rs`: RK4's error per sub-step is (lambda h)^5 / 120
        // of the state for the fastest mode, |lambda| h < 0.1 here (checked
        // below), i.e. < 1e-7, accumulated over 8000 sub-steps of decaying
        // modes: 1e-4 of the initial angle bounds it. And the slowest
        // eigenvalue's real part sigma bounds the end: after 4 s the angle
        // left is below 10 exp(4 sigma) of the start (10: the modal
        // amplitudes of a 6-state system started from one state).
        for kmh in [40.0, 80.0, 120.0] {
            let mut e = eps_at(
                kmh,
                sbw_model::eps::EpsParams {
                    assist_gain: 0.0,
                    ..preset("passenger").eps
                },
            );
            let lin = e.linearized_hands_off(0.0);
            let ev = lin.eigenvalues().unwrap();
            let fastest = ev
                .iter()
                .map(|&(re, im)| libm::hypot(re, im))
                .fold(0.0, f64::max);
            assert!(fastest * 0.5e-3 < 0.1, "{kmh}: {ev:?}");
            let slowest = ev
                .iter()
                .map(|&(re, _)| re)
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(slowest < 0.0, "{kmh} km/h: {ev:?}");
            let th0 = 1f64.to_radians();
            e.let_go(th0, 0.0);
            let d = lin.discretize(DT).unwrap();
            let mut x = nalgebra::SVector::<f64, 6>::zeros();
            x[4] = th0;
            let mut worst: f64 = 0.0;
            let mut last = None;
            for _ in 0..4000 {
                let o = e.step_hands_off().unwrap();
                x = d.step(&x, &nalgebra::Vector1::new(0.0));
                worst = worst.max((o.wheel_angle - x[4]).abs());
                assert!(o.hands_off && o.driver_torque == 0.0);
                last = Some(o);
            }
            assert!(
                worst < 1e-4 * th0,
                "{kmh} km/h: {worst} rad off the linear model"
            );
            let end = last.unwrap().wheel_angle.abs();
            let bound = 10.0 * libm::exp(4.0 * slowest) * th0;
            eprintln!(
                "{kmh} km/h hands off: {worst:.3e} rad off the linear model, {end:.3e} rad left \
                 after 4 s (bound {bound:.3e}); slowest eigenvalue {slowest:.3}, {ev:?}"
            );
            assert!(
                end < bound,
                "{kmh} km/h: {end} rad left, bound {bound} ({ev:?})"
            );
        }
    }

    #[test]
    fn eps_on_centre_assist_below_1_nm_is_small_at_100_kmh_with_a_speed_rising_dead_band() {
        // The boost curve written out: T = T_max s(K(V) (tau - tau_0(V)
        // s(tau / tau_0(V))) / T_max), s(u) = u / sqrt(1 + u^2), the same
        // operations as the code's, so to 1e-12 (rounding); K(V) = 8 / (1 +
        // 100/40) = 2.29, tau_0(V) = 0.3 + d (2.5 / 3.5). With d = 2.5 Nm
        // (the feel preset's value) tau_0 = 2.09 Nm and at tau = 1 Nm the
        // assist is 2.29 * (1 - 1 / sqrt(1 + 0.478^2)) = 0.224 Nm; the
        // presets' d = 0 gives today's 0.3 Nm dead band and 1.63 Nm of
        // assist at 1 Nm, 7 times as much.
        let base = preset("passenger").eps;
        let v = kmh_to_ms(100.0);
        let curve = |d: f64, tau: f64| {
            let k = base.assist_gain / (1.0 + 100.0 / base.assist_speed_ref_kmh);
            let t0 = base.assist_deadband + d * (2.5 / 3.5);
            let sig = |u: f64| u / libm::sqrt(1.0 + u * u);
            base.assist_limit * sig(k * (tau - t0 * sig(tau / t0)) / base.assist_limit)
        };
        let feel = sbw_model::eps::EpsParams {
            assist_deadband_speed_rise: 2.5,
            ..base
        };
        for i in 1..=20 {
            let tau = i as f64 * 0.05;
            for (p, d) in [(&feel, 2.5), (&base, 0.0)] {
                let got = p.assist_torque(tau, v);
                let want = curve(d, tau);
                assert!(
                    (got - want).abs() <= 1e-12 * want.abs(),
                    "d {d} tau {tau}: {got} {want}"
                );
            }
        }
        let at_1 = feel.assist_torque(1.0, v);
        eprintln!(
            "100 km/h, 1 Nm of torsion bar: assist {at_1:.4} Nm (d = 2.5 Nm), {:.4} Nm (d = 0)",
            base.assist_torque(1.0, v)
        );
        assert!(at_1 < 0.23, "{at_1}");
        assert!(base.assist_torque(1.0, v) > 7.0 * at_1);
    }

    /// Steady cornering's front slip angle per road-wheel angle, `q = m
    /// l_r V^2 / (L C_f (L + K V^2))`, written out from the passenger
    /// preset's vehicle.
    pub(super) fn steady_slip_per_steer(kmh: f64) -> f64 {
        let p = preset("passenger").vehicle;
        let l = p.l_f + p.l_r;
        let k = p.mass * (p.l_r * p.c_r - p.l_f * p.c_f) / (l * p.c_f * p.c_r);
        let v = kmh_to_ms(kmh);
        p.mass * p.l_r * v * v / (l * p.c_f * (l + k * v * v))
    }

    /// Steers the prescribed wheel to 30 deg (a raised cosine over 0.5 s),
    /// holds it to 2 s, lets go and runs 6 s hands off; the last outputs.
    fn steer_hold_and_let_go(e: &mut EpsReference) -> sbw_model::eps::EpsOutputs {
        let th = 30f64.to_radians();
        for k in 0..2000 {
            let t = k as f64 * DT;
            let s = (t / 0.5).min(1.0);
            let ang = th * 0.5 * (1.0 - libm::cos(core::f64::consts::PI * s));
            e.step(WheelMotion {
                angle: ang,
                rate: 0.0,
                acceleration: 0.0,
            })
            .unwrap();
        }
        e.let_go(e.last().wheel_angle, 0.0);
        let mut o = e.last();
        for _ in 0..6000 {
            o = e.step_hands_off().unwrap();
        }
        o
    }

    /// The EPS reference on `passenger-feel` (brush tyre and jacking
    /// torque, the preset's 1.5 / 1.9 Nm of column friction), let go at 30
    /// deg at 80 km/h: the friction acts in the nonlinear tyre's branch of
    /// the model too (the branch was merged beside the friction and needed
    /// its own subtraction). With friction the wheel stops within the
    /// friction band and away from centre; without it (the only change) it
    /// returns to centre. The band is the linear tyre's `F_s / stiffness_c`
    /// of the test below: the brush tyre has the same small-slip stiffness
    /// and the jacking torque only adds to it, so the band can only be
    /// narrower (an upper bound).
    #[test]
    fn eps_hands_off_on_the_brush_tyre_sticks_with_friction_and_returns_without() {
        let p = preset("passenger-feel");
        let run = |friction: LuGreParams| {
            let mut e = EpsReference::new(
                sbw_model::eps::EpsParams { friction, ..p.eps },
                p.vehicle,
                p.tire,
                Operating {
                    speed: kmh_to_ms(80.0),
                    mu: 1.0,
                },
                DT,
            )
            .unwrap();
            steer_hold_and_let_go(&mut e)
        };
        let with = run(p.eps.friction);
        let without = run(LuGreParams::NONE);
        let g = p.eps.steering_ratio;
        let stiff = p.vehicle.c_f * p.tire.total_trail() * steady_slip_per_steer(80.0) / (g * g);
        let band = p.eps.friction.stiction / stiff;
        eprintln!(
            "passenger-feel EPS let go at 30 deg: column {:.5} rad with friction (band {band:.4}), {:.2e} rad without",
            with.column_angle, without.column_angle
        );
        assert!(
            with.wheel_rate.abs() < 1e-3,
            "still moving: {}",
            with.wheel_rate
        );
        assert!(
            with.column_angle.abs() <= band * 1.05,
            "{} of {band}",
            with.column_angle
        );
        assert!(
            with.column_angle.abs() > 100.0 * without.column_angle.abs(),
            "with friction {} rad, without {} rad",
            with.column_angle,
            without.column_angle
        );
    }

    #[test]
    fn eps_hands_off_with_column_friction_stops_where_friction_holds_it() {
        // Let go at 30 deg at 80 km/h with 1 Nm of column friction (F_s =
        // 1.2 Nm). The wheel comes back and sticks where the column's
        // restoring torque, the aligning torque through the ratio (the
        // torsion bar carries nothing once nobody holds a wheel at rest,
        // and the assist is then 0), is within the static level:
        // |stiffness_c * th_c| <= F_s. With the road wheels held at
        // delta = th_c / G the car settles into steady cornering, whose
        // front slip angle is alpha_f = q delta, q = m l_r V^2 / (L C_f (L
        // + K V^2)) (the front axle's share of m a_y, a_y = V^2 delta / (L
        // + K V^2), K the understeer gradient), so stiffness_c = C_f (t_p
        // + t_m) mu q / G^2 -- a band of F_s / stiffness_c of column
        // angle (5 % for the car not quite settled). And it is not at
        // centre: a wheel with friction does not return fully.
        let p = preset("passenger");
        let fr = LuGreParams {
            coulomb: 1.0,
            stiction: 1.2,
            stribeck_velocity: 0.02,
            bristle_stiffness: 2000.0,
            bristle_damping: 5.0,
            viscous: 0.0,
        };
        let mut e = eps_at(
            80.0,
            sbw_model::eps::EpsParams {
                friction: fr,
                ..p.eps
            },
        );
        // steer to 30 deg and hold 2 s (prescribed), then let go
        let o = steer_hold_and_let_go(&mut e);
        let g = p.eps.steering_ratio;
        let stiff = p.vehicle.c_f * p.tire.total_trail() * steady_slip_per_steer(80.0) / (g * g);
        let band = fr.stiction / stiff;
        eprintln!(
            "EPS with friction let go at 30 deg: stops at wheel {:.3} deg, column {:.4} rad (band {band:.4})",
            o.wheel_angle.to_degrees(),
            o.column_angle
        );
        assert!(o.wheel_rate.abs() < 1e-3, "still moving: {}", o.wheel_rate);
        assert!(
            o.column_angle.abs() <= band * 1.05,
            "column at {} rad, friction band {band}",
            o.column_angle
        );
        assert!(
            o.wheel_angle.abs() > 1e-3,
            "a wheel with friction does not return fully"
        );
    }
}

mod eps_release {
    //! The release scenario's EPS return: the study's simulation steps the
    //! EPS reference hands off after a `release` profile lets go.

    use sbw_control::ControlConfig;
    use sbw_hil::backend::sim::driver::Profile;
    use sbw_model::{eps::EpsReference, kmh_to_ms, plant::Operating};
    use sbw_study::sim::{SimOptions, Simulation};
    use sbw_tests::preset;

    #[test]
    fn the_release_scenarios_eps_wheel_returns_to_centre_by_itself() {
        // tests/scenarios/release.toml's run: 90 deg at 40 km/h, rise 0.5
        // s, let go at 2 s, 6 s in all. Until the release the EPS wheel is
        // the driver's (prescribed) angle; from it the wheel is the model's
        // own, starting where the driver left it (continuous), and nobody
        // holds it (driver torque 0). Where it ends: the linearised
        // hands-off model's slowest eigenvalue, with the assist at 0 (on
        // centre) and at K(V) (past the dead band), has a real part sigma
        // <= -1.8 1/s (printed below), so after 4 s a linear return leaves
        // exp(4 sigma) < 1e-3 of the angle; with the nonlinear boost curve
        // in between and the modal amplitudes of a 6-state system, under
        // 2 % of 90 deg is asserted -- "ends at centre".
        let p = preset("passenger");
        let profile = Profile::Release {
            angle_deg: 90.0,
            rise_s: 0.5,
            release_s: 2.0,
        };
        let mut opts = SimOptions::new(40.0, 1.0, 1e-3);
        opts.eps = true;
        let mut sim = Simulation::new(&p, &ControlConfig::default(), profile, opts).unwrap();
        let recs = sim.run(6000).unwrap();
        let eps = EpsReference::new(
            p.eps,
            p.vehicle,
            p.tire,
            Operating {
                speed: kmh_to_ms(40.0),
                mu: 1.0,
            },
            1e-3,
        )
        .unwrap();
        let k = p.eps.assist_gain_at(kmh_to_ms(40.0));
        let sigma = [0.0, k].map(|k| {
            eps.linearized_hands_off(k)
                .eigenvalues()
                .unwrap()
                .iter()
                .map(|&(re, _)| re)
                .fold(f64::NEG_INFINITY, f64::max)
        });
        let a0 = 90f64.to_radians();
        let mut before = None;
        let mut peak_past: f64 = 0.0;
        for (i, r) in recs.iter().enumerate() {
            // the period that starts at t - dt is hands off from 2 s on
            let released = r.t - 1e-3 >= 2.0 - 1e-9;
            assert_eq!(r.eps.hands_off, released, "t = {}", r.t);
            if released {
                assert_eq!(r.eps.driver_torque, 0.0);
                if before.is_none() {
                    let prev = &recs[i - 1].eps;
                    // one period at the rate it had (0 at a hold)
                    assert!(
                        (r.eps.wheel_angle - prev.wheel_angle).abs() < 1e-3,
                        "jump at the release: {} -> {}",
                        prev.wheel_angle,
                        r.eps.wheel_angle
                    );
                    before = Some(prev.wheel_angle);
                }
                peak_past = peak_past.max(-r.eps.wheel_angle);
            }
        }
        let held = before.unwrap();
        assert!((held - a0).abs() < 1e-9, "held {held}");
        let end = recs.last().unwrap().eps.wheel_angle;
        eprintln!(
            "EPS released from {:.1} deg at 40 km/h: {:.3} deg after 4 s ({:.4} of it), \
             {:.2} deg past centre at most; slowest eigenvalues {sigma:?}",
            held.to_degrees(),
            end.to_degrees(),
            end / held,
            peak_past.to_degrees()
        );
        assert!(sigma.iter().all(|&s| s <= -1.8), "{sigma:?}");
        assert!((end / held).abs() < 0.02, "{end} of {held} left");

        // With the feel preset's column friction (configs/presets/passenger-feel.toml:
        // 1.5 / 1.9 Nm) the wheel comes to rest off centre, where the
        // restoring torque at the column is within the static level: at
        // rest the torsion bar carries nothing (nobody holds the wheel, so
        // wheel and column angles agree) and the assist is 0, so |th| <=
        // F_s G^2 / (C_f (t_p + t_m) mu q), q the steady-cornering front
        // slip per steer (as in the column-friction test above; the car
        // settles into the turn its stuck wheels hold): 11.7 deg at 40
        // km/h; 5 % for the yaw and sideslip not quite settled.
        let mut pf = p;
        pf.eps.friction = sbw_model::friction::LuGreParams {
            coulomb: 1.5,
            stiction: 1.9,
            stribeck_velocity: 0.02,
            bristle_stiffness: 2000.0,
            bristle_damping: 10.0,
            viscous: 0.0,
        };
        let mut sim =
            Simulation::new(&pf, &ControlConfig::default(), profile_again(), opts).unwrap();
        let recs = sim.run(6000).unwrap();
        let last = recs.last().unwrap().eps;
        let past = recs
            .iter()
            .filter(|r| r.eps.hands_off)
            .map(|r| -r.eps.wheel_angle)
            .fold(0.0, f64::max);
        let g = p.eps.steering_ratio;
        let band = pf.eps.friction.stiction * g * g
            / (p.vehicle.c_f * p.tire.total_trail() * super::friction::steady_slip_per_steer(40.0));
        eprintln!(
            "EPS with column friction 1.5/1.9 Nm: {:.2} deg past centre at most, at rest at {:.3} \
             deg after 4 s (friction band {:.3} deg)",
            past.to_degrees(),
            last.wheel_angle.to_degrees(),
            band.to_degrees()
        );
        assert!(last.wheel_rate.abs() < 1e-3, "{}", last.wheel_rate);
        assert!(
            last.wheel_angle.abs() <= 1.05 * band,
            "{} > {band}",
            last.wheel_angle
        );
    }

    fn profile_again() -> Profile {
        Profile::Release {
            angle_deg: 90.0,
            rise_s: 0.5,
            release_s: 2.0,
        }
    }
}

mod rack_friction {
    //! The simulated front axle's rack friction (applied about the
    //! kingpins), through the drive as the daemon drives it.

    use sbw_hil::{
        backend::{sim::SimAxle, Command, CommandKind, Drive},
        config::SimConfig,
    };
    use sbw_model::friction::LuGreParams;
    use sbw_tests::preset;

    /// Rack friction of a passenger car's rack and pinion: 300 N
    /// sliding, 400 N breakaway, the dip over 2 mm/s, 2e6 N/m of bristle
    /// (0.2 mm of presliding at 400 N), bristle damping near sqrt(sigma0
    /// m) for the road wheels' 83 kg at the rack.
    const RACK: LuGreParams = LuGreParams {
        coulomb: 300.0,
        stiction: 400.0,
        stribeck_velocity: 0.002,
        bristle_stiffness: 2e6,
        bristle_damping: 1e4,
        viscous: 0.0,
    };

    /// Road-wheel angle after 3 s of a motor torque ramped over 1 s to
    /// `torque` and held, at 40 km/h.
    fn held(rack: LuGreParams, torque: f64) -> (f64, f64) {
        let mut p = preset("passenger");
        p.friction.rack = rack;
        let dt = 1e-3;
        let mut a =
            SimAxle::new(&p, 40.0, 1.0, SimConfig::default().front_axle.drive(), dt).unwrap();
        a.request_enable(CommandKind::Torque).unwrap();
        let period = 1_000_000;
        for k in 0..3000u64 {
            let now = (k + 1) * period;
            a.read(now).unwrap();
            let t = k as f64 * dt;
            a.write(now, Command::Torque(torque * t.min(1.0))).unwrap();
        }
        let tr = a.truth();
        (tr.road.road_wheel_angle, tr.road_wheel_rate)
    }

    #[test]
    fn a_rack_force_below_the_coulomb_level_moves_the_road_wheels_only_by_presliding() {
        // A motor torque T on the pinion is a rack force T / r_p at rest
        // (the pinion spring and the rack carry it unchanged). Below the
        // Coulomb level the friction holds the road wheels, which move by
        // the bristle deflection only: quasi-statically (as for the
        // steering wheel) z = -(F_s / sigma0) ln(1 - F / F_s) at the rack,
        // z / r_L of road-wheel angle -- an upper bound, since the aligning
        // torque takes part of the load. Without friction the same torque
        // turns them to where the aligning torque balances it, several
        // times further (printed).
        let p = preset("passenger").front_axle;
        let t = 1.6; // Nm: 200 N of rack force
        let f = t / p.pinion_radius;
        assert!(f < RACK.coulomb);
        let bound = -(RACK.stiction / RACK.bristle_stiffness) * libm::log(1.0 - f / RACK.stiction)
            / p.steering_arm;
        let (stuck, rate) = held(RACK, t);
        let (free, _) = held(LuGreParams::NONE, t);
        eprintln!(
            "200 N of rack force: road wheels at {stuck:.3e} rad with rack friction (presliding \
             bound {bound:.3e}), {free:.3e} rad without"
        );
        assert!(stuck.abs() <= bound, "{stuck} > {bound}");
        assert!(rate.abs() < 1e-4, "{rate}");
        assert!(free > 3.0 * bound, "the test can tell: {free}");
        // Twice the static level breaks the wheels away: they turn by far
        // more than presliding, and less than without friction. At rest
        // the friction is sigma0 z with |z| <= F_s / sigma0, so the wheels
        // carry at least F - F_s of the rack force, and the plant being
        // linear they stand at least (1 - F_s / F) of the frictionless
        // angle (1e-3 for the transient left after 2 s of hold).
        let t2 = 2.0 * RACK.stiction * p.pinion_radius;
        let (slid, _) = held(RACK, t2);
        let (free2, _) = held(LuGreParams::NONE, t2);
        eprintln!("800 N: {slid:.3e} rad with friction, {free2:.3e} rad without");
        assert!(slid > 3.0 * bound && slid < free2, "{slid} {free2}");
        let lo = free2 * (1.0 - RACK.stiction / (t2 / p.pinion_radius)) * (1.0 - 1e-3);
        assert!(slid >= lo, "{slid} < {lo}");
    }
}

mod wheel_friction {
    //! The simulated steering wheel's friction, through the drive.

    use sbw_hil::{
        backend::{sim::driver::DriverParams, sim::driver::Profile, sim::SimWheel, Command, Drive},
        config::SimConfig,
    };
    use sbw_model::friction::LuGreParams;
    use sbw_tests::preset;

    /// The feel preset's hand-wheel actuator friction
    /// (configs/presets/passenger-feel.toml).
    const WHEEL: LuGreParams = LuGreParams {
        coulomb: 0.3,
        stiction: 0.4,
        stribeck_velocity: 0.02,
        bristle_stiffness: 2000.0,
        bristle_damping: 5.0,
        viscous: 0.0,
    };

    fn run(friction: LuGreParams, hand: f64) -> (f64, f64) {
        let mut p = preset("passenger");
        p.friction.steering_wheel = friction;
        let profile = Profile::HandTorque {
            points: vec![[0.0, 0.0], [1.0, hand]],
        };
        let mut w = SimWheel::new(
            &p,
            profile,
            DriverParams::default(),
            SimConfig::default().steering_wheel.drive(),
            1e-3,
        )
        .unwrap();
        // never enabled: the bridge is open (no current), as a drive
        // that is off
        for k in 0..3000u64 {
            let now = (k + 1) * 1_000_000;
            w.read(now).unwrap();
            w.write(now, Command::Idle).unwrap();
        }
        let t = w.truth();
        (t.angle, t.rate)
    }

    #[test]
    fn a_hand_torque_below_the_coulomb_level_turns_the_simulated_wheel_only_by_presliding() {
        // The open bridge carries no current, so the hand torque meets
        // only the wheel's viscous damping (0 at rest) and its friction:
        // ramped to 0.15 Nm (half the Coulomb level) over 1 s and held,
        // the wheel moves by the presliding closed form -(F_s / sigma0)
        // ln(1 - tau / F_s) (as for the bare stepper; 1 %), and without
        // friction it turns away (radians).
        let tau = 0.15;
        let (angle, rate) = run(WHEEL, tau);
        let want =
            -(WHEEL.stiction / WHEEL.bristle_stiffness) * libm::log(1.0 - tau / WHEEL.stiction);
        let (free, _) = run(LuGreParams::NONE, tau);
        eprintln!("0.15 Nm by hand: wheel at {angle:.4e} rad (presliding {want:.4e}), {free:.3} rad without friction");
        assert!((angle - want).abs() < 0.01 * want, "{angle} vs {want}");
        assert!(rate.abs() < 1e-6, "{rate}");
        assert!(free > 1.0, "{free}");
    }
}

// ------------------------------------------------ nonlinear tyre, kingpin
//
// The brush tyre's closed forms (Pacejka, "Tire and Vehicle Dynamics",
// ch. 3.2), written out here from the parameters, against the crate's
// functions; then the plant's held-force stepper against a fine RK4 of the
// full nonlinear model written out here.

use sbw_model::{
    plant::idx,
    tire::{self, Relaxation, TireModel, TireParams, Tires},
    GRAVITY,
};

/// The passenger car's static front and rear axle loads, N, by hand.
fn axle_loads(v: &VehicleParams) -> (f64, f64) {
    let l = v.l_f + v.l_r;
    (v.mass * GRAVITY * v.l_r / l, v.mass * GRAVITY * v.l_f / l)
}

/// The `passenger` tyre made a brush tyre, nothing else changed.
fn brush_only() -> TireParams {
    TireParams {
        model: TireModel::Brush,
        ..preset("passenger").tire
    }
}

#[test]
fn brush_force_has_slope_c_at_small_slip_and_saturates_at_mu_fz() {
    let veh = preset("passenger").vehicle;
    let (fzf, fzr) = axle_loads(&veh);
    for (c, fz) in [(veh.c_f, fzf), (veh.c_r, fzr)] {
        for mu in [0.3, 1.0, 1.7] {
            let mfz = mu * fz;
            // F / alpha = -C (1 - lambda + lambda^2 / 3) with lambda =
            // C |alpha| / (3 mu F_z): the slope tends to C with the first
            // correction exactly -lambda; at lambda ~ 1e-5 the remainder
            // lambda^2 / 3 is 3e-11, so the relative defect must lie within
            // lambda (1 +/- 1e-4).
            for alpha in [1e-6, -1e-6] {
                let f = tire::brush_lateral_force(c, mfz, alpha);
                let lambda = c * 1e-6 / (3.0 * mfz);
                let defect = 1.0 - f / (-c * alpha);
                assert!(
                    (defect / lambda - 1.0).abs() < 1e-4,
                    "C {c} mu {mu}: defect {defect}, lambda {lambda}"
                );
            }
            // at and beyond full sliding, alpha_sl = 3 mu F_z / C, the force is
            // the friction limit exactly, with the sign opposing the slip
            let a_sl = 3.0 * mfz / c;
            for k in [1.0, 1.5, 10.0] {
                assert_eq!(tire::brush_lateral_force(c, mfz, k * a_sl), -mfz);
                assert_eq!(tire::brush_lateral_force(c, mfz, -k * a_sl), mfz);
            }
            // below it: odd, monotone and never beyond the limit
            let mut prev = 0.0;
            for i in 1..=2000 {
                let a = a_sl * i as f64 / 1000.0;
                let f = tire::brush_lateral_force(c, mfz, a);
                assert_eq!(tire::brush_lateral_force(c, mfz, -a), -f);
                assert!(-f >= prev && -f <= mfz, "{a}: {f}");
                prev = -f;
            }
        }
    }
}

#[test]
fn brush_trail_and_aligning_moment_collapse_to_zero_at_full_sliding() {
    let veh = preset("passenger").vehicle;
    let t_p0 = preset("passenger").tire.pneumatic_trail;
    let (fzf, _) = axle_loads(&veh);
    for mu in [0.3, 1.0, 1.7] {
        let mfz = mu * fzf;
        let a_sl = 3.0 * mfz / veh.c_f;
        assert_eq!(tire::brush_pneumatic_trail(veh.c_f, mfz, t_p0, 0.0), t_p0);
        for k in [1.0, 1.2, 5.0] {
            assert_eq!(
                tire::brush_pneumatic_trail(veh.c_f, mfz, t_p0, k * a_sl),
                0.0
            );
            assert_eq!(
                tire::brush_pneumatic_moment(veh.c_f, mfz, t_p0, k * a_sl),
                0.0
            );
        }
        // the trail is the moment over the force (two closed forms written
        // differently: agreement to rounding, 1e-12), and falls
        // monotonically from t_p0 to 0
        let mut prev = t_p0;
        for i in 1..1000 {
            let a = a_sl * i as f64 / 1000.0;
            let t = tire::brush_pneumatic_trail(veh.c_f, mfz, t_p0, a);
            let m = tire::brush_pneumatic_moment(veh.c_f, mfz, t_p0, a);
            let f = tire::brush_lateral_force(veh.c_f, mfz, a);
            assert!(
                (t - m / f.abs()).abs() <= 1e-12 * t_p0,
                "{a}: {t} vs {}",
                m / f.abs()
            );
            assert!(t <= prev && t >= 0.0);
            prev = t;
        }
    }
}

#[test]
fn peak_aligning_torque_and_its_slip_match_the_closed_form() {
    // tau / (mu F_z) = 3 t_p lambda (1 - lambda)^3 + t_m (1 - (1 - lambda)^3);
    // d/dlambda = 3 (1 - lambda)^2 (t_p (1 - 4 lambda) + t_m) = 0 gives
    // lambda* = (1 + t_m / t_p) / 4 (1/4 without caster trail, where the
    // peak is (81/256) mu F_z t_p). A scan of 2e5 points over [0, alpha_sl]
    // finds the peak to (h/2)^2 |f''| / 2 ~ 1e-10 relative and its slip to
    // one grid step.
    let p = preset("passenger");
    let veh = p.vehicle;
    let (fzf, _) = axle_loads(&veh);
    for t_m in [0.0, p.tire.mechanical_trail] {
        for mu in [0.5, 1.0] {
            let tp = TireParams {
                mechanical_trail: t_m,
                ..brush_only()
            };
            let tires = Tires::new(&tp, &veh, mu);
            let (t_p, mfz) = (tp.pneumatic_trail, mu * fzf);
            let a_sl = 3.0 * mfz / veh.c_f;
            let n = 200_000;
            let (mut best, mut at) = (0.0f64, 0.0);
            for i in 0..=n {
                let a = a_sl * i as f64 / n as f64;
                let tau = tires.aligning(a);
                if tau > best {
                    (best, at) = (tau, a);
                }
            }
            let ls = (1.0 + t_m / t_p) / 4.0;
            let s = 1.0 - ls;
            let want = mfz * (3.0 * t_p * ls * s * s * s + t_m * (1.0 - s * s * s));
            assert!(
                (best - want).abs() < 1e-9 * want,
                "{t_m} {mu}: {best} vs {want}"
            );
            assert!(
                (at - ls * a_sl).abs() <= a_sl / n as f64,
                "{at} vs {}",
                ls * a_sl
            );
            if t_m == 0.0 {
                assert!((want - 81.0 / 256.0 * mfz * t_p).abs() < 1e-12 * want);
            }
            if t_m > 0.0 && mu == 1.0 {
                // the figure: about 217 Nm, near 0.8 g of front force
                assert!((best - 217.0).abs() < 1.0, "{best}");
                let g_front = -tires.front_force(at) / fzf;
                assert!((g_front - 0.78).abs() < 0.01, "{g_front}");
            }
        }
    }
}

#[test]
fn brush_aligning_torque_hardly_depends_on_mu_in_the_linear_range() {
    // To first order in lambda the brush torque is
    // C (t_p + t_m) alpha (1 - lambda (3 t_p + t_m) / (t_p + t_m)), so its
    // relative distance from C (t_p + t_m) alpha is below 3 lambda; the
    // paper's linear tyre scales it by mu instead.
    let p = preset("passenger");
    let veh = p.vehicle;
    let (fzf, _) = axle_loads(&veh);
    let trail = p.tire.total_trail();
    let alpha = -0.05f64.to_radians();
    let lin = veh.c_f * trail * alpha;
    for mu in [0.3, 0.5, 1.0, 1.4, 1.7] {
        let lambda = veh.c_f * alpha.abs() / (3.0 * mu * fzf);
        let brush = Tires::new(&brush_only(), &veh, mu).aligning(alpha);
        assert!(
            ((brush - lin) / lin).abs() < 3.0 * lambda,
            "mu {mu}: {brush} vs {lin}"
        );
        let paper = Tires::new(&p.tire, &veh, mu).aligning(alpha);
        assert_eq!(paper, tire::aligning_torque(veh.c_f, trail, mu, alpha));
    }
}

/// Runs two plants side by side under the same voltage sequence for `n`
/// ticks; returns the largest difference of the lateral acceleration and of
/// the aligning torque, each over its peak in the first, and the largest
/// `lambda = C_f |alpha_f| / (3 mu F_zf)` the first saw.
fn side_by_side(
    a: &mut RoadWheelPlant,
    b: &mut RoadWheelPlant,
    volts: impl Fn(usize) -> f64,
    n: usize,
) -> (f64, f64, f64) {
    let (mut e_ay, mut e_ta, mut p_ay, mut p_ta, mut a_max) =
        (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for k in 0..n {
        let oa = a.step(volts(k), 0.0).unwrap();
        let ob = b.step(volts(k), 0.0).unwrap();
        p_ay = p_ay.max(oa.lateral_acceleration.abs());
        p_ta = p_ta.max(oa.aligning_torque.abs());
        e_ay = e_ay.max((oa.lateral_acceleration - ob.lateral_acceleration).abs());
        e_ta = e_ta.max((oa.aligning_torque - ob.aligning_torque).abs());
        a_max = a_max.max(oa.front_slip.abs());
    }
    let veh = a.vehicle();
    let mu = a.operating().mu;
    let lambda = veh.c_f * a_max / (3.0 * mu * axle_loads(veh).0);
    (e_ay / p_ay, e_ta / p_ta, lambda)
}

#[test]
fn brush_plant_at_a_small_steer_is_the_linear_plant() {
    // At slips with lambda <= lambda_max the brush forces differ from the
    // linear ones by at most 3 lambda_max of themselves (previous tests);
    // the plant's response to that relative force error, through its
    // well-damped wheel and vehicle modes, is of the same relative size, and
    // the held-force scheme's own error is a further fraction (dt times a
    // mode's rate, ~0.05) of that. So: both outputs within 3 lambda_max of
    // their peak, and the difference must shrink with the steer (it is the
    // tyre's curvature, not an offset).
    let p = preset("passenger");
    for kmh in [40.0, 80.0, 120.0] {
        let op = Operating {
            speed: kmh_to_ms(kmh),
            mu: 1.0,
        };
        let mut prev = f64::INFINITY;
        for amp in [0.2, 0.05] {
            let mut brush =
                RoadWheelPlant::new(p.front_axle, p.vehicle, brush_only(), op, DT).unwrap();
            let mut lin = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT).unwrap();
            let (e_ay, e_ta, lambda) =
                side_by_side(&mut brush, &mut lin, |k| square_wave(k, 1500, amp), 6000);
            assert!(
                lambda > 0.0 && lambda < 0.05,
                "{kmh} {amp}: lambda {lambda}"
            );
            assert!(
                e_ay < 3.0 * lambda && e_ta < 3.0 * lambda,
                "{kmh} km/h, {amp} V: a_y {e_ay}, tau_a {e_ta}, 3 lambda {}",
                3.0 * lambda
            );
            assert!(e_ta < prev, "{kmh} {amp}: {e_ta} not below {prev}");
            prev = e_ta;
        }
    }
}

#[test]
fn brush_cornering_never_exceeds_mu_g() {
    // |F_yf + F_yr| <= mu (F_zf + F_zr) = mu m g for the brush tyre, whose
    // force is monotone up to its sliding limit (no peak above it): its
    // shape allows nothing beyond mu g. A voltage ramp that steers the
    // uncontrolled wheels far into sliding must reach close to mu g (the
    // test would otherwise prove nothing) and never beyond; the linear tyre
    // on the same ramp goes beyond.
    let p = preset("passenger-feel");
    for (kmh, mu) in [(80.0, 1.0), (80.0, 0.5), (120.0, 0.3)] {
        let op = Operating {
            speed: kmh_to_ms(kmh),
            mu,
        };
        let mut brush = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT).unwrap();
        let mut lin = RoadWheelPlant::new(
            p.front_axle,
            p.vehicle,
            TireParams::linear(p.tire.pneumatic_trail, p.tire.mechanical_trail),
            op,
            DT,
        )
        .unwrap();
        let (mut peak, mut peak_lin) = (0.0f64, 0.0f64);
        for k in 0..8000 {
            let v = 6.0 * (k as f64 / 8000.0);
            peak = peak.max(brush.step(v, 0.0).unwrap().lateral_acceleration.abs());
            peak_lin = peak_lin.max(lin.step(v, 0.0).unwrap().lateral_acceleration.abs());
        }
        let g = peak / GRAVITY;
        assert!(g <= mu * (1.0 + 1e-12), "{kmh} {mu}: {g} g");
        assert!(
            g > 0.95 * mu,
            "{kmh} {mu}: only {g} g: the ramp did not reach the limit"
        );
        assert!(
            peak_lin / GRAVITY > mu,
            "{kmh} {mu}: linear {}",
            peak_lin / GRAVITY
        );
    }
}

#[test]
fn jacking_torque_is_gillespies_formula() {
    // M_V = -(F_zl + F_zr) d sin(lambda) sin(delta) + (F_zl - F_zr) d sin(nu) cos(delta),
    // with the front axle's lateral load transfer by its share of the
    // static load: F_zr - F_zl = 2 m_f a_y h / t_f (a_y to the left loads
    // the right wheel). Written out here; agreement to rounding (1e-12).
    let p = preset("passenger-feel");
    let (veh, t) = (p.vehicle, p.tire);
    assert!(t.kingpin_offset != 0.0 && t.cg_height > 0.0);
    let tires = Tires::new(&t, &veh, 1.0);
    let (fzf, _) = axle_loads(&veh);
    let m_f = fzf / GRAVITY;
    let (kpi, cas) = (
        t.kingpin_inclination_deg.to_radians(),
        t.caster_angle_deg.to_radians(),
    );
    for delta in [-0.3, -0.05, 0.0, 0.02, 0.2] {
        for a_y in [-8.0, -1.0, 0.0, 3.0, 9.0] {
            let dz = m_f * a_y * t.cg_height / t.front_track;
            let (fzl, fzr) = (fzf / 2.0 - dz, fzf / 2.0 + dz);
            let d = t.kingpin_offset;
            let want = -(fzl + fzr) * d * libm::sin(kpi) * libm::sin(delta)
                + (fzl - fzr) * d * libm::sin(cas) * libm::cos(delta);
            let got = tires.jacking(delta, a_y);
            assert!(
                (got - want).abs() <= 1e-12 * (fzf * d),
                "{delta} {a_y}: {got} vs {want}"
            );
            // restoring: against the steer, and against the turn
            if delta != 0.0 && a_y == 0.0 {
                assert!(got * delta < 0.0);
            }
        }
    }
    // none by default: the three linear presets
    for name in ["passenger", "paper", "paper-printed"] {
        let q = preset(name);
        assert!(q.tire.is_paper_linear(), "{name}");
        assert_eq!(Tires::new(&q.tire, &q.vehicle, 1.0).jacking(0.3, 5.0), 0.0);
    }
}

#[test]
fn relaxation_lag_has_time_constant_sigma_over_v() {
    // A held kinematic slip a: alpha(t) = a (1 - exp(-t V / sigma)); a
    // ramp a(t) = s t: alpha(t) = s (t - tau (1 - exp(-t / tau))). The
    // discrete lag is exact for both, so the closed forms hold to rounding
    // (1e-12 of the input) at every period boundary, for any period.
    for (sigma, kmh) in [(0.4, 10.0), (0.4, 120.0), (0.3, 50.0), (1.0, 80.0)] {
        let v = kmh_to_ms(kmh);
        let tau = sigma / v;
        for dt in [1e-3, 4e-3] {
            let lag = Relaxation::new(sigma, v, dt);
            let (mut step, mut ramp) = (0.0, 0.0);
            for k in 1..=2000 {
                let t = k as f64 * dt;
                step = lag.step(step, 0.01, 0.01);
                let want = 0.01 * (1.0 - libm::exp(-t / tau));
                assert!((step - want).abs() < 1e-12 * 0.01, "{sigma} {kmh} {t}");
                let s = 0.02;
                ramp = lag.step(ramp, s * (t - dt), s * t);
                let want = s * (t - tau * (1.0 - libm::exp(-t / tau)));
                assert!((ramp - want).abs() < 1e-12 * (s * t), "{sigma} {kmh} {t}");
            }
            // at t = tau the step response is 1 - 1/e
            let n = (tau / dt).round() as usize;
            let mut x = 0.0;
            for _ in 0..n {
                x = lag.step(x, 1.0, 1.0);
            }
            let want = 1.0 - libm::exp(-(n as f64 * dt) / tau);
            assert!((x - want).abs() < 1e-12);
        }
    }
    // sigma = 0: no lag
    assert_eq!(Relaxation::new(0.0, 10.0, DT).step(0.3, 0.1, 0.2), 0.2);
}

#[test]
fn relaxed_plant_force_follows_a_slip_step_with_sigma_over_v() {
    // A plant whose tyre slip is set to 0 while its kinematic slip is a:
    // after a period the tyre slip has moved by (1 - exp(-dt V / sigma)) of
    // the way, the rest of the state barely moving in one period (its
    // change of kinematic slip enters at second order through the ramp
    // term: below 1e-3 of a).
    let p = preset("passenger-feel");
    for kmh in [10.0, 80.0] {
        let v = kmh_to_ms(kmh);
        let op = Operating { speed: v, mu: 1.0 };
        let mut plant = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT).unwrap();
        let mut x = SVector::<f64, 9>::zeros();
        x[idx::SIDESLIP] = 0.01;
        plant.set_state(x);
        let a = plant.kinematic_slip(&x);
        plant.set_tire_slip([0.0, 0.0]);
        plant.step(0.0, 0.0).unwrap();
        let frac = 1.0 - libm::exp(-DT * v / p.tire.relaxation_length);
        for (i, ai) in a.iter().enumerate() {
            let got = plant.tire_slip()[i] / ai;
            assert!(
                (got - frac).abs() < 1e-3 * frac + 1e-3 * DT * v,
                "{kmh} {i}: {got} vs {frac}"
            );
        }
    }
}

/// The full nonlinear road-wheel plant written out for the RK4 reference:
/// state `[9 plant states, alpha_f, alpha_r]` (tyre slips), inputs voltage
/// and external wheel torque; the front axle from its own linear model, the
/// vehicle from Newton's laws with the tyre's forces.
fn nonlinear_derivative(
    fa: &StateSpace<7, 2>,
    veh: &VehicleParams,
    tp: &TireParams,
    tires: &Tires,
    v: f64,
    x: &SVector<f64, 11>,
    volts: f64,
) -> SVector<f64, 11> {
    let (delta, r, beta) = (x[idx::ROAD_WHEEL_ANGLE], x[idx::YAW_RATE], x[idx::SIDESLIP]);
    let (af, ar) = (x[9], x[10]);
    let ff = tires.front_force(af);
    let fr = tires.rear_force(ar);
    let ay = (ff + fr) / veh.mass;
    let road = tires.aligning(af) + tires.jacking(delta, ay);
    let xa = x.fixed_rows::<7>(0).into_owned();
    let dxa = fa.a * xa + fa.b * Vector2::new(volts, road);
    let mut d = SVector::<f64, 11>::zeros();
    d.fixed_rows_mut::<7>(0).copy_from(&dxa);
    d[idx::YAW_RATE] = (veh.l_f * ff - veh.l_r * fr) / veh.yaw_inertia;
    d[idx::SIDESLIP] = (ff + fr) / (veh.mass * v) - r;
    let kin_f = beta + veh.l_f * r / v - delta;
    let kin_r = beta - veh.l_r * r / v;
    let s = tp.relaxation_length;
    if s > 0.0 {
        d[9] = v / s * (kin_f - af);
        d[10] = v / s * (kin_r - ar);
    }
    d
}

/// Runs the plant and the fine RK4 reference side by side and returns, per
/// state (9 plant states and 2 tyre slips), the largest error and the
/// largest one-period change of the reference.
fn held_force_vs_rk4(
    tp: TireParams,
    kmh: f64,
    mu: f64,
    dt: f64,
    volts: impl Fn(f64) -> f64,
    seconds: f64,
) -> ([f64; 11], [f64; 11]) {
    let p = preset("passenger");
    let v = kmh_to_ms(kmh);
    let op = Operating { speed: v, mu };
    let mut plant = RoadWheelPlant::new(p.front_axle, p.vehicle, tp, op, dt).unwrap();
    let fa = p.front_axle.state_space();
    let tires = Tires::new(&tp, &p.vehicle, mu);
    let sub = 100;
    let h = dt / sub as f64;
    let mut xr = SVector::<f64, 11>::zeros();
    let (mut err, mut rate) = ([0.0f64; 11], [0.0f64; 11]);
    let n = (seconds / dt).round() as usize;
    for k in 0..n {
        let u = volts(k as f64 * dt);
        plant.step(u, 0.0).unwrap();
        let before = xr;
        for _ in 0..sub {
            xr = sbw_model::linear::rk4_step(&xr, h, |x| {
                nonlinear_derivative(&fa, &p.vehicle, &tp, &tires, v, x, u)
            });
            if tp.relaxation_length == 0.0 {
                // no lag: the tyre slips are the kinematic ones
                xr[9] = xr[idx::SIDESLIP] + p.vehicle.l_f * xr[idx::YAW_RATE] / v
                    - xr[idx::ROAD_WHEEL_ANGLE];
                xr[10] = xr[idx::SIDESLIP] - p.vehicle.l_r * xr[idx::YAW_RATE] / v;
            }
        }
        let x = plant.state();
        let slip = plant.tire_slip();
        for i in 0..11 {
            let xi = if i < 9 { x[i] } else { slip[i - 9] };
            err[i] = err[i].max((xi - xr[i]).abs());
            rate[i] = rate[i].max((xr[i] - before[i]).abs());
        }
    }
    (err, rate)
}

#[test]
fn held_force_stepper_matches_fine_rk4_of_the_nonlinear_plant() {
    // Derivation of the tolerance, before any run: the stepper is exact for
    // the linear part and for a held difference D = F_nl - F_lin; a
    // difference held at its start-of-period value is, on average over a
    // period, the difference delayed by dt/2, so each state's error is
    // about dt/2 times the rate at which D moves it, which we took to be at
    // most the state's own rate. Allowing a factor 2 for the error fed back
    // through the loop: each state within its largest one-period change of
    // the reference (dt times its largest rate); RK4 (100 sub-steps, |lambda
    // h| <= 0.01, error ~1e-10 of a state) and rounding are far below.
    //
    // What happened (said so the reader can judge it): the first stepper
    // held D at its start value and failed this by 1.5x in the sideslip at
    // mu = 1 (first-order convergence, error ratio 1.99 for dt/2). The
    // assumption was wrong, not the tolerance: in sliding the linear force
    // -C alpha is several times mu F_z and D nearly cancels it, so D moves
    // a state much faster than the state's net rate. We changed the scheme,
    // not the tolerance: D is now held at the mean of its start value and
    // its value at a predicted end (Heun, second order for smooth D), which
    // passes it with room (errors 1-50 % of it, the worst at mu = 0.5 deep
    // in sliding). Its convergence is between first and second order, as a
    // second-order scheme's is on forces that are only C1 at zero slip and
    // C2 at full sliding (measured: error ratios 2.3-3.1 for dt/2 with the
    // brush tyre alone, 3.6-4.3 with the relaxation length, which smooths
    // the forces): so halving dt must divide the error of the
    // road-wheel angle and the sideslip by more than 1.8 (a wrong column,
    // a force at the wrong time, a missing jacking torque would not
    // converge at all).
    let feel = preset("passenger-feel").tire;
    let cases = [
        ("brush", brush_only(), 80.0, 1.0),
        ("brush mu 0.5", brush_only(), 80.0, 0.5),
        ("feel", feel, 80.0, 1.0),
        ("feel 10 km/h", feel, 10.0, 1.0),
        ("feel 120 km/h", feel, 120.0, 0.8),
    ];
    // a voltage sine that steers well into sliding (lambda near and above 1
    // at its peak) and back
    let volts = |t: f64| 4.0 * libm::sin(2.0 * core::f64::consts::PI * 0.5 * t);
    for (name, tp, kmh, mu) in cases {
        let (err, rate) = held_force_vs_rk4(tp, kmh, mu, DT, volts, 4.0);
        for i in 0..11 {
            assert!(
                err[i] <= rate[i] + 1e-9 * rate[i].max(1e-12) * 1e3,
                "{name}: state {i}: error {} above dt max|x'| {}",
                err[i],
                rate[i]
            );
        }
        let (err2, _) = held_force_vs_rk4(tp, kmh, mu, DT / 2.0, volts, 4.0);
        for i in [idx::ROAD_WHEEL_ANGLE, idx::SIDESLIP] {
            let ratio = err[i] / err2[i];
            assert!(
                ratio > 1.8,
                "{name}: state {i}: error {} at dt, {} at dt/2 (ratio {ratio})",
                err[i],
                err2[i]
            );
        }
    }
}

#[test]
fn eps_reference_with_the_brush_tyre_matches_fine_step_reference() {
    // As `eps_rk4_matches_fine_step_reference` (the same 1e-6), with the
    // brush tyre and the jacking torque of `passenger-feel` (its forces are
    // C1 at zero slip and C2 at full sliding, smooth elsewhere: RK4 keeps
    // its order between the few crossings), on the scenarios' +/-100 deg
    // weave, which at 80 km/h reaches the sliding range (checked). Larger
    // inputs spin the car (both axles sliding, sideslip growing without
    // bound at 120 km/h), where trajectories separate whatever the
    // integrator. The preset's column friction is taken out: its bristle
    // update is held over each RK4 sub-step (first order, docs/model.md
    // "Friction"), and this test is about the tyre.
    for (kmh, min_g) in [(10.0, 0.0), (80.0, 0.8), (120.0, 0.8)] {
        let mut p = preset("passenger-feel");
        p.eps.friction = sbw_model::friction::LuGreParams::NONE;
        let op = Operating {
            speed: kmh_to_ms(kmh),
            mu: 1.0,
        };
        let mut coarse = EpsReference::new(p.eps, p.vehicle, p.tire, op, DT).unwrap();
        let mut fine = EpsReference::new(p.eps, p.vehicle, p.tire, op, DT / 64.0).unwrap();
        let (mut worst, mut peak, mut peak_ay) = (0.0f64, 0.0f64, 0.0f64);
        for k in 0..10_000 {
            let t = k as f64 * DT;
            let w = 2.0 * core::f64::consts::PI * 0.5;
            let amp = 100.0f64.to_radians();
            let m = WheelMotion {
                angle: amp * libm::sin(w * t),
                rate: amp * w * libm::cos(w * t),
                acceleration: -amp * w * w * libm::sin(w * t),
            };
            let c = coarse.step(m).unwrap();
            peak_ay = peak_ay.max(c.lateral_acceleration.abs());
            let mut f = Default::default();
            for j in 0..64 {
                let tj = j as f64 * DT / 64.0;
                f = fine
                    .step(WheelMotion {
                        angle: m.angle + m.rate * tj,
                        ..m
                    })
                    .unwrap();
            }
            let f: sbw_model::eps::EpsOutputs = f;
            peak = peak.max(f.driver_torque.abs());
            worst = worst.max((c.driver_torque - f.driver_torque).abs());
        }
        assert!(worst < 1e-6 * peak, "{kmh} km/h: {worst} of {peak}");
        assert!(peak_ay / GRAVITY >= min_g, "{kmh}: {} g", peak_ay / GRAVITY);
    }
}

#[test]
fn the_nonlinear_plant_keeps_the_linear_zoh_bits_and_the_linear_presets_step_by_it_alone() {
    // The held-force columns are a separate discretization: the brush
    // plant's `Discrete` is the linear plant's to the bit, and a linear
    // preset's step is `Ad x + Bd u` to the bit (no held difference).
    let p = preset("passenger-feel");
    let linear = TireParams::linear(p.tire.pneumatic_trail, p.tire.mechanical_trail);
    for (kmh, mu) in [(10.0, 1.0), (80.0, 0.5), (120.0, 1.4)] {
        let op = Operating {
            speed: kmh_to_ms(kmh),
            mu,
        };
        let feel = RoadWheelPlant::new(p.front_axle, p.vehicle, p.tire, op, DT).unwrap();
        let mut lin = RoadWheelPlant::new(p.front_axle, p.vehicle, linear, op, DT).unwrap();
        assert_eq!(feel.discrete(), lin.discrete());
        assert!(feel.force_columns_discrete().iter().any(|&v| v != 0.0));
        assert!(lin.force_columns_discrete().iter().all(|&v| v == 0.0));
        let d = *lin.discrete();
        let mut x = *lin.state();
        for k in 0..2000 {
            let u = Vector2::new(square_wave(k, 300, 2.0), square_wave(k, 700, 5.0));
            lin.step(u[0], u[1]).unwrap();
            x = d.step(&x, &u);
            assert_eq!(*lin.state(), x, "{kmh} {k}");
        }
    }
}
