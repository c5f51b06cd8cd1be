#!/usr/bin/env bash
# Boot Debian's PREEMPT_RT kernel in QEMU (TCG, never KVM), run a payload
# script inside a busybox initramfs with vcan0 up, and bring its results back.
#
#   tests/vm/run-vm-test.sh [PAYLOAD]       PAYLOAD: a name (smoke -> payload-smoke.sh)
#                                            or a path; default: smoke
#
# See tests/vm/README.md for the environment variables.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
T0=$(date +%s.%N)

log()  { printf '[vm-test] %s\n' "$*" >&2; }
warn() { printf '[vm-test] WARNING: %s\n' "$*" >&2; }
die()  { printf '[vm-test] FAIL: %s\n' "$*" >&2; exit 1; }
on_err() { printf '[vm-test] FAIL: unexpected error (exit %s) at %s line %s: %s\n' "$1" "${BASH_SOURCE[0]}" "$2" "$3" >&2; }
trap 'on_err "$?" "$LINENO" "$BASH_COMMAND"' ERR
since() { awk -v a="$1" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }

usage() { sed -n '2,9p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

# ---------------------------------------------------------------- settings
if [[ $# -gt 1 ]]; then usage >&2; die "at most one argument"; fi
case ${1:-} in -h|--help) usage; exit 0 ;; esac

PAYLOAD=${HIPREHAB_VM_PAYLOAD:-}
if [[ $# -eq 1 ]]; then
    [[ -z $PAYLOAD ]] || die "give the payload either as argument or as HIPREHAB_VM_PAYLOAD, not both"
    if [[ -f $1 ]]; then PAYLOAD=$1; else PAYLOAD=$HERE/payload-$1.sh; fi
fi
PAYLOAD=${PAYLOAD:-$HERE/payload-smoke.sh}
[[ -f $PAYLOAD ]] || die "payload script not found: $PAYLOAD"
PAYLOAD=$(realpath "$PAYLOAD")
PNAME=$(basename "$PAYLOAD" .sh); PNAME=${PNAME#payload-}
if [[ -n ${HIPREHAB_VM_CHECK+x} ]]; then
    CHECK=$HIPREHAB_VM_CHECK              # set but empty: no host check
else
    CHECK=$(dirname "$PAYLOAD")/check-$PNAME.sh
    [[ -f $CHECK ]] || CHECK=""
fi
[[ -z $CHECK || -f $CHECK ]] || die "HIPREHAB_VM_CHECK not found: $CHECK"

CACHE=${HIPREHAB_VM_CACHE:-/var/cache/hiprehab-vm}
OUT=${HIPREHAB_VM_OUT:-./out/vm}
BIN_DIR=${HIPREHAB_BIN_DIR:-}
BINS=${HIPREHAB_VM_BINS:-hiprehabd hiprehab-motor-io hiprehab-emulator hiprehab-logger hiprehab-planner hiprehab}
CONFIG_DIR=${HIPREHAB_VM_CONFIG_DIR:-}
OVERLAY=${HIPREHAB_VM_OVERLAY:-}
EXTRA_BINS=${HIPREHAB_VM_EXTRA_BINS:-}
GUEST_TOOLS="candump cansend cangen canbusload cansniffer cyclictest chrt"
MODULES=${HIPREHAB_VM_MODULES:-can-dev can can-raw vcan}
VCAN=${HIPREHAB_VM_VCAN:-vcan0 vcan1}
TIMEOUT=${HIPREHAB_VM_TIMEOUT:-300}
PAYLOAD_TIMEOUT=${HIPREHAB_VM_PAYLOAD_TIMEOUT:-$((TIMEOUT - 60))}
MEM=${HIPREHAB_VM_MEM:-1024}
SMP=${HIPREHAB_VM_SMP:-2}
CPU=${HIPREHAB_VM_CPU:-max}
APPEND_EXTRA=${HIPREHAB_VM_APPEND:-}
COMPRESS=${HIPREHAB_VM_INITRD_COMPRESS:-gzip}
STRIP=${HIPREHAB_VM_STRIP:-1}
NO_INSTALL=${HIPREHAB_VM_NO_INSTALL:-0}
KEEP=${HIPREHAB_VM_KEEP:-0}
META_PKG=linux-image-rt-amd64

[[ $TIMEOUT =~ ^[0-9]+$ && $PAYLOAD_TIMEOUT =~ ^[0-9]+$ ]] || die "timeouts must be integers (seconds)"
(( PAYLOAD_TIMEOUT > 0 && PAYLOAD_TIMEOUT < TIMEOUT )) \
    || die "need 0 < HIPREHAB_VM_PAYLOAD_TIMEOUT ($PAYLOAD_TIMEOUT) < HIPREHAB_VM_TIMEOUT ($TIMEOUT)"
case $COMPRESS in gzip|none) ;; *) die "HIPREHAB_VM_INITRD_COMPRESS must be gzip or none" ;; esac
[[ -z $BIN_DIR || -d $BIN_DIR ]] || die "HIPREHAB_BIN_DIR is not a directory: $BIN_DIR"
[[ -z $CONFIG_DIR || -d $CONFIG_DIR ]] || die "HIPREHAB_VM_CONFIG_DIR is not a directory: $CONFIG_DIR"
[[ -z $OVERLAY || -d $OVERLAY ]] || die "HIPREHAB_VM_OVERLAY is not a directory: $OVERLAY"
if [[ -e /dev/kvm ]]; then log "note: /dev/kvm exists but is deliberately NOT used (-accel tcg)"; fi

# ------------------------------------------------------------ host packages
APT_UPDATED=0
apt_update_once() {
    (( APT_UPDATED )) && return 0
    log "apt-get update"
    apt-get update -qq >&2 || die "apt-get update failed"
    APT_UPDATED=1
}
apt_install() {
    [[ $NO_INSTALL == 1 ]] && die "missing host packages: $* (HIPREHAB_VM_NO_INSTALL=1, not installing)"
    [[ $(id -u) == 0 ]] || die "missing host packages: $* (run as root or install them: apt-get install $*)"
    log "installing host packages: $*"
    if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >&2; then
        apt_update_once
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >&2 \
            || die "apt-get install $* failed"
    fi
}
is_static() { ! ldd "$1" >/dev/null 2>&1; }

need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
if [[ ! -x /bin/busybox ]] || ! is_static /bin/busybox; then need+=(busybox-static); fi
for t in candump cansend cangen canbusload cansniffer; do
    command -v "$t" >/dev/null || { need+=(can-utils); break; }
done
command -v cyclictest >/dev/null || need+=(rt-tests)
command -v chrt >/dev/null || need+=(util-linux)
command -v dpkg-deb >/dev/null || need+=(dpkg)
if [[ $STRIP == 1 ]] && ! command -v strip >/dev/null; then need+=(binutils); fi
(( ${#need[@]} == 0 )) || apt_install "${need[@]}"
is_static /bin/busybox || die "/bin/busybox is not static (busybox-static needed)"
for t in qemu-system-x86_64 timeout flock realpath base64 sha256sum gzip find sort; do
    command -v "$t" >/dev/null || die "host tool missing: $t"
done

# ------------------------------------------------------- kernel (cached)
# shellcheck source=kernel.sh
source "$HERE/kernel.sh"
vm_kernel_fetch

# ------------------------------------------------------------- work dirs
WORK=$(mktemp -d "${TMPDIR:-/tmp}/hiprehab-vm.XXXXXX")
cleanup() { if [[ $KEEP == 1 ]]; then log "kept work dir $WORK"; else rm -rf "$WORK"; fi; }
trap cleanup EXIT
R=$WORK/rootfs
mkdir -p "$R"/{bin,sbin,usr/bin,usr/sbin,usr/lib,lib,lib64,etc/hiprehab-vm,etc/hiprehab,proc,sys,dev,tmp,run,results,root,var/log,var/lib}

mkdir -p "$OUT"
OUT=$(realpath "$OUT")
if [[ -n $(ls -A "$OUT") ]]; then
    [[ -f $OUT/.hiprehab-vm-out ]] \
        || die "output dir $OUT is not empty and was not made by this script; refusing to wipe it"
    find "$OUT" -mindepth 1 -delete
fi
touch "$OUT/.hiprehab-vm-out"

# ---------------------------------------------------------- initramfs
T_INITRD=$(date +%s.%N)

# copy an ELF (or script) plus the shared libraries ldd reports
copy_elf() {   # copy_elf <host-path> <path-in-guest> [strip]
    local src=$1 dst=$R$2 do_strip=${3:-0} line lib
    mkdir -p "$(dirname "$dst")"
    rm -f "$dst"
    cp -L "$src" "$dst"
    chmod 755 "$dst"
    if [[ $do_strip == 1 && $STRIP == 1 ]] && head -c4 "$dst" | grep -q 'ELF'; then
        strip --strip-debug "$dst" 2>/dev/null || warn "strip failed for $src (copied unstripped)"
    fi
    local out
    if ! out=$(ldd "$src" 2>&1); then
        [[ $out == *"not a dynamic executable"* || $out == *"statically linked"* ]] && return 0
        head -c2 "$src" | grep -q '#!' && return 0
        die "ldd $src failed: $out"
    fi
    if grep -q 'not found' <<<"$out"; then die "ldd $src: missing libraries: $(grep 'not found' <<<"$out" | tr -s ' \t' ' ')"; fi
    while read -r line; do
        lib=""
        if [[ $line =~ =\>\ (/[^ ]+) ]]; then lib=${BASH_REMATCH[1]}
        elif [[ $line =~ ^(/[^ ]+) ]]; then lib=${BASH_REMATCH[1]}; fi
        [[ -n $lib && ! -e $R$lib ]] || continue
        mkdir -p "$R$(dirname "$lib")"
        cp -L "$lib" "$R$lib"
    done <<<"$out"
}

# busybox + applet links (real tools copied later replace the links)
cp /bin/busybox "$R/bin/busybox"
while read -r applet; do
    if [[ -n $applet && ! -e $R/$applet ]]; then ln -s /bin/busybox "$R/$applet"; fi
done < <(/bin/busybox --list-full)

for t in $GUEST_TOOLS; do
    copy_elf "$(command -v "$t")" "/usr/bin/$t"
done
for t in $EXTRA_BINS; do
    p=$t; [[ $p == */* ]] || p=$(command -v "$t") || die "HIPREHAB_VM_EXTRA_BINS: $t not found"
    [[ -f $p ]] || die "HIPREHAB_VM_EXTRA_BINS: $p not found"
    copy_elf "$p" "/usr/bin/$(basename "$p")" 1
done

# project binaries
copied_bins=()
if [[ -n $BIN_DIR ]]; then
    for b in $BINS; do
        if [[ -f $BIN_DIR/$b ]]; then
            copy_elf "$BIN_DIR/$b" "/usr/bin/$b" 1
            copied_bins+=("$b")
        else
            warn "project binary not found: $BIN_DIR/$b"
        fi
    done
    log "project binaries in guest: ${copied_bins[*]:-(none)}"
    (( ${#copied_bins[@]} > 0 )) || warn "HIPREHAB_BIN_DIR=$BIN_DIR contains none of: $BINS"
else
    log "HIPREHAB_BIN_DIR not set: no project binaries in the guest"
fi
# a payload declares what it needs with a line "# vm-require-bins: a b c"
req=$(sed -n 's/^#[[:space:]]*vm-require-bins:[[:space:]]*//p' "$PAYLOAD" | head -n1)
for b in $req; do
    [[ $b == "("* ]] && break      # "(none ...)" comment
    [[ -x $R/usr/bin/$b ]] || die "payload $(basename "$PAYLOAD") requires '$b' but it is not in HIPREHAB_BIN_DIR (${BIN_DIR:-unset})"
done

if [[ -n $CONFIG_DIR ]]; then cp -a "$CONFIG_DIR"/. "$R/etc/hiprehab/"; fi
if [[ -n $OVERLAY ]]; then cp -a "$OVERLAY"/. "$R/"; fi

# kernel modules, dependencies first
vm_modules_resolve $MODULES
: > "$R/etc/hiprehab-vm/modules"
for rel in "${ORDER[@]}"; do
    dst=/lib/modules/$KVER/${rel%.xz}; dst=${dst%.zst}; dst=${dst%.gz}
    mkdir -p "$R$(dirname "$dst")"
    ko_cat "$MODDIR/$rel" > "$R$dst"
    echo "$dst" >> "$R/etc/hiprehab-vm/modules"
done
log "modules (load order): $(sed 's#.*/##' "$R/etc/hiprehab-vm/modules" | tr '\n' ' ')"

printf 'root:x:0:0:root:/root:/bin/sh\nhiprehab:x:990:990:hiprehab:/var/lib/hiprehab:/bin/false\n' > "$R/etc/passwd"
printf 'root:x:0:\nhiprehab:x:990:\n' > "$R/etc/group"
cat > "$R/etc/hiprehab-vm/vm.conf" <<EOF
PAYLOAD_TIMEOUT=$PAYLOAD_TIMEOUT
VCAN_IFACES="$VCAN"
MODULES_FILE=/etc/hiprehab-vm/modules
EOF
install -m 755 "$HERE/guest-init.sh" "$R/init"
install -m 755 "$PAYLOAD" "$R/payload.sh"

INITRD=$WORK/initramfs.cpio
( cd "$R" && find . | LC_ALL=C sort | /bin/busybox cpio -o -H newc -R 0:0 2>/dev/null ) > "$INITRD"
[[ -s $INITRD ]] || die "cpio produced nothing"
if [[ $COMPRESS == gzip ]]; then gzip -1 -n "$INITRD"; INITRD=$INITRD.gz; fi
log "initramfs: $(du -h "$INITRD" | cut -f1) ($COMPRESS, rootfs $(du -sh "$R" | cut -f1)) in $(since "$T_INITRD") s"

# ------------------------------------------------------------------ boot
CONSOLE=$WORK/console.log
SERIAL1=$WORK/ttyS1.log
APPEND="console=ttyS0 panic=-1 quiet loglevel=4 mitigations=off random.trust_cpu=on $APPEND_EXTRA"
log "booting: qemu-system-x86_64 -accel tcg -m $MEM -smp $SMP -cpu $CPU, timeout ${TIMEOUT}s (payload ${PAYLOAD_TIMEOUT}s), payload $(basename "$PAYLOAD")"
T_BOOT=$(date +%s.%N)
trap - ERR; set +e
timeout -k 10 "$TIMEOUT" qemu-system-x86_64 \
    -accel tcg -machine pc -cpu "$CPU" -m "$MEM" -smp "$SMP" \
    -nographic -nodefaults -no-reboot \
    -serial mon:stdio -serial "file:$SERIAL1" \
    -kernel "$VMLINUZ" -initrd "$INITRD" -append "$APPEND" \
    </dev/null 2>&1 | tee "$CONSOLE"
QEMU_RC=${PIPESTATUS[0]}
set -e; trap 'on_err "$?" "$LINENO" "$BASH_COMMAND"' ERR
BOOT_S=$(since "$T_BOOT")
tr -d '\r' < "$CONSOLE" > "$OUT/console.log"
CONSOLE=$OUT/console.log

# ------------------------------------------------------------ assertions
status() { grep -a -o "HIPREHAB_VM: $1=.*" "$CONSOLE" | head -n1 | sed "s/^HIPREHAB_VM: $1=//"; }
if (( QEMU_RC == 124 || QEMU_RC == 137 )); then die "VM hit the hard timeout of ${TIMEOUT}s (see $CONSOLE)"; fi
(( QEMU_RC == 0 )) || die "qemu exited with status $QEMU_RC (see $CONSOLE)"
grep -aq 'HIPREHAB_VM: BOOTED' "$CONSOLE" || die "guest init never started (see $CONSOLE)"
grep -aq 'HIPREHAB_VM: POWEROFF' "$CONSOLE" || die "guest did not reach a clean poweroff (kernel panic? see $CONSOLE)"

fails=()
[[ $(status REALTIME) == 1 ]] || fails+=("guest /sys/kernel/realtime is '$(status REALTIME)', not 1")
[[ $(status UNAME_V) == *PREEMPT_RT* ]] || fails+=("guest uname -v '$(status UNAME_V)' lacks PREEMPT_RT")
if grep -aq 'HIPREHAB_VM: SETUP_FAILED' "$CONSOLE"; then
    fails+=("guest setup failed: $(grep -a -o 'HIPREHAB_VM: SETUP_FAILED=.*' "$CONSOLE" | sed 's/^HIPREHAB_VM: SETUP_FAILED=//' | paste -sd';')")
fi
PAYLOAD_RC=$(status PAYLOAD_EXIT)
[[ $PAYLOAD_RC =~ ^[0-9]+$ ]] || fails+=("no payload exit status on the console")
if [[ $PAYLOAD_RC == 143 ]]; then
    fails+=("payload $(basename "$PAYLOAD") was killed after HIPREHAB_VM_PAYLOAD_TIMEOUT=${PAYLOAD_TIMEOUT}s (exit 143)")
elif [[ $PAYLOAD_RC != 0 ]]; then
    fails+=("payload $(basename "$PAYLOAD") exited with status ${PAYLOAD_RC:-?}")
fi

# results: base64 tar.gz between markers on ttyS1
[[ -f $SERIAL1 ]] || die "no output on the second serial port"
tr -d '\r' < "$SERIAL1" > "$WORK/ttyS1.txt"
want=$(sed -n 's/^HIPREHAB_RESULTS_BEGIN sha256=//p' "$WORK/ttyS1.txt" | head -n1)
grep -q '^HIPREHAB_RESULTS_END$' "$WORK/ttyS1.txt" || die "results on ttyS1 incomplete (no HIPREHAB_RESULTS_END); ${fails[*]:-}"
sed -n '/^HIPREHAB_RESULTS_BEGIN/,/^HIPREHAB_RESULTS_END$/{/^HIPREHAB_RESULTS_/d;p}' "$WORK/ttyS1.txt" \
    | base64 -d > "$WORK/results.tgz" || die "results are not valid base64"
got=$(sha256sum "$WORK/results.tgz" | cut -d' ' -f1)
[[ -n $want && $got == "$want" ]] || die "results checksum mismatch (guest $want, host $got)"
tar -xzf "$WORK/results.tgz" -C "$OUT" || die "cannot unpack results"

{
    echo "payload=$(basename "$PAYLOAD")"
    echo "payload_exit=${PAYLOAD_RC:-?}"
    echo "kernel_package=${KPKG:-?} ${KVER_PKG:-?}"
    echo "kernel=$KVER"
    echo "uname_v=$(status UNAME_V)"
    echo "realtime=$(status REALTIME)"
    echo "project_bins=${copied_bins[*]:-}"
    echo "qemu_wall_s=$BOOT_S"
    echo "guest_uptime_at_init=$(grep -a -o 'HIPREHAB_VM: BOOTED .*' "$CONSOLE" | head -n1 | sed -n 's/.*uptime=//p')"
} > "$OUT/vm-summary.txt"

if (( ${#fails[@]} )); then
    for f in "${fails[@]}"; do printf '[vm-test] FAIL: %s\n' "$f" >&2; done
    if [[ -f $OUT/payload.log ]]; then log "--- tail of payload.log ---"; tail -n 40 "$OUT/payload.log" >&2; fi
    die "VM test '$PNAME' failed (results in $OUT)"
fi

if [[ -n $CHECK ]]; then
    log "host check: $CHECK $OUT"
    HIPREHAB_VM_OUT=$OUT bash "$CHECK" "$OUT" || die "host check $(basename "$CHECK") failed (results in $OUT)"
fi

log "PASS: payload '$PNAME' on $KVER ($(status UNAME_V)); REALTIME=1; qemu ${BOOT_S}s, total $(since "$T0")s; results in $OUT"
