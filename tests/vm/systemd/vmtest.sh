#!/bin/bash
# Guest driver of the systemd VM test (tests/vm/run-systemd-test.sh), run by
# hiprehab-vmtest.service once the Debian system is up (systemd PID 1). Phase 1: install the
# .deb, configure as README says, check issue 12's list in order, reboot. Phase 2 (after the
# reboot): the stack is back Disabled, the sandbox exposure. Every check prints
# "VMTEST: ok NAME: detail" (or FAIL, then diagnostics and poweroff) and appends to checks.txt.
# TCG is 10-50x slower than hardware: every wait is generous, no time is asserted except the
# units' own TimeoutStopSec.
set -uo pipefail
D=/var/lib/hiprehab-vmtest
V=/usr/local/lib/hiprehab-vmtest
export HIPREHAB_IOX2_ROOT=/run/hiprehab
cd "$D"
PHASE=$(cat "$D/phase" 2>/dev/null || echo 1)
UNITS="hiprehab.target hiprehabd.service hiprehab-motor-io.service hiprehab-logger.service hiprehab-emulator.service"
SERVICES="hiprehabd hiprehab-motor-io hiprehab-logger hiprehab-emulator"

say()  { echo "VMTEST: $*"; }
diag() {
    journalctl -b --no-pager -o short-monotonic > "$D/journal-$PHASE.txt" 2>&1
    systemctl status --no-pager -l 'hiprehab*' > "$D/systemctl-status-$PHASE.txt" 2>&1
    hiprehab status > "$D/hiprehab-status-$PHASE.txt" 2>&1
    for s in $SERVICES; do journalctl -b -u "$s" --no-pager | tail -n 30 | sed "s/^/[$s] /"; done
}
finish() { diag > /dev/null 2>&1; sync; say "phase $PHASE done, $1"; systemctl "$1" --no-block; exit 0; }
ok()   { echo "ok $1 ${*:2} $TCG_NOTES" >> "$D/checks.txt"; say "ok $1: ${*:2} $TCG_NOTES"; TCG_NOTES=""; LAST_OK=$(date '+%Y-%m-%d %H:%M:%S'); }
fail() { echo "FAIL $1 ${*:2} $TCG_NOTES" >> "$D/checks.txt"; say "FAIL $1: ${*:2} $TCG_NOTES"; diag; finish poweroff; }
# wait_until SECONDS COMMAND...: poll once a second for at most SECONDS of wall time
wait_until() { local end=$((SECONDS + $1)); shift; until "$@"; do (( SECONDS < end )) || return 1; sleep 1; done; }
st()     { hiprehab status --json 2>/dev/null; }
state()  { st | jq -r .state 2>/dev/null; }
faults() { st | jq -c .faults 2>/dev/null; }
fb()     { st | jq -r .counters.feedback_received 2>/dev/null; }
mainpid() { systemctl show -p MainPID --value "$1"; }
all_active() { local u; for u in $UNITS; do systemctl is-active --quiet "$u" || return 1; done; }
state_is() { [[ $(state) == "$1" ]]; }
feedback_flows() { local a b; a=$(fb); sleep 1; b=$(fb); [[ $a =~ ^[0-9]+$ && $b =~ ^[0-9]+$ ]] && (( b > a && b > 100 )); }
as()     { local u=$1; shift; runuser -u "$u" -- env HIPREHAB_IOX2_ROOT=/run/hiprehab "$@"; }
# thread_with PID POLICY PRIO: the first thread of PID with that policy and priority
thread_with() {
    local t out
    for t in /proc/"$1"/task/*; do
        out=$(chrt -p "${t##*/}" 2>/dev/null) || continue
        if grep -q "policy: $2" <<<"$out" && grep -q "priority: $3\$" <<<"$out"; then echo "${t##*/}"; return 0; fi
    done
    return 1
}
# timing_fault_only JOURNAL_SINCE: the latched faults are all link-timing ones that TCG's stalls
# cause (FeedbackStale, MotorIoDead, DeadlineMiss, MotorFault with the drives reporting only
# CommTimeout/CommandTimeout in the daemon's journal since JOURNAL_SINCE); prints why not
timing_fault_only() {
    local f other
    f=$(faults)
    jq -e 'length > 0 and all(.[]; IN("FeedbackStale", "MotorIoDead", "DeadlineMiss", "MotorFault"))' <<<"$f" > /dev/null \
        || { echo "a non-timing fault: $f"; return 1; }
    other=$(journalctl -u hiprehabd --since "$1" --no-pager | grep -o 'drives report: [A-Za-z|]*' | grep -Ev '^drives report: ((CommTimeout|CommandTimeout)[|]?)+$' | head -n 1)
    [[ -z $other ]] || { echo "a drive fault other than the link time-outs: $other"; return 1; }
}
# operator_reset NAME: alice's reset until the daemon is Disabled (fails check NAME after 10 tries)
operator_reset() {
    local i=0
    until as alice hiprehab reset > "$D/reset-$1.txt" 2>&1 && wait_until 5 state_is disabled; do
        i=$((i + 1)); (( i < 10 )) || fail "$1" "reset refused 10 times: $(cat "$D/reset-$1.txt")"; sleep 1
    done
}
# clear_timing_fault CHECK: a fault latched while Disabled since the last passed check (TCG: a
# stall of the whole guest trips a link watchdog) is checked to be a link-timing one and reset by
# the operator; noted in TCG_NOTES, which the next ok line carries
clear_timing_fault() {
    [[ $(state) == fault ]] || return 0
    local f why
    f=$(faults)
    why=$(timing_fault_only "$LAST_OK") || fail "$1" "fault while disabled: $why"
    operator_reset "$1"
    TCG_NOTES+="[TCG: $f latched while disabled, a link-timing fault, reset by the operator] "
}
# run_session CHECK SESSION: operator enable, hiprehab-planner@SESSION to its end (exit 0), still
# Enabled. A session that latches a link-timing fault under TCG (checked, the planner then exits
# non-zero) is reset and run again, at most MAX_TRIES times in all; so is an enable that faults
# before the daemon reports Enabled. Any other outcome fails CHECK.
MAX_TRIES=5
run_session() {
    local check=$1 unit=hiprehab-planner@$2.service tries=0 since r x s why
    while :; do
        tries=$((tries + 1)); since=$(date '+%Y-%m-%d %H:%M:%S')
        clear_timing_fault "$check"
        as alice hiprehab enable > "$D/enable-$check.txt" 2>&1 || fail "$check" "enable refused: $(cat "$D/enable-$check.txt")"
        if ! wait_until 30 state_is enabled; then
            # a stall between enable and the first Enabled status can latch a link-timing fault
            # too: the same checked retry as a session that faults
            [[ $(state) == fault ]] || fail "$check" "not enabled: $(state)"
            why=$(timing_fault_only "$since") || fail "$check" "not enabled, faulted: $why"
            (( tries < MAX_TRIES )) || fail "$check" "$MAX_TRIES tries in a row latched a link-timing fault: $(faults)"
            TCG_NOTES+="[TCG: enable try $tries latched $(faults), a link-timing fault, reset by the operator] "
            operator_reset "$check"
            continue
        fi
        systemctl reset-failed "$unit" 2>/dev/null
        systemctl start "$unit" || fail "$check" "planner unit $unit did not start"
        wait_until 180 bash -c "! systemctl is-active --quiet $unit" || fail "$check" "session $2 did not end in 180 s"
        r=$(systemctl show -p Result --value "$unit"); x=$(systemctl show -p ExecMainStatus --value "$unit")
        journalctl -u "$unit" --since "$since" --no-pager > "$D/planner-$check-$tries.txt"
        s=$(state)
        [[ $r == success && $x == 0 && $s == enabled ]] && return 0
        [[ $s == fault ]] || fail "$check" "session $2: Result=$r status=$x, state $s: $(tail -n 5 "$D/planner-$check-$tries.txt")"
        why=$(timing_fault_only "$since") || fail "$check" "session $2 faulted: $why"
        (( tries < MAX_TRIES )) || fail "$check" "$MAX_TRIES tries in a row latched a link-timing fault: $(faults)"
        TCG_NOTES+="[TCG: session try $tries latched $(faults), a link-timing fault, reset by the operator] "
        operator_reset "$check"
    done
}
exposure() { systemd-analyze security --no-pager "$1" 2>/dev/null | sed -n 's/.*Overall exposure level for [^:]*: \([0-9.]*\).*/\1/p'; }

BOOT_SINCE=$(uptime -s)   # this boot's start, for journalctl --since
LAST_OK=$BOOT_SINCE       # when the last check passed (ok)
TCG_NOTES=""
say "phase $PHASE starts; kernel $(uname -r) $(uname -v | grep -o PREEMPT_RT), realtime=$(cat /sys/kernel/realtime 2>/dev/null), PID 1 $(cat /proc/1/comm)"
[[ $(cat /proc/1/comm) == systemd ]] || fail pid1 "PID 1 is $(cat /proc/1/comm), not systemd"
[[ $(cat /sys/kernel/realtime 2>/dev/null) == 1 ]] || fail pid1 "not a PREEMPT_RT kernel"
systemd-analyze time > "$D/boot-time-$PHASE.txt" 2>&1 || true

if [[ $PHASE == 1 ]]; then
    # ---- the package: installs, creates the user and directories, enables and starts nothing
    dpkg -i /root/hiprehab.deb > "$D/dpkg-install.txt" 2>&1 || { cat "$D/dpkg-install.txt"; fail deb-installed-nothing-started "dpkg -i failed"; }
    getent passwd hiprehab > /dev/null && getent group hiprehab > /dev/null || fail deb-installed-nothing-started "no user/group hiprehab"
    [[ $(stat -c %a:%U:%G /run/hiprehab) == 2770:hiprehab:hiprehab ]] || fail deb-installed-nothing-started "/run/hiprehab is $(stat -c %a:%U:%G /run/hiprehab)"
    [[ -d /var/lib/hiprehab/recordings && -d /var/log/hiprehab ]] || fail deb-installed-nothing-started "state/log directories missing"
    dpkg-query -W -f='${Conffiles}' hiprehab | grep -q ' /etc/hiprehab/hiprehab.toml ' || fail deb-installed-nothing-started "/etc/hiprehab/hiprehab.toml is not a conffile"
    for u in $UNITS hiprehab-planner@x.service; do
        [[ $u == hiprehab-emulator.service ]] && continue
        e=$(systemctl is-enabled "$u" 2>&1); a=$(systemctl is-active "$u" 2>&1)
        [[ $e != enabled && $a != active ]] || fail deb-installed-nothing-started "$u is $e/$a after install"
        for doc in $(systemctl show -p Documentation --value "$u"); do
            [[ -f ${doc#file:} ]] || fail deb-installed-nothing-started "$u: Documentation=$doc not installed"
        done
    done
    ok deb-installed-nothing-started "user $(id hiprehab), /run/hiprehab 2770, conffile, every unit disabled and inactive, every Documentation= installed"

    # ---- README's install section: edit the config, (bench: vcan can0/can1 + emulator), enable
    install -m 644 "$V/hiprehab.toml" /etc/hiprehab/hiprehab.toml
    install -m 644 "$V/vmtest-short.toml" "$V/vmtest-long.toml" /etc/hiprehab/sessions/
    cp /usr/share/hiprehab/bench/80-can0-vcan.netdev /usr/share/hiprehab/bench/80-can1-vcan.netdev /etc/systemd/network/
    systemctl link /usr/share/hiprehab/bench/hiprehab-emulator.service > /dev/null
    # the test's widening (TCG), as drop-ins: motor-io's watchdog 1 s (20 ms on the robot),
    # the planner at the VM config's 250 Hz
    mkdir -p /etc/systemd/system/hiprehab-motor-io.service.d /etc/systemd/system/hiprehab-planner@.service.d
    printf '[Service]\nExecStart=\nExecStart=%s --command-timeout-ms 1000\n' \
        "$(sed -n 's/^ExecStart=//p' /usr/lib/systemd/system/hiprehab-motor-io.service)" \
        > /etc/systemd/system/hiprehab-motor-io.service.d/vmtest.conf
    printf '[Service]\nExecStart=\nExecStart=%s --rate-hz 250\n' \
        "$(sed -n 's/^ExecStart=//p' /usr/lib/systemd/system/hiprehab-planner@.service)" \
        > /etc/systemd/system/hiprehab-planner@.service.d/vmtest.conf
    systemctl daemon-reload
    systemctl enable --now systemd-networkd > "$D/enable.txt" 2>&1 || fail configured-as-readme "enable systemd-networkd"
    wait_until 60 test -e /sys/class/net/can0 -a -e /sys/class/net/can1 || fail configured-as-readme "networkd created no can0/can1 from the bench .netdev"
    systemctl enable hiprehab-emulator.service >> "$D/enable.txt" 2>&1 || fail configured-as-readme "enable the emulator"
    systemctl enable --now hiprehab.target >> "$D/enable.txt" 2>&1 || fail configured-as-readme "systemctl enable --now hiprehab.target: $(cat "$D/enable.txt")"
    for u in $UNITS; do [[ $(systemctl is-enabled "$u") == enabled ]] || fail configured-as-readme "$u not enabled by enabling the target"; done
    ok configured-as-readme "config edited, networkd + emulator (bench) enabled, 'systemctl enable --now hiprehab.target' enabled $UNITS"

    # ---- networkd: can0/can1 created (vcan), raised by 80-can.network, queue from 80-can.link
    for i in can0 can1; do
        ip -d link show "$i" > "$D/ip-$i.txt"
        grep -q 'vcan' "$D/ip-$i.txt" || fail network-can-links "$i is not a vcan: $(cat "$D/ip-$i.txt")"
        wait_until 60 bash -c "ip link show $i | grep -q '[<,]UP[,>]'" || fail network-can-links "$i not up: $(ip link show "$i")"
        [[ $(cat /sys/class/net/$i/tx_queue_len) == 64 ]] || fail network-can-links "$i tx_queue_len $(cat /sys/class/net/$i/tx_queue_len), not 64 (80-can.link)"
    done
    networkctl list --no-pager > "$D/networkctl.txt" 2>&1
    networkctl status can0 --no-pager >> "$D/networkctl.txt" 2>&1
    grep -q '80-can.network' "$D/networkctl.txt" || fail network-can-links "can0 not managed by 80-can.network: $(cat "$D/networkctl.txt")"
    ok network-can-links "can0, can1: vcan, UP, qlen 64, $(grep -E '^ *[0-9]+ can0' "$D/networkctl.txt" | tr -s ' ')"

    # ---- hiprehab.target and every unit active
    wait_until 240 all_active || fail target-up "$(for u in $UNITS; do echo -n "$u=$(systemctl is-active "$u") "; done)"
    ok target-up "$(for u in $UNITS; do echo -n "$u=$(systemctl is-active "$u") "; done)"

    # ---- READY=1 (Type=notify is active only after it) and the watchdog pings
    show=$(systemctl show hiprehabd -p Type -p NotifyAccess -p WatchdogUSec -p ActiveState -p SubState | tr '\n' ' ')
    [[ $show == *Type=notify* && $show == *ActiveState=active* && $show == *SubState=running* && $show == *WatchdogUSec=1s* ]] \
        || fail sd-notify-ready "$show"
    w1=$(systemctl show -p WatchdogTimestampMonotonic --value hiprehabd); sleep 3
    w2=$(systemctl show -p WatchdogTimestampMonotonic --value hiprehabd)
    [[ $w1 =~ ^[0-9]+$ && $w2 =~ ^[0-9]+$ ]] && (( w2 > w1 )) || fail sd-notify-ready "no WATCHDOG=1 pings (timestamps $w1, $w2)"
    ok sd-notify-ready "$show; watchdog pings seen ($(( (w2 - w1) / 1000 )) ms apart in 3 s)"

    # ---- real-time settings as configured ([daemon] 80 on CPU 1, [motor_io] 70 on CPU 0, emulator 60)
    d=$(mainpid hiprehabd); m=$(mainpid hiprehab-motor-io); e=$(mainpid hiprehab-emulator)
    for p in $d $m $e; do ps -L -o pid,tid,cls,rtprio,psr,comm -p "$p"; grep -E 'VmLck|VmRSS|Cpus_allowed_list' /proc/$p/status; done > "$D/rt.txt" 2>&1
    rt=""
    for t in /proc/$d/task/*; do [[ $(cat "$t/comm") == hiprehabd-rt ]] && rt=${t##*/}; done
    [[ -n $rt ]] || fail realtime-settings "no hiprehabd-rt thread"
    chrt -p "$rt" | grep -q 'policy: SCHED_FIFO' && chrt -p "$rt" | grep -q 'priority: 80$' || fail realtime-settings "hiprehabd-rt: $(chrt -p "$rt")"
    [[ $(taskset -cp "$rt" | sed 's/.*: //') == 1 ]] || fail realtime-settings "hiprehabd-rt affinity $(taskset -cp "$rt")"
    mt=$(thread_with "$m" SCHED_FIFO 70) || fail realtime-settings "motor-io has no SCHED_FIFO 70 thread: $(cat "$D/rt.txt")"
    [[ $(taskset -cp "$mt" | sed 's/.*: //') == 0 ]] || fail realtime-settings "motor-io loop affinity $(taskset -cp "$mt")"
    et=$(thread_with "$e" SCHED_FIFO 60) || fail realtime-settings "emulator has no SCHED_FIFO 60 thread"
    for p in $d $m; do
        l=$(awk '$1 == "VmLck:" { print $2 }' /proc/$p/status)
        (( l > 0 )) || fail realtime-settings "pid $p ($(cat /proc/$p/comm)) VmLck $l kB: memory not locked"
    done
    ok realtime-settings "hiprehabd-rt FIFO 80 CPU 1, VmLck $(awk '$1 == "VmLck:" { print $2 }' /proc/$d/status) kB; motor-io loop FIFO 70 CPU 0, VmLck $(awk '$1 == "VmLck:" { print $2 }' /proc/$m/status) kB; emulator FIFO 60"

    # ---- motor-io <-> the emulator over can0 (the protocol's ids), feedback reaching the daemon
    timeout 60 candump -L -n 3000 can0 > "$D/candump.log" 2>&1 || true   # -n ends it early; TCG can starve it for seconds
    for id in 201 080 181 182 183; do grep -Eq " can0 $id#" "$D/candump.log" || fail can-to-emulator "no 0x$id frames on can0 ($(wc -l < "$D/candump.log") frames)"; done
    wait_until 60 feedback_flows || fail can-to-emulator "no feedback reaches the daemon: $(st | tr -d '\n' | cut -c1-300)"
    ok can-to-emulator "$(wc -l < "$D/candump.log") frames on can0 (commands 0x201, SYNC 0x080, TPDO1 0x181-0x183), feedback_received $(fb)"

    # ---- the closed domain: group hiprehab in, others out
    useradd -M -d /nonexistent -s /bin/bash -G hiprehab alice
    useradd -M -d /nonexistent -s /bin/bash mallory
    as alice hiprehab status > "$D/status-alice.txt" 2>&1 || fail group-access "alice (group hiprehab): $(cat "$D/status-alice.txt")"
    rc=0; as mallory hiprehab status > "$D/status-mallory.txt" 2>&1 || rc=$?
    (( rc != 0 )) && grep -q 'not in group hiprehab' "$D/status-mallory.txt" || fail group-access "mallory: rc $rc: $(cat "$D/status-mallory.txt")"
    rc=0; as mallory hiprehab-planner --config /etc/hiprehab/hiprehab.toml --rate-hz 250 --no-wait-enabled \
        --exercise "sine:axis=x,amp_deg=5,freq_hz=0.5,cycles=1" > "$D/planner-mallory.txt" 2>&1 || rc=$?
    (( rc != 0 )) || fail group-access "mallory's planner was not refused: $(cat "$D/planner-mallory.txt")"
    as mallory ls /run/hiprehab > /dev/null 2>&1 && fail group-access "mallory can list /run/hiprehab"
    as mallory sh -c 'ls /dev/shm | grep -q hiprehab' && fail group-access "hiprehab objects in the host's /dev/shm"
    ok group-access "alice: status ok; mallory refused: '$(head -c 160 "$D/status-mallory.txt" | tr '\n' ' ')'; mallory's planner exit $rc: '$(tail -n1 "$D/planner-mallory.txt" | head -c 120)'"

    # ---- starts Disabled (never Enabled by itself). Under TCG the guest's CPUs are 10-50x slow and
    # its RT throttling stalls every real-time thread for tens of ms: the drives' or the daemon's
    # link watchdogs can trip before anyone enabled, and the daemon latches that fault while
    # Disabled, as on the robot (payload-stack.sh records the same). Accepted only if every latched
    # fault is a link-timing one (FeedbackStale, MotorIoDead, DeadlineMiss, MotorFault with the
    # drives reporting only CommTimeout/CommandTimeout), the journal never shows the daemon
    # leaving Disabled for anything but Fault, and the operator's reset brings it to Disabled.
    s=$(state); startup=""
    if [[ $s == fault ]]; then
        f=$(faults)
        why=$(timing_fault_only "$BOOT_SINCE") || fail starts-disabled "state fault: $why"
        journalctl -b -u hiprehabd --no-pager > "$D/journal-startup.txt"
        grep -q 'state [a-z]* → enabled' "$D/journal-startup.txt" && fail starts-disabled "the daemon was Enabled before any operator enable"
        operator_reset starts-disabled
        startup="; TCG start-up fault $f latched while disabled ($(grep -m1 -o 'cycle [0-9]*: state disabled → fault; fault latched: .*' "$D/journal-startup.txt")), cleared by the operator's reset"
        s=$(state)
    fi
    [[ $s == disabled ]] || fail starts-disabled "state $s, faults $(faults)"
    ok starts-disabled "state $s, faults $(faults)$startup"

    # ---- operator enable -> a short planned session (the planner@ unit) -> disable
    run_session enable-motion-disable vmtest-short
    as alice hiprehab disable > "$D/disable-1.txt" 2>&1 || fail enable-motion-disable "disable failed: $(cat "$D/disable-1.txt")"
    wait_until 30 state_is disabled || fail enable-motion-disable "not disabled: $(state)"
    ok enable-motion-disable "enabled by alice, hiprehab-planner@vmtest-short exit 0, disabled; rejected setpoints $(st | jq .counters.rejected_setpoints)"
    if grep -qw 'hiprehab.vmtest=short' /proc/cmdline; then   # CI's variant (run-systemd-test.sh --short)
        systemctl stop hiprehab.target
        finish poweroff
    fi


    # ---- a full disk under the recordings never stops the daemon or a session (docs/RECORDINGS.md):
    # /var/lib/hiprehab/recordings on its own 16 MB file system (a tmpfs; max_total_gb is above
    # it), filled with fallocate, a whole session recorded into it; then space freed again.
    rec=/var/lib/hiprehab/recordings
    systemctl stop hiprehab-logger.service
    mount -t tmpfs -o size=16m,mode=0750,uid=$(id -u hiprehab),gid=$(id -g hiprehab) hiprehab-recordings "$rec" || fail disk-full "cannot mount a 16 MB tmpfs on $rec"
    systemctl start hiprehab-logger.service || fail disk-full "logger did not start on the small file system"
    wait_until 60 bash -c "ls $rec | grep -q '\.mcap\$'" || fail disk-full "no recording on the small file system: $(ls -la $rec)"
    since=$(date '+%Y-%m-%d %H:%M:%S')
    fallocate -l "$(( $(df --output=avail -B1 "$rec" | tail -n 1) ))" "$rec/filler" 2> "$D/fallocate.txt" || true
    avail=$(df --output=avail -B1 "$rec" | tail -n 1)
    (( avail < 65536 )) || fail disk-full "could not fill $rec: $avail bytes free ($(cat "$D/fallocate.txt"))"
    cyc0=$(st | jq .cycle); late0=$(st | jq .counters.deadline_misses)
    run_session disk-full vmtest-short
    wait_until 30 bash -c "journalctl -u hiprehab-logger --since '$since' --no-pager | grep -q 'WRITE FAILED'" \
        || fail disk-full "the logger reported no failed write with the disk full: $(journalctl -u hiprehab-logger --since "$since" --no-pager | tail -n 5)"
    systemctl is-active --quiet hiprehab-logger.service || fail disk-full "the logger stopped on the full disk"
    rm -f "$rec/filler"
    wait_until 60 bash -c "journalctl -u hiprehab-logger --since '$since' --no-pager | grep -q 'writing resumed'" \
        || fail disk-full "the logger did not resume writing after space was freed: $(journalctl -u hiprehab-logger --since "$since" --no-pager | tail -n 5)"
    as alice hiprehab disable > /dev/null 2>&1; wait_until 30 state_is disabled || fail disk-full "disable after the full-disk session"
    journalctl -u hiprehab-logger --since "$since" --no-pager > "$D/journal-disk-full.txt"
    cyc1=$(st | jq .cycle); late1=$(st | jq .counters.deadline_misses)
    systemctl stop hiprehab-logger.service; umount "$rec" || fail disk-full "umount $rec"
    systemctl start hiprehab-logger.service || fail disk-full "logger did not start again on the root fs"
    ok disk-full "16 MB tmpfs on $rec filled: a session ran Enabled (exit 0, no fault; daemon cycles $cyc0 → $cyc1, deadline misses $late0 → $late1 under TCG), logger: '$(grep -m1 -o 'WRITE FAILED.*' "$D/journal-disk-full.txt" | cut -c1-110)' … '$(grep -m1 -o 'writing resumed.*' "$D/journal-disk-full.txt" | cut -c1-110)', never stopped"

    # ---- SIGSTOP hiprehabd: systemd's watchdog kills it, Restart= brings it back Disabled
    p0=$(mainpid hiprehabd); n0=$(systemctl show -p NRestarts --value hiprehabd); since=$(date '+%Y-%m-%d %H:%M:%S')
    kill -STOP "$p0"
    wait_until 120 bash -c "p=\$(systemctl show -p MainPID --value hiprehabd); [[ \$p != 0 && \$p != $p0 ]] && systemctl is-active --quiet hiprehabd" \
        || fail watchdog-restart "hiprehabd not restarted: $(systemctl show hiprehabd -p MainPID -p ActiveState -p SubState | tr '\n' ' ')"
    n1=$(systemctl show -p NRestarts --value hiprehabd)
    journalctl -u hiprehabd --since "$since" --no-pager > "$D/journal-watchdog.txt"
    grep -q 'Watchdog timeout' "$D/journal-watchdog.txt" || fail watchdog-restart "no watchdog timeout in the journal: $(tail -n 20 "$D/journal-watchdog.txt")"
    journalctl -b -u hiprehabd --no-pager | grep -q 'hiprehabd: cycle [0-9]*: state .* → ' || fail watchdog-restart "no state-change lines of the daemon in the journal"
    wait_until 60 feedback_flows || fail watchdog-restart "no feedback to the new daemon"
    s=$(state)
    [[ $s == disabled ]] || fail watchdog-restart "restarted daemon is $s (faults $(faults)), not disabled"
    ok watchdog-restart "pid $p0 → $(mainpid hiprehabd), NRestarts $n0 → $n1, '$(grep -m1 -o 'Watchdog timeout.*' "$D/journal-watchdog.txt")', back $s"

    # ---- SIGKILL motor-io mid-motion: fault latched, motor-io restarted, Fault until reset + enable
    # Under TCG the long session itself can latch a link-timing fault before the kill (a drive's
    # CommTimeout after a stall of the guest, run 5 of 2026-12-17): that fault is checked to be a
    # timing one, reset by the operator and the session started again, at most 3 times.
    tries=0
    while :; do
        tries=$((tries + 1)); since=$(date '+%Y-%m-%d %H:%M:%S')
        clear_timing_fault motor-io-killed
        as alice hiprehab enable > "$D/enable-2.txt" 2>&1 || fail motor-io-killed "enable refused: $(cat "$D/enable-2.txt")"
        wait_until 30 state_is enabled || fail motor-io-killed "not enabled: $(state)"
        systemctl reset-failed hiprehab-planner@vmtest-long.service 2>/dev/null
        systemctl start hiprehab-planner@vmtest-long.service || fail motor-io-killed "planner unit did not start"
        sleep 8
        systemctl is-active --quiet hiprehab-planner@vmtest-long.service && state_is enabled && break
        s=$(state); f=$(faults)
        [[ $s == fault ]] || fail motor-io-killed "no motion in progress: planner $(systemctl is-active hiprehab-planner@vmtest-long.service), state $s"
        why=$(timing_fault_only "$since") || fail motor-io-killed "the session before the kill faulted: $why"
        (( tries < 3 )) || fail motor-io-killed "the session before the kill latched a timing fault 3 times: $f"
        TCG_NOTES+="[TCG: try $tries latched $f before the kill, a link-timing fault, reset by the operator] "
        systemctl stop hiprehab-planner@vmtest-long.service
        operator_reset motor-io-killed
    done
    m0=$(mainpid hiprehab-motor-io); mn0=$(systemctl show -p NRestarts --value hiprehab-motor-io)
    kill -KILL "$m0"
    wait_until 60 state_is fault || fail motor-io-killed "no fault after motor-io died: state $(state)"
    f=$(faults)
    wait_until 60 bash -c "p=\$(systemctl show -p MainPID --value hiprehab-motor-io); [[ \$p != 0 && \$p != $m0 ]] && systemctl is-active --quiet hiprehab-motor-io" \
        || fail motor-io-killed "motor-io not restarted"
    mn1=$(systemctl show -p NRestarts --value hiprehab-motor-io)
    wait_until 60 feedback_flows || fail motor-io-killed "no feedback from the restarted motor-io"
    sleep 3
    s=$(state); [[ $s == fault ]] || fail motor-io-killed "with motor-io back: state $s, not a latched fault"
    systemctl stop hiprehab-planner@vmtest-long.service
    as alice hiprehab enable > "$D/enable-in-fault.txt" 2>&1
    s=$(state); [[ $s == fault ]] || fail motor-io-killed "enable while faulted gave $s"
    operator_reset motor-io-killed
    s=$(state); [[ $s == disabled ]] || fail motor-io-killed "after reset: $s (reset must never enable)"
    as alice hiprehab enable > "$D/enable-3.txt" 2>&1 && wait_until 30 state_is enabled || fail motor-io-killed "enable after reset: $(cat "$D/enable-3.txt")"
    as alice hiprehab disable > /dev/null 2>&1; wait_until 30 state_is disabled || fail motor-io-killed "disable after reset"
    ok motor-io-killed "fault $f latched, motor-io pid $m0 → $(mainpid hiprehab-motor-io) (NRestarts $mn0 → $mn1), still fault with it back, enable refused in fault, reset → disabled, enable → enabled → disabled"

    # ---- stop the target: everything stops within its TimeoutStopSec, nothing of iceoryx2 left
    systemctl reset-failed 'hiprehab-planner@*' 2>/dev/null
    since=$(date '+%Y-%m-%d %H:%M:%S'); t0=$(date +%s%N)
    max_ms=0
    for s in $SERVICES; do
        tmo=$(systemctl show -p TimeoutStopUSec --value "$s"); tmo_ms=$(systemd-analyze timespan "$tmo" | sed -n 's/.*μs: \([0-9]*\).*/\1/p'); tmo_ms=$(( ${tmo_ms:-0} / 1000 ))
        (( tmo_ms > max_ms )) && max_ms=$tmo_ms
    done
    t0=$(date +%s%N)
    systemctl stop hiprehab.target
    # the target's stop job can end while its services' (PartOf=) stop jobs still run: wait for
    # every service to be inactive, at most the largest TimeoutStopSec and a little
    none_active() { local u; for u in $SERVICES; do systemctl is-active --quiet "$u" && return 1; [[ $(systemctl is-active "$u") == deactivating ]] && return 1; done; return 0; }
    wait_until $(( max_ms / 1000 + 5 )) none_active
    dt_ms=$(( ($(date +%s%N) - t0) / 1000000 ))
    for s in $SERVICES; do
        a=$(systemctl is-active "$s"); r=$(systemctl show -p Result --value "$s")
        [[ $a == inactive && $r == success ]] || fail stop-target "$s: $a, Result=$r"
    done
    (( dt_ms <= max_ms )) || fail stop-target "stop took $dt_ms ms > the largest TimeoutStopSec $max_ms ms"
    journalctl --since "$since" --no-pager > "$D/journal-stop.txt"
    grep -Ei 'timed out|SIGKILL|Killing process' "$D/journal-stop.txt" && fail stop-target "a unit had to be killed"
    # Every node, service and port resource is gone. One file stays by iceoryx2's design: the
    # domain's global management segment (`<prefix>_node.<version>.global_mgmt`, a 4-byte node
    # counter that iceoryx2 opens or creates without ownership for every new node, the CLI's
    # too, and never removes); /run is a tmpfs, so a reboot clears it (tests/vm/README.md).
    mgmt=$(find /run/hiprehab -mindepth 1 ! -type d -name 'hiprehab_*_node.*.global_mgmt' 2>/dev/null)
    left=$(find /run/hiprehab -mindepth 1 ! -type d ! -name 'hiprehab_*_node.*.global_mgmt' 2>/dev/null; find /dev/shm -name '*hiprehab*' 2>/dev/null)
    [[ -z $left ]] || fail stop-target "left behind: $left"
    (( $(wc -l <<<"$mgmt") <= 1 )) || fail stop-target "more than one global management segment: $mgmt"
    ok stop-target "all inactive, Result=success, in $dt_ms ms (largest TimeoutStopSec $max_ms ms); no node, service or port file in /run/hiprehab (only iceoryx2's global node counter ${mgmt:+$(stat -c '%n %s B' "$mgmt")}), nothing of hiprehab in /dev/shm ($(find /run/hiprehab -mindepth 1 -type d | wc -l) empty dirs)"

    echo 2 > "$D/phase"
    finish reboot
fi

# ------------------------------------------------------------------ phase 2: after the reboot
wait_until 300 all_active || fail reboot-disabled "$(for u in $UNITS; do echo -n "$u=$(systemctl is-active "$u") "; done)"
wait_until 120 feedback_flows || fail reboot-disabled "no feedback after the reboot"
s=$(state)
[[ $s == disabled ]] || fail reboot-disabled "after the reboot: state $s, faults $(faults)"
ok reboot-disabled "$(for u in $UNITS; do echo -n "$u=$(systemctl is-active "$u") "; done)state $s, faults $(faults)"

MAX=$(cat "$V/exposure-max")
line=""
for u in hiprehabd.service hiprehab-motor-io.service hiprehab-logger.service hiprehab-emulator.service hiprehab-planner@vmtest-short.service; do
    x=$(exposure "$u")
    [[ -n $x ]] || fail security-exposure "no exposure for $u: $(systemd-analyze security --no-pager "$u" 2>&1 | tail -n 3)"
    awk -v x="$x" -v m="$MAX" 'BEGIN { exit !(x <= m) }' || fail security-exposure "$u exposure $x > $MAX"
    line+="$u $x, "
done
ok security-exposure "${line%, } (bound $MAX)"
systemctl stop hiprehab.target
finish poweroff
