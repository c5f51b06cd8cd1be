#!/usr/bin/env bash
# Installs what the tests need on a fresh Debian machine (idempotent, fast when done):
# apt packages for the VM test (qemu, busybox, can-utils), cyclictest, python venv.
set -euo pipefail
need=()
for pkg in qemu-system-x86 busybox-static can-utils rt-tests python3-venv; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if ((${#need[@]})); then
    echo "[setup] installing: ${need[*]}"
    if [[ $(id -u) -ne 0 ]]; then SUDO=sudo; else SUDO=; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
command -v cargo >/dev/null || { echo "[setup] FAIL: cargo not found (install Rust with rustup)"; exit 1; }
echo "[setup] ok"
