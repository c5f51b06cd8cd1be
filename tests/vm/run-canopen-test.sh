#!/usr/bin/env bash
# motor-io's CiA 402 backend against drives we did not write: three CiA 402 servo drives built
# on the independent `canopen` Python package (tests/vm/canopen/drive.py, object dictionary
# tests/vm/canopen/drive.eds) over python-can's socketcan on vcan0, in Debian's stock
# PREEMPT_RT kernel under qemu TCG (never KVM), on a Debian root fs (mmdebstrap, cached) with
# python3, python3-can and the canopen wheel. Our hiprehabd, hiprehab-motor-io --backend
# can_cia402 and the operator CLI run against them (enable, a short hiprehab-planner sine,
# disable); candump -L captures the bus, and tests/vm/canopen/decode.py decodes it on the host
# with python-can's LogReader and canopen's object dictionary and PDO maps, and asserts.
#
#   tests/vm/run-canopen-test.sh
#
# Environment (defaults): HIPREHAB_BIN_DIR (target/release: hiprehabd hiprehab-motor-io
# hiprehab-logger hiprehab-planner hiprehab), HIPREHAB_VM_CACHE (/var/cache/hiprehab-vm), HIPREHAB_VM_OUT
# (./out/vm-canopen), HIPREHAB_VM_SUITE (the host's codename), HIPREHAB_VM_ROOTFS_FRESH (0),
# HIPREHAB_VM_TIMEOUT (900 s), HIPREHAB_VM_PAYLOAD_TIMEOUT (600 s), HIPREHAB_VM_MEM (1024),
# HIPREHAB_VM_SMP (2), HIPREHAB_VM_KEEP (0), HIPREHAB_VM_STACK_CONFIG
# (tests/vm/stack-config/hiprehab.toml). tests/vm/README.md, "CANopen interop VM test".
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
TOP=$(cd "$HERE/../.." && pwd)
T0=$(date +%s.%N)
log()  { printf '[vm-canopen] %s\n' "$*" >&2; }
warn() { printf '[vm-canopen] WARNING: %s\n' "$*" >&2; }
die()  { printf '[vm-canopen] FAIL: %s\n' "$*" >&2; exit 1; }
since() { awk -v a="$1" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }
trap 'printf "[vm-canopen] FAIL: unexpected error (exit %s) at line %s: %s\n" "$?" "$LINENO" "$BASH_COMMAND" >&2' ERR

[[ $# -eq 0 ]] || { sed -n '2,20p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2; die "no arguments"; }
CACHE=${HIPREHAB_VM_CACHE:-/var/cache/hiprehab-vm}
OUT=${HIPREHAB_VM_OUT:-./out/vm-canopen}
SUITE=${HIPREHAB_VM_SUITE:-$(. /etc/os-release && echo "${VERSION_CODENAME:-}")}
FRESH=${HIPREHAB_VM_ROOTFS_FRESH:-0}
TIMEOUT=${HIPREHAB_VM_TIMEOUT:-900}
PAYLOAD_TIMEOUT=${HIPREHAB_VM_PAYLOAD_TIMEOUT:-600}
MEM=${HIPREHAB_VM_MEM:-1024}
SMP=${HIPREHAB_VM_SMP:-2}
KEEP=${HIPREHAB_VM_KEEP:-0}
BIN_DIR=${HIPREHAB_BIN_DIR:-$TOP/target/release}
STACK_CONFIG=${HIPREHAB_VM_STACK_CONFIG:-$HERE/stack-config/hiprehab.toml}
BINS="hiprehabd hiprehab-motor-io hiprehab-logger hiprehab-planner hiprehab"
META_PKG=linux-image-rt-amd64
# The independent CANopen implementation: the canopen package from PyPI, pinned by version and
# wheel hash; python-can is Debian's python3-can (4.1.0 in bookworm).
CANOPEN_VERSION=2.4.1
CANOPEN_WHEEL=canopen-$CANOPEN_VERSION-py3-none-any.whl
CANOPEN_SHA256=651dfb189978fb9083f491128e9fb8cb0e85dc8ccb82b12dd7139236d0080b77
ROOTFS_PKGS="python3 python3-can can-utils iproute2 kmod procps"
IMAGE_MODULES="can can-raw can-bcm can-dev vcan"      # can-bcm: python-can's cyclic sends
INITRD_MODULES="virtio_pci virtio_blk ext4 crc32c_generic"
[[ -n $SUITE ]] || die "no Debian suite (set HIPREHAB_VM_SUITE)"
[[ $(id -u) == 0 ]] || die "run as root (mmdebstrap, the image's file ownership)"
[[ -f $STACK_CONFIG ]] || die "no $STACK_CONFIG"
for b in $BINS; do [[ -x $BIN_DIR/$b ]] || die "no $BIN_DIR/$b (nice -n 19 cargo build --workspace --release --locked --bins)"; done
if [[ -e /dev/kvm ]]; then log "note: /dev/kvm exists but is deliberately NOT used (-accel tcg)"; fi

APT_UPDATED=0
apt_update_once() { (( APT_UPDATED )) && return 0; log "apt-get update"; apt-get update -qq >&2 || die "apt-get update failed"; APT_UPDATED=1; }
need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
command -v mmdebstrap >/dev/null || need+=(mmdebstrap)
command -v mke2fs >/dev/null && command -v debugfs >/dev/null || need+=(e2fsprogs)
[[ -x /bin/busybox ]] || need+=(busybox-static)
/usr/bin/python3 -c 'import can' 2>/dev/null || need+=(python3-can)
command -v pip3 >/dev/null || command -v pip >/dev/null || need+=(python3-pip)
if (( ${#need[@]} )); then
    log "installing host packages: ${need[*]} (tests/setup.sh installs them in CI)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >&2 \
        || { apt_update_once; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >&2; }
fi

# ------------------------------------------------------------------ kernel
# shellcheck source=kernel.sh
source "$HERE/kernel.sh"
vm_kernel_fetch

# --------------------------------------------------- root fs (cached) + canopen
# shellcheck source=rootfs.sh
source "$HERE/rootfs.sh"
vm_rootfs_cached canopen "$ROOTFS_PKGS"
PYDIR=$CACHE/canopen
mkdir -p "$PYDIR"
if [[ ! -f $PYDIR/$CANOPEN_WHEEL ]]; then
    log "pip download canopen==$CANOPEN_VERSION (PyPI) into $PYDIR"
    pip=$(command -v pip3 || command -v pip)
    "$pip" download -q "canopen==$CANOPEN_VERSION" --no-deps -d "$PYDIR" >&2 || die "pip download canopen failed"
fi
[[ $(sha256sum "$PYDIR/$CANOPEN_WHEEL" | cut -d' ' -f1) == "$CANOPEN_SHA256" ]] \
    || die "$PYDIR/$CANOPEN_WHEEL: sha256 is not $CANOPEN_SHA256"
# the host's copy for the decoder (the wheel is pure Python: a zip)
if [[ ! -f $PYDIR/lib-$CANOPEN_VERSION/.complete ]]; then
    rm -rf "$PYDIR/lib-$CANOPEN_VERSION"
    /usr/bin/python3 -m zipfile -e "$PYDIR/$CANOPEN_WHEEL" "$PYDIR/lib-$CANOPEN_VERSION" || die "cannot unpack $CANOPEN_WHEEL"
    touch "$PYDIR/lib-$CANOPEN_VERSION/.complete"
fi

# ------------------------------------------------------------- work dirs
WORK=$(mktemp -d "${TMPDIR:-/tmp}/hiprehab-vm-canopen.XXXXXX")
cleanup() { if [[ $KEEP == 1 ]]; then log "kept work dir $WORK"; else rm -rf "$WORK"; fi; }
trap cleanup EXIT
vm_out_dir

# ------------------------------------------------------------------ image
T_IMG=$(date +%s.%N)
R=$WORK/root
vm_unpack_rootfs "$R" $IMAGE_MODULES
pyver=$(cd "$R/usr/lib" && ls -1d python3.[0-9]* | sort -V | tail -n1)
[[ -n $pyver && -x $R/usr/bin/$pyver ]] || die "no python3 in the root fs"
SITE=$R/usr/local/lib/$pyver/dist-packages
mkdir -p "$SITE"
/usr/bin/python3 -m zipfile -e "$PYDIR/$CANOPEN_WHEEL" "$SITE" || die "cannot install $CANOPEN_WHEEL into the image"
for b in $BINS; do
    install -m 755 "$BIN_DIR/$b" "$R/usr/local/bin/$b"
    strip --strip-debug "$R/usr/local/bin/$b" 2>/dev/null || warn "strip $b failed (copied unstripped)"
done
mkdir -p "$R/opt/hiprehab-canopen" "$R/etc/hiprehab" "$R/etc/hiprehab-canopen"
install -m 644 "$HERE/canopen/drive.eds" "$R/opt/hiprehab-canopen/"
install -m 755 "$HERE/canopen/drive.py" "$HERE/canopen/payload.sh" "$R/opt/hiprehab-canopen/"
# The VM stack config at 20 Hz: the python drives (an interpreter under TCG) cannot follow
# 250 Hz (first run: ~4 SYNCs/s answered; at 50 Hz on a loaded host ~5/s, 11 %). What changes with
# the period: period_s, motor-io's feedback wait (< the period), the daemon's stale-feedback
# count (at most 0.5 s of cycles: 10), late wake-ups in a row (20 = 1 s), the observer's and the
# feed-forward filter's bounds (the Nyquist frequency, 10 Hz); the planner streams at 20 Hz.
sed -e 's/^period_s = 0\.004 .*/period_s = 0.05           # canopen VM test: 20 Hz (run-canopen-test.sh)/' \
    -e 's/^feedback_timeout_s = 0\.003.*/feedback_timeout_s = 0.04       # canopen VM test: 20 Hz/' \
    -e 's/^feedback_timeout_cycles = 100.*/feedback_timeout_cycles = 10  # canopen VM test: 0.5 s at 20 Hz/' \
    -e 's/^max_late_cycles_in_row = 100.*/max_late_cycles_in_row = 20  # canopen VM test: 1 s at 20 Hz/' \
    -e '/^velocity_estimator = "difference"/a velocity_observer_hz = 10.0  # canopen VM test: the Nyquist frequency at 20 Hz (unused by "difference")\nfeedforward_acc_cutoff_hz = 10.0  # canopen VM test: the Nyquist frequency at 20 Hz' \
    -e 's/^kp0_v_per_rad = 60.0 .*/kp0_v_per_rad = 10.0  # canopen VM test: 20 Hz with CiA 402 timing needs a lower bandwidth (hiprehab analyze below)/' \
    -e 's/^kd0_v_per_rad_s = 1.0 .*/kd0_v_per_rad_s = 0.5  # canopen VM test: 20 Hz/' \
    -e 's|^eds_files = \[\] .*|eds_files = [["/opt/hiprehab-canopen/drive.eds", "/opt/hiprehab-canopen/drive.eds", "/opt/hiprehab-canopen/drive.eds"], ["", "", ""]]  # canopen VM test: the drives'"'"' own EDS, checked by motor-io before its first frame|' \
    "$STACK_CONFIG" > "$R/etc/hiprehab/hiprehab.toml"
# The drives' EDS checked against every object motor-io writes, reads back or maps (PROTOCOL
# §9.10), here on the host with the host's path, and again by motor-io in the guest at start.
# (backend can_cia402 as motor-io's --backend in the guest: config check checks EDS files only then)
sed -e "s|/opt/hiprehab-canopen/drive.eds|$HERE/canopen/drive.eds|g" -e 's/^backend = "can"$/backend = "can_cia402"/' \
    "$R/etc/hiprehab/hiprehab.toml" > "$WORK/hiprehab-host-eds.toml"
grep -qx 'backend = "can_cia402"' "$WORK/hiprehab-host-eds.toml" || die "stack-config/hiprehab.toml: no 'backend = \"can\"' line"
HIPREHAB_CONFIG= "$BIN_DIR/hiprehab" config check "$WORK/hiprehab-host-eds.toml" >&2 || die "canopen/drive.eds does not pass motor-io's EDS check (hiprehab config check)"
grep -qF 'eds_files = [["/opt/hiprehab-canopen/drive.eds"' "$R/etc/hiprehab/hiprehab.toml" || die "stack-config/hiprehab.toml: no 'eds_files = []' line to derive the drives' EDS from"
for k in 'kp0_v_per_rad = 10.0 ' 'kd0_v_per_rad_s = 0.5 ' 'period_s = 0.05 ' 'feedback_timeout_s = 0.04 ' 'feedback_timeout_cycles = 10 ' 'max_late_cycles_in_row = 20 ' 'velocity_observer_hz = 10.0 ' 'feedforward_acc_cutoff_hz = 10.0 '; do
    grep -q "^$k" "$R/etc/hiprehab/hiprehab.toml" || die "stack-config/hiprehab.toml: no line to derive '$k' from"
done
HIPREHAB_CONFIG= "$BIN_DIR/hiprehab" config check "$R/etc/hiprehab/hiprehab.toml" >&2 || die "the derived 20 Hz config does not pass hiprehab config check"
# The 1 kHz-tuned PD of the VM config at 20 Hz has GM 6.0 dB / PM 34° (run 7 latched
# TrackingError): the derived gains must meet ≥ 6 dB / ≥ 45° at this period with CiA 402's timing
# and the Python drives' late answers: the target acts at the SYNC after it (cyclic synchronous
# modes), one period after the daemon's wake-up (--command-delay-us 50000), and the feedback is
# a period old at the wake-up (runs 9-11 and 12-13: p50 51 ms). Kp 20 / Kd 0.5 had 9.3 dB / 62°
# with the 25 ms and no command delay this check used before 2026-12-18, but 2.9 dB / 27° with
# these; Kp 10 / Kd 0.5 has 8.5 dB / 64° (6.3 dB / 52° at the p99 age, 100 ms).
"$BIN_DIR/hiprehab" --config "$WORK/hiprehab-host-eds.toml" analyze --feedback-age-us 51000 --command-delay-us 50000 --out "$WORK/analyze" >&2 \
    || die "the derived 20 Hz controller does not meet the stability margins (hiprehab analyze)"
mkdir -p "$OUT" && cp "$WORK/analyze/analysis.json" "$WORK/analyze/bode.png" "$OUT/"
install -m 755 "$HERE/canopen/guest-init.sh" "$R/sbin/hiprehab-canopen-init"
cp /bin/busybox "$R/bin/busybox"
echo "PAYLOAD_TIMEOUT=$PAYLOAD_TIMEOUT" > "$R/etc/hiprehab-canopen/vm.conf"
printf 'hiprehab:x:990:990:hiprehab:/var/lib/hiprehab:/bin/false\n' >> "$R/etc/passwd"
printf 'hiprehab:x:990:\n' >> "$R/etc/group"
echo '/dev/vda / ext4 rw 0 1' > "$R/etc/fstab"
IMG=$WORK/disk.img
mke2fs -q -t ext4 -L hiprehab-canopen -d "$R" "$IMG" 1536M > /dev/null || die "mke2fs failed"

vm_disk_initramfs "$WORK/initrd" CANOPEN_VM /sbin/hiprehab-canopen-init $INITRD_MODULES
IMG_S=$(since "$T_IMG")
log "image: $(du -sh "$R" | cut -f1) used on a 1.5 GB ext4, initramfs $(du -h "$INITRD" | cut -f1), in $IMG_S s"
rm -rf "$R"

# ------------------------------------------------------------------- boot
APPEND="console=ttyS0 panic=-1 quiet loglevel=4 mitigations=off random.trust_cpu=on"
log "boot: nice -n 19 qemu-system-x86_64 -accel tcg -m $MEM -smp $SMP, timeout ${TIMEOUT}s (payload ${PAYLOAD_TIMEOUT}s)"
T_BOOT=$(date +%s.%N)
trap - ERR; set +e
nice -n 19 timeout -k 10 "$TIMEOUT" qemu-system-x86_64 \
    -accel tcg -machine pc -cpu max -m "$MEM" -smp "$SMP" \
    -nographic -nodefaults -no-reboot -serial mon:stdio \
    -drive "file=$IMG,format=raw,if=virtio,cache=unsafe" \
    -kernel "$VMLINUZ" -initrd "$INITRD" -append "$APPEND" \
    </dev/null 2>&1 | tee "$WORK/console.raw" | sed -u 's/\r//g' | grep -a --line-buffered 'CANOPEN_VM\|^\[payload\]' >&2
QEMU_RC=${PIPESTATUS[0]}
set -e; trap 'printf "[vm-canopen] FAIL: unexpected error (exit %s) at line %s: %s\n" "$?" "$LINENO" "$BASH_COMMAND" >&2' ERR
BOOT_S=$(since "$T_BOOT")
tr -d '\r' < "$WORK/console.raw" > "$OUT/console.log"
(( QEMU_RC != 124 && QEMU_RC != 137 )) || die "the VM hit the timeout of ${TIMEOUT}s (see $OUT/console.log)"
(( QEMU_RC == 0 )) || die "qemu exited with $QEMU_RC (see $OUT/console.log)"

# ---------------------------------------------------------------- results
debugfs -R "rdump /results $OUT" "$IMG" >/dev/null 2>&1 || die "cannot read the results from the image"
RES=$OUT/results
[[ -f $RES/vm-status.txt ]] || die "no results from the guest (see $OUT/console.log)"
st() { sed -n "s/^$1=//p" "$RES/vm-status.txt" | head -n1; }
grep -q '^SETUP_FAILED' "$RES/vm-status.txt" && die "guest setup failed: $(st SETUP_FAILED)"
[[ $(st REALTIME) == 1 ]] || die "guest /sys/kernel/realtime is '$(st REALTIME)', not 1"
[[ $(st UNAME_V) == *PREEMPT_RT* ]] || die "guest uname -v '$(st UNAME_V)' lacks PREEMPT_RT"
rc=$(st PAYLOAD_EXIT)
if [[ $rc != 0 ]]; then
    tail -n 40 "$RES/payload.log" >&2 || true
    die "payload exited with ${rc:-?} (results in $RES)"
fi
while read -r name code; do [[ $code == 0 ]] || die "$name exited with $code (results in $RES)"; done < "$RES/exit-codes.txt"
{
    echo "kernel=$KVER"
    echo "kernel_package=${KPKG:-?} ${KVER_PKG:-?}"
    echo "uname_v=$(st UNAME_V)"
    echo "image_s=$IMG_S"
    echo "qemu_wall_s=$BOOT_S"
    cat "$RES/versions.txt"
} > "$OUT/vm-summary.txt"

# ------------------------------------------------- independent decode (host)
log "decoding $RES/candump.log with python-can's LogReader and canopen $CANOPEN_VERSION"
PYTHONPATH=$PYDIR/lib-$CANOPEN_VERSION /usr/bin/python3 "$HERE/canopen/decode.py" \
    --eds "$HERE/canopen/drive.eds" --events "$RES/events.txt" --status-dir "$RES" \
    --report "$OUT/decode-report.txt" "$RES/candump.log" >&2 \
    || die "the decoder's checks failed (report in $OUT/decode-report.txt)"
log "each decoder check against a doctored copy of the capture (test_decode.py), the dummy-mapping finding (test_dummy_mapping.py)"
PYTHONPATH=$PYDIR/lib-$CANOPEN_VERSION /usr/bin/python3 "$HERE/canopen/test_decode.py" --eds "$HERE/canopen/drive.eds" "$RES" >&2 \
    || die "a decoder check did not fail on its doctored log"
PYTHONPATH=$PYDIR/lib-$CANOPEN_VERSION /usr/bin/python3 "$HERE/canopen/test_dummy_mapping.py" "$HERE/canopen/drive.eds" >&2 \
    || die "test_dummy_mapping.py"
echo "total_s=$(since "$T0")" >> "$OUT/vm-summary.txt"
log "PASS: motor-io booted and ran three canopen $CANOPEN_VERSION drives on $KVER; qemu ${BOOT_S}s, total $(since "$T0") s; results in $OUT"
