#!/usr/bin/env python3
"""CiA 402 servo drives built on the independent `canopen` Python package (not hiprehab code).

One `canopen.LocalNode` per node id on one python-can `socketcan` bus, each with the object
dictionary of `drive.eds`. What the package provides is used as it is: the SDO server
(`LocalNode.sdo`, expedited and segmented), the object dictionary and its data store, the NMT
slave and its heartbeat producer (`0x1017`, python-can's cyclic send), the PDO maps
(`PdoMap.read` builds them from what the master wrote over SDO), the EMCY producer. What this
file adds is what a drive's firmware adds on top of a CANopen stack:

* CiA 301 NMT reset: the package's NmtSlave changes state on a received reset but sends no
  boot-up message and never enters Pre-operational by itself; here a reset node / reset
  communication restores the object dictionary's defaults and then uses the package's own
  `NmtSlave.send_command` for the boot-up message and Pre-operational (tests/vm/README.md).
* SDO write checks the package leaves to the application: mode of operation (only cyclic
  synchronous torque, 10), PDO mapping entries (object exists, may be mapped in that direction,
  length matches; the dummy types of `[DummyUsage]`), mapping changed while the PDO is valid or
  its count is non-zero, a mapping over 64 bits — with CiA 301's abort codes.
* PDO configuration applied at NMT start, read back from the data store with `PdoMap.read()`:
  the RPDO is decoded by the package through the mapping the master wrote, and every TPDO is
  filled through its mapping — nothing here knows which objects motor-io maps.
* The CiA 402 power state machine driven by the controlword of the RPDO; cyclic synchronous
  torque on a motor + load model of its own (motor-side inertia and viscous damping, torque =
  target torque 0x6071 · rated torque 0x6076, only in Operation enabled, clamped to 0x6072),
  latched at each SYNC for the period that follows (until 2026-12-18 the model ran the interval
  before a SYNC on the target received during it: a drive a period ahead of any real one).
* On every SYNC each TPDO whose transmission type divides the SYNC count (type 1 every SYNC).
* Deadline monitoring of the RPDO (`0x1400:05`) and the heartbeat consumer (`0x1016:01`) while in
  Operation enabled, acting per `0x6007` (1: fault, EMCY 0x8250 / 0x8130).

Everything the drives saw and did goes to --log (one line per event; the TPDO and RPDO contents
are not logged per cycle).

  drive.py --iface vcan0 --eds drive.eds --nodes 1 2 3 --log drive.log
"""

import argparse
import math
import signal
import struct
import sys
import threading
import time

import can  # noqa: F401  (python-can: the socketcan interface)
import canopen
from canopen import objectdictionary as odmod
from canopen.sdo import SdoAbortedError

# CiA 402 statuswords (remote bit 9 set; voltage enabled bit 4 from Ready to switch on on).
SW = {
    "switch_on_disabled": 0x0240,
    "ready_to_switch_on": 0x0231,
    "switched_on": 0x0233,
    "operation_enabled": 0x0237,
    "quick_stop_active": 0x0217,
    "fault_reaction_active": 0x021F,
    "fault": 0x0218,
}
CST = 10
# Motor and load: the VM config's motor (k_t = 0.0248 N·m/A), rotor 1.2e-6 kg·m² plus a joint
# inertia of 0.05 kg·m² through a 100:1 gear, viscous damping at the motor shaft.
INERTIA_KG_M2 = 1.2e-6 + 0.05 / 100.0**2
DAMPING_NM_S = 2e-5
COUNTS_PER_REV = 4 * 2000           # 2000-line encoder, quadrature
QUICK_STOP_NM_S = 2e-3              # quick stop: braking torque per rad/s until still
STILL_RAD_S = 0.05


class Drive:
    def __init__(self, network, node_id, eds, log):
        self.log = log
        self.id = node_id
        self.node = canopen.LocalNode(node_id, eds)
        network.add_node(self.node)
        self.network = network
        self.lock = threading.RLock()
        self.state = "switch_on_disabled"
        self.prev_cw = 0
        self.error_code = 0
        self.error_register = 0
        self.theta = 0.0         # motor shaft, rad
        self.omega = 0.0         # rad/s
        self.torque_nm = 0.0
        self.last_model_t = time.monotonic()
        self.last_rpdo_t = None
        self.last_master_hb_t = None
        self.syncs = 0
        self.rpdos = 0
        self.tpdos = 0
        self.pdo_subscribed = []
        self.values = {}
        self.node.add_read_callback(self.on_read)
        self.node.add_write_callback(self.on_write)
        # after the package's own NMT handler (LocalNode.associate_network subscribed it first)
        network.subscribe(0x000, self.on_nmt)

    # ---------------------------------------------------------------- object dictionary
    def value(self, index, sub=0):
        """The current value of an object: the data store (what was written) or the EDS default."""
        return self.node.sdo[index].raw if sub == 0 and not self.is_compound(index) \
            else self.node.sdo[index][sub].raw

    def is_compound(self, index):
        return not isinstance(self.node.object_dictionary[index], odmod.ODVariable)

    def live(self, index, sub):
        """Objects the drive computes (statusword, actual values, errors)."""
        with self.lock:
            if index == 0x6041:
                return SW[self.state]
            if index == 0x6064:
                return int(round(self.theta * COUNTS_PER_REV / (2 * math.pi)))
            if index == 0x606C:
                return int(round(self.omega * COUNTS_PER_REV / (2 * math.pi)))
            if index in (0x6077, 0x6078):
                rated = self.rated_torque_nm()
                return max(-32768, min(32767, int(round(self.torque_nm / rated * 1000)))) if rated else 0
            if index == 0x6061:
                return self.stored(0x6060, 0, 0)
            if index == 0x603F:
                return self.error_code
            if index == 0x1001:
                return self.error_register
        return None

    def stored(self, index, sub, default):
        """A value the master wrote (SDO or RPDO), else `default`; kept decoded in `self.values`
        (the package's data store holds the same bytes) so the cycle decodes nothing."""
        return self.values.get((index, sub), default)

    def on_read(self, index, subindex, od, **_):
        return self.live(index, subindex)

    def od_var(self, index, sub):
        obj = self.node.object_dictionary[index]
        return obj if isinstance(obj, odmod.ODVariable) else obj[sub]

    def on_write(self, index, subindex, od, data, **_):
        """Called by the package's SDO server before it stores `data`; raising SdoAbortedError
        makes the package answer with that abort code."""
        value = od.decode_raw(data)
        self.log(f"node {self.id} SDO write 0x{index:04X}:{subindex:02X} = {value!r} ({data.hex()})")
        if index == 0x6060 and value != CST:
            raise SdoAbortedError(0x06090030)
        if 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
            com = index - 0x200
            if self.value(com, 1) & 0x8000_0000 == 0:
                raise SdoAbortedError(0x08000022)      # the PDO is valid
            if subindex >= 1:
                if self.value(index, 0) != 0:
                    raise SdoAbortedError(0x08000022)  # count non-zero
                self.check_mapping(value, rx=index < 0x1A00)
            else:
                bits = sum(self.value(index, s) & 0xFF for s in range(1, value + 1)) if value <= 8 else 999
                if value > 8 or bits > 64:
                    raise SdoAbortedError(0x06040042)
        self.values[(index, subindex)] = value
        if index == 0x6040:
            self.on_controlword(value)
        if subindex == 1 and (0x1400 <= index <= 0x15FF or 0x1800 <= index <= 0x19FF):
            # A PDO's COB-ID: valid → its configuration takes effect now (CiA 301), read by the
            # package from the data store, which gets the value first (the package stores it
            # after this callback again, the same bytes).
            self.node.data_store.setdefault(index, {})[subindex] = bytes(data)
            rx = index < 0x1800
            self.configure_pdo(rx, index - (0x1400 if rx else 0x1800) + 1)

    def check_mapping(self, entry, rx):
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if entry == 0:
            return
        try:
            var = self.od_var(index, sub)
        except KeyError:
            raise SdoAbortedError(0x06040041)
        if index < 0x20:       # a dummy of [DummyUsage]
            if len(var) != bits:
                raise SdoAbortedError(0x06040041)
            return
        if not var.pdo_mappable or len(var) != bits:
            raise SdoAbortedError(0x06040041)
        if rx and not var.writable:
            raise SdoAbortedError(0x06040041)

    # ------------------------------------------------------------------------------ NMT
    def on_nmt(self, can_id, data, timestamp):
        if len(data) < 2:
            return
        cmd, target = data[0], data[1]
        if target not in (0, self.id):
            return
        nmt = self.node.nmt
        if cmd in (0x81, 0x82):
            with self.lock:
                self.unsubscribe_pdos()
                if cmd == 0x81:
                    self.node.data_store.clear()          # every object back to its default
                    self.values.clear()
                else:
                    for i in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                        del self.node.data_store[i]
                    self.values = {k: v for k, v in self.values.items() if not 0x1000 <= k[0] <= 0x1FFF}
                nmt.stop_heartbeat()
                self.state = "switch_on_disabled"
                self.error_code = self.error_register = 0
                self.last_rpdo_t = self.last_master_hb_t = None
            nmt.send_command(cmd)        # the package: state Initialising, boot-up message
            nmt.send_command(0x80)       # the package: Pre-operational, heartbeat per 0x1017
            self.log(f"node {self.id} NMT {'reset node' if cmd == 0x81 else 'reset communication'}: boot-up sent, {nmt.state}")
        elif cmd == 0x01:
            with self.lock:
                self.syncs = 0
            self.log(f"node {self.id} NMT start: {nmt.state}")
        else:
            with self.lock:
                self.unsubscribe_pdos()
            self.log(f"node {self.id} NMT command 0x{cmd:02X}: {nmt.state}")

    def unsubscribe_pdos(self):
        for cob, cb in self.pdo_subscribed:
            try:
                self.network.unsubscribe(cob, cb)
            except (KeyError, ValueError):
                pass
        self.pdo_subscribed = []
        for maps in (self.node.rpdo.map, self.node.tpdo.map):
            for m in maps.values():
                m.enabled = False

    def configure_pdo(self, rx, n):
        """PDO `n` as the master configured it: `PdoMap.read()` of the package, from the data
        store (COB-ID, transmission type, deadline/event timer, mapping)."""
        maps = self.node.rpdo.map if rx else self.node.tpdo.map
        m = maps[n]
        for cob, cb in [x for x in self.pdo_subscribed if x[1] == m.on_message]:
            try:
                self.network.unsubscribe(cob, cb)
            except (KeyError, ValueError):
                pass
            self.pdo_subscribed.remove((cob, cb))
        m.read()                                 # subscribes the map's on_message when valid
        if m.enabled:
            self.pdo_subscribed.append((m.cob_id, m.on_message))
            if rx and self.on_rpdo not in m.callbacks:
                m.add_callback(self.on_rpdo)
        entries = ", ".join(f"0x{v.index:04X}:{v.subindex:02X}/{v.length}" for v in m.map)
        self.log(f"node {self.id} {'RPDO' if rx else 'TPDO'}{n}: {'valid' if m.enabled else 'invalid'} "
                 f"COB-ID 0x{m.cob_id:03X} type {m.trans_type} "
                 f"event/deadline {m.event_timer} [{entries}]")

    # ------------------------------------------------------------------------- PDOs
    def on_rpdo(self, pdo_map):
        if self.node.nmt.state != "OPERATIONAL":
            return
        with self.lock:
            self.rpdos += 1
            self.last_rpdo_t = time.monotonic()
            for var in pdo_map.map:
                if var.index < 0x20 or not var.length:
                    continue                     # a dummy entry: its bits belong to others
                value = var.raw                  # the package decodes it through the mapping
                self.values[(var.index, var.subindex)] = value
                if var.index == 0x6040:
                    self.on_controlword(value)

    def on_sync(self, now):
        if self.node.nmt.state != "OPERATIONAL":
            return
        with self.lock:
            self.update_model(now)
            self.watchdogs(now)
            self.syncs += 1
            for m in self.node.tpdo.map.values():
                if not m.enabled or not m.trans_type or m.trans_type > 240:
                    continue
                if self.syncs % m.trans_type:
                    continue
                for var in m.map:
                    if var.index < 0x20 or not var.length:
                        continue
                    v = self.live(var.index, var.subindex)
                    # the package's encoding at the offset of the master's mapping (byte-aligned
                    # entries; PdoVariable.raw does the same plus a debug line per entry)
                    raw = var.od.encode_raw(v) if v is not None else self.node.get_data(var.index, var.subindex)
                    off = var.offset // 8
                    m.data[off:off + len(raw)] = raw
                m.transmit()
                self.tpdos += 1

    # ----------------------------------------------------------------- CiA 402, model
    def on_controlword(self, cw):
        prev, self.prev_cw = self.prev_cw, cw
        s = self.state
        if s == "fault":
            if cw & 0x80 and not prev & 0x80:
                self.set_state("switch_on_disabled", f"fault reset (controlword 0x{cw:04X})")
                self.error_code = self.error_register = 0
                self.node.emcy.send(0x0000, 0)
            return
        if s == "fault_reaction_active":
            return
        if cw & 0x80:
            return                               # fault reset outside Fault: no command
        if cw & 0x02 == 0:                       # disable voltage
            if s != "switch_on_disabled":
                self.set_state("switch_on_disabled", f"disable voltage (0x{cw:04X})")
            return
        if cw & 0x06 == 0x02:                    # quick stop
            if s == "operation_enabled":
                self.set_state("quick_stop_active", f"quick stop (0x{cw:04X})")
            elif s in ("ready_to_switch_on", "switched_on"):
                self.set_state("switch_on_disabled", f"quick stop (0x{cw:04X})")
            return
        if s == "quick_stop_active":
            return
        if cw & 0x0F == 0x06:                    # shutdown
            if s in ("switch_on_disabled", "switched_on", "operation_enabled"):
                self.set_state("ready_to_switch_on", f"shutdown (0x{cw:04X})")
        elif cw & 0x0F == 0x07:                  # switch on / disable operation
            if s in ("ready_to_switch_on", "operation_enabled"):
                self.set_state("switched_on", f"switch on (0x{cw:04X})")
        elif cw & 0x0F == 0x0F:                  # enable operation
            if s == "ready_to_switch_on":
                self.set_state("switched_on", f"switch on + enable operation (0x{cw:04X})")
            elif s == "switched_on":
                if self.stored(0x6060, 0, 0) != CST:
                    return
                self.set_state("operation_enabled", f"enable operation (0x{cw:04X})")

    def set_state(self, new, why):
        self.log(f"node {self.id} CiA 402 {self.state} -> {new}: {why}")
        self.state = new

    def fault(self, code, why):
        if self.state in ("fault", "fault_reaction_active"):
            return
        self.error_code, self.error_register = code, 0x11
        self.set_state("fault_reaction_active", why)
        self.node.emcy.send(code, self.error_register)
        self.set_state("fault", "fault reaction done (output off)")

    def watchdogs(self, now):
        if self.state != "operation_enabled":
            return
        option = self.stored(0x6007, 0, 1)
        deadline_ms = self.stored(0x1400, 5, 0)
        if deadline_ms and self.last_rpdo_t is not None and (now - self.last_rpdo_t) * 1e3 > deadline_ms:
            if option == 1:
                self.fault(0x8250, f"RPDO deadline {deadline_ms} ms missed ({(now - self.last_rpdo_t) * 1e3:.0f} ms)")
        consumer = self.stored(0x1016, 1, 0)
        hb_ms = consumer & 0xFFFF
        if hb_ms and self.last_master_hb_t is not None and (now - self.last_master_hb_t) * 1e3 > hb_ms:
            if option == 1:
                self.fault(0x8130, f"heartbeat of node {(consumer >> 16) & 0x7F} lost ({(now - self.last_master_hb_t) * 1e3:.0f} ms)")

    def on_heartbeat(self, node_id, now):
        consumer = self.stored(0x1016, 1, 0)
        if consumer and (consumer >> 16) & 0x7F == node_id:
            self.last_master_hb_t = now

    def rated_torque_nm(self):
        return self.stored(0x6076, 0, self.node.object_dictionary[0x6076].default) / 1000.0

    def update_model(self, now):
        """Called at each SYNC: runs the motor over the interval since the last SYNC on the torque
        latched then, and latches the target received since for the interval that starts now
        (CiA 402 cyclic synchronous modes: a synchronous RPDO's target takes effect at the SYNC
        after it, for the period that follows; the position answered is the one at this SYNC)."""
        dt = min(max(now - self.last_model_t, 0.0), 0.05)
        self.last_model_t = now
        rated = self.rated_torque_nm()
        if self.state == "operation_enabled" and self.stored(0x6060, 0, 0) == CST:
            tau = self.torque_nm                 # latched at the last SYNC
        elif self.state == "quick_stop_active":
            tau = -QUICK_STOP_NM_S * self.omega
            if abs(self.omega) < STILL_RAD_S:
                self.set_state("switch_on_disabled", "quick stop: motor still")
                tau = 0.0
        else:
            tau = 0.0                            # disabled: the torque is off at once
        # J ω' = τ − b ω, exact over dt
        w_inf = tau / DAMPING_NM_S
        a = math.exp(-DAMPING_NM_S * dt / INERTIA_KG_M2)
        w0 = self.omega
        self.omega = w_inf + (w0 - w_inf) * a
        self.theta += w_inf * dt + (w0 - w_inf) * (1 - a) * INERTIA_KG_M2 / DAMPING_NM_S
        if self.state == "operation_enabled" and self.stored(0x6060, 0, 0) == CST:
            limit = self.stored(0x6072, 0, self.node.object_dictionary[0x6072].default)
            permille = max(-limit, min(limit, self.stored(0x6071, 0, 0)))
            self.torque_nm = permille * rated / 1000.0
        else:
            self.torque_nm = tau


def attach(network, nodes, eds, log):
    """Drives `nodes` on `network`: SYNC and heartbeat wiring, then power-on (boot-up and
    Pre-operational through the package's NMT slave)."""
    drives = [Drive(network, n, eds, log) for n in nodes]

    def on_sync(can_id, data, timestamp):
        now = time.monotonic()
        for d in drives:
            d.on_sync(now)

    def on_heartbeat(can_id, data, timestamp):
        now = time.monotonic()
        for d in drives:
            d.on_heartbeat(can_id - 0x700, now)

    network.subscribe(0x080, on_sync)
    for hb in range(0x701, 0x780):
        if hb - 0x700 not in nodes:
            network.subscribe(hb, on_heartbeat)
    for d in drives:
        d.node.nmt.send_command(0x81)
        d.node.nmt.send_command(0x80)
        log(f"node {d.id} powered on: canopen {canopen.__version__}, python-can {can.__version__}, "
            f"{d.node.nmt.state}")
    return drives


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iface", default="vcan0")
    ap.add_argument("--interface", default="socketcan", help="python-can interface (virtual: tests)")
    ap.add_argument("--eds", required=True)
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--log", default="-")
    args = ap.parse_args()
    out = sys.stdout if args.log == "-" else open(args.log, "a", buffering=1)
    t0 = time.monotonic()
    log_lock = threading.Lock()

    def log(msg):
        with log_lock:
            out.write(f"{time.time():.6f} +{time.monotonic() - t0:9.3f} {msg}\n")

    network = canopen.Network()
    network.connect(interface=args.interface, channel=args.iface)
    drives = attach(network, args.nodes, args.eds, log)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    # the watchdogs also run without SYNCs (a silent master)
    while not stop.wait(0.01):
        now = time.monotonic()
        for d in drives:
            with d.lock:
                if d.node.nmt.state == "OPERATIONAL":
                    d.watchdogs(now)
    for d in drives:
        log(f"node {d.id} summary: state {d.state}, NMT {d.node.nmt.state}, {d.syncs} SYNCs, "
            f"{d.rpdos} RPDOs, {d.tpdos} TPDOs sent, error code 0x{d.error_code:04X}")
        d.node.nmt.stop_heartbeat()
    network.disconnect()


if __name__ == "__main__":
    main()
