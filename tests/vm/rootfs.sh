# Sourced: a Debian root file system from mmdebstrap (minbase + packages), built once and cached
# as a tarball keyed by suite, package list and mmdebstrap's version (tests/vm/README.md,
# "Caching"). The same recipe as run-systemd-test.sh's root fs (which still has its own copy:
# this logic with an empty NAME and no HOOK, less the nice; it was being run when this was
# factored out, so it was left untouched).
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
