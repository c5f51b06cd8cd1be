"""hiprehab Python planner: a per-axis sine exercise streamed to hiprehabd as PoseSetpoint.

An external planner in Python on the `hiprehab` package (clients/python, iceoryx2 from PyPI
pinned to the version of the Rust crate, 0.10.0): the exercise below is its trajectory,
everything else — connection, check, pacing, supervision, smooth stop, re-entry — is the
package's (`hiprehab.connect`, `Robot.wait_enabled`, `Robot.stream`). It speaks the protocol of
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

    hiprehab-planner-py --axis x --amp-deg 10 --freq-hz 0.5 --cycles 3
    hiprehab-planner-py --check --axis y --amp-deg 30 --freq-hz 1 --cycles 5

Exit codes: 0 done, 1 runtime error, 2 invalid input / limit violation, 3 another setpoint
publisher exists, 4 not Enabled in time, 5 daemon left Enabled or stopped accepting,
130/143 stopped by SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import math
import sys

from .plan import Plan, PlannerError, SineExercise, check_plan, mirrored
from .robot import LEG_NAMES, connect, exit_code_of
from .wire import AXES, EXIT_OK, EXIT_REFUSED, LEG_LEFT, LEG_RIGHT


def parse_args(argv):
    p = argparse.ArgumentParser(prog="hiprehab-planner-py", description=__doc__.split("\n")[0])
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
    from .plan import load_config

    limits, cfg_mask, hold_s = load_config(args.config)
    if 4.0 / args.rate_hz > hold_s:
        raise PlannerError(EXIT_REFUSED, f"--rate-hz {args.rate_hz}: four periods exceed daemon.setpoint_hold_s = {hold_s} s")
    exercise = SineExercise(args.center_rad, AXES[args.axis], math.radians(args.amp_deg), args.freq_hz, args.cycles,
                            args.ramp_s, math.radians(args.phase_deg))
    legs = [l for l in (LEG_RIGHT, LEG_LEFT) if cfg_mask & (1 << l)]
    approach_rate = math.radians(args.approach_rate_deg_s)

    def build(current):
        return Plan(legs, current, exercise, approach_rate, args.approach_min_s)

    if args.check:
        plan = build({l: (mirrored(args.from_rad) if l == LEG_LEFT else args.from_rad) for l in legs})
        s = check_plan(plan, limits, args.rate_hz, LEG_NAMES)
        print(f"plan: {s['duration_s']:.3f} s ({plan.approach_s:.3f} s approach), {s['setpoints']} setpoints at {args.rate_hz} Hz; "
              f"peak rate {max(s['peak_rate_deg_s']):.2f} deg/s (limit {limits['max_rate_deg_s']}), "
              f"peak accel {max(s['peak_accel_deg_s2']):.1f} deg/s^2 (limit {limits['max_accel_deg_s2']}): OK")
        return EXIT_OK
    # Fail before touching shared memory if the exercise itself is out of limits.
    check_plan(build({l: exercise.sample(0.0)[0] if l == LEG_RIGHT else mirrored(exercise.sample(0.0)[0]) for l in legs}), limits, args.rate_hz, LEG_NAMES)

    with connect(args.config) as robot:
        robot.wait_enabled(args.wait_enabled_s, require=not args.no_wait_enabled)
        r = robot.stream(exercise, rate_hz=args.rate_hz, approach_rate_deg_s=args.approach_rate_deg_s, approach_min_s=args.approach_min_s)
        return r.exit_code


def main(argv=None):
    sys.exit(exit_code_of(lambda: run(sys.argv[1:] if argv is None else argv), "hiprehab_planner.py"))


if __name__ == "__main__":
    main()
