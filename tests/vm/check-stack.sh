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
grep -Eq "vcan0 201#[0-9A-F]{16}\b" "$log" || fail "no leg command frames 0x201 (RPDO1 of the leg, DLC 8)"
grep -Eq "vcan0 20[23]#" "$log" && fail "command frames at 0x202/0x203: the leg's command goes to its first node only"
grep -Eq "vcan0 080#( |$)" "$log" || fail "no SYNC frames 0x080 (DLC 0)"
for id in 181 182 183; do grep -Eq "vcan0 $id#" "$log" || fail "no feedback frames 0x$id (TPDO, node ${id:2})"; done
grep -Eq "vcan0 70[123]#" "$log" || fail "no heartbeat frames 0x701-0x703"
backend=$(cat "$out/backend.txt" 2>/dev/null || echo can)
if [[ $backend == can_cia402 ]]; then
    # CiA 402 (docs/PROTOCOL.md §9): the boot's SDO exchange with every drive, the master's own
    # heartbeat (node 127), and — decoded from the frames, not from our logs — the leg's
    # controlword reaching enable operation (0x000F) and every drive's TPDO1 statusword reporting
    # Operation enabled (CiA 402 mask 0x006F = 0x0027).
    for n in 1 2 3; do
        grep -Eq "vcan0 60$n#" "$log" || fail "no SDO requests to node $n (0x60$n)"
        grep -Eq "vcan0 58$n#" "$log" || fail "no SDO responses from node $n (0x58$n)"
    done
    grep -Eq "vcan0 77F#05\b" "$log" || fail "no master heartbeat 0x77F (operational)"
    python3 - "$log" <<'PY' || fail "the CiA 402 power state machine never reached Operation enabled on the wire"
import re, sys
cw_enabled, drives_enabled = False, set()
for line in open(sys.argv[1]):
    m = re.search(r"vcan0 ([0-9A-F]{3})#([0-9A-F]*)", line)
    if not m:
        continue
    cob, data = int(m.group(1), 16), bytes.fromhex(m.group(2))
    if cob == 0x201 and len(data) == 8 and int.from_bytes(data[:2], "little") & 0x008F == 0x000F:
        cw_enabled = True
    if 0x181 <= cob <= 0x183 and len(data) == 8 and int.from_bytes(data[:2], "little") & 0x006F == 0x0027:
        drives_enabled.add(cob - 0x180)
print(f"check-stack: cia402 on the wire: controlword enable operation {cw_enabled}, drives in Operation enabled {sorted(drives_enabled)}")
sys.exit(0 if cw_enabled and drives_enabled == {1, 2, 3} else 1)
PY
fi
ncmd=$(grep -Ec 'vcan0 201#' "$log" || true); nfb=$(grep -Ec 'vcan0 18[123]#' "$log" || true)
nsync=$(grep -Ec 'vcan0 080#' "$log" || true)
(( ncmd > 1000 && nsync > 1000 && nfb > 3000 )) || fail "too few frames: $ncmd commands, $nsync SYNC, $nfb feedback"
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
echo "check-stack: $backend: $ncmd command, $nsync SYNC and $nfb feedback frames on vcan0"
if [[ $backend == can_cia402 ]]; then
    # The fault cases that followed the motion in the same boot (payload-stack.sh's fault_case).
    python3 "$(dirname "${BASH_SOURCE[0]}")/check-cia402-faults.py" "$out" || fail "CiA 402 fault cases (check-cia402-faults.py)"
fi
