//! Fault injection, one mechanism: decorators that wrap any [`Drive`]
//! ([`Injector`]) and any [`Clock`] ([`InjectClock`]) and corrupt what
//! passes through them on a schedule that is data ([`InjectSpec`]: the
//! `[[inject]]` entries of a daemon configuration, or a scenario run's
//! `inject` list), so the same file runs in `cargo test`, `sbw daemon
//! --sim-clock` and `sbw daemon` on the real clock, over the simulated
//! drives or the CAN ones.
//!
//! The classes (docs/safety.md has the reaction to each):
//! - on a drive's samples: `drop` (every n-th sample lost: the read returns
//!   the previous one unchanged, its old timestamp), `delay` (samples
//!   arrive n reads late), `duplicate` (every sample read twice), `freeze`
//!   (no new sample at all), `nan`, `jump` and `out_of_range` (a corrupt
//!   value of one signal), `drive_error` (the drive reports a fault of its
//!   own, with a code) and `lost` (the device stops answering);
//! - on the clock: `stall` (one wake-up late by a number of ms) and
//!   `overruns` (a number of wake-ups, each late by a number of us: in a
//!   row, a burst, or one in every `every`, spread out).
//!
//! Each is active from `at_s` (loop time since the first read, or the
//! first deadline for the clock) for `for_s` (to the end when not given).
//! Per tick a decorator walks its fixed array of at most [`MAX_INJECT`]
//! entries: no allocation, no panic, O(1).

use crate::{
    backend::{BackendError, Capabilities, Command, CommandKind, Drive, DriveSample, DriveState},
    clock::{Clock, Nanos},
    config::ConfigError,
};
use serde::{Deserialize, Serialize};

/// Most injected faults in one configuration or run.
pub const MAX_INJECT: usize = 16;

/// Longest `delay`, in reads.
pub const MAX_DELAY_READS: u32 = 64;

/// What a fault acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// The steering-wheel drive.
    SteeringWheel,
    /// The front-axle drive.
    FrontAxle,
    /// The loop's clock.
    Clock,
}

/// A signal of a drive's sample that a corrupting fault changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Signal {
    /// The encoder position, rad.
    Position,
    /// The measured current, A.
    Current,
    /// The velocity estimate, rad/s.
    Velocity,
}

/// One injected fault as written in a file (flat, so an entry reads as one
/// line; which keys a kind takes is checked by [`InjectSpec::check`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InjectSpec {
    /// `drop`, `delay`, `duplicate`, `freeze`, `nan`, `jump`,
    /// `out_of_range`, `drive_error`, `lost`, `stall`, `overruns`.
    pub kind: String,
    /// `steering_wheel` or `front_axle` (drive faults; `clock` for the
    /// clock's, which is also their default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<Target>,
    /// When it starts, s of loop time.
    pub at_s: f64,
    /// How long it lasts, s (drive faults; to the end when not given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub for_s: Option<f64>,
    /// `drop`: every this many samples one is lost (1: all);
    /// `overruns`: one wake-up in this many is late (1, the default: in a
    /// row).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every: Option<u32>,
    /// `delay`: reads late.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reads: Option<u32>,
    /// `nan`, `jump`, `out_of_range`: the signal corrupted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signal: Option<Signal>,
    /// `jump`: added to the signal (rad, A or rad/s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by: Option<f64>,
    /// `out_of_range`: the signal's value (rad, A or rad/s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<f64>,
    /// `drive_error`: the drive's error code.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub code: Option<u32>,
    /// `stall`: how long the one late wake-up is late, ms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ms: Option<f64>,
    /// `overruns`: how many late wake-ups in a row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<u32>,
    /// `overruns`: how late each is, us.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub late_us: Option<f64>,
}

/// What a checked fault does (the runtime form: `Copy`, fixed size).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    /// Every `n`-th sample lost.
    Drop(u32),
    /// Samples `n` reads late.
    Delay(u32),
    /// Every sample read twice.
    Duplicate,
    /// No new sample.
    Freeze,
    /// The signal reads NaN.
    Nan(Signal),
    /// The signal jumps by this much.
    Jump(Signal, f64),
    /// The signal reads this value.
    OutOfRange(Signal, f64),
    /// The drive reports a fault with this code.
    DriveError(u32),
    /// The device stops answering.
    Lost,
    /// One wake-up late by this many ns.
    Stall(Nanos),
    /// `count` wake-ups, one in every `every` (1: in a row), each late
    /// by `late` ns.
    Overruns {
        /// How many.
        count: u32,
        /// How late, ns.
        late: Nanos,
        /// One wake-up in this many is late, the first at the start.
        every: u32,
    },
}

/// A checked fault: what, on what, and when (ns from the start).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// What it acts on.
    pub target: Target,
    /// What it does.
    pub kind: Kind,
    /// Start, ns after the first read (or deadline).
    pub from: Nanos,
    /// End (exclusive), ns; `Nanos::MAX`: never.
    pub until: Nanos,
}

const KINDS: [&str; 11] = [
    "drop",
    "delay",
    "duplicate",
    "freeze",
    "nan",
    "jump",
    "out_of_range",
    "drive_error",
    "lost",
    "stall",
    "overruns",
];

fn s_to_ns(s: f64) -> Nanos {
    (s * 1e9).round() as Nanos
}

impl InjectSpec {
    /// Checks the entry (`key` is its place, e.g. `inject[2]`): a known
    /// kind, the keys that kind takes and no other, each in its range.
    pub fn check(&self, src: &str, key: &str) -> Result<Fault, ConfigError> {
        let err = |k: &str, message: String| ConfigError {
            source_name: src.to_string(),
            key: if k.is_empty() {
                key.to_string()
            } else {
                format!("{key}.{k}")
            },
            message,
        };
        let range = |k: &str, v: f64, lo: f64, hi: f64| match crate::config::out_of_range(v, lo, hi)
        {
            None => Ok(v),
            Some(m) => Err(err(k, m)),
        };
        let kind = self.kind.as_str();
        if !KINDS.contains(&kind) {
            return Err(err(
                "kind",
                format!(
                    "unknown fault kind {:?}: expected one of {}",
                    kind,
                    KINDS.join(", ")
                ),
            ));
        }
        let clock = matches!(kind, "stall" | "overruns");
        // the keys each kind takes, besides kind, target and at_s
        let takes: &[&str] = match kind {
            "drop" => &["for_s", "every"],
            "delay" => &["for_s", "reads"],
            "nan" => &["for_s", "signal"],
            "jump" => &["for_s", "signal", "by"],
            "out_of_range" => &["for_s", "signal", "value"],
            "drive_error" => &["for_s", "code"],
            "stall" => &["ms"],
            "overruns" => &["count", "late_us", "every"],
            _ => &["for_s"],
        };
        let given = [
            ("for_s", self.for_s.is_some()),
            ("every", self.every.is_some()),
            ("reads", self.reads.is_some()),
            ("signal", self.signal.is_some()),
            ("by", self.by.is_some()),
            ("value", self.value.is_some()),
            ("code", self.code.is_some()),
            ("ms", self.ms.is_some()),
            ("count", self.count.is_some()),
            ("late_us", self.late_us.is_some()),
        ];
        for (k, is) in given {
            if is && !takes.contains(&k) {
                return Err(err(
                    k,
                    format!(
                        "a `{kind}` fault takes no `{k}` (it takes {})",
                        takes.join(", ")
                    ),
                ));
            }
        }
        let need = |k: &str| err(k, format!("a `{kind}` fault needs `{k}`"));
        let target = match (clock, self.target) {
            (true, None | Some(Target::Clock)) => Target::Clock,
            (true, Some(_)) => {
                return Err(err(
                    "target",
                    format!("a `{kind}` fault acts on the clock: expected target = \"clock\" or none"),
                ))
            }
            (false, Some(Target::Clock)) | (false, None) => {
                return Err(err(
                    "target",
                    format!(
                        "a `{kind}` fault acts on a drive: expected target = \"steering_wheel\" or \"front_axle\""
                    ),
                ))
            }
            (false, Some(t)) => t,
        };
        let from = s_to_ns(range("at_s", self.at_s, 0.0, 1e6)?);
        let until = match self.for_s {
            None => Nanos::MAX,
            Some(d) => from + s_to_ns(range("for_s", d, 1e-6, 1e6)?),
        };
        let signal = || self.signal.ok_or_else(|| need("signal"));
        let kind = match kind {
            "drop" => {
                let n = self.every.ok_or_else(|| need("every"))?;
                Kind::Drop(range("every", f64::from(n), 1.0, 1000.0)? as u32)
            }
            "delay" => {
                let n = self.reads.ok_or_else(|| need("reads"))?;
                Kind::Delay(range("reads", f64::from(n), 1.0, f64::from(MAX_DELAY_READS))? as u32)
            }
            "duplicate" => Kind::Duplicate,
            "freeze" => Kind::Freeze,
            "nan" => Kind::Nan(signal()?),
            "jump" => Kind::Jump(
                signal()?,
                range("by", self.by.ok_or_else(|| need("by"))?, -1e6, 1e6)?,
            ),
            "out_of_range" => Kind::OutOfRange(
                signal()?,
                range(
                    "value",
                    self.value.ok_or_else(|| need("value"))?,
                    -1e12,
                    1e12,
                )?,
            ),
            "drive_error" => {
                let c = self.code.ok_or_else(|| need("code"))?;
                Kind::DriveError(range("code", f64::from(c), 1.0, f64::from(u32::MAX))? as u32)
            }
            "lost" => Kind::Lost,
            "stall" => Kind::Stall(s_to_ns(
                range("ms", self.ms.ok_or_else(|| need("ms"))?, 0.001, 10_000.0)? * 1e-3,
            )),
            _ => Kind::Overruns {
                count: range(
                    "count",
                    f64::from(self.count.ok_or_else(|| need("count"))?),
                    1.0,
                    1e5,
                )? as u32,
                late: s_to_ns(
                    range(
                        "late_us",
                        self.late_us.ok_or_else(|| need("late_us"))?,
                        1.0,
                        1e6,
                    )? * 1e-6,
                ),
                every: range("every", f64::from(self.every.unwrap_or(1)), 1.0, 1000.0)? as u32,
            },
        };
        Ok(Fault {
            target,
            kind,
            from,
            until,
        })
    }
}

/// A checked schedule of faults: a fixed array, `Copy`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    n: usize,
    faults: [Fault; MAX_INJECT],
}

impl Default for Plan {
    fn default() -> Self {
        Plan {
            n: 0,
            faults: [Fault {
                target: Target::Clock,
                kind: Kind::Freeze,
                from: 0,
                until: 0,
            }; MAX_INJECT],
        }
    }
}

impl Plan {
    /// Checks every entry (`key` names the list: `inject` or
    /// `run[1].inject`); at most [`MAX_INJECT`].
    pub fn check(specs: &[InjectSpec], src: &str, key: &str) -> Result<Plan, ConfigError> {
        if specs.len() > MAX_INJECT {
            return Err(ConfigError {
                source_name: src.to_string(),
                key: key.to_string(),
                message: format!("{} faults: expected at most {MAX_INJECT}", specs.len()),
            });
        }
        let mut p = Plan::default();
        for (i, s) in specs.iter().enumerate() {
            p.faults[i] = s.check(src, &format!("{key}[{i}]"))?;
            p.n = i + 1;
        }
        Ok(p)
    }

    /// The faults on `target` only.
    pub fn on(&self, target: Target) -> Plan {
        let mut p = Plan::default();
        for f in self.faults() {
            if f.target == target {
                p.faults[p.n] = *f;
                p.n += 1;
            }
        }
        p
    }

    /// The faults.
    pub fn faults(&self) -> &[Fault] {
        &self.faults[..self.n]
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
}

/// A drive with faults injected into what it reads and how it answers.
/// With an empty plan it passes everything through unchanged.
#[derive(Debug)]
pub struct Injector<D> {
    inner: D,
    plan: Plan,
    t0: Option<Nanos>,
    reads: u64,
    last: Option<DriveSample>,
    frozen: Option<DriveSample>,
    history: [DriveSample; MAX_DELAY_READS as usize + 1],
}

impl<D: Drive> Injector<D> {
    /// `inner` with the faults of `plan` on `target` (the others ignored).
    pub fn new(inner: D, plan: &Plan, target: Target) -> Self {
        Injector {
            inner,
            plan: plan.on(target),
            t0: None,
            reads: 0,
            last: None,
            frozen: None,
            history: [DriveSample::default(); MAX_DELAY_READS as usize + 1],
        }
    }

    /// The wrapped drive.
    pub fn inner(&self) -> &D {
        &self.inner
    }

    /// The wrapped drive, mutably.
    pub fn inner_mut(&mut self) -> &mut D {
        &mut self.inner
    }

    /// Whether a fault of a kind matching `f` is active at `now`.
    fn active(&self, now: Nanos, f: impl Fn(&Kind) -> bool) -> Option<Kind> {
        let t0 = self.t0?;
        let rel = now.saturating_sub(t0);
        self.plan
            .faults()
            .iter()
            .find(|x| rel >= x.from && rel < x.until && f(&x.kind))
            .map(|x| x.kind)
    }

    fn lost(&self, now: Nanos) -> bool {
        self.active(now, |k| matches!(k, Kind::Lost)).is_some()
    }
}

fn corrupt(s: &mut DriveSample, signal: Signal, f: impl Fn(f64) -> f64) {
    let v = match signal {
        Signal::Position => &mut s.position,
        Signal::Current => &mut s.current,
        Signal::Velocity => &mut s.velocity,
    };
    *v = f(*v);
}

impl<D: Drive> Drive for Injector<D> {
    fn name(&self) -> &'static str {
        self.inner.name()
    }

    fn capabilities(&self) -> Capabilities {
        self.inner.capabilities()
    }

    fn request_enable(&mut self, kind: CommandKind) -> Result<(), BackendError> {
        self.inner.request_enable(kind)
    }

    fn disable(&mut self) -> Result<(), BackendError> {
        self.inner.disable()
    }

    fn read(&mut self, now: Nanos) -> Result<DriveSample, BackendError> {
        if self.t0.is_none() {
            self.t0 = Some(now);
        }
        if self.plan.is_empty() {
            return self.inner.read(now);
        }
        if self.lost(now) {
            return Err(BackendError::Lost);
        }
        let fresh = self.inner.read(now)?;
        let slot = (self.reads % self.history.len() as u64) as usize;
        self.history[slot] = fresh;
        self.reads += 1;
        let prev = self.last.unwrap_or(fresh);
        let mut s = fresh;
        let mut freeze = false;
        let rel = now.saturating_sub(self.t0.unwrap_or(now));
        for f in self.plan.faults() {
            if rel < f.from || rel >= f.until {
                continue;
            }
            match f.kind {
                Kind::Drop(n) if self.reads.is_multiple_of(u64::from(n)) => s = prev,
                Kind::Delay(n) => {
                    let back = u64::from(n).min(self.reads - 1);
                    let i = ((self.reads - 1 - back) % self.history.len() as u64) as usize;
                    s = self.history[i];
                }
                Kind::Duplicate if self.reads.is_multiple_of(2) => s = prev,
                Kind::Freeze => freeze = true,
                Kind::Nan(sig) => corrupt(&mut s, sig, |_| f64::NAN),
                Kind::Jump(sig, by) => corrupt(&mut s, sig, |v| v + by),
                Kind::OutOfRange(sig, v) => corrupt(&mut s, sig, |_| v),
                Kind::DriveError(code) => {
                    s.state = DriveState::Fault;
                    s.error = code;
                }
                _ => {}
            }
        }
        if freeze {
            s = *self.frozen.get_or_insert(prev);
        } else {
            self.frozen = None;
        }
        self.last = Some(s);
        Ok(s)
    }

    fn write(&mut self, now: Nanos, cmd: Command) -> Result<(), BackendError> {
        if self.plan.is_empty() {
            return self.inner.write(now, cmd);
        }
        if self.lost(now) {
            return Err(BackendError::Lost);
        }
        // a drive in its own fault state executes nothing
        if self
            .active(now, |k| matches!(k, Kind::DriveError(_)))
            .is_some()
        {
            return self.inner.write(now, Command::Idle);
        }
        self.inner.write(now, cmd)
    }

    fn bus_report(&self) -> Option<crate::backend::can::BusReport> {
        self.inner.bus_report()
    }

    fn plant_truth(&self) -> Option<crate::backend::PlantTruth> {
        self.inner.plant_truth()
    }
}

/// A clock with stalls and bursts of late wake-ups injected. With an
/// empty plan it passes everything through unchanged.
#[derive(Debug, Clone, Copy)]
pub struct InjectClock<C> {
    inner: C,
    plan: Plan,
    t0: Option<Nanos>,
    /// Late wake-ups each fault has caused.
    done: [u32; MAX_INJECT],
    /// Wake-ups since each fault started.
    seen: [u64; MAX_INJECT],
}

impl<C: Clock> InjectClock<C> {
    /// `inner` with the clock faults of `plan` (the others ignored).
    pub fn new(inner: C, plan: &Plan) -> Self {
        InjectClock {
            inner,
            plan: plan.on(Target::Clock),
            t0: None,
            done: [0; MAX_INJECT],
            seen: [0; MAX_INJECT],
        }
    }

    /// The wrapped clock.
    pub fn inner(&self) -> &C {
        &self.inner
    }
}

impl<C: Clock> Clock for InjectClock<C> {
    fn now(&mut self) -> Nanos {
        self.inner.now()
    }

    fn sleep_until(&mut self, t: Nanos) {
        let t0 = *self.t0.get_or_insert(t);
        let rel = t.saturating_sub(t0);
        let mut late: Nanos = 0;
        for (i, f) in self.plan.faults().iter().enumerate() {
            if rel < f.from {
                continue;
            }
            match f.kind {
                Kind::Stall(ns) if self.done[i] == 0 => {
                    self.done[i] = 1;
                    late = late.max(ns);
                }
                Kind::Overruns {
                    count,
                    late: ns,
                    every,
                } if self.done[i] < count => {
                    if self.seen[i].is_multiple_of(u64::from(every)) {
                        self.done[i] += 1;
                        late = late.max(ns);
                    }
                    self.seen[i] += 1;
                }
                _ => {}
            }
        }
        self.inner.sleep_until(t.saturating_add(late));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> InjectSpec {
        toml::from_str(text).unwrap()
    }

    const P: Nanos = 1_000_000;

    fn plan(entries: &[&str]) -> Plan {
        let specs: Vec<InjectSpec> = entries.iter().map(|t| spec(t)).collect();
        Plan::check(&specs, "f.toml", "inject").unwrap()
    }

    /// A drive whose n-th read (0-based) measures position n at the read's
    /// time; it keeps the last command written.
    #[derive(Debug, Default)]
    struct Counter {
        reads: u32,
        last: Option<Command>,
    }

    impl Drive for Counter {
        fn name(&self) -> &'static str {
            "counter"
        }
        fn capabilities(&self) -> Capabilities {
            Capabilities {
                torque: true,
                voltage: true,
                position: false,
            }
        }
        fn request_enable(&mut self, _: CommandKind) -> Result<(), BackendError> {
            Ok(())
        }
        fn disable(&mut self) -> Result<(), BackendError> {
            Ok(())
        }
        fn read(&mut self, now: Nanos) -> Result<DriveSample, BackendError> {
            let s = DriveSample {
                measured_at: now,
                position: f64::from(self.reads),
                state: DriveState::ClosedLoop,
                ..DriveSample::default()
            };
            self.reads += 1;
            Ok(s)
        }
        fn write(&mut self, _: Nanos, cmd: Command) -> Result<(), BackendError> {
            self.last = Some(cmd);
            Ok(())
        }
    }

    fn wheel(entries: &[&str]) -> Injector<Counter> {
        Injector::new(Counter::default(), &plan(entries), Target::SteeringWheel)
    }

    #[test]
    fn time_starts_at_the_first_read_and_a_lost_drive_answers_lost() {
        // first read at 5 ms: the loss 1 ms later is at 6 ms, not 1 ms
        let mut d = wheel(&["kind = 'lost'\ntarget = 'steering_wheel'\nat_s = 0.001"]);
        assert!(d.read(5 * P).is_ok());
        assert_eq!(d.write(5 * P, Command::Torque(1.0)), Ok(()));
        assert_eq!(d.inner().last, Some(Command::Torque(1.0)));
        assert_eq!(d.read(6 * P), Err(BackendError::Lost));
        assert_eq!(d.write(6 * P, Command::Idle), Err(BackendError::Lost));
        // the lost drive is not read or written
        assert_eq!(d.inner().reads, 1);
        assert_eq!(d.inner().last, Some(Command::Torque(1.0)));
        // at 0: lost from the first read on
        let mut d = wheel(&["kind = 'lost'\ntarget = 'steering_wheel'\nat_s = 0"]);
        assert_eq!(d.read(P), Err(BackendError::Lost));
        // faults on the other side are not this drive's
        let mut d = wheel(&["kind = 'lost'\ntarget = 'front_axle'\nat_s = 0"]);
        assert!(d.read(P).is_ok());
    }

    #[test]
    fn freeze_repeats_the_previous_sample_with_its_timestamp_for_its_window() {
        // reads at k ms from 0: frozen for [2 ms, 4 ms), reads 2 and 3
        let mut d =
            wheel(&["kind = 'freeze'\ntarget = 'steering_wheel'\nat_s = 0.002\nfor_s = 0.002"]);
        let got: Vec<(f64, Nanos)> = (0..6)
            .map(|k| {
                let s = d.read(k * P).unwrap();
                (s.position, s.measured_at)
            })
            .collect();
        assert_eq!(
            got,
            [
                (0.0, 0),
                (1.0, P),
                (1.0, P),
                (1.0, P),
                (4.0, 4 * P),
                (5.0, 5 * P)
            ]
        );
    }

    #[test]
    fn a_corrupt_signal_lasts_its_window_only() {
        let mut d = wheel(&[
            "kind = 'jump'\ntarget = 'steering_wheel'\nat_s = 0.001\nfor_s = 0.001\nsignal = 'position'\nby = 0.5",
            "kind = 'nan'\ntarget = 'steering_wheel'\nat_s = 0.003\nfor_s = 0.001\nsignal = 'current'",
        ]);
        let got: Vec<(f64, bool)> = (0..5)
            .map(|k| {
                let s = d.read(k * P).unwrap();
                (s.position, s.current.is_nan())
            })
            .collect();
        assert_eq!(
            got,
            [
                (0.0, false),
                (1.5, false),
                (2.0, false),
                (3.0, true),
                (4.0, false)
            ]
        );
    }

    #[test]
    fn a_drive_error_reports_the_code_and_executes_idle_only() {
        let mut d = wheel(&[
            "kind = 'drive_error'\ntarget = 'steering_wheel'\nat_s = 0.001\nfor_s = 0.001\ncode = 7",
        ]);
        let s = d.read(0).unwrap();
        assert_eq!((s.state, s.error), (DriveState::ClosedLoop, 0));
        d.write(0, Command::Torque(1.0)).unwrap();
        assert_eq!(d.inner().last, Some(Command::Torque(1.0)));
        // from the read at 1 ms: the sample says Fault with the code, and
        // the write at that time reaches the drive as Idle
        let s = d.read(P).unwrap();
        assert_eq!((s.state, s.error), (DriveState::Fault, 7));
        d.write(P, Command::Torque(1.0)).unwrap();
        assert_eq!(d.inner().last, Some(Command::Idle));
        let s = d.read(2 * P).unwrap();
        assert_eq!((s.state, s.error), (DriveState::ClosedLoop, 0));
        d.write(2 * P, Command::Torque(2.0)).unwrap();
        assert_eq!(d.inner().last, Some(Command::Torque(2.0)));
    }

    /// A clock that records how late each wake-up was asked to be.
    #[derive(Debug, Default)]
    struct Asked {
        late: Vec<Nanos>,
        next: Nanos,
    }

    impl Clock for Asked {
        fn now(&mut self) -> Nanos {
            0
        }
        fn sleep_until(&mut self, t: Nanos) {
            self.late.push(t - self.next);
        }
    }

    fn late_wakeups(entries: &[&str], n: u64) -> Vec<Nanos> {
        let mut c = InjectClock::new(Asked::default(), &plan(entries));
        // deadlines every ms from 1 ms (the loop's first): t0 = 1 ms
        for k in 1..=n {
            c.inner.next = k * P;
            c.sleep_until(k * P);
        }
        c.inner.late.clone()
    }

    #[test]
    fn a_stall_is_one_late_wake_up_and_overruns_come_in_a_row_or_spread() {
        let us = 1_000;
        assert_eq!(
            late_wakeups(&["kind = 'stall'\nat_s = 0.002\nms = 2.5"], 6),
            [0, 0, 2500 * us, 0, 0, 0]
        );
        assert_eq!(
            late_wakeups(
                &["kind = 'overruns'\nat_s = 0.001\ncount = 3\nlate_us = 950"],
                6
            ),
            [0, 950 * us, 950 * us, 950 * us, 0, 0]
        );
        assert_eq!(
            late_wakeups(
                &["kind = 'overruns'\nat_s = 0.001\ncount = 3\nlate_us = 950\nevery = 2"],
                9
            ),
            [0, 950 * us, 0, 950 * us, 0, 950 * us, 0, 0, 0]
        );
    }

    #[test]
    fn each_kind_takes_its_keys_and_names_the_wrong_one() {
        let ok = [
            "kind = 'drop'\ntarget = 'steering_wheel'\nat_s = 1\nevery = 3",
            "kind = 'delay'\ntarget = 'front_axle'\nat_s = 1\nreads = 5\nfor_s = 0.1",
            "kind = 'nan'\ntarget = 'steering_wheel'\nat_s = 1\nsignal = 'position'",
            "kind = 'stall'\nat_s = 1\nms = 25",
            "kind = 'overruns'\ntarget = 'clock'\nat_s = 1\ncount = 30\nlate_us = 950",
        ];
        for t in ok {
            spec(t)
                .check("f.toml", "inject[0]")
                .unwrap_or_else(|e| panic!("{t}: {e}"));
        }
        let bad = [
            (
                "kind = 'melt'\ntarget = 'steering_wheel'\nat_s = 1",
                "inject[0].kind",
                "melt",
            ),
            (
                "kind = 'drop'\ntarget = 'steering_wheel'\nat_s = 1",
                "inject[0].every",
                "needs",
            ),
            (
                "kind = 'drop'\ntarget = 'steering_wheel'\nat_s = 1\nevery = 0",
                "inject[0].every",
                "[1, 1000]",
            ),
            (
                "kind = 'freeze'\ntarget = 'steering_wheel'\nat_s = 1\nms = 3",
                "inject[0].ms",
                "takes no",
            ),
            ("kind = 'freeze'\nat_s = 1", "inject[0].target", "drive"),
            (
                "kind = 'stall'\ntarget = 'front_axle'\nat_s = 1\nms = 3",
                "inject[0].target",
                "clock",
            ),
            ("kind = 'stall'\nat_s = -1\nms = 3", "inject[0].at_s", "-1"),
            (
                "kind = 'overruns'\nat_s = 1\ncount = 3\nlate_us = 950\nevery = 0",
                "inject[0].every",
                "[1, 1000]",
            ),
            (
                "kind = 'delay'\ntarget = 'front_axle'\nat_s = 1\nreads = 65",
                "inject[0].reads",
                "[1, 64]",
            ),
            (
                "kind = 'jump'\ntarget = 'front_axle'\nat_s = 1\nsignal = 'current'\nby = nan",
                "inject[0].by",
                "NaN",
            ),
        ];
        for (t, key, says) in bad {
            let e = spec(t).check("f.toml", "inject[0]").unwrap_err();
            assert_eq!(e.key, key, "{t}");
            assert!(e.to_string().contains(says), "{t}: {e}");
        }
        let many = vec![spec("kind = 'stall'\nat_s = 1\nms = 1"); MAX_INJECT + 1];
        let e = Plan::check(&many, "f.toml", "inject").unwrap_err();
        assert_eq!(e.key, "inject");
    }
}
