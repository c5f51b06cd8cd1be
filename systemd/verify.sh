#!/usr/bin/env bash
# Verify the hiprehab systemd files with the host's systemd tools, in a
# throw-away root (nothing on the host is changed):
#   1. systemd-analyze verify of every unit (template via an instance), with
#      stub executables at the paths the package installs; ANY output fails
#   2. systemctl --root enable hiprehab.target alone (README's step) enables every service
#      (the target's Also=, each [Install]) and the target Wants= them (start = the stack)
#   3. systemd-analyze security --offline: exposure <= HIPREHAB_VERIFY_MAX_EXPOSURE
#   2b. every service is in the closed domain (/run/hiprehab 2770, shm/ bound on /dev/shm)
#   2c. motor-io's unit allows its E-stop socket (service user and group, AF_UNIX)
#   2d. the logger is ordered after time-sync.target, the daemon and motor-io are not
#   4. systemd-sysusers + systemd-tmpfiles --create into the temp root (2770 for /run/hiprehab{,/shm})
#   5. every key of the .network/.netdev/.link files is one this systemd knows
#      (the key tables of systemd-networkd and udevadm; udev's binary is taken
#      from its .deb via apt-get download if udev is not installed)
# Usage: systemd/verify.sh        (run as root for steps 4's chown)
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
MAX_EXPOSURE=${HIPREHAB_VERIFY_MAX_EXPOSURE:-3.0}
CACHE=${HIPREHAB_VERIFY_CACHE:-/var/cache/hiprehab-verify}
# what the package installs to /usr/bin (units may reference only these)
BINARIES="hiprehabd hiprehab-motor-io hiprehab-emulator hiprehab-logger hiprehab-planner hiprehab-bridge hiprehab"

fails=0
ok()   { printf 'verify: ok   %s\n' "$*"; }
bad()  { printf 'verify: FAIL %s\n' "$*" >&2; fails=$((fails + 1)); }
die()  { printf 'verify: FAIL %s\n' "$*" >&2; exit 1; }
trap 'printf "verify: FAIL unexpected error at line %s: %s\n" "$LINENO" "$BASH_COMMAND" >&2' ERR

for t in systemd-analyze systemctl systemd-sysusers systemd-tmpfiles; do
    command -v "$t" >/dev/null || die "$t not found (install systemd)"
done
SYSTEMD_VERSION=$(systemctl --version | awk 'NR == 1 { print $2 }')
echo "verify: systemd $SYSTEMD_VERSION"

T=$(mktemp -d "${TMPDIR:-/tmp}/hiprehab-verify.XXXXXX")
trap 'rm -rf "$T"' EXIT
ROOT=$T/root
mkdir -p "$ROOT"/{etc/systemd/system,etc/systemd/network,usr/bin,usr/lib/systemd,usr/lib/sysusers.d,usr/lib/tmpfiles.d}

# the host's own units (targets, device deps) so --root can resolve them
SYS_UNITS=/usr/lib/systemd/system
[[ -d $SYS_UNITS ]] || SYS_UNITS=/lib/systemd/system
cp -a "$SYS_UNITS" "$ROOT/usr/lib/systemd/system"
ln -s usr/lib "$ROOT/lib"
for b in $BINARIES; do
    printf '#!/bin/sh\nexit 0\n' > "$ROOT/usr/bin/$b"
    chmod 755 "$ROOT/usr/bin/$b"
done

units=()
domain_units=()   # the iceoryx2 users: every unit of system/ (the bench emulator has none)
for f in "$HERE"/system/* "$HERE"/bench/*.service; do
    cp "$f" "$ROOT/etc/systemd/system/"
    u=$(basename "$f")
    [[ $u == *@.service ]] && u=${u%@.service}@verify.service
    units+=("$u")
    [[ $f == "$HERE"/system/* ]] && domain_units+=("$u")
done
cp "$HERE"/network/* "$ROOT/etc/systemd/network/"
cp "$HERE"/sysusers.d/*.conf "$ROOT/usr/lib/sysusers.d/"
cp "$HERE"/tmpfiles.d/*.conf "$ROOT/usr/lib/tmpfiles.d/"

# ---- 1. systemd-analyze verify ------------------------------------------------
for u in "${units[@]}"; do
    rc=0; out=$(systemd-analyze verify --man=no --root="$ROOT" "$u" 2>&1) || rc=$?
    if (( rc != 0 )) || [[ -n $out ]]; then
        bad "systemd-analyze verify $u (rc=$rc):"
        printf '    %s\n' "${out//$'\n'/$'\n'    }" >&2
    else
        ok "systemd-analyze verify $u"
    fi
done

# ---- 2. [Install] sections: README's "systemctl enable hiprehab.target" is enough ----------
rc=0
out=$(systemctl --root="$ROOT" enable hiprehab.target 2>&1) || rc=$?
W=$ROOT/etc/systemd/system
if (( rc != 0 )); then
    bad "systemctl --root enable hiprehab.target (rc=$rc): $out"
elif [[ ! -L $W/multi-user.target.wants/hiprehab.target ||
        ! -L $W/hiprehab.target.wants/hiprehabd.service ||
        ! -L $W/hiprehab.target.wants/hiprehab-motor-io.service ||
        ! -L $W/hiprehab.target.wants/hiprehab-logger.service ||
        ! -L $W/sys-subsystem-net-devices-can0.device.wants/hiprehab-motor-io.service ||
        ! -L $W/sys-subsystem-net-devices-can1.device.wants/hiprehab-motor-io.service ]]; then
    bad "systemctl enable hiprehab.target did not create the expected .wants links: $out"
else
    ok "systemctl enable hiprehab.target enables the target and every service"
fi
for s in hiprehabd.service hiprehab-motor-io.service hiprehab-logger.service; do
    grep -Eq "^Wants=.*\b$s\b" "$W/hiprehab.target" || bad "hiprehab.target does not Wants=$s (starting the target would not start it)"
done
[[ -L $W/hiprehab.target.wants/hiprehab-emulator.service ]] && bad "enabling the target enabled the bench emulator"

# ---- 2b. closed domain: every service's /dev/shm is /run/hiprehab/shm, mode 2770 ----------
for u in "${domain_units[@]}"; do
    [[ $u == *.service ]] || continue
    f=$ROOT/etc/systemd/system/${u/@verify/@}
    if grep -qx 'BindPaths=/run/hiprehab/shm:/dev/shm' "$f" && grep -qx 'RuntimeDirectoryMode=2770' "$f" \
       && grep -qx 'RuntimeDirectory=hiprehab hiprehab/shm' "$f" && grep -qx 'Environment=HIPREHAB_IOX2_ROOT=/run/hiprehab' "$f"; then
        ok "$u: closed domain (/run/hiprehab 2770, shm/ bound on /dev/shm)"
    else
        bad "$u: not in the closed domain (needs RuntimeDirectory=hiprehab hiprehab/shm, RuntimeDirectoryMode=2770, BindPaths=/run/hiprehab/shm:/dev/shm, Environment=HIPREHAB_IOX2_ROOT=/run/hiprehab)"
    fi
done

# ---- 2c. motor-io's E-stop socket (docs/PROTOCOL.md §8) ------------------------------------
# /run/hiprehab/hiprehab_estop.sock, created by motor-io (group from the set-group-ID 2770 root,
# mode 0660): the unit must be the service user and group and allow AF_UNIX sockets.
f=$ROOT/etc/systemd/system/hiprehab-motor-io.service
if grep -qx 'User=hiprehab' "$f" && grep -qx 'Group=hiprehab' "$f" \
   && grep -Eq '^RestrictAddressFamilies=.*\bAF_UNIX\b' "$f"; then
    ok "hiprehab-motor-io.service: E-stop socket possible (hiprehab:hiprehab, AF_UNIX)"
else
    bad "hiprehab-motor-io.service: its E-stop socket needs User=hiprehab, Group=hiprehab and AF_UNIX in RestrictAddressFamilies="
fi

# ---- 2d. time: the logger (names recordings by the wall clock) after time-sync.target; the
# real-time services never wait for the clock (a robot without network must still run) -------
f=$ROOT/etc/systemd/system/hiprehab-logger.service
if grep -qx 'After=time-sync.target' "$f" && grep -qx 'Wants=time-sync.target' "$f"; then
    ok "hiprehab-logger.service: after time-sync.target"
else
    bad "hiprehab-logger.service: needs After= and Wants=time-sync.target (docs/RECORDINGS.md, Time)"
fi
for u in hiprehabd.service hiprehab-motor-io.service; do
    grep -Eq '^(After|Wants|Requires)=.*\btime-(sync|set)\.target\b' "$ROOT/etc/systemd/system/$u" \
        && bad "$u waits for the clock: the control stack must start without time synchronisation"
done

# ---- 3. sandbox exposure --------------------------------------------------
for u in "${units[@]}"; do
    [[ $u == *.service ]] || continue
    # --threshold takes 0..100, i.e. ten times the printed exposure level
    rc=0
    out=$(systemd-analyze security --offline=true --root="$ROOT" \
          --threshold="$(awk -v x="$MAX_EXPOSURE" 'BEGIN { printf "%d", x * 10 }')" --no-pager "$u" 2>&1) || rc=$?
    score=$(grep -o 'Overall exposure level for [^:]*: [0-9.]*' <<<"$out" | awk '{ print $NF }' || true)
    if (( rc != 0 )) || [[ -z $score ]]; then
        bad "systemd-analyze security $u: exposure ${score:-?} > $MAX_EXPOSURE (rc=$rc)"
        grep -v '^  ✓' <<<"$out" | head -n 40 >&2 || true
    else
        ok "systemd-analyze security $u: exposure $score (<= $MAX_EXPOSURE)"
    fi
done

# ---- 4. sysusers + tmpfiles into the temp root --------------------------------
rc=0; out=$(systemd-sysusers --root="$ROOT" 2>&1) || rc=$?
if (( rc != 0 )) || grep -qiE 'warn|fail|ignor|invalid|unknown' <<<"$out" \
   || ! grep -q '^hiprehab:' "$ROOT/etc/passwd" 2>/dev/null; then
    bad "systemd-sysusers (rc=$rc): $out"
else
    ok "systemd-sysusers: $(grep '^hiprehab:' "$ROOT/etc/passwd")"
fi
rc=0; out=$(systemd-tmpfiles --root="$ROOT" --create 2>&1) || rc=$?
if (( rc != 0 )) || [[ -n $out ]]; then
    bad "systemd-tmpfiles --create (rc=$rc): $out"
else
    uid=$(awk -F: '$1 == "hiprehab" { print $3 }' "$ROOT/etc/passwd")
    for d in /run/hiprehab /run/hiprehab/shm /var/lib/hiprehab /var/lib/hiprehab/recordings /var/log/hiprehab; do
        if [[ ! -d $ROOT$d ]]; then bad "tmpfiles did not create $d"
        elif [[ $(id -u) == 0 && $(stat -c %u "$ROOT$d") != "$uid" ]]; then bad "$d not owned by hiprehab"
        fi
    done
    # the closed domain (docs/SAFETY.md): nothing for others in /run/hiprehab
    for d in /run/hiprehab /run/hiprehab/shm; do
        [[ -d $ROOT$d && $(stat -c %a "$ROOT$d") == 2770 ]] || bad "$d is not mode 2770 (closed domain)"
    done
    ok "systemd-tmpfiles --create"
fi

# ---- 5. keys of .network / .netdev / .link ------------------------------------
# binary_of <path> <debian package>: the path if installed, else extracted from
# the package's .deb (same version as the installed systemd where possible)
binary_of() {
    local path=$1 pkg=$2 alt d deb ver
    for alt in "$path" "/usr$path" "${path#/usr}"; do
        [[ -x $alt ]] && { printf '%s' "$alt"; return 0; }
    done
    d=$CACHE/$pkg
    if [[ ! -d $d/root ]]; then
        mkdir -p "$d"
        ver=$(dpkg-query -W -f='${Version}' systemd 2>/dev/null || true)
        echo "verify: $path not installed; fetching $pkg${ver:+=$ver} with apt-get download" >&2
        ( cd "$d" && { apt-get download -q -o APT::Sandbox::User=root "$pkg${ver:+=$ver}" \
                      || apt-get download -q -o APT::Sandbox::User=root "$pkg"; } ) >&2 \
            || return 1
        deb=$(ls -1 "$d"/*.deb | head -n1)
        dpkg-deb -x "$deb" "$d/root.tmp" && mv "$d/root.tmp" "$d/root"
    fi
    for alt in "$d/root$path" "$d/root/usr$path" "$d/root${path#/usr}"; do
        [[ -f $alt ]] && { printf '%s' "$alt"; return 0; }
    done
    return 1
}
known_keys() { grep -aoE '(^|[^A-Za-z0-9])[A-Z][A-Za-z0-9]*\.[A-Z][A-Za-z0-9-]*' "$1" | sed 's/^[^A-Z]//' | sort -u; }
check_keys() {   # check_keys <file> <keys-file>
    local f=$1 keys=$2 sect="" line key n=0 badkeys=0
    while IFS= read -r line || [[ -n $line ]]; do
        line=${line%%#*}; line=${line//[[:space:]]/}
        [[ -z $line || $line == \;* ]] && continue
        if [[ $line =~ ^\[([A-Za-z0-9-]+)\]$ ]]; then sect=${BASH_REMATCH[1]}; continue; fi
        key=${line%%=*}
        n=$((n + 1))
        if ! grep -qxF "$sect.$key" "$keys"; then
            bad "$(basename "$f"): [$sect] $key= is not a key systemd $SYSTEMD_VERSION knows"
            badkeys=$((badkeys + 1))
        fi
    done < "$f"
    (( badkeys == 0 )) && ok "$(basename "$f"): $n keys known to systemd $SYSTEMD_VERSION"
    return 0
}
if networkd=$(binary_of /usr/lib/systemd/systemd-networkd systemd-networkd); then
    known_keys "$networkd" > "$T/networkd.keys"
    for f in "$HERE"/network/*.network "$HERE"/network/*.netdev "$HERE"/bench/*.netdev; do
        [[ -f $f ]] && check_keys "$f" "$T/networkd.keys"
    done
    grep -aqx 'vcan' <(tr '\0' '\n' < "$networkd") || bad "systemd-networkd has no netdev kind 'vcan'"
else
    bad "no systemd-networkd binary to check the .network/.netdev keys against"
fi
if udevadm=$(binary_of /usr/bin/udevadm udev); then
    known_keys "$udevadm" > "$T/udev.keys"
    for f in "$HERE"/network/*.link; do
        [[ -f $f ]] && check_keys "$f" "$T/udev.keys"
    done
else
    bad "no udevadm binary to check the .link keys against"
fi

if (( fails )); then
    echo "verify: $fails check(s) FAILED" >&2
    exit 1
fi
echo "verify: all checks passed"
