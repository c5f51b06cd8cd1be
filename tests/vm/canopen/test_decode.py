#!/usr/bin/env python3
"""Each of decode.py's checks can fail: the captured log of a passing run, doctored one way at a
time (the frame layouts of docs/PROTOCOL.md §9.1), must fail the named check — and the log as
captured must pass them all. Run by tests/vm/run-canopen-test.sh after the decode.

  test_decode.py --eds drive.eds RESULTS_DIR      (RESULTS_DIR: candump.log, events.txt, status)
  test_decode.py --boot-only ...                  (a capture that ends before the enable: the
                                                   boot's checks and their cases only)
"""

import argparse
import copy
import os
import struct
import sys

import can

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import decode  # noqa: E402


def msg(t, cob, data):
    return can.Message(timestamp=t, arbitration_id=cob, data=bytes(data), is_extended_id=False)


def sdo_index(m):
    return struct.unpack_from("<H", bytes(m.data), 1)[0], m.data[3]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("results")
    ap.add_argument("--eds", required=True)
    ap.add_argument("--boot-only", action="store_true",
                    help="a capture that ends before the operator's enable: only the boot's checks and cases")
    args = ap.parse_args()
    frames = decode.load_frames(os.path.join(args.results, "candump.log"))
    events = decode.read_events(os.path.join(args.results, "events.txt"))
    if args.boot_only:
        last = frames[-1].timestamp
        t_en, t_done, t_dis = last + 1, last + 2, last + 3
    else:
        t_en, t_done, t_dis = events["enabled"], events["motion-done"], events["disable"]
    mid = (t_en + t_done) / 2

    def first(pred):
        return next(i for i, m in enumerate(frames) if pred(m))

    cases = []
    BOOT = ("SDO", "read 0x", "NMT reset", "heartbeat operational", "RPDO maps", "TPDO maps", "no EMCY",
            "no frame of an unknown")

    def boot_check(name):
        return any(b in name for b in BOOT)

    def case(name, expect, fn):
        if not args.boot_only or boot_check(expect):
            cases.append((name, expect, fn))

    def insert_after(pred, new):
        def f(fr):
            i = first(pred)
            fr.insert(i + 1, new(fr[i]))
        return f

    case("SDO abort from node 2", "node 2: SDO: no abort",
         insert_after(lambda m: m.arbitration_id == 0x582,
                      lambda m: msg(m.timestamp, 0x582, [0x80, 0x60, 0x60, 0x00, 0x30, 0x00, 0x09, 0x06])))

    def readback(fr):
        i = max(k for k, m in enumerate(fr) if m.arbitration_id == 0x583 and m.data[0] & 0xE0 == 0x40
                and sdo_index(m) == (0x1017, 0))
        d = bytearray(fr[i].data); d[4] ^= 0x01; fr[i].data = d
    case("read-back of 0x1017 differs (node 3)", "node 3: SDO: read-backs equal what was written", readback)

    def rated(fr):
        i = max(k for k, m in enumerate(fr) if m.arbitration_id == 0x582 and m.data[0] & 0xE0 == 0x40
                and sdo_index(m) == (0x6076, 0))
        d = bytearray(fr[i].data); d[4] += 1; fr[i].data = d
    case("rated torque read wrong (node 2)", "node 2: read 0x6076 = the EDS's 62", rated)

    def unanswered(fr):
        i = first(lambda m: m.arbitration_id == 0x581)
        del fr[i]
    case("an SDO response lost (node 1)", "node 1: SDO: every request answered", unanswered)

    def lost_mapping(fr):
        i = first(lambda m: m.arbitration_id == 0x602 and m.data[0] & 0xE0 == 0x20 and sdo_index(m) == (0x1600, 3))
        del fr[i:i + 2]       # the request and its confirmation
    case("node 2's torque mapping write missing", "node 2: RPDO maps controlword and target torque", lost_mapping)

    def no_bootup(fr):
        t_reset = fr[first(lambda m: m.arbitration_id == 0 and bytes(m.data) == b"\x81\x01")].timestamp
        fr[:] = [m for m in fr if not (m.arbitration_id == 0x701 and bytes(m.data) == b"\x00" and m.timestamp > t_reset)]
    case("no boot-up after reset (node 1)", "node 1: NMT reset node, then boot-up", no_bootup)

    case("a boot-up while running (node 3)", "node 3: heartbeat operational after NMT start, never a boot-up again",
         lambda fr: fr.append(msg(mid, 0x703, [0x00])) or fr.sort(key=lambda m: m.timestamp))
    case("EMCY from node 2", "node 2: no EMCY",
         lambda fr: fr.append(msg(mid, 0x082, [0x30, 0x81, 0x11, 0, 0, 0, 0, 0])) or fr.sort(key=lambda m: m.timestamp))

    def rpdo_edit(pred, fn):
        def f(fr):
            for m in fr:
                if m.arbitration_id == 0x201 and len(m.data) == 8 and pred(m):
                    d = bytearray(m.data); fn(d); m.data = d
        return f

    def early_enable(fr):
        i = first(lambda m: m.arbitration_id == 0x201 and m.timestamp < events["enable"])
        d = bytearray(fr[i].data); d[0:2] = b"\x0f\x00"; fr[i].data = d
    case("controlword 0x000F before the operator's enable", "node 1: no enable operation before the operator's enable",
         early_enable)
    case("no disable voltage after disable", "node 2: disable voltage (0x0000) after the operator's disable",
         rpdo_edit(lambda m: m.timestamp > t_dis + 1.0, lambda d: d.__setitem__(slice(0, 2), b"\x0f\x00")))

    def torque_over(fr):
        i = first(lambda m: m.arbitration_id == 0x201 and m.timestamp > mid)
        d = bytearray(fr[i].data); d[2:4] = struct.pack("<h", 1801); fr[i].data = d
    case("target torque above 0x6072 (slot 0)", "node 1: target torque finite and within ±0x6072 (1800 ‰)", torque_over)

    def torque_off(fr):
        i = first(lambda m: m.arbitration_id == 0x201 and m.timestamp > t_dis + 1.0)
        d = bytearray(fr[i].data); d[6:8] = struct.pack("<h", 5); fr[i].data = d
    case("torque while disabled (slot 2)", "node 3: zero target torque whenever the controlword is not enable operation",
         torque_off)
    case("no torque during the motion (slot 0)", "node 1: torque commanded during the motion",
         rpdo_edit(lambda m: True, lambda d: d.__setitem__(slice(2, 4), b"\x00\x00")))
    def alternate(fr):
        k = [0]
        for m in fr:
            if m.arbitration_id == 0x201 and len(m.data) == 8 and t_en <= m.timestamp <= t_done:
                k[0] += 1
                d = bytearray(m.data); d[2:4] = struct.pack("<h", 500 if k[0] % 2 else -500); m.data = d
    case("a limit cycle on node 1 (the torque's sign flips every SYNC)",
         "node 1: no limit cycle (the target torque swings across ±5 % of 0x6072 in ≤ 10 % of consecutive RPDOs)", alternate)
    case("node 3 saturated (the torque at 0x6072 for the motion)",
         "node 3: not saturated (|target torque| < 0x6072 = 1800 ‰ in ≥ 99 % of the motion's RPDOs)",
         rpdo_edit(lambda m: t_en <= m.timestamp <= t_done, lambda d: d.__setitem__(slice(6, 8), struct.pack("<h", 1800))))
    case("torque on the still joint (slot 1)", "node 2: no torque during the motion (its joint is still in it)",
         rpdo_edit(lambda m: t_en <= m.timestamp <= t_done, lambda d: d.__setitem__(slice(4, 6), b"\x05\x00")))
    case("the still joint moved (node 2 as node 1: a slot taken twice)",
         "node 2: did not move during the motion (span ≤ 100 counts)",
         lambda fr: [m.__setattr__("data", bytearray(m.data[:2]) + bytearray(n1.data[2:6]) + bytearray(m.data[6:]))
                     for m, n1 in zip([x for x in fr if x.arbitration_id == 0x182 and len(x.data) == 8],
                                      [x for x in fr if x.arbitration_id == 0x181 and len(x.data) == 8])])

    def tpdo_edit(cob, pred, fn):
        def f(fr):
            for m in fr:
                if m.arbitration_id == cob and len(m.data) == 8 and pred(m):
                    d = bytearray(m.data); fn(d); m.data = d
        return f

    def one_fault(fr):
        i = first(lambda m: m.arbitration_id == 0x182 and m.timestamp > mid)
        d = bytearray(fr[i].data); d[0:2] = struct.pack("<H", 0x0218); fr[i].data = d
    case("statusword Fault (node 2)", "node 2: never fault, fault reaction, undefined", one_fault)
    case("Operation enabled after disable (node 1)", "node 1: not enabled after disable",
         tpdo_edit(0x181, lambda m: m.timestamp > t_dis + 1.0, lambda d: d.__setitem__(slice(0, 2), b"\x37\x02")))

    def oe_early(fr):
        i = first(lambda m: m.arbitration_id == 0x183 and m.timestamp > fr[0].timestamp)
        d = bytearray(fr[i].data); d[0:2] = b"\x37\x02"; fr[i].data = d
    case("Operation enabled before enable (node 3)", "node 3: Operation enabled only after enable and the controlword 0x000F",
         oe_early)

    def drop_tpdo(fr):
        k = [0]

        def keep(m):
            if m.arbitration_id == 0x183 and t_en <= m.timestamp <= t_done:
                k[0] += 1
                return k[0] % 10 != 0
            return True
        fr[:] = [m for m in fr if keep(m)]
    case("10 % of node 3's TPDO1 lost", "node 3: a TPDO with statusword for every SYNC of the motion", drop_tpdo)
    case("no motion (positions frozen)", "the joints moved (position span ≥ 4000 counts, 1.8° of joint, on some drive)",
         lambda fr: [tpdo_edit(c, lambda m: True, lambda d: d.__setitem__(slice(2, 6), b"\0\0\0\0"))(fr)
                     for c in (0x181, 0x182, 0x183)])
    case("no master heartbeat", "master heartbeat (node 127) operational",
         lambda fr: fr.__setitem__(slice(None), [m for m in fr if m.arbitration_id != 0x77F]))
    case("a frame of an unknown id", "no frame of an unknown CAN id",
         lambda fr: fr.append(msg(mid, 0x123, [1])) or fr.sort(key=lambda m: m.timestamp))

    base, _ = decode.run(frames, events, args.eds, [1, 2, 3], args.results)
    bad = [r for r in base if not r[1] and (not args.boot_only or boot_check(r[0]))]
    if bad:
        print(f"test_decode: the captured log does not pass: {bad}")
        sys.exit(1)
    failures = 0
    for name, expect, fn in cases:
        fr = copy.deepcopy(frames)
        fn(fr)
        res, _ = decode.run(fr, events, args.eds, [1, 2, 3], args.results)
        failed = [n for n, ok, _ in res if not ok]
        names = [n for n, _, _ in res]
        if expect not in names:
            print(f"test_decode: FAIL: {name}: no check named {expect!r}")
            failures += 1
        elif expect in failed:
            print(f"test_decode: ok: {name} → fails {expect!r}")
        else:
            print(f"test_decode: FAIL: {name}: {expect!r} still passes (failed: {failed})")
            failures += 1
    # the daemon's own view, doctored
    print(f"test_decode: {len(cases) - failures} of {len(cases)} doctored logs failed the named check"
          f" ({sum(1 for n, ok, _ in base if ok and (not args.boot_only or boot_check(n)))} checks"
          f"{' of the boot' if args.boot_only else ''} pass on the captured log)")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
