//! The output safety envelope, applied last to the steering-wheel motor
//! torque: saturation, a speed-dependent maximum, a slew-rate limit per
//! tick, and a ramp to zero on request or on a fault.
//!
//! The output is always within `max_torque` and never moves by more than
//! the slew step in a tick (after a retune that lowers `max_torque`, the
//! output comes down to it at the slew rate). A demand is clipped to the speed-dependent
//! limit; a hold torque (the virtual end stop) adds to it with authority up
//! to `max_torque`. The speed-dependent limit is itself slewed: when
//! the speed reading drops (a real car does not, a sensor can), the limit in
//! force follows at the slew rate, so bound and rate limit never conflict. A non-finite demand
//! never reaches the output: the envelope ramps the last safe output
//! towards zero and raises [`Faults::NON_FINITE`].

use sbw_model::ParamError;

/// Fault and status flags (a small bitset, `Copy`, no allocation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Faults(pub u16);

impl Faults {
    /// No fault.
    pub const NONE: Faults = Faults(0);
    /// A non-finite input or intermediate value was seen.
    pub const NON_FINITE: Faults = Faults(1 << 0);
    /// An input was outside its physical range (speed, angle, current).
    pub const OUT_OF_RANGE: Faults = Faults(1 << 1);
    /// A ramp to zero was requested.
    pub const RAMP_REQUESTED: Faults = Faults(1 << 2);

    /// Whether any flag in `other` is set.
    #[inline]
    pub fn contains(self, other: Faults) -> bool {
        self.0 & other.0 != 0
    }

    /// Whether no flag is set.
    #[inline]
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// Sets the flags of `other`.
    #[inline]
    pub fn insert(&mut self, other: Faults) {
        self.0 |= other.0;
    }
}

/// The most torque a configuration may ask of the hand-wheel actuator, Nm:
/// a steering wheel is held by a hand, and no setting may command more
/// (docs/daemon.md, "Limits").
pub const HAND_WHEEL_MAX_TORQUE: f64 = 20.0;

/// The fastest slew a configuration may set, Nm/s: 1 Nm per 1 ms tick, the
/// full [`HAND_WHEEL_MAX_TORQUE`] in no less than 20 ms.
pub const HAND_WHEEL_MAX_SLEW: f64 = 1000.0;

/// The slowest stop a configuration may set, s ([`EnvelopeParams::ramp_time`]).
pub const MAX_RAMP_TIME: f64 = 10.0;

/// Envelope parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields, default)
)]
pub struct EnvelopeParams {
    /// Absolute torque limit, Nm.
    pub max_torque: f64,
    /// Speed-dependent limit: `[speed km/h, limit Nm]` points, ascending
    /// speed, linearly interpolated and held beyond the ends.
    pub speed_limit: [[f64; 2]; 3],
    /// Slew-rate limit, Nm/s.
    pub slew_rate: f64,
    /// Time to ramp from `max_torque` to zero on a stop or fault, s.
    pub ramp_time: f64,
}

impl Default for EnvelopeParams {
    fn default() -> Self {
        EnvelopeParams {
            max_torque: 15.0,
            speed_limit: [[0.0, 8.0], [60.0, 12.0], [120.0, 15.0]],
            slew_rate: 500.0,
            ramp_time: 0.2,
        }
    }
}

impl EnvelopeParams {
    /// Checks every field, naming it as `envelope.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        ParamError::range(
            "envelope.max_torque",
            self.max_torque,
            0.0,
            HAND_WHEEL_MAX_TORQUE,
        )?;
        // slow enough to be resisted, fast enough that a stop from
        // max_torque fits in MAX_RAMP_TIME
        ParamError::range(
            "envelope.slew_rate",
            self.slew_rate,
            (self.max_torque / MAX_RAMP_TIME).max(1e-3),
            HAND_WHEEL_MAX_SLEW,
        )?;
        // the ramp may not be faster than the slew limit allows
        ParamError::range(
            "envelope.ramp_time",
            self.ramp_time,
            (self.max_torque / self.slew_rate).max(1e-3),
            MAX_RAMP_TIME,
        )?;
        let mut prev = f64::NEG_INFINITY;
        for p in &self.speed_limit {
            ParamError::range("envelope.speed_limit[].speed", p[0], prev.max(0.0), 400.0)?;
            ParamError::range("envelope.speed_limit[].torque", p[1], 0.0, self.max_torque)?;
            prev = p[0];
        }
        Ok(())
    }

    /// The torque limit at `v_kmh`, Nm.
    pub fn limit_at(&self, v_kmh: f64) -> f64 {
        let t = &self.speed_limit;
        let v = if v_kmh.is_finite() { v_kmh } else { 0.0 };
        let lim = if v <= t[0][0] {
            t[0][1]
        } else if v >= t[2][0] {
            t[2][1]
        } else {
            let i = if v < t[1][0] { 0 } else { 1 };
            let span = t[i + 1][0] - t[i][0];
            let w = if span > 0.0 {
                (v - t[i][0]) / span
            } else {
                1.0
            };
            t[i][1] + w * (t[i + 1][1] - t[i][1])
        };
        lim.min(self.max_torque)
    }
}

/// What the envelope did this tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct EnvelopeReport {
    /// The demand was clipped by a torque limit.
    pub saturated: bool,
    /// The change was clipped by the slew limit.
    pub slew_limited: bool,
    /// The output is ramping to zero.
    pub ramping: bool,
}

/// The envelope's dynamic state: its last output and the limit in force.
/// Stepped with an [`Envelope`] (its parameters); a controller's state
/// holds this, its design the [`Envelope`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct EnvelopeState {
    out: f64,
    limit: f64,
}

impl EnvelopeState {
    /// Last output, Nm.
    pub fn output(&self) -> f64 {
        self.out
    }

    /// The speed-dependent limit in force, Nm.
    pub fn limit(&self) -> f64 {
        self.limit
    }

    /// Resets the output to zero.
    pub fn reset(&mut self) {
        self.out = 0.0;
    }

    /// [`Envelope::step`] with the parameters of `e` on this state.
    #[inline]
    pub fn step(
        &mut self,
        e: &Envelope,
        demand: f64,
        v_kmh: f64,
        ramp: bool,
    ) -> (f64, EnvelopeReport) {
        self.step_with_hold(e, demand, 0.0, v_kmh, ramp)
    }

    /// [`Envelope::step_with_hold`] with the parameters of `e` on this state.
    #[inline]
    pub fn step_with_hold(
        &mut self,
        e: &Envelope,
        demand: f64,
        hold: f64,
        v_kmh: f64,
        ramp: bool,
    ) -> (f64, EnvelopeReport) {
        let mut rep = EnvelopeReport::default();
        let s = e.slew_step();
        let target = e.p.limit_at(v_kmh);
        self.limit += (target - self.limit).clamp(-s, s);
        if ramp || !demand.is_finite() {
            rep.ramping = true;
            let s_slew = s;
            let s = e.ramp_step();
            let next = if self.out.abs() <= s {
                0.0
            } else {
                self.out - libm::copysign(s, self.out)
            };
            // the limit in force still applies while ramping (the larger
            // max_torque while an output held past it by the end stop
            // comes down, so the ramp never jumps)
            let bound = if self.out.abs() > self.limit {
                e.p.max_torque
            } else {
                self.limit
            };
            // never more than a slew step below the last output (a retune
            // that lowers max_torque brings the output down at the slew
            // rate, never in a jump)
            let bound = bound.max(self.out.abs() - s_slew);
            self.out = next.clamp(-bound, bound);
            return (self.out, rep);
        }
        let lim = self.limit;
        let clipped = demand.clamp(-lim, lim);
        rep.saturated = clipped != demand;
        // a finite hold (the end stop) adds to the clipped demand with
        // authority up to max_torque; a non-finite one is no hold
        let hold = if hold.is_finite() { hold } else { 0.0 };
        let max = e.p.max_torque;
        let wanted = if hold == 0.0 {
            clipped
        } else {
            let w = (clipped + hold).clamp(-max, max);
            rep.saturated |= w != clipped + hold;
            w
        };
        // the bound in force: the speed limit, or max_torque while the hold
        // pushes (and while the output still exceeds the speed limit after
        // a hold, so that leaving the stop slews down rather than jumps)
        let bound = if hold != 0.0 || self.out.abs() > lim {
            max
        } else {
            lim
        };
        let delta = wanted - self.out;
        let next = if delta.abs() > s {
            rep.slew_limited = true;
            self.out + libm::copysign(s, delta)
        } else {
            wanted
        };
        // never more than a slew step below the last output: the speed
        // limit falls by at most s a tick, and a retune that lowers
        // max_torque brings the output down at the slew rate, not in a jump
        let bound = bound.max(self.out.abs() - s);
        self.out = next.clamp(-bound, bound);
        (self.out, rep)
    }
}

/// The envelope: its parameters and period, with a state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    p: EnvelopeParams,
    dt: f64,
    s: EnvelopeState,
}

impl Envelope {
    /// Builds the envelope at period `dt`.
    pub fn new(p: EnvelopeParams, dt: f64) -> Result<Self, ParamError> {
        p.validate()?;
        ParamError::positive("period", dt)?;
        Ok(Envelope {
            p,
            dt,
            s: EnvelopeState {
                out: 0.0,
                limit: p.limit_at(0.0),
            },
        })
    }

    /// The parameters.
    pub fn params(&self) -> &EnvelopeParams {
        &self.p
    }

    /// The state (output and limit in force).
    pub fn state(&self) -> EnvelopeState {
        self.s
    }

    /// This envelope's parameters with state `s`.
    pub fn with_state(&self, s: EnvelopeState) -> Envelope {
        Envelope { s, ..*self }
    }

    /// Last output, Nm.
    pub fn output(&self) -> f64 {
        self.s.out
    }

    /// The speed-dependent limit in force (slewed towards
    /// [`EnvelopeParams::limit_at`]), Nm.
    pub fn limit(&self) -> f64 {
        self.s.limit
    }

    /// Largest change per tick, Nm.
    pub fn slew_step(&self) -> f64 {
        self.p.slew_rate * self.dt
    }

    /// Largest change per tick while ramping to zero, Nm (never more than
    /// the slew step: validation demands `ramp_time >= max_torque /
    /// slew_rate`).
    pub fn ramp_step(&self) -> f64 {
        (self.p.max_torque / self.p.ramp_time * self.dt).max(f64::MIN_POSITIVE)
    }

    /// Applies the envelope to `demand` at `v_kmh`. With `ramp` set (a stop
    /// or a fault) or a non-finite demand, the output moves towards zero by
    /// at most the ramp step. Always returns a finite value within the
    /// limits.
    #[inline]
    pub fn step(&mut self, demand: f64, v_kmh: f64, ramp: bool) -> (f64, EnvelopeReport) {
        self.step_with_hold(demand, 0.0, v_kmh, ramp)
    }

    /// [`Envelope::step`] with a hold torque (the end stop) added after the
    /// speed-dependent limit: the sum is bounded by `max_torque` alone and
    /// slewed like any demand; a ramp (stop or fault) ignores the hold.
    #[inline]
    pub fn step_with_hold(
        &mut self,
        demand: f64,
        hold: f64,
        v_kmh: f64,
        ramp: bool,
    ) -> (f64, EnvelopeReport) {
        let mut s = self.s;
        let r = s.step_with_hold(self, demand, hold, v_kmh, ramp);
        self.s = s;
        r
    }

    /// Takes over the output and the limit in force from `old`, keeping
    /// this envelope's parameters (a retune never makes the output jump:
    /// the next step slews from where the old envelope left it).
    pub fn carry_state_from(&mut self, old: &Envelope) {
        self.s = old.s;
    }

    /// Resets the output to zero.
    pub fn reset(&mut self) {
        self.s.reset();
    }

    /// Sets the limit in force at once to the limit at `v_kmh` (start-up,
    /// before any torque is produced).
    pub fn preset_limit(&mut self, v_kmh: f64) {
        self.s.limit = self.p.limit_at(v_kmh);
    }
}
