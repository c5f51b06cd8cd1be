#!/usr/bin/env python3
"""A custom planner: a figure of eight (flexion 10 deg at 0.25 Hz, abduction 5 deg at 0.5 Hz,
2 s min-jerk ramps, 3 cycles). Approach, limit check, pacing, supervision, smooth stop on
Ctrl-C and re-entry after a stall are the hiprehab package's."""
import argparse
import math
import sys

import hiprehab

ENV = hiprehab.Envelope(ramp_in_s=2.0, hold_s=12.0, ramp_out_s=2.0)
W = 2 * math.pi * 0.25


def figure_eight(t):
    a = ENV.apply(t, hiprehab.sine(t, math.radians(10), W))
    b = ENV.apply(t, hiprehab.sine(t, math.radians(5), 2 * W))
    return [a[0], b[0], 0.0], [a[1], b[1], 0.0], [a[2], b[2], 0.0]


def main(config, rate_hz):
    with hiprehab.connect(config) as robot:
        robot.wait_enabled(timeout_s=30)
        return robot.stream(figure_eight, rate_hz=rate_hz, duration_s=ENV.duration_s, name="figure-eight").exit_code


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", help="the daemon's configuration ([limits], robot.legs)")
    p.add_argument("--rate-hz", type=float, default=200.0)
    a = p.parse_args()
    sys.exit(hiprehab.exit_code_of(lambda: main(a.config, a.rate_hz), "custom_planner.py"))
