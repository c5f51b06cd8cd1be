#!/usr/bin/env bash
# Coverage-guided fuzzing of every decoder and validator on the stable toolchain
# (BENCHMARKS.md, "Fuzzing"): cargo-fuzz with `-s none` (libFuzzer, no sanitizer: no nightly
# flag), the targets of fuzz/ (bodies in fuzz/src/checks.rs), the kept corpus fuzz/corpus/<t>
# grown by the run and then minimised (cargo fuzz cmin) so the repository keeps it small.
#   bench/fuzz.sh                     # every target to 10^7 inputs
#   bench/fuzz.sh --runs 100000 shm_validate
#   bench/fuzz.sh --max-s 600 config_toml     # stop after 600 s even before --runs
# libFuzzer's output per target: target/fuzz/logs/<target>.log.
# Prints per target: inputs, seconds, inputs/s, corpus size, crashes (fuzz/artifacts/<t>/).
# Exit 1 if any target found a crash.
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
runs=10000000
max_s=0
targets=()
while (($#)); do
    case $1 in
        --runs) runs=$2; shift 2 ;;
        --max-s) max_s=$2; shift 2 ;;
        -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
        *) targets+=("$1"); shift ;;
    esac
done
((${#targets[@]})) || targets=(can_decoder serial_decoder shm_validate config_toml)
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
fuzz=(cargo fuzz run -s none --target-dir ../target/fuzz)
crashed=0
summary=()
for t in "${targets[@]}"; do
    mkdir -p "corpus/$t" "artifacts/$t"
    mkdir -p ../target/fuzz/logs
    log=../target/fuzz/logs/$t.log
    start=$(date +%s.%N)
    rc=0
    "${fuzz[@]}" "$t" "corpus/$t" -- -runs="$runs" -max_total_time="$max_s" -print_final_stats=1 >"$log" 2>&1 || rc=$?
    end=$(date +%s.%N)
    n=$(awk '/stat::number_of_executed_units/ { print $NF }' "$log" | tail -n1)
    crashes=$(find "artifacts/$t" -type f | wc -l)
    if ((rc != 0)); then
        crashed=1
        tail -n 30 "$log" >&2
    fi
    cargo fuzz cmin -s none --target-dir ../target/fuzz "$t" "corpus/$t" >/dev/null 2>&1 || true
    secs=$(awk -v a="$start" -v b="$end" 'BEGIN { printf "%.0f", b - a }')
    summary+=("$(printf '%-15s inputs %-10s %6s s  %8s inputs/s  corpus %4s files  crashes %s  (rc %s)' "$t" "${n:-?}" "$secs" \
        "$(awk -v n="${n:-0}" -v s="$secs" 'BEGIN { printf "%.0f", (s > 0 ? n / s : 0) }')" "$(find "corpus/$t" -type f | wc -l)" "$crashes" "$rc")")
    echo "fuzz: ${summary[-1]}"
done
echo
printf 'fuzz: %s\n' "${summary[@]}"
exit "$crashed"
