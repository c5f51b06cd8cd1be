#!/usr/bin/env bash
# The production deployment, booted: a real Debian root file system (mmdebstrap, Debian
# packages) on a virtio disk, Debian's stock PREEMPT_RT kernel under qemu TCG (never KVM),
# systemd as PID 1, the hiprehab .deb installed inside and the shipped units started as the
# README says. The guest driver (systemd/vmtest.sh) asserts the list of issue 12 in order,
# reboots once (systemctl reboot: the host boots the same disk again) and asserts the state
# after the reboot. The host then checks that every check passed, in the expected order.
#
#   tests/vm/run-systemd-test.sh DEB         DEB: the package (packaging/build-deb.sh)
#   tests/vm/run-systemd-test.sh --short DEB  CI's variant: one boot, up to enable-motion-disable
#
# Environment (defaults): HIPREHAB_VM_CACHE (/var/cache/hiprehab-vm: kernel and the root fs
# tarball, keyed by suite and package list), HIPREHAB_VM_OUT (./out/vm-systemd),
# HIPREHAB_VM_SUITE (the host's codename), HIPREHAB_VM_ROOTFS_FRESH (0; 1: rebuild the root fs),
# HIPREHAB_VM_BOOT_TIMEOUT (1800 s per boot: boot 1 of the full list took 15 min of a loaded 2-core host), HIPREHAB_VM_MEM (1024), HIPREHAB_VM_SMP (2),
# HIPREHAB_VM_APPEND (extra kernel args), HIPREHAB_VM_KEEP (0; 1: keep the work dir),
# HIPREHAB_VM_STACK_CONFIG (tests/vm/stack-config/hiprehab.toml, moved to can0).
# tests/vm/README.md, "systemd VM test", has the details and the measured times.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
TOP=$(cd "$HERE/../.." && pwd)
T0=$(date +%s.%N)
log()  { printf '[vm-systemd] %s\n' "$*" >&2; }
warn() { printf '[vm-systemd] WARNING: %s\n' "$*" >&2; }
die()  { printf '[vm-systemd] FAIL: %s\n' "$*" >&2; exit 1; }
since() { awk -v a="$1" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }
trap 'printf "[vm-systemd] FAIL: unexpected error (exit %s) at line %s: %s\n" "$?" "$LINENO" "$BASH_COMMAND" >&2' ERR

SHORT=0
if [[ ${1:-} == --short ]]; then SHORT=1; shift; fi
[[ $# -eq 1 ]] || { sed -n '2,19p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2; die "usage: $0 [--short] DEB"; }
DEB=$(realpath "$1")
[[ -f $DEB ]] || die "no package $DEB"
CACHE=${HIPREHAB_VM_CACHE:-/var/cache/hiprehab-vm}
OUT=${HIPREHAB_VM_OUT:-./out/vm-systemd}
SUITE=${HIPREHAB_VM_SUITE:-$(. /etc/os-release && echo "${VERSION_CODENAME:-}")}
FRESH=${HIPREHAB_VM_ROOTFS_FRESH:-0}
BOOT_TIMEOUT=${HIPREHAB_VM_BOOT_TIMEOUT:-1800}
MEM=${HIPREHAB_VM_MEM:-1024}
SMP=${HIPREHAB_VM_SMP:-2}
APPEND_EXTRA=${HIPREHAB_VM_APPEND:-}
KEEP=${HIPREHAB_VM_KEEP:-0}
# the config the guest installs (it must match the package's binaries)
STACK_CONFIG=${HIPREHAB_VM_STACK_CONFIG:-$HERE/stack-config/hiprehab.toml}
[[ -f $STACK_CONFIG ]] || die "no $STACK_CONFIG"
META_PKG=linux-image-rt-amd64
[[ -n $SUITE ]] || die "no Debian suite (set HIPREHAB_VM_SUITE)"
[[ $(id -u) == 0 ]] || die "run as root (mmdebstrap, the image's file ownership)"
if [[ -e /dev/kvm ]]; then log "note: /dev/kvm exists but is deliberately NOT used (-accel tcg)"; fi

# The root file system: Debian's own packages, what a robot's Debian has plus the tools the
# checks use (chrt/taskset: util-linux; ip: iproute2; candump: can-utils; jq for JSON).
ROOTFS_PKGS="systemd systemd-sysv udev dbus kmod iproute2 procps can-utils jq"
# modules in the image (the CAN stack; vcan is loaded on demand when networkd creates can0)
IMAGE_MODULES="can can-raw can-dev vcan"
# modules the initramfs loads to mount the root disk (ext4 needs crc32c at mount time)
INITRD_MODULES="virtio_pci virtio_blk ext4 crc32c_generic"

APT_UPDATED=0
apt_update_once() { (( APT_UPDATED )) && return 0; log "apt-get update"; apt-get update -qq >&2 || die "apt-get update failed"; APT_UPDATED=1; }
need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
command -v mmdebstrap >/dev/null || need+=(mmdebstrap)
command -v mke2fs >/dev/null && command -v debugfs >/dev/null || need+=(e2fsprogs)
[[ -x /bin/busybox ]] || need+=(busybox-static)
if (( ${#need[@]} )); then
    log "installing host packages: ${need[*]} (tests/setup.sh installs them in CI)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >&2 \
        || { apt_update_once; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >&2; }
fi

# ------------------------------------------------------------------ kernel
# shellcheck source=kernel.sh
source "$HERE/kernel.sh"
vm_kernel_fetch

# --------------------------------------------------------- root fs (cached)
# shellcheck source=rootfs.sh
source "$HERE/rootfs.sh"
vm_rootfs_cached "" "$ROOTFS_PKGS"

# ------------------------------------------------------------- work dirs
WORK=$(mktemp -d "${TMPDIR:-/tmp}/hiprehab-vm-systemd.XXXXXX")
cleanup() { if [[ $KEEP == 1 ]]; then log "kept work dir $WORK"; else rm -rf "$WORK"; fi; }
trap cleanup EXIT
vm_out_dir

T_IMG=$(date +%s.%N)
R=$WORK/root
vm_unpack_rootfs "$R" $IMAGE_MODULES
# the package and the test driver
cp "$DEB" "$R/root/hiprehab.deb"
V=$R/usr/local/lib/hiprehab-vmtest
mkdir -p "$V" "$R/var/lib/hiprehab-vmtest"
install -m 755 "$HERE/systemd/vmtest.sh" "$V/vmtest.sh"
# the test's config: the VM stack config (TCG-widened watchdogs, each commented there) on the
# bench's can0 (a vcan networkd creates from the package's bench .netdev), with the link
# watchdogs widened once more: under systemd the guest also runs journald, networkd and the
# logger's compression, and on this 2-core host its stalls reach 0.4-1.1 s (runs 6-8 of
# 2026-12-17: a drive CommandTimeout at 500 ms, or 100 SYNCs unanswered, in every session).
# The drives' guarding 1 s and the daemon's feedback time-out 125 cycles (0.5 s at 250 Hz), the
# largest the config's validation allows (config.rs); motor-io's own watchdog 1 s by the test's
# drop-in (vmtest.sh). Production keeps config/hiprehab.toml's values.
sed -e 's/^can_ifaces = \["vcan0"\]/can_ifaces = ["can0"]/' \
    -e 's/^drive_command_timeout_ms = [0-9]*/drive_command_timeout_ms = 1000/' \
    -e 's/^feedback_timeout_cycles = [0-9]*/feedback_timeout_cycles = 125/' "$STACK_CONFIG" > "$V/hiprehab.toml"
grep -q '^can_ifaces = \["can0"\]' "$V/hiprehab.toml" || die "stack-config/hiprehab.toml: no can_ifaces = [\"vcan0\"] line to move to can0"
grep -q '^drive_command_timeout_ms = 1000' "$V/hiprehab.toml" && grep -q '^feedback_timeout_cycles = 125' "$V/hiprehab.toml" \
    || die "stack-config/hiprehab.toml: no drive_command_timeout_ms / feedback_timeout_cycles line to widen"
install -m 644 "$HERE/systemd/"*.toml "$V/"
# the documented bound of every unit's systemd-analyze security exposure (systemd/verify.sh)
sed -n 's/^MAX_EXPOSURE=${HIPREHAB_VERIFY_MAX_EXPOSURE:-\([0-9.]*\)}.*/\1/p' "$TOP/systemd/verify.sh" > "$V/exposure-max"
[[ -s $V/exposure-max ]] || die "no MAX_EXPOSURE default in systemd/verify.sh"
install -m 644 "$HERE/systemd/hiprehab-vmtest.service" "$R/etc/systemd/system/"
ln -sf ../hiprehab-vmtest.service "$R/etc/systemd/system/multi-user.target.wants/hiprehab-vmtest.service"
# a quiet console: no login prompt on it, no apt timers
for u in serial-getty@ttyS0.service getty@tty1.service apt-daily.timer apt-daily-upgrade.timer; do
    ln -sf /dev/null "$R/etc/systemd/system/$u"
done
echo hiprehab-vm > "$R/etc/hostname"
echo '/dev/vda / ext4 rw,errors=remount-ro 0 1' > "$R/etc/fstab"
IMG=$WORK/disk.img
rm -f "$IMG"
mke2fs -q -t ext4 -L hiprehab -d "$R" "$IMG" 1536M > /dev/null || die "mke2fs failed"

# initramfs: busybox, the disk's modules, disk-initramfs-init.sh (rootfs.sh)
vm_disk_initramfs "$WORK/initrd" HIPREHAB_VM /sbin/init $INITRD_MODULES
IMG_S=$(since "$T_IMG")
log "image: $(du -h --apparent-size "$IMG" | cut -f1) ext4 ($(du -sh "$R" | cut -f1) used), initramfs $(du -h "$INITRD" | cut -f1), in $IMG_S s"
rm -rf "$R"

# ------------------------------------------------------------------ boots
APPEND="console=ttyS0 panic=-1 loglevel=4 mitigations=off random.trust_cpu=on systemd.show_status=false $APPEND_EXTRA"
(( SHORT )) && APPEND+=" hiprehab.vmtest=short"
boot() {   # boot N: one power-on of the disk; the console to $OUT/console-N.log
    local n=$1 rc t
    log "boot $n: qemu-system-x86_64 -accel tcg -m $MEM -smp $SMP, timeout ${BOOT_TIMEOUT}s"
    t=$(date +%s.%N)
    set +e
    timeout -k 10 "$BOOT_TIMEOUT" qemu-system-x86_64 \
        -accel tcg -machine pc -cpu max -m "$MEM" -smp "$SMP" \
        -nographic -nodefaults -no-reboot -serial mon:stdio \
        -drive "file=$IMG,format=raw,if=virtio,cache=unsafe" \
        -kernel "$VMLINUZ" -initrd "$INITRD" -append "$APPEND" \
        </dev/null 2>&1 | tee "$WORK/console-$n.raw" | sed -u 's/\r//g' | grep -a --line-buffered 'VMTEST\|HIPREHAB_VM' >&2
    rc=${PIPESTATUS[0]}
    set -e
    tr -d '\r' < "$WORK/console-$n.raw" > "$OUT/console-$n.log"
    echo "boot_${n}_s=$(since "$t")" >> "$OUT/vm-summary.txt"
    (( rc != 124 && rc != 137 )) || die "boot $n hit the timeout of ${BOOT_TIMEOUT}s (see $OUT/console-$n.log)"
    (( rc == 0 )) || die "qemu exited with $rc in boot $n (see $OUT/console-$n.log)"
}
echo "image_s=$IMG_S" > "$OUT/vm-summary.txt"
boot 1
(( SHORT )) && FAILED_EARLY=1   # --short: one boot, no reboot
grep -aq 'VMTEST: phase 1 done, reboot' "$OUT/console-1.log" || { FAILED_EARLY=1; }
if [[ -z ${FAILED_EARLY:-} ]]; then
    boot 2
fi

# --------------------------------------------------------------- results
debugfs -R "rdump /var/lib/hiprehab-vmtest $OUT" "$IMG" >/dev/null 2>&1 || die "cannot read the results from the image"
RES=$OUT/hiprehab-vmtest
[[ -f $RES/checks.txt ]] || die "no checks.txt from the guest (see $OUT/console-1.log)"
# the checks of issue 12, in the order the guest must pass them
EXPECTED="deb-installed-nothing-started configured-as-readme network-can-links target-up
sd-notify-ready realtime-settings can-to-emulator group-access starts-disabled enable-motion-disable
disk-full watchdog-restart motor-io-killed stop-target reboot-disabled security-exposure"
if (( SHORT )); then EXPECTED=$(echo $EXPECTED | sed 's/ disk-full .*//'); fi
got=$(awk '$1 == "ok" { print $2 }' "$RES/checks.txt" | tr '\n' ' ')
if grep -q '^FAIL' "$RES/checks.txt"; then
    grep '^FAIL' "$RES/checks.txt" >&2
    die "guest check failed (results in $OUT; journal in $RES/journal-*.txt)"
fi
[[ $(echo $got) == "$(echo $EXPECTED)" ]] || die "checks passed: [$got]; expected, in order: [$(echo $EXPECTED)]"
log "PASS: $(wc -w <<<"$EXPECTED") checks in order on $KVER, systemd as PID 1; $(paste -sd' ' "$OUT/vm-summary.txt"); total $(since "$T0") s; results in $OUT"
