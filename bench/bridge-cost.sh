#!/usr/bin/env bash
# The bridge's cost (BENCHMARKS.md, "The bridge's cost"), in one run of one stack, Enabled and
# moving (a 10° sine), release build, as root (the daemon at SCHED_FIFO 80 on CPU 1):
#   A. no bridge;  B. the bridge (console + Foxglove view) with no client;
#   C. the bridge with headless Chromium on the console and a Foxglove client subscribed.
# Per phase: the daemon's wake-up latency (its own histogram, reset at the phase's start), the
# bridge's CPU (utime+stime over the phase) and memory (VmRSS, VmHWM), the clients' own CPU.
# Usage: bench/bridge-cost.sh [OUT_DIR] [PHASE_S]
set -euo pipefail
cd "$(dirname "$0")/.."
out=$(realpath -m "${1:-out/bridge-cost}")
dur=${2:-30}
rm -rf "$out"; mkdir -p "$out"
cargo build --release --locked --bins -p hiprehab-cli -p hiprehabd -p hiprehab-motor-io \
    -p hiprehab-emulator -p hiprehab-logger -p hiprehab-planner -p hiprehab-bridge
[[ -d tests/browser/node_modules/playwright-core ]] || (cd tests/browser && npm ci --no-audit --no-fund)
bin=$PWD/target/release
tck=$(getconf CLK_TCK)

setsid "$bin/hiprehab" stack --enable --out "$out/stack" > "$out/stack.log" 2>&1 &
stack=$!
cleanup() {
    [[ -n ${clients:-} ]] && kill "$clients" 2>/dev/null || true
    [[ -n ${bridge:-} ]] && kill -INT "$bridge" 2>/dev/null || true
    [[ -n ${planner:-} ]] && kill -INT "$planner" 2>/dev/null || true
    sleep 2
    kill -INT "$stack" 2>/dev/null || true
    wait "$stack" 2>/dev/null || true
}
trap cleanup EXIT
for _ in $(seq 120); do grep -q "hiprehab stack: ready" "$out/stack.log" && break; sleep 0.5; done
grep -q "hiprehab stack: ready" "$out/stack.log" || { cat "$out/stack.log"; echo "bridge-cost: the stack did not start" >&2; exit 1; }
eval "$(grep -m1 '^    export ' "$out/stack.log")"
cfg=$out/stack/stack-config.toml
# 300 s of motion: longer than the three phases with their start-up (the planner checks the
# whole plan before it streams, so a far longer one would still be checking in phase A)
"$bin/hiprehab-planner" --config "$cfg" --exercise sine:axis=x,amp_deg=10,freq_hz=0.5,cycles=150 > "$out/planner.log" 2>&1 &
planner=$!
for _ in $(seq 120); do grep -q "sequence from" "$out/planner.log" && break; sleep 0.5; done
grep -q "sequence from" "$out/planner.log" || { cat "$out/planner.log"; echo "bridge-cost: the planner did not start streaming" >&2; exit 1; }
sleep 5   # past the approach, into the sine

proc_ticks() { awk '{ print $14 + $15 }' "/proc/$1/stat"; }
proc_kb() { awk -v k="$2:" '$1 == k { print $2 }' "/proc/$1/status"; }
phase() { # name → $out/phase-<name>.json
    local name=$1 t0 t1 b0=0 b1=0 m0 m1
    "$bin/hiprehab" stats --reset > /dev/null
    t0=$(date +%s.%N); [[ -n ${bridge:-} ]] && b0=$(proc_ticks "$bridge"); m0=$(head -1 /proc/stat)
    sleep "$dur"
    t1=$(date +%s.%N); [[ -n ${bridge:-} ]] && b1=$(proc_ticks "$bridge"); m1=$(head -1 /proc/stat)
    "$bin/hiprehab" stats --json --reset > "$out/stats-$name.json"
    python3 - "$name" "$t0" "$t1" "$b0" "$b1" "$tck" "${bridge:-}" "$m0" "$m1" > "$out/phase-$name.json" <<'PY'
import json, sys
name, t0, t1, b0, b1, tck, pid, m0, m1 = sys.argv[1:]
wall = float(t1) - float(t0)
a, b = [list(map(int, m.split()[1:])) for m in (m0, m1)]
total = sum(b) - sum(a); idle = (b[3] + b[4]) - (a[3] + a[4])
d = {"phase": name, "wall_s": wall, "machine_busy_pct": 100.0 * (total - idle) / total}
if pid:
    st = {l.split(':')[0]: l.split()[1] for l in open(f"/proc/{pid}/status") if l.startswith(('VmRSS', 'VmHWM'))}
    d["bridge_cpu_pct"] = 100.0 * (int(b1) - int(b0)) / int(tck) / wall
    d["bridge_rss_kib"] = int(st["VmRSS"]); d["bridge_hwm_kib"] = int(st["VmHWM"])
print(json.dumps(d))
PY
    echo "[bridge-cost] phase $name done"
}

phase A-no-bridge
tok=$out/bridge.token; head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$tok"; chmod 600 "$tok"
cat > "$out/bridge.toml" <<TOML
token_file = "$tok"
[console]
enabled = true
listen = "127.0.0.1:18080"
rate_hz = 20.0
[foxglove]
enabled = true
listen = "127.0.0.1:18765"
rate_hz = 50.0
TOML
"$bin/hiprehab-bridge" --config "$out/bridge.toml" > "$out/bridge.log" 2>&1 &
bridge=$!
for _ in $(seq 40); do grep -q "hiprehab-bridge: running" "$out/bridge.log" && break; sleep 0.25; done
grep -q "hiprehab-bridge: running" "$out/bridge.log" || { cat "$out/bridge.log"; exit 1; }
phase B-bridge-idle
node bench/bridge-clients.js --console http://127.0.0.1:18080/ --foxglove ws://127.0.0.1:18765 \
    --seconds $((dur + 6)) --out "$out" > "$out/clients.json" 2> "$out/clients.log" &
clients=$!
sleep 4
phase C-bridge-browser-foxglove
wait "$clients"; clients=
"$bin/hiprehab" status --json > "$out/status-end.json"
kill -INT "$bridge"; wait "$bridge" || true; bridge=

python3 - "$out" "$dur" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1]); rows = []
for name in ["A-no-bridge", "B-bridge-idle", "C-bridge-browser-foxglove"]:
    p = json.loads((out / f"phase-{name}.json").read_text())
    s = json.loads((out / f"stats-{name}.json").read_text())
    w = s["wake_latency"]
    p.update({k.replace("_ns", "_us"): w[k] / 1000 for k in ["p50_ns", "p99_ns", "p999_ns", "max_ns"]}, samples=w["count"])
    rows.append(p)
clients = json.loads((out / "clients.json").read_text())
status = json.loads((out / "status-end.json").read_text())
res = {"phase_s": float(sys.argv[2]), "phases": rows, "clients": clients,
       "state_at_end": status.get("state"), "faults_at_end": status.get("faults")}
(out / "bridge-cost.json").write_text(json.dumps(res, indent=1))
print("| phase | wake p50 µs | p99 µs | p99.9 µs | max µs | bridge CPU % (of one core) | bridge RSS / peak MiB | machine busy % (2 cores) |")
print("|---|---|---|---|---|---|---|---|")
for r in rows:
    cpu = f"{r['bridge_cpu_pct']:.1f}" if "bridge_cpu_pct" in r else "—"
    mem = f"{r['bridge_rss_kib']/1024:.1f} / {r['bridge_hwm_kib']/1024:.1f}" if "bridge_rss_kib" in r else "—"
    print(f"| {r['phase']} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | {r['p999_us']:.0f} | {r['max_us']:.0f} | {cpu} | {mem} | {r['machine_busy_pct']:.0f} |")
print(f"clients: {json.dumps(clients)}; state at the end: {res['state_at_end']}, faults {res['faults_at_end']}")
PY
