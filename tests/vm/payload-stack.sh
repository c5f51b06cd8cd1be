#!/bin/sh
# The whole stack over real SocketCAN (vcan0; vcan1 too with both legs) in the PREEMPT_RT guest: emulator (the drives),
# hiprehabd, motor-io, logger, planner (a flexion sine), operator CLI. Captures the bus with
# candump. The host asserts in check-stack.sh. Timing under TCG is reported, not asserted.
# The drives' protocol comes from the kernel command line (run-vm-test.sh's HIPREHAB_VM_APPEND):
# hiprehab.backend=can (default: the MCU-style drives, docs/PROTOCOL.md §2) or
# hiprehab.backend=can_cia402 (CiA 402 servo drives, §9: SDO boot, power state machine).
# hiprehab.legs=2 runs both legs, one bus each (vcan0, vcan1), the motion part only.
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
legs=1
for a in $(cat /proc/cmdline); do
    case $a in hiprehab.backend=*) backend=${a#hiprehab.backend=} ;; hiprehab.legs=*) legs=${a#hiprehab.legs=} ;; esac
done
# hiprehab.legs=2: both legs, one bus each (issue 13: right leg on vcan0 with nodes 1-3, left leg
# on vcan1 with nodes 4-6, the config's node_ids); the motion part only, no fault cases.
case $legs in
    1) mio_iface="--iface $IF"; emu_can="--can $IF"; buses=$IF ;;
    2) sed -e 's/^legs = \["right"\]/legs = ["right", "left"]/' -e 's/^can_ifaces = \["vcan0"\]/can_ifaces = ["vcan0", "vcan1"]/' "$cfg" > /tmp/hiprehab-2legs.toml
       cfg=/tmp/hiprehab-2legs.toml
       grep -q '^legs = \["right", "left"\]' "$cfg" && grep -q '^can_ifaces = \["vcan0", "vcan1"\]' "$cfg" || { echo "stack: could not make the two-leg config"; exit 1; }
       mio_iface=""; emu_can="--can vcan0 --can vcan1"; buses="vcan0 vcan1" ;;
    *) echo "stack: hiprehab.legs=$legs (1 or 2)"; exit 1 ;;
esac
# Both legs with CiA 402 drives: 125 Hz in the guest. Under TCG the emulated CPU cannot answer
# six drives' SYNCs (four frames each) on two buses at 250 Hz: runs of 2026-12-17/18 lost answers
# to 40-46 % of the SYNCs and ran blind for up to 120 ms (motor-io's "answers missing in time").
# The wire's arithmetic is per cycle (bits per SYNC), so the bus budget measured is the same;
# `hiprehab analyze` gives this PD 14.0 / 10.4 dB and 58 / 51 ° at 6 / 12 ms feedback age at
# 125 Hz (15.8 / 11.6 dB, 61 / 54 ° at 250 Hz). The watchdogs stay at the same time in cycles
# of the longer period (50 × 8 ms = 100 × 4 ms), the answer window at 3/4 of the period.
if [ "$legs" = 2 ] && [ "$backend" = can_cia402 ]; then
    sed -i -e 's/^period_s = 0.004 .*/period_s = 0.008/' -e 's/^feedback_timeout_s = 0.003/feedback_timeout_s = 0.006/' \
        -e 's/^feedback_timeout_cycles = 100/feedback_timeout_cycles = 50/' -e 's/^max_late_cycles_in_row = 100 /max_late_cycles_in_row = 50 /' \
        -e 's/^\[controller\].*/&\nvelocity_observer_hz = 40.0/' "$cfg"
    grep -q '^period_s = 0.008' "$cfg" && grep -q '^feedback_timeout_cycles = 50' "$cfg" && grep -q '^velocity_observer_hz = 40.0' "$cfg" \
        || { echo "stack: could not make the two-leg CiA 402 config"; exit 1; }
fi
echo "$legs" > legs.txt
case $backend in
    can) profile=mcu ;;
    can_cia402) profile=cia402 ;;
    *) echo "stack: unknown hiprehab.backend=$backend (can or can_cia402)"; exit 1 ;;
esac
echo "$backend" > backend.txt
echo "stack: backend $backend, emulator profile $profile"
uname -a > uname.txt
cat /sys/kernel/realtime > realtime.txt
candump -L $buses > candump.log 2> candump.err & pid_candump=$!; pids="$pid_candump $pids"
sleep 1
# The emulator plays the drives, hardware that no scheduler delays: SCHED_FIFO 60, below motor-io
# (70) and the daemon (80). At SCHED_OTHER, TCG's slow CPUs left it to the real-time threads'
# leftovers: 135-583 plant steps of >10 ms per run, 500 ms guarding trips (BENCHMARKS.md §4).
start emulator hiprehab-emulator --config "$cfg" $emu_can --profile "$profile" --priority 60
start hiprehabd hiprehabd --config "$cfg" --rt require --hgrm-dir "$R/timing"
sleep 3
# --command-timeout-ms: motor-io's watchdog (20 ms on the robot) widened for TCG, which stalls the
# daemon for tens of ms; a watchdog trip while enabled latches MotorFault in the daemon.
start motor-io hiprehab-motor-io --config "$cfg" --backend "$backend" $mio_iface --rt require --command-timeout-ms 250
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
if [ "$backend" != can_cia402 ] || [ "$legs" = 2 ]; then
    for n in logger motor-io hiprehabd emulator; do stop "$n"; done
else
    # The daemon stays up for the fault cases below (a motor-io restart is a fault it latches
    # while Disabled, reset as on the robot).
    for n in logger motor-io emulator; do stop "$n"; done
fi
kill "$pid_candump" 2>/dev/null || true; wait "$pid_candump" 2>/dev/null || true
echo "stack: candump captured $(wc -l < candump.log) frames"

# ---- CiA 402 fault cases (issue 13 item 7) ----------------------------------------------------
# Each case: a fresh emulator with one injection and a fresh motor-io (the drives boot again),
# its own candump of vcan0 plus a marker bus vcanm (cansend vcanm 7E0#NN after each step of this
# script, so the host orders the steps against the frames by the capture alone), its own logger
# (CSV: the daemon's telemetry, measured angles and motor fault bits). The host judges in
# check-cia402-faults.sh; this script only records (a case never stops the others).
# Boot cases: motor-io must refuse to start, naming node, object and abort code, and nothing is
# enabled. Run-time cases: the emulator holds its timed injection (--arm-on-sigusr1) until the
# operator enabled and a planned motion streams (TCG makes start-up times vary by tens of
# seconds), then SIGUSR1 arms it and it fires INJ_S later; the script waits for the latched
# fault, records the state, waits HOLD_S (no motion may follow), records again, then tries the
# operator's reset.
INJ_S=1
HOLD_S=4
up() { cut -d' ' -f1 /proc/uptime; }
upi() { cut -d. -f1 /proc/uptime; }
mark() { cansend vcanm "7E0#$1" 2>/dev/null || true; }
now_state() { hiprehab status --json 2>/dev/null | sed -n 's/^  "state": "\(.*\)",$/\1/p'; }
fault_case() { # case kind(boot|run) emulator-injection-args...
    fc=$1; kind=$2; shift 2
    d=faults/$fc; mkdir -p "$d"
    echo "$kind $*" > "$d/case.txt"
    echo "stack: fault case $fc ($kind): emulator $*"
    candump -L vcan0 vcanm > "$d/candump.log" 2> "$d/candump.err" & cpid=$!; pids="$cpid $pids"
    sleep 1
    hiprehab status --json > "$d/status-before.json" 2>&1 || true
    echo "inj_s $INJ_S" > "$d/timeline.txt"; echo "emulator_start $(up)" >> "$d/timeline.txt"
    mark 01
    arm=""; [ "$kind" = boot ] || arm=--arm-on-sigusr1
    start "emu-$fc" hiprehab-emulator --config "$cfg" --can vcan0 --profile cia402 --priority 60 $arm "$@"
    # --sdo-timeout-ms: the boot's SDO answers within 1 s, not 100 ms (TCG on a loaded host).
    start "mio-$fc" hiprehab-motor-io --config "$cfg" --backend can_cia402 --iface vcan0 --rt require --command-timeout-ms 250 --sdo-timeout-ms 1000
    if [ "$kind" = boot ]; then
        eval "p=\$pid_$(var "mio-$fc")"
        t_end=$(($(upi) + 60)); while kill -0 "$p" 2>/dev/null && [ "$(upi)" -lt "$t_end" ]; do sleep 1; done
        rc=0; kill -0 "$p" 2>/dev/null && { echo "motor-io still running after 60 s" >> "$d/notes.txt"; kill -TERM "$p"; }
        wait "$p" || rc=$?
        echo "$rc" > "$d/motor-io-exit.txt"
        mark 02
        hiprehab status --json > "$d/status-after.json" 2>&1 || true
        hiprehab enable --json > "$d/enable.json" 2>&1 || true
        sleep 2
        hiprehab status --json > "$d/status-end.json" 2>&1 || true
        mark 03
    else
        start "log-$fc" hiprehab-logger --config "$cfg" --out-dir "$d/logs" --name "$fc" --continuous --csv --quiet
        eval "mp=\$pid_$(var "mio-$fc")"; eval "ep=\$pid_$(var "emu-$fc")"
        skip=""; ppid=""; retry=""
        # Every wait is bounded by the guest clock (a status call alone can take seconds under TCG)
        # and gives up at once when motor-io died; what happened goes to notes.txt and the console.
        # A failure before the injection is armed is TCG's, not the case's verdict: run_case retries.
        note() { echo "$*" >> "$d/notes.txt"; echo "stack: fault case $fc: $*"; tail -n 3 "$R/mio-$fc.log" | cut -c1-400; skip=1; [ -n "$armed" ] || retry=1; }
        armed=""
        counter() { hiprehab status --json 2>/dev/null | sed -n "s/.*\"$1\": \([0-9]*\).*/\1/p"; }
        base=$(sed -n 's/.*"feedback_received": \([0-9]*\).*/\1/p' "$d/status-before.json"); base=${base:-0}
        t_end=$(($(upi) + 60))
        while :; do
            kill -0 "$mp" 2>/dev/null || { note "motor-io exited during start-up"; break; }
            n=$(counter feedback_received); [ "${n:-0}" -gt $((base + 100)) ] && break
            [ "$(upi)" -lt "$t_end" ] || { note "no motor feedback within 60 s"; break; }
            sleep 1
        done
        if [ -z "$skip" ]; then
            t_end=$(($(upi) + 60))
            until hiprehab enable --json > "$d/enable.json" 2>&1; do
                [ "$(upi)" -lt "$t_end" ] || { note "enable refused for 60 s: $(tr -d '\n' < "$d/enable.json" | cut -c1-300)"; break; }
                hiprehab reset --json >> "$d/resets-before-enable.json" 2>&1 || true
                sleep 1
            done
        fi
        if [ -z "$skip" ]; then
            echo "enabled $(up)" >> "$d/timeline.txt"
            mark 02
            hiprehab-planner --config "$cfg" --exercise "sine:axis=x,amp_deg=20,freq_hz=0.25,cycles=10" --rate-hz 250 --wait-enabled-s 30 > "$d/planner.log" 2>&1 & ppid=$!
            # arm the injection once the motion streams: 1.5 s of setpoints accepted (250 Hz)
            a0=$(counter accepted_setpoints); a0=${a0:-0}; t_end=$(($(upi) + 60))
            while :; do
                kill -0 "$ppid" 2>/dev/null || { note "the planner ended before the injection: $(tail -n 2 "$d/planner.log" | tr '\n' ' ')"; break; }
                a=$(counter accepted_setpoints); [ "${a:-0}" -gt $((a0 + 375)) ] && break
                [ "$(upi)" -lt "$t_end" ] || { note "the motion did not stream within 60 s"; break; }
                sleep 1
            done
        fi
        if [ -z "$skip" ]; then st=$(now_state); [ "$st" = enabled ] || note "state $st before the injection: $(hiprehab status 2>&1 | head -n 2 | tr '\n' ' ')"; fi
        if [ -z "$skip" ]; then
            kill -USR1 "$ep"; armed=1
            echo "armed $(up)" >> "$d/timeline.txt"
            mark 0A
            t_end=$(($(upi) + INJ_S + 40)); st=""
            while :; do
                st=$(now_state); [ "$st" = fault ] && break
                [ "$(upi)" -lt "$t_end" ] || { note "no fault latched within $((INJ_S + 40)) s of the injection (state ${st:-?})"; break; }
                sleep 1
            done
            echo "fault_seen $(up) state ${st:-?}" >> "$d/timeline.txt"
        fi
        mark 03
        hiprehab status --json > "$d/status-fault.json" 2>&1 || true
        sleep "$HOLD_S"
        hiprehab status --json > "$d/status-hold.json" 2>&1 || true
        mark 04
        prc=none
        if [ -n "$ppid" ]; then
            prc=0; kill -0 "$ppid" 2>/dev/null && { echo "planner still running after the hold" >> "$d/notes.txt"; kill -TERM "$ppid"; }
            wait "$ppid" || prc=$?
        fi
        echo "$prc" > "$d/planner-exit.txt"
        # The operator's reset: clears only faults whose cause is gone, never enables. The first
        # one also makes motor-io send the drives' fault reset, so the drive's fault bits may go
        # only after it: as on the robot, the operator tries again (at most 3 resets, 1 s apart).
        for i in 1 2 3; do
            hiprehab reset --json > "$d/reset.json" 2>&1 && break
            cp "$d/reset.json" "$d/reset-refused-$i.json"; sleep 1
        done
        mark 05
        sleep 3
        hiprehab status --json > "$d/status-reset.json" 2>&1 || true
        mark 06
        eval "p=\$pid_$(var "log-$fc")"; kill -TERM "$p" 2>/dev/null || true; wait "$p" || echo "logger $?" >> "$d/notes.txt"
        eval "p=\$pid_$(var "mio-$fc")"; kill -TERM "$p" 2>/dev/null || true; rc=0; wait "$p" || rc=$?
        echo "$rc" > "$d/motor-io-exit.txt"
    fi
    echo "end $(up)" >> "$d/timeline.txt"
    eval "p=\$pid_$(var "emu-$fc")"; kill -TERM "$p" 2>/dev/null || true; rc=0; wait "$p" || rc=$?
    echo "$rc" > "$d/emulator-exit.txt"
    sleep 1
    kill "$cpid" 2>/dev/null || true; wait "$cpid" 2>/dev/null || true
    mv "$R/emu-$fc.log" "$d/emulator.log"; mv "$R/mio-$fc.log" "$d/motor-io.log"
    [ ! -f "$R/log-$fc.log" ] || mv "$R/log-$fc.log" "$d/logger.log"
    echo "stack: fault case $fc: $(wc -l < "$d/candump.log") frames, $(cat "$d/timeline.txt" | tr '\n' ' ')"
}
if [ "$backend" = can_cia402 ] && [ "$legs" = 1 ]; then
    cp "$cfg" config.toml
    ip link add dev vcanm type vcan && ip link set up vcanm
    t_faults=$(up)
    # hiprehab.fault_cases=a,b on the kernel command line runs only those (debugging); a case
    # that would start after the time budget (the guest's payload time-out less 150 s, so the
    # results still come back) is recorded as not run, and the host check fails on it.
    only=""
    for a in $(cat /proc/cmdline); do case $a in hiprehab.fault_cases=*) only=",${a#hiprehab.fault_cases=}," ;; esac; done
    budget=$(($(sed -n 's/^PAYLOAD_TIMEOUT=//p' /etc/hiprehab-vm/vm.conf 2>/dev/null || echo 360) - 150))
    run_case() { # at most 3 attempts of a case whose stack failed before the injection
        case $only in ""|*",$1,"*) ;; *) return 0 ;; esac
        if [ "$(upi)" -ge "$budget" ]; then
            mkdir -p "faults/$1"; echo "not run: the payload's time budget (${budget} s of uptime) was used up" > "faults/$1/notes.txt"
            echo "stack: fault case $1: not run (time budget)"; return 0
        fi
        for attempt in 1 2 3; do
            retry=""; fault_case "$@"
            [ -n "$retry" ] && [ "$attempt" -lt 3 ] || break
            mv "faults/$1" "faults/$1.attempt$attempt"
            echo "stack: fault case $1: attempt $attempt failed before the injection; again"
        done
    }
    run_case sdo-abort boot --sdo-abort-index 0x6060
    run_case slow-boot boot --boot-delay-ms 5000
    run_case emcy run --emcy "1:$INJ_S"
    run_case heartbeat-loss run --heartbeat-stop-after "$INJ_S"
    run_case missed-sync run --miss-sync-every 1 --miss-sync-after "$INJ_S"
    run_case bus-off run --bus-off-after "$INJ_S"
    echo "stack: fault cases took $(awk -v a="$t_faults" -v b="$(up)" 'BEGIN { printf "%.0f", b - a }') s (guest uptime)"
    stop hiprehabd
fi
cat exit-codes.txt
cat stats.json
echo "stack: done"
