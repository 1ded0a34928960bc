//! Tick records to stream samples (`sbw_msg`): one conversion, used by the
//! iceoryx2 publisher and the MCAP logger, always off the
//! real-time thread.
//!
//! A record that did not step (enabling, a stale steering-wheel sample)
//! carries default outputs; the converter keeps the last step's outputs
//! and reports them with `STEPPED` clear, as the command the drive holds.

use super::{Event, TickRecord};
use crate::backend::Health;
use crate::daemon::StatsSummary;
use crate::engine::{Reason, State};
use sbw_control::{Law, Outputs};
use sbw_msg::{angle_flags, torque_flags, AngleSample, StatusSample, TorqueSample};

/// `sbw_msg::HEALTH_NAMES`' index of a health.
pub fn health_code(h: Health) -> u32 {
    match h {
        Health::Fresh => 0,
        Health::Stale(_) => 1,
        Health::Lost => 2,
        Health::DriveFault(_) => 3,
    }
}

fn us_to_ns(us: f64) -> u64 {
    (us * 1e3).round() as u64
}

/// Converts records into samples, keeping what a record alone does not
/// say: the last step's outputs and the last reason.
#[derive(Debug, Clone)]
pub struct Converter {
    /// The steering-wheel motor constant, Nm/A (`tau_measured` without a
    /// drive-reported torque).
    pub wheel_motor_constant: f64,
    /// The vehicle speed, km/h (the record's inputs carry it only on
    /// stepped ticks).
    pub speed_kmh: f64,
    /// The law in force (the `rack_force` and `reference_model` laws'
    /// totals are the demand, and the samples say so with
    /// `RACK_FORCE_LAW` / `REFERENCE_MODEL_LAW`). The law is fixed for a
    /// run: live tuning does not change it.
    pub law: Law,
    last: Outputs,
    reason: Option<Reason>,
}

impl Converter {
    /// A converter for a plant with steering-wheel motor constant
    /// `wheel_motor_constant` (Nm/A) at `speed_kmh`, under `law`.
    pub fn new(wheel_motor_constant: f64, speed_kmh: f64, law: Law) -> Converter {
        Converter {
            wheel_motor_constant,
            speed_kmh,
            law,
            last: Outputs::default(),
            reason: None,
        }
    }

    /// Takes note of a record's outputs (call once per record, before its
    /// samples).
    pub fn note(&mut self, r: &TickRecord) {
        if r.stepped {
            self.last = r.outputs;
        }
    }

    /// Takes note of a transition's reason (into fault or stopping: the
    /// reason the engine left `active`).
    pub fn note_event(&mut self, e: &Event) {
        if matches!(e.to, State::Fault | State::Stopping) {
            self.reason = Some(e.reason);
        }
        if e.to == State::Stopped && self.reason.is_none() {
            self.reason = Some(e.reason);
        }
    }

    /// The torque sample of a record.
    pub fn torque(&self, r: &TickRecord, published_ns: u64) -> TorqueSample {
        let o = &self.last;
        let t = &o.terms;
        let mut flags = 0;
        if r.stepped {
            flags |= torque_flags::STEPPED;
        }
        if o.envelope.saturated {
            flags |= torque_flags::SATURATED;
        }
        if o.envelope.slew_limited {
            flags |= torque_flags::SLEW_LIMITED;
        }
        if o.envelope.ramping {
            flags |= torque_flags::RAMPING;
        }
        if o.hand_torque.hands_off {
            flags |= torque_flags::HANDS_OFF;
        }
        let rack = &o.rack_force;
        let demand = match self.law {
            Law::Paper => t.tau_total,
            Law::RackForce => {
                flags |= torque_flags::RACK_FORCE_LAW;
                rack.tau_total
            }
            Law::ReferenceModel => {
                flags |= torque_flags::REFERENCE_MODEL_LAW;
                o.reference_model.tau_total
            }
        };
        let tau_measured = match r.wheel.torque {
            Some(tau) => {
                flags |= torque_flags::MEASURED_BY_DRIVE;
                tau
            }
            None => self.wheel_motor_constant * r.wheel.current,
        };
        TorqueSample {
            version: sbw_msg::VERSION,
            flags,
            tick: r.tick,
            timestamp_ns: r.wake_ns,
            published_ns,
            tau_map: t.tau_map,
            tau_sm: t.tau_sm,
            tau_fm: t.tau_fm,
            tau_rms: t.tau_rms,
            tau_inertia: t.tau_inertia,
            tau_damp: t.tau_damp,
            k_feel: t.k_feel,
            tau_total: t.tau_total,
            tau_command: o.motor_torque,
            tau_measured,
            wheel_current: r.wheel.current,
            wheel_voltage: o.steering_voltage,
            hand_torque: o.hand_torque.torque,
            tau_demand: demand,
            tau_rack: rack.tau_rack,
            tau_rack_map: rack.tau_map,
            tau_rack_damp: rack.tau_damp,
            tau_friction: rack.tau_friction,
            tau_return: rack.tau_return,
        }
    }

    /// The angle sample of a record.
    pub fn angle(&self, r: &TickRecord, published_ns: u64) -> AngleSample {
        let o = &self.last;
        let mut flags = 0;
        if r.axle_health == Health::Fresh {
            flags |= angle_flags::AXLE_FRESH;
        }
        let sensor = match r.axle.road_wheel_angle {
            Some(a) => {
                flags |= angle_flags::ROAD_WHEEL_SENSOR;
                a
            }
            None => f64::NAN,
        };
        let (yaw_rate, sideslip, sat_plant) = match r.plant {
            Some(p) => {
                flags |= angle_flags::PLANT_TRUTH;
                (p.yaw_rate, p.sideslip, p.aligning_torque)
            }
            None => (f64::NAN, f64::NAN, f64::NAN),
        };
        AngleSample {
            version: sbw_msg::VERSION,
            flags,
            tick: r.tick,
            timestamp_ns: r.wake_ns,
            published_ns,
            steering_angle: r.wheel.position,
            steering_rate: r.wheel.velocity,
            axle_motor_angle: r.axle.position,
            axle_motor_rate: r.axle.velocity,
            road_wheel_target: o.road_wheel_target,
            road_wheel_angle: o.estimate.road_wheel_angle,
            road_wheel_angle_sensor: sensor,
            yaw_rate,
            sideslip,
            speed_kmh: self.speed_kmh,
            sat_estimate: o.estimate.road_torque,
            sat_plant,
        }
    }

    /// The status sample after a record: its end state, the last reason,
    /// the record's counters (the publisher's and the log's queue drops
    /// among them) and the loop's timing figures, with the samples the
    /// publisher could not send and the log's state (`LogHealth::get`:
    /// flags and files; `(0, 0)` without a log).
    pub fn status(
        &self,
        r: &TickRecord,
        timing: &StatsSummary,
        published_ns: u64,
        publish_failed: u64,
        (log_flags, log_files): (u32, u32),
    ) -> StatusSample {
        let c = &r.counters;
        StatusSample {
            version: sbw_msg::VERSION,
            state: u32::from(r.state_after),
            tick: r.tick,
            timestamp_ns: r.wake_ns,
            published_ns,
            reason: self.reason.map_or(0, Reason::code),
            reason_detail: self.reason.map_or(0, Reason::detail),
            wheel_health: health_code(r.wheel_health),
            axle_health: health_code(r.axle_health),
            design_generation: r.design_generation,
            faults: u32::from(self.last.faults.0),
            flags: log_flags
                | if self.last.hand_torque.hands_off {
                    sbw_msg::status_flags::HANDS_OFF
                } else {
                    0
                },
            log_files,
            ticks: c.ticks,
            steps: c.steps,
            skipped: c.skipped,
            overruns: c.overruns,
            wheel_stale: c.wheel_stale,
            axle_stale: c.axle_stale,
            records_dropped: c.publish_dropped,
            publish_failed,
            log_dropped: c.telemetry_dropped,
            latency_p50_ns: us_to_ns(timing.wake_latency.p50_us),
            latency_p99_ns: us_to_ns(timing.wake_latency.p99_us),
            latency_max_ns: us_to_ns(timing.wake_latency.max_us),
            compute_p50_ns: us_to_ns(timing.compute.p50_us),
            compute_p99_ns: us_to_ns(timing.compute.p99_us),
            compute_max_ns: us_to_ns(timing.compute.max_us),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_and_health_numbers_agree_with_sbw_msg() {
        for (i, name) in sbw_msg::STATE_NAMES.iter().enumerate() {
            let s = State::from_u8(i as u8).expect("a state per name");
            assert_eq!(s.name(), *name);
            assert_eq!(s as usize, i);
        }
        assert!(State::from_u8(sbw_msg::STATE_NAMES.len() as u8).is_none());
        for (h, name) in [
            (Health::Fresh, "fresh"),
            (Health::Stale(3), "stale"),
            (Health::Lost, "lost"),
            (Health::DriveFault(7), "drive_fault"),
        ] {
            assert_eq!(sbw_msg::HEALTH_NAMES[health_code(h) as usize], name);
        }
    }

    #[test]
    fn reason_codes_are_distinct_named_and_fit_the_event_ids() {
        use crate::engine::Side;
        let all = [
            Reason::EnableRequested,
            Reason::Started,
            Reason::EnableTimeout,
            Reason::StopRequested,
            Reason::DurationElapsed,
            Reason::ControllerFault(5),
            Reason::OverrunEscalation,
            Reason::AngleJump,
            Reason::SteeringWheelLost,
            Reason::FrontAxleLost,
            Reason::DriveFault {
                side: Side::SteeringWheel,
                code: 9,
            },
            Reason::DriveFault {
                side: Side::FrontAxle,
                code: 9,
            },
            Reason::RampComplete,
            Reason::ImmediateStop,
            Reason::Retuned {
                generation: 1,
                key: "schedule",
            },
            Reason::AxleAngleJump,
        ];
        let mut codes: Vec<u32> = all.iter().map(|r| r.code()).collect();
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), all.len(), "distinct");
        assert_eq!(codes, (1..=all.len() as u32).collect::<Vec<_>>());
        assert_eq!(Reason::NAMES.len(), all.len() + 1);
        assert_eq!(
            Reason::NAMES[Reason::AngleJump.code() as usize],
            "angle_jump"
        );
        assert_eq!(
            Reason::NAMES[Reason::AxleAngleJump.code() as usize],
            "axle_angle_jump"
        );
        assert_eq!(Reason::ControllerFault(5).detail(), 5);
        let top = sbw_msg::event::FAULT_BASE + all.len();
        assert!(top <= sbw_msg::service::EVENT_ID_MAX);
        assert!(
            sbw_msg::event::STATE_BASE + sbw_msg::STATE_NAMES.len() < sbw_msg::event::FAULT_BASE
        );
    }
}
