#!/usr/bin/env python3
"""Round trip of one byte over a pty pair, both ends SCHED_FIFO, every 1 ms (BENCHMARKS.md §7).

The soak's serial link is a pty (motor-io ↔ hiprehab-emulator). On a kernel without PREEMPT_RT
a pty's bytes are handed to the other end by kernel work (kworker, SCHED_OTHER), which a loaded
host delays although no SCHED_FIFO thread is: run this beside `cyclictest -p 99 --spike` to see
the two apart.

    sudo bench/pty-rtt.py 40          # 40 s at FIFO 65 (between the emulator's 60 and motor-io's 70)
    sudo bench/pty-rtt.py 40 --priority 65 --slow-ms 5

Prints the round-trip distribution and each round trip above --slow-ms (CLOCK_MONOTONIC s, ms).
Exit 2 on bad arguments or without the right to SCHED_FIFO.
"""
import argparse
import os
import select
import sys
import threading
import time
import tty


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seconds", type=float)
    ap.add_argument("--priority", type=int, default=65)
    ap.add_argument("--slow-ms", type=float, default=5.0)
    a = ap.parse_args()
    if not (a.seconds > 0 and 1 <= a.priority <= 99 and a.slow_ms > 0):
        ap.error("seconds > 0, 1 ≤ priority ≤ 99, slow-ms > 0")
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    try:  # before the echo thread, which inherits it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.priority))
    except PermissionError as e:
        print(f"pty-rtt: SCHED_FIFO {a.priority}: {e}", file=sys.stderr)
        return 2

    def echo():
        while True:
            b = os.read(slave, 64)
            if not b:
                return
            os.write(slave, b)

    threading.Thread(target=echo, daemon=True).start()
    lat, slow = [], []
    end = time.monotonic() + a.seconds
    nxt = time.monotonic()
    while time.monotonic() < end:
        t0 = time.monotonic()
        os.write(master, b"x")
        if select.select([master], [], [], 1.0)[0]:
            os.read(master, 64)
        rt = time.monotonic() - t0
        lat.append(rt)
        if rt * 1e3 > a.slow_ms:
            slow.append((round(t0, 3), round(rt * 1e3, 1)))
        nxt += 0.001
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)
        else:
            nxt = time.monotonic()
    lat.sort()

    def q(p):
        return lat[min(len(lat) - 1, int(p * len(lat)))] * 1e3

    print(f"pty-rtt: {len(lat)} round trips at SCHED_FIFO {a.priority}: p50 {q(.5):.3f} ms, p99 {q(.99):.3f} ms, "
          f"p99.9 {q(.999):.2f} ms, max {lat[-1] * 1e3:.1f} ms; {len(slow)} above {a.slow_ms} ms")
    print("pty-rtt: slow (t_mono_s, ms):", slow)
    return 0


if __name__ == "__main__":
    sys.exit(main())
