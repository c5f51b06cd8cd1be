#!/usr/bin/env python3
"""A reproducible model of this VM's noisy host, for robustness runs (BENCHMARKS.md §5).

The shared VM freezes single vCPUs for 4-25 ms several times a minute, more in its noisy phases
(cyclictest's own maximum). This takes one CPU away the same way: a SCHED_FIFO 99 thread, pinned
to a random CPU, spins for a random 5..MAX_MS ms, every 0.3-1.5 s, until DURATION_S has passed.
Everything below priority 99 on that CPU is frozen meanwhile, as under a hypervisor's steal.
It spins for at most ~2 % of the time, far inside sched_rt_runtime_us (95 %).

Usage (as root): bench/noisy-host.py [DURATION_S=60] [MAX_MS=25] & <the run to stress>
Prints the number of stalls it made on exit. Add `sh -c 'while :; do :; done' &` for a busy
neighbour as well.
"""
import os
import random
import sys
import time

duration_s = float(sys.argv[1]) if len(sys.argv) > 1 else 60.0
max_ms = float(sys.argv[2]) if len(sys.argv) > 2 else 25.0
if not 5.0 <= max_ms <= 200.0:
    sys.exit("noisy-host: MAX_MS must be within 5..200")
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
cpus = sorted(os.sched_getaffinity(0))
end = time.monotonic() + duration_s
stalls = 0
longest_ms = 0.0
while time.monotonic() < end:
    time.sleep(random.uniform(0.3, 1.5))
    os.sched_setaffinity(0, {random.choice(cpus)})
    ms = random.uniform(5.0, max_ms)
    until = time.perf_counter() + ms / 1000.0
    while time.perf_counter() < until:
        pass
    stalls += 1
    longest_ms = max(longest_ms, ms)
print(f"noisy-host: {stalls} stalls of 5-{max_ms:.0f} ms (longest {longest_ms:.1f} ms) over {duration_s:.0f} s on CPUs {cpus}", file=sys.stderr)
