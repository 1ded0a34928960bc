//! The control law against the plant: closed-loop stability of every design,
//! wheel synchronization, the torque loop, schedule transitions, and the
//! safety envelope under any input.

use nalgebra::Matrix2;
use proptest::prelude::*;
use sbw_control::{
    config::{Actuation, Scheduling},
    envelope::Faults,
    lqr::spectral_radius,
    wheel_sync, AxleInputs, AxleStatus, ControlConfig, Controller, Inputs,
};
use sbw_hil::backend::sim::driver::Profile;
use sbw_model::plant::{Operating, RoadWheelPlant};
use sbw_study::sim::{SimOptions, Simulation};
use sbw_tests::preset;

const DT: f64 = 1e-3;

/// The daemon's engine on the simulated clock with ideal sensors (exact
/// angles and currents, no delay): the closed-form checks below are exact.
fn opts(kmh: f64) -> SimOptions {
    SimOptions::new(kmh, 1.0, DT).ideal_sensors()
}

/// The driver holds the wheel at `deg`.
fn hold(deg: f64) -> Profile {
    Profile::Table {
        points: vec![[0.0, deg]],
    }
}

#[test]
fn every_design_is_stable_in_every_band_at_paper_speeds() {
    for name in ["passenger", "paper"] {
        let p = preset(name);
        let c = Controller::new(&p, &ControlConfig::default(), DT).unwrap();
        let mut loops: Vec<_> = c.torque_loop_designs().to_vec();
        loops.push(*c.fixed_torque_loop_design());
        for (band, g) in loops.iter().enumerate() {
            let k = Matrix2::new(g.k_i, -g.k_z, 0.0, 0.0);
            let cl = g.ad - Matrix2::from_columns(&[g.bd, nalgebra::Vector2::zeros()]) * k;
            let rho = spectral_radius(&cl).unwrap();
            assert!(rho < 1.0, "{name} torque loop band {band}: {rho}");
        }
        for kmh in [10.0, 80.0, 120.0] {
            let plant = RoadWheelPlant::new(
                p.front_axle,
                p.vehicle,
                p.tire,
                Operating {
                    speed: sbw_model::kmh_to_ms(kmh),
                    mu: 1.0,
                },
                DT,
            )
            .unwrap();
            let cl =
                wheel_sync::closed_loop_with_plant(c.wheel_sync_design(), plant.discrete(), DT);
            let rho = spectral_radius(&cl).unwrap();
            assert!(
                rho < 1.0,
                "{name} wheel sync on the full plant at {kmh}: {rho}"
            );
        }
    }
}

#[test]
fn road_wheel_follows_the_steering_wheel_with_zero_steady_state_error() {
    // Step of 15 deg at the steering wheel, held by the driver: the road
    // wheels must settle at 1 deg (15:1), integral action removing the
    // aligning torque's effect. Ideal encoder, so the target is exact.
    // Both front-axle actuation modes: our voltage loop, and a drive that
    // closes its own current loop (torque commands).
    let p = preset("passenger");
    for (kmh, mode) in [10.0, 80.0, 120.0]
        .into_iter()
        .flat_map(|v| [(v, Actuation::Voltage), (v, Actuation::Torque)])
    {
        let cfg = ControlConfig {
            front_axle_actuation: mode,
            ..Default::default()
        };
        let mut sim = Simulation::new(&p, &cfg, hold(15.0), opts(kmh)).unwrap();
        let r = sim.run_last(5000).unwrap();
        let want = r.steering_angle / p.steering_ratio;
        let err = (r.road.road_wheel_angle - want).abs();
        assert!(
            err < 1e-6 * want.abs(),
            "{kmh} km/h {mode:?}: error {err} rad"
        );
        assert!(r.road.aligning_torque.abs() > 1.0, "the load is real");
    }
}

#[test]
fn torque_loop_delivers_the_commanded_torque() {
    // Wheel held still by the driver: in steady state the motor current
    // must be exactly the commanded torque over the motor constant.
    let p = preset("passenger");
    let mut sim = Simulation::new(
        &p,
        &ControlConfig::default(),
        hold(0.5f64.to_degrees()),
        opts(80.0),
    )
    .unwrap();
    let r = sim.run_last(5000).unwrap();
    let delivered = r.steering_current * p.steering_wheel.motor_constant;
    assert!(r.control.motor_torque.abs() > 1.0);
    assert!(
        (delivered - r.control.motor_torque).abs() < 1e-6 * r.control.motor_torque.abs(),
        "delivered {delivered} commanded {}",
        r.control.motor_torque
    );
}

#[test]
fn torque_actuation_runs_the_same_law() {
    // Torque mode (a drive closing its own current loop, emulated ideal):
    // the same feedback law, so the same feedback torque as voltage mode up
    // to the torque-loop dynamics; the wheel held still, so in steady state
    // both deliver k i = motor_torque.
    let p = preset("passenger");
    let mut results = Vec::new();
    for act in [Actuation::Voltage, Actuation::Torque] {
        let cfg = ControlConfig {
            actuation: act,
            ..Default::default()
        };
        let mut sim = Simulation::new(&p, &cfg, hold(0.5f64.to_degrees()), opts(80.0)).unwrap();
        let r = sim.run_last(5000).unwrap();
        let delivered = r.steering_current * p.steering_wheel.motor_constant;
        assert!(
            (delivered - r.control.motor_torque).abs() < 1e-6 * r.control.motor_torque.abs(),
            "{act:?}: delivered {delivered} commanded {}",
            r.control.motor_torque
        );
        if act == Actuation::Torque {
            assert_eq!(r.control.steering_voltage, 0.0);
        }
        results.push(r.control.terms.tau_total);
    }
    assert!(
        (results[0] - results[1]).abs() < 1e-6 * results[0].abs(),
        "{results:?}"
    );
}

/// The steering-wheel loop of eq. (24): tau_sm feeds the motor's own torque
/// back through the 5 Hz filter and the signed-RMS mean, the torque loop and
/// the motor. Built from the real components, with k_feel free (the
/// controller itself rejects k_feel > 1), the wheel held still.
fn feel_loop_response(k_feel: f64, ticks: usize) -> Vec<f64> {
    use sbw_control::{feedback::FeedbackLaw, torque_loop};
    let p = preset("passenger");
    let cfg = ControlConfig::default();
    let sw = p.steering_wheel;
    let mut law = FeedbackLaw::new(
        cfg.torque_map,
        cfg.compensation,
        sw.motor_constant,
        p.front_axle.motor.motor_constant,
        cfg.current_filter_hz,
        cfg.signed_rms_time,
        DT,
    )
    .unwrap();
    let g = torque_loop::design(&sw, DT, 0.3, cfg.torque_loop.integral_time).unwrap();
    let mut tl = torque_loop::TorqueLoop::default();
    let mut wheel = sbw_model::motor::SteeringWheel::new(sw, DT).unwrap();
    let i_a2 = 5.0; // a steady road load: tau_fm = 4.5 Nm
    let mut out = Vec::with_capacity(ticks);
    for _ in 0..ticks {
        let s = wheel.state();
        let d = law.derivatives(0.0);
        let terms = law.step(&d, 0.0, 80.0, s.current, i_a2, k_feel);
        let (v, _) = tl.step(&g, &sw, DT, -terms.tau_total, s.current, s.rate);
        // the driver's hand holds the wheel: a stiff spring to zero
        let hand = -2000.0 * s.angle - 50.0 * s.rate;
        wheel.step(v, hand).unwrap();
        out.push(terms.tau_total);
    }
    out
}

#[test]
fn feel_loop_settles_at_the_closed_form_and_goes_unstable_only_well_above_one() {
    // Steady state of tau_total = k_feel (tau_fm + tau_map - tau_total):
    // tau_total = k_feel X / (1 + k_feel), X = k_fm i_a2 (angle 0: no map).
    let p = preset("passenger");
    let x = p.front_axle.motor.motor_constant * 5.0;
    for kf in [0.1, 0.14, 0.6, 0.95, 1.0] {
        let y = feel_loop_response(kf, 4000);
        let want = kf * x / (1.0 + kf);
        let last = *y.last().unwrap();
        assert!(
            (last - want).abs() < 1e-6 * want,
            "k_feel {kf}: {last} vs {want}"
        );
    }
    // Instability: the oscillation over the last second no longer decays.
    let unstable = |kf: f64| {
        let y = feel_loop_response(kf, 6000);
        let swing = |a: &[f64]| {
            let (lo, hi) = a
                .iter()
                .fold((f64::MAX, f64::MIN), |(l, h), v| (l.min(*v), h.max(*v)));
            hi - lo
        };
        swing(&y[5000..]) > 0.5 * swing(&y[3000..4000]).max(1e-9) && swing(&y[5000..]) > 1e-3
    };
    assert!(!unstable(1.0));
    let mut lo = 1.0;
    let mut hi = 64.0;
    assert!(unstable(hi), "the loop must go unstable at some gain");
    for _ in 0..12 {
        let mid = 0.5 * (lo + hi);
        if unstable(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    println!("feel loop: critical k_feel between {lo:.3} and {hi:.3}");
    assert!(lo > 1.5, "stability margin at k_feel = 1: critical {lo}");
}

/// Measured inputs: the front-axle motor where a rigid axle puts it
/// (motor angle = road-wheel angle x 15 = steering angle for 15:1 and the
/// passenger preset's 1/15 kinematic ratio).
fn inputs(angle: f64, kmh: f64, i1: f64, i2: f64) -> Inputs {
    Inputs {
        steering_angle: angle,
        steering_current: i1,
        front_axle: AxleInputs {
            motor_angle: angle,
            motor_current: i2,
            status: AxleStatus::Fresh,
        },
        speed_kmh: kmh,
        ..Inputs::default()
    }
}

#[test]
fn crossing_a_band_boundary_moves_the_output_by_at_most_the_slew_limit() {
    let p = preset("passenger");
    for jump in [false, true] {
        let mut c = Controller::new(&p, &ControlConfig::default(), DT).unwrap();
        let slew = c.envelope().slew_step();
        // settle at 20 km/h with a steady load
        let mut prev = 0.0;
        for _ in 0..3000 {
            prev = c.step(&inputs(0.6, 20.0, 0.0, 8.0)).motor_torque;
        }
        let speeds: Vec<f64> = if jump {
            // instantaneous jumps across both boundaries
            [20.0, 40.0, 40.0, 90.0, 110.0, 110.0, 25.0]
                .iter()
                .flat_map(|&v| core::iter::repeat_n(v, 500))
                .collect()
        } else {
            (0..4000).map(|k| 20.0 + k as f64 * 0.025).collect()
        };
        let mut crossed = 0.0f64;
        for v in speeds {
            let o = c.step(&inputs(0.6, v, 0.0, 8.0));
            if !jump {
                // a slow speed ramp across the boundaries: the schedule
                // itself must be smooth, the slew limiter never needed
                assert!(!o.envelope.slew_limited, "v={v}");
            }
            let d = (o.motor_torque - prev).abs();
            assert!(d <= slew * (1.0 + 1e-12), "jump={jump} v={v}: {d} > {slew}");
            crossed = crossed.max(d);
            prev = o.motor_torque;
            assert!(o.faults.is_empty());
        }
        assert!(crossed > 0.0);
    }
}

#[test]
fn ramp_request_brings_the_torque_to_zero_within_the_ramp_time() {
    let p = preset("passenger");
    let mut c = Controller::new(&p, &ControlConfig::default(), DT).unwrap();
    for _ in 0..2000 {
        c.step(&inputs(1.0, 120.0, 0.0, 20.0));
    }
    let t0 = c.last().motor_torque;
    assert!(t0.abs() > 1.0);
    let ramp_time = c.envelope().params().ramp_time;
    let ticks = (ramp_time / DT).ceil() as usize;
    let mut prev = t0.abs();
    for k in 0..=ticks {
        let mut i = inputs(1.0, 120.0, 0.0, 20.0);
        i.ramp_down = true;
        let o = c.step(&i);
        assert!(o.motor_torque.abs() <= prev);
        prev = o.motor_torque.abs();
        if k == ticks {
            assert_eq!(o.motor_torque, 0.0);
        }
    }
    assert!(c.faults().contains(Faults::RAMP_REQUESTED));
}

#[test]
fn bad_configuration_names_the_field() {
    let p = preset("passenger");
    let mut cfg = ControlConfig::default();
    cfg.schedule.cells[2].k_feel = 5.0;
    let e = Controller::new(&p, &cfg, DT).unwrap_err().to_string();
    assert!(
        e.contains("schedule.cells[2].k_feel") && e.contains('5') && e.contains("[0.1, 1]"),
        "{e}"
    );
    let cfg = ControlConfig {
        current_filter_hz: f64::NAN,
        ..Default::default()
    };
    let e = Controller::new(&p, &cfg, DT).unwrap_err().to_string();
    assert!(e.contains("current_filter_hz") && e.contains("NaN"), "{e}");
    let mut cfg = ControlConfig::default();
    cfg.envelope.slew_rate = -1.0;
    let e = Controller::new(&p, &cfg, DT).unwrap_err().to_string();
    assert!(e.contains("envelope.slew_rate"), "{e}");
    // a hand-wheel actuator's limits (issue 13, item 6): every setting
    // beyond them is refused with its key, its value and the range
    type Case = (&'static str, fn(&mut ControlConfig), &'static str);
    let limits: [Case; 4] = [
        (
            "envelope.max_torque",
            |c| c.envelope.max_torque = 100.0,
            "[0, 20]",
        ),
        (
            "envelope.slew_rate",
            |c| c.envelope.slew_rate = 1e6,
            "[1.5, 1000]",
        ),
        // too slow to stop from max_torque within 10 s: the slew is named
        // with a range that is not empty
        (
            "envelope.slew_rate",
            |c| c.envelope.slew_rate = 1e-3,
            "[1.5, 1000]",
        ),
        ("max_current", |c| c.max_current = 1e4, "[1, 1000]"),
    ];
    for (key, set, range) in limits {
        let mut cfg = ControlConfig::default();
        set(&mut cfg);
        let e = Controller::new(&p, &cfg, DT).unwrap_err().to_string();
        assert!(e.contains(key) && e.contains(range), "{key}: {e}");
    }
    assert!(Controller::new(&p, &ControlConfig::default(), 0.0).is_err());
}

#[test]
fn fixed_gains_variant_uses_its_k_feel() {
    let p = preset("passenger");
    let cfg = ControlConfig {
        scheduling: Scheduling::Fixed,
        ..Default::default()
    };
    let mut c = Controller::new(&p, &cfg, DT).unwrap();
    let o = c.step(&inputs(0.5, 80.0, 0.0, 5.0));
    assert_eq!(o.terms.k_feel, cfg.fixed.k_feel);
    let mut c = Controller::new(&p, &ControlConfig::default(), DT).unwrap();
    assert_eq!(c.step(&inputs(0.5, 80.0, 0.0, 5.0)).terms.k_feel, 0.60);
}

fn bounded_input() -> impl Strategy<Value = (f64, f64, f64, f64, f64, u32, usize)> {
    (
        -7.0f64..7.0,
        0.0f64..250.0,
        -400.0f64..400.0,
        -400.0f64..400.0,
        // the front-axle motor anywhere inside its physical range
        -sbw_control::controller::MAX_AXLE_MOTOR_ANGLE
            ..sbw_control::controller::MAX_AXLE_MOTOR_ANGLE,
        // gaps: one period, sub-stepped gaps, and restarts beyond
        // MAX_GAP_TICKS
        prop_oneof![
            Just(1u32),
            1u32..=sbw_control::controller::MAX_GAP_TICKS + 10
        ],
        // front-axle sample fresh, stale or lost
        0usize..3,
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn finite_bounded_inputs_give_finite_outputs_inside_the_envelope(
        seq in proptest::collection::vec(bounded_input(), 1..300),
        preset_ix in 0usize..2,
        wheel_mode in 0usize..2,
        axle_mode in 0usize..2,
        law_ix in 0usize..3,
    ) {
        let p = preset(["passenger", "paper"][preset_ix]);
        let modes = [Actuation::Voltage, Actuation::Torque];
        let cfg = ControlConfig {
            actuation: modes[wheel_mode],
            front_axle_actuation: modes[axle_mode],
            // every law through the same envelope
            law: [
                sbw_control::Law::Paper,
                sbw_control::Law::RackForce,
                sbw_control::Law::ReferenceModel,
            ][law_ix],
            ..Default::default()
        };
        let mut c = Controller::new(&p, &cfg, DT).unwrap();
        let slew = c.envelope().slew_step();
        let mut prev = 0.0;
        for (angle, kmh, i1, i2, motor, elapsed, status) in seq {
            let mut i = inputs(angle, kmh, i1, i2);
            i.front_axle.motor_angle = motor;
            i.elapsed_ticks = elapsed;
            i.front_axle.status = [AxleStatus::Fresh, AxleStatus::Stale, AxleStatus::Lost][status];
            let o = c.step(&i);
            for v in [
                o.motor_torque,
                o.steering_voltage,
                o.front_axle_command,
                o.terms.tau_total,
                o.rack_force.tau_total,
                o.reference_model.tau_total,
                o.hand_torque.torque,
            ] {
                prop_assert!(v.is_finite());
            }
            let env = c.envelope();
            prop_assert!(o.motor_torque.abs() <= env.limit() + 1e-12);
            prop_assert!(env.limit() <= env.params().max_torque);
            prop_assert!((o.motor_torque - prev).abs() <= slew * (1.0 + 1e-12));
            prop_assert!(o.steering_voltage.abs() <= p.steering_wheel.voltage_limit);
            if status == 2 {
                prop_assert_eq!(o.front_axle_command, 0.0, "no command for a lost axle");
            }
            prop_assert!(o.front_axle_command.abs() <= c.design().front_axle_limit());
            prop_assert!(o.faults.is_empty());
            prev = o.motor_torque;
        }
    }

    #[test]
    fn non_finite_inputs_raise_a_fault_and_ramp_the_torque_to_zero(
        warmup in 1usize..500,
        field in 0usize..5,
        bad in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)],
    ) {
        let p = preset("passenger");
        let mut c = Controller::new(&p, &ControlConfig::default(), DT).unwrap();
        for _ in 0..warmup {
            c.step(&inputs(0.8, 100.0, 0.0, 15.0));
        }
        let mut i = inputs(0.8, 100.0, 0.0, 15.0);
        match field {
            0 => i.steering_angle = bad,
            1 => i.steering_current = bad,
            2 => i.speed_kmh = bad,
            3 => i.front_axle.motor_angle = bad,
            _ => i.front_axle.motor_current = bad,
        }
        let before = c.last().motor_torque.abs();
        let o = c.step(&i);
        prop_assert!(o.faults.contains(Faults::NON_FINITE));
        prop_assert!(o.motor_torque.is_finite() && o.motor_torque.abs() <= before);
        let ticks = (c.envelope().params().ramp_time / DT).ceil() as usize + 1;
        let mut last = o.motor_torque.abs();
        for _ in 0..ticks {
            // the fault is latched even when inputs recover
            let o = c.step(&inputs(0.8, 100.0, 0.0, 15.0));
            prop_assert!(o.motor_torque.abs() <= last);
            prop_assert!(o.steering_voltage.is_finite() && o.front_axle_command.is_finite());
            last = o.motor_torque.abs();
        }
        prop_assert_eq!(last, 0.0);
    }
}

#[test]
fn a_wild_finite_sample_is_clamped_flagged_and_forgotten_after_clearing() {
    let p = preset("passenger");
    let mut c = Controller::new(&p, &ControlConfig::default(), DT).unwrap();
    for _ in 0..1000 {
        c.step(&inputs(0.5, 80.0, 0.0, 5.0));
    }
    let o = c.step(&inputs(0.5, 80.0, 1e200, 5.0));
    assert!(o.faults.contains(Faults::OUT_OF_RANGE));
    for _ in 0..500 {
        let o = c.step(&inputs(0.5, 80.0, 0.0, 5.0));
        for v in [
            o.terms.tau_total,
            o.terms.tau_rms,
            o.terms.tau_sm,
            o.motor_torque,
            o.steering_voltage,
            o.front_axle_command,
        ] {
            assert!(v.is_finite());
        }
    }
    assert_eq!(c.last().motor_torque, 0.0, "latched fault ramps to zero");
    c.clear_faults();
    let mut o = c.step(&inputs(0.5, 80.0, 0.0, 5.0));
    for _ in 0..2000 {
        o = c.step(&inputs(0.5, 80.0, 0.0, 5.0));
    }
    assert!(o.faults.is_empty());
    assert!(o.terms.tau_total.is_finite() && o.motor_torque.abs() > 1.0);
}

#[test]
fn a_new_design_swapped_in_keeps_the_state_and_the_torque_continuous() {
    // Retune k_feel and the torque map at a tick boundary while the wheel
    // is loaded: the filters, the integrators, the observer and the
    // envelope carry over, so the first step under the new design moves
    // the torque by at most one slew step, and the new gain shows after.
    let p = preset("passenger");
    let cfg = ControlConfig::default();
    let mut c = Controller::new(&p, &cfg, DT).unwrap();
    for _ in 0..3000 {
        c.step(&inputs(0.8, 80.0, 0.0, 15.0));
    }
    let before = *c.state();
    let t0 = c.last().motor_torque;
    assert!(t0.abs() > 1.0);
    let mut tuned = cfg;
    for cell in &mut tuned.schedule.cells {
        cell.k_feel = 0.9;
    }
    tuned.torque_map.t_in *= 1.2;
    let new = sbw_control::Design::new(&p, &tuned, DT).unwrap();
    let old = c.swap_design(new).unwrap();
    assert_eq!(old.config(), &cfg);
    assert_eq!(c.config(), &tuned);
    // the state's dynamic values are the same; only coefficients changed
    assert_eq!(c.state().estimate(), before.estimate());
    assert_eq!(c.state().torque(), before.torque());
    let slew = c.envelope().slew_step();
    let o = c.step(&inputs(0.8, 80.0, 0.0, 15.0));
    assert!((o.motor_torque - t0).abs() <= slew * (1.0 + 1e-12));
    assert_eq!(o.terms.k_feel, 0.9);
    for _ in 0..2000 {
        c.step(&inputs(0.8, 80.0, 0.0, 15.0));
    }
    assert!(
        c.last().motor_torque.abs() > t0.abs(),
        "the higher gain shows"
    );
    // what cannot change while running is refused, and nothing changes
    let other_period = sbw_control::Design::new(&p, &tuned, 2.0 * DT).unwrap();
    let e = c.swap_design(other_period).unwrap_err();
    assert_eq!(e, sbw_control::DesignError::Incompatible("period"));
    let other_mode = sbw_control::Design::new(
        &p,
        &ControlConfig {
            front_axle_actuation: Actuation::Torque,
            ..tuned
        },
        DT,
    )
    .unwrap();
    assert_eq!(
        c.swap_design(other_mode).unwrap_err(),
        sbw_control::DesignError::Incompatible("front_axle_actuation")
    );
    assert_eq!(c.config(), &tuned);
}

// ---------------------------------------------------------------------
// The virtual end stop (issue 13, item 7)
// ---------------------------------------------------------------------

/// The lock angle and the angle where the stop zone begins, rad.
fn stop_zone(cfg: &ControlConfig) -> (f64, f64) {
    let lock = cfg.max_wheel_angle_deg.to_radians();
    let width = (cfg.envelope.max_torque / cfg.end_stop.stiffness_nm_per_deg).to_radians();
    (lock, lock - width)
}

#[test]
fn beyond_the_lock_the_end_stop_holds_at_max_torque_whatever_the_speed_limit() {
    let p = preset("passenger");
    let cfg = ControlConfig::default();
    let (lock, _) = stop_zone(&cfg);
    let max = cfg.envelope.max_torque;
    // the speed limit at 0 km/h (8 Nm) is below max_torque: the stop's
    // authority is max_torque
    assert!(cfg.envelope.limit_at(0.0) < max);
    for kmh in [0.0, 40.0, 120.0] {
        for past_deg in [1.0, 50.0, 1000.0] {
            for sign in [1.0, -1.0] {
                let mut c = Controller::new(&p, &cfg, DT).unwrap();
                let angle = sign * (lock + f64::to_radians(past_deg));
                let mut i = inputs(angle, kmh, 0.0, 0.0);
                i.front_axle.motor_angle = angle / p.steering_ratio;
                // from rest the slew limit needs max / slew_step ticks
                let ticks = (max / c.envelope().slew_step()).ceil() as usize + 1;
                let mut o = c.step(&i);
                for _ in 0..ticks {
                    o = c.step(&i);
                    assert!(
                        o.faults.is_empty(),
                        "{kmh} km/h, {past_deg} deg: {:?}",
                        o.faults
                    );
                    assert!(o.motor_torque * sign <= 0.0, "pushes towards centre");
                }
                assert_eq!(
                    o.motor_torque,
                    -sign * max,
                    "{kmh} km/h, {past_deg} deg past"
                );
                assert!(o.end_stop * sign < 0.0);
            }
        }
    }
}

#[test]
fn outside_the_stop_zone_the_end_stop_changes_nothing_to_the_bit() {
    // a sweep to just short of the zone, at three speeds: enabled and
    // disabled controllers give identical outputs
    let p = preset("passenger");
    let on = ControlConfig::default();
    let off = ControlConfig {
        end_stop: sbw_control::config::EndStop {
            enabled: false,
            ..on.end_stop
        },
        ..on
    };
    let (_, begin) = stop_zone(&on);
    for kmh in [0.0, 40.0, 120.0] {
        let mut a = Controller::new(&p, &on, DT).unwrap();
        let mut b = Controller::new(&p, &off, DT).unwrap();
        for k in 0..4000 {
            let angle = 0.999 * begin * libm::sin(k as f64 * DT * 2.0);
            let i = inputs(angle, kmh, 1.0, 3.0);
            let (oa, ob) = (a.step(&i), b.step(&i));
            assert_eq!(oa, ob, "tick {k} at {kmh} km/h");
            assert_eq!(oa.end_stop, 0.0, "tick {k} at {kmh} km/h");
        }
    }
}

#[test]
fn the_end_stop_is_not_faded_in() {
    // torque_scale 0 (the first fade-in tick) scales the feel law, not the
    // stop: the same angles give the same stop demand and the wheel is held
    let p = preset("passenger");
    let cfg = ControlConfig::default();
    let (lock, begin) = stop_zone(&cfg);
    let mut faded = Controller::new(&p, &cfg, DT).unwrap();
    let mut full = Controller::new(&p, &cfg, DT).unwrap();
    let mut last = 0.0;
    // a sweep from the zone's start to past the lock, then held there
    for k in 0..1100 {
        let angle = begin + (lock + 0.2 - begin) * (k.min(1000) as f64 / 1000.0);
        let mut i = inputs(angle, 40.0, 0.0, 0.0);
        let full_o = full.step(&i);
        i.torque_scale = 0.0;
        let o = faded.step(&i);
        assert_eq!(o.end_stop, full_o.end_stop, "tick {k}");
        assert!(o.faults.is_empty());
        last = o.motor_torque;
    }
    assert_eq!(last, -cfg.envelope.max_torque);
}

#[test]
fn an_end_stop_zone_wider_than_the_lock_is_refused_by_name() {
    let p = preset("passenger");
    let mut cfg = ControlConfig::default();
    // 15 Nm at 0.01 Nm/deg needs 1500 deg, beyond the 450 deg lock
    cfg.end_stop.stiffness_nm_per_deg = 0.01;
    let e = Controller::new(&p, &cfg, DT).unwrap_err().to_string();
    assert!(e.contains("end_stop.stiffness_nm_per_deg"), "{e}");
    assert!(e.contains("0.01"), "{e}");
    cfg.end_stop.stiffness_nm_per_deg = 1.0;
    cfg.end_stop.damping_nm_s_per_deg = 2.0;
    let e = Controller::new(&p, &cfg, DT).unwrap_err().to_string();
    assert!(e.contains("end_stop.damping_nm_s_per_deg"), "{e}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    /// Any angle, inside or far beyond the lock, at any speed: within
    /// max_torque, slewed, no fault (an out-of-range angle is held, not a
    /// reason to let go).
    #[test]
    fn any_angle_stays_within_max_torque_and_slew_and_never_faults(
        seq in proptest::collection::vec((-20.0f64..20.0, 0.0f64..200.0), 1..400),
    ) {
        let p = preset("passenger");
        let cfg = ControlConfig::default();
        let mut c = Controller::new(&p, &cfg, DT).unwrap();
        let slew = c.envelope().slew_step();
        let mut prev = 0.0;
        for (angle, kmh) in seq {
            let mut i = inputs(angle, kmh, 0.0, 0.0);
            i.front_axle.motor_angle = angle / p.steering_ratio;
            let o = c.step(&i);
            prop_assert!(o.motor_torque.abs() <= cfg.envelope.max_torque);
            prop_assert!((o.motor_torque - prev).abs() <= slew * (1.0 + 1e-12));
            prop_assert!(o.faults.is_empty(), "{:?}", o.faults);
            prev = o.motor_torque;
        }
    }
}

#[test]
fn the_end_stop_never_pushes_away_from_centre_on_the_way_back() {
    // into the stop zone past the lock, then back out at 400 deg/s: the
    // stop's demand never points away from centre
    let p = preset("passenger");
    let cfg = ControlConfig::default();
    let (lock, begin) = stop_zone(&cfg);
    let mut c = Controller::new(&p, &cfg, DT).unwrap();
    let rate = 400f64.to_radians();
    let mut angle = begin;
    let mut k = 0;
    while angle < lock + 0.1 {
        angle += rate * DT;
        let o = c.step(&inputs(angle, 40.0, 0.0, 0.0));
        assert!(o.end_stop <= 0.0, "tick {k} in: {}", o.end_stop);
        k += 1;
    }
    while angle > begin - 0.1 {
        angle -= rate * DT;
        let o = c.step(&inputs(angle, 40.0, 0.0, 0.0));
        assert!(
            o.end_stop <= 0.0,
            "tick {k} out, {} deg: {}",
            angle.to_degrees(),
            o.end_stop
        );
        k += 1;
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    /// A retune of `max_torque` (any value, at any state, the wheel at the
    /// stop or not, ramping or not) never moves the output by more than a
    /// slew step: it comes down to a lower limit at the slew rate.
    #[test]
    fn a_retune_of_max_torque_never_breaks_the_slew_limit(
        warm in 1usize..400,
        angle in -9.0f64..9.0,
        kmh in 0.0f64..150.0,
        new_max in 0.5f64..20.0,
        ramp in proptest::bool::ANY,
        after in 1usize..200,
    ) {
        let p = preset("passenger");
        let cfg = ControlConfig::default();
        let mut c = Controller::new(&p, &cfg, DT).unwrap();
        let slew = c.envelope().slew_step();
        let mut i = inputs(angle, kmh, 0.0, 0.0);
        i.front_axle.motor_angle = angle / p.steering_ratio;
        let mut prev = 0.0;
        for _ in 0..warm {
            prev = c.step(&i).motor_torque;
        }
        let mut tuned = cfg;
        tuned.envelope.max_torque = new_max;
        for pt in tuned.envelope.speed_limit.iter_mut() {
            pt[1] = pt[1].min(new_max);
        }
        tuned.envelope.slew_rate = cfg.envelope.slew_rate;
        tuned.envelope.ramp_time = tuned.envelope.ramp_time.max(new_max / tuned.envelope.slew_rate);
        let design = sbw_control::Design::new(&p, &tuned, DT).unwrap();
        c.swap_design(design).unwrap();
        i.ramp_down = ramp;
        for k in 0..after {
            let o = c.step(&i);
            prop_assert!((o.motor_torque - prev).abs() <= slew * (1.0 + 1e-12),
                "tick {k} after the retune: {prev} -> {}", o.motor_torque);
            prev = o.motor_torque;
        }
    }
}

// ---- the driver's hand torque and the rack_force law (issue 12, "Laws")

/// Runs `spec` (a shipped scenario's run) as `sbw sim` does (its preset,
/// speed, friction, sensors, steering-wheel encoder and profile) with the
/// control configuration `cfg`.
fn run_spec(
    spec: &sbw_study::scenario::RunSpec,
    cfg: &ControlConfig,
) -> Vec<sbw_study::sim::TickRecord> {
    let p = preset(&spec.preset);
    let mut o = SimOptions::new(spec.speed_kmh, spec.mu, spec.period_ms * 1e-3);
    o.sensors.steering_wheel.sensors.encoder_counts = spec.encoder_counts;
    let mut sim = Simulation::new(&p, cfg, spec.input.clone(), o).unwrap();
    sim.run(spec.ticks()).unwrap()
}

fn shipped(file: &str, run: usize) -> sbw_study::scenario::RunSpec {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(file);
    sbw_study::scenario::Study::load(&path).unwrap().runs[run].clone()
}

/// The design's bound on the hand-torque estimate's RMS error over a
/// window of a run, `duration` s long, whose true hand torque changes by
/// `rms_step` Nm per tick in RMS (the changes from the run's start, over
/// the window's number of ticks).
///
/// Two parts, added (the RMS of a sum is at most the sum of the RMS):
/// - noise: the steady-state standard deviation `sigma` of the design
///   (`P` after the update), which counts the encoder's quantization as
///   white noise of variance q^2/12 and the current noise as the sensors
///   make it (0.1 A rms per sample). It is the error under the model's own
///   random walk as well, so an upper figure for the noise alone. The RMS
///   over the window estimates it from about `duration / (2 tc)`
///   independent samples (`tc` the slowest error mode's time constant):
///   three of its standard errors, `sigma 3 sqrt(tc / duration)`, are
///   added.
/// - lag: with `Phi = (I - M C) Ad`, the hand torque's change `D_k` over a
///   tick enters the error as `e_k+1 = Phi e_k + (I - M C) e_h D_k`, so the
///   error's hand-torque component is the convolution of `D` with that
///   impulse response `g`; by Young's inequality its l2 norm is at most
///   `||g||_1 ||D||_2`, i.e. its RMS over the window at most `L1 rms_step`.
///
/// Neglected: the trapezoid rule's error on the motor torque (second order
/// in the period: the current's curvature over 1 ms), and what is left of
/// the priming error (the window starts 23 time constants later).
fn hand_torque_bound(d: &sbw_control::HandTorqueDesign, rms_step: f64, duration: f64) -> f64 {
    let phi = d.error_dynamics();
    // (I - M C) e_h = e_h: C picks the angle, e_h has none
    let mut v = nalgebra::Vector3::<f64>::new(0.0, 0.0, 1.0);
    let mut l1 = 0.0f64;
    for _ in 0..100_000 {
        l1 += v[2].abs();
        v = phi * v;
        if v.norm() < 1e-15 {
            break;
        }
    }
    let sigma = d.std_dev();
    sigma * (1.0 + 3.0 * (d.time_constant() / duration).sqrt()) + l1 * rms_step
}

#[test]
fn the_hand_torque_estimate_is_within_its_designs_bound_of_the_drivers_true_torque() {
    // The virtual driver's true hand torque against the estimate, on a
    // hand-torque programme (slow ramps between holds: the driver's torque
    // itself, the wheel free) and on two shipped scenarios, with the
    // realistic sensors (2000-count encoder, 0.1 A current noise). The
    // bound: `hand_torque_bound`, from the design alone.
    let torque_programme = sbw_study::scenario::RunSpec {
        name: "hand_programme".into(),
        input: Profile::HandTorque {
            points: vec![
                [0.0, 0.0],
                [1.0, 0.0],
                [2.0, 2.0],
                [3.0, 2.0],
                [4.5, -2.0],
                [5.5, -2.0],
                [6.0, 0.0],
            ],
        },
        duration_s: 7.0,
        ..shipped("sine_45.toml", 0)
    };
    let from_s = 0.5;
    // and the weave on passenger-feel, whose wheel has LuGre friction the
    // observer's model leaves out: the estimate is the hand torque plus
    // the friction torque, so that case's bound adds the friction's
    // static level (in steady sliding and at rest, |friction| <= F_s; the
    // bristle damping's transients are short)
    let feel_weave = sbw_study::scenario::RunSpec {
        name: "weave_passenger_feel".into(),
        preset: "passenger-feel".into(),
        ..shipped("weave_100.toml", 0)
    };
    for spec in [
        torque_programme,
        shipped("sine_45.toml", 0),
        shipped("weave_100.toml", 0),
        feel_weave,
    ] {
        let friction = preset(&spec.preset).friction.steering_wheel.stiction;
        let mut cfg = spec.control_config();
        cfg.hand_torque.encoder_counts = spec.encoder_counts;
        let d = *sbw_control::Design::new(&preset(&spec.preset), &cfg, DT)
            .unwrap()
            .hand_torque_design();
        let recs = run_spec(&spec, &cfg);
        let a = sbw_study::hand_torque::accuracy(&recs, from_s);
        let sum_sq: f64 = recs
            .windows(2)
            .map(|w| {
                let d = w[1].hand_torque - w[0].hand_torque;
                d * d
            })
            .sum();
        let rms_step = (sum_sq / a.samples as f64).sqrt();
        let bound = hand_torque_bound(&d, rms_step, spec.duration_s - from_s) + friction;
        println!(
            "{}: hand torque rms {:.3} Nm, estimate error rms {:.3} max {:.3} mean {:.4} Nm \
             (bound {bound:.3}; design sigma {:.3} Nm, tc {:.1} ms)",
            spec.name,
            a.rms_truth_nm,
            a.rms_error_nm,
            a.max_error_nm,
            a.mean_error_nm,
            d.std_dev(),
            d.time_constant() * 1e3
        );
        assert!(a.samples > 1000);
        assert!(a.rms_truth_nm > 0.5, "{}: the driver does work", spec.name);
        assert!(
            a.rms_error_nm <= bound,
            "{}: rms error {} above the design's bound {bound}",
            spec.name,
            a.rms_error_nm
        );
    }
}

#[test]
fn hands_off_is_detected_after_a_release_and_never_while_steering() {
    // Release at 40 km/h (tests/scenarios/release.toml): hands on until
    // the release; off not before `off_after_s` has passed and at most
    // `off_after_s` after the estimate can have fallen below the lower
    // threshold. That fall: the error left by the torque's jump `T0` decays
    // as ||Phi^k|| T0 (see the closed-form test in hand_torque.rs) and the
    // noise stays within 3 sigma (sigma the design's steady-state figure,
    // an upper one for the noise alone, see `hand_torque_bound`); the
    // first k at which their sum is under
    // the threshold bounds the detection's lag.
    for law in [
        sbw_control::Law::Paper,
        sbw_control::Law::RackForce,
        sbw_control::Law::ReferenceModel,
    ] {
        let spec = shipped("release.toml", 0);
        let mut cfg = spec.control_config();
        cfg.law = law;
        let d = *sbw_control::Design::new(&preset(&spec.preset), &cfg, DT)
            .unwrap()
            .hand_torque_design();
        let h = d.hands_off;
        let recs = run_spec(&spec, &cfg);
        let Profile::Release { release_s, .. } = spec.input else {
            panic!("a release")
        };
        let t0 = recs
            .iter()
            .rev()
            .find(|r| r.t < release_s)
            .unwrap()
            .hand_torque;
        assert!(t0.abs() > h.on_above_nm, "held with {t0} Nm");
        let phi = d.error_dynamics();
        let mut power = phi;
        let mut k = 1;
        while power.norm() * t0.abs() + 3.0 * d.std_dev() >= h.off_below_nm {
            power = phi * power;
            k += 1;
            assert!(k < 10_000, "the noise alone reaches the threshold");
        }
        let latest = release_s + k as f64 * DT + h.off_after_s + 2.0 * DT;
        let first_off = recs
            .iter()
            .find(|r| r.control.hand_torque.hands_off)
            .unwrap()
            .t;
        println!(
            "{law:?}: released at {release_s} s holding {t0:.2} Nm; hands off at {first_off:.3} s \
             (window {:.3}-{latest:.3} s)",
            release_s + h.off_after_s
        );
        assert!(first_off >= release_s + h.off_after_s, "{first_off}");
        assert!(first_off <= latest, "{first_off} after {latest}");
        assert!(recs
            .iter()
            .filter(|r| r.t >= first_off)
            .all(|r| r.control.hand_torque.hands_off));
    }
    // steering: the hand torque's zero crossings are short against 0.5 s
    // (sine_45's 6 Nm peak crosses +/-0.5 Nm in 53 ms, the weave's 2.9 Nm
    // in 0.28 s)
    for (file, run) in [("sine_45.toml", 0), ("weave_100.toml", 0)] {
        let spec = shipped(file, run);
        let recs = run_spec(&spec, &spec.control_config());
        let off: Vec<f64> = recs
            .iter()
            .filter(|r| r.control.hand_torque.hands_off)
            .map(|r| r.t)
            .collect();
        // before the driver's torque builds up (the weave starts at 0.5 s
        // from zero) the wheel is as good as let go; from the first time
        // the true torque is twice the upper threshold (the estimate's
        // error is well under 1 Nm there: the accuracy test's bound) the
        // hands are on, for good
        let on_above = sbw_control::HandTorqueTuning::default()
            .hands_off
            .on_above_nm;
        let t_on = recs
            .iter()
            .find(|r| r.hand_torque.abs() > 2.0 * on_above)
            .unwrap()
            .t;
        println!(
            "{file}: hands off for {} ticks, the last at {:?} s; the driver's torque over {} Nm from {t_on} s",
            off.len(),
            off.last(),
            2.0 * on_above
        );
        assert!(off.iter().all(|&t| t < t_on), "{file}");
    }
}

#[test]
fn the_paper_law_gives_the_same_torque_whatever_the_hand_torque_observer() {
    // The estimate and the hands-off state are outputs only under the
    // paper law: a different hand-torque tuning changes them and no torque.
    let spec = shipped("sine_45.toml", 0);
    let a = spec.control_config();
    let mut b = a;
    b.hand_torque.hand_rate_nm_sqrt_s = 20.0;
    b.hand_torque.hands_off.off_after_s = 0.05;
    b.hand_torque.hands_off.off_below_nm = 5.0;
    b.hand_torque.hands_off.on_above_nm = 6.0;
    let (ra, rb) = (run_spec(&spec, &a), run_spec(&spec, &b));
    assert!(ra
        .iter()
        .zip(&rb)
        .any(|(x, y)| x.control.hand_torque != y.control.hand_torque));
    for (x, y) in ra.iter().zip(&rb) {
        assert_eq!(
            x.control.motor_torque.to_bits(),
            y.control.motor_torque.to_bits()
        );
        assert_eq!(
            x.control.steering_voltage.to_bits(),
            y.control.steering_voltage.to_bits()
        );
    }
}

fn rack_cfg() -> ControlConfig {
    ControlConfig {
        law: sbw_control::Law::RackForce,
        ..Default::default()
    }
}

#[test]
fn the_rack_force_map_has_its_configured_on_centre_stiffness_at_every_speed() {
    // Held at 0.5 deg, axle at rest: the map's slope at centre is k_c(V)
    // (distinct values per speed point here, and midway the linear blend).
    // tanh(x) = x (1 - x^2/3 + ...), so tau_map / delta = k_c (1 - eps)
    // with eps <= (k_c delta / T_s)^2 / 3: the tolerance.
    let p = preset("passenger");
    let mut cfg = rack_cfg();
    cfg.rack_force.stiffness_nm_per_deg = [[0.0, 0.02], [30.0, 0.05], [70.0, 0.08], [120.0, 0.11]];
    let delta = 0.5f64.to_radians();
    for (kmh, kc_deg) in [
        (0.0f64, 0.02f64),
        (15.0, 0.035),
        (30.0, 0.05),
        (70.0, 0.08),
        (95.0, 0.095),
        (120.0, 0.11),
        (200.0, 0.11),
    ] {
        let mut c = Controller::new(&p, &cfg, DT).unwrap();
        let mut o = c.step(&inputs(delta, kmh, 0.0, 0.0));
        for _ in 0..200 {
            o = c.step(&inputs(delta, kmh, 0.0, 0.0));
        }
        let kc = f64::to_degrees(kc_deg);
        let x = kc * delta / cfg.rack_force.map_saturation_nm;
        let tol = x * x / 3.0 + 1e-12;
        let slope = o.rack_force.tau_map / delta;
        assert!(
            (slope / kc - 1.0).abs() <= tol,
            "{kmh} km/h: {slope} Nm/rad against {kc}"
        );
    }
}

#[test]
fn the_rack_force_damping_and_friction_resist_the_rate_by_their_size() {
    // A ramp of the wheel at w: the differentiator's rate is w exactly in
    // steady state (its period-average rate of a sampled ramp; the start
    // transient of the 15 Hz, zeta 1 filter decays as e^-94t, below 1e-30
    // after 0.8 s). So tau_damp = c(V) w and tau_friction = F_c
    // tanh(w / w_s) to roundoff, both with the sign of w (reaction sense:
    // the motor pushes against the motion).
    // No motor current: the hand-torque observer reads the hands off, so
    // the friction keeps its hands-on level here (friction_hands_off = 1;
    // its fade is rack_force.rs's
    // the_friction_feel_fades_to_its_hands_off_weight_with_the_returns_fade).
    let p = preset("passenger");
    let mut cfg = rack_cfg();
    cfg.rack_force.friction_hands_off = 1.0;
    let r = &cfg.rack_force;
    for (kmh, c_v) in [(0.0, 0.30), (40.0, 0.40), (60.0, 0.425), (120.0, 0.50)] {
        for w in [0.5, -2.0] {
            let mut c = Controller::new(&p, &cfg, DT).unwrap();
            let mut o = c.step(&inputs(0.0, kmh, 0.0, 0.0));
            for k in 1..=800 {
                let a = w * k as f64 * DT;
                o = c.step(&inputs(a, kmh, 0.0, 0.0));
            }
            let t = o.rack_force;
            assert!(
                (t.tau_damp - c_v * w).abs() <= 1e-9 * (c_v * w).abs(),
                "{kmh} {w}: {t:?}"
            );
            let f = r.friction_nm * libm::tanh(w / r.friction_rate_rad_s);
            assert!((t.tau_friction - f).abs() <= 1e-9, "{kmh} {w}: {t:?}");
            assert!(t.tau_damp * w > 0.0 && t.tau_friction * w > 0.0);
        }
    }
}

#[test]
fn active_return_acts_with_the_hands_off_at_low_speed_and_fades_with_speed_and_hands() {
    // Held at 20 deg with no motor current: the hand-torque estimate is 0,
    // hands off after off_after_s; the return's weight then rises by
    // dt / return_fade_s a tick to 1, and the return is r(V) tanh(delta /
    // delta_r): 1.5, 1.0, 0.4 Nm x tanh(20/30) at 0, 20, 40 km/h, 0 from 60.
    // With a held current of 2 A the estimate is -1.2 Nm (|.| > 1 Nm: hands
    // on) and the return stays at return_hands_on = 0.
    let p = preset("passenger");
    let cfg = rack_cfg();
    let r = cfg.rack_force;
    let delta = 20f64.to_radians();
    let shape = libm::tanh(20.0 / 30.0);
    let step = DT / r.return_fade_s;
    for (kmh, level) in [
        (0.0, 1.5),
        (20.0, 1.0),
        (40.0, 0.4),
        (60.0, 0.0),
        (100.0, 0.0),
    ] {
        for current in [0.0, 2.0] {
            let mut c = Controller::new(&p, &cfg, DT).unwrap();
            let mut w = 0.0;
            let mut off_at = None;
            for k in 0..1500 {
                let o = c.step(&inputs(delta, kmh, current, 0.0));
                let t = o.rack_force;
                assert!(
                    (t.return_weight - w).abs() <= step * (1.0 + 1e-9),
                    "tick {k}"
                );
                w = t.return_weight;
                if o.hand_torque.hands_off && off_at.is_none() {
                    off_at = Some(k);
                }
                let want = t.return_weight * level * shape;
                assert!((t.tau_return - want).abs() <= 1e-12, "{kmh}: {t:?}");
            }
            let o = *c.last();
            if current == 0.0 {
                assert!(o.hand_torque.hands_off);
                // the priming tick counts: the 500th tick (index 499)
                // completes 0.5 s below the threshold
                assert_eq!(off_at, Some(499), "0.5 s of ticks below the threshold");
                assert_eq!(o.rack_force.return_weight, 1.0);
                assert!((o.rack_force.tau_return - level * shape).abs() <= 1e-12);
            } else {
                assert!(!o.hand_torque.hands_off && off_at.is_none());
                assert_eq!(o.rack_force.tau_return, 0.0);
            }
        }
    }
}

#[test]
fn a_released_wheel_returns_within_the_issue_targets_under_the_rack_force_law() {
    // tests/scenarios/release.toml's case (90 deg at 40 km/h, let go at 2 s)
    // with the rack_force law. Issue 12's targets: overshoot past centre at
    // most 10 % of the release angle, settled (within 5 % of it, and for
    // good) within 1 s. The defaults were not tuned to this run: the
    // damping of 0.40 Nm s/rad at 40 km/h is the issue's 0.3-0.5 order
    // (docs/control.md, "Returnability", gives the damping ratio).
    let spec = shipped("release.toml", 0);
    let Profile::Release { release_s, .. } = spec.input else {
        panic!("a release")
    };
    for (law, must) in [
        (sbw_control::Law::Paper, false),
        (sbw_control::Law::RackForce, true),
    ] {
        let mut cfg = spec.control_config();
        cfg.law = law;
        let recs = run_spec(&spec, &cfg);
        let after: Vec<_> = recs.iter().filter(|r| r.t >= release_s).collect();
        let a0 = after[0].steering_angle.to_degrees();
        let overshoot = after
            .iter()
            .map(|r| -r.steering_angle.to_degrees())
            .fold(0.0, f64::max);
        let settled = after
            .iter()
            .rev()
            .find(|r| r.steering_angle.to_degrees().abs() > 0.05 * a0)
            .map_or(0.0, |r| r.t - release_s);
        println!(
            "{law:?}: released at {a0:.1} deg; overshoot {overshoot:.2} deg ({:.1} %), \
             settled within 5 % after {settled:.3} s",
            100.0 * overshoot / a0
        );
        if must {
            assert!(overshoot <= 0.10 * a0, "overshoot {overshoot} deg");
            assert!(settled <= 1.0, "settled after {settled} s");
        }
    }
}

/// The shipped release run (`release.toml`, hands off after the release)
/// under `law` through the daemon's record-to-sample converter (the
/// publisher's and the MCAP logger's): `f` sees every stepped record with
/// the converter that took note of it; returns how many.
fn release_through_converter(
    law: sbw_control::Law,
    mut f: impl FnMut(&sbw_hil::telemetry::TickRecord, &sbw_hil::telemetry::samples::Converter),
) -> usize {
    let spec = shipped("release.toml", 0);
    let p = preset(&spec.preset);
    let mut cfg = spec.control_config();
    cfg.law = law;
    let mut o = SimOptions::new(spec.speed_kmh, spec.mu, spec.period_ms * 1e-3);
    o.sensors.steering_wheel.sensors.encoder_counts = spec.encoder_counts;
    let mut sim = Simulation::new(&p, &cfg, spec.input.clone(), o).unwrap();
    let mut conv = sbw_hil::telemetry::samples::Converter::new(
        p.steering_wheel.motor_constant,
        spec.speed_kmh,
        law,
    );
    let mut stepped = 0;
    sim.run_with(spec.ticks(), |_, r| {
        conv.note(r);
        if r.stepped {
            stepped += 1;
            f(r, &conv);
        }
    })
    .unwrap();
    stepped
}

#[test]
fn the_torque_and_status_streams_carry_the_hand_torque_and_the_hands_off_flag() {
    // Every torque sample's `hand_torque` is its record's estimate, to the
    // bit, and the HANDS_OFF bits of both streams follow the record's
    // hands-off state (which the release turns on).
    let mut off = 0;
    let stepped = release_through_converter(sbw_control::Law::Paper, |r, conv| {
        let t = conv.torque(r, 0);
        let s = conv.status(r, &Default::default(), 0, 0, (0, 0));
        let h = r.outputs.hand_torque;
        assert_eq!(t.hand_torque.to_bits(), h.torque.to_bits());
        assert_eq!(t.flags & sbw_msg::torque_flags::HANDS_OFF != 0, h.hands_off);
        assert_eq!(s.flags & sbw_msg::status_flags::HANDS_OFF != 0, h.hands_off);
        off += usize::from(h.hands_off);
    });
    assert!(stepped > 5000 && off > 1000, "{stepped} {off}");
}

#[test]
fn the_torque_stream_carries_the_demand_and_terms_of_the_law_in_force() {
    // Under `reference_model` every stepped sample has REFERENCE_MODEL_LAW
    // set and `tau_demand` is that law's total, to the bit.
    // Under `rack_force` every stepped sample has RACK_FORCE_LAW set,
    // `tau_demand` is the law's total and the rack_force fields its terms,
    // to the bit (the release run: hands off, so the active return acts
    // too); under `paper` the flag is clear, `tau_demand` is eq. (24)'s
    // `tau_total` and the rack_force fields are 0.
    use sbw_control::Law;
    use sbw_msg::torque_flags::{RACK_FORCE_LAW, REFERENCE_MODEL_LAW};
    for law in [Law::Paper, Law::RackForce, Law::ReferenceModel] {
        let (mut rack_on, mut return_on, mut column_on) = (0, 0, 0);
        let stepped = release_through_converter(law, |r, conv| {
            let t = conv.torque(r, 0);
            let m = &r.outputs.reference_model;
            if law == Law::ReferenceModel {
                assert_ne!(t.flags & REFERENCE_MODEL_LAW, 0);
                assert_eq!(t.flags & RACK_FORCE_LAW, 0);
                assert_eq!(t.tau_demand.to_bits(), m.tau_total.to_bits());
                column_on += usize::from(m.tau_total != 0.0 && m.column_angle != 0.0);
                return;
            }
            assert_eq!(t.flags & REFERENCE_MODEL_LAW, 0);
            assert_eq!(*m, Default::default(), "zero under {law:?}");
            let (k, paper) = (&r.outputs.rack_force, &r.outputs.terms);
            let fields = [
                t.tau_rack,
                t.tau_rack_map,
                t.tau_rack_damp,
                t.tau_friction,
                t.tau_return,
            ];
            if law == Law::RackForce {
                assert_ne!(t.flags & RACK_FORCE_LAW, 0);
                assert_eq!(t.tau_demand.to_bits(), k.tau_total.to_bits());
                let want = [
                    k.tau_rack,
                    k.tau_map,
                    k.tau_damp,
                    k.tau_friction,
                    k.tau_return,
                ];
                for (got, want) in fields.iter().zip(want) {
                    assert_eq!(got.to_bits(), want.to_bits());
                }
                rack_on += usize::from(t.tau_rack != 0.0);
                return_on += usize::from(t.tau_return != 0.0);
            } else {
                assert_eq!(t.flags & RACK_FORCE_LAW, 0);
                assert_eq!(t.tau_demand.to_bits(), paper.tau_total.to_bits());
                assert!(fields.iter().all(|f| *f == 0.0), "{fields:?}");
            }
        });
        assert!(stepped > 5000, "{stepped}");
        if law == Law::RackForce {
            assert!(rack_on > 5000 && return_on > 100, "{rack_on} {return_on}");
        }
        if law == Law::ReferenceModel {
            assert!(column_on > 5000, "{column_on}");
        }
    }
}

#[test]
fn a_daemon_configuration_selects_the_law_and_names_a_bad_key() {
    // `[control] law` and the new sections as a daemon file gives them
    let cfg = sbw_tests::config_with(
        "[control]\nlaw = \"rack_force\"\n[control.rack_force]\nfriction_nm = 0.1\n\
         [control.hand_torque.hands_off]\noff_after_s = 1.0\n",
    );
    assert_eq!(cfg.control.law, sbw_control::Law::RackForce);
    assert_eq!(cfg.control.rack_force.friction_nm, 0.1);
    assert_eq!(cfg.control.hand_torque.hands_off.off_after_s, 1.0);
    assert_eq!(
        sbw_tests::config_with("").control.law,
        sbw_control::Law::Paper,
        "the default"
    );
    let text = |extra: &str| format!("{}\n{extra}\n", sbw_hil::config::DEFAULT_CONFIG);
    let here = std::path::Path::new(".");
    for (extra, key) in [
        (
            "[control.rack_force]\nfriction_rate_rad_s = 0.0\n",
            "control.rack_force.friction_rate_rad_s",
        ),
        (
            "[control.hand_torque.hands_off]\non_above_nm = 0.2\n",
            "control.hand_torque.hands_off.on_above_nm",
        ),
        (
            "[control.rack_force]\ngain = [[0.0, 0.3], [40.0, 3.0], [80.0, 0.3], [120.0, 0.3]]\n",
            "control.rack_force.gain[].value",
        ),
    ] {
        let e = sbw_hil::config::DaemonConfig::parse(&text(extra), "t.toml", here).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(key), "{extra}: {msg}");
    }
    assert!(sbw_hil::config::DaemonConfig::parse(
        &text("[control]\nlaw = \"eps\"\n"),
        "t.toml",
        here
    )
    .is_err());
}

#[test]
fn a_rack_force_run_replays_bit_for_bit_from_its_tick_records() {
    // The replay invariant with the new state (the hand-torque observer,
    // the rack_force filter and return weight): every stepped record's
    // `before` and `inputs` give its `outputs` to the bit, on the release
    // (hands off, the return fading in) at 20 km/h.
    let (n, returned) = replay_release(&rack_cfg(), "rack-force-release", |o| {
        o.rack_force.tau_return.abs() > 0.1
    });
    assert!(n > 5000 && returned, "{n} {returned}");
}

#[test]
fn a_reference_model_run_replays_bit_for_bit_from_its_tick_records() {
    // The same with the reference_model law's state (its filter and the
    // rendered column, friction included, on passenger-feel)
    let cfg = ControlConfig {
        law: sbw_control::Law::ReferenceModel,
        ..Default::default()
    };
    let (n, turned) = replay_release(&cfg, "passenger-feel", |o| {
        o.reference_model.column_angle.abs() > 0.1
    });
    assert!(n > 5000 && turned, "{n} {turned}");
}

/// The release at 20 km/h under `cfg` (on `passenger-feel` when
/// `which` says so, else the fixture's preset): replays every stepped
/// record from its `before` and `inputs` and checks the outputs to the
/// bit; returns the records replayed and whether `seen` held on one.
fn replay_release(
    cfg: &ControlConfig,
    which: &str,
    seen: impl Fn(&sbw_control::Outputs) -> bool,
) -> (usize, bool) {
    let spec = shipped("release.toml", 0);
    let p = if which == "passenger-feel" {
        preset("passenger-feel")
    } else {
        preset(&spec.preset)
    };
    let mut o = SimOptions::new(20.0, spec.mu, spec.period_ms * 1e-3);
    o.sensors.steering_wheel.sensors.encoder_counts = spec.encoder_counts;
    let mut sim = Simulation::new(&p, cfg, spec.input.clone(), o).unwrap();
    let design = *sim.engine().controller().design();
    let mut recs = Vec::new();
    sim.run_with(spec.ticks(), |_, r| recs.push(*r)).unwrap();
    let mut n = 0;
    let mut returned = false;
    for r in recs.iter().filter(|r| r.stepped) {
        let out = Controller::from_parts(design, r.before).step(&r.inputs);
        assert_eq!(
            format!("{out:?}"),
            format!("{:?}", r.outputs),
            "tick {}",
            r.tick
        );
        returned |= seen(&r.outputs);
        n += 1;
    }
    (n, returned)
}

/// Wheel sync's road-torque dead band, not given, is the preset's rack
/// sliding friction at the kingpins (coulomb, N, times the steering arm,
/// m): 150 N x 0.12 m on passenger-feel, 0 on the frictionless passenger;
/// a given value is kept; the feed-forward is on by default.
#[test]
fn the_road_torque_dead_band_defaults_to_the_presets_rack_friction() {
    let cfg = ControlConfig::default();
    assert!(cfg.wheel_sync.road_torque_feedforward);
    for name in ["passenger-feel", "passenger"] {
        let p = preset(name);
        let want = p.friction.rack.coulomb * p.front_axle.steering_arm;
        let d = sbw_control::Design::new(&p, &cfg, DT).unwrap();
        assert_eq!(d.wheel_sync_design().road_torque_deadband, want, "{name}");
    }
    assert_eq!(
        preset("passenger-feel").friction.rack.coulomb
            * preset("passenger-feel").front_axle.steering_arm,
        150.0 * 0.12
    );
    assert_eq!(preset("passenger").friction.rack.coulomb, 0.0);
    let mut given = cfg;
    given.wheel_sync.road_torque_deadband_nm = Some(5.0);
    let d = sbw_control::Design::new(&preset("passenger-feel"), &given, DT).unwrap();
    assert_eq!(d.wheel_sync_design().road_torque_deadband, 5.0);
    // a resolved band beyond the allowed range is refused like a given one
    let mut heavy = preset("passenger-feel");
    heavy.friction.rack.coulomb = 2000.0;
    heavy.friction.rack.stiction = 2500.0;
    let e = sbw_control::Design::new(&heavy, &cfg, DT)
        .unwrap_err()
        .to_string();
    for n in ["wheel_sync.road_torque_deadband_nm", "240", "[0, 200]"] {
        assert!(e.contains(n), "`{n}` missing in: {e}");
    }
}

#[test]
fn the_reference_model_law_does_not_step_the_torque_by_an_encoder_count() {
    // The rendered torsion bar is stiff: driven by the raw encoder sample,
    // each count of the 2000-count wheel encoder (the fixtures') stepped
    // its torque by k_tb 2 pi / 2000 (0.36 Nm on passenger-feel, the
    // largest tick-to-tick change of the weave's motor torque then). Driven
    // by the hand-torque observer's angle and rate, no tick of the weave's
    // steady cycles changes the motor torque by half a count's torque. Half
    // a count separates the two: a law stepping on counts steps by a whole
    // count's torque, where the weave's own torque (about 3 Nm at 0.2 Hz)
    // changes by under 0.005 Nm a tick.
    let spec = shipped("feel_weave.toml", 4);
    assert_eq!(spec.name, "refmodel_weave");
    assert_eq!(spec.encoder_counts, 2000);
    let cfg = spec.control_config();
    assert_eq!(cfg.law, sbw_control::Law::ReferenceModel);
    let p = preset(&spec.preset);
    let count = p.eps.torsion_bar_stiffness * 2.0 * core::f64::consts::PI / 2000.0;
    let recs = run_spec(&spec, &cfg);
    let steady: Vec<f64> = recs
        .iter()
        .filter(|r| r.t > 5.5)
        .map(|r| r.control.motor_torque)
        .collect();
    let steps: Vec<f64> = steady.windows(2).map(|w| w[1] - w[0]).collect();
    let worst = steps.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    let rms = (steps.iter().map(|d| d * d).sum::<f64>() / steps.len() as f64).sqrt();
    println!("largest step {worst:.4} Nm, RMS step {rms:.4} Nm, a count's torque {count:.4} Nm");
    assert!(worst < 0.5 * count, "{worst} Nm against {count} Nm a count");
}

#[test]
fn a_design_swap_steps_as_a_controller_built_from_the_new_design_and_the_state() {
    // The controller keeps the front-axle observer's `Ad x` between steps
    // (one 7x7 product fewer a tick). A design whose observer model differs
    // (a stiffer pinion) swapped in must step from its own `Ad`: after the
    // swap the controller gives, to the bit, what a controller built from
    // the new design and the same state gives (a replay's
    // `from_parts`), tick after tick. Also across a gap (sub-steps) and a
    // stale sample (prediction only).
    let p = preset("passenger");
    let cfg = ControlConfig::default();
    let mut c = Controller::new(&p, &cfg, DT).unwrap();
    let load = |k: usize| {
        let mut i = inputs(0.8 + 1e-3 * k as f64, 80.0, 0.0, 15.0 + 0.01 * k as f64);
        i.front_axle.motor_angle = 0.8 * 15.0 + 1e-3 * (k % 7) as f64;
        i
    };
    for k in 0..3000 {
        c.step(&load(k));
    }
    let mut stiff = p;
    stiff.front_axle.pinion_stiffness *= 1.5;
    let new = sbw_control::Design::new(&stiff, &cfg, DT).unwrap();
    assert_ne!(
        new.observer_design().ad,
        c.design().observer_design().ad,
        "the observer's model differs"
    );
    c.swap_design(new).unwrap();
    let mut fresh = Controller::from_parts(new, *c.state());
    for k in 3000..3200 {
        let mut i = load(k);
        if k % 50 == 7 {
            i.elapsed_ticks = 3;
        }
        if k % 50 == 20 {
            i.front_axle.status = AxleStatus::Stale;
        }
        let a = c.step(&i);
        let b = fresh.step(&i);
        assert_eq!(format!("{a:?}"), format!("{b:?}"), "tick {k}");
    }
}
