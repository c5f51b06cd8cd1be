#!/usr/bin/env python3
"""Host-side verdict on the CiA 402 fault cases of payload-stack.sh (issue 13 item 7).

Called by check-stack.sh with the VM's output dir when the run used hiprehab.backend=can_cia402.
Every case lives in <out>/faults/<case>/: candump.log (vcan0 and the marker bus vcanm, whose
frames 0x7E0 [NN] the payload sent after each of its steps, so the steps are ordered against the
bus traffic by the capture alone), the daemon's status JSONs, the logger's CSV, motor-io's and
the emulator's logs and exit codes. Asserted on function only, never on timing (TCG):

boot cases (sdo-abort, slow-boot): motor-io refused to start (non-zero exit) with an error naming
the node (and for the abort the object and the abort code, also decoded from the wire); nothing
was enabled: no NMT start, no RPDO, the daemon not Enabled, its enable refused.

run-time cases (emcy, heartbeat-loss, missed-sync, bus-off): the injection hit an enabled motion
(controlword 0x000F with torque on the wire, the angles moving); the daemon latched the expected
fault (status JSON) with the expected motor fault bits (telemetry CSV), still latched after the
hold; after the latch no motion follows: every RPDO's controlword is disable voltage or quick
stop (fault reset only after the operator's reset) with target torque 0, the drives' TPDO1
leave Operation enabled, their positions (wire) and the daemon's measured angles (CSV) stay
still within a TCG-sized tolerance; motor-io's counters name the cause; the operator's reset
never enables (and for the EMCY, whose cause is gone, clears it: fault reset on the wire, the
drive out of Fault, the daemon Disabled).

    check-cia402-faults.py <out-dir> [case ...]     (default: every case)
"""
import csv
import glob
import json
import os
import re
import sys
import tomllib

DRIVER = 1 << 6            # shm-types motor_fault::DRIVER
COMM_TIMEOUT = 1 << 3      # motor_fault::COMM_TIMEOUT
CW_ENABLE_OP, CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_FAULT_RESET = 0x000F, 0x0000, 0x0002, 0x0080
MARK = 0x7E0               # the payload's step markers on vcanm
# Tolerances (degrees, joint side). COAST: a motor disabled at the sine's peak speed (~31°/s)
# coasts against its load current for well under a degree; STILL: the spread of the last quarter
# of the samples after the latch (encoder resolution 0.00045°).
COAST_DEG, STILL_DEG, MOVED_DEG = 3.0, 0.2, 1.0

# What each case must show. faults: names the daemon must have latched (at least these);
# bits: motor fault bits that the telemetry of some motor must carry at the latch (any of them);
# mio: (regex on motor-io's exit summary with one number, minimum); tpdo_after: whether the drives
# still answer SYNCs after the latch; reset_clears: the operator's reset clears the fault.
EXPECT = {
    "emcy": dict(faults={"MotorFault"}, bits=DRIVER, bit_motor="right1",
                 mio=[(r"(\d+) EMCY", 1)], tpdo_after=True, reset_clears=True, emcy=0x1000),
    "heartbeat-loss": dict(faults={"MotorFault"}, bits=COMM_TIMEOUT, bit_motor=None,
                           mio=[(r"(\d+) heartbeat losses", 1)], tpdo_after=True, reset_clears=False),
    "missed-sync": dict(faults={"FeedbackStale"}, bits=None, bit_motor=None,
                        mio=[(r"(\d+) answers missing in time", 100)], tpdo_after=False, reset_clears=False),
    "bus-off": dict(faults={"FeedbackStale"}, bits=None, bit_motor=None,
                    mio=[(r"(\d+) answers missing in time", 100), (r"(\d+) heartbeat losses", 1)],
                    tpdo_after=False, reset_clears=False),
}
BOOT = {
    "sdo-abort": ["node 1", "0x6060:00", "0x06090030"],
    "slow-boot": ["node 1", "no boot-up message"],
}

failures = []


def fail(case, msg):
    failures.append(f"{case}: {msg}")
    print(f"check-cia402-faults: FAIL: {case}: {msg}", file=sys.stderr)


def read(path, default=""):
    try:
        return open(path, encoding="utf-8", errors="replace").read()
    except FileNotFoundError:
        return default


def js(path):
    """The first JSON value of a file (the CLI's --json answer; a refusal is followed by its
    stderr line when both went to the same file); {} if there is none."""
    try:
        return json.JSONDecoder().raw_decode(open(path).read().lstrip())[0]
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def frames(path):
    """(index, iface, cob, data) per candump -L line."""
    out = []
    for line in open(path):
        m = re.match(r"\(([\d.]+)\) (\S+) ([0-9A-F]{3})#([0-9A-F]*)", line)
        if m:
            out.append((len(out), m.group(2), int(m.group(3), 16), bytes.fromhex(m.group(4))))
    return out


def markers(fr):
    return {d[0]: i for i, ifc, cob, d in fr if ifc == "vcanm" and cob == MARK and d}


def u16(d, o=0):
    return int.from_bytes(d[o:o + 2], "little")


def i16(d, o):
    return int.from_bytes(d[o:o + 2], "little", signed=True)


def i32(d, o):
    return int.from_bytes(d[o:o + 4], "little", signed=True)


def counts_per_deg(out):
    cfg = tomllib.load(open(f"{out}/config.toml", "rb"))
    p = cfg["plant"]
    return 4 * p["encoder_cpr"] * p["gear_ratio"] / 360.0


def still(series, case, what):
    """series: values (degrees) from the latch on. Returns a message or None."""
    if len(series) < 8:
        return None
    dev = max(abs(v - series[0]) for v in series)
    tail = series[len(series) * 3 // 4:]
    spread = max(tail) - min(tail)
    print(f"check-cia402-faults: {case}: {what}: {len(series)} samples after the latch, "
          f"max deviation {dev:.3f}°, last quarter spread {spread:.4f}°")
    if dev > COAST_DEG:
        return f"{what} moved {dev:.2f}° after the latch (> {COAST_DEG}°)"
    if spread > STILL_DEG:
        return f"{what} still moving at the end: spread {spread:.3f}° over the last quarter (> {STILL_DEG}°)"
    return None


def check_boot(out, case, want):
    d = f"{out}/faults/{case}"
    rc = read(f"{d}/motor-io-exit.txt").strip()
    log = read(f"{d}/motor-io.log")
    if rc in ("", "0"):
        fail(case, f"motor-io started (exit {rc or '?'}) although the boot must fail")
    err = [l for l in log.splitlines() if "boot of node" in l or "error" in l.lower()]
    for w in want:
        if w not in log:
            fail(case, f"motor-io's error does not name '{w}': {err[-1:] or log[-300:]!r}")
    fr = frames(f"{d}/candump.log")
    bus = [(i, cob, dt) for i, ifc, cob, dt in fr if ifc == "vcan0"]
    if any(cob == 0x000 and dt[:1] == b"\x01" for _, cob, dt in bus):
        fail(case, "NMT start on the wire although the boot failed")
    rpdo = [dt for _, cob, dt in bus if cob == 0x201]
    if rpdo:
        fail(case, f"{len(rpdo)} RPDOs of the leg sent although the boot failed")
    if any(0x181 <= cob <= 0x183 and len(dt) >= 2 and u16(dt) & 0x6F == 0x27 for _, cob, dt in bus):
        fail(case, "a drive reported Operation enabled")
    if case == "sdo-abort":
        aborts = [(cob - 0x580, u16(dt, 1), dt[3], int.from_bytes(dt[4:8], "little"))
                  for _, cob, dt in bus if 0x581 <= cob <= 0x583 and len(dt) == 8 and dt[0] == 0x80]
        if (1, 0x6060, 0, 0x06090030) not in aborts:
            fail(case, f"no SDO abort of 0x6060:00 with 0x06090030 from node 1 on the wire (aborts {aborts})")
    if case == "slow-boot":
        if any(0x581 <= cob <= 0x583 for _, cob, _ in bus):
            fail(case, "a drive answered an SDO although it had not booted")
        if not any(cob == 0x000 and dt[:1] == b"\x81" for _, cob, dt in bus):
            fail(case, "no NMT reset node on the wire (the boot never started)")
    for f in ("status-after.json", "status-end.json"):
        st = js(f"{d}/{f}").get("state")
        if st is None or st == "enabled":
            fail(case, f"{f}: state {st}")
    en = js(f"{d}/enable.json")
    if en.get("accepted", True):
        fail(case, f"the enable without motor-io was not refused: {read(f'{d}/enable.json')[:200]!r}")
    print(f"check-cia402-faults: {case}: motor-io exit {rc}: {(err or ['?'])[-1][:220]}")


def check_run(out, case, want, cpd):
    d = f"{out}/faults/{case}"
    tl = {}
    for line in read(f"{d}/timeline.txt").splitlines():
        k, *v = line.split()
        tl[k] = v
    t = lambda k: float(tl.get(k, ["nan"])[0])
    print(f"check-cia402-faults: {case}: enabled {t('enabled') - t('emulator_start'):.1f} s after the emulator's start, "
          f"armed {t('armed') - t('enabled'):.1f} s later, the injection {t('inj_s'):.0f} s after arming, the fault seen by the "
          f"script {t('fault_seen') - t('armed'):.1f} s after arming (guest uptime, TCG: reported only); "
          f"notes: {read(f'{d}/notes.txt').strip() or 'none'}")
    # --- the daemon
    stf, sth, str_ = js(f"{d}/status-fault.json"), js(f"{d}/status-hold.json"), js(f"{d}/status-reset.json")
    if stf.get("state") != "fault":
        fail(case, f"the daemon did not latch a fault: state {stf.get('state')} faults {stf.get('faults')}")
    if not want["faults"] <= set(stf.get("faults", [])):
        fail(case, f"latched {stf.get('faults')}, expected at least {sorted(want['faults'])}")
    if sth.get("state") != "fault" or set(sth.get("faults", [])) < set(stf.get("faults", [])):
        fail(case, f"after the hold: state {sth.get('state')} faults {sth.get('faults')} (the latch must hold)")
    print(f"check-cia402-faults: {case}: daemon latched {stf.get('faults')}, after the hold {sth.get('state')} "
          f"{sth.get('faults')}; after the operator's reset {str_.get('state')} {str_.get('faults')}")
    if str_.get("state") == "enabled":
        fail(case, "the reset enabled the motors")
    rs = js(f"{d}/reset.json")
    if want["reset_clears"]:
        if not rs.get("accepted") or str_.get("state") != "disabled" or str_.get("faults"):
            fail(case, f"the operator's reset did not clear the fault (its cause is gone): reset {read(f'{d}/reset.json')[:200]!r}, then {str_.get('state')} {str_.get('faults')}")
    elif str_.get("state") != "fault":
        fail(case, f"reset with the cause still present left state {str_.get('state')} {str_.get('faults')} (the fault must stay latched)")
    prc = read(f"{d}/planner-exit.txt").strip()
    if prc in ("", "0"):
        fail(case, f"the planner exited {prc or '?'}: its session must end with the fault")
    # --- motor-io
    mio = read(f"{d}/motor-io.log")
    summ = next((l for l in mio.splitlines() if "stopped after" in l), "")
    if not summ:
        fail(case, "no motor-io exit summary")
    for rx, mn in want["mio"]:
        m = re.search(rx, summ)
        if not m or int(m.group(1)) < mn:
            fail(case, f"motor-io's summary: /{rx}/ {m.group(1) if m else 'absent'} < {mn}")
    if read(f"{d}/motor-io-exit.txt").strip() != "0":
        fail(case, f"motor-io exited {read(f'{d}/motor-io-exit.txt').strip()} after SIGTERM")
    # --- telemetry (the daemon's view)
    csvs = sorted(glob.glob(f"{d}/logs/*.csv"))
    rows = []
    for c in csvs:
        rows += list(csv.DictReader(open(c)))
    if not rows:
        fail(case, "no telemetry CSV")
    else:
        states = [r["state_name"] for r in rows]
        try:
            first_en = states.index("enabled")
            latch = next(i for i in range(first_en, len(rows)) if states[i] == "fault")
        except (ValueError, StopIteration):
            fail(case, f"telemetry: no Enabled → Fault transition (states {sorted(set(states))})")
        else:
            motors = [k[:-len("_meas_deg")] for k in rows[0] if k.endswith("_meas_deg")]
            moved = max(max(float(r[f"{m}_meas_deg"]) for r in rows[first_en:latch])
                        - min(float(r[f"{m}_meas_deg"]) for r in rows[first_en:latch]) for m in motors)
            print(f"check-cia402-faults: {case}: telemetry: {latch - first_en} samples Enabled (angles moved up to {moved:.2f}°), "
                  f"{len(rows) - latch} after the latch")
            if moved < MOVED_DEG:
                fail(case, f"telemetry: the motion before the latch moved {moved:.2f}° (< {MOVED_DEG}°): the injection did not hit a motion")
            if any(r["state_name"] == "enabled" for r in rows[latch:]):
                fail(case, "telemetry: Enabled again after the latch")
            for m in motors:
                msg = still([float(r[f"{m}_meas_deg"]) for r in rows[latch:]], case, f"telemetry {m}")
                if msg:
                    fail(case, msg)
            if want["bits"]:
                near = rows[max(0, latch - 250):latch + 250]
                who = [m for m in motors if any(int(r[f"{m}_fault"]) & want["bits"] for r in near)]
                if not who or (want["bit_motor"] and want["bit_motor"] not in who):
                    fail(case, f"telemetry: motor fault bit {want['bits']:#x} not reported (by {want['bit_motor'] or 'any motor'}) at the latch; reported by {who}")
                else:
                    print(f"check-cia402-faults: {case}: telemetry: motor fault bits {want['bits']:#x} from {who}")
    # --- the wire
    fr = frames(f"{d}/candump.log")
    mk = markers(fr)
    for n in (1, 2, 0x0A, 3, 4, 5):
        if n not in mk:
            fail(case, f"marker {n:02X} missing from the capture")
            return
    bus = [(i, cob, dt) for i, ifc, cob, dt in fr if ifc == "vcan0" and i > mk[2]]
    rpdo = [(i, u16(dt), [i16(dt, 2), i16(dt, 4), i16(dt, 6)]) for i, cob, dt in bus if cob == 0x201 and len(dt) == 8]
    if not any(any(t) for i, cw, t in rpdo if cw == CW_ENABLE_OP and i < mk[0x0A]):
        fail(case, "no enabled RPDO with torque before the injection: the injection did not hit a motion")
        return
    pre = [k for k, (i, _, _) in enumerate(rpdo) if i < mk[0x0A]]
    if rpdo[pre[-1]][1] != CW_ENABLE_OP:
        fail(case, f"the master was not enabling when the injection was armed (controlword {rpdo[pre[-1]][1]:#06x}): "
                   "the latch is not the injected fault's")
        return
    k0 = next((k for k in range(pre[-1] + 1, len(rpdo)) if rpdo[k][1] != CW_ENABLE_OP), None)
    if k0 is None:
        fail(case, "the master never stopped enabling after the injection")
        return
    en = [k for k in range(k0) if rpdo[k][1] == CW_ENABLE_OP]
    L = rpdo[k0 - 1][0]          # the last enabled RPDO: the master let go after it, for good
    after = rpdo[k0:]
    if L > mk[3]:
        fail(case, "RPDO with enable operation after the payload saw the fault")
    if len(after) < 10:
        fail(case, f"only {len(after)} RPDOs after the latch: the master must keep commanding the drives off")
    bad = [(cw, t) for i, cw, t in after
           if any(t) or cw not in (CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_FAULT_RESET)
           or (cw == CW_FAULT_RESET and i < mk[4])]
    if bad:
        fail(case, f"{len(bad)} RPDOs after the latch not 'off with zero torque' (first: controlword {bad[0][0]:#06x}, torque {bad[0][1]})")
    cws = sorted({f"{cw:#06x}" for _, cw, _ in after})
    print(f"check-cia402-faults: {case}: wire: {len(en)} enabled RPDOs, then {len(after)} with controlwords {cws}, torque 0: {not bad}")
    tp = {}
    for i, cob, dt in bus:
        if 0x181 <= cob <= 0x183 and len(dt) == 8 and i > L:
            tp.setdefault(cob - 0x180, []).append((i, u16(dt), i32(dt, 2)))
    n_after = sum(len(v) for v in tp.values())
    if not want["tpdo_after"]:
        if n_after:
            fail(case, f"{n_after} TPDO1 after the latch although the drives no longer answer SYNCs")
        print(f"check-cia402-faults: {case}: wire: no TPDO1 after the latch (as injected)")
    else:
        for node in (1, 2, 3):
            s = tp.get(node, [])
            if len(s) < 8:
                fail(case, f"node {node}: only {len(s)} TPDO1 after the latch")
                continue
            # The drives take the first 'off' RPDO at the SYNC after it. Answers carry no SYNC
            # number and under TCG those of several SYNCs come in a burst (2026-12-18: three
            # SYNCs' answers after the third), so: Operation enabled only before the node's first
            # other state, that state reached within five SYNCs of the first 'off' RPDO, and never
            # Operation enabled again.
            d = after[0][0]
            syncs = [i for i, cob, _ in bus if cob == 0x080 and i > d]
            if len(syncs) < 6:
                fail(case, "fewer than six SYNCs after the first RPDO that commands the drives off")
                continue
            left = next((i for i, sw, _ in s if sw & 0x6F != 0x27), None)
            if left is None or left > syncs[5]:
                fail(case, f"node {node} still reports Operation enabled five SYNCs after the master commanded it off")
            elif any(sw & 0x6F == 0x27 for i, sw, _ in s if i > left):
                fail(case, f"node {node} reports Operation enabled again after leaving it")
            msg = still([p / cpd for i, _, p in s if i < mk[4]], case, f"wire node {node} position")
            if msg:
                fail(case, msg)
    if case == "heartbeat-loss" or case == "bus-off":
        hb = [cob for i, cob, _ in bus if 0x701 <= cob <= 0x703 and i > L]
        if hb:
            fail(case, f"{len(hb)} drive heartbeats after the latch although they stopped")
    if case == "bus-off":
        # what nodes 1-3 send: EMCY, TPDO1-4 (0x180/0x280/0x380/0x480 + node), SDO answers,
        # heartbeats; not the master's RPDOs (0x200 + node), which keep coming
        drv = [cob for i, cob, _ in bus if i > L and (cob & 0x7F) in (1, 2, 3)
               and (cob & ~0x7F) in (0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)]
        if drv:
            fail(case, f"{len(drv)} frames from the bus-off drives after the latch")
    if "emcy" in want:
        em = [(cob - 0x80, u16(dt)) for i, cob, dt in bus if 0x081 <= cob <= 0x083 and len(dt) == 8 and i <= L + 50]
        if (1, want["emcy"]) not in em:
            fail(case, f"no EMCY {want['emcy']:#06x} from node 1 on the wire before the latch (EMCYs {em})")
        if not any(sw & 0x4F == 0x08 for i, sw, _ in tp.get(1, []) if i < mk[4]):
            fail(case, "node 1 never reported Fault after the latch")
    if want["reset_clears"]:
        # the fault reset only after the operator's reset (checked above), then node 1 out of
        # Fault into Switch on disabled, never further
        rst = [i for i, cw, _ in after if cw == CW_FAULT_RESET]
        if not rst or rst[0] < mk[4]:
            fail(case, "no fault reset (controlword 0x0080) on the wire after the operator's reset")
        else:
            post = [sw for i, sw, _ in tp.get(1, []) if i > rst[0]]
            if not any(sw & 0x4F == 0x40 for sw in post):
                fail(case, f"node 1 not in Switch on disabled after the fault reset (statuswords {sorted({hex(s) for s in post})[:6]})")
            print(f"check-cia402-faults: {case}: wire: fault reset after the operator's reset, node 1 then "
                  f"{sorted({hex(s & 0x6F) for s in post})[:4]} (0x40/0x60 = Switch on disabled)")


def main():
    out = sys.argv[1]
    cases = sys.argv[2:] or list(BOOT) + list(EXPECT)
    cpd = counts_per_deg(out)
    for case in cases:
        for a in sorted(glob.glob(f"{out}/faults/{case}.attempt*")):
            print(f"check-cia402-faults: {case}: {os.path.basename(a)} failed before the injection (retried; TCG): "
                  f"{read(f'{a}/notes.txt').strip()[:300]}")
        if not os.path.isdir(f"{out}/faults/{case}"):
            fail(case, "not run (no results)")
        elif read(f"{out}/faults/{case}/notes.txt").startswith("not run"):
            fail(case, read(f"{out}/faults/{case}/notes.txt").strip())
        elif case in BOOT:
            check_boot(out, case, BOOT[case])
        else:
            check_run(out, case, EXPECT[case], cpd)
    if failures:
        print(f"check-cia402-faults: {len(failures)} failure(s)", file=sys.stderr)
        sys.exit(1)
    print(f"check-cia402-faults: OK: {', '.join(cases)}")


if __name__ == "__main__":
    main()
