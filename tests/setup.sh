#!/usr/bin/env bash
# Installs what the tests need on a fresh Debian machine (idempotent, fast when done):
# apt packages for the VM tests (qemu, busybox, can-utils; mmdebstrap and e2fsprogs for the
# systemd VM test's Debian root fs), the Debian package (dpkg-dev, binutils), cyclictest, python venv;
# python3-can and python3-pip for the CANopen interop VM test (its host-side decoder, the canopen wheel);
# chromium, node and npm for the console's browser test (tests/tests/bridge_console.rs), then its
# playwright-core at the version tests/browser/package-lock.json locks (it downloads no browser).
set -euo pipefail
need=()
for pkg in qemu-system-x86 busybox-static can-utils rt-tests python3-venv mmdebstrap e2fsprogs dpkg-dev binutils python3-can python3-pip chromium; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
# any node ≥ 18 will do (bookworm's nodejs is 18); an installed one (e.g. NodeSource's, which
# conflicts with Debian's npm) is kept
command -v node >/dev/null || need+=(nodejs)
command -v npm >/dev/null || need+=(npm)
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
browser_dir="$(cd "$(dirname "$0")" && pwd)/browser"
if [[ ! -d "$browser_dir/node_modules/playwright-core" ]]; then
    echo "[setup] npm ci in tests/browser (playwright-core)"
    (cd "$browser_dir" && npm ci --no-audit --no-fund)
fi
command -v cargo >/dev/null || { echo "[setup] FAIL: cargo not found (install Rust with rustup)"; exit 1; }
echo "[setup] ok"
