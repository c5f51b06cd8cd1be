#!/usr/bin/env bash
# Soak of the whole stack on the emulator (BENCHMARKS.md, "Soak"): hiprehabd, motor-io (serial)
# and hiprehab-emulator --pty run for the whole time; therapy sessions (hiprehab-planner, a new
# process each) run back to back while Enabled; the logger is stopped and restarted every
# --restart-every-s. Checked: every session ends well (or by an explained fault), every logger run
# records 0 telemetry gaps, the RSS of the long-running processes stays flat (sampled every
# --sample-s into rss.csv), and the daemon stays Enabled with no fault — or every fault it
# latched is explained: this shared VM stalls whole vCPUs for 4–20 ms, so hiprehab-soak-judge
# (tests/src/bin) holds each logger run's faults against an independent witness run beside it
# (cyclictest --spike, one SCHED_FIFO 99 thread per CPU at the control period): a timing fault
# inside a witnessed stall's recovery window is explained (reset, enable, go on), anything else
# fails the soak. Verdicts with their evidence in judge.tsv.
#   bench/soak.sh --minutes 60                 # the 1 h soak
#   bench/soak.sh --minutes 1.5 --restart-every-s 30    # the CI variant (tests/run-all.sh)
# Binaries from $HIPREHAB_BIN_DIR (default target/release if built, else target/debug).
# On a shared machine with kernel.sched_autogroup_enabled = 1, `nice` orders processes only
# within their session's autogroup: put the other sessions' groups at nice 19
# (echo 19 > /proc/PID/autogroup) or they delay the pty's kernel work (BENCHMARKS.md §7).
# Exit 0 only if every check holds; the figures are printed and kept in --out (default a
# temporary directory, kept on failure).
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=60 restart_s=180 sample_s=10 out= session=config/sessions/demo-short.toml
max_rss_growth_kb=2048
while (($#)); do
    case $1 in
        --minutes) minutes=$2; shift 2 ;;
        --restart-every-s) restart_s=$2; shift 2 ;;
        --sample-s) sample_s=$2; shift 2 ;;
        --session) session=$2; shift 2 ;;
        --out) out=$2; shift 2 ;;
        -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "soak: unknown argument $1" >&2; exit 2 ;;
    esac
done
bin=${HIPREHAB_BIN_DIR:-}
if [[ -z $bin ]]; then
    bin=target/release; [[ -x $bin/hiprehabd ]] || bin=target/debug
fi
for b in hiprehabd hiprehab-motor-io hiprehab-emulator hiprehab-logger hiprehab-planner hiprehab hiprehab-soak-judge; do
    [[ -x $bin/$b ]] || { echo "soak: $bin/$b not built (cargo build --workspace --bins)" >&2; exit 2; }
done
command -v cyclictest >/dev/null || { echo "soak: cyclictest not found (apt-get install rt-tests; tests/setup.sh)" >&2; exit 2; }
[[ -n $out ]] || out=$(mktemp -d /tmp/hiprehab-soak.XXXXXX)
mkdir -p "$out/logs"
export HIPREHAB_IOX2_PREFIX="hrsoak$$_" HIPREHAB_IOX2_ROOT="/tmp/hrsoak$$"
# The shipped config with the watchdogs widened as the tests widen them
# (tests/src/lib.rs test_config: this shared VM stalls single processes for 4–20 ms);
# every other bound is production's.
cfg=$out/hiprehab.toml
sed -e 's/^feedback_timeout_cycles = .*/feedback_timeout_cycles = 50   # soak: widened watchdog/' \
    -e 's/^motor_io_dead_s = .*/motor_io_dead_s = 0.1   # soak: widened watchdog/' config/hiprehab.toml >"$cfg"
grep -q '^feedback_timeout_cycles = 50' "$cfg" && grep -q '^motor_io_dead_s = 0.1' "$cfg" \
    || { echo "soak: could not widen the watchdogs in $cfg" >&2; exit 2; }
pids=() logger= witness=
cleanup() {
    "$bin/hiprehab" disable >/dev/null 2>&1 || true
    for p in "${pids[@]}" ${logger:+"$logger"} ${witness:+"$witness"}; do kill -INT "$p" 2>/dev/null || true; done
    sleep 1
    for p in "${pids[@]}" ${logger:+"$logger"} ${witness:+"$witness"}; do kill -KILL "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$HIPREHAB_IOX2_ROOT"
    rm -f /dev/shm/"$HIPREHAB_IOX2_PREFIX"*
}
trap cleanup EXIT
cli() { "$bin/hiprehab" "$@"; }

# the emulator plays hardware the host never delays: SCHED_FIFO 60 when allowed, as in the tests
"$bin/hiprehab-emulator" --config "$cfg" --pty --pty-link "$out/emulator.pty" --priority 60 >"$out/emulator.out" 2>&1 &
emu=$!; pids+=("$emu")
for _ in $(seq 100); do [[ -s $out/emulator.pty ]] && break; sleep 0.1; done
[[ -s $out/emulator.pty ]] || { echo "soak: the emulator did not start" >&2; cat "$out/emulator.out" >&2; exit 1; }
"$bin/hiprehabd" --config "$cfg" --rt degrade >"$out/hiprehabd.out" 2>&1 &
daemon=$!; pids+=("$daemon")
for _ in $(seq 100); do cli status >/dev/null 2>&1 && break; sleep 0.1; done
"$bin/hiprehab-motor-io" --config "$cfg" --rt degrade --backend serial --serial-device "$(cat "$out/emulator.pty")" >"$out/motor-io.out" 2>&1 &
mio=$!; pids+=("$mio")
sleep 2
# The witness: cyclictest on an absolute grid at the control period, one thread per CPU at
# SCHED_FIFO 99, every wake-up later than one period recorded with its CLOCK_MONOTONIC time
# (printed when it ends: one witness per logger run, started before it, stopped after it);
# --default-system: it leaves the host as it is (no /dev/cpu_dma_latency 0).
period_us=$(awk -F= '/^\[/ { sec = $0; sub(/[ \t]*#.*/, "", sec) } sec == "[robot]" && $1 ~ /^period_s *$/ { split($2, v, "#"); printf "%d", v[1] * 1e6 + 0.5 }' "$cfg")
((period_us > 0)) || { echo "soak: no robot.period_s in $cfg" >&2; exit 2; }
# one lossless recording per logger run (a logger that records per therapy session by default
# has --continuous for that)
logger_mode=()
"$bin/hiprehab-logger" --help 2>/dev/null | grep -q -- '--continuous' && logger_mode=(--continuous)
logger_n=0
start_witness() {  # start_witness <n>
    cyclictest -m -S -d 0 -p 99 -i "$period_us" -q --default-system --spike="$period_us" --spike-nodes=1000000 >"$out/witness$1.out" 2>&1 &
    witness=$!
}
start_logger() {
    logger_n=$((logger_n + 1))
    start_witness "$logger_n"; sleep 0.2
    "$bin/hiprehab-logger" --config "$cfg" --out-dir "$out/logs" --name "soak$logger_n" "${logger_mode[@]}" --quiet >"$out/logger$logger_n.out" 2>&1 &
    logger=$!; logger_started=$SECONDS
    sleep 0.5
}
explained=0 unexplained=0
printf 'logger_run\tverdict\tt_mono_s\tcycle\tfaults\tstall_ms\tcpu\tstall_end_rel_ms\tstalls_in_window\treason\n' >"$out/judge.tsv"
# judge <n> [--expect-fault]: the faults of logger run n against its witness
judge() {
    local n=$1 summary rc=0
    shift
    summary=$(ls "$out"/logs/soak"$n"_*.summary.json 2>/dev/null | head -n1)
    if [[ -z $summary ]]; then
        echo "soak: logger run $n wrote no summary" >&2; failures=$((failures + 1)); return
    fi
    "$bin/hiprehab-soak-judge" --config "$cfg" --witness "$out/witness$n.out" --summary "$summary" \
        --tsv "$out/judge$n.tsv" "$@" >"$out/judge$n.out" 2>&1 || rc=$?
    [[ -f $out/judge$n.tsv ]] && sed "s/^/$n\t/" "$out/judge$n.tsv" >>"$out/judge.tsv"
    sed "s/^/soak: logger run $n: /" "$out/judge$n.out" | grep -v ': judge: no fault in ' || true
    explained=$((explained + $(grep -c '^judge: explained ' "$out/judge$n.out" || true)))
    unexplained=$((unexplained + $(grep -c '^judge: UNEXPLAINED' "$out/judge$n.out" || true)))
    if ((rc == 2)); then failures=$((failures + 1)); fi
    if ((rc == 1)) && ! grep -q '^judge: UNEXPLAINED' "$out/judge$n.out"; then unexplained=$((unexplained + 1)); fi
}
# stop_logger [--expect-fault]: ends the logger run and its witness, judges it
stop_logger() {
    local n=$logger_n w=$witness
    kill -INT "$logger"; wait "$logger" || { echo "soak: logger $n exited with $?" >&2; failures=$((failures + 1)); }
    logger=
    kill -INT "$w"; wait "$w" || true; witness=
    judge "$n" "$@"
}
failures=0 sessions=0 faults=0
cli reset >/dev/null 2>&1 || true   # a start-up fault (motor-io came after the daemon): before the first logger run
sleep 0.2
start_logger
cli enable >"$out/enable.out" 2>&1 || { echo "soak: enable refused" >&2; cat "$out/enable.out" "$out/hiprehabd.out" >&2; exit 1; }
echo "t_s,hiprehabd_kb,motor_io_kb,emulator_kb" >"$out/rss.csv"
rss() { awk '/^VmRSS/ { print $2 }' "/proc/$1/status" 2>/dev/null || echo 0; }
t0=$SECONDS
end_s=$(awk -v m="$minutes" 'BEGIN { printf "%d", m * 60 }')
next_sample=0
echo "soak: $minutes min, out $out, binaries $bin, logger restarted every $restart_s s"
while (( SECONDS - t0 < end_s )); do
    if (( SECONDS - t0 >= next_sample )); then
        echo "$((SECONDS - t0)),$(rss "$daemon"),$(rss "$mio"),$(rss "$emu")" >>"$out/rss.csv"
        next_sample=$((next_sample + sample_s))
    fi
    sessions=$((sessions + 1))
    session_ok=1
    "$bin/hiprehab-planner" --config "$cfg" --session "$session" --wait-enabled-s 5 >"$out/planner.out" 2>&1 || session_ok=0
    st=$(cli status --json 2>&1) || true
    if ! grep -q '"state": "enabled"' <<<"$st" || ! grep -q '"faults": \[\]' <<<"$st" || ((!session_ok)); then
        # a fault, a failed session, or both: the judge decides on this logger run's faults
        # (--expect-fault: a failed session or a lost Enabled with no fault latched is unexplained)
        faults=$((faults + 1))
        echo "soak: session $sessions $( ((session_ok)) && echo ended well || echo FAILED), then: $(tr -s ' \n' ' ' <<<"$st" | cut -c1-300)"
        ((session_ok)) || tail -n 5 "$out/planner.out" | sed 's/^/soak:   planner: /'
        cp "$out/planner.out" "$out/planner-session$sessions.out"
        reset_ok=0
        for _ in $(seq 25); do   # a cause still active (fresh feedback not yet back) refuses it
            if cli reset >/dev/null 2>&1 && cli status --json 2>/dev/null | grep -q '"faults": \[\]'; then reset_ok=1; break; fi
            sleep 0.2
        done
        ((reset_ok)) || { failures=$((failures + 1)); echo "soak: reset refused for 5 s after session $sessions: $(cli status 2>&1 | head -n 3)" >&2; }
        stop_logger --expect-fault
        start_logger
        cli enable >/dev/null 2>&1 || { failures=$((failures + 1)); echo "soak: enable refused after the reset" >&2; }
    elif (( SECONDS - logger_started >= restart_s )); then
        stop_logger; start_logger
    fi
done
stop_logger
echo "$((SECONDS - t0)),$(rss "$daemon"),$(rss "$mio"),$(rss "$emu")" >>"$out/rss.csv"
cli stats >"$out/stats.out" 2>&1 || true
# telemetry gaps of every logger run (its final report: "gaps N" / "N gap(s)")
gaps=0
for f in "$out"/logger*.out; do
    g=$(grep -oE '[0-9]+ gap\(s\)' "$f" | grep -oE '^[0-9]+' | awk '{ s += $1 } END { print s + 0 }' || true)
    grep -q ' gap(s)' "$f" || { echo "soak: no final report in $f" >&2; failures=$((failures + 1)); }
    gaps=$((gaps + g))
done
# flat memory: median of the first third of the samples (after the first) vs the last third
median() { sort -n | awk '{ v[NR] = $1 } END { print (NR ? v[int((NR + 1) / 2)] : 0) }'; }
growth() {  # growth <column>: kB (mawk and gawk alike)
    local n k first last
    n=$(($(wc -l <"$out/rss.csv") - 2))   # samples after the header and the first
    k=$((n / 3)); ((k >= 1)) || { echo 0; return; }
    first=$(tail -n +3 "$out/rss.csv" | head -n "$k" | cut -d, -f"$1" | median)
    last=$(tail -n "$k" "$out/rss.csv" | cut -d, -f"$1" | median)
    echo $((last - first))
}
rss_bad=0
rss_line=""
for col in 2:hiprehabd 3:motor-io 4:emulator; do
    g=$(growth "${col%%:*}")
    rss_line+="${col#*:} ${g} kB  "
    (( g > max_rss_growth_kb )) && rss_bad=$((rss_bad + 1))
done
echo
echo "soak: $(( (SECONDS - t0) )) s, $sessions sessions, $logger_n logger runs, $failures failures, $faults fault/state deviations ($explained faults explained, $unexplained unexplained by the judge), $gaps telemetry gaps"
stalls=$({ grep -h '^judge: witness' "$out"/judge*.out || true; } | { grep -oE ': [0-9]+ stall' || true; } | { grep -oE '[0-9]+' || true; } | awk '{ s += $1 } END { print s + 0 }')
longest=$({ grep -h '^judge: witness' "$out"/judge*.out || true; } | { grep -oE 'longest [0-9.]+' || true; } | awk '{ if ($2 > m) m = $2 } END { print m + 0 }')
echo "soak: the witness saw $stalls stall(s) > 1 period, the longest $longest ms"
echo "soak: RSS growth (median last third − first third): $rss_line(limit $max_rss_growth_kb kB)"
echo "soak: RSS first/last: $(sed -n 2p "$out/rss.csv") / $(tail -n1 "$out/rss.csv")"
grep -E 'deadline|cycles' "$out/stats.out" | head -n 3 | sed 's/^/soak: /' || true
if (( failures || unexplained || gaps || rss_bad )); then
    echo "soak: FAIL (kept $out)"; trap - EXIT; cleanup; exit 1
fi
echo "soak: PASS"
