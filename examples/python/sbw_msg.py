"""ctypes mirror of the Rust crate `sbw_msg` (crates/sbw-msg/src/lib.rs): the
three stream layouts of an `sbw` daemon and the iceoryx2 service settings
every port must request (docs/telemetry.md). A test
(crates/sbw-cli/tests/telemetry.rs) compares this file with the Rust
tables field by field: names, offsets, sizes, total size. Change both
together, and bump VERSION (and the type names' .vN) with any change.
"""

import ctypes

VERSION = 4

# <prefix>/<suffix>
TORQUE = "torque"
ANGLE = "angle"
STATUS = "status"
EVENTS = "events"
SAMPLES = "samples"

# sbw_msg::service: both ends must request these, or opening fails
SUBSCRIBER_BUFFER = 1024
HISTORY = 1
MAX_SUBSCRIBERS = 16
MAX_PUBLISHERS = 1
MAX_NODES = 20
MAX_LISTENERS = 16
MAX_NOTIFIERS = 1
EVENT_ID_MAX = 4095

# sbw_msg::event
STATE_BASE = 16
FAULT_BASE = 256
NEW_SAMPLES = 1

STATE_NAMES = ["init", "enabling", "active", "fault", "stopping", "stopped"]
HEALTH_NAMES = ["fresh", "stale", "lost", "drive_fault"]

# bits of TorqueSample.flags
STEPPED = 1 << 0
MEASURED_BY_DRIVE = 1 << 1
SATURATED = 1 << 2
SLEW_LIMITED = 1 << 3
RAMPING = 1 << 4
HANDS_OFF = 1 << 5
RACK_FORCE_LAW = 1 << 6
REFERENCE_MODEL_LAW = 1 << 7
# bits of AngleSample.flags
PLANT_TRUTH = 1 << 0
ROAD_WHEEL_SENSOR = 1 << 1
AXLE_FRESH = 1 << 2
# bits of StatusSample.flags
LOGGING = 1 << 0
LOG_STOPPED = 1 << 1
STATUS_HANDS_OFF = 1 << 2  # status_flags::HANDS_OFF


class TorqueSample(ctypes.Structure):
    """`sbw_msg::TorqueSample` on `<prefix>/torque` (184 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("tick", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
        ("tau_map", ctypes.c_double),
        ("tau_sm", ctypes.c_double),
        ("tau_fm", ctypes.c_double),
        ("tau_rms", ctypes.c_double),
        ("tau_inertia", ctypes.c_double),
        ("tau_damp", ctypes.c_double),
        ("k_feel", ctypes.c_double),
        ("tau_total", ctypes.c_double),
        ("tau_command", ctypes.c_double),
        ("tau_measured", ctypes.c_double),
        ("wheel_current", ctypes.c_double),
        ("wheel_voltage", ctypes.c_double),
        ("hand_torque", ctypes.c_double),
        ("tau_demand", ctypes.c_double),
        ("tau_rack", ctypes.c_double),
        ("tau_rack_map", ctypes.c_double),
        ("tau_rack_damp", ctypes.c_double),
        ("tau_friction", ctypes.c_double),
        ("tau_return", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        """The Rust type name iceoryx2 matches (`TYPE_NAME`)."""
        return "sbw::TorqueSample.v4"


class AngleSample(ctypes.Structure):
    """`sbw_msg::AngleSample` on `<prefix>/angle` (128 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("tick", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
        ("steering_angle", ctypes.c_double),
        ("steering_rate", ctypes.c_double),
        ("axle_motor_angle", ctypes.c_double),
        ("axle_motor_rate", ctypes.c_double),
        ("road_wheel_target", ctypes.c_double),
        ("road_wheel_angle", ctypes.c_double),
        ("road_wheel_angle_sensor", ctypes.c_double),
        ("yaw_rate", ctypes.c_double),
        ("sideslip", ctypes.c_double),
        ("speed_kmh", ctypes.c_double),
        ("sat_estimate", ctypes.c_double),
        ("sat_plant", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        """The Rust type name iceoryx2 matches (`TYPE_NAME`)."""
        return "sbw::AngleSample.v4"


class StatusSample(ctypes.Structure):
    """`sbw_msg::StatusSample` on `<prefix>/status` (184 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("state", ctypes.c_uint32),
        ("tick", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
        ("reason", ctypes.c_uint32),
        ("reason_detail", ctypes.c_uint32),
        ("wheel_health", ctypes.c_uint32),
        ("axle_health", ctypes.c_uint32),
        ("design_generation", ctypes.c_uint32),
        ("faults", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("log_files", ctypes.c_uint32),
        ("ticks", ctypes.c_uint64),
        ("steps", ctypes.c_uint64),
        ("skipped", ctypes.c_uint64),
        ("overruns", ctypes.c_uint64),
        ("wheel_stale", ctypes.c_uint64),
        ("axle_stale", ctypes.c_uint64),
        ("records_dropped", ctypes.c_uint64),
        ("publish_failed", ctypes.c_uint64),
        ("log_dropped", ctypes.c_uint64),
        ("latency_p50_ns", ctypes.c_uint64),
        ("latency_p99_ns", ctypes.c_uint64),
        ("latency_max_ns", ctypes.c_uint64),
        ("compute_p50_ns", ctypes.c_uint64),
        ("compute_p99_ns", ctypes.c_uint64),
        ("compute_max_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """The Rust type name iceoryx2 matches (`TYPE_NAME`)."""
        return "sbw::StatusSample.v4"


STREAMS = {TORQUE: TorqueSample, ANGLE: AngleSample, STATUS: StatusSample}


def open_stream(node, iox2, prefix, suffix):
    """The publish-subscribe service `<prefix>/<suffix>`, opened or created
    with sbw_msg::service's settings."""
    return (
        node.service_builder(iox2.ServiceName.new(f"{prefix}/{suffix}"))
        .publish_subscribe(STREAMS[suffix])
        .enable_safe_overflow(True)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .history_size(HISTORY)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
    )


def open_events(node, iox2, prefix, suffix):
    """The event service `<prefix>/<suffix>` (EVENTS or SAMPLES)."""
    return (
        node.service_builder(iox2.ServiceName.new(f"{prefix}/{suffix}"))
        .event()
        .max_listeners(MAX_LISTENERS)
        .max_notifiers(MAX_NOTIFIERS)
        .max_nodes(MAX_NODES)
        .event_id_max_value(EVENT_ID_MAX)
        .open_or_create()
    )
