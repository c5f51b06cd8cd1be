#!/usr/bin/env bash
# The 60 s real-time benchmark of BENCHMARKS.md: cyclictest (the floor) and then hiprehabd +
# hiprehab-motor-io (sim backend) at 1 kHz, as root, release build, same session.
# Usage: bench/rt-60s.sh [OUT_DIR] [DURATION_S]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/bench-rt}
dur=${2:-60}
mkdir -p "$out"
command -v cyclictest >/dev/null || tests/setup.sh
cargo build --release --locked -p hiprehabd -p hiprehab-motor-io -p hiprehab-cli
echo "[bench] cyclictest -m -p 80 -a 1 -i 1000 -D $dur"
cyclictest -m -p 80 -a 1 -i 1000 -D "$dur" -q -h 20000 > "$out/cyclictest.txt"
grep -E "^# (Min|Avg|Max) Latencies|^# Histogram Overflows" "$out/cyclictest.txt" || true
python3 - "$out/cyclictest.txt" <<'PY' | tee "$out/cyclictest-summary.txt"
import sys
h = {}
for line in open(sys.argv[1]):
    if line.startswith('#') or not line.strip(): continue
    parts = line.split()
    if len(parts) >= 2 and parts[0].isdigit():
        h[int(parts[0])] = int(parts[1])
over = 0
for line in open(sys.argv[1]):
    if line.startswith('# Histogram Overflows'):
        over = int(line.split(':')[1].split()[0])
    if line.startswith('# Max Latencies'):
        mx = int(line.split(':')[1].split()[0])
n = sum(h.values()) + over
def pct(p):
    acc = 0
    for us in sorted(h):
        acc += h[us]
        if acc >= p * n: return us
    return mx
print(f"cyclictest samples {n} p50 {pct(0.5)} us p99 {pct(0.99)} us p99.9 {pct(0.999)} us p99.99 {pct(0.9999)} us max {mx} us  >1000us: {sum(v for k,v in h.items() if k > 1000) + over}")
PY
export HIPREHAB_IOX2_PREFIX=bench_$$_
target/release/hiprehab-motor-io --config config/hiprehab.toml --backend sim > "$out/motor-io.log" 2>&1 &
mio=$!
sleep 1
echo "[bench] hiprehabd --duration-s $dur (SCHED_FIFO 80, cpu 1; motor-io FIFO 70, cpu 0)"
target/release/hiprehabd --config config/hiprehab.toml --duration-s "$dur" --json --hgrm-dir "$out" > "$out/hiprehabd.json" 2> "$out/hiprehabd.log"
kill -TERM $mio; wait $mio || true
cat "$out/hiprehabd.json"
