# Sourced: a Debian root file system from mmdebstrap (minbase + packages), built once and cached
# as a tarball keyed by suite, package list and mmdebstrap's version (tests/vm/README.md,
# "Caching"). Used by run-systemd-test.sh (empty NAME, no HOOK: its cache file name is
# unchanged) and run-canopen-test.sh.
#
# vm_rootfs_cached NAME "PKG PKG ..." [HOOK]: sets ROOTFS_TAR to
#   $CACHE/rootfs/$SUITE-NAME-KEY.tar (NAME empty: $SUITE-KEY.tar, run-systemd-test.sh's name),
#   building it first if missing or $FRESH == 1. HOOK: an extra mmdebstrap --customize-hook
#   (part of the key). Needs from the caller: CACHE, SUITE, FRESH, and the functions log, die,
#   since.
vm_rootfs_cached() {
    local name=$1 pkgs=$2 hook=${3:-} sources key t
    sources=/etc/apt/sources.list.d/debian.sources
    [[ -f $sources ]] || sources=/etc/apt/sources.list
    [[ -f $sources ]] || die "no apt sources on the host to build the root fs from"
    if [[ -n $hook ]]; then
        key=$(printf '%s\n' "$SUITE" "$pkgs" "$(mmdebstrap --version)" "$hook" | sha256sum | cut -c1-16)
    else
        key=$(printf '%s\n' "$SUITE" "$pkgs" "$(mmdebstrap --version)" | sha256sum | cut -c1-16)
    fi
    ROOTFS_TAR=$CACHE/rootfs/$SUITE-${name:+$name-}$key.tar
    mkdir -p "$CACHE/rootfs"
    exec 8> "$CACHE/rootfs/.lock"
    flock 8
    if [[ $FRESH == 1 || ! -f $ROOTFS_TAR ]]; then
        t=$(date +%s.%N)
        log "mmdebstrap $SUITE (minbase + ${pkgs// /,}) → $ROOTFS_TAR"
        rm -f "$ROOTFS_TAR.tmp"
        local hooks=(--customize-hook='rm -f "$1"/etc/machine-id; touch "$1"/etc/machine-id')
        [[ -z $hook ]] || hooks+=(--customize-hook="$hook")
        nice -n 19 mmdebstrap --quiet --variant=minbase --include="${pkgs// /,}" --format=tar \
            "${hooks[@]}" "$SUITE" "$ROOTFS_TAR.tmp" "$sources" >&2 || die "mmdebstrap failed"
        mv "$ROOTFS_TAR.tmp" "$ROOTFS_TAR"
        log "root fs built in $(since "$t") s ($(du -h "$ROOTFS_TAR" | cut -f1))"
    else
        log "root fs from cache: $ROOTFS_TAR"
    fi
    flock -u 8
}

# vm_disk_initramfs DIR TAG NEXT_INIT MODULE...: a busybox initramfs in DIR (DIR.gz written,
# INITRD set to it) whose /init (disk-initramfs-init.sh) loads MODULE... (resolved by kernel.sh's
# vm_modules_resolve), mounts /dev/vda and switch_roots to NEXT_INIT; its console lines carry TAG.
vm_disk_initramfs() {
    local dir=$1 tag=$2 next=$3 rel dst a
    shift 3
    mkdir -p "$dir"/{bin,sbin,proc,sys,dev,newroot}
    cp /bin/busybox "$dir/bin/busybox"
    for a in sh mount umount insmod sleep mkdir switch_root poweroff echo cat; do ln -s busybox "$dir/bin/$a"; done
    vm_modules_resolve "$@"
    : > "$dir/modules"
    mkdir -p "$dir/lib/modules"
    for rel in "${ORDER[@]}"; do
        dst=/lib/modules/${rel##*/}; dst=${dst%.xz}; dst=${dst%.zst}; dst=${dst%.gz}
        ko_cat "$MODDIR/$rel" > "$dir$dst"; echo "$dst" >> "$dir/modules"
    done
    install -m 755 "$(dirname "${BASH_SOURCE[0]}")/disk-initramfs-init.sh" "$dir/init"
    echo "$tag" > "$dir/tag"
    echo "$next" > "$dir/next-init"
    INITRD=$dir.gz
    ( cd "$dir" && find . | LC_ALL=C sort | /bin/busybox cpio -o -H newc -R 0:0 2>/dev/null ) | gzip -1 -n > "$INITRD"
}

# vm_out_dir: make $OUT (absolute afterwards) empty for this run; refuses a non-empty directory
# that an earlier run of these scripts did not make (its marker file .hiprehab-vm-out).
vm_out_dir() {
    mkdir -p "$OUT"; OUT=$(realpath "$OUT")
    if [[ -n $(ls -A "$OUT") ]]; then
        [[ -f $OUT/.hiprehab-vm-out ]] || die "output dir $OUT is not empty and was not made by this script; refusing to wipe it"
        find "$OUT" -mindepth 1 -delete
    fi
    touch "$OUT/.hiprehab-vm-out"
}

# vm_unpack_rootfs DIR MODULE...: $ROOTFS_TAR unpacked into DIR, the kernel's MODULE... (and what
# they need) added under /lib/modules/$KVER, depmod run inside (modules.alias: loaded on demand).
vm_unpack_rootfs() {
    local r=$1 rel
    shift
    mkdir -p "$r"
    tar -xpf "$ROOTFS_TAR" -C "$r" --numeric-owner
    vm_modules_resolve "$@"
    for rel in "${ORDER[@]}"; do
        mkdir -p "$r/lib/modules/$KVER/$(dirname "$rel")"
        cp "$MODDIR/$rel" "$r/lib/modules/$KVER/$rel"
    done
    cp "$MODDIR"/modules.builtin* "$MODDIR"/modules.order "$r/lib/modules/$KVER/"
    chroot "$r" depmod "$KVER" || die "depmod in the image failed"
}
