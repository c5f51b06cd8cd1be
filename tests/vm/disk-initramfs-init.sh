#!/bin/sh
# initramfs /init of the VM tests that boot a Debian root disk (run-systemd-test.sh,
# run-canopen-test.sh; built by rootfs.sh's vm_disk_initramfs): load the modules the root disk
# needs (virtio-blk, ext4: modules in Debian's kernel), mount /dev/vda and hand over to the init
# named in /next-init (systemd's /sbin/init, or a test's own). Console lines carry the tag in /tag.
PATH=/bin:/sbin:/usr/bin:/usr/sbin
export PATH
TAG=$(cat /tag)
NEXT=$(cat /next-init)
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
while read -r m; do
    insmod "$m" || echo "$TAG: initramfs insmod $m FAILED"
done < /modules
i=0
while [ ! -b /dev/vda ]; do
    i=$((i + 1)); [ "$i" -le 100 ] || { echo "$TAG: initramfs no /dev/vda"; poweroff -f; }
    sleep 0.1
done
mkdir -p /newroot
mount -t ext4 -o rw /dev/vda /newroot || { echo "$TAG: initramfs cannot mount /dev/vda"; poweroff -f; }
umount /proc /sys
mount --move /dev /newroot/dev 2>/dev/null || umount /dev
echo "$TAG: initramfs → $NEXT"
exec switch_root /newroot "$NEXT"
