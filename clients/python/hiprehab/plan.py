"""Plans: pure functions of time, and the pre-flight check (no shared memory, no iceoryx2).

The same steps as the Rust hiprehab-planner (clients/planner/src/plan.rs, check.rs): a
minimum-jerk approach from the robot's pose to the trajectory's start, the trajectory (mirrored
for the left leg, docs/CONVENTIONS.md), the smooth stop (:class:`StopRamp`) and the re-entry
after a stall (:class:`Reentry`), checked against ``[limits]`` of the daemon's configuration.
A plan maps plan time t (s) to ``{leg index: (pos, vel, acc)}``, rad, rad/s, rad/s^2.
"""

from __future__ import annotations

import math
import time

from .wire import AXIS_NAMES, EXIT_REFUSED, LEG_LEFT, LEG_MASK_LEFT, LEG_MASK_RIGHT


class PlannerError(Exception):
    """A planner stopped or refused; ``code`` is the process exit code (hiprehab-planner's)."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class Stopped(PlannerError):
    """SIGINT/SIGTERM before anything was published; ``code`` 128 + the signal."""


def now_ns() -> int:
    """CLOCK_MONOTONIC, ns: the protocol clock of every timestamp."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


# ----------------------------------------------------------------------------------------------
# Trajectory: pure functions of t -> (pos, vel, acc) per axis, rad
# ----------------------------------------------------------------------------------------------

def min_jerk(x: float):
    """s(x) = 10x^3 - 15x^4 + 6x^5 and its first two derivatives, x clamped to [0, 1]."""
    x = min(max(x, 0.0), 1.0)
    return (x ** 3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2, 60 * x * (1 - 3 * x + 2 * x * x))


class Envelope:
    """Amplitude envelope 0 -> 1 -> 0 with minimum-jerk ramps (hiprehab-core's
    trajectory::Envelope): :meth:`eval` gives (e, de/dt, d2e/dt2), :meth:`apply` multiplies a
    (pos, vel, acc) triple by it (product rule)."""

    def __init__(self, ramp_in_s, hold_s, ramp_out_s):
        self.ramp_in_s, self.hold_s, self.ramp_out_s = ramp_in_s, hold_s, ramp_out_s
        self.duration_s = ramp_in_s + hold_s + ramp_out_s

    def eval(self, t):
        if t <= 0 or t >= self.duration_s:
            return 0.0, 0.0, 0.0
        if t < self.ramp_in_s:
            r = self.ramp_in_s
            s, ds, dds = min_jerk(t / r)
            return s, ds / r, dds / (r * r)
        t_out = t - self.ramp_in_s - self.hold_s
        if t_out > 0:
            r = self.ramp_out_s
            s, ds, dds = min_jerk(t_out / r)
            return 1 - s, -ds / r, -dds / (r * r)
        return 1.0, 0.0, 0.0

    def apply(self, t, x):
        e, de, dde = self.eval(t)
        return e * x[0], de * x[0] + e * x[1], dde * x[0] + 2 * de * x[1] + e * x[2]


def sine(t, amplitude_rad, omega_rad_s, phase_rad=0.0):
    """A sin(w t + phase) with its first two derivatives."""
    s, c = math.sin(omega_rad_s * t + phase_rad), math.cos(omega_rad_s * t + phase_rad)
    return amplitude_rad * s, amplitude_rad * omega_rad_s * c, -amplitude_rad * omega_rad_s ** 2 * s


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
        self.phase, self.envelope = phase_rad, Envelope(ramp_s, cycles / freq_hz, ramp_s)
        self.duration_s = self.envelope.duration_s

    def sample(self, t):
        x = self.envelope.apply(t, sine(t, self.amp, self.w, self.phase))
        pos, vel, acc = list(self.center), [0.0] * 3, [0.0] * 3
        k = self.axis
        pos[k] += x[0]
        vel[k] = x[1]
        acc[k] = x[2]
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


class Trajectory:
    """A trajectory of your own: ``fn(t_s) -> (pos, vel, acc)`` (three angles each, rad, rad/s,
    rad/s^2, right-leg coordinates) for t in [0, duration_s]. Checked here: a finite duration in
    (0, 3600] s, finite values and at rest (every rate below 1e-6 rad/s) at both ends — the
    approach and the stop start and end at rest, a trajectory that started moving would ask the
    daemon for a velocity step."""

    MAX_DURATION_S = 3600.0
    REST_RATE_RAD_S = 1e-6

    def __init__(self, fn, duration_s, name="custom"):
        self.fn, self.name = fn, name
        if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and 0 < duration_s <= self.MAX_DURATION_S):
            raise PlannerError(EXIT_REFUSED, f"trajectory {name!r}: duration_s = {duration_s!r}: must be finite, > 0 and <= {self.MAX_DURATION_S} s")
        self.duration_s = float(duration_s)
        for end, t in (("start", 0.0), ("end", self.duration_s)):
            pos, vel, acc = self._call(t)
            if not all(math.isfinite(x) for x in (*pos, *vel, *acc)):
                raise PlannerError(EXIT_REFUSED, f"trajectory {name!r} at t = {t} s ({end}): not finite: {pos}, {vel}, {acc}")
            moving = [k for k in range(3) if abs(vel[k]) >= self.REST_RATE_RAD_S]
            if moving:
                k = moving[0]
                raise PlannerError(EXIT_REFUSED, f"trajectory {name!r} at t = {t} s ({end}): {AXIS_NAMES[k]} rate {vel[k]} rad/s; "
                                                 f"a trajectory must start and end at rest (rates below {self.REST_RATE_RAD_S} rad/s)")

    def _call(self, t):
        try:
            pos, vel, acc = self.fn(t)
            pos, vel, acc = [float(x) for x in pos], [float(x) for x in vel], [float(x) for x in acc]
        except (TypeError, ValueError) as e:
            raise PlannerError(EXIT_REFUSED, f"trajectory {self.name!r} at t = {t} s: must return (pos, vel, acc), three numbers each: {e}")
        if not (len(pos) == len(vel) == len(acc) == 3):
            raise PlannerError(EXIT_REFUSED, f"trajectory {self.name!r} at t = {t} s: must return (pos, vel, acc), three numbers each")
        return pos, vel, acc

    def sample(self, t):
        return self._call(min(max(t, 0.0), self.duration_s))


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


