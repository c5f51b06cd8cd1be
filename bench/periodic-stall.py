#!/usr/bin/env python3
"""A periodic stall of one CPU: spin BUSY_S seconds, sleep GAP_S seconds, forever.

Run it at SCHED_FIFO 99 on the CPU to take away (a model of the CI machine's bad spells, in
which the daemon wakes late every few tens of ms without a pause; BENCHMARKS.md §5):

    chrt -f 99 taskset -c 1 bench/periodic-stall.py 0.0018 0.045 &
    chrt -f 99 taskset -c 0 bench/periodic-stall.py 0.0018 0.1 &
    cargo test -p hiprehab-tests --test daemon_stack --test planners -- --test-threads=1 --nocapture
    pkill -f periodic-stall.py

Unlike bench/noisy-host.py (random stalls, 0.3-1.5 s apart) it leaves no 100 ms gap between
stalls, the worst case for the tracking judges' recovery windows.
"""
import sys
import time

busy_s, gap_s = float(sys.argv[1]), float(sys.argv[2])
while True:
    t = time.monotonic()
    while time.monotonic() - t < busy_s:
        pass
    time.sleep(gap_s)
