#!/usr/bin/env bash
# Host-side assertions for payload-smoke.sh. Called by run-vm-test.sh as
#   check-smoke.sh <out-dir>
# after the guest's /results have been unpacked into <out-dir>.
set -euo pipefail
out=${1:?usage: check-smoke.sh <out-dir>}
log=$out/candump.log

fail() { echo "check-smoke: FAIL: $*" >&2; exit 1; }

[[ -s $log ]] || fail "$log missing or empty"

# candump -L format: "(1700000000.123456) vcan0 123#DEADBEEF"
grep -Eq '^\([0-9]+\.[0-9]+\) vcan0 123#DEADBEEF$' "$log" \
    || fail "frame 123#DEADBEEF not in candump.log"
grep -Eq '^\([0-9]+\.[0-9]+\) vcan0 1ABCDE00#0011223344556677$' "$log" \
    || fail "extended frame 1ABCDE00#0011223344556677 not in candump.log"

n=$(grep -Ec '^\([0-9]+\.[0-9]+\) vcan0 321#[0-9A-F]{16}$' "$log" || true)
[[ $n -eq 10 ]] || fail "expected 10 cangen frames with id 321, got $n"
# cangen -D i increments the first data byte: 00..09
for i in 0 1 2 3 4 5 6 7 8 9; do
    grep -Eq "vcan0 321#0${i}00000000000000\$" "$log" \
        || fail "cangen frame #$i (321#0${i}00000000000000) missing"
done

grep -q 'SCHED_FIFO' "$out/chrt.txt" || fail "chrt -f 80 did not give SCHED_FIFO"
grep -q 'priority: 80' "$out/chrt.txt" || fail "chrt -f 80 did not give priority 80"
grep -Eq 'T: 0 .*Max: *[0-9]+' "$out/cyclictest.txt" || fail "cyclictest printed no result line"

echo "check-smoke: OK ($(wc -l < "$log") CAN frames, $(grep -Eo 'Max: *[0-9]+' "$out/cyclictest.txt" | head -1) us under TCG)"
