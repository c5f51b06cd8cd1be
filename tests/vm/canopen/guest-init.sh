#!/bin/sh
# PID 1 of the CANopen interop VM test (Debian root fs, dash; installed as
# /sbin/hiprehab-canopen-init by tests/vm/run-canopen-test.sh). Mounts, checks PREEMPT_RT, loads
# the CAN modules, brings up vcan0, runs payload.sh with a time-out, leaves everything in
# /results on the disk (the host reads it with debugfs), always powers off.
export PATH=/usr/local/bin:/usr/bin:/usr/sbin:/bin:/sbin
export HOME=/root
umask 022
mount -t proc proc /proc
mount -t sysfs sysfs /sys
[ -e /dev/null ] || mount -t devtmpfs devtmpfs /dev
mkdir -p /dev/shm /dev/pts /dev/mqueue
mount -t tmpfs -o mode=1777,nosuid,nodev tmpfs /dev/shm
mount -t tmpfs -o mode=1777,nosuid,nodev tmpfs /tmp
mount -t tmpfs -o mode=755,nosuid,nodev tmpfs /run
mount -t devpts devpts /dev/pts 2>/dev/null || true
mkdir -p /run/hiprehab
R=/results
rm -rf "$R"; mkdir -p "$R"
say() { echo "CANOPEN_VM: $*"; echo "$*" >> "$R/vm-status.txt"; }
finish() {
    dmesg > "$R/dmesg.txt" 2>/dev/null || true
    sync
    mount -o remount,ro / 2>/dev/null || true
    sync
    say POWEROFF
    /bin/busybox poweroff -f
    echo o > /proc/sysrq-trigger
    sleep 100
}
. /etc/hiprehab-canopen/vm.conf
say "BOOTED kernel=$(uname -r) uptime=$(cut -d' ' -f1 /proc/uptime)s"
say "REALTIME=$(cat /sys/kernel/realtime 2>/dev/null || echo missing)"
say "UNAME_V=$(uname -v)"
hostname hiprehab-canopen-vm
ip link set lo up
for m in can can-raw can-bcm can-dev vcan; do
    modprobe "$m" || { say "SETUP_FAILED=modprobe $m"; finish; }
done
ip link add dev vcan0 type vcan && ip link set up vcan0 || { say "SETUP_FAILED=vcan0"; finish; }
say "VCAN_UP=vcan0"
cd "$R"
rc=0
timeout -k 10 "$PAYLOAD_TIMEOUT" sh /opt/hiprehab-canopen/payload.sh > "$R/payload.log" 2>&1 || rc=$?
sed 's/^/[payload] /' "$R/payload.log" | tail -n 60
say "PAYLOAD_EXIT=$rc"
finish
