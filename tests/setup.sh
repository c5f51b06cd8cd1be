#!/usr/bin/env bash
# Installs what the tests need on a fresh Debian machine (idempotent, fast when done):
# apt packages for the VM tests (qemu, busybox, can-utils; mmdebstrap and e2fsprogs for the
# systemd VM test's Debian root fs), the Debian package (dpkg-dev, binutils), cyclictest, python venv;
# python3-can and python3-pip for the CANopen interop VM test (its host-side decoder, the canopen wheel).
set -euo pipefail
need=()
for pkg in qemu-system-x86 busybox-static can-utils rt-tests python3-venv mmdebstrap e2fsprogs dpkg-dev binutils python3-can python3-pip; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [[ $(id -u) -ne 0 ]]; then SUDO=sudo; else SUDO=; fi
# `apt-get download` (the RT kernel, udev for systemd/verify.sh) needs package lists.
if ! compgen -G "/var/lib/apt/lists/*Packages*" >/dev/null; then
    echo "[setup] apt-get update (no package lists yet)"
    $SUDO apt-get update -qq
fi
if ((${#need[@]})); then
    echo "[setup] installing: ${need[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
command -v cargo >/dev/null || { echo "[setup] FAIL: cargo not found (install Rust with rustup)"; exit 1; }
echo "[setup] ok"
