#!/bin/sh
# Smoke payload for tests/vm/run-vm-test.sh: proves the SocketCAN path and
# SCHED_FIFO work inside the PREEMPT_RT guest. Runs as root under busybox sh.
#
# vm-require-bins:
#   (none: this payload only uses the guest's tools: busybox, can-utils,
#    cyclictest, chrt)
#
# Environment given by the guest init: RESULTS=/results (also the cwd),
# CAN_IFACE=vcan0, HIPREHAB_VM=1, HIPREHAB_IOX2_ROOT=/run/hiprehab.
# Everything written to $RESULTS comes back to the host; the host-side
# assertions live in check-smoke.sh.
set -eu
IF=${CAN_IFACE:-vcan0}
R=${RESULTS:-/results}

echo "smoke: interface $IF"
ip link show "$IF"

candump -L "$IF" > "$R/candump.log" 2> "$R/candump.err" &
cd_pid=$!
# give candump time to bind its raw socket (TCG is slow)
sleep 1

cansend "$IF" 123#DEADBEEF
cansend "$IF" 1ABCDE00#0011223344556677   # 29-bit id
# 10 frames, id 0x321, dlc 8, incrementing payload, 2 ms gap
cangen "$IF" -n 10 -g 2 -I 321 -L 8 -D i
sleep 1

kill "$cd_pid"
wait "$cd_pid" || true
echo "smoke: candump captured $(wc -l < "$R/candump.log") frames"
cat "$R/candump.log"

# SCHED_FIFO + mlockall must work for root in the guest (the daemon uses
# FIFO 80 on CPU 1). Latency numbers under TCG are meaningless; only the
# fact that it runs is checked.
chrt -f 80 sh -c 'chrt -p $$' > "$R/chrt.txt"
cat "$R/chrt.txt"
cyclictest -m -q -p 80 -t 1 -a 1 -i 1000 -l 1000 > "$R/cyclictest.txt"
cat "$R/cyclictest.txt"
echo "smoke: done"
