#!/usr/bin/env bash
# Command → feedback round trip through hiprehab-motor-io (serial backend) + a pty + the drive
# emulator (hiprehab-emulator --pty, the MCU and plant), measured by hiprehabd at 1 kHz for 60 s
# (its round_trip histogram: publish of the command → publish of the feedback echoing it), as
# root, release build. Not a timed test: run it by hand, the numbers go to BENCHMARKS.md.
# Usage: bench/serial-rtt-60s.sh [OUT_DIR] [DURATION_S] [EMULATOR FLAGS...]
#   e.g. bench/serial-rtt-60s.sh out/bench-serial 60 --gravity
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/bench-serial}
dur=${2:-60}
shift $(( $# > 2 ? 2 : $# ))
mkdir -p "$out"
cargo build --release --locked -p hiprehabd -p hiprehab-motor-io -p hiprehab-emulator -p hiprehab-cli
export HIPREHAB_IOX2_PREFIX=bench_serial_$$_
link="$out/emulator.pty"
rm -f "$link"
# The emulator (the far side of the link) on CPU 0 under motor-io (FIFO 70), the daemon alone
# on CPU 1 (FIFO 80).
target/release/hiprehab-emulator --config config/hiprehab.toml --pty --pty-link "$link" \
    --priority 60 --cpu 0 "$@" > "$out/emulator.log" 2>&1 &
emu=$!
for _ in $(seq 100); do [ -s "$link" ] && break; sleep 0.05; done
pty=$(cat "$link")
target/release/hiprehab-motor-io --config config/hiprehab.toml --backend serial \
    --serial-device "$pty" > "$out/motor-io.log" 2>&1 &
mio=$!
sleep 1
echo "[bench] hiprehabd --duration-s $dur over serial $pty (daemon FIFO 80 cpu 1; motor-io FIFO 70 cpu 0; emulator FIFO 60 cpu 0)"
target/release/hiprehabd --config config/hiprehab.toml --duration-s "$dur" --json --hgrm-dir "$out" \
    > "$out/hiprehabd.json" 2> "$out/hiprehabd.log"
kill -TERM $mio; wait $mio || true
kill -TERM $emu; wait $emu || true
cat "$out/hiprehabd.json"
python3 - "$out/hiprehabd.json" <<'PY' | tee "$out/round-trip-summary.txt"
import json, sys
v = json.load(open(sys.argv[1]))
r = v["round_trip"]
us = lambda k: r[k] / 1000
print(f"serial round trip: n {r['count']} p50 {us('p50_ns'):.1f} us p99 {us('p99_ns'):.1f} us "
      f"p99.9 {us('p999_ns'):.1f} us max {us('max_ns'):.1f} us (target p99 < 500 us)")
PY
tail -n 1 "$out/motor-io.log"
tail -n 1 "$out/emulator.log"
