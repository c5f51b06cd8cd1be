"""Remote planners over Zenoh: the SDK's :func:`connect`, ``wait_enabled`` and ``stream`` through
``hiprehab-bridge`` (docs/BRIDGE.md section 3), for a planner on another computer.

    from hiprehab import remote

    with remote.connect("tcp/192.168.1.10:7447", config="hiprehab.toml") as robot:
        robot.wait_enabled(timeout_s=30)
        report = robot.stream(fn, rate_hz=100, duration_s=16)

:class:`RemoteRobot` is a :class:`~hiprehab.robot.Robot`: the approach, the pre-flight check,
the pacing, the supervision, the smooth stop on SIGINT/SIGTERM and the re-entry after a stall are
its code unchanged; only the transport differs (``pip install "hiprehab[zenoh]"``: the
``eclipse-zenoh`` binding of the bridge's zenoh version; iceoryx2 is not used):

* one Zenoh peer session to the bridge's endpoint, multicast scouting off (as the bridge);
* telemetry is ``<prefix>/telemetry``, the recordings' JSON (``hiprehab_log::record``), the newest
  sample of each period of the bridge's ``zenoh.telemetry_rate_hz`` (default 100 Hz) — enough for
  the supervision, whose timeout is 0.5 s;
* setpoints go to ``<prefix>/setpoint`` as the bridge's message (``sequence`` ours, ``sent_ns``
  this machine's CLOCK_MONOTONIC), congestion control drop, express;
* the bridge re-stamps every setpoint, so the daemon's ``setpoint_sequence`` is the bridge's
  numbering, not ours. The supervision runs on its *advance*: the sequence the Robot sees
  (:attr:`RemoteTelemetry.setpoint_sequence`) is our newest sequence as of the last sample in which
  the daemon's advanced (the daemon's own number: ``daemon_setpoint_sequence``), so "the accepted
  sequence lags ours" means the daemon accepted nothing for ``setpoint_hold_s`` while we sent;
* the bridge's refusals (``<prefix>/bridge/stats``: malformed, repeated, rate-limited, refused by
  its hub) are read before and after each stream, printed (with the bridge's last reason) and put in the
  :class:`~hiprehab.robot.Report` (``bridge_refusals``; ``None`` when the bridge did not answer).
"""

from __future__ import annotations

import json
import signal
import time
from types import SimpleNamespace

from .plan import PlannerError, load_config, now_ns
from .robot import Robot, _on_signal
from .wire import EXIT_RUNTIME, LEG_LEFT, LEG_RIGHT, STATE_ENABLED

#: The JSON names of the legs and motor slots (clients/logger/src/record.rs).
LEG_KEYS = ("right", "left")
MOTOR_KEYS = ("right1", "right2", "right3", "left1", "left2", "left3")
#: Counters of the bridge's stats (``zenoh.setpoint``) that mean a setpoint of ours did not reach
#: the daemon; ``hub_refused`` is the hub's structural check and its full queue.
REFUSAL_COUNTERS = ("malformed", "repeated", "rate_limited", "hub_refused")
#: How long to wait for the bridge's stats, and for its setpoint subscriber to match ours, s.
STATS_TIMEOUT_S, MATCH_TIMEOUT_S = 1.0, 2.0
#: How long :func:`connect` tries to reach the bridge, s.
CONNECT_TIMEOUT_S = 5.0


def _level(d):
    """A record level as attributes; a pose ``{alpha, beta, gamma}`` as ``[α, β, γ]``, null as NaN."""
    def value(v):
        if isinstance(v, dict):
            return [float("nan") if v[a] is None else v[a] for a in ("alpha", "beta", "gamma")]
        return float("nan") if v is None else v
    return SimpleNamespace(**{k: value(v) for k, v in d.items()})


class RemoteTelemetry:
    """A telemetry sample from its JSON, with the attributes of :class:`~hiprehab.wire.Telemetry`
    the Robot reads (``legs[leg]``, ``motors[slot]``: ``None`` for those not in ``leg_mask``)."""

    def __init__(self, d, setpoint_sequence):
        self.raw = d
        self.cycle, self.timestamp_ns, self.state = d["cycle"], d["timestamp_ns"], d["state"]
        self.fault_bits, self.leg_mask = d["fault_bits"], d["leg_mask"]
        self.daemon_setpoint_sequence, self.setpoint_sequence = d["setpoint_sequence"], setpoint_sequence
        self.counters = _level(d["counters"])
        self.legs = [_level(d["legs"][k]) if k in d["legs"] else None for k in LEG_KEYS]
        self.motors = [_level(d["motors"][k]) if k in d["motors"] else None for k in MOTOR_KEYS]


class RemoteRobot(Robot):
    """A connection to hiprehabd through hiprehab-bridge over Zenoh (see :func:`connect`)."""

    def __init__(self, endpoint, config=None, key_prefix="hiprehab"):
        self.limits, self.cfg_mask, self.hold_s = load_config(config)
        self.legs = [l for l in (LEG_RIGHT, LEG_LEFT) if self.cfg_mask & (1 << l)]
        try:
            import zenoh
        except ImportError as e:
            raise PlannerError(EXIT_RUNTIME, f"the Zenoh transport needs eclipse-zenoh: pip install \"hiprehab[zenoh]\" ({e})")
        self.endpoint, self.prefix = endpoint, key_prefix
        c = zenoh.Config()
        for key, value in (("mode", '"peer"'), ("connect/endpoints", json.dumps([endpoint])), ("listen/endpoints", "[]"),
                           ("scouting/multicast/enabled", "false"), ("connect/exit_on_failure", "true"),
                           ("connect/timeout_ms", str(round(CONNECT_TIMEOUT_S * 1000)))):
            c.insert_json5(key, value)
        try:
            self._session = zenoh.open(c)
        except zenoh.ZError as e:
            raise PlannerError(EXIT_RUNTIME, f"cannot reach hiprehab-bridge at {endpoint}: {e}")
        self._old_handlers = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self._telemetry = self._session.declare_subscriber(f"{key_prefix}/telemetry", zenoh.handlers.RingChannel(64))
        self._publisher = self._session.declare_publisher(f"{key_prefix}/setpoint", congestion_control=zenoh.CongestionControl.DROP, express=True)
        self.latest, self.last_rx_ns, self._seen_enabled, self._departed, self.peak_error_rad = None, 0, False, None, 0.0
        self._seq, self._daemon_seq, self._acked_seq = None, None, 0
        self.decode_errors = 0

    def poll(self) -> int:
        """Take every buffered telemetry sample (the newest in :attr:`latest`); how many arrived."""
        n = 0
        while (s := self._telemetry.try_recv()) is not None:
            try:
                d = json.loads(s.payload.to_bytes())
                daemon_seq = d["setpoint_sequence"]
                if self._seq is None:
                    self._acked_seq = daemon_seq  # before we send: the daemon's number, as the local transport
                elif self._daemon_seq is not None and daemon_seq > self._daemon_seq:
                    self._acked_seq = self._seq  # the daemon accepted (re-stamped) setpoints since the last sample
                self._daemon_seq = daemon_seq
                t = RemoteTelemetry(d, self._acked_seq)
            except (ValueError, KeyError, TypeError):
                self.decode_errors += 1
                continue
            n += 1
            self.latest, self.last_rx_ns = t, now_ns()
            if t.state == STATE_ENABLED:
                self._seen_enabled = True
            elif self._seen_enabled and self._departed is None:
                self._departed = t
        return n

    def _send(self, seq, smp):
        legs = [{"angle_rad": list(smp[l][0]), "rate_rad_s": list(smp[l][1])} for l in sorted(smp)]
        mask = sum(1 << l for l in smp)
        self._publisher.put(json.dumps({"leg_mask": mask, "legs": legs, "sequence": seq, "sent_ns": now_ns()}))
        self._seq = seq

    def bridge_stats(self):
        """The bridge's counters (``<prefix>/bridge/stats``), ``None`` without an answer."""
        for reply in self._session.get(f"{self.prefix}/bridge/stats", timeout=STATS_TIMEOUT_S):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def stream(self, fn, rate_hz=200.0, duration_s=None, **kwargs):
        """:meth:`Robot.stream <hiprehab.robot.Robot.stream>` through the bridge; refused (exit 1)
        when the bridge does not subscribe to setpoints (``"setpoint"`` not in its
        ``zenoh.allow``). The report's ``bridge_refusals``: {counter: count} during the stream."""
        start = now_ns()
        while not self._publisher.matching_status.matching:
            if now_ns() - start > MATCH_TIMEOUT_S * 1e9:
                raise PlannerError(EXIT_RUNTIME, f"hiprehab-bridge at {self.endpoint} does not subscribe to {self.prefix}/setpoint "
                                                 "(\"setpoint\" not in its zenoh.allow, or another key_prefix): nothing was sent")
            time.sleep(0.01)
        before, report = self.bridge_stats(), None
        try:
            report = super().stream(fn, rate_hz, duration_s, **kwargs)
            return report
        finally:
            after = self.bridge_stats()
            refused = refusals(before, after)
            if report is not None:
                report.bridge_refusals = refused
            said = ("no stats" if refused is None else "refused nothing" if not any(refused.values())
                    else ", ".join(f"{k} {v}" for k, v in refused.items() if v))
            why = after and after["zenoh"]["setpoint"].get("last_refusal")
            said += f" (the bridge's last reason: {why})" if refused and why and any(refused[k] for k in REFUSAL_COUNTERS if k != "rate_limited") else ""
            print(f"bridge: {said}" + (f"; {self.decode_errors} telemetry samples not decoded" if self.decode_errors else ""), flush=True)

    def close(self):
        """Close the Zenoh session; restore the signal handlers."""
        for name in ("_publisher", "_telemetry"):
            if hasattr(self, name):
                getattr(self, name).undeclare()
                delattr(self, name)
        if hasattr(self, "_session"):
            self._session.close()
            del self._session
        for s, h in getattr(self, "_old_handlers", {}).items():
            signal.signal(s, h)
        self._old_handlers = {}


def refusals(before, after):
    """{counter: increase} of :data:`REFUSAL_COUNTERS` between two stats; ``None`` without both."""
    if before is None or after is None:
        return None
    b, a = before["zenoh"]["setpoint"], after["zenoh"]["setpoint"]
    return {k: a[k] - b[k] for k in REFUSAL_COUNTERS}


def connect(endpoint, config=None, key_prefix="hiprehab") -> RemoteRobot:
    """Open a Zenoh session to hiprehab-bridge at ``endpoint`` (``tcp/<address>:<port>``, its
    ``zenoh.listen``), subscribe to its telemetry and declare the setpoint publisher under
    ``key_prefix`` (its ``zenoh.key_prefix``). ``config``: the daemon's configuration file, as
    :func:`hiprehab.connect`. Installs SIGINT/SIGTERM handlers (the smooth stop) until
    :meth:`RemoteRobot.close`. Raises :class:`PlannerError` (exit 1) when the bridge cannot be
    reached within :data:`CONNECT_TIMEOUT_S` or eclipse-zenoh is not installed."""
    return RemoteRobot(endpoint, config, key_prefix)
