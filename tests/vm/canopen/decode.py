#!/usr/bin/env python3
"""Independent decoding of a candump -L capture of motor-io and CiA 402 drives, and the
interop test's assertions (tests/vm/run-canopen-test.sh; tests/vm/README.md).

No hiprehab code: frames are read with python-can's `can.LogReader` (candump -L format); the
object dictionary is the drive's EDS through `canopen.import_od`; the SDO command specifiers are
`canopen.sdo.constants`; the PDOs are decoded by canopen's own `PdoMap`/`PdoVariable`, built
with `PdoMap.read()` from the mapping motor-io wrote over SDO, as seen on the wire (a shadow
`canopen.LocalNode` per node whose data store receives every download the drive confirmed).

  decode.py --eds drive.eds --events events.txt [--status-dir DIR] [--report FILE] candump.log

Exit 0 if every check passed, 1 otherwise; each failed check is printed with its name.
"""

import argparse
import json
import math
import os
import struct
import sys
from collections import Counter, defaultdict

import can
import canopen
from canopen.sdo import constants as C

NMT_NAMES = {0x01: "start", 0x02: "stop", 0x80: "enter pre-operational", 0x81: "reset node",
             0x82: "reset communication"}
HB_NAMES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}


def power_state(sw):
    """CiA 402 §6.3 statusword masks."""
    if sw & 0x4F == 0x00:
        return "not ready to switch on"
    if sw & 0x4F == 0x40:
        return "switch on disabled"
    if sw & 0x4F == 0x0F:
        return "fault reaction active"
    if sw & 0x4F == 0x08:
        return "fault"
    return {0x21: "ready to switch on", 0x23: "switched on", 0x27: "operation enabled",
            0x07: "quick stop active"}.get(sw & 0x6F, "undefined")


def collapse(seq):
    out = []
    for t, v in seq:
        if not out or out[-1][1] != v:
            out.append((t, v))
    return out


class NodeView:
    """What the wire says about one drive."""

    def __init__(self, node_id, eds):
        self.id = node_id
        self.net = canopen.Network()           # never connected: the maps' subscriptions only
        self.shadow = canopen.LocalNode(node_id, eds)
        self.net.add_node(self.shadow)
        self.od = self.shadow.object_dictionary
        self.pending = None                    # (t, kind, index, sub, data, toggle, buf)
        self.sdo = []                          # dicts: t, kind, index, sub, value, result
        self.downloaded = {}                   # (index, sub) -> bytes (last confirmed)
        self.readbacks = []                    # (index, sub, written, read)
        self.unanswered = 0
        self.heartbeats = []                   # (t, state)
        self.nmt = []                          # (t, cmd)
        self.emcy = []
        self.rpdo_maps = None
        self.tpdo_maps = None
        self.tpdo_counts = Counter()
        self.status = []                       # (t, statusword)
        self.position = []                     # (t, counts)
        self.cw = []                           # (t, controlword) as this drive decodes the RPDO
        self.torque = []                       # (t, target torque)

    def var_of(self, index, sub):
        obj = self.od[index]
        return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]

    def value_of(self, index, sub, data):
        try:
            return self.var_of(index, sub).decode_raw(bytes(data))
        except (KeyError, struct.error, ValueError):
            return data.hex()

    # ------------------------------------------------------------------------ SDO
    def on_request(self, t, d):
        ccs = d[0] & 0xE0
        if self.pending is not None and ccs not in (C.REQUEST_SEGMENT_DOWNLOAD, C.REQUEST_SEGMENT_UPLOAD):
            self.unanswered += 1
            self.pending = None
        if ccs == C.REQUEST_DOWNLOAD:
            index, sub = struct.unpack_from("<HB", d, 1)
            if d[0] & C.EXPEDITED:
                n = 4 - ((d[0] >> 2) & 3) if d[0] & C.SIZE_SPECIFIED else 4
                self.pending = dict(t=t, kind="write", index=index, sub=sub, data=bytes(d[4:4 + n]), seg=False)
            else:
                self.pending = dict(t=t, kind="write", index=index, sub=sub, data=b"", seg=True)
        elif ccs == C.REQUEST_SEGMENT_DOWNLOAD and self.pending:
            n = 7 - ((d[0] >> 1) & 7)
            self.pending["data"] += bytes(d[1:1 + n])
            self.pending["last"] = bool(d[0] & C.NO_MORE_DATA)
        elif ccs == C.REQUEST_UPLOAD:
            index, sub = struct.unpack_from("<HB", d, 1)
            self.pending = dict(t=t, kind="read", index=index, sub=sub, data=b"", seg=False)
        elif ccs == C.REQUEST_SEGMENT_UPLOAD and self.pending:
            pass
        elif ccs == C.REQUEST_ABORTED:
            index, sub, code = struct.unpack_from("<HBL", d, 1)
            self.sdo.append(dict(t=t, kind="master abort", index=index, sub=sub, value=None,
                                 result=f"abort 0x{code:08X}"))
            self.pending = None

    def on_response(self, t, d):
        scs = d[0] & 0xE0
        p = self.pending
        if scs == C.RESPONSE_ABORTED:
            index, sub, code = struct.unpack_from("<HBL", d, 1)
            self.sdo.append(dict(t=t, kind=p["kind"] if p else "?", index=index, sub=sub,
                                 value=None, result=f"abort 0x{code:08X}"))
            self.pending = None
            return
        if p is None:
            self.sdo.append(dict(t=t, kind="unsolicited", index=None, sub=None, value=d.hex(), result="unsolicited"))
            return
        if scs == C.RESPONSE_DOWNLOAD and p["kind"] == "write":
            if not p["seg"]:
                self.done(t, p)
        elif scs == C.RESPONSE_SEGMENT_DOWNLOAD and p["kind"] == "write" and p.get("last"):
            self.done(t, p)
        elif scs == C.RESPONSE_UPLOAD and p["kind"] == "read":
            if d[0] & C.EXPEDITED:
                n = 4 - ((d[0] >> 2) & 3) if d[0] & C.SIZE_SPECIFIED else 4
                p["data"] = bytes(d[4:4 + n])
                self.done(t, p)
            else:
                p["seg"] = True
        elif scs == C.RESPONSE_SEGMENT_UPLOAD and p["kind"] == "read":
            n = 7 - ((d[0] >> 1) & 7)
            p["data"] += bytes(d[1:1 + n])
            if d[0] & C.NO_MORE_DATA:
                self.done(t, p)

    def done(self, t, p):
        key = (p["index"], p["sub"])
        value = self.value_of(p["index"], p["sub"], p["data"])
        self.sdo.append(dict(t=t, kind=p["kind"], index=key[0], sub=key[1], value=value,
                             result="ok", segmented=p["seg"], size=len(p["data"])))
        if p["kind"] == "write":
            self.downloaded[key] = p["data"]
            # the shadow node's data store: what the drive now holds
            self.shadow.data_store.setdefault(key[0], {})[key[1]] = p["data"]
        elif key in self.downloaded:
            written = self.value_of(key[0], key[1], self.downloaded[key])
            self.readbacks.append((key[0], key[1], written, value))
        self.pending = None

    # ------------------------------------------------------------------------ PDO
    def build_pdo_maps(self):
        """canopen's PdoMap.read(): the maps from the shadow data store (as written)."""
        self.shadow.rpdo.read()
        self.shadow.tpdo.read()
        self.rpdo_maps = {m.cob_id: m for m in self.shadow.rpdo.map.values() if m.enabled}
        self.tpdo_maps = {m.cob_id: m for m in self.shadow.tpdo.map.values() if m.enabled}

    @staticmethod
    def decode(pdo_map, data):
        pdo_map.data = bytearray(data)
        return [(v.index, v.subindex, v.raw) for v in pdo_map.map if v.index >= 0x20 and v.length]

    def on_rpdo(self, t, m, data):
        for index, sub, value in self.decode(m, data):
            if index == 0x6040:
                self.cw.append((t, value))
            elif index == 0x6071:
                self.torque.append((t, value))

    def on_tpdo(self, t, m, data):
        self.tpdo_counts[m.cob_id] += 1
        for index, sub, value in self.decode(m, data):
            if index == 0x6041:
                self.status.append((t, value))
            elif index == 0x6064:
                self.position.append((t, value))


def load_frames(path):
    return [m for m in can.LogReader(path) if not m.is_error_frame]


#: The nodes whose joint the payload's motion leaves still: payload.sh's flexion (a sine about α)
#: keeps θ21 at exactly 0 (`hiprehab ik --pose-deg=15,0,0`: θ11 = θ31 = 14.7°, θ21 = 0), so
#: node 2 must get no torque and not move while nodes 1 and 3 do. A drive whose slot 1 took
#: another slot's torque (the dummy-mapping finding, PROTOCOL.md §9.9) would move it.
STILL_IN_FLEXION = (2,)
#: A still joint moves less than this during the motion, counts (0.045° of joint).
STILL_SPAN_COUNTS = 100
#: A moving joint's target torque swings from beyond −x to beyond +x (x = SIGN_FLIP_MIN_PCT % of
#: 0x6072) in at most this share of consecutive RPDOs, %. Near zero the torque may dither, and at
#: 20 Hz the master's back-EMF term (PROTOCOL §9.5: pole 1 − T/τ_mech ≈ −0.45) rings for a few
#: SYNCs of < 90 ‰ at each reversal; a loop oscillating at the Nyquist frequency swings at
#: nearly every SYNC (2026-12-18, before the shaper's exact pull: 72–78 % at ±1200–1800 ‰).
MAX_SIGN_FLIP_PCT = 10
SIGN_FLIP_MIN_PCT = 5


def run(frames, events, eds, nodes, status_dir=None, master=127, still=STILL_IN_FLEXION):
    """Every check over the frames; returns (results, report lines). A result is
    (name, ok, detail). `still`: the nodes the motion leaves at rest."""
    views = {n: NodeView(n, eds) for n in nodes}
    by_cob = {}
    syncs = []
    master_hb = []
    other = Counter()
    started = set()
    for msg in frames:
        t, cob, d = msg.timestamp, msg.arbitration_id, bytes(msg.data)
        if cob == 0x000 and len(d) == 2:
            for n, v in views.items():
                if d[1] in (0, n):
                    v.nmt.append((t, d[0]))
                    if d[0] == 0x01 and n not in started:
                        v.build_pdo_maps()       # the mapping as configured at NMT start
                        started.add(n)
                        for cid, m in v.rpdo_maps.items():
                            by_cob.setdefault(cid, []).append(("rpdo", v, m))
                        for cid, m in v.tpdo_maps.items():
                            by_cob.setdefault(cid, []).append(("tpdo", v, m))
            continue
        if cob == 0x080:
            syncs.append(t)
            continue
        if 0x601 <= cob <= 0x67F and cob - 0x600 in views:
            views[cob - 0x600].on_request(t, d)
            continue
        if 0x581 <= cob <= 0x5FF and cob - 0x580 in views:
            views[cob - 0x580].on_response(t, d)
            continue
        if 0x701 <= cob <= 0x77F:
            if cob - 0x700 in views and len(d) == 1:
                views[cob - 0x700].heartbeats.append((t, d[0] & 0x7F))
            elif cob - 0x700 == master and len(d) == 1:
                master_hb.append((t, d[0] & 0x7F))
            else:
                other[hex(cob)] += 1
            continue
        if 0x081 <= cob <= 0x0FF and cob - 0x80 in views:
            views[cob - 0x80].emcy.append((t, d.hex()))
            continue
        if cob in by_cob:
            for kind, v, m in by_cob[cob]:
                (v.on_rpdo if kind == "rpdo" else v.on_tpdo)(t, m, d)
            continue
        other[hex(cob)] += 1

    results, rep = [], []

    def check(name, ok, detail):
        results.append((name, bool(ok), detail))

    ev = events
    t_enable, t_enabled = ev.get("enable"), ev.get("enabled")
    t_motion_done, t_disable, t_stop = ev.get("motion-done"), ev.get("disable"), ev.get("stop")
    check("events", None not in (t_enable, t_enabled, t_motion_done, t_disable, t_stop),
          f"operator events {sorted(ev)}")
    t_enable = t_enable or math.inf
    t_disable = t_disable or math.inf
    rated = {}
    for n, v in views.items():
        p = f"node {n}"
        # NMT and boot-up
        resets = [t for t, c in v.nmt if c == 0x81]
        boot_ups = [t for t, s in v.heartbeats if s == 0x00]
        starts = [t for t, c in v.nmt if c == 0x01]
        check(f"{p}: NMT reset node, then boot-up",
              resets and any(b > resets[0] for b in boot_ups),
              f"{len(resets)} reset node, boot-up at {[round(b, 3) for b in boot_ups][:3]}")
        # SDO
        aborts = [s for s in v.sdo if s["result"].startswith("abort")]
        writes = [s for s in v.sdo if s["kind"] == "write" and s["result"] == "ok"]
        reads = [s for s in v.sdo if s["kind"] == "read" and s["result"] == "ok"]
        check(f"{p}: SDO: no abort", not aborts,
              "; ".join(f"{s['kind']} 0x{s['index']:04X}:{s['sub']:02X} {s['result']}" for s in aborts) or "none")
        check(f"{p}: SDO: every request answered", v.unanswered == 0 and v.pending is None,
              f"{v.unanswered} unanswered")
        check(f"{p}: SDO: configuration writes accepted", len(writes) >= 31, f"{len(writes)} writes confirmed")
        bad = [(i, s, w, r) for i, s, w, r in v.readbacks if w != r]
        check(f"{p}: SDO: read-backs equal what was written", len(v.readbacks) >= 25 and not bad,
              f"{len(v.readbacks)} read-backs, mismatches {[(hex(i), s, w, r) for i, s, w, r in bad]}")
        for idx in (0x6075, 0x6076, 0x6072):
            got = [s["value"] for s in reads if s["index"] == idx]
            want = v.od[idx].default
            rated[(n, idx)] = got[-1] if got else None
            check(f"{p}: read 0x{idx:04X} = the EDS's {want}", got and got[-1] == want, f"read {got}")
        bad_write_after_start = [s for s in writes if starts and s["t"] > starts[0]]
        check(f"{p}: NMT start after the configuration", starts and writes and starts[0] > writes[-1]["t"]
              and not bad_write_after_start, f"start at {starts[:1]}, last write {writes[-1]['t'] if writes else None}")
        hb = collapse(v.heartbeats)
        hb_after_start = [s for t, s in v.heartbeats if starts and t > starts[0]]
        check(f"{p}: heartbeat operational after NMT start, never a boot-up again",
              hb_after_start and hb_after_start[-1] == 0x05 and 0x00 not in hb_after_start,
              " → ".join(HB_NAMES.get(s, hex(s)) for _, s in hb))
        check(f"{p}: no EMCY", not v.emcy, f"{v.emcy[:5]}")
        # PDO mapping as configured
        rp = v.rpdo_maps or {}
        tp = v.tpdo_maps or {}
        rmap = {cid: [(x.index, x.subindex, x.length) for x in m.map] for cid, m in rp.items()}
        tmap = {cid: [(x.index, x.subindex, x.length) for x in m.map] for cid, m in tp.items()}
        check(f"{p}: RPDO maps controlword and target torque",
              any({0x6040, 0x6071} <= {e[0] for e in ents} for ents in rmap.values()),
              f"{ {hex(k): [(hex(i), s, b) for i, s, b in e] for k, e in rmap.items()} }")
        check(f"{p}: TPDO maps statusword and position",
              any({0x6041, 0x6064} <= {e[0] for e in ents} for ents in tmap.values()),
              f"{ {hex(k): [(hex(i), s, b) for i, s, b in e] for k, e in tmap.items()} }")
        # controlword
        cws = collapse(v.cw)
        early = [c for t, c in v.cw if t < t_enable and c & 0x8F == 0x0F]
        check(f"{p}: no enable operation before the operator's enable", v.cw and not early,
              f"{len(early)} controlwords 0x000F before enable")
        after = [c for t, c in cws if t >= t_enable]
        seq_ok = False
        if after:
            want = [0x06, 0x07, 0x0F]
            k = 0
            for c in after:
                if k < 3 and c == want[k]:
                    k += 1
            seq_ok = k == 3
        check(f"{p}: controlword shutdown → switch on → enable operation (0x000F) after enable", seq_ok,
              " ".join(f"0x{c:04X}" for _, c in cws))
        late = [c for t, c in v.cw if t > t_disable + 1.0]
        check(f"{p}: disable voltage (0x0000) after the operator's disable", late and all(c == 0 for c in late),
              f"{len(late)} controlwords after disable + 1 s, values {sorted(set(late))}")
        # target torque
        limit = rated.get((n, 0x6072)) or v.od[0x6072].default
        tq = [x for _, x in v.torque]
        check(f"{p}: target torque finite and within ±0x6072 ({limit} ‰)",
              tq and all(isinstance(x, int) and abs(x) <= limit for x in tq),
              f"{len(tq)} values, min {min(tq) if tq else None} max {max(tq) if tq else None}")
        cw_at = dict(v.cw)
        nonzero_off = [(t, x) for t, x in v.torque if x != 0 and cw_at.get(t, 0) & 0x8F != 0x0F]
        check(f"{p}: zero target torque whenever the controlword is not enable operation", not nonzero_off,
              f"{len(nonzero_off)} non-zero torques outside enable operation")
        moving = [x for t, x in v.torque if t_enable <= t <= (t_motion_done or t_disable) and x != 0]
        if n in still:
            check(f"{p}: no torque during the motion (its joint is still in it)", not moving,
                  f"{len(moving)} non-zero torques")
        else:
            check(f"{p}: torque commanded during the motion", len(moving) > 10, f"{len(moving)} non-zero torques")
            # the command signal, as a control engineer judges it: a loop that tracks by
            # saturating, or by a limit cycle at the Nyquist frequency, is a defect
            during = [x for t, x in v.torque if t_enable <= t <= (t_motion_done or t_disable)]
            big = SIGN_FLIP_MIN_PCT * limit / 100
            flips = sum(1 for a, b in zip(during, during[1:]) if a * b < 0 and min(abs(a), abs(b)) >= big)
            check(f"{p}: no limit cycle (the target torque swings across ±{SIGN_FLIP_MIN_PCT} % of 0x6072 in ≤ {MAX_SIGN_FLIP_PCT} % of consecutive RPDOs)",
                  during and 100 * flips <= MAX_SIGN_FLIP_PCT * max(len(during) - 1, 1),
                  f"{flips} such swings in {len(during)} RPDOs, peak {max((abs(x) for x in during), default=0)} ‰")
            clipped = sum(1 for x in during if abs(x) >= limit)
            check(f"{p}: not saturated (|target torque| < 0x6072 = {limit} ‰ in ≥ 99 % of the motion's RPDOs)",
                  during and 100 * clipped <= len(during), f"{clipped} of {len(during)} at the limit, "
                  f"peak {max((abs(x) for x in during), default=0)} ‰")
        # statusword
        sts = collapse([(t, power_state(s)) for t, s in v.status])
        names = [s for _, s in sts]
        check(f"{p}: never fault, fault reaction, undefined",
              v.status and not {"fault", "fault reaction active", "undefined"} & set(names),
              " → ".join(names))
        first_oe = next((t for t, s in sts if s == "operation enabled"), None)
        first_cw_en = next((t for t, c in v.cw if c & 0x8F == 0x0F), None)
        check(f"{p}: Operation enabled only after enable and the controlword 0x000F",
              first_oe is not None and first_oe >= t_enable and first_cw_en is not None and first_oe > first_cw_en,
              f"first Operation enabled at {first_oe}, first 0x000F at {first_cw_en}, enable at {t_enable}")
        last = [s for t, s in sts if t > t_disable]
        final = power_state(v.status[-1][1]) if v.status else None
        check(f"{p}: not enabled after disable", final in ("switch on disabled", "ready to switch on", "switched on")
              and "operation enabled" not in [power_state(s) for t, s in v.status if t > t_disable + 1.0],
              f"after disable: {' → '.join(last)}; last {final}")
        # feedback flow during the motion
        in_motion = [t for t in syncs if (t_enabled or math.inf) <= t <= (t_motion_done or -math.inf)]
        tp1 = [t for t, _ in v.status if (t_enabled or math.inf) <= t <= (t_motion_done or -math.inf)]
        check(f"{p}: a TPDO with statusword for every SYNC of the motion",
              in_motion and len(tp1) >= 0.95 * len(in_motion),
              f"{len(tp1)} for {len(in_motion)} SYNCs")
        pos = [x for t, x in v.position if t_enable <= t <= (t_motion_done or t_disable)]
        span = (max(pos) - min(pos)) if pos else 0
        v.span = span
        rep.append(f"{p}: position span during the motion {span} counts")
    for n in still:
        if n in views:
            check(f"node {n}: did not move during the motion (span ≤ {STILL_SPAN_COUNTS} counts)",
                  views[n].span <= STILL_SPAN_COUNTS, f"span {views[n].span} counts")
    spans = [v.span for v in views.values()]
    check("the joints moved (position span ≥ 4000 counts, 1.8° of joint, on some drive)",
          spans and max(spans) >= 4000, f"spans {spans}")
    check("master heartbeat (node 127) operational", master_hb and master_hb[-1][1] == 0x05,
          f"{len(master_hb)} master heartbeats")
    check("no frame of an unknown CAN id", not other, f"{dict(other)}")
    # the stack's own view
    if status_dir:
        def js(name):
            try:
                with open(os.path.join(status_dir, name)) as f:
                    return json.load(f)
            except (OSError, ValueError):
                return None
        end, off = js("status-end.json"), js("status-disabled.json")
        check("daemon: enabled without a fault at the end of the motion",
              end is not None and end.get("state") == "enabled" and not end.get("faults"),
              f"{None if end is None else (end.get('state'), end.get('faults'))}")
        check("daemon: disabled without a fault after disable",
              off is not None and off.get("state") == "disabled" and not off.get("faults"),
              f"{None if off is None else (off.get('state'), off.get('faults'))}")

    # report: SDO per node, sequences, timing (reported, not asserted)
    for n, v in views.items():
        rep.append(f"== node {n}")
        rep.append("  NMT: " + ", ".join(f"{NMT_NAMES.get(c, hex(c))}" for _, c in v.nmt))
        rep.append("  heartbeat: " + " → ".join(HB_NAMES.get(s, hex(s)) for _, s in collapse(v.heartbeats)))
        sizes = Counter((s["kind"], s.get("size"), s.get("segmented")) for s in v.sdo if s["result"] == "ok")
        rep.append(f"  SDO transfers (kind, bytes, segmented): {dict(sizes)}")
        for s in v.sdo:
            idx = "?" if s["index"] is None else f"0x{s['index']:04X}:{s['sub']:02X}"
            val = s["value"]
            val = f"0x{val:X} ({val})" if isinstance(val, int) else val
            rep.append(f"  {s['t']:.6f} SDO {s['kind']:5} {idx} = {val} {s['result']}")
        rep.append("  controlword: " + " ".join(f"0x{c:04X}" for _, c in collapse(v.cw)))
        rep.append("  statusword: " + " → ".join(f"{s}" for _, s in collapse([(t, power_state(x)) for t, x in v.status])))
        rep.append(f"  TPDOs per COB-ID: { {hex(k): c for k, c in v.tpdo_counts.items()} }")
    if len(syncs) > 2:
        dt = sorted(b - a for a, b in zip(syncs, syncs[1:]))
        q = lambda p: dt[min(len(dt) - 1, int(p * len(dt)))] * 1e3
        rep.append(f"SYNC: {len(syncs)} frames, interval p50 {q(0.5):.2f} ms p99 {q(0.99):.2f} ms max {dt[-1] * 1e3:.1f} ms (TCG, reported)")
        lat = []
        tp = sorted(t for v in views.values() for t, _ in v.status)
        import bisect
        for s in syncs:
            i = bisect.bisect_left(tp, s)
            if i < len(tp) and tp[i] - s < 0.1:
                lat.append(tp[i] - s)
        lat.sort()
        if lat:
            rep.append(f"first TPDO after SYNC: p50 {lat[len(lat) // 2] * 1e3:.2f} ms p99 {lat[int(0.99 * len(lat))] * 1e3:.2f} ms (TCG, reported)")
    return results, rep


def read_events(path):
    ev = {}
    with open(path) as f:
        for line in f:
            parts = line.split()
            if len(parts) == 2:
                ev.setdefault(parts[0], float(parts[1]))
    return ev


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("candump")
    ap.add_argument("--eds", required=True)
    ap.add_argument("--events", required=True)
    ap.add_argument("--status-dir")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--report")
    args = ap.parse_args()
    frames = load_frames(args.candump)
    results, rep = run(frames, read_events(args.events), args.eds, args.nodes, args.status_dir)
    lines = [f"decode: {len(frames)} frames from {args.candump} (python-can {can.__version__} LogReader, "
             f"canopen {canopen.__version__} object dictionary and PDO maps)"]
    lines += [f"{'ok  ' if ok else 'FAIL'} {name}: {detail}" for name, ok, detail in results]
    lines += rep
    text = "\n".join(lines) + "\n"
    if args.report:
        with open(args.report, "w") as f:
            f.write(text)
    failed = [r for r in results if not r[1]]
    for line in lines[: 1 + len(results)]:
        print(line)
    print(f"decode: {len(results) - len(failed)} of {len(results)} checks passed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
