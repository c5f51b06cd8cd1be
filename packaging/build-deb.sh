#!/usr/bin/env bash
# Build the hiprehab Debian package from the workspace's release binaries with dpkg-deb
# (why not cargo-deb: packaging/README.md).
#
#   packaging/build-deb.sh [OUT_DIR]        default OUT_DIR: out/deb
#
#   HIPREHAB_BIN_DIR   release binaries (default target/release; run
#                      `cargo build --workspace --release --locked --bins` first)
#
# Prints the path of the .deb on stdout. Fails if a binary is missing, a unit's
# Documentation= names a file the package does not install, or a unit references a program
# outside the package.
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
TOP=$(cd "$HERE/.." && pwd)
BIN_DIR=${HIPREHAB_BIN_DIR:-$TOP/target/release}
OUT=${1:-$TOP/out/deb}
# the binaries, one list (systemd/verify.sh has the same names: the programs the units may run)
BINARIES="hiprehabd hiprehab-motor-io hiprehab-emulator hiprehab-logger hiprehab-planner hiprehab-bridge hiprehab"
die() { echo "build-deb: FAIL: $*" >&2; exit 1; }
for t in dpkg-deb dpkg-shlibdeps strip gzip; do
    command -v "$t" >/dev/null || die "$t not found (apt-get install dpkg-dev binutils)"
done

VERSION=$(awk '/^\[workspace.package\]/ { s = 1; next } /^\[/ { s = 0 }
               s && $1 == "version" { gsub(/"/, "", $3); print $3; exit }' "$TOP/Cargo.toml")
[[ -n $VERSION ]] || die "no [workspace.package] version in Cargo.toml"
ARCH=$(dpkg --print-architecture)

T=$(mktemp -d "${TMPDIR:-/tmp}/hiprehab-deb.XXXXXX")
trap 'rm -rf "$T"' EXIT
P=$T/pkg
DOC=$P/usr/share/doc/hiprehab
install -d "$P/DEBIAN" "$P/usr/bin" "$P/usr/lib/systemd/system" "$P/usr/lib/systemd/network" \
    "$P/usr/lib/sysusers.d" "$P/usr/lib/tmpfiles.d" "$P/usr/share/hiprehab/bench" \
    "$P/etc/hiprehab/sessions" "$DOC/systemd" "$DOC/docs" "$DOC/examples/sessions"

# binaries, debug info stripped (symbols kept for backtraces)
for b in $BINARIES; do
    [[ -x $BIN_DIR/$b ]] || die "$BIN_DIR/$b missing (cargo build --workspace --release --locked --bins)"
    install -m 755 "$BIN_DIR/$b" "$P/usr/bin/$b"
    strip --strip-debug "$P/usr/bin/$b"
done

# systemd: units, networkd/udev files, sysusers, tmpfiles (package paths under /usr/lib;
# local changes go to /etc as drop-ins or same-named files, systemd/README.md)
install -m 644 "$TOP"/systemd/system/* "$P/usr/lib/systemd/system/"
install -m 644 "$TOP"/systemd/network/* "$P/usr/lib/systemd/network/"
install -m 644 "$TOP"/systemd/sysusers.d/hiprehab.conf "$P/usr/lib/sysusers.d/"
install -m 644 "$TOP"/systemd/tmpfiles.d/hiprehab.conf "$P/usr/lib/tmpfiles.d/"
# bench only (emulator, vcan named can0/can1): never active unless copied/linked by hand
install -m 644 "$TOP"/systemd/bench/* "$P/usr/share/hiprehab/bench/"

# the configuration (conffile) and the example sessions
install -m 644 "$TOP/config/hiprehab.toml" "$P/etc/hiprehab/hiprehab.toml"
install -m 644 "$TOP/config/bridge.toml" "$P/etc/hiprehab/bridge.toml"
install -m 644 "$TOP"/config/sessions/*.toml "$DOC/examples/sessions/"

# docs (every unit's Documentation= points here)
install -m 644 "$TOP/README.md" "$TOP/ARCHITECTURE.md" "$TOP/BENCHMARKS.md" "$DOC/"
install -m 644 "$TOP/systemd/README.md" "$DOC/systemd/README.md"
install -m 644 "$TOP"/docs/*.md "$DOC/docs/"
install -m 644 "$TOP/packaging/README.md" "$DOC/README.packaging.md"
install -m 644 "$TOP/clients/logger/assets/DejaVuSans.LICENSE" "$DOC/"
install -m 644 "$HERE/deb/copyright" "$DOC/copyright"
printf 'hiprehab (%s) unstable; urgency=medium\n\n  * Built from the hiprehab workspace (git %s).\n\n -- %s  %s\n' \
    "$VERSION" "$(git -C "$TOP" rev-parse --short HEAD 2>/dev/null || echo unknown)" \
    "$(sed -n 's/^Maintainer: //p' "$HERE/deb/control.in")" \
    "$(date -R -d "@$(git -C "$TOP" log -1 --format=%ct 2>/dev/null || date +%s)")" \
    | gzip -9n > "$DOC/changelog.Debian.gz"

# every Documentation=file: of every unit is a file of this package
for u in "$P"/usr/lib/systemd/system/* "$P"/usr/share/hiprehab/bench/*.service; do
    while read -r url; do
        for d in $url; do
            [[ $d == file:* ]] || die "$(basename "$u"): Documentation=$d is not a file: URL"
            [[ -f $P${d#file:} ]] || die "$(basename "$u"): Documentation=$d is not installed by the package"
        done
    done < <(sed -n 's/^Documentation=//p' "$u")
    # every program a unit runs is one of ours
    while read -r exe; do
        [[ -x $P$exe ]] || die "$(basename "$u"): runs $exe, which the package does not install"
    done < <(sed -n 's/^Exec[A-Za-z]*=[-@:+!]*\([^ ]*\).*/\1/p' "$u" | grep -v '^$')
done

# maintainer scripts, conffiles
install -m 755 "$HERE"/deb/postinst "$HERE"/deb/prerm "$HERE"/deb/postrm "$P/DEBIAN/"
( cd "$P" && find etc -type f | sed 's#^#/#' | sort ) > "$P/DEBIAN/conffiles"

# shared-library dependencies, as dpkg-shlibdeps computes them
mkdir -p "$T/src/debian"
printf 'Source: hiprehab\n\nPackage: hiprehab\nArchitecture: any\n' > "$T/src/debian/control"
SHLIBS=$(cd "$T/src" && dpkg-shlibdeps -O $(printf -- "-e$P/usr/bin/%s " $BINARIES) 2>"$T/shlibdeps.err" \
         | sed -n 's/^shlibs:Depends=//p') || { cat "$T/shlibdeps.err" >&2; die "dpkg-shlibdeps failed"; }
[[ -n $SHLIBS ]] || die "dpkg-shlibdeps found no dependencies"

SIZE_KB=$(du -sk --exclude=DEBIAN "$P" | cut -f1)
sed -e "s/@VERSION@/$VERSION/" -e "s/@ARCH@/$ARCH/" -e "s/@SHLIBS@/$SHLIBS/" -e "s/@SIZE_KB@/$SIZE_KB/" \
    "$HERE/deb/control.in" > "$P/DEBIAN/control"

mkdir -p "$OUT"
DEB=$(realpath "$OUT")/hiprehab_${VERSION}_${ARCH}.deb
rm -f "$DEB"
dpkg-deb --root-owner-group -Zgzip -z6 --build "$P" "$DEB" >&2
echo "build-deb: $(du -h "$DEB" | cut -f1) $DEB ($(dpkg-deb -c "$DEB" | wc -l) entries)" >&2
echo "$DEB"
