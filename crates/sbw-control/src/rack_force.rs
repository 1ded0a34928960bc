//! The `rack_force` feedback law, beyond the paper: the feel built from
//! the front-axle observer's road-torque (rack-force) estimate instead of
//! the paper's 5 Hz filtered motor currents, plus a linear-on-centre map,
//! steering-wheel damping, friction feel and active return, each a named
//! term ([`RackForceTerms`]). The controller sends its total through the
//! same envelope and end stop as the paper law (`controller.rs`).
//!
//! It owns the law's parameters, their validation, the design (filter
//! coefficients) and one step; it never allocates, never panics, does no
//! I/O and never reads a clock.
//!
//! All torques are in the *reaction* sense of `feedback.rs`: positive
//! resists a positive steer; the motor torque is the negative. With `V` the
//! speed (km/h), `delta` the steering-wheel angle and `w` its filtered rate:
//!
//! ```text
//! tau_rack   = g(V) LP(-tau_d) / N               rack force at the wheel (N: steering ratio)
//! tau_map    = T_s tanh(k_c(V) delta / T_s)      linear on centre, slope k_c(V), saturating at T_s
//! tau_damp   = c(V) w
//! tau_fric   = (1 - h_o (1 - f_o)) F_c tanh(w / w_s)   smooth Coulomb; h_o fades 0 <-> 1 with the hands
//! tau_return = h r(V) tanh(delta / delta_r)      active return; h fades 0 <-> 1 with the hands
//! tau_total  = tau_rack + tau_map + tau_damp + tau_fric + tau_return
//! ```
//!
//! `LP` is a second-order Butterworth low-pass at `filter_hz` (20-30 Hz)
//! on the observer's `tau_d` (the road torque about the kingpins). `g`, `k_c`,
//! `c` and `r` are speed tables (linear between points, held beyond). `h`
//! moves towards 1 while the hands are off (hand-torque observer,
//! [`crate::hand_torque`]) and towards `return_hands_on` while on, by at
//! most `dt / return_fade_s` per tick, so the return fades in and out
//! without a step. `h_o` moves the same way between 0 (hands on) and 1
//! (off): the friction feel fades to `f_o` (`friction_hands_off`, 0 by
//! default) of its level while the hands are off.

use crate::filter::{LowPass2Coeffs, LowPass2State};
use sbw_model::ParamError;

/// A speed table: `[speed km/h, value]` points, speeds ascending; linear
/// between, held beyond the ends.
pub type SpeedTable = [[f64; 2]; 4];

/// The value of `t` at `v_kmh` (a non-finite speed reads the first point).
pub fn lookup(t: &SpeedTable, v_kmh: f64) -> f64 {
    let v = if v_kmh.is_finite() { v_kmh } else { t[0][0] };
    if v <= t[0][0] {
        return t[0][1];
    }
    for i in 0..t.len() - 1 {
        let (a, b) = (t[i], t[i + 1]);
        if v < b[0] {
            let span = b[0] - a[0];
            let w = if span > 0.0 { (v - a[0]) / span } else { 1.0 };
            return a[1] + w * (b[1] - a[1]);
        }
    }
    t[t.len() - 1][1]
}

fn check_table(
    speed_field: &'static str,
    value_field: &'static str,
    t: &SpeedTable,
    lo: f64,
    hi: f64,
) -> Result<(), ParamError> {
    let mut prev = 0.0;
    for p in t {
        // ascending speeds within the daemon's speed range
        ParamError::range(speed_field, p[0], prev, 300.0)?;
        prev = p[0];
        ParamError::range(value_field, p[1], lo, hi)?;
    }
    Ok(())
}

/// The `rack_force` law's parameters (`[control.rack_force]`).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct RackForceParams {
    /// Low-pass cut-off on the road-torque estimate, Hz.
    pub filter_hz: f64,
    /// Gain on the rack force referred to the wheel, by speed.
    pub gain: SpeedTable,
    /// On-centre stiffness of the map, Nm/deg, by speed.
    pub stiffness_nm_per_deg: SpeedTable,
    /// Saturation of the map, Nm.
    pub map_saturation_nm: f64,
    /// Steering-wheel damping, Nm s/rad, by speed.
    pub damping_nm_s_per_rad: SpeedTable,
    /// Friction level, Nm.
    pub friction_nm: f64,
    /// Rate at which the friction reaches `tanh(1)` (76 %) of its level,
    /// rad/s.
    pub friction_rate_rad_s: f64,
    /// Active-return torque level, Nm, by speed.
    pub return_nm: SpeedTable,
    /// Angle at which the return reaches `tanh(1)` of its level, deg.
    pub return_angle_deg: f64,
    /// The return's weight while the hands are on (0: none).
    pub return_hands_on: f64,
    /// Time for the return's weight to go from 0 to 1, s.
    pub return_fade_s: f64,
    /// The friction feel's weight while the hands are off (1: as hands
    /// on; 0: none), reached with the return's fade. Default 0: the
    /// friction is rendered for the driver's hands, and held a released
    /// wheel off centre (docs/control.md, "Returnability").
    pub friction_hands_off: f64,
}

impl Default for RackForceParams {
    /// - `filter_hz` 25: the issue's 20-30 Hz: above the 1-3 Hz of steering
    ///   and yaw dynamics (a DC group delay of sqrt(2) / w_c = 9 ms against the 5 Hz
    ///   filter's 45 ms), below the observer's own noise.
    /// - `gain` 0.25 at 0, 0.27 at 40, 0.27 at 80, 0.33 at 120 km/h: the
    ///   paper law's steady state is `k/(1+k)` times the pinion torque (its
    ///   `tau_fm`, which with the `passenger` preset's `r_L / r_p` = 15 = N
    ///   is `tau_d / N`); the `k_feel` that matches the EPS reference, 0.375
    ///   at 80 and 0.5 at 120 km/h (issue 12), gives 0.27 and 0.33; below 80
    ///   km/h held near 0.27 and lighter at parking speed (an EPS's larger
    ///   assist there).
    /// - `stiffness_nm_per_deg` 0.03-0.06: the EPS reference's on-centre
    ///   0.17 Nm/deg at 80 km/h less what the rack force gives there (its
    ///   aligning stiffness `C_f (t_p + t_m)` = 4400 Nm/rad at the kingpins
    ///   is 0.1 Nm/deg at the wheel with `g` = 0.3 and N = 15), rising with
    ///   speed for straight-ahead stability.
    /// - `map_saturation_nm` 1.5: the map shapes the centre only; the load
    ///   in a curve is the rack force's.
    /// - `damping_nm_s_per_rad` 0.30, 0.40, 0.45, 0.50: the issue's 0.3-0.5
    ///   order; 0.40 at 40 km/h damps the released wheel (see
    ///   docs/control.md, "Returnability": damping ratio and the measured
    ///   overshoot).
    /// - `friction_nm` 0.2 and `friction_rate_rad_s` 0.2: the 0.2-0.5 Nm of
    ///   a column's friction, at its lower end (friction of the steering
    ///   wheel's own bearings and motor come on top in a real wheel); 0.2
    ///   rad/s (11 deg/s) is above the encoder's rate noise, so the term
    ///   does not chatter at rest.
    /// - `return_nm` 1.5 at 0, 1.0 at 20, 0.4 at 40, 0 from 60 km/h, with
    ///   `return_angle_deg` 30: at parking speed no aligning torque returns
    ///   the wheel; from 60 km/h the tyre does.
    /// - `return_hands_on` 0: the driver is not pushed while holding.
    /// - `return_fade_s` 0.3: well above the envelope's slew time for 1.5
    ///   Nm, and short against a release's return.
    /// - `friction_hands_off` 0: the friction feel is for the driver's
    ///   hands; with them off it only holds the wheel off centre (on
    ///   `passenger-feel` the calibrated law's released wheel settled in
    ///   1.096 s with it held, 0.866 s with it faded: docs/control.md,
    ///   "Returnability"). The wheel's own friction stays.
    fn default() -> Self {
        RackForceParams {
            filter_hz: 25.0,
            gain: [[0.0, 0.25], [40.0, 0.27], [80.0, 0.27], [120.0, 0.33]],
            stiffness_nm_per_deg: [[0.0, 0.03], [40.0, 0.04], [80.0, 0.05], [120.0, 0.06]],
            map_saturation_nm: 1.5,
            damping_nm_s_per_rad: [[0.0, 0.30], [40.0, 0.40], [80.0, 0.45], [120.0, 0.50]],
            friction_nm: 0.2,
            friction_rate_rad_s: 0.2,
            return_nm: [[0.0, 1.5], [20.0, 1.0], [40.0, 0.4], [60.0, 0.0]],
            return_angle_deg: 30.0,
            return_hands_on: 0.0,
            return_fade_s: 0.3,
            friction_hands_off: 0.0,
        }
    }
}

impl RackForceParams {
    /// Checks every field, naming it as `rack_force.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        // 1 Hz is slower than steering; 200 Hz passes the observer's noise
        // (the issue's band is 20-30 Hz)
        ParamError::range("rack_force.filter_hz", self.filter_hz, 1.0, 200.0)?;
        // 0: no road feel; 2: twice the unassisted rack torque, beyond any
        // column
        check_table(
            "rack_force.gain[].speed",
            "rack_force.gain[].value",
            &self.gain,
            0.0,
            2.0,
        )?;
        // 1 Nm/deg on centre is 6 times an EPS's 0.17
        check_table(
            "rack_force.stiffness_nm_per_deg[].speed",
            "rack_force.stiffness_nm_per_deg[].value",
            &self.stiffness_nm_per_deg,
            0.0,
            1.0,
        )?;
        // at least 0.01 Nm (the tanh's scale); at most the hand wheel's
        // 15 Nm envelope
        ParamError::range(
            "rack_force.map_saturation_nm",
            self.map_saturation_nm,
            0.01,
            15.0,
        )?;
        // 5 Nm s/rad is 10 times the issue's 0.5: a wheel in honey
        check_table(
            "rack_force.damping_nm_s_per_rad[].speed",
            "rack_force.damping_nm_s_per_rad[].value",
            &self.damping_nm_s_per_rad,
            0.0,
            5.0,
        )?;
        // 5 Nm of friction is a seized column
        ParamError::range("rack_force.friction_nm", self.friction_nm, 0.0, 5.0)?;
        ParamError::range(
            "rack_force.friction_hands_off",
            self.friction_hands_off,
            0.0,
            1.0,
        )?;
        // 1 mrad/s is below any encoder's rate resolution; 10 rad/s is no
        // longer friction but damping
        ParamError::range(
            "rack_force.friction_rate_rad_s",
            self.friction_rate_rad_s,
            1e-3,
            10.0,
        )?;
        // 5 Nm of return pushes a driver's hands
        check_table(
            "rack_force.return_nm[].speed",
            "rack_force.return_nm[].value",
            &self.return_nm,
            0.0,
            5.0,
        )?;
        // 1 deg (the tanh's scale) to a full turn
        ParamError::range(
            "rack_force.return_angle_deg",
            self.return_angle_deg,
            1.0,
            360.0,
        )?;
        ParamError::range("rack_force.return_hands_on", self.return_hands_on, 0.0, 1.0)?;
        // a fade of at least 10 ms, at most 10 s
        ParamError::range("rack_force.return_fade_s", self.return_fade_s, 0.01, 10.0)?;
        Ok(())
    }

    /// The map's torque at `delta` (rad) and `v_kmh`, Nm: `T_s tanh(k_c
    /// delta / T_s)`, slope `k_c(V)` (Nm/rad) at centre.
    pub fn map_torque(&self, v_kmh: f64, delta: f64) -> f64 {
        let kc = lookup(&self.stiffness_nm_per_deg, v_kmh) * (180.0 / core::f64::consts::PI);
        let ts = self.map_saturation_nm;
        ts * libm::tanh(kc * delta / ts)
    }
}

/// Every term of the `rack_force` law at one tick, reaction sense (Nm).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct RackForceTerms {
    /// Rack force referred to the wheel, times the gain.
    pub tau_rack: f64,
    /// The linear-on-centre map.
    pub tau_map: f64,
    /// Steering-wheel damping.
    pub tau_damp: f64,
    /// Friction feel.
    pub tau_friction: f64,
    /// Active return.
    pub tau_return: f64,
    /// The return's weight `h` in force.
    pub return_weight: f64,
    /// The filtered road torque at the kingpins, Nm (observer sign).
    pub road_torque: f64,
    /// Their sum, before the envelope.
    pub tau_total: f64,
}

/// The law's design: parameters, the steering ratio, the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RackForceDesign {
    p: RackForceParams,
    ratio: f64,
    lp: LowPass2Coeffs,
    fade_step: f64,
}

impl RackForceDesign {
    /// Designs the law for steering ratio `ratio` at period `dt`.
    pub fn new(p: RackForceParams, ratio: f64, dt: f64) -> Result<Self, ParamError> {
        p.validate()?;
        ParamError::range("steering_ratio", ratio, 1.0, 100.0)?;
        Ok(RackForceDesign {
            p,
            ratio,
            lp: LowPass2Coeffs::new(p.filter_hz, dt, "rack_force.filter_hz")?,
            fade_step: dt / p.return_fade_s,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &RackForceParams {
        &self.p
    }
}

/// The law's state: the road-torque filter and the return's weight.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct RackForceState {
    lp: LowPass2State,
    weight: f64,
    /// 0 with the hands on, 1 off, faded as the return's weight.
    #[cfg_attr(feature = "serde", serde(default))]
    hands: f64,
}

impl RackForceState {
    /// Restarts the filter (primes on its next sample) and the weight.
    pub fn reset(&mut self) {
        self.lp.unprime();
        self.weight = 0.0;
        self.hands = 0.0;
    }

    /// One tick: `road_torque` the observer's `tau_d` (Nm), `angle` and
    /// `rate` of the steering wheel (rad, rad/s), `v_kmh`, `hands_off` and
    /// the ticks `n` since the last step (the return's fade). Finite for
    /// finite inputs.
    #[allow(clippy::too_many_arguments)] // the law's inputs, each a signal
    pub fn step(
        &mut self,
        d: &RackForceDesign,
        road_torque: f64,
        angle: f64,
        rate: f64,
        v_kmh: f64,
        hands_off: bool,
        n: u32,
    ) -> RackForceTerms {
        let p = &d.p;
        let tau_d = self.lp.step(&d.lp, road_torque);
        let tau_rack = -lookup(&p.gain, v_kmh) * tau_d / d.ratio;
        let tau_map = p.map_torque(v_kmh, angle);
        let tau_damp = lookup(&p.damping_nm_s_per_rad, v_kmh) * rate;
        let target = if hands_off { 1.0 } else { p.return_hands_on };
        let step = d.fade_step * f64::from(n.max(1));
        self.weight += (target - self.weight).clamp(-step, step);
        let hands = if hands_off { 1.0 } else { 0.0 };
        self.hands += (hands - self.hands).clamp(-step, step);
        let friction_weight = 1.0 - self.hands * (1.0 - p.friction_hands_off);
        let tau_friction =
            friction_weight * p.friction_nm * libm::tanh(rate / p.friction_rate_rad_s);
        let delta_r = p.return_angle_deg.to_radians();
        let tau_return = self.weight * lookup(&p.return_nm, v_kmh) * libm::tanh(angle / delta_r);
        RackForceTerms {
            tau_rack,
            tau_map,
            tau_damp,
            tau_friction,
            tau_return,
            return_weight: self.weight,
            road_torque: tau_d,
            tau_total: tau_rack + tau_map + tau_damp + tau_friction + tau_return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lookup_interpolates_and_holds() {
        let t: SpeedTable = [[0.0, 1.0], [40.0, 2.0], [80.0, 2.0], [120.0, 4.0]];
        for (v, want) in [
            (-5.0, 1.0),
            (0.0, 1.0),
            (20.0, 1.5),
            (40.0, 2.0),
            (60.0, 2.0),
            (100.0, 3.0),
            (120.0, 4.0),
            (300.0, 4.0),
            (f64::NAN, 1.0),
        ] {
            assert_eq!(lookup(&t, v), want, "{v}");
        }
    }

    #[test]
    fn the_friction_feel_fades_to_its_hands_off_weight_with_the_returns_fade() {
        // a rate of 10 w_s: the smooth Coulomb term is F_c tanh(10)
        let p = RackForceParams::default();
        assert_eq!(p.friction_hands_off, 0.0);
        for f_o in [0.0, 0.5, 1.0] {
            let p = RackForceParams {
                friction_hands_off: f_o,
                ..p
            };
            let d = RackForceDesign::new(p, 15.0, 1e-3).unwrap();
            let full = p.friction_nm * libm::tanh(10.0);
            let rate = 10.0 * p.friction_rate_rad_s;
            let mut s = RackForceState::default();
            // hands on: the full term, bit for bit
            for _ in 0..10 {
                let t = s.step(&d, 0.0, 0.0, rate, 80.0, false, 1);
                assert_eq!(t.tau_friction, full);
            }
            // hands off: after one tick it has moved by dt / fade_s of the
            // way, after the fade it holds f_o of the level
            let t = s.step(&d, 0.0, 0.0, rate, 80.0, true, 1);
            let one = 1.0 - (1e-3 / p.return_fade_s) * (1.0 - f_o);
            assert!((t.tau_friction - one * full).abs() <= 1e-15, "{f_o}");
            let ticks = (p.return_fade_s / 1e-3) as usize + 1;
            let mut t = t;
            for _ in 0..ticks {
                t = s.step(&d, 0.0, 0.0, rate, 80.0, true, 1);
            }
            assert!(
                (t.tau_friction - f_o * full).abs() <= 1e-15,
                "{f_o}: {}",
                t.tau_friction
            );
            // and back with the hands on, then reset restarts it
            for _ in 0..ticks {
                t = s.step(&d, 0.0, 0.0, rate, 80.0, false, 1);
            }
            assert_eq!(t.tau_friction, full);
            s.step(&d, 0.0, 0.0, rate, 80.0, true, 1);
            s.reset();
            assert_eq!(
                s.step(&d, 0.0, 0.0, rate, 80.0, false, 1).tau_friction,
                full
            );
        }
        let bad = RackForceParams {
            friction_hands_off: 1.5,
            ..p
        };
        assert_eq!(
            bad.validate().map_err(|e| e.field).err(),
            Some("rack_force.friction_hands_off")
        );
    }

    #[test]
    fn bad_parameters_are_named() {
        let field = |p: RackForceParams| p.validate().map_err(|e| e.field).err();
        let d = RackForceParams::default();
        assert_eq!(field(d), None);
        let mut p = d;
        p.gain[2][0] = 10.0; // speeds not ascending
        assert_eq!(field(p), Some("rack_force.gain[].speed"));
        let mut p = d;
        p.damping_nm_s_per_rad[1][1] = -0.1;
        assert_eq!(field(p), Some("rack_force.damping_nm_s_per_rad[].value"));
        let mut p = d;
        p.friction_rate_rad_s = 0.0;
        assert_eq!(field(p), Some("rack_force.friction_rate_rad_s"));
        let mut p = d;
        p.filter_hz = f64::NAN;
        assert_eq!(field(p), Some("rack_force.filter_hz"));
        let mut p = d;
        p.return_hands_on = 1.5;
        assert_eq!(field(p), Some("rack_force.return_hands_on"));
    }
}
