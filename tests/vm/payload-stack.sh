#!/bin/sh
# The whole stack over real SocketCAN (vcan0) in the PREEMPT_RT guest: emulator (the drives),
# hiprehabd, motor-io, logger, planner (a flexion sine), operator CLI. Captures the bus with
# candump. The host asserts in check-stack.sh. Timing under TCG is reported, not asserted.
# The drives' protocol comes from the kernel command line (run-vm-test.sh's HIPREHAB_VM_APPEND):
# hiprehab.backend=can (default: the MCU-style drives, docs/PROTOCOL.md §2) or
# hiprehab.backend=can_cia402 (CiA 402 servo drives, §9: SDO boot, power state machine).
#
# vm-require-bins: hiprehabd hiprehab-motor-io hiprehab-emulator hiprehab-logger hiprehab-planner hiprehab
set -eu
R=${RESULTS:-/results}
IF=${CAN_IFACE:-vcan0}
cfg=/etc/hiprehab/hiprehab.toml
cd "$R"
pids=""
var() { echo "$1" | tr - _; }
start() { name=$1; shift; "$@" > "$R/$name.log" 2>&1 & eval "pid_$(var "$name")=$!"; pids="$! $pids"; }
cleanup() { for p in $pids; do kill "$p" 2>/dev/null || true; done; sleep 2
            for p in $pids; do kill -9 "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
stop() { # name timeout_s: SIGTERM and wait, record the exit code
    eval "p=\$pid_$(var "$1")"; kill -TERM "$p" 2>/dev/null || true
    rc=0; wait "$p" || rc=$?; echo "$1 $rc" >> "$R/exit-codes.txt"
}

backend=can
for a in $(cat /proc/cmdline); do case $a in hiprehab.backend=*) backend=${a#hiprehab.backend=} ;; esac; done
case $backend in
    can) profile=mcu ;;
    can_cia402) profile=cia402 ;;
    *) echo "stack: unknown hiprehab.backend=$backend (can or can_cia402)"; exit 1 ;;
esac
echo "$backend" > backend.txt
echo "stack: backend $backend, emulator profile $profile"
uname -a > uname.txt
cat /sys/kernel/realtime > realtime.txt
candump -L "$IF" > candump.log 2> candump.err & pid_candump=$!; pids="$pid_candump $pids"
sleep 1
# The emulator plays the drives, hardware that no scheduler delays: SCHED_FIFO 60, below motor-io
# (70) and the daemon (80). At SCHED_OTHER, TCG's slow CPUs left it to the real-time threads'
# leftovers: 135-583 plant steps of >10 ms per run, 500 ms guarding trips (BENCHMARKS.md §4).
start emulator hiprehab-emulator --config "$cfg" --can "$IF" --profile "$profile" --priority 60
start hiprehabd hiprehabd --config "$cfg" --rt require --hgrm-dir "$R/timing"
sleep 3
# --command-timeout-ms: motor-io's watchdog (20 ms on the robot) widened for TCG, which stalls the
# daemon for tens of ms; a watchdog trip while enabled latches MotorFault in the daemon.
start motor-io hiprehab-motor-io --config "$cfg" --backend "$backend" --iface "$IF" --rt require --command-timeout-ms 250
start logger hiprehab-logger --config "$cfg" --out-dir "$R/logs" --name vm --continuous
# wait for motor feedback to flow (TCG is slow)
i=0
until hiprehab status --json > status-start.json 2>/dev/null && grep -q '"feedback_received": [1-9][0-9][0-9]' status-start.json; do
    i=$((i + 1)); [ "$i" -lt 60 ] || { echo "stack: no motor feedback after 60 s"; cat status-start.json || true; exit 1; }
    sleep 1
done
echo "stack: feedback flowing"
# Start-up faults (e.g. a drive heartbeat that TCG delayed past its timeout before the first
# command) are latched while Disabled, as on the robot; the operator procedure is reset, then
# enable. Record what was latched, then do exactly that.
sleep 2
hiprehab status --json > status-before-enable.json || true
i=0
until hiprehab enable --json > enable.json 2>&1; do
    i=$((i + 1))
    echo "stack: enable refused ($(cat enable.json | tr -d '\n' | cut -c1-300)); reset and retry"
    [ "$i" -lt 10 ] || { echo "stack: enable refused 10 times"; hiprehab status; exit 1; }
    hiprehab reset --json > reset-$i.json 2>&1 || true
    sleep 1
done
hiprehab-planner --config "$cfg" --exercise "sine:axis=x,amp_deg=20,freq_hz=0.25,cycles=2" --rate-hz 250 --wait-enabled-s 30 > planner.log 2>&1 || { echo "planner failed:"; cat planner.log; hiprehab status; exit 1; }
hiprehab status --json > status-end.json
hiprehab stats --json > stats.json
hiprehab disable --json > disable.json
sleep 1
for n in logger motor-io hiprehabd emulator; do stop "$n"; done
kill "$pid_candump" 2>/dev/null || true; wait "$pid_candump" 2>/dev/null || true
echo "stack: candump captured $(wc -l < candump.log) frames"
cat exit-codes.txt
cat stats.json
echo "stack: done"
