# Sourced by run-vm-test.sh and run-systemd-test.sh: Debian's stock PREEMPT_RT kernel, fetched
# with apt-get download once and cached, extracted, in $CACHE (tests/vm/README.md, "Caching").
# Needs from the caller: CACHE, META_PKG, and the functions log, warn, die, since,
# apt_update_once. Sets KPKG, KVER_PKG, KDIR, KROOT, KVER, MODDIR, VMLINUZ.
vm_kernel_fetch() {
    mkdir -p "$CACHE/debs" "$CACHE/kernels"
    exec 9> "$CACHE/.lock"
    flock 9    # serialise concurrent runs on the cache

    resolve_kernel_pkg() {
        local p=${HIPREHAB_VM_KERNEL_PKG:-}
        if [[ -z $p ]]; then
            p=$(apt-cache depends "$META_PKG" 2>/dev/null \
                | awk '$1 == "Depends:" && $2 ~ /^linux-image-[0-9].*-rt-amd64$/ { print $2; exit }')
        fi
        printf '%s' "$p"
    }
    KPKG=$(resolve_kernel_pkg)
    KVER_PKG=""
    [[ -n $KPKG ]] && KVER_PKG=$(apt-cache policy "$KPKG" 2>/dev/null | awk '$1 == "Candidate:" { print $2 }')
    if [[ -z $KPKG || -z $KVER_PKG || $KVER_PKG == "(none)" ]]; then
        apt_update_once
        KPKG=$(resolve_kernel_pkg)
        [[ -n $KPKG ]] && KVER_PKG=$(apt-cache policy "$KPKG" 2>/dev/null | awk '$1 == "Candidate:" { print $2 }')
    fi
    KDIR=""
    if [[ -n $KPKG && -n $KVER_PKG && $KVER_PKG != "(none)" ]]; then
        KDIR=$CACHE/kernels/${KPKG}_${KVER_PKG}
    elif [[ -n ${HIPREHAB_VM_KERNEL_PKG:-} ]]; then
        die "HIPREHAB_VM_KERNEL_PKG=$HIPREHAB_VM_KERNEL_PKG is not known to apt"
    else
        # apt cannot tell us: fall back to the newest complete cached kernel, loudly
        warn "cannot resolve the PREEMPT_RT kernel package via apt (${HIPREHAB_VM_KERNEL_PKG:-$META_PKG})"
        KDIR=$(ls -1d "$CACHE"/kernels/*/.complete 2>/dev/null | sort -V | tail -n1 || true)
        [[ -n $KDIR ]] || die "no PREEMPT_RT kernel package resolvable and none cached in $CACHE/kernels"
        KDIR=$(dirname "$KDIR")
        warn "USING CACHED KERNEL $KDIR"
    fi

    if [[ ! -f $KDIR/.complete ]]; then
        T_DL=$(date +%s.%N)
        deb=""
        for f in "$CACHE/debs/${KPKG}"_*.deb; do
            [[ -f $f ]] || continue
            if [[ $(dpkg-deb -f "$f" Version) == "$KVER_PKG" ]]; then deb=$f; break; fi
        done
        if [[ -z $deb ]]; then
            log "downloading $KPKG=$KVER_PKG into $CACHE/debs"
            tmpdl=$(mktemp -d "$CACHE/debs/.dl.XXXXXX")
            ( cd "$tmpdl" && apt-get download -q -o APT::Sandbox::User=root "$KPKG=$KVER_PKG" >&2 ) \
                || { rm -rf "$tmpdl"; die "apt-get download $KPKG=$KVER_PKG failed"; }
            deb=$(ls -1 "$tmpdl"/*.deb)
            mv "$deb" "$CACHE/debs/"
            deb=$CACHE/debs/$(basename "$deb")
            rmdir "$tmpdl"
        else
            log "using cached $(basename "$deb")"
        fi
        log "extracting $(basename "$deb")"
        rm -rf "$KDIR" "$KDIR.tmp"
        mkdir -p "$KDIR.tmp"
        dpkg-deb -x "$deb" "$KDIR.tmp/root" || die "dpkg-deb -x $deb failed"
        mv "$KDIR.tmp" "$KDIR"
        touch "$KDIR/.complete"
        log "kernel ready in $(since "$T_DL") s"
    fi
    KROOT=$KDIR/root
    kmods=( "$KROOT"/lib/modules/* )
    [[ ${#kmods[@]} -eq 1 && -d ${kmods[0]} ]] || die "expected exactly one lib/modules/<version> in $KROOT"
    KVER=$(basename "${kmods[0]}")
    MODDIR=$KROOT/lib/modules/$KVER
    VMLINUZ=$KROOT/boot/vmlinuz-$KVER
    [[ -f $VMLINUZ ]] || die "no kernel image $VMLINUZ"
    flock -u 9
    log "kernel: $KVER (package ${KPKG:-?} ${KVER_PKG:-?})"
}

# ko_cat <file>: a module's contents, decompressed
ko_cat() {
    case $1 in
        *.ko.xz)  xz -dc "$1" ;;
        *.ko.zst) zstd -qdc "$1" ;;
        *.ko.gz)  gzip -dc "$1" ;;
        *)        cat "$1" ;;
    esac
}

# vm_modules_resolve MODULE...: ORDER = the modules' paths (relative to $MODDIR), dependencies
# first (from each module's depends=); built-in modules are skipped, a missing one is fatal.
vm_modules_resolve() {
    declare -gA KO=() SEEN=()
    ORDER=()
    local f n m
    while IFS= read -r f; do
        n=${f##*/}; n=${n%.xz}; n=${n%.zst}; n=${n%.gz}; n=${n%.ko}
        KO[${n//-/_}]=$f
    done < <(cd "$MODDIR" && find kernel updates extra -name '*.ko*' 2>/dev/null)
    for m in "$@"; do vm_module_add "$m"; done
}
vm_module_add() {
    local n=${1//-/_} rel dep deps
    [[ -n ${SEEN[$n]:-} ]] && return 0
    SEEN[$n]=1
    rel=${KO[$n]:-}
    if [[ -z $rel ]]; then
        if grep -Eq "/${n//_/[-_]}\.ko(\.[a-z]+)?\$" "$MODDIR/modules.builtin" 2>/dev/null; then
            log "module $1 is built into $KVER"; return 0
        fi
        die "kernel module $1 not found in $MODDIR"
    fi
    deps=$(ko_cat "$MODDIR/$rel" | tr '\0' '\n' | sed -n 's/^depends=//p' | head -n1)
    for dep in ${deps//,/ }; do vm_module_add "$dep"; done
    ORDER+=("$rel")
}
