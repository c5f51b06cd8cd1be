#!/usr/bin/env python3
"""Interop finding, reproduced on the host (python-can's in-process `virtual` bus, no VM):
motor-io's leg RPDO maps 16-bit dummy entries (0x00030010, CiA 301 §7.4.7.1) at the other
slots' torques (docs/PROTOCOL.md §9.1). The canopen package's SDO server stores such a mapping
write without checking it, and `PdoMap.read()` knows a dummy only if the EDS declares it in
[DummyUsage]; otherwise it drops the entry (a logged warning) and the next object moves up by
16 bits, so the drive of slot 1 or 2 silently takes slot 0's torque.

This script shows both: the bare package with drive.eds minus [DummyUsage] (wrong torque, no
abort), and drive.py's checked mapping (abort 0x06040041 at the write, as motor-io expects of a
drive that cannot map dummies). Exit 0 when both behave as stated.

  PYTHONPATH=<canopen> test_dummy_mapping.py drive.eds
"""

import logging
import os
import struct
import sys
import tempfile

import canopen
from canopen.sdo import SdoAbortedError

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import drive  # noqa: E402

logging.basicConfig(level=logging.ERROR)
LEG_SLOT1 = [0x60400010, 0x00030010, 0x60710010, 0x00030010]


def configure(sdo):
    sdo.download(0x1400, 1, struct.pack("<I", 0x80000201))
    sdo.download(0x1600, 0, b"\x00")
    for k, e in enumerate(LEG_SLOT1):
        sdo.download(0x1600, k + 1, struct.pack("<I", e))
    sdo.download(0x1600, 0, b"\x04")
    sdo.download(0x1400, 1, struct.pack("<I", 0x201))


def main():
    eds = sys.argv[1]
    text = open(eds).read()
    start = text.index("[DummyUsage]")
    end = text.index("[", start + 1)
    no_dummy = text[:start] + text[end:]
    ok = True
    with tempfile.NamedTemporaryFile("w", suffix=".eds", delete=False) as f:
        f.write(no_dummy)
    # 1. the bare package, EDS without [DummyUsage]
    node = canopen.LocalNode(2, f.name)
    canopen.Network().add_node(node)         # never connected: the map's subscription only
    configure(node.sdo)                      # LocalNode.sdo: the SDO server's local access
    node.rpdo.map[1].read()
    m = node.rpdo.map[1]
    m.data = bytearray(struct.pack("<Hhhh", 0x000F, 111, 222, 333))
    got = {v.index: v.raw for v in m.map}
    print(f"bare canopen {canopen.__version__}, no [DummyUsage]: mapping written without abort, "
          f"decoded {[(hex(v.index), v.offset, v.length) for v in m.map]}, target torque {got.get(0x6071)} "
          f"(slot 1 sent 222)")
    ok &= got.get(0x6071) == 111             # the finding: slot 0's value
    os.unlink(f.name)
    # 2. drive.py's checked mapping, the same EDS problem: refused at the write
    net = canopen.Network()
    net.connect(interface="virtual", channel="dummy-test")
    with tempfile.NamedTemporaryFile("w", suffix=".eds", delete=False) as f:
        f.write(no_dummy)
    d = drive.Drive(net, 2, f.name, lambda msg: None)
    try:
        configure(d.node.sdo)
        print("drive.py without [DummyUsage]: FAIL, the dummy mapping was accepted")
        ok = False
    except SdoAbortedError as e:
        print(f"drive.py without [DummyUsage]: the dummy entry refused with 0x{e.code:08X}")
        ok &= e.code == 0x06040041
    # 3. drive.py with drive.eds as committed: slot 1 gets its own torque
    d2 = drive.Drive(net, 3, eds, lambda msg: None)
    configure(d2.node.sdo)
    m = d2.node.rpdo.map[1]
    m.data = bytearray(struct.pack("<Hhhh", 0x000F, 111, 222, 333))
    got = {v.index: v.raw for v in m.map if v.index >= 0x20}
    print(f"drive.py with drive.eds ([DummyUsage] Dummy0003=1): target torque {got.get(0x6071)}")
    ok &= got.get(0x6071) == 222
    net.disconnect()
    os.unlink(f.name)
    print("test_dummy_mapping:", "ok" if ok else "FAIL")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
