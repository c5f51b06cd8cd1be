#!/usr/bin/env bash
# The test command of README.md: everything CI runs, in order, failing loudly.
#   1. set-up (apt packages), formatting (cargo fmt --check), 2. cargo tests of the whole workspace (unit, property,
#   integration with real processes, the short fuzz run), 3. examples compile, clippy -D warnings,
#   API docs warning-free,
#   the short soak, 4. systemd units verify,
#   5. the PREEMPT_RT VM tests (whole stack over SocketCAN vcan in qemu: the MCU-style drives, then
#   CiA 402 drives, then CiA 402 drives of an independent CANopen library, canopen), 6. the Debian package (packaging/build-deb.sh) booted under systemd in the
#   VM, the short variant (tests/vm/run-systemd-test.sh --short; the full list runs apart).
set -euo pipefail
cd "$(dirname "$0")/.."
step() { echo; echo "=== $* === [$(date -u +%H:%M:%S) UTC, +$((SECONDS / 60)) min $((SECONDS % 60)) s]"; }
step "set-up"
# Disk first: a clean build of the workspace (debug, release, the VM images) needs about 12 GB,
# and a full disk shows up later as a linker "Bus error" or "No space left on device" in the
# middle of cargo, which names neither the cause nor the remedy.
need_gb=${HIPREHAB_NEED_DISK_GB:-12}
mkdir -p target
free_gb=$(df --output=avail -B1G target | tail -n1 | tr -d ' ')
df -h target
if ((free_gb < need_gb)); then
    echo "run-all: only ${free_gb} GB free for target/ ($(pwd)/target); the run needs about ${need_gb} GB (HIPREHAB_NEED_DISK_GB overrides). Free some space (old clones' target/ directories) and rerun." >&2
    exit 1
fi
tests/setup.sh
step "formatting (cargo fmt --check: the tree is rustfmt-clean, default style)"
cargo fmt --all -- --check
step "build every binary and example (the multi-process tests start them from target/debug; tests/sdk.rs runs the examples)"
cargo build --workspace --locked --bins --examples
step "cargo test (workspace)"
# One test at a time: each multi-process test starts a whole stack pinned to the same two CPUs at
# the same SCHED_FIFO priorities; two at once preempt each other's daemon (late wake-ups that the
# tracking judges then count as disturbances).
cargo test --workspace --locked --no-fail-fast -- --test-threads=1
step "examples build, clippy on every target (benches too) with warnings as errors, API docs without warnings"
cargo build --workspace --locked --examples
# [workspace.lints] in Cargo.toml says which lints are allowed and why
cargo clippy --workspace --locked --all-targets -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --locked --no-deps
step "release binaries"
cargo build --workspace --release --locked --bins
step "soak, short (bench/soak.sh; the 1 h run is in BENCHMARKS.md)"
HIPREHAB_BIN_DIR=target/release bench/soak.sh --minutes 1.5 --restart-every-s 30
step "systemd units"
systemd/verify.sh
if [[ -x tests/vm/run-vm-test.sh ]]; then
    step "PREEMPT_RT VM"
    if [[ -f tests/vm/payload-stack.sh ]]; then
        HIPREHAB_BIN_DIR=target/release HIPREHAB_VM_CONFIG_DIR=tests/vm/stack-config HIPREHAB_VM_TIMEOUT=420 HIPREHAB_VM_APPEND=noirqdebug tests/vm/run-vm-test.sh stack
        step "PREEMPT_RT VM, CiA 402 drives (motor-io's can_cia402 backend, the emulator's --profile cia402), then the fault cases in the same boot"
        # 900 s: the motion part and six fault cases (qemu 603 s of them on the idle machine, 2026-12-17) (tests/vm/README.md); the payload keeps 150 s
        # of its time-out for sending the results, so a slow guest fails with results, not a hang.
        HIPREHAB_VM_OUT=out/vm-cia402 HIPREHAB_BIN_DIR=target/release HIPREHAB_VM_CONFIG_DIR=tests/vm/stack-config HIPREHAB_VM_TIMEOUT=900 HIPREHAB_VM_APPEND="noirqdebug hiprehab.backend=can_cia402" tests/vm/run-vm-test.sh stack
        step "PREEMPT_RT VM, both legs with CiA 402 drives, one bus each (vcan0 nodes 1-3, vcan1 nodes 4-6; the guest at 125 Hz, BENCHMARKS.md §4)"
        HIPREHAB_VM_OUT=out/vm-cia402-2legs HIPREHAB_BIN_DIR=target/release HIPREHAB_VM_CONFIG_DIR=tests/vm/stack-config HIPREHAB_VM_TIMEOUT=420 HIPREHAB_VM_APPEND="noirqdebug hiprehab.backend=can_cia402 hiprehab.legs=2" tests/vm/run-vm-test.sh stack
        step "PREEMPT_RT VM, CANopen interop: motor-io's can_cia402 against three drives built on the independent canopen Python package, the capture decoded on the host by python-can + canopen (tests/vm/run-canopen-test.sh)"
        # its own Debian root fs (python3, python3-can; mmdebstrap, cached in /var/cache/hiprehab-vm) and
        # the canopen wheel pinned by hash; the guest at 20 Hz (the Python drives under TCG); ≈ 4-6 min
        HIPREHAB_VM_OUT=out/vm-canopen HIPREHAB_BIN_DIR=target/release tests/vm/run-canopen-test.sh
    else
        tests/vm/run-vm-test.sh smoke
    fi
fi
step "Debian package (packaging/build-deb.sh)"
DEB=$(HIPREHAB_BIN_DIR=target/release packaging/build-deb.sh)
step "the package under systemd (PID 1) on PREEMPT_RT in qemu, CI's short variant (tests/vm/run-systemd-test.sh --short)"
# install, README's configuration, target up, READY/watchdog, real-time settings, CAN to the
# emulator, group access, starts Disabled, enable → session → disable; the full list (disk full,
# watchdog restart, motor-io killed, stop, reboot, exposure) is the documented command without
# --short (tests/vm/README.md), ≈ 8 min of qemu alone.
tests/vm/run-systemd-test.sh --short "$DEB"
echo
du -sh target | sed 's/^/run-all: disk used by /'
echo "=== all tests passed === [$((SECONDS / 60)) min $((SECONDS % 60)) s in all]"
