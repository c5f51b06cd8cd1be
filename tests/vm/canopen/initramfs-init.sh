#!/bin/sh
# initramfs /init of the CANopen interop VM test (busybox): load the modules the root disk needs
# (virtio-blk, ext4), mount /dev/vda and hand over to the test's own init (no systemd).
PATH=/bin:/sbin:/usr/bin:/usr/sbin
export PATH
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
while read -r m; do
    insmod "$m" || echo "CANOPEN_VM: initramfs insmod $m FAILED"
done < /modules
i=0
while [ ! -b /dev/vda ]; do
    i=$((i + 1)); [ "$i" -le 100 ] || { echo "CANOPEN_VM: initramfs no /dev/vda"; poweroff -f; }
    sleep 0.1
done
mkdir -p /newroot
mount -t ext4 -o rw /dev/vda /newroot || { echo "CANOPEN_VM: initramfs cannot mount /dev/vda"; poweroff -f; }
umount /proc /sys
mount --move /dev /newroot/dev 2>/dev/null || umount /dev
exec switch_root /newroot /sbin/hiprehab-canopen-init
