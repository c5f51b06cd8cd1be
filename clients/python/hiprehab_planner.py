#!/usr/bin/env python3
"""hiprehab Python planner: a per-axis sine exercise streamed to hiprehabd as PoseSetpoint.

An external planner in Python over the `iceoryx2` package from PyPI (pinned in
requirements.txt to the version of the Rust crate, 0.10.0). It speaks the protocol of
docs/SETPOINT_API.md exactly: the ctypes structs below mirror the Rust repr(C) layout byte for
byte (asserted at import), carry the same iceoryx2 type names ("hiprehab::v1::PoseSetpoint",
"hiprehab::v1::Telemetry"), and the services are opened with the QoS of shm-types/src/qos.rs
in the domain of $HIPREHAB_IOX2_PREFIX / $HIPREHAB_IOX2_ROOT, like every Rust process.

What it does (the same steps as the Rust hiprehab-planner, for one exercise):
  1. build the plan: a minimum-jerk approach from the robot's pose to --center-deg, then
     A*sin(2*pi*f*t + phase) on --axis with minimum-jerk amplitude ramps, about the centre;
  2. check it against [limits] of --config (range of motion, rate, acceleration, change per
     setpoint; this planner has no kinematics, the daemon checks the joints) -> exit 2;
  3. wait until telemetry says Enabled (--wait-enabled-s), take each leg's reference pose,
     continue the daemon's setpoint sequence, stream at --rate-hz on an absolute grid;
  4. SIGINT/SIGTERM: slow the plan's clock to a standstill (minimum-jerk, >= 0.5 s), exit
     130/143; daemon leaves Enabled / telemetry lost: exit 5;
  5. after a stall (our gap between setpoints > 0.8 x setpoint_hold_s, a rejection, or the
     daemon's accepted sequence not following) re-enter as docs/SETPOINT_API.md section 7 says:
     stop sending until the daemon's stream is stale and its reference at rest, then a new
     stream from that reference: minimum-jerk re-approach to where the plan's clock paused (the
     last setpoint sent), the clock ramped up from standstill, the rest of the plan (Reentry;
     the Rust planner's Plan::reentry). 3 streams in a row of which nothing was accepted: exit 5.

    python3 hiprehab_planner.py --axis x --amp-deg 10 --freq-hz 0.5 --cycles 3
    python3 hiprehab_planner.py --check --axis y --amp-deg 30 --freq-hz 1 --cycles 5

Exit codes: 0 done, 1 runtime error, 2 invalid input / limit violation, 3 another setpoint
publisher exists, 4 not Enabled in time, 5 daemon left Enabled or stopped accepting,
130/143 stopped by SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import ctypes as C
import math
import os
import signal
import sys
import time

# ----------------------------------------------------------------------------------------------
# Wire format (docs/SHM.md section 4), repr(C), host byte order
# ----------------------------------------------------------------------------------------------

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


class PlannerError(Exception):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def fault_names(bits: int) -> str:
    names = [n for i, n in enumerate(FAULT_NAMES) if bits & (1 << i)]
    if bits & ~((1 << len(FAULT_NAMES)) - 1):
        names.append("Unknown")
    return "|".join(names) or "none"


def now_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


# ----------------------------------------------------------------------------------------------
# Trajectory: pure functions of t -> (pos, vel, acc) per axis, rad
# ----------------------------------------------------------------------------------------------

def min_jerk(x: float):
    """s(x) = 10x^3 - 15x^4 + 6x^5 and its first two derivatives, x clamped to [0, 1]."""
    x = min(max(x, 0.0), 1.0)
    return (x ** 3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2, 60 * x * (1 - 3 * x + 2 * x * x))


class Move:
    """Minimum-jerk move a -> b over duration_s, at rest at both ends."""

    def __init__(self, a, b, duration_s):
        self.a, self.b, self.duration_s = list(a), list(b), duration_s

    def sample(self, t):
        s, ds, dds = min_jerk(t / self.duration_s)
        d = [self.b[k] - self.a[k] for k in range(3)]
        T = self.duration_s
        return ([self.a[k] + d[k] * s for k in range(3)], [d[k] * ds / T for k in range(3)],
                [d[k] * dds / (T * T) for k in range(3)])


class SineExercise:
    """center + e(t) * A * sin(2 pi f t + phase) on one axis; e: min-jerk ramps 0 -> 1 -> 0."""

    def __init__(self, center, axis, amp_rad, freq_hz, cycles, ramp_s, phase_rad):
        self.center, self.axis, self.amp, self.w = list(center), axis, amp_rad, 2 * math.pi * freq_hz
        self.phase, self.ramp, self.body = phase_rad, ramp_s, cycles / freq_hz
        self.duration_s = 2 * ramp_s + self.body

    def envelope(self, t):
        r = self.ramp
        if t <= 0 or t >= self.duration_s:
            return 0.0, 0.0, 0.0
        if t < r:
            s, ds, dds = min_jerk(t / r)
            return s, ds / r, dds / (r * r)
        if t <= r + self.body:
            return 1.0, 0.0, 0.0
        s, ds, dds = min_jerk((t - r - self.body) / r)
        return 1 - s, -ds / r, -dds / (r * r)

    def sample(self, t):
        e, de, dde = self.envelope(t)
        ph = self.w * t + self.phase
        x, dx, ddx = self.amp * math.sin(ph), self.amp * self.w * math.cos(ph), -self.amp * self.w ** 2 * math.sin(ph)
        pos, vel, acc = list(self.center), [0.0] * 3, [0.0] * 3
        k = self.axis
        pos[k] += e * x
        vel[k] = de * x + e * dx
        acc[k] = dde * x + 2 * de * dx + e * ddx
        return pos, vel, acc


def mirrored(p):
    """Left leg: (alpha, -beta, -gamma), the same anatomical motion (docs/CONVENTIONS.md)."""
    return [p[0], -p[1], -p[2]]


class Plan:
    """Approach (per leg, one duration) then the exercise (mirrored for the left leg)."""

    def __init__(self, legs, current, exercise, approach_rate_rad_s, approach_min_s):
        self.legs, self.exercise = legs, exercise
        start = exercise.sample(0.0)[0]
        targets = {leg: (mirrored(start) if leg == LEG_LEFT else start) for leg in legs}
        dist = max(abs(targets[l][k] - current[l][k]) for l in legs for k in range(3))
        if dist > 1e-9:
            rate, accel = approach_rate_rad_s, 4.0 * approach_rate_rad_s
            T = max(approach_min_s, 1.875 * dist / rate, math.sqrt(5.7735026919 * dist / accel))
            self.approach = {l: Move(current[l], targets[l], T) for l in legs}
            self.approach_s = T
        else:
            self.approach, self.approach_s = None, 0.0
        self.duration_s = self.approach_s + exercise.duration_s

    def phase(self, t):
        return "approach" if t < self.approach_s else "exercise"

    def sample(self, t):
        """{leg: (pos, vel, acc)} at plan time t (clamped)."""
        t = min(max(t, 0.0), self.duration_s)
        if self.approach is not None and t < self.approach_s:
            return {l: self.approach[l].sample(t) for l in self.legs}
        p, v, a = self.exercise.sample(t - self.approach_s)
        return {l: ((mirrored(p), mirrored(v), mirrored(a)) if l == LEG_LEFT else (p, v, a)) for l in self.legs}


class StopRamp:
    """The plan's clock slowed to a standstill: ds/dtau = 1 - s_mj(tau/T)."""

    DURATIONS_S = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0)

    def __init__(self, plan, from_s, duration_s):
        self.plan, self.from_s, self.T = plan, from_s, duration_s

    def warp(self, tau):
        x = min(max(tau / self.T, 0.0), 1.0)
        s, ds, _ = min_jerk(x)
        return self.from_s + x * self.T - self.T * x ** 4 * (2.5 - 3 * x + x * x), 1 - s, -ds / self.T

    def sample(self, tau):
        s, sd, sdd = self.warp(tau)
        out = {}
        for l, (p, v, a) in self.plan.sample(s).items():
            out[l] = (p, [x * sd for x in v], [a[k] * sd * sd + v[k] * sdd for k in range(3)])
        return out

    @classmethod
    def choose(cls, plan, from_s, max_accel_rad_s2):
        for T in cls.DURATIONS_S:
            r = cls(plan, from_s, T)
            n = int(math.ceil(T / 0.001))
            if all(abs(a) <= max_accel_rad_s2 for i in range(n + 1) for (_, _, acc) in r.sample(T * i / n).values() for a in acc):
                return r
        return cls(plan, from_s, cls.DURATIONS_S[-1])


class Reentry:
    """Back onto `plan` after a stall: a minimum-jerk re-approach (one duration for all legs)
    from `current` (the daemon's reference at rest) to the plan's pose at `at_s`, then the
    plan's clock ramped up from standstill, ds/dtau = s_mj(tau/T), then the rest of the plan."""

    def __init__(self, plan, at_s, current, approach_rate_rad_s, approach_min_s, max_accel_rad_s2):
        self.plan, self.legs, self.at_s = plan, plan.legs, at_s
        target = {l: p for l, (p, _, _) in plan.sample(at_s).items()}
        dist = max(abs(target[l][k] - current[l][k]) for l in self.legs for k in range(3))
        rate, accel = approach_rate_rad_s, 4.0 * approach_rate_rad_s
        self.approach_s = max(approach_min_s, 1.875 * dist / rate, math.sqrt(5.7735026919 * dist / accel)) if dist > 1e-9 else 0.0
        self.approach = {l: Move(current[l], target[l], self.approach_s) for l in self.legs} if dist > 1e-9 else None
        self.T = StopRamp.DURATIONS_S[-1]
        for T in StopRamp.DURATIONS_S:  # the shortest ramp within the acceleration limit
            self.T = T
            n = int(math.ceil(T / 0.001))
            if all(abs(a) <= max_accel_rad_s2 for i in range(n + 1) for (_, _, acc) in self._ramp(T * i / n).values() for a in acc):
                break
        self.new_motion_s = self.approach_s + self.T
        self.duration_s = self.new_motion_s + max(0.0, plan.duration_s - (at_s + self.T / 2))

    def _ramp(self, tau):
        x = min(max(tau / self.T, 0.0), 1.0)
        s, ds, _ = min_jerk(x)
        t, sd, sdd = self.at_s + self.T * x ** 4 * (2.5 - 3 * x + x * x), s, ds / self.T
        return {l: (p, [x * sd for x in v], [a[k] * sd * sd + v[k] * sdd for k in range(3)]) for l, (p, v, a) in self.plan.sample(t).items()}

    def phase(self, t):
        if t < self.approach_s:
            return "re-approach"
        return "resume" if t < self.new_motion_s else self.plan.phase(self.at_s + self.T / 2 + t - self.new_motion_s)

    def sample(self, t):
        t = min(max(t, 0.0), self.duration_s)
        if self.approach is not None and t < self.approach_s:
            return {l: self.approach[l].sample(t) for l in self.legs}
        if t < self.new_motion_s:
            return self._ramp(t - self.approach_s)
        return self.plan.sample(self.at_s + self.T / 2 + t - self.new_motion_s)


# ----------------------------------------------------------------------------------------------
# Limits (the [limits] table of config/hiprehab.toml) and the pre-flight check
# ----------------------------------------------------------------------------------------------

DEFAULT_LIMITS = dict(alpha_deg=[-35.0, 35.0], beta_deg=[-35.0, 35.0], gamma_deg=[-35.0, 35.0],
                      max_rate_deg_s=250.0, max_accel_deg_s2=2500.0, setpoint_jump_deg=2.0)
GUARD = dict(rom_deg=0.05, rate_frac=0.005, accel_frac=0.005, step_frac=0.005)  # as the Rust planner


def load_config(path):
    """(limits dict, leg mask from robot.legs, daemon.setpoint_hold_s) of a hiprehab config."""
    limits, mask, hold_s = dict(DEFAULT_LIMITS), LEG_MASK_RIGHT, 0.1
    if path is None:
        return limits, mask, hold_s
    try:
        import tomllib
    except ImportError as e:  # Python < 3.11
        raise PlannerError(EXIT_REFUSED, f"--config needs Python >= 3.11 (tomllib): {e}")
    try:
        with open(path, "rb") as f:
            cfg = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise PlannerError(EXIT_REFUSED, f"config {path}: {e}")
    for key in DEFAULT_LIMITS:
        if key in cfg.get("limits", {}):
            limits[key] = cfg["limits"][key]
    legs = cfg.get("robot", {}).get("legs", ["right"])
    if not legs or any(l not in ("right", "left") for l in legs):
        raise PlannerError(EXIT_REFUSED, f"config {path}: robot.legs must be right and/or left, got {legs}")
    mask = sum(LEG_MASK_RIGHT if l == "right" else LEG_MASK_LEFT for l in set(legs))
    hold_s = float(cfg.get("daemon", {}).get("setpoint_hold_s", hold_s))
    return limits, mask, hold_s


def check_plan(plan, limits, rate_hz, leg_names):
    """Raise PlannerError(2) at the first violation; return a summary dict."""
    rom = [limits["alpha_deg"], limits["beta_deg"], limits["gamma_deg"]]
    rate_lim = limits["max_rate_deg_s"] * (1 - GUARD["rate_frac"])
    acc_lim = limits["max_accel_deg_s2"] * (1 - GUARD["accel_frac"])
    step_lim = limits["setpoint_jump_deg"] * (1 - GUARD["step_frac"])
    n = setpoint_count(plan.duration_s, rate_hz) - 1
    peak_rate, peak_acc = [0.0] * 3, [0.0] * 3
    prev = None

    def refuse(t, leg, what):
        raise PlannerError(EXIT_REFUSED, f"trajectory refused: at t = {t:.4f} s ({plan.phase(t)}, {leg_names[leg]} leg): {what}")

    for j in range(n * 10 + 1):  # 10x finer for accelerations
        tf = min(j / (rate_hz * 10), plan.duration_s)
        for leg, (_, _, acc) in plan.sample(tf).items():
            for k in range(3):
                a = abs(math.degrees(acc[k]))
                peak_acc[k] = max(peak_acc[k], a)
                if a > acc_lim:
                    refuse(tf, leg, f"{AXIS_NAMES[k]} acceleration {a:.1f} deg/s^2 exceeds {acc_lim:.1f} (limits.max_accel_deg_s2 = {limits['max_accel_deg_s2']} less the 0.5% guard)")
        if j % 10:
            continue
        t = min((j // 10) / rate_hz, plan.duration_s)
        smp = plan.sample(t)
        for leg, (pos, vel, _) in smp.items():
            for k in range(3):
                v = math.degrees(pos[k])
                lo, hi = rom[k][0] + GUARD["rom_deg"], rom[k][1] - GUARD["rom_deg"]
                if not lo <= v <= hi:
                    refuse(t, leg, f"{AXIS_NAMES[k]} = {v:.3f} deg outside the range of motion [{lo:.2f}, {hi:.2f}] deg (limits.{['alpha_deg', 'beta_deg', 'gamma_deg'][k]} = {rom[k]} less the {GUARD['rom_deg']} deg guard band)")
                r = abs(math.degrees(vel[k]))
                peak_rate[k] = max(peak_rate[k], r)
                if r > rate_lim:
                    refuse(t, leg, f"{AXIS_NAMES[k]} rate {r:.2f} deg/s exceeds {rate_lim:.2f} deg/s (limits.max_rate_deg_s = {limits['max_rate_deg_s']} less the 0.5% guard)")
                if prev is not None:
                    step = abs(math.degrees(pos[k] - prev[leg][0][k]))
                    if step > step_lim:
                        refuse(t, leg, f"{AXIS_NAMES[k]} changes by {step:.3f} deg between setpoints at {rate_hz} Hz, more than {step_lim:.3f} (limits.setpoint_jump_deg = {limits['setpoint_jump_deg']}): raise --rate-hz")
        prev = smp
    return dict(duration_s=plan.duration_s, setpoints=n + 1, peak_rate_deg_s=peak_rate, peak_accel_deg_s2=peak_acc)


def setpoint_count(duration_s, rate_hz):
    return max(0, math.ceil(duration_s * rate_hz - 1e-9)) + 1


# ----------------------------------------------------------------------------------------------
# iceoryx2
# ----------------------------------------------------------------------------------------------

def iceoryx2_config(iox2):
    """iceoryx2 built-in defaults + prefix/root from the environment (shm-types runtime.rs)."""
    prefix = os.environ.get(ENV_PREFIX) or DEFAULT_PREFIX
    root = os.environ.get(ENV_ROOT) or ""
    config = iox2.config.default()  # not the host's iceoryx2.toml: identical settings everywhere
    config.global_cfg.prefix = iox2.FileName.new(prefix)
    if root:
        if not os.path.isabs(root):
            raise PlannerError(EXIT_RUNTIME, f"{ENV_ROOT}={root!r}: must be an absolute path")
        config.global_cfg.root_path = iox2.Path.new(root)
    root_now = config.global_cfg.root_path.to_string()
    length = len(root_now.encode()) + (0 if root_now.endswith("/") else 1) + len(prefix.encode())
    if length > MAX_ROOT_AND_PREFIX_LEN:
        raise PlannerError(EXIT_RUNTIME, f"iceoryx2 root path + prefix is {length} bytes, at most {MAX_ROOT_AND_PREFIX_LEN} fit a Unix socket path")
    return config, prefix, root_now


def open_pubsub(iox2, node, name, payload, qos):
    return (node.service_builder(iox2.ServiceName.new(name))
            .publish_subscribe(payload)
            .max_publishers(qos["max_publishers"])
            .max_subscribers(qos["max_subscribers"])
            .max_nodes(qos["max_nodes"])
            .history_size(qos["history_size"])
            .subscriber_max_buffer_size(qos["subscriber_max_buffer_size"])
            .subscriber_max_borrowed_samples(qos["subscriber_max_borrowed_samples"])
            .enable_safe_overflow(qos["enable_safe_overflow"])
            .open_or_create())


_signal = [None]


def _on_signal(signum, _frame):
    _signal[0] = signum


def take_signal():
    s, _signal[0] = _signal[0], None
    return s


def sleep_until_ns(t_ns):
    while True:
        d = t_ns - time.monotonic_ns()  # CLOCK_MONOTONIC on Linux, as the timestamps
        if d <= 0:
            return
        time.sleep(d / 1e9)


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------

def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default=None, help="hiprehab config for [limits] and robot.legs (default: built-in defaults, right leg)")
    p.add_argument("--axis", choices=sorted(AXES), default="x")
    p.add_argument("--amp-deg", type=float, default=10.0)
    p.add_argument("--freq-hz", type=float, default=0.25)
    p.add_argument("--cycles", type=float, default=3.0)
    p.add_argument("--phase-deg", type=float, default=0.0)
    p.add_argument("--ramp-s", type=float, default=2.0, help="min-jerk amplitude ramp-in and ramp-out, s (> 0)")
    p.add_argument("--center-deg", default="0,0,0", help="pose the sine oscillates about, alpha,beta,gamma")
    p.add_argument("--rate-hz", type=float, default=200.0, help="setpoint rate, 100..1000 Hz")
    p.add_argument("--approach-rate-deg-s", type=float, default=30.0)
    p.add_argument("--approach-min-s", type=float, default=1.0)
    p.add_argument("--wait-enabled-s", type=float, default=30.0)
    p.add_argument("--no-wait-enabled", action="store_true", help="stream at once (no telemetry: assume the neutral pose)")
    p.add_argument("--check", action="store_true", help="check the plan from --from-deg and exit; publish nothing")
    p.add_argument("--from-deg", default="0,0,0", help="with --check: the assumed current pose")
    a = p.parse_args(argv)

    def bad(msg):
        raise PlannerError(EXIT_REFUSED, msg)

    for name, v, lo, hi, incl in (("--amp-deg", a.amp_deg, 0, 90, False), ("--freq-hz", a.freq_hz, 0, 10, False),
                                  ("--cycles", a.cycles, 0, 1e5, False), ("--ramp-s", a.ramp_s, 0, 600, False),
                                  ("--rate-hz", a.rate_hz, 100, 1000, True), ("--approach-rate-deg-s", a.approach_rate_deg_s, 0, 1000, False),
                                  ("--approach-min-s", a.approach_min_s, 0, 60, False), ("--wait-enabled-s", a.wait_enabled_s, 0, 1e6, True)):
        if not (math.isfinite(v) and (v >= lo if incl else v > lo) and v <= hi):
            bad(f"{name} {v}: must be {'>=' if incl else '>'} {lo} and <= {hi}")

    def pose(name, s):
        try:
            v = [float(x) for x in s.split(",")]
        except ValueError:
            v = []
        if len(v) != 3 or not all(math.isfinite(x) and abs(x) <= 90 for x in v):
            bad(f"{name} {s!r}: expected three angles within +-90 deg, e.g. 0,5,-2")
        return [math.radians(x) for x in v]

    a.center_rad = pose("--center-deg", a.center_deg)
    a.from_rad = pose("--from-deg", a.from_deg)
    return a


def run(argv):
    args = parse_args(argv)
    limits, cfg_mask, hold_s = load_config(args.config)
    if 4.0 / args.rate_hz > hold_s:
        raise PlannerError(EXIT_REFUSED, f"--rate-hz {args.rate_hz}: four periods exceed daemon.setpoint_hold_s = {hold_s} s")
    exercise = SineExercise(args.center_rad, AXES[args.axis], math.radians(args.amp_deg), args.freq_hz, args.cycles,
                            args.ramp_s, math.radians(args.phase_deg))
    legs = [l for l in (LEG_RIGHT, LEG_LEFT) if cfg_mask & (1 << l)]
    leg_names = {LEG_RIGHT: "right", LEG_LEFT: "left"}
    approach_rate = math.radians(args.approach_rate_deg_s)

    def build(current):
        return Plan(legs, current, exercise, approach_rate, args.approach_min_s)

    if args.check:
        plan = build({l: (mirrored(args.from_rad) if l == LEG_LEFT else args.from_rad) for l in legs})
        s = check_plan(plan, limits, args.rate_hz, leg_names)
        print(f"plan: {s['duration_s']:.3f} s ({plan.approach_s:.3f} s approach), {s['setpoints']} setpoints at {args.rate_hz} Hz; "
              f"peak rate {max(s['peak_rate_deg_s']):.2f} deg/s (limit {limits['max_rate_deg_s']}), "
              f"peak accel {max(s['peak_accel_deg_s2']):.1f} deg/s^2 (limit {limits['max_accel_deg_s2']}): OK")
        return EXIT_OK
    # Fail before touching shared memory if the exercise itself is out of limits.
    check_plan(build({l: exercise.sample(0.0)[0] if l == LEG_RIGHT else mirrored(exercise.sample(0.0)[0]) for l in legs}), limits, args.rate_hz, leg_names)

    import iceoryx2 as iox2

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    config, prefix, root = iceoryx2_config(iox2)
    try:
        node = (iox2.NodeBuilder.new().name(iox2.NodeName.new("hiprehab-planner-py")).config(config)
                .signal_handling_mode(iox2.SignalHandlingMode.Disabled).create(iox2.ServiceType.Ipc))
        tel_service = open_pubsub(iox2, node, SERVICE_TELEMETRY, Telemetry, QOS_TELEMETRY)
        telemetry = tel_service.subscriber_builder().buffer_size(64).create()
        sp_service = open_pubsub(iox2, node, SERVICE_POSE_SETPOINT, PoseSetpoint, QOS_POSE_SETPOINT)
    except Exception as e:  # the binding's errors are plain exceptions with the iceoryx2 reason
        raise PlannerError(EXIT_RUNTIME, f"iceoryx2 (prefix {prefix!r}, root {root!r}): {type(e).__name__}: {e}")
    try:
        publisher = (sp_service.publisher_builder()
                     .max_loaned_samples(QOS_POSE_SETPOINT["publisher_max_loaned_samples"])
                     .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
                     .create())
    except iox2.PublisherCreateError as e:
        if "ExceedsMaxSupportedPublishers" in str(e):
            raise PlannerError(EXIT_BUSY, f"another process already publishes on {SERVICE_POSE_SETPOINT} (the service admits one publisher) in iceoryx2 domain prefix {prefix!r}, root {root!r}: stop it first")
        raise PlannerError(EXIT_RUNTIME, f"setpoint publisher: {e}")

    class Watch:
        latest, last_rx, seen_enabled, departed, peak_err = None, 0, False, None, 0.0

    w = Watch()

    def drain():
        """Take every buffered telemetry sample; return how many arrived."""
        n = 0
        while True:
            s = telemetry.receive()
            if s is None:
                return n
            n += 1
            t = Telemetry.from_buffer_copy(s.payload().contents)
            s.delete()
            w.latest, w.last_rx = t, now_ns()
            if t.state == STATE_ENABLED:
                w.seen_enabled = True
            elif w.seen_enabled and w.departed is None:
                w.departed = t

    def status(t):
        return f"state {STATE_NAMES.get(t.state, t.state)}, faults {fault_names(t.fault_bits)}"

    # Wait for Enabled with the reference at rest (or probe briefly for telemetry).
    start, last_note = now_ns(), 0
    while True:
        drain()
        sig = take_signal()
        if sig is not None:
            print(f"{signal.Signals(sig).name}: stopped before streaming (nothing was published)", flush=True)
            return 128 + sig
        waited = (now_ns() - start) / 1e9
        t = w.latest
        if args.no_wait_enabled:
            if t is not None or waited >= 0.3:
                break
        else:
            if t is not None and t.state == STATE_ENABLED and all(abs(math.degrees(v)) < 0.5 for l in legs for v in t.legs[l].pose_ref_rate_rad_s):
                break
            if waited >= args.wait_enabled_s:
                raise PlannerError(EXIT_NOT_ENABLED, f"hiprehabd not Enabled after {args.wait_enabled_s} s ({status(t) if t else 'no telemetry: is hiprehabd running in this iceoryx2 domain?'})")
            if now_ns() - last_note > 2e9:
                last_note = now_ns()
                print(f"waiting for hiprehabd to be Enabled ({status(t) if t else 'no telemetry yet'})", flush=True)
        time.sleep(0.002)

    seq0, rejected0 = 1, 0
    if w.latest is not None:
        t = w.latest
        if t.leg_mask != cfg_mask:
            raise PlannerError(EXIT_REFUSED, f"hiprehabd drives leg mask 0x{t.leg_mask:02x} but the configuration gives 0x{cfg_mask:02x}: pass the daemon's --config")
        enabled = t.state == STATE_ENABLED
        current = {l: list(t.legs[l].pose_ref_rad if enabled else t.legs[l].pose_fk_rad) for l in legs}
        seq0, rejected0 = t.setpoint_sequence + 1, t.counters.rejected_setpoints
    else:
        print("WARNING: no telemetry from hiprehabd: assuming the robot is at the neutral pose, streaming unsupervised", flush=True)
        current = {l: [0.0, 0.0, 0.0] for l in legs}
    plan = build(current)
    summary = check_plan(plan, limits, args.rate_hz, leg_names)
    for l in legs:
        print(f"{leg_names[l]} leg at ({', '.join(f'{math.degrees(x):.2f}' for x in current[l])}) deg", flush=True)
    print(f"plan: {plan.duration_s:.3f} s ({plan.approach_s:.3f} s approach), {summary['setpoints']} setpoints at {args.rate_hz} Hz, "
          f"peak rate {max(summary['peak_rate_deg_s']):.1f} deg/s, peak accel {max(summary['peak_accel_deg_s2']):.0f} deg/s^2; sequence from {seq0}", flush=True)

    period_ns = round(1e9 / args.rate_hz)
    last_slot = setpoint_count(plan.duration_s, args.rate_hz) - 1
    max_accel = math.radians(limits["max_accel_deg_s2"] * (1 - GUARD["accel_frac"]))
    t0 = now_ns() + period_ns
    seq, slot, stop, missed, phase_shown = seq0 - 1, 0, None, 0, None
    seq_at_telemetry = seq  # our sequence when the newest telemetry arrived (lag on fresh telemetry only)
    stream_seq0, rejected_seen = seq0, rejected0  # the current stream
    last_sent, reentering, failed_entries, reapproaches = None, None, 0, 0  # (ns, plan t); (silent since ns, paused at t)
    while True:
        sleep_until_ns(t0 + slot * period_ns)
        late = (now_ns() - (t0 + slot * period_ns)) // period_ns
        if late > 0 and seq + 1 == stream_seq0 and reentering is None:  # a late first wake-up must not skip the start: re-anchor
            t0, late = now_ns(), 0
        if late > 0:  # skip missed slots, never burst
            missed += late
            slot += late
        plan_t = min(slot / args.rate_hz, plan.duration_s)
        if drain():
            seq_at_telemetry = seq
        sent_t = last_sent[1] if last_sent else 0.0
        if w.departed is not None:
            raise PlannerError(EXIT_DAEMON, f"hiprehabd left Enabled at t = {sent_t:.3f} s: {status(w.departed)}; streaming stopped (the daemon holds the robot)")
        lt = w.latest
        if lt is not None:
            if (now_ns() - w.last_rx) / 1e9 > 0.5:
                raise PlannerError(EXIT_DAEMON, f"no telemetry from hiprehabd for 0.5 s at t = {sent_t:.3f} s; streaming stopped")
            w.peak_err = max([w.peak_err] + [abs(lt.motors[l * 3 + j].e_rad) for l in legs for j in range(3)])
            # Stream stale (our stall) or not followed by the daemon: re-enter (docs/SETPOINT_API.md section 7).
            if reentering is None and last_sent is not None:
                gap = (now_ns() - last_sent[0]) / 1e9
                streamed = (now_ns() - t0) / 1e9
                why = (f"no setpoint sent for {gap * 1e3:.0f} ms" if gap > 0.8 * hold_s
                       else "the daemon rejected setpoints" if lt.counters.rejected_setpoints > rejected_seen
                       else "the daemon's accepted sequence lags ours" if lt.state == STATE_ENABLED and streamed > hold_s + 0.2 and (lt.setpoint_sequence < stream_seq0 or seq_at_telemetry - lt.setpoint_sequence > args.rate_hz * hold_s)
                       else None)
                if why and stop is not None:
                    print(f"{why} during the smooth stop: streaming stopped (the daemon brings the robot to rest)", flush=True)
                    return 128 + stop[2]
                if why:
                    failed_entries = failed_entries + 1 if lt.setpoint_sequence < stream_seq0 else 0
                    if failed_entries >= 3:
                        raise PlannerError(EXIT_DAEMON, f"hiprehabd is not accepting the setpoints at t = {sent_t:.3f} s: last accepted {lt.setpoint_sequence}, ours {seq_at_telemetry}, rejected {lt.counters.rejected_setpoints - rejected0} since we started, nothing of {failed_entries} streams in a row")
                    print(f"stream stale at t = {sent_t:.3f} s: {why}; holding until the daemon's reference is at rest, then re-approaching", flush=True)
                    reentering = (last_sent[0], sent_t)
        sig = take_signal()
        if sig is not None:
            if stop is not None or reentering is not None:
                print(f"{signal.Signals(sig).name}: streaming stopped at once", flush=True)
                return 128 + sig
            r = StopRamp.choose(plan, plan_t, max_accel)
            print(f"{signal.Signals(sig).name}: stopping smoothly over {r.T} s at t = {plan_t:.3f} s ({plan.phase(plan_t)})", flush=True)
            stop = (r, slot, sig)
        if reentering is not None:
            silent = (now_ns() - reentering[0]) / 1e9
            at_rest = all(abs(math.degrees(v)) < 0.5 for l in legs for v in lt.legs[l].pose_ref_rate_rad_s)
            if not (w.last_rx > reentering[0] + (hold_s + 0.02) * 1e9 and at_rest):
                if silent > hold_s + 3.5:
                    raise PlannerError(EXIT_DAEMON, f"re-entry at t = {reentering[1]:.3f} s: the daemon's reference did not come to rest within {silent:.1f} s")
                slot += 1
                continue
            current = {l: list(lt.legs[l].pose_ref_rad) for l in legs}
            plan = Reentry(plan, reentering[1], current, approach_rate, args.approach_min_s, max_accel)
            try:
                check_plan(plan, limits, args.rate_hz, leg_names)
            except PlannerError as e:
                raise PlannerError(EXIT_DAEMON, f"re-entry after a stall refused: {e}")
            reapproaches += 1
            where = ", ".join(leg_names[l] + " (" + ", ".join(f"{math.degrees(x):.2f}" for x in current[l]) + ") deg" for l in legs)
            print(f"re-approach {reapproaches} after {silent * 1e3:.0f} ms without an accepted stream, from {where}; "
                  f"back to the plan at t = {reentering[1]:.3f} s over {plan.new_motion_s:.2f} s", flush=True)
            t0, slot, plan_t, reentering = now_ns(), 0, 0.0, None
            last_slot = setpoint_count(plan.duration_s, args.rate_hz) - 1
            stream_seq0, rejected_seen, seq_at_telemetry, phase_shown = seq + 1, lt.counters.rejected_setpoints, seq, None
        if stop is None:
            smp, done, shown = plan.sample(plan_t), slot >= last_slot, plan_t
        else:
            r, slot0, _ = stop
            tau = (slot - slot0) / args.rate_hz
            smp, done, shown = r.sample(tau), tau >= r.T, min(r.warp(tau)[0], plan.duration_s)

        seq += 1
        sp = PoseSetpoint()
        sp.sequence, sp.timestamp_ns = seq, now_ns()
        for l, (pos, vel, _) in smp.items():
            sp.leg_mask |= 1 << l
            sp.legs[l].angle_rad[:] = pos
            sp.legs[l].rate_rad_s[:] = vel
        sample = publisher.loan_uninit()
        sample = sample.write_payload(sp)
        sample.send()
        last_sent = (now_ns(), shown)

        if stop is None and plan.phase(shown) != phase_shown:
            phase_shown = plan.phase(shown)
            print(f"[{shown:8.3f} s] {phase_shown}", flush=True)
        if done:
            err = f"{math.degrees(w.peak_err):.3f} deg" if w.latest is not None else "n/a (no telemetry)"
            how = "stopped" if stop else "completed"
            print(f"{how}: {seq - seq0 + 1} setpoints (sequence {seq0}..={seq}), plan time {shown:.3f} / {plan.duration_s:.3f} s, "
                  f"peak tracking error {err}, missed slots {missed}, re-approaches {reapproaches}", flush=True)
            return 128 + stop[2] if stop else EXIT_OK
        slot += 1


def main():
    try:
        code = run(sys.argv[1:])
    except PlannerError as e:
        print(f"hiprehab_planner.py: error: {e}", file=sys.stderr)
        code = e.code
    sys.exit(code)


if __name__ == "__main__":
    main()
