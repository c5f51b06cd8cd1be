#!/bin/sh
# The CANopen interop payload (guest, cwd /results): three CiA 402 drives built on the
# independent `canopen` Python package (drive.py) on vcan0, and OUR stack against them —
# hiprehabd, hiprehab-motor-io --backend can_cia402, hiprehab-logger (CSV in logs/), the
# operator CLI (enable, a short hiprehab-planner sine, disable). The bus is captured with candump -L; events.txt holds the
# wall-clock time of each operator step (candump's clock), for the host's decoder (decode.py).
set -eu
R=${RESULTS:-/results}
IF=vcan0
D=/opt/hiprehab-canopen
cfg=/etc/hiprehab/hiprehab.toml
cd "$R"
pids=""
var() { echo "$1" | tr - _; }
start() { name=$1; shift; "$@" > "$R/$name.log" 2>&1 & eval "pid_$(var "$name")=$!"; pids="$! $pids"; }
cleanup() { for p in $pids; do kill "$p" 2>/dev/null || true; done; sleep 2
            for p in $pids; do kill -9 "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
stop() { # name: SIGTERM and wait, record the exit code
    eval "p=\$pid_$(var "$1")"; kill -TERM "$p" 2>/dev/null || true
    rc=0; wait "$p" || rc=$?; echo "$1 $rc" >> "$R/exit-codes.txt"
}
event() { echo "$1 $(date +%s.%N)" >> "$R/events.txt"; echo "payload: $1"; }
uname -a > uname.txt
cat /sys/kernel/realtime > realtime.txt
python3 -c 'import canopen, can; print("canopen", canopen.__version__, canopen.__file__); print("python-can", can.__version__, can.__file__)' > versions.txt
cat versions.txt
# The capture at SCHED_FIFO 50 (below the drives, the only other work above it is ours) with a
# 4 MB socket buffer: at SCHED_OTHER under TCG candump lost the odd frame behind the real-time
# processes (an SDO answer of a boot missing from the capture although motor-io got it).
chrt -f 50 candump -L -r 4194304 "$IF" > candump.log 2> candump.err & pid_candump=$!; pids="$pid_candump $pids"
sleep 1
# The drives are hardware that no scheduler delays: SCHED_FIFO 60, below motor-io (70) and the
# daemon (80), as payload-stack.sh runs our emulator. At SCHED_OTHER, on a loaded host, an SDO
# answer took > 1 s; at FIFO and 50 Hz the lagging interpreter starved the CLI (20 Hz here).
start drive chrt -f 60 python3 "$D/drive.py" --iface "$IF" --eds "$D/drive.eds" --nodes 1 2 3 --log "$R/drive-events.log"
i=0
until [ "$(cat drive-events.log 2>/dev/null | grep -c "powered on")" -ge 3 ]; do
    i=$((i + 1)); [ "$i" -lt 120 ] || { echo "payload: the python drives did not start"; cat drive.log; exit 1; }
    sleep 0.5
done
event drives-up
start hiprehabd hiprehabd --config "$cfg" --rt require
# the daemon's telemetry, every cycle (u, its terms, e): what the decoder cannot see on the bus
start logger hiprehab-logger --config "$cfg" --out-dir "$R/logs" --name canopen --continuous --csv
sleep 3
event motor-io-start
# --command-timeout-ms as payload-stack.sh (TCG); --sdo-timeout-ms 5000: the python drives answer
# an SDO request in 10-100+ ms under TCG (Rust emulator: well under motor-io's default 100 ms).
start motor-io hiprehab-motor-io --config "$cfg" --backend can_cia402 --iface "$IF" --rt require --command-timeout-ms 250 --sdo-timeout-ms 5000
i=0
until hiprehab status --json > status-start.json 2>/dev/null && grep -q '"feedback_received": [1-9][0-9][0-9]' status-start.json; do
    i=$((i + 1)); [ "$i" -lt 90 ] || { echo "payload: no motor feedback after 90 s"; cat status-start.json motor-io.log || true; exit 1; }
    sleep 1
done
event feedback-flowing
sleep 2
hiprehab status --json > status-before-enable.json || true
event enable
i=0
until hiprehab enable --json > enable.json 2>&1; do
    i=$((i + 1))
    echo "payload: enable refused ($(tr -d '\n' < enable.json | cut -c1-300)); reset and retry"
    [ "$i" -lt 10 ] || { echo "payload: enable refused 10 times"; hiprehab status; exit 1; }
    hiprehab reset --json > "reset-$i.json" 2>&1 || true
    sleep 1
done
echo "$i" > enable-retries.txt
event enabled
hiprehab-planner --config "$cfg" --exercise "sine:axis=x,amp_deg=15,freq_hz=0.25,cycles=1" --rate-hz 100 --wait-enabled-s 60 > planner.log 2>&1 \
    || { echo "payload: planner failed:"; cat planner.log; hiprehab status; exit 1; }
event motion-done
hiprehab status --json > status-end.json
hiprehab stats --json > stats.json || true
event disable
hiprehab disable --json > disable.json
sleep 3
hiprehab status --json > status-disabled.json
event stop
for n in logger motor-io hiprehabd drive; do stop "$n"; done
kill "$pid_candump" 2>/dev/null || true; wait "$pid_candump" 2>/dev/null || true
echo "payload: candump captured $(wc -l < candump.log) frames"
cat exit-codes.txt
echo "payload: done"
