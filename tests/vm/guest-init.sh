#!/bin/sh
# PID 1 of the hiprehab PREEMPT_RT test VM (busybox sh).
#
# Installed as /init in the initramfs built by tests/vm/run-vm-test.sh.
# Do not run this on a real machine.
#
# Contract with the host (run-vm-test.sh):
#   * every status line on the console (ttyS0) starts with "HIPREHAB_VM: "
#   * results (/results, tar.gz, base64) go to the second serial port ttyS1,
#     framed by HIPREHAB_RESULTS_BEGIN / HIPREHAB_RESULTS_END lines
#   * the guest always powers off, also when something failed
export PATH=/usr/local/bin:/usr/bin:/usr/sbin:/bin:/sbin
export HOME=/root
umask 022

say() { echo "HIPREHAB_VM: $*"; echo "$*" >> /results/vm-status.txt 2>/dev/null; }

setup_failed=""
fail() { say "SETUP_FAILED=$*"; [ -n "$setup_failed" ] || setup_failed="$*"; }

die_hard() {
    # last resort: never leave the host waiting for its timeout
    echo "HIPREHAB_VM: FATAL $*"
    poweroff -f
    echo o > /proc/sysrq-trigger
    sleep 1000
}

mount -t proc proc /proc || die_hard "mount proc"
mount -t sysfs sysfs /sys || die_hard "mount sysfs"
mount -t devtmpfs devtmpfs /dev || die_hard "mount devtmpfs"
mkdir -p /dev/shm /dev/pts /dev/mqueue
mount -t tmpfs -o mode=1777,nosuid,nodev tmpfs /dev/shm || die_hard "mount /dev/shm"
mount -t tmpfs -o mode=1777,nosuid,nodev tmpfs /tmp || die_hard "mount /tmp"
mount -t tmpfs -o mode=755,nosuid,nodev tmpfs /run || die_hard "mount /run"
mount -t devpts devpts /dev/pts || true
mount -t mqueue mqueue /dev/mqueue 2>/dev/null || true
mkdir -p /results /var/log /var/lib /run/hiprehab
[ -e /dev/console ] || mknod /dev/console c 5 1
hostname hiprehab-vm
ip link set lo up 2>/dev/null || true

# host-provided settings (written by run-vm-test.sh)
PAYLOAD_TIMEOUT=240
MODULES_FILE=/etc/hiprehab-vm/modules
VCAN_IFACES=vcan0
# shellcheck disable=SC1091
. /etc/hiprehab-vm/vm.conf || fail "cannot read /etc/hiprehab-vm/vm.conf"

say "BOOTED kernel=$(uname -r) uptime=$(cut -d' ' -f1 /proc/uptime)s"

# ---- PREEMPT_RT checks -------------------------------------------------
rt=$(cat /sys/kernel/realtime 2>/dev/null || echo missing)
say "REALTIME=$rt"
say "UNAME_V=$(uname -v)"
say "UNAME_R=$(uname -r)"
[ "$rt" = 1 ] || fail "/sys/kernel/realtime is '$rt', not 1"
case "$(uname -v)" in
    *PREEMPT_RT*) ;;
    *) fail "uname -v lacks PREEMPT_RT" ;;
esac
say "NPROC=$(nproc)"

# ---- CAN modules + virtual CAN interfaces -------------------------------
while read -r ko; do
    [ -n "$ko" ] || continue
    if insmod "$ko"; then
        say "INSMOD_OK=$(basename "$ko")"
    else
        fail "insmod $ko"
    fi
done < "$MODULES_FILE"

for ifc in $VCAN_IFACES; do
    if ip link add dev "$ifc" type vcan && ip link set up "$ifc"; then
        say "VCAN_UP=$ifc"
    else
        fail "could not create $ifc"
    fi
done
ip link show > /results/ip-link.txt 2>&1 || true

# ---- payload -------------------------------------------------------------
payload_rc=255
if [ -n "$setup_failed" ]; then
    say "PAYLOAD_SKIPPED because setup failed: $setup_failed"
else
    say "PAYLOAD_START timeout=${PAYLOAD_TIMEOUT}s"
    export RESULTS=/results HIPREHAB_VM=1 CAN_IFACE="${VCAN_IFACES%% *}" CAN_IFACES="$VCAN_IFACES"
    # iceoryx2 node/service files where the systemd units put them
    export HIPREHAB_IOX2_ROOT=/run/hiprehab
    # Payload output goes to /results/payload.log and, prefixed, to the
    # console. The tee/sed pair reads from FIFOs, so daemons the payload
    # leaves running (holding the FIFO open) cannot make init hang.
    mkfifo /tmp/payload.fifo /tmp/console.fifo
    sed 's/^/[payload] /' < /tmp/console.fifo &
    sed_pid=$!
    tee /results/payload.log < /tmp/payload.fifo > /tmp/console.fifo &
    tee_pid=$!
    # `timeout` sends TERM to the payload shell only; stopping the daemons it
    # started is the payload's job (trap EXIT there).
    ( cd /results && exec timeout -s TERM "$PAYLOAD_TIMEOUT" /bin/sh /payload.sh ) \
        > /tmp/payload.fifo 2>&1 < /dev/null &
    wait $!
    payload_rc=$?
    usleep 300000
    kill "$tee_pid" 2>/dev/null
    wait "$tee_pid" "$sed_pid" 2>/dev/null
    [ "$payload_rc" = 143 ] && say "PAYLOAD_TIMED_OUT after ${PAYLOAD_TIMEOUT}s"
fi
say "PAYLOAD_EXIT=$payload_rc"

# ---- send results to the host over ttyS1 -------------------------------
dmesg > /results/dmesg.txt 2>&1 || true
cp /proc/cmdline /results/cmdline.txt 2>/dev/null || true
sync
if tar -C /results -czf /tmp/results.tgz . ; then
    sum=$(sha256sum /tmp/results.tgz | cut -d' ' -f1)
    stty -F /dev/ttyS1 raw -echo 2>/dev/null || true
    {
        echo "HIPREHAB_RESULTS_BEGIN sha256=$sum"
        base64 /tmp/results.tgz
        echo "HIPREHAB_RESULTS_END"
    } > /dev/ttyS1
    # closing the tty above waits for the UART to drain; be generous anyway
    sleep 1
    say "RESULTS_SENT sha256=$sum bytes=$(wc -c < /tmp/results.tgz)"
else
    say "RESULTS_FAILED tar"
fi
say "POWEROFF"
poweroff -f
die_hard "poweroff -f returned"
