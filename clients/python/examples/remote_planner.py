#!/usr/bin/env python3
"""A remote planner over Zenoh, through hiprehab-bridge: flexion 8 deg at 0.5 Hz with 1 s min-jerk
ramps. Approach, limit check, pacing, supervision, smooth stop on Ctrl-C and re-entry after a
stall are the hiprehab package's, as for a planner on the robot's computer."""
import argparse
import math
import sys

import hiprehab
from hiprehab import remote


def main(a):
    env = hiprehab.Envelope(ramp_in_s=1.0, hold_s=a.cycles * 2.0, ramp_out_s=1.0)
    flexion = lambda t: [[x, 0.0, 0.0] for x in env.apply(t, hiprehab.sine(t, math.radians(8), math.pi))]
    with remote.connect(a.connect, a.config) as robot:
        robot.wait_enabled(timeout_s=30)
        return robot.stream(flexion, rate_hz=a.rate_hz, duration_s=env.duration_s, name="remote-flexion").exit_code


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--connect", required=True, help="the bridge's Zenoh endpoint, tcp/<address>:<port>")
    p.add_argument("--config", help="the daemon's configuration ([limits], robot.legs)")
    p.add_argument("--rate-hz", type=float, default=100.0)
    p.add_argument("--cycles", type=int, default=3)
    a = p.parse_args()
    sys.exit(hiprehab.exit_code_of(lambda: main(a), "remote_planner.py"))
