"""Wire format of hiprehab's shared-memory services (docs/SHM.md section 4), repr(C), host byte
order: ctypes mirrors of the Rust types of shm-types, the service names and the QoS of
shm-types/src/qos.rs.

The layout is the protocol. It is asserted at import (sizes, alignments, key offsets) and
compared field by field with the Rust types by `cargo test -p hiprehab-planner --test
python_layout` (every field's offset and size from :func:`layout` against Rust's
``offset_of!``), so a field that moves in either language fails a test.
"""

from __future__ import annotations

import ctypes as C

PROTOCOL_VERSION = 1
SERVICE_POSE_SETPOINT = "hiprehab/pose_setpoint"
SERVICE_TELEMETRY = "hiprehab/telemetry"
LEG_RIGHT, LEG_LEFT = 0, 1
LEG_MASK_RIGHT, LEG_MASK_LEFT, LEG_MASK_BOTH = 0x01, 0x02, 0x03
STATE_NAMES = {0: "disabled", 1: "enabled", 2: "fault", 3: "estop"}
STATE_ENABLED = 1
FAULT_NAMES = [
    "FeedbackStale", "MotorIoDead", "JointLimit", "PoseLimit", "TrackingError", "Overvoltage",
    "Undervoltage", "Overcurrent", "VelocityLimit", "FkFailure", "IkFailure", "Singularity",
    "SetpointInvalid", "SetpointStale", "BusFault", "MotorFault", "DeadlineMiss",
    "ConfigMismatch", "EStop", "Internal",
]


class LegPose(C.Structure):
    """hiprehab::v1::LegPose, 48 bytes."""

    _fields_ = [("angle_rad", C.c_double * 3), ("rate_rad_s", C.c_double * 3)]

    @staticmethod
    def type_name() -> str:
        return "hiprehab::v1::LegPose"


class PoseSetpoint(C.Structure):
    """hiprehab::v1::PoseSetpoint, 120 bytes, align 8: planner -> daemon."""

    _fields_ = [
        ("sequence", C.c_uint64),       # +1 per sample, above the daemon's last accepted
        ("timestamp_ns", C.c_uint64),   # CLOCK_MONOTONIC ns, non-zero
        ("leg_mask", C.c_uint8),        # 0x01 right, 0x02 left
        ("_reserved0", C.c_uint8 * 7),  # zero
        ("legs", LegPose * 2),          # index 0 right, 1 left
    ]

    @staticmethod
    def type_name() -> str:
        # What the iceoryx2 binding compares with the Rust #[type_name(...)].
        return "hiprehab::v1::PoseSetpoint"


class Counters(C.Structure):
    _fields_ = [(n, C.c_uint64) for n in (
        "cycles", "deadline_misses", "overruns", "rejected_setpoints", "stale_feedback",
        "accepted_setpoints", "feedback_received", "fault_events")]


class BusCounters(C.Structure):
    _fields_ = [(n, C.c_uint32) for n in (
        "rx_errors", "tx_errors", "crc_errors", "dropped_frames", "bus_off_count", "_reserved0")]


class LegTelemetry(C.Structure):
    _fields_ = [
        ("pose_ref_rad", C.c_double * 3),
        ("pose_ref_rate_rad_s", C.c_double * 3),
        ("pose_fk_rad", C.c_double * 3),
        ("jacobian_condition", C.c_double),
        ("fk_iterations", C.c_uint32),
        ("_reserved0", C.c_uint32),
    ]


class MotorTelemetry(C.Structure):
    _fields_ = [(n, C.c_double) for n in (
        "ref_rad", "ref_vel_rad_s", "meas_rad", "meas_vel_rad_s", "e_rad", "edot_rad_s",
        "kp_v_per_rad", "kd_v_per_rad_s", "u_v", "u_unsat_v", "u_ff_v", "i2t_frac",
        "current_limit_a", "current_a")] + [
        ("status", C.c_uint32), ("fault", C.c_uint32)]


class Telemetry(C.Structure):
    """hiprehab::v1::Telemetry, 1088 bytes, align 8: daemon -> everyone, 1 kHz."""

    _fields_ = [(n, C.c_uint64) for n in (
        "cycle", "timestamp_ns", "setpoint_sequence", "setpoint_timestamp_ns", "feedback_cycle",
        "feedback_timestamp_ns", "wake_latency_ns", "compute_ns", "round_trip_ns",
        "feedback_age_ns")] + [
        ("supply_voltage_v", C.c_double),
        ("fault_bits", C.c_uint32),
        ("state", C.c_uint8),
        ("leg_mask", C.c_uint8),
        ("motor_count", C.c_uint8),
        ("_reserved0", C.c_uint8),
        ("warning_bits", C.c_uint32),
        ("_reserved1", C.c_uint32),
        ("counters", Counters),
        ("bus", BusCounters),
        ("legs", LegTelemetry * 2),
        ("motors", MotorTelemetry * 6),
    ]

    @staticmethod
    def type_name() -> str:
        return "hiprehab::v1::Telemetry"


# The layout is the protocol: fail at import rather than misread bytes.
assert C.sizeof(LegPose) == 48 and C.alignment(LegPose) == 8
assert C.sizeof(PoseSetpoint) == 120 and C.alignment(PoseSetpoint) == 8
assert (PoseSetpoint.sequence.offset, PoseSetpoint.timestamp_ns.offset, PoseSetpoint.leg_mask.offset,
        PoseSetpoint._reserved0.offset, PoseSetpoint.legs.offset) == (0, 8, 16, 17, 24)
assert LegPose.rate_rad_s.offset == 24
assert C.sizeof(Counters) == 64 and C.sizeof(BusCounters) == 24
assert C.sizeof(LegTelemetry) == 88 and C.sizeof(MotorTelemetry) == 120
assert C.sizeof(Telemetry) == 1088 and C.alignment(Telemetry) == 8
assert (Telemetry.setpoint_sequence.offset, Telemetry.fault_bits.offset, Telemetry.state.offset,
        Telemetry.leg_mask.offset, Telemetry.counters.offset, Telemetry.bus.offset,
        Telemetry.legs.offset, Telemetry.motors.offset) == (16, 88, 92, 93, 104, 168, 192, 368)

# QoS of shm-types/src/qos.rs: every process must open a service with identical settings.
QOS_POSE_SETPOINT = dict(max_publishers=1, max_subscribers=8, max_nodes=16, history_size=0,
                         subscriber_max_buffer_size=4, subscriber_max_borrowed_samples=2,
                         enable_safe_overflow=True, publisher_max_loaned_samples=2)
QOS_TELEMETRY = dict(max_publishers=1, max_subscribers=8, max_nodes=16, history_size=0,
                     subscriber_max_buffer_size=512, subscriber_max_borrowed_samples=4,
                     enable_safe_overflow=True, publisher_max_loaned_samples=2)
ENV_PREFIX, ENV_ROOT, DEFAULT_PREFIX = "HIPREHAB_IOX2_PREFIX", "HIPREHAB_IOX2_ROOT", "hiprehab_"
MAX_ROOT_AND_PREFIX_LEN = 62

EXIT_OK, EXIT_RUNTIME, EXIT_REFUSED, EXIT_BUSY, EXIT_NOT_ENABLED, EXIT_DAEMON = 0, 1, 2, 3, 4, 5
AXES = {"x": 0, "y": 1, "z": 2}
AXIS_NAMES = ["alpha (x)", "beta (y)", "gamma (z)"]


def fault_names(bits: int) -> str:
    """'|'-joined names of the fault bits (shm-types codes.rs), 'none' for 0."""
    names = [n for i, n in enumerate(FAULT_NAMES) if bits & (1 << i)]
    if bits & ~((1 << len(FAULT_NAMES)) - 1):
        names.append("Unknown")
    return "|".join(names) or "none"


def _fields(struct, prefix=""):
    """{field path: (offset, size)} of a ctypes Structure, arrays of structures element by element."""
    out = {}
    for name, ctype in struct._fields_:
        f = getattr(struct, name)
        path = prefix + name
        out[path] = (f.offset, f.size)
        if hasattr(ctype, "_length_") and isinstance(ctype._type_, type) and issubclass(ctype._type_, C.Structure):
            el = ctype._type_
            for i in range(ctype._length_):
                for p, (o, s) in _fields(el, f"{path}[{i}].").items():
                    out[p] = (f.offset + i * C.sizeof(el) + o, s)
        elif isinstance(ctype, type) and issubclass(ctype, C.Structure):
            for p, (o, s) in _fields(ctype, path + ".").items():
                out[p] = (f.offset + o, s)
    return out


def layout() -> dict:
    """Size, alignment and every field's (offset, size) of the mirrored types, for the
    cross-language layout test."""
    return {t.type_name(): {"size": C.sizeof(t), "align": C.alignment(t), "fields": _fields(t)}
            for t in (LegPose, PoseSetpoint, Telemetry)}
