//! The message layouts of `sbw`'s live streams: what the daemon publishes
//! over iceoryx2 shared memory, what `sbw telemetry`, the Foxglove bridge
//! and the Python and C subscribers read, and what the MCAP logger
//! records. Defined once, here; docs/telemetry.md is their public
//! description and `examples/python/sbw_msg.py` their Python mirror (a
//! test compares the two field by field: names, offsets, sizes).
//!
//! Every payload is `#[repr(C)]`, made of fixed-size numbers only, with no
//! implicit padding (a test checks that the fields tile the struct), and
//! starts with the same five fields: the layout [`VERSION`], stream
//! flags, the tick number, the tick's wake time on the loop's clock and the
//! time it was published. With the `iceoryx2` feature each derives
//! `ZeroCopySend` with an explicit type name (`TYPE_NAME`), which a
//! subscriber in any language must request verbatim.
//!
//! `no_std`, no alloc: the bare-metal build of CI compiles it without
//! features.

#![no_std]

#[cfg(feature = "iceoryx2")]
use iceoryx2_bb_derive_macros::ZeroCopySend;
#[cfg(feature = "iceoryx2")]
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

pub mod schema;

/// The layout version carried in every sample's `version` field. Bumped on
/// any change to a layout below (and the type names carry it, so an old
/// subscriber fails to open the service instead of misreading it).
pub const VERSION: u32 = 4;

/// A scalar field's type, for the layout tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// `u32`.
    U32,
    /// `u64`.
    U64,
    /// `f64`.
    F64,
    /// A fixed-size byte string (NUL-padded UTF-8).
    Bytes,
    /// A fixed-size array of `f64` (its length: the field's size / 8).
    F64Array,
}

impl Kind {
    /// The name used in docs/telemetry.md and by the Python mirror.
    pub const fn name(self) -> &'static str {
        match self {
            Kind::U32 => "u32",
            Kind::U64 => "u64",
            Kind::F64 => "f64",
            Kind::Bytes => "bytes",
            Kind::F64Array => "f64[]",
        }
    }
}

/// A type that may be a field of a message.
pub trait Scalar {
    /// Its kind.
    const KIND: Kind;
}

impl Scalar for u32 {
    const KIND: Kind = Kind::U32;
}
impl Scalar for u64 {
    const KIND: Kind = Kind::U64;
}
impl Scalar for f64 {
    const KIND: Kind = Kind::F64;
}
impl<const N: usize> Scalar for [u8; N] {
    const KIND: Kind = Kind::Bytes;
}
impl<const N: usize> Scalar for [f64; N] {
    const KIND: Kind = Kind::F64Array;
}

/// One field of a layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    /// Field name (as in Rust, Python and the schemas).
    pub name: &'static str,
    /// Byte offset.
    pub offset: usize,
    /// Size in bytes.
    pub size: usize,
    /// Its type.
    pub kind: Kind,
}

/// A message type: its type name and layout.
pub trait Message: Copy + Default + 'static {
    /// The iceoryx2 type name (and the schema name of the logs).
    const TYPE_NAME: &'static str;
    /// The fields, in memory order.
    const FIELDS: &'static [Field];
    /// `size_of::<Self>()`.
    const SIZE: usize;
}

/// Defines a `#[repr(C)]` message and its [`Message`] layout from one
/// field list (its `Default`, every number zero and the version set, is
/// `zeroed_default!`'s).
macro_rules! message {
    (
        $(#[$m:meta])*
        pub struct $name:ident : $type_name:literal {
            $( $(#[$fm:meta])* pub $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Debug, Clone, Copy, PartialEq)]
        #[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend), type_name($type_name))]
        pub struct $name {
            $( $(#[$fm])* pub $field: $ty, )*
        }

        impl Message for $name {
            const TYPE_NAME: &'static str = $type_name;
            const FIELDS: &'static [Field] = &[
                $( Field {
                    name: stringify!($field),
                    offset: core::mem::offset_of!($name, $field),
                    size: core::mem::size_of::<$ty>(),
                    kind: <$ty as Scalar>::KIND,
                }, )*
            ];
            const SIZE: usize = core::mem::size_of::<$name>();
        }
    };
}

/// Bits of [`TorqueSample::flags`].
pub mod torque_flags {
    /// The controller stepped this tick (otherwise the terms are the last
    /// step's and the command is held: enabling, a stale wheel sample).
    pub const STEPPED: u32 = 1 << 0;
    /// `tau_measured` is the torque the drive reported (otherwise it is the
    /// motor constant times the measured current).
    pub const MEASURED_BY_DRIVE: u32 = 1 << 1;
    /// The envelope clipped the demand to a torque limit.
    pub const SATURATED: u32 = 1 << 2;
    /// The envelope's slew limit clipped the change.
    pub const SLEW_LIMITED: u32 = 1 << 3;
    /// The envelope is ramping the torque to zero.
    pub const RAMPING: u32 = 1 << 4;
    /// The hand-torque observer reads the driver's hands off the wheel
    /// (`sbw_control::hand_torque`).
    pub const HANDS_OFF: u32 = 1 << 5;
    /// The `rack_force` law is in force: `tau_demand` is its total and the
    /// `tau_rack*`, `tau_friction` and `tau_return` fields are its terms;
    /// the eq. (24) fields are the paper law's, computed alongside and not
    /// in force. Clear: the `paper` law, whose total `tau_demand` equals
    /// `tau_total`, and whose `rack_force` fields are 0.
    pub const RACK_FORCE_LAW: u32 = 1 << 6;
    /// The `reference_model` law is in force: `tau_demand` is its total
    /// (the rendered EPS column's torsion-bar torque); the eq. (24) fields
    /// are the paper law's, computed alongside and not in force, and the
    /// `rack_force` fields are 0.
    pub const REFERENCE_MODEL_LAW: u32 = 1 << 7;
}

/// Bits of [`AngleSample::flags`].
pub mod angle_flags {
    /// `yaw_rate`, `sideslip` and `sat_plant` are the simulated plant's
    /// true values (the daemon runs on the simulated front axle); without
    /// this bit they are NaN: nothing on a bench measures them.
    pub const PLANT_TRUTH: u32 = 1 << 0;
    /// `road_wheel_angle_sensor` holds a sensor reading (otherwise NaN).
    pub const ROAD_WHEEL_SENSOR: u32 = 1 << 1;
    /// The front-axle sample was fresh this tick.
    pub const AXLE_FRESH: u32 = 1 << 2;
}

message! {
    /// The torque stream, every tick: every term of eq. (24), the envelope's
    /// output, what was sent and what the motor measured.
    pub struct TorqueSample : "sbw::TorqueSample.v4" {
        /// [`VERSION`].
        pub version: u32,
        /// [`torque_flags`].
        pub flags: u32,
        /// Tick number.
        pub tick: u64,
        /// The tick's wake time on the loop's clock, ns (`CLOCK_MONOTONIC`
        /// on the real clock; simulated time with `--sim-clock`).
        pub timestamp_ns: u64,
        /// `CLOCK_MONOTONIC` when the sample was published, ns.
        pub published_ns: u64,
        /// tau_map, eqs. (25)-(26), Nm.
        pub tau_map: f64,
        /// tau_sm, eq. (28), from the filtered steering-wheel current, Nm.
        pub tau_sm: f64,
        /// tau_fm, eq. (27), from the filtered front-axle current, Nm.
        pub tau_fm: f64,
        /// Signed RMS of the three, Nm.
        pub tau_rms: f64,
        /// tau_inertia, eq. (30), Nm.
        pub tau_inertia: f64,
        /// tau_damp, eq. (29), Nm.
        pub tau_damp: f64,
        /// k_feel in force.
        pub k_feel: f64,
        /// tau_total, eq. (24), before the envelope, Nm.
        pub tau_total: f64,
        /// The envelope's output: the commanded motor torque, Nm.
        pub tau_command: f64,
        /// The measured motor torque, Nm (see `MEASURED_BY_DRIVE`).
        pub tau_measured: f64,
        /// Measured steering-wheel motor current (Iq), A.
        pub wheel_current: f64,
        /// Steering-wheel motor voltage (voltage actuation; 0 otherwise), V.
        pub wheel_voltage: f64,
        /// The driver's hand torque, the hand-torque observer's estimate,
        /// Nm (positive turns the wheel positive; see `HANDS_OFF`).
        pub hand_torque: f64,
        /// The law in force's total before the envelope, Nm (`tau_total`
        /// under `paper`; see `RACK_FORCE_LAW`).
        pub tau_demand: f64,
        /// `rack_force` law: the rack force referred to the wheel, times
        /// its gain, Nm.
        pub tau_rack: f64,
        /// `rack_force` law: its linear-on-centre map, Nm.
        pub tau_rack_map: f64,
        /// `rack_force` law: its steering-wheel damping, Nm.
        pub tau_rack_damp: f64,
        /// `rack_force` law: its friction feel, Nm.
        pub tau_friction: f64,
        /// `rack_force` law: its active return, Nm.
        pub tau_return: f64,
    }
}

message! {
    /// The angle stream, every tick.
    pub struct AngleSample : "sbw::AngleSample.v4" {
        /// [`VERSION`].
        pub version: u32,
        /// [`angle_flags`].
        pub flags: u32,
        /// Tick number.
        pub tick: u64,
        /// The tick's wake time on the loop's clock, ns.
        pub timestamp_ns: u64,
        /// `CLOCK_MONOTONIC` when the sample was published, ns.
        pub published_ns: u64,
        /// Steering-wheel angle from the encoder, rad.
        pub steering_angle: f64,
        /// Steering-wheel rate, the drive's estimate, rad/s.
        pub steering_rate: f64,
        /// Front-axle motor angle from its encoder, rad (pinion side).
        pub axle_motor_angle: f64,
        /// Front-axle motor rate, the drive's estimate, rad/s.
        pub axle_motor_rate: f64,
        /// Road-wheel angle target (steering angle / ratio), rad.
        pub road_wheel_target: f64,
        /// Road-wheel angle, the observer's estimate, rad.
        pub road_wheel_angle: f64,
        /// Road-wheel angle sensor, rad (NaN without one).
        pub road_wheel_angle_sensor: f64,
        /// Yaw rate, rad/s (see `PLANT_TRUTH`).
        pub yaw_rate: f64,
        /// Sideslip at the centre of gravity, rad (see `PLANT_TRUTH`).
        pub sideslip: f64,
        /// Vehicle speed, km/h.
        pub speed_kmh: f64,
        /// Self-aligning torque, the observer's road-torque estimate, Nm
        /// about the kingpins.
        pub sat_estimate: f64,
        /// Self-aligning torque of the simulated plant, Nm (see
        /// `PLANT_TRUTH`).
        pub sat_plant: f64,
    }
}

/// Bits of [`StatusSample::flags`].
pub mod status_flags {
    /// The run is being logged to MCAP (`[log] enabled` or `--log`).
    pub const LOGGING: u32 = 1 << 0;
    /// Logging was asked for and stopped on an error (an unwritable
    /// directory, a full disk): control goes on without a log.
    pub const LOG_STOPPED: u32 = 1 << 1;
    /// The hand-torque observer reads the driver's hands off the wheel
    /// (at the status sample's tick).
    pub const HANDS_OFF: u32 = 1 << 2;
}

/// Engine states, as numbers in [`StatusSample::state`] (the names are
/// `sbw_hil::engine::State::name`'s; a test in sbw-hil checks they agree).
pub const STATE_NAMES: [&str; 6] = ["init", "enabling", "active", "fault", "stopping", "stopped"];

/// Sample health, as numbers in [`StatusSample::wheel_health`].
pub const HEALTH_NAMES: [&str; 4] = ["fresh", "stale", "lost", "drive_fault"];

message! {
    /// The status stream: at a lower rate (`[telemetry] status_every_ms`)
    /// and at every state change.
    pub struct StatusSample : "sbw::StatusSample.v4" {
        /// [`VERSION`].
        pub version: u32,
        /// Engine state ([`STATE_NAMES`]).
        pub state: u32,
        /// Tick number.
        pub tick: u64,
        /// The tick's wake time on the loop's clock, ns.
        pub timestamp_ns: u64,
        /// `CLOCK_MONOTONIC` when the sample was published, ns.
        pub published_ns: u64,
        /// Why the engine left `active` (docs/telemetry.md lists the codes;
        /// 0: it has not).
        pub reason: u32,
        /// A detail of the reason: the controller's fault bits, or a drive's
        /// error code.
        pub reason_detail: u32,
        /// Steering-wheel sample health ([`HEALTH_NAMES`]).
        pub wheel_health: u32,
        /// Front-axle sample health ([`HEALTH_NAMES`]).
        pub axle_health: u32,
        /// The controller design in force (0 at start, +1 per applied
        /// tuning change).
        pub design_generation: u32,
        /// The controller's latched fault bits.
        pub faults: u32,
        /// [`status_flags`]: the MCAP log's state and the hands-off state.
        pub flags: u32,
        /// Log files opened so far (1 at start, +1 per rotation; 0 without
        /// a log).
        pub log_files: u32,
        /// Ticks run.
        pub ticks: u64,
        /// Controller steps.
        pub steps: u64,
        /// Deadlines skipped after late wake-ups.
        pub skipped: u64,
        /// Overruns.
        pub overruns: u64,
        /// Ticks with a stale steering-wheel sample.
        pub wheel_stale: u64,
        /// Ticks with a stale front-axle sample.
        pub axle_stale: u64,
        /// Records the loop could not queue for the publisher (its queue
        /// full: the publisher thread behind).
        pub records_dropped: u64,
        /// Samples the publisher could not send (loan or send failed; 0 in
        /// an MCAP log).
        pub publish_failed: u64,
        /// Records the loop could not queue for the log's thread (its
        /// queue full: the writer behind); the log lacks them.
        pub log_dropped: u64,
        /// Wake-up latency past the deadline, p50, ns.
        pub latency_p50_ns: u64,
        /// Latency p99, ns.
        pub latency_p99_ns: u64,
        /// Latency maximum, ns.
        pub latency_max_ns: u64,
        /// Tick compute time p50, ns.
        pub compute_p50_ns: u64,
        /// Compute p99, ns.
        pub compute_p99_ns: u64,
        /// Compute maximum, ns.
        pub compute_max_ns: u64,
    }
}

/// The services of one daemon instance, under its prefix
/// (`[telemetry] prefix`, `sbw/<instance>`): `<prefix>/<suffix>`.
pub mod service {
    /// Publish-subscribe, [`crate::TorqueSample`], every tick.
    pub const TORQUE: &str = "torque";
    /// Publish-subscribe, [`crate::AngleSample`], every tick.
    pub const ANGLE: &str = "angle";
    /// Publish-subscribe, [`crate::StatusSample`].
    pub const STATUS: &str = "status";
    /// Event: state changes and faults ([`crate::event`]).
    pub const EVENTS: &str = "events";
    /// Event: "new samples" after each batch, for event-driven subscribers.
    pub const SAMPLES: &str = "samples";

    /// Every subscriber's buffer, samples: 1 s at 1 kHz is far more than a
    /// subscriber should lag; with safe overflow the oldest is overwritten.
    pub const SUBSCRIBER_BUFFER: usize = 1024;
    /// Samples a late subscriber receives on connecting.
    pub const HISTORY: usize = 1;
    /// Subscribers per stream.
    pub const MAX_SUBSCRIBERS: usize = 16;
    /// Publishers per stream (the daemon).
    pub const MAX_PUBLISHERS: usize = 1;
    /// Nodes per service (the daemon and its subscribers).
    pub const MAX_NODES: usize = 20;
    /// Listeners per event service.
    pub const MAX_LISTENERS: usize = 16;
    /// Notifiers per event service.
    pub const MAX_NOTIFIERS: usize = 1;
    /// The largest event id used ([`crate::event`]).
    pub const EVENT_ID_MAX: usize = 4095;
}

/// Event ids of the `events` service.
pub mod event {
    /// A state change to state `s` ([`crate::STATE_NAMES`]) is
    /// `STATE_BASE + s`.
    pub const STATE_BASE: usize = 16;
    /// A fault with reason code `r` is `FAULT_BASE + r`.
    pub const FAULT_BASE: usize = 256;
    /// Published on the `samples` service after each batch.
    pub const NEW_SAMPLES: usize = 1;
    /// On the `events` service: a live-tuning change was applied (the
    /// status stream's `design_generation` says which).
    pub const RETUNED: usize = 2;
}

/// The header every stream sample starts with (the tuning messages have
/// none): its tick, the tick's wake time and when it was published.
pub trait Stamped {
    /// Tick number.
    fn tick(&self) -> u64;
    /// The tick's wake time on the loop's clock, ns.
    fn timestamp_ns(&self) -> u64;
    /// `CLOCK_MONOTONIC` when it was published, ns.
    fn published_ns(&self) -> u64;
}

macro_rules! stamped {
    ($($t:ty),*) => {$(
        impl Stamped for $t {
            fn tick(&self) -> u64 {
                self.tick
            }
            fn timestamp_ns(&self) -> u64 {
                self.timestamp_ns
            }
            fn published_ns(&self) -> u64 {
                self.published_ns
            }
        }
    )*};
}

stamped!(TorqueSample, AngleSample, StatusSample);

/// Every stream message, for tests and documentation.
pub const STREAMS: [(&str, &str, &[Field], usize); 3] = [
    (
        service::TORQUE,
        TorqueSample::TYPE_NAME,
        TorqueSample::FIELDS,
        TorqueSample::SIZE,
    ),
    (
        service::ANGLE,
        AngleSample::TYPE_NAME,
        AngleSample::FIELDS,
        AngleSample::SIZE,
    ),
    (
        service::STATUS,
        StatusSample::TYPE_NAME,
        StatusSample::FIELDS,
        StatusSample::SIZE,
    ),
];

/// A zeroed sample with the version set.
macro_rules! zeroed_default {
    ($($t:ident),*) => {$(
        impl Default for $t {
            fn default() -> Self {
                let mut s: $t = $t::ZERO;
                s.version = VERSION;
                s
            }
        }
    )*};
}

impl TorqueSample {
    const ZERO: TorqueSample = TorqueSample {
        version: 0,
        flags: 0,
        tick: 0,
        timestamp_ns: 0,
        published_ns: 0,
        tau_map: 0.0,
        tau_sm: 0.0,
        tau_fm: 0.0,
        tau_rms: 0.0,
        tau_inertia: 0.0,
        tau_damp: 0.0,
        k_feel: 0.0,
        tau_total: 0.0,
        tau_command: 0.0,
        tau_measured: 0.0,
        wheel_current: 0.0,
        wheel_voltage: 0.0,
        hand_torque: 0.0,
        tau_demand: 0.0,
        tau_rack: 0.0,
        tau_rack_map: 0.0,
        tau_rack_damp: 0.0,
        tau_friction: 0.0,
        tau_return: 0.0,
    };
}

impl AngleSample {
    const ZERO: AngleSample = AngleSample {
        version: 0,
        flags: 0,
        tick: 0,
        timestamp_ns: 0,
        published_ns: 0,
        steering_angle: 0.0,
        steering_rate: 0.0,
        axle_motor_angle: 0.0,
        axle_motor_rate: 0.0,
        road_wheel_target: 0.0,
        road_wheel_angle: 0.0,
        road_wheel_angle_sensor: f64::NAN,
        yaw_rate: f64::NAN,
        sideslip: f64::NAN,
        speed_kmh: 0.0,
        sat_estimate: 0.0,
        sat_plant: f64::NAN,
    };
}

impl StatusSample {
    const ZERO: StatusSample = StatusSample {
        version: 0,
        state: 0,
        tick: 0,
        timestamp_ns: 0,
        published_ns: 0,
        reason: 0,
        reason_detail: 0,
        wheel_health: 0,
        axle_health: 0,
        design_generation: 0,
        faults: 0,
        flags: 0,
        log_files: 0,
        ticks: 0,
        steps: 0,
        skipped: 0,
        overruns: 0,
        wheel_stale: 0,
        axle_stale: 0,
        records_dropped: 0,
        publish_failed: 0,
        log_dropped: 0,
        latency_p50_ns: 0,
        latency_p99_ns: 0,
        latency_max_ns: 0,
        compute_p50_ns: 0,
        compute_p99_ns: 0,
        compute_max_ns: 0,
    };
}

zeroed_default!(TorqueSample, AngleSample, StatusSample);

pub mod tune;

#[cfg(test)]
mod tests {
    use super::*;

    fn tiles(fields: &[Field], size: usize) {
        let mut at = 0;
        for f in fields {
            assert_eq!(f.offset, at, "{}: padding before it", f.name);
            at += f.size;
        }
        assert_eq!(at, size, "padding at the end");
        // the common header
        let names: [&str; 3] = [fields[0].name, fields[2].name, fields[3].name];
        assert_eq!(names, ["version", "tick", "timestamp_ns"]);
        assert_eq!(fields[4].name, "published_ns");
    }

    #[test]
    fn the_fields_tile_every_message_without_padding() {
        for (_, _, fields, size) in STREAMS {
            tiles(fields, size);
        }
    }

    #[test]
    fn defaults_carry_the_version_and_type_names_carry_it_too() {
        assert_eq!(TorqueSample::default().version, VERSION);
        assert_eq!(AngleSample::default().version, VERSION);
        assert_eq!(StatusSample::default().version, VERSION);
        for (_, name, _, _) in STREAMS {
            let v = name.rsplit_once(".v").map(|(_, v)| v);
            assert_eq!(
                v,
                Some("4"),
                "{name}: bump the type names' .vN with VERSION"
            );
            assert_eq!(
                v.and_then(|v| v.parse::<u32>().ok()),
                Some(VERSION),
                "{name}"
            );
        }
        assert!(AngleSample::default().yaw_rate.is_nan());
    }
}
