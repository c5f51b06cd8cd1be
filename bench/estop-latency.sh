#!/usr/bin/env bash
# Worst-case software E-stop time (docs/PROTOCOL.md §8): from starting `hiprehab estop` as an
# operator who is a member of the service's group (not its user) to the drives' sample showing
# every motor braked, through motor-io's serial backend, a pty and the drive emulator; hiprehabd,
# motor-io and the emulator run as a service user as the units start them (shm/ bound on
# /dev/shm, CAP_SYS_NICE/CAP_IPC_LOCK, SCHED_FIFO 80/70/60). RUNS E-stops with the daemon
# running and RUNS with it frozen (SIGSTOP), alternating, each followed by the member's reset
# and enable. It is tests/tests/closed_domain.rs's
# a_member_stops_every_motor_over_the_serial_link_with_the_daemon_frozen with more runs (it
# fails on any run above its 250 ms bound). Root (it creates and removes test users).
# Usage: bench/estop-latency.sh [RUNS] [OUT_FILE]     (default 25, out/bench-estop.txt)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-25}
out=${2:-out/bench-estop.txt}
mkdir -p "$(dirname "$out")"
cargo build --locked -p hiprehabd -p hiprehab-motor-io -p hiprehab-emulator -p hiprehab-cli --bins
HIPREHAB_ESTOP_RUNS=$runs cargo test --locked -p hiprehab-tests --test closed_domain \
    a_member_stops_every_motor_over_the_serial_link_with_the_daemon_frozen -- --exact --nocapture 2>&1 \
    | grep -E '^(run [0-9]+|E-stop over|outsider|test )' | tee "$out"
grep -q '^E-stop over the serial link.*daemon frozen' "$out"
echo "[bench] $(nproc) CPUs, $(uname -r), load $(cut -d' ' -f1-3 /proc/loadavg); figures in $out"
