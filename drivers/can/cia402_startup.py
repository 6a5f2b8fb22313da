"""CiA 402 start-up and shutdown of one drive, over SDO: the jobs the master runs for every node in parallel
(``retinject.drivers.can.sdo_client.run_jobs``).

- ``setup_node(nid)``: device type 0x1000 (profile 402), identity 0x1018 (``vendor_id`` / ``product_code`` when
  set), CSV support 0x6502, the PDO mapping (RPDO1 = controlword + target velocity, synchronous; TPDO1 =
  position + velocity actual, every SYNC; TPDO2 = statusword on change + event timer ``TPDO2_EVENT_MS``),
  heartbeat producer 0x1017 and consumer 0x1016 (on the master's heartbeat), SYNC period 0x1006, abort
  connection option 0x6007 = quick stop, quick-stop option 0x605A and deceleration 0x6085, mode 0x6060 = 9 (CSV),
  then ``enable``.
- ``enable(nid)``: fault reset when the drive is in FAULT (its 0x603F logged), then the 402 walk to OPERATION
  ENABLED; returns (statusword, position actual in counts).
- ``disable(nid)``: quick stop, the drive's watchdogs off, wait for standstill, disable voltage; returns the
  final ``DS402`` state.

Every failure raises ``Cia402StartupError`` naming the node, the object and what the drive answered.
"""
from __future__ import annotations

import logging
from typing import Callable

from retinject.vocab.cia402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_QUICK_STOP, CW_SHUTDOWN,
                                CW_SWITCH_ON, DS402, MODE_CSV, SUPPORTS_CSV, state_of_statusword)
from retinject.drivers.can.master_params import CanMasterParams
from retinject.drivers.can.sdo_client import Cia402StartupError, sdo_read, sdo_write

log = logging.getLogger("retinject.drivers.can.cia402_master")

TPDO2_EVENT_MS = 100  # statusword TPDO event timer (it is also sent on every change)


class DriveJobs:
    """The start-up / shutdown jobs for the master's drives. ``p``: its parameters; ``now_s()``: the clock of
    the timeouts (s)."""

    def __init__(self, p: CanMasterParams, now_s: Callable[[], float]) -> None:
        self.p = p
        self.now_s = now_s

    def wait_state(self, nid: int, want: DS402, step: str):
        timeout = self.p.startup_timeout_s
        t_end = self.now_s() + timeout
        while True:
            sw = yield from sdo_read(nid, 0x6041, 0, "<H", "statusword")
            st = state_of_statusword(sw)
            if st is want:
                return sw
            if st in (DS402.FAULT, DS402.FAULT_REACTION_ACTIVE) and want is not DS402.FAULT:
                code = yield from sdo_read(nid, 0x603F, 0, "<H", "error code", missing_ok=True)
                raise Cia402StartupError(f"node {nid}: {step}: statusword 0x6041 = 0x{sw:04X} ({st.name}), "
                                         f"error code 0x603F = 0x{(code or 0):04X}, expected {want.name}")
            if self.now_s() > t_end:
                raise Cia402StartupError(f"node {nid}: {step}: statusword 0x6041 = 0x{sw:04X} ({st.name}) after "
                                         f"{timeout:g} s, expected {want.name}")
            yield ("sleep", 0.001)

    def enable(self, nid: int):
        """Fault reset if needed, then the 402 walk to OPERATION ENABLED (all over SDO)."""
        W = sdo_write
        sw = yield from sdo_read(nid, 0x6041, 0, "<H", "statusword")
        st = state_of_statusword(sw)
        if st is DS402.FAULT_REACTION_ACTIVE:
            sw = yield from self.wait_state(nid, DS402.FAULT, "waiting for the fault reaction to end")
            st = DS402.FAULT
        if st is DS402.FAULT:
            code = yield from sdo_read(nid, 0x603F, 0, "<H", "error code", missing_ok=True)
            log.warning("node %d: in FAULT at start-up, error code 0x603F = 0x%04X; fault reset", nid, code or 0)
            yield from W(nid, 0x6040, 0, "<H", 0x00, "controlword")
            yield from W(nid, 0x6040, 0, "<H", CW_FAULT_RESET, "controlword (fault reset)")
            t_end = self.now_s() + self.p.startup_timeout_s
            while True:
                sw = yield from sdo_read(nid, 0x6041, 0, "<H", "statusword")
                st = state_of_statusword(sw)
                if st is not DS402.FAULT:
                    break
                if self.now_s() > t_end:
                    raise Cia402StartupError(f"node {nid}: fault reset: still FAULT (statusword 0x6041 = 0x{sw:04X}, "
                                             f"error code 0x603F = 0x{(code or 0):04X})")
                yield ("sleep", 0.001)
        yield from W(nid, 0x60FF, 0, "<i", 0, "target velocity")
        if st is DS402.QUICK_STOP_ACTIVE or st is DS402.OPERATION_ENABLED:
            yield from W(nid, 0x6040, 0, "<H", CW_DISABLE_VOLTAGE, "controlword (disable voltage)")
            yield from self.wait_state(nid, DS402.SWITCH_ON_DISABLED, "disable voltage")
        yield from W(nid, 0x6040, 0, "<H", CW_SHUTDOWN, "controlword (shutdown)")
        yield from self.wait_state(nid, DS402.READY_TO_SWITCH_ON, "shutdown -> READY TO SWITCH ON")
        yield from W(nid, 0x6040, 0, "<H", CW_SWITCH_ON, "controlword (switch on)")
        yield from self.wait_state(nid, DS402.SWITCHED_ON, "switch on -> SWITCHED ON")
        yield from W(nid, 0x6040, 0, "<H", CW_ENABLE_OPERATION, "controlword (enable operation)")
        sw = yield from self.wait_state(nid, DS402.OPERATION_ENABLED, "enable operation -> OPERATION ENABLED")
        pos = yield from sdo_read(nid, 0x6064, 0, "<i", "position actual value")
        return sw, pos

    def setup_node(self, nid: int):
        c = r = self.p
        W, R = sdo_write, sdo_read
        dev = yield from R(nid, 0x1000, 0, "<I", "device type")
        if dev & 0xFFFF != 402:
            raise Cia402StartupError(f"node {nid}: device type 0x1000 = 0x{dev:08X} (profile {dev & 0xFFFF}), "
                                     "expected a CiA 402 drive (profile 402)")
        ident = []
        for sub, name in ((1, "vendor-ID"), (2, "product code"), (3, "revision"), (4, "serial number")):
            ident.append((yield from R(nid, 0x1018, sub, "<I", f"identity {name}", missing_ok=sub > 1)))
        for want, got, name, sub in ((c.vendor_id, ident[0], "vendor-ID", 1), (c.product_code, ident[1], "product code", 2)):
            if want and got != want:
                raise Cia402StartupError(f"node {nid}: identity 0x1018:{sub} ({name}) = 0x{got or 0:08X}, "
                                         f"expected 0x{want:08X} (can.{'vendor_id' if sub == 1 else 'product_code'})")
        name = yield from R(nid, 0x1008, 0, None, "device name", missing_ok=True)
        log.info("node %d: %s vendor 0x%08X product 0x%08X rev 0x%08X serial 0x%08X", nid,
                 (name or b"?").decode("latin-1", "replace"), *(x or 0 for x in ident))
        modes = yield from R(nid, 0x6502, 0, "<I", "supported drive modes", missing_ok=True)
        if modes is not None and not modes & SUPPORTS_CSV:
            raise Cia402StartupError(f"node {nid}: supported drive modes 0x6502 = 0x{modes:08X} lacks cyclic "
                                     "synchronous velocity (bit 8)")
        # PDO mapping: disable, clear, map, set type, enable
        off = 0x80000000
        pdos = [  # (comm index, map index, cob, transmission type, entries, event timer ms)
            (0x1400, 0x1600, 0x200 + nid, 1, [0x60400010, 0x60FF0020], None),
            (0x1800, 0x1A00, 0x180 + nid, 1, [0x60640020, 0x606C0020], None),
            (0x1801, 0x1A01, 0x280 + nid, 255, [0x60410010], TPDO2_EVENT_MS),
        ]
        for com in (0x1401, 0x1402, 0x1403, 0x1802, 0x1803):
            cob = yield from R(nid, com, 1, "<I", "PDO COB-ID", missing_ok=True)
            if cob is not None and not cob & off:
                yield from W(nid, com, 1, "<I", cob | off, "PDO COB-ID (disable)")
        for com, mp, cob, tt, entries, ev in pdos:
            yield from W(nid, com, 1, "<I", cob | off, "PDO COB-ID (disable)")
            yield from W(nid, mp, 0, "<B", 0, "PDO mapping count")
            for j, e in enumerate(entries, 1):
                yield from W(nid, mp, j, "<I", e, f"PDO mapping entry {j}")
            yield from W(nid, mp, 0, "<B", len(entries), "PDO mapping count")
            yield from W(nid, com, 2, "<B", tt, "PDO transmission type")
            if ev is not None:
                yield from W(nid, com, 3, "<H", 10, "TPDO inhibit time (100 us)")
                yield from W(nid, com, 5, "<H", ev, "TPDO event timer (ms)")
            yield from W(nid, com, 1, "<I", cob, "PDO COB-ID (enable)")
        yield from W(nid, 0x1017, 0, "<H", c.heartbeat_producer_ms, "producer heartbeat time")
        yield from W(nid, 0x1016, 1, "<I", (c.master_node_id << 16) | c.heartbeat_consumer_ms, "consumer heartbeat time")
        if c.sync_producer:
            yield from W(nid, 0x1006, 0, "<I", int(round(1e6 / c.rate_hz)), "communication cycle period (us)")
        yield from W(nid, 0x6007, 0, "<h", 3, "abort connection option code (quick stop)")
        yield from W(nid, 0x605A, 0, "<h", c.quick_stop_option, "quick stop option code")
        yield from W(nid, 0x6085, 0, "<I", int(round(r.quick_stop_decel * c.counts_per_m)), "quick stop deceleration")
        yield from W(nid, 0x6060, 0, "<b", MODE_CSV, "modes of operation (CSV)")
        t_end = self.now_s() + c.startup_timeout_s
        while True:
            mode = yield from R(nid, 0x6061, 0, "<b", "modes of operation display")
            if mode == MODE_CSV:
                break
            if self.now_s() > t_end:
                raise Cia402StartupError(f"node {nid}: modes of operation display 0x6061 = {mode}, expected 9 (CSV)")
            yield ("sleep", 0.001)
        return (yield from self.enable(nid))

    def disable(self, nid: int):
        W, R = sdo_write, sdo_read
        sw = yield from R(nid, 0x6041, 0, "<H", "statusword")
        st = state_of_statusword(sw)
        if st is DS402.OPERATION_ENABLED:
            yield from W(nid, 0x6040, 0, "<H", CW_QUICK_STOP, "controlword (quick stop)")
        # the master stops cycling now: switch the drive's watchdogs off so that they do not fire
        yield from W(nid, 0x1016, 1, "<I", 0, "consumer heartbeat time (off)")
        if self.p.sync_producer:
            yield from W(nid, 0x1006, 0, "<I", 0, "communication cycle period (off)")
        t_end = self.now_s() + min(2.0, self.p.startup_timeout_s)
        while self.now_s() < t_end:
            vel = yield from R(nid, 0x606C, 0, "<i", "velocity actual value")
            if abs(vel) <= 1:
                break
            yield ("sleep", 0.002)
        yield from W(nid, 0x6040, 0, "<H", CW_DISABLE_VOLTAGE, "controlword (disable voltage)")
        sw = yield from R(nid, 0x6041, 0, "<H", "statusword")
        st = state_of_statusword(sw)
        if st not in (DS402.SWITCH_ON_DISABLED, DS402.FAULT, DS402.NOT_READY):
            raise Cia402StartupError(f"node {nid}: shutdown: statusword 0x6041 = 0x{sw:04X} ({st.name}) after "
                                     "disable voltage, expected SWITCH ON DISABLED")
        return st
