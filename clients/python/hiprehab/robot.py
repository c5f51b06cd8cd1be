"""The connection to hiprehabd: :func:`connect`, :meth:`Robot.wait_enabled`, :meth:`Robot.stream`.

It speaks the protocol of docs/SETPOINT_API.md exactly, like the Rust hiprehab-planner: the
services opened with the QoS of shm-types/src/qos.rs in the domain of $HIPREHAB_IOX2_PREFIX /
$HIPREHAB_IOX2_ROOT, the daemon's setpoint sequence continued, setpoints on an absolute time
grid (missed slots skipped, never a burst), and the supervision built in:

* the daemon leaves Enabled, or its telemetry stops for 0.5 s: :class:`PlannerError` (exit 5),
  the daemon holds the robot;
* SIGINT/SIGTERM: the plan's clock slowed to a standstill along the path (:class:`StopRamp`,
  >= 0.5 s), then the report says which signal (exit 130/143); a second signal stops at once;
* a stall (our gap between setpoints > 0.8 x setpoint_hold_s, a rejection, or the accepted
  sequence not following): silent until the daemon's stream is stale and its reference at rest,
  then a new stream from that reference — minimum-jerk re-approach to where the plan's clock
  paused, the clock ramped up, the rest of the plan (:class:`Reentry`, docs/SETPOINT_API.md
  section 7); three streams in a row of which nothing was accepted: exit 5.
"""

from __future__ import annotations

import ctypes
import math
import os
import signal
import sys
import time

from .plan import (GUARD, Plan, PlannerError, Reentry, Stopped, StopRamp, Trajectory, check_plan, load_config, now_ns,
                   setpoint_count)
from .wire import (DEFAULT_PREFIX, ENV_PREFIX, ENV_ROOT, EXIT_BUSY, EXIT_DAEMON, EXIT_NOT_ENABLED, EXIT_OK, EXIT_REFUSED,
                   EXIT_RUNTIME, LEG_LEFT, LEG_RIGHT, MAX_ROOT_AND_PREFIX_LEN, QOS_POSE_SETPOINT, QOS_TELEMETRY,
                   SERVICE_POSE_SETPOINT, SERVICE_TELEMETRY, STATE_ENABLED, STATE_NAMES, PoseSetpoint, Telemetry,
                   fault_names)

LEG_NAMES = {LEG_RIGHT: "right", LEG_LEFT: "left"}
#: Telemetry older than this while streaming: the daemon is gone, s.
TELEMETRY_TIMEOUT_S = 0.5
#: The daemon's reference counts as at rest below this rate, deg/s.
REST_RATE_DEG_S = 0.5
#: Smallest and largest setpoint rate, Hz (as hiprehab-planner).
MIN_RATE_HZ, MAX_RATE_HZ = 100.0, 1000.0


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
    """Open (or create) the service and verify its static config (:func:`verify_pubsub`)."""
    service = (node.service_builder(iox2.ServiceName.new(name))
               .publish_subscribe(payload)
               .max_publishers(qos["max_publishers"])
               .max_subscribers(qos["max_subscribers"])
               .max_nodes(qos["max_nodes"])
               .history_size(qos["history_size"])
               .subscriber_max_buffer_size(qos["subscriber_max_buffer_size"])
               .subscriber_max_borrowed_samples(qos["subscriber_max_borrowed_samples"])
               .enable_safe_overflow(qos["enable_safe_overflow"])
               .open_or_create())
    verify_pubsub(iox2, name, service.static_config, payload, qos)
    return service


class StaticConfigMismatch(PlannerError):
    """An opened service's static config is not exactly hiprehab's (exit 1): shm-types'
    ``ShmError::StaticConfigMismatch``, the same message."""

    def __init__(self, service, setting, expected, found):
        super().__init__(EXIT_RUNTIME, f"service {service!r} exists with {setting} = {found}, hiprehab requires exactly {expected}: "
                                       "it was created by a process that is not hiprehab's (or of another version); stop every "
                                       "process of this iceoryx2 domain and remove the service, then start the stack again")
        self.service, self.setting, self.expected, self.found = service, setting, expected, found


def verify_pubsub(iox2, name, found, payload, qos):
    """Check an opened service's static config against ``qos`` and the payload type, exactly, as
    shm-types' ``PubSubQos::verify`` does: iceoryx2 opens any service whose limits are at least
    the requested ones, so a service pre-created with ``max_publishers = 2`` would let a second
    publisher in beside ours. The payload must be ``payload`` (type name, size, alignment, fixed
    size: the binding's ``TypeDetail`` equality) and the user header the unit type."""
    for setting, value in (("max_publishers", found.max_publishers), ("max_subscribers", found.max_subscribers),
                           ("max_nodes", found.max_nodes), ("history_size", found.history_size),
                           ("subscriber_max_buffer_size", found.subscriber_max_buffer_size),
                           ("subscriber_max_borrowed_samples", found.subscriber_max_borrowed_samples),
                           ("enable_safe_overflow", found.has_safe_overflow)):
        if value != qos[setting]:
            raise StaticConfigMismatch(name, setting, qos[setting], value)
    types = found.message_type_details
    want = (iox2.TypeDetail.new().type_variant(iox2.TypeVariant.FixedSize)
            .type_name(iox2.TypeName.new(payload.type_name())).size(ctypes.sizeof(payload)).alignment(ctypes.alignment(payload)))
    if not types.payload == want:
        raise StaticConfigMismatch(name, "payload type", want, types.payload)
    unit = iox2.TypeDetail.new()
    if not types.user_header == unit:
        raise StaticConfigMismatch(name, "user header type", unit, types.user_header)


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




class Report:
    """How a stream ended: ``exit_code`` 0 (completed) or 130/143 (stopped by a signal)."""

    def __init__(self, setpoints, sequences, plan_time_s, plan_duration_s, peak_tracking_error_rad, missed_slots, reapproaches, signal_number):
        self.setpoints, self.sequences, self.plan_time_s, self.plan_duration_s = setpoints, sequences, plan_time_s, plan_duration_s
        self.peak_tracking_error_rad, self.missed_slots, self.reapproaches, self.signal = peak_tracking_error_rad, missed_slots, reapproaches, signal_number

    @property
    def exit_code(self) -> int:
        return EXIT_OK if self.signal is None else 128 + self.signal

    def __repr__(self):
        return f"Report(setpoints={self.setpoints}, sequences={self.sequences}, plan_time_s={self.plan_time_s:.3f}, reapproaches={self.reapproaches}, signal={self.signal})"


class Robot:
    """A connection to hiprehabd (see :func:`connect`). Holds the single setpoint publisher of the
    domain until :meth:`close` (or the end of a ``with`` block)."""

    def __init__(self, config=None, node_name="hiprehab-planner-py"):
        self.limits, self.cfg_mask, self.hold_s = load_config(config)
        self.legs = [l for l in (LEG_RIGHT, LEG_LEFT) if self.cfg_mask & (1 << l)]
        import iceoryx2 as iox2

        self._iox2 = iox2
        self._old_handlers = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        iox_config, self.prefix, self.root = iceoryx2_config(iox2)
        try:
            self._node = (iox2.NodeBuilder.new().name(iox2.NodeName.new(node_name)).config(iox_config)
                          .signal_handling_mode(iox2.SignalHandlingMode.Disabled).create(iox2.ServiceType.Ipc))
            tel_service = open_pubsub(iox2, self._node, SERVICE_TELEMETRY, Telemetry, QOS_TELEMETRY)
            self._telemetry = tel_service.subscriber_builder().buffer_size(64).create()
            sp_service = open_pubsub(iox2, self._node, SERVICE_POSE_SETPOINT, PoseSetpoint, QOS_POSE_SETPOINT)
        except StaticConfigMismatch:
            self.close()
            raise
        except Exception as e:  # the binding's errors are plain exceptions with the iceoryx2 reason
            self.close()
            raise PlannerError(EXIT_RUNTIME, f"iceoryx2 (prefix {self.prefix!r}, root {self.root!r}): {type(e).__name__}: {e}")
        try:
            self._publisher = (sp_service.publisher_builder()
                               .max_loaned_samples(QOS_POSE_SETPOINT["publisher_max_loaned_samples"])
                               .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
                               .create())
        except iox2.PublisherCreateError as e:
            self.close()
            if "ExceedsMaxSupportedPublishers" in str(e):
                raise PlannerError(EXIT_BUSY, f"another process already publishes on {SERVICE_POSE_SETPOINT} (the service admits one publisher) in iceoryx2 domain prefix {self.prefix!r}, root {self.root!r}: stop it first")
            raise PlannerError(EXIT_RUNTIME, f"setpoint publisher: {e}")
        self.latest, self.last_rx_ns, self._seen_enabled, self._departed, self.peak_error_rad = None, 0, False, None, 0.0
        self._seq = None  # our last sequence; None: continue the daemon's

    # -- telemetry --------------------------------------------------------------------------

    def poll(self) -> int:
        """Take every buffered telemetry sample (the newest in :attr:`latest`); how many arrived."""
        n = 0
        while True:
            s = self._telemetry.receive()
            if s is None:
                return n
            n += 1
            t = Telemetry.from_buffer_copy(s.payload().contents)
            s.delete()
            self.latest, self.last_rx_ns = t, now_ns()
            if t.state == STATE_ENABLED:
                self._seen_enabled = True
            elif self._seen_enabled and self._departed is None:
                self._departed = t

    @staticmethod
    def status(t) -> str:
        return f"state {STATE_NAMES.get(t.state, t.state)}, faults {fault_names(t.fault_bits)}"

    def _at_rest(self, t):
        return all(abs(math.degrees(v)) < REST_RATE_DEG_S for l in self.legs for v in t.legs[l].pose_ref_rate_rad_s)

    def wait_enabled(self, timeout_s=30.0, require=True):
        """Wait until telemetry says Enabled with the reference at rest (``require=False``: only
        probe 0.3 s for telemetry). Returns the newest :class:`Telemetry` (``None`` without any).
        Raises :class:`PlannerError` (exit 4) after ``timeout_s``, :class:`Stopped` (130/143) on
        SIGINT/SIGTERM (nothing was published)."""
        start, last_note = now_ns(), 0
        while True:
            self.poll()
            sig = take_signal()
            if sig is not None:
                raise Stopped(128 + sig, f"{signal.Signals(sig).name}: stopped before streaming (nothing was published)")
            waited = (now_ns() - start) / 1e9
            t = self.latest
            if not require:
                if t is not None or waited >= 0.3:
                    return t
            else:
                if t is not None and t.state == STATE_ENABLED and self._at_rest(t):
                    return t
                if waited >= timeout_s:
                    raise PlannerError(EXIT_NOT_ENABLED, f"hiprehabd not Enabled after {timeout_s} s ({self.status(t) if t else 'no telemetry: is hiprehabd running in this iceoryx2 domain?'})")
                if now_ns() - last_note > 2e9:
                    last_note = now_ns()
                    print(f"waiting for hiprehabd to be Enabled ({self.status(t) if t else 'no telemetry yet'})", flush=True)
            sleep_until_ns(now_ns() + 2_000_000)

    # -- streaming --------------------------------------------------------------------------

    def current_pose(self):
        """{leg: [alpha, beta, gamma]} rad: the daemon's reference while Enabled (what it checks the
        first setpoint against), else the FK pose; the neutral pose without telemetry."""
        t = self.latest
        if t is None:
            return {l: [0.0, 0.0, 0.0] for l in self.legs}
        enabled = t.state == STATE_ENABLED
        return {l: list(t.legs[l].pose_ref_rad if enabled else t.legs[l].pose_fk_rad) for l in self.legs}

    def stream(self, fn, rate_hz=200.0, duration_s=None, name="custom", approach_rate_deg_s=30.0, approach_min_s=1.0):
        """Stream a trajectory, supervised: ``fn(t_s) -> (pos, vel, acc)`` (rad, rad/s, rad/s^2,
        right-leg coordinates; the left leg mirrored) over ``duration_s`` (or ``fn.duration_s``),
        at rest at both ends; or an object with ``duration_s`` and ``sample(t)``. A minimum-jerk
        approach from the robot's pose comes first; the whole plan is checked against
        ``[limits]`` before anything is sent (:class:`PlannerError`, exit 2). Returns a
        :class:`Report`; raises :class:`PlannerError` when the daemon leaves Enabled or stops
        accepting (exit 5)."""
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ):
            raise PlannerError(EXIT_REFUSED, f"rate_hz {rate_hz}: must be between {MIN_RATE_HZ} and {MAX_RATE_HZ} Hz")
        if 4.0 / rate_hz > self.hold_s:
            raise PlannerError(EXIT_REFUSED, f"rate_hz {rate_hz}: four periods exceed daemon.setpoint_hold_s = {self.hold_s} s")
        if hasattr(fn, "sample") and duration_s is None:
            exercise = fn
        else:
            exercise = Trajectory(fn, duration_s if duration_s is not None else getattr(fn, "duration_s", None), name)
        approach_rate = math.radians(approach_rate_deg_s)
        if self.latest is None:
            self.poll()
        seq0, rejected0 = 1, 0
        if self.latest is not None:
            t = self.latest
            if t.leg_mask != self.cfg_mask:
                raise PlannerError(EXIT_REFUSED, f"hiprehabd drives leg mask 0x{t.leg_mask:02x} but the configuration gives 0x{self.cfg_mask:02x}: pass the daemon's --config")
            seq0, rejected0 = t.setpoint_sequence + 1, t.counters.rejected_setpoints
        else:
            print("WARNING: no telemetry from hiprehabd: assuming the robot is at the neutral pose, streaming unsupervised", flush=True)
        if self._seq is not None:
            seq0 = max(seq0, self._seq + 1)
        current = self.current_pose()
        self._departed = None
        self._seen_enabled = self.latest is not None and self.latest.state == STATE_ENABLED
        plan = Plan(self.legs, current, exercise, approach_rate, approach_min_s)
        summary = check_plan(plan, self.limits, rate_hz, LEG_NAMES)
        for l in self.legs:
            print(f"{LEG_NAMES[l]} leg at ({', '.join(f'{math.degrees(x):.2f}' for x in current[l])}) deg", flush=True)
        print(f"plan: {plan.duration_s:.3f} s ({plan.approach_s:.3f} s approach), {summary['setpoints']} setpoints at {rate_hz} Hz, "
              f"peak rate {max(summary['peak_rate_deg_s']):.1f} deg/s, peak accel {max(summary['peak_accel_deg_s2']):.0f} deg/s^2; sequence from {seq0}", flush=True)
        return self._stream(plan, rate_hz, seq0, rejected0, approach_rate, approach_min_s)

    def _send(self, seq, smp):
        sp = PoseSetpoint()
        sp.sequence, sp.timestamp_ns = seq, now_ns()
        for l, (pos, vel, _) in smp.items():
            sp.leg_mask |= 1 << l
            sp.legs[l].angle_rad[:] = pos
            sp.legs[l].rate_rad_s[:] = vel
        sample = self._publisher.loan_uninit()
        sample = sample.write_payload(sp)
        sample.send()
        self._seq = seq

    def _stream(self, plan, rate_hz, seq0, rejected0, approach_rate, approach_min_s):
        period_ns = round(1e9 / rate_hz)
        last_slot = setpoint_count(plan.duration_s, rate_hz) - 1
        max_accel = math.radians(self.limits["max_accel_deg_s2"] * (1 - GUARD["accel_frac"]))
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
            plan_t = min(slot / rate_hz, plan.duration_s)
            if self.poll():
                seq_at_telemetry = seq
            sent_t = last_sent[1] if last_sent else 0.0
            if self._departed is not None:
                raise PlannerError(EXIT_DAEMON, f"hiprehabd left Enabled at t = {sent_t:.3f} s: {self.status(self._departed)}; streaming stopped (the daemon holds the robot)")
            lt = self.latest
            if lt is not None:
                if (now_ns() - self.last_rx_ns) / 1e9 > 0.5:
                    raise PlannerError(EXIT_DAEMON, f"no telemetry from hiprehabd for 0.5 s at t = {sent_t:.3f} s; streaming stopped")
                self.peak_error_rad = max([self.peak_error_rad] + [abs(lt.motors[l * 3 + j].e_rad) for l in self.legs for j in range(3)])
                # Stream stale (our stall) or not followed by the daemon: re-enter (docs/SETPOINT_API.md section 7).
                if reentering is None and last_sent is not None:
                    gap = (now_ns() - last_sent[0]) / 1e9
                    streamed = (now_ns() - t0) / 1e9
                    why = (f"no setpoint sent for {gap * 1e3:.0f} ms" if gap > 0.8 * self.hold_s
                           else "the daemon rejected setpoints" if lt.counters.rejected_setpoints > rejected_seen
                           else "the daemon's accepted sequence lags ours" if lt.state == STATE_ENABLED and streamed > self.hold_s + 0.2 and (lt.setpoint_sequence < stream_seq0 or seq_at_telemetry - lt.setpoint_sequence > rate_hz * self.hold_s)
                           else None)
                    if why and stop is not None:
                        print(f"{why} during the smooth stop: streaming stopped (the daemon brings the robot to rest)", flush=True)
                        return Report(seq - seq0 + 1, (seq0, seq), sent_t, plan.duration_s, self.peak_error_rad, missed, reapproaches, stop[2])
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
                    return Report(seq - seq0 + 1, (seq0, seq), sent_t, plan.duration_s, self.peak_error_rad if self.latest is not None else None, missed, reapproaches, sig)
                r = StopRamp.choose(plan, plan_t, max_accel)
                print(f"{signal.Signals(sig).name}: stopping smoothly over {r.T} s at t = {plan_t:.3f} s ({plan.phase(plan_t)})", flush=True)
                stop = (r, slot, sig)
            if reentering is not None:
                silent = (now_ns() - reentering[0]) / 1e9
                at_rest = all(abs(math.degrees(v)) < 0.5 for l in self.legs for v in lt.legs[l].pose_ref_rate_rad_s)
                if not (self.last_rx_ns > reentering[0] + (self.hold_s + 0.02) * 1e9 and at_rest):
                    if silent > self.hold_s + 3.5:
                        raise PlannerError(EXIT_DAEMON, f"re-entry at t = {reentering[1]:.3f} s: the daemon's reference did not come to rest within {silent:.1f} s")
                    slot += 1
                    continue
                current = {l: list(lt.legs[l].pose_ref_rad) for l in self.legs}
                plan = Reentry(plan, reentering[1], current, approach_rate, approach_min_s, max_accel)
                try:
                    check_plan(plan, self.limits, rate_hz, LEG_NAMES)
                except PlannerError as e:
                    raise PlannerError(EXIT_DAEMON, f"re-entry after a stall refused: {e}")
                reapproaches += 1
                where = ", ".join(LEG_NAMES[l] + " (" + ", ".join(f"{math.degrees(x):.2f}" for x in current[l]) + ") deg" for l in self.legs)
                print(f"re-approach {reapproaches} after {silent * 1e3:.0f} ms without an accepted stream, from {where}; "
                      f"back to the plan at t = {reentering[1]:.3f} s over {plan.new_motion_s:.2f} s", flush=True)
                t0, slot, plan_t, reentering = now_ns(), 0, 0.0, None
                last_slot = setpoint_count(plan.duration_s, rate_hz) - 1
                stream_seq0, rejected_seen, seq_at_telemetry, phase_shown = seq + 1, lt.counters.rejected_setpoints, seq, None
            if stop is None:
                smp, done, shown = plan.sample(plan_t), slot >= last_slot, plan_t
            else:
                r, slot0, _ = stop
                tau = (slot - slot0) / rate_hz
                smp, done, shown = r.sample(tau), tau >= r.T, min(r.warp(tau)[0], plan.duration_s)

            seq += 1
            self._send(seq, smp)
            last_sent = (now_ns(), shown)

            if stop is None and plan.phase(shown) != phase_shown:
                phase_shown = plan.phase(shown)
                print(f"[{shown:8.3f} s] {phase_shown}", flush=True)
            if done:
                err = f"{math.degrees(self.peak_error_rad):.3f} deg" if self.latest is not None else "n/a (no telemetry)"
                how = "stopped" if stop else "completed"
                print(f"{how}: {seq - seq0 + 1} setpoints (sequence {seq0}..={seq}), plan time {shown:.3f} / {plan.duration_s:.3f} s, "
                      f"peak tracking error {err}, missed slots {missed}, re-approaches {reapproaches}", flush=True)
                return Report(seq - seq0 + 1, (seq0, seq), shown, plan.duration_s, self.peak_error_rad if self.latest is not None else None,
                              missed, reapproaches, stop[2] if stop else None)
            slot += 1

    def close(self):
        """Release the publisher and the node; restore the signal handlers."""
        for name in ("_publisher", "_telemetry", "_node"):
            if hasattr(self, name):
                delattr(self, name)
        for s, h in getattr(self, "_old_handlers", {}).items():
            signal.signal(s, h)
        self._old_handlers = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def connect(config=None, node_name="hiprehab-planner-py") -> Robot:
    """Join the iceoryx2 domain of $HIPREHAB_IOX2_PREFIX / $HIPREHAB_IOX2_ROOT, subscribe to
    telemetry and create the (single) setpoint publisher. ``config``: the daemon's configuration
    file (``[limits]``, ``robot.legs``, ``daemon.setpoint_hold_s``; Python >= 3.11 for tomllib),
    ``None``: the built-in defaults (right leg). Installs SIGINT/SIGTERM handlers (the smooth stop)
    until :meth:`Robot.close`. Raises :class:`PlannerError` (exit 3 when another planner holds the
    publisher, 1 on an iceoryx2 failure)."""
    return Robot(config, node_name)


def exit_code_of(run, program="planner") -> int:
    """Call ``run()`` and return its exit code (its int result, 0 for None); a
    :class:`PlannerError` is printed (``<program>: error: ...`` on stderr; a :class:`Stopped`
    on stdout) and gives its code: hiprehab-planner's exit codes for any planner program."""
    try:
        code = run()
        return EXIT_OK if code is None else int(code)
    except Stopped as e:
        print(e, flush=True)
        return e.code
    except PlannerError as e:
        print(f"{program}: error: {e}", file=sys.stderr, flush=True)
        return e.code
