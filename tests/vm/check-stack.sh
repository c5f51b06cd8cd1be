#!/usr/bin/env bash
# Host-side assertions for payload-stack.sh: PREEMPT_RT confirmed, CAN frames both ways with
# the protocol's ids, no fault, tracking within a TCG-sized bound, a complete log, clean exits.
# Timing under TCG is printed, never asserted.
set -euo pipefail
out=${1:?usage: check-stack.sh <out-dir>}
fail() { echo "check-stack: FAIL: $*" >&2; exit 1; }
[[ $(cat "$out/realtime.txt") == 1 ]] || fail "/sys/kernel/realtime is not 1"
grep -q PREEMPT_RT "$out/uname.txt" || fail "uname does not say PREEMPT_RT"
log=$out/candump.log
[[ -s $log ]] || fail "no candump log"
backend=$(cat "$out/backend.txt" 2>/dev/null || echo can)
legs=$(cat "$out/legs.txt" 2>/dev/null || echo 1)
# One bus per leg (the config's can_ifaces and node_ids): vcan0 with nodes 1-3 (right leg),
# vcan1 with nodes 4-6 (left leg, hiprehab.legs=2). Every check below is made on each bus.
check_bus() { # IFACE FIRST_NODE
    local b=$1 n0=$2 n ids cmd
    cmd=$(printf '%03X' $((0x200 + n0)))
    grep -Eq "$b $cmd#[0-9A-F]{16}\b" "$log" || fail "$b: no leg command frames 0x$cmd (RPDO1 of the leg, DLC 8)"
    for n in $((n0 + 1)) $((n0 + 2)); do
        grep -Eq "$b $(printf '%03X' $((0x200 + n)))#" "$log" && fail "$b: command frames at 0x$(printf '%03X' $((0x200 + n))): the leg's command goes to its first node only"
    done
    grep -Eq "$b 080#( |$)" "$log" || fail "$b: no SYNC frames 0x080 (DLC 0)"
    for n in $n0 $((n0 + 1)) $((n0 + 2)); do
        grep -Eq "$b $(printf '%03X' $((0x180 + n)))#" "$log" || fail "$b: no feedback frames 0x$(printf '%03X' $((0x180 + n))) (TPDO, node $n)"
    done
    grep -Eq "$b (70$n0|$(printf '%03X' $((0x701 + n0)))|$(printf '%03X' $((0x702 + n0))))#" "$log" || fail "$b: no heartbeat frames from nodes $n0-$((n0 + 2))"
    if [[ $backend == can_cia402 ]]; then
        # CiA 402 (docs/PROTOCOL.md §9): the boot's SDO exchange with every drive, the master's
        # own heartbeat (node 127), and — decoded from the frames, not from our logs — the leg's
        # controlword reaching enable operation (0x000F) and every drive's TPDO1 statusword
        # reporting Operation enabled (CiA 402 mask 0x006F = 0x0027).
        for n in $n0 $((n0 + 1)) $((n0 + 2)); do
            grep -Eq "$b $(printf '%03X' $((0x600 + n)))#" "$log" || fail "$b: no SDO requests to node $n"
            grep -Eq "$b $(printf '%03X' $((0x580 + n)))#" "$log" || fail "$b: no SDO responses from node $n"
        done
        grep -Eq "$b 77F#05\b" "$log" || fail "$b: no master heartbeat 0x77F (operational)"
        python3 - "$log" "$b" "$n0" <<'PY' || fail "$b: the CiA 402 power state machine never reached Operation enabled on the wire"
import re, sys
log, bus, n0 = sys.argv[1], sys.argv[2], int(sys.argv[3])
cw_enabled, drives_enabled = False, set()
for line in open(log):
    m = re.search(bus + r" ([0-9A-F]{3})#([0-9A-F]*)", line)
    if not m:
        continue
    cob, data = int(m.group(1), 16), bytes.fromhex(m.group(2))
    if cob == 0x200 + n0 and len(data) == 8 and int.from_bytes(data[:2], "little") & 0x008F == 0x000F:
        cw_enabled = True
    if 0x180 + n0 <= cob <= 0x182 + n0 and len(data) == 8 and int.from_bytes(data[:2], "little") & 0x006F == 0x0027:
        drives_enabled.add(cob - 0x180)
print(f"check-stack: {bus} cia402 on the wire: controlword enable operation {cw_enabled}, drives in Operation enabled {sorted(drives_enabled)}")
sys.exit(0 if cw_enabled and drives_enabled == {n0, n0 + 1, n0 + 2} else 1)
PY
    fi
    local ncmd nfb nsync
    ncmd=$(grep -Ec "$b $cmd#" "$log" || true)
    nfb=$(grep -Ec "$b $(printf '%03X' $((0x180 + n0)))#|$b $(printf '%03X' $((0x181 + n0)))#|$b $(printf '%03X' $((0x182 + n0)))#" "$log" || true)
    nsync=$(grep -Ec "$b 080#" "$log" || true)
    (( ncmd > 1000 && nsync > 1000 && nfb > 3000 )) || fail "$b: too few frames: $ncmd commands, $nsync SYNC, $nfb feedback"
    echo "check-stack: $backend: $ncmd command, $nsync SYNC and $nfb feedback frames on $b"
}
check_bus vcan0 1
[[ $legs == 2 ]] && check_bus vcan1 4
# Each bus's measured load (bits on the wire per second of the capture, frames with their
# worst-case stuffing: 8·DLC + 47 bits, ×1.2 for the stuff bits of the header and data) against
# its 1 Mbit/s: the figure PROTOCOL §2.6/§9.6's arithmetic predicts, taken from the frames.
python3 - "$log" "$legs" <<'PY'
import re, sys
from collections import defaultdict
log, legs = sys.argv[1], int(sys.argv[2])
t = defaultdict(list); bits = defaultdict(float); ids = defaultdict(lambda: defaultdict(int))
for line in open(log):
    m = re.match(r"\((\d+\.\d+)\) (\S+) ([0-9A-F]{3})#([0-9A-F]*)", line)
    if not m:
        continue
    ts, bus, cob, data = float(m.group(1)), m.group(2), m.group(3), m.group(4)
    t[bus].append(ts); bits[bus] += (47 + 4 * len(data)) * 1.2; ids[bus][cob] += 1
for bus in sorted(t):
    if bus.startswith("vcanm") or len(t[bus]) < 2:
        continue
    span = t[bus][-1] - t[bus][0]
    top = ", ".join(f"0x{c} {n / span:.0f}/s" for c, n in sorted(ids[bus].items(), key=lambda x: -x[1])[:5])
    syncs = ids[bus].get("080", 0)
    per_cycle = bits[bus] / syncs if syncs else float("nan")
    print(f"check-stack: {bus}: {len(t[bus])} frames, {syncs} cycles (SYNC) in {span:.1f} s of the guest's clock; "
          f"{per_cycle:.1f} bits per cycle on the wire, i.e. {per_cycle / 1000 * 100:.1f} % of 1 Mbit/s at 1 kHz "
          f"(TCG ran {syncs / span:.0f} cycles/s: {bits[bus] / span / 1e6 * 100:.1f} % measured); busiest ids {top}")
PY
while read -r name rc; do [[ $rc == 0 ]] || fail "$name exited with $rc"; done < "$out/exit-codes.txt"
python3 - "$out" <<'PY'
import glob, json, sys
out = sys.argv[1]
def fail(m):
    print("check-stack: FAIL:", m, file=sys.stderr); sys.exit(1)
end = json.load(open(f"{out}/status-end.json"))
if end["state"] != "enabled" or end["faults"]:
    fail(f"end of motion: state {end['state']} faults {end['faults']}")
if end["counters"]["rejected_setpoints"] != 0:
    fail(f"{end['counters']['rejected_setpoints']} setpoints rejected")
sums = glob.glob(f"{out}/logs/*.summary.json")
if not sums: fail("no logger summary")
s = json.load(open(sums[0]))
c = s["counts"]
if c["missing"] != 0 or c["gaps"] != 0:
    fail(f"log incomplete: {c}")
if c["samples"] < 1500: fail(f"log too short (250 Hz in the VM): {c}")
segs = [g for g in s["segments"] if g["name"] == "flexion"]
if not segs: fail("no flexion segment in the log")
worst = max(m["max_error_after_first_period_deg"] for g in segs for m in g["motors"])
BOUND = 8.0   # degrees: under TCG the command→feedback round trip is ~2-8 ms p50 and 7–100 ms p99 (host: 0.04 ms); the host bound is 0.5°
# The bound must stay well below the motion's joint amplitude, or a motor that never moved would pass.
amp = max(abs(v) for g in segs for p in g["pose"] for v in p["amplitude_deg"])
if amp < 2 * BOUND: fail(f"reference amplitude {amp:.1f}° too small for a {BOUND}° tracking bound to prove motion")
if worst > BOUND: fail(f"tracking error {worst:.3f}° > {BOUND}° under TCG")
st = json.load(open(f"{out}/stats.json"))
us = lambda k, q: st[k][q] / 1000.0
print(f"check-stack: OK: {c['samples']} cycles logged, no gaps, worst tracking error {worst:.3f}°; "
      f"TCG timing (reported, not asserted): wake p50 {us('wake_latency','p50_ns'):.0f} µs p99 {us('wake_latency','p99_ns'):.0f} µs, "
      f"compute p50 {us('compute','p50_ns'):.0f} µs, round trip p50 {us('round_trip','p50_ns'):.0f} µs p99 {us('round_trip','p99_ns'):.0f} µs")
PY
if [[ $backend == can_cia402 && $legs == 1 ]]; then
    # The fault cases that followed the motion in the same boot (payload-stack.sh's fault_case).
    python3 "$(dirname "${BASH_SOURCE[0]}")/check-cia402-faults.py" "$out" || fail "CiA 402 fault cases (check-cia402-faults.py)"
fi
