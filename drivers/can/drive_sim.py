"""Simulated CiA 402 servo axes (cyclic synchronous velocity): the CANopen protocol side of the drive.

``SimDrive(node_id)`` is a pure device model (no threads, no clock of its own): feed it every bus frame with
``handle(msg, now_s)`` and call ``step(now_s)`` now and then (<= 1 ms apart for accurate timers); both return
the frames the drive transmits. ``now_s`` is any monotonic time in seconds (real or simulated).

What it models (object dictionary from ``retinject_drive.eds``, shipped next to this file):
- NMT slave (boot-up, pre-operational / operational / stopped, reset node / communication), heartbeat producer
  0x1017, heartbeat consumer 0x1016 (armed by the first heartbeat of the consumed node), SYNC watchdog when
  0x1006 (communication cycle period, us) is set: no SYNC for 10 periods (at least ``SYNC_WATCHDOG_MIN_S``).
  Loss of the master's heartbeat or SYNC: EMCY 0x8130 / 0x8700 and the reaction of 0x6007 (abort connection
  option code: 1 fault, 2 disable voltage, 3 quick stop; default 3), so a drive stops itself when the control
  process dies.
- SDO server (``retinject.drivers.can.sdo_server``): expedited and segmented upload/download, standard abort codes
  (0x06020000 no object, 0x06090011 no sub-index, 0x06010002 read only, 0x06090030..32 value range, 0x06070010
  length, 0x06040041/42/43 PDO mapping).
- 4 RPDOs / 4 TPDOs, configurable by SDO (0x1400/0x1600/0x1800/0x1A00; COB-ID bit 31 = not valid, mapping
  writable only while sub 0 is 0). Transmission types 0..240 synchronous (RPDO data act at the next SYNC, TPDOs
  sampled at every n-th SYNC), 254/255 event-driven (RPDO at once; TPDO on change, with inhibit time and event
  timer). Defaults: RPDO1 0x200+id = controlword 0x6040 + target velocity 0x60FF (6 bytes, type 1);
  TPDO1 0x180+id = position actual 0x6064 + velocity actual 0x606C (8 bytes, every SYNC); TPDO2 0x280+id =
  statusword 0x6041 (on change, event timer 100 ms). Statusword travels on change, not on every SYNC, because
  statusword + position + velocity (10 bytes) do not fit one classic frame and a second synchronous TPDO per
  axis would take the 500 Hz / 1 Mbit/s bus over 50 %.
- The drive's application, ``retinject.drivers.can.sim_axis.SimAxis`` (``drive.axis``): the CiA 402 state machine, CSV
  dynamics with its limits, fault reaction and the axis's faults. Mode 9 (CSV) only (0x6502); 0x6060 = other
  modes is refused (0x06090030). Short RPDO -> EMCY 0x8210 (PDO length error, no fault).
- Fault injection, as Python calls or by SDO to the simulation-only object 0x2F00 (so any process can inject
  into drives served elsewhere): sub 1 drop TPDOs, sub 2 stop heartbeat, sub 3 raise a fault with that EMCY code,
  sub 4 delay every outgoing frame (us), sub 5 position jump (counts), sub 6 go bus-off for that many ms (the
  drive neither sends nor hears; recovers with EMCY 0x8140), sub 7 ignore RPDOs, sub 8 stall (the drive accepts
  every command and reports OPERATION ENABLED but its axis does not move: a jammed or decoupled motor, velocity
  and position actual stay where they are; only the master's motion supervision can see it).

``DriveSimRunner(bus, drives)`` (``retinject.drivers.can.drive_runner``) serves drives on a python-can bus, in real time or
in lockstep (``poll_once(now_s)``); ``drive.position_counts`` (the encoder's reading, as 0x6064 reports it) /
``drive.position_m`` (where the motor really is) give the axis positions; they differ only after an injected
encoder glitch (``jump_position``).
"""
from __future__ import annotations

import logging
import struct
from collections import deque
from pathlib import Path

import can

from retinject.vocab.cia402 import (ABORT_HIGH, ABORT_LOW, ABORT_NOT_MAPPABLE, ABORT_PARAM_INCOMPATIBLE, ABORT_PDO_LENGTH,
                                ABORT_RANGE, COB_HEARTBEAT, COB_SDO_TX, DS402, EMCY_BUS_OFF_RECOVERED, EMCY_HEARTBEAT,
                                EMCY_PDO_LENGTH, EMCY_SYNC_LOST, MODE_CSV, NMT_BOOT, NMT_CMD_PREOP, NMT_CMD_RESET_COMM,
                                NMT_CMD_RESET_NODE, NMT_CMD_START, NMT_CMD_STOP, NMT_OPERATIONAL, NMT_PREOP,
                                NMT_STOPPED)
from retinject.drivers.can.sdo_server import ODVar, SdoServer, load_object_dictionary
from retinject.drivers.can.sim_axis import SimAxis

log = logging.getLogger(__name__)

DEFAULT_EDS = Path(__file__).with_name("retinject_drive.eds")

#: Shortest SYNC-loss window: 10 communication periods but never under 100 ms, so that a host pause of a
#: virtual CPU (milliseconds to ~20 ms on these KVM guests) is not taken for a dead master; the heartbeat
#: consumer (0x1016) is the second line.
SYNC_WATCHDOG_MIN_S = 0.100


class _Pdo:
    __slots__ = ("num", "cob", "ttype", "inhibit_s", "event_s", "mapping", "length", "sync_count",
                 "last_sent", "last_data", "pending")

    def __init__(self, num: int) -> None:
        self.num = num
        self.cob = None
        self.ttype = 255
        self.inhibit_s = 0.0
        self.event_s = 0.0
        self.mapping: list[ODVar] = []
        self.length = 0
        self.sync_count = 0
        self.last_sent = -1e30
        self.last_data = None
        self.pending = None


class SimDrive:
    """One simulated CiA 402 axis (see the module docstring). Units: counts, counts/s, counts/s^2, seconds.

    ``node_id`` 1..127; ``eds_path`` (default: the shipped EDS); ``counts_per_mm`` for ``position_m``;
    ``start_s`` the time of power-on (the boot-up frame is returned by the first ``step``).
    """

    def __init__(self, node_id: int, eds_path: str | Path | None = None, *, counts_per_mm: float = 10000.0,
                 start_s: float = 0.0) -> None:
        if not isinstance(node_id, int) or not 1 <= node_id <= 127:
            raise ValueError(f"CANopen node id must be 1..127, got {node_id!r}")
        if not counts_per_mm > 0:
            raise ValueError(f"counts_per_mm must be positive, got {counts_per_mm}")
        self.node_id = node_id
        self.counts_per_mm = float(counts_per_mm)
        path = Path(eds_path) if eds_path is not None else DEFAULT_EDS
        self._vars, self._objects = load_object_dictionary(path, node_id)
        for need in ((0x6040, 0), (0x6041, 0), (0x6060, 0), (0x6064, 0), (0x606C, 0), (0x60FF, 0), (0x1017, 0)):
            if need not in self._vars:
                raise ValueError(f"EDS {path} lacks object 0x{need[0]:04X} (needed by a CiA 402 CSV drive)")
        self.values: dict[tuple[int, int], object] = {}
        self._sdo = SdoServer(self._vars, self._objects, self.values, self._sdo_write, self._sdo_tx)
        self.axis = SimAxis(self.values, self._emcy, (0x1001, 0) in self._vars, t=start_s)
        self._out: list[can.Message] = []
        self._delayed: deque[tuple[float, can.Message]] = deque()
        self._power_on(start_s)

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def _power_on(self, now: float) -> None:
        for k, v in self._vars.items():
            self.values[k] = v.default
        # injected faults are cleared by a power cycle / NMT reset node
        self.drop_tpdo = False
        self.heartbeat_stopped = False
        self.ignore_rpdo = False
        self.delay_s = 0.0
        self.bus_off_until = -1.0
        self._delayed.clear()
        self._reset_comm_state(now)
        self.axis.reset()
        self.axis.sync_actuals()

    def _reset_comm_state(self, now: float) -> None:
        self.nmt = NMT_BOOT
        self._boot_pending = True
        self._sdo.reset()  # no segmented transfer in progress
        self._hb_next = now
        self._hb_consumer_last = None
        self._last_sync = None
        self._rpdos = [_Pdo(k) for k in range(4)]
        self._tpdos = [_Pdo(k) for k in range(4)]
        for k in range(4):
            self._parse_pdo(True, k)
            self._parse_pdo(False, k)
        self._errors: list[int] = []

    def _reset_node(self, now: float) -> None:
        ax = self.axis
        keep_pos, keep_vel = ax.pos, ax.vel
        self._power_on(now)
        ax.pos, ax.vel = keep_pos, keep_vel  # the motor does not teleport on a reset
        ax.sync_actuals()

    def _reset_comm(self, now: float) -> None:
        for k, v in self._vars.items():
            if 0x1000 <= k[0] < 0x2000:
                self.values[k] = v.default
        self._reset_comm_state(now)

    # ---- public model API (the axis's state, read through the drive) ---------------------------------------
    state = property(lambda self: self.axis.state, doc="CiA 402 power state (``DS402``)")
    pos = property(lambda self: self.axis.pos, doc="where the motor is, counts")
    vel = property(lambda self: self.axis.vel, doc="velocity actual, counts/s")
    stalled = property(lambda self: self.axis.stalled, lambda self, v: setattr(self.axis, "stalled", bool(v)),
                       doc="injected stall: commands accepted, the axis stands still")
    encoder_offset = property(lambda self: self.axis.encoder_offset, doc="injected encoder glitch, counts")
    statusword = property(lambda self: self.axis.statusword, doc="statusword 0x6041")

    @property
    def position_counts(self) -> float:
        """The encoder's reading (what 0x6064 reports; includes an injected glitch), counts."""
        return self.axis.pos + self.axis.encoder_offset

    @property
    def velocity_counts_s(self) -> float:
        return self.axis.vel

    @property
    def position_m(self) -> float:
        """Where the motor really is (m): the simulated world places the needle from this."""
        return self.axis.pos / (self.counts_per_mm * 1e3)

    def handle(self, msg: can.Message, now_s: float) -> list[can.Message]:
        """Process one received frame at ``now_s``; returns the frames to transmit. Never raises on bad frames."""
        if now_s < self.bus_off_until:
            return []
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return self._flush(now_s)
        cob = msg.arbitration_id
        data = msg.data if msg.data is not None else b""
        nid = self.node_id
        if cob == 0:
            self._nmt(data, now_s)
        elif cob == 0x600 + nid:
            if self.nmt in (NMT_PREOP, NMT_OPERATIONAL):
                self._sdo.request(bytes(data))
        elif cob == (self.values.get((0x1005, 0), 0x80) & 0x7FF):
            self._on_sync(now_s)
        elif (cob & 0x780) == COB_HEARTBEAT:
            self._on_heartbeat(cob & 0x7F, data, now_s)
        elif self.nmt == NMT_OPERATIONAL and not self.ignore_rpdo:
            for p in self._rpdos:
                if p.cob == cob:
                    self._on_rpdo(p, bytes(data), now_s)
                    break
        return self._flush(now_s)

    def step(self, now_s: float) -> list[can.Message]:
        """Advance dynamics and timers to ``now_s``; returns the frames to transmit."""
        if self.bus_off_until >= 0 and now_s >= self.bus_off_until:
            self.bus_off_until = -1.0
            self._hb_consumer_last = None  # re-arm on the next heartbeat
            self._last_sync = None
            self._emcy(EMCY_BUS_OFF_RECOVERED)
        if now_s < self.bus_off_until:
            self.axis.advance(now_s)
            # the firmware's timers run on while the CAN controller is off the bus: it hears no SYNC and no
            # heartbeat, so its SYNC watchdog / heartbeat consumer stop the motor (0x6007) as for a dead master
            self._watchdogs(now_s)
            self._out.clear()
            return []
        self.axis.advance(now_s)
        if self._boot_pending:
            self._boot_pending = False
            self._out.append(can.Message(arbitration_id=COB_HEARTBEAT + self.node_id, data=b"\x00", is_extended_id=False))
            self.nmt = NMT_PREOP
            self._hb_next = now_s
        hb_ms = self.values[(0x1017, 0)]
        if hb_ms and now_s >= self._hb_next:
            self._hb_next = max(self._hb_next + hb_ms * 1e-3, now_s - hb_ms * 1e-3)
            if not self.heartbeat_stopped:
                self._out.append(can.Message(arbitration_id=COB_HEARTBEAT + self.node_id, data=bytes([self.nmt]),
                                             is_extended_id=False))
        self._watchdogs(now_s)
        if self.nmt == NMT_OPERATIONAL:
            for p in self._tpdos:
                if p.cob is not None and p.ttype >= 254:
                    self._event_tpdo(p, now_s)
        return self._flush(now_s)

    def _watchdogs(self, now_s: float) -> None:
        """Heartbeat consumer (0x1016) and SYNC watchdog (0x1006): loss -> EMCY and the 0x6007 reaction."""
        hc = self.values.get((0x1016, 1), 0)
        if hc and self._hb_consumer_last is not None:
            t_ms = hc & 0xFFFF
            if t_ms and now_s - self._hb_consumer_last > t_ms * 1e-3:
                self._hb_consumer_last = None
                self._comm_lost(EMCY_HEARTBEAT, now_s)
        period_us = self.values.get((0x1006, 0), 0)
        if period_us and self._last_sync is not None and self.nmt == NMT_OPERATIONAL:
            if now_s - self._last_sync > max(10 * period_us * 1e-6, SYNC_WATCHDOG_MIN_S):
                self._last_sync = None
                self._comm_lost(EMCY_SYNC_LOST, now_s)

    # ---- fault injection ----------------------------------------------------------------------------------
    def raise_fault(self, code: int, now_s: float | None = None) -> None:
        """Enter FAULT (via fault reaction) and send EMCY ``code``."""
        self.axis.fault(int(code) & 0xFFFF)

    def jump_position(self, counts: float) -> None:
        """Encoder glitch of ``counts`` (``SimAxis.jump_position``)."""
        self.axis.jump_position(counts)

    def go_bus_off(self, duration_s: float, now_s: float) -> None:
        """Leave the bus for ``duration_s``: nothing sent or heard; recovers with EMCY 0x8140."""
        self.bus_off_until = now_s + max(0.0, float(duration_s))
        self._out.clear()
        self._delayed.clear()

    # ---- internals: NMT, heartbeat, SYNC ------------------------------------------------------------------
    def _nmt(self, data, now: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cs = data[0]
        was_op = self.nmt == NMT_OPERATIONAL
        if cs == NMT_CMD_START:
            self.nmt = NMT_OPERATIONAL
        elif cs == NMT_CMD_STOP:
            self.nmt = NMT_STOPPED
        elif cs == NMT_CMD_PREOP:
            self.nmt = NMT_PREOP
        elif cs == NMT_CMD_RESET_NODE:
            self._reset_node(now)
        elif cs == NMT_CMD_RESET_COMM:
            self._reset_comm(now)
        if was_op and self.nmt != NMT_OPERATIONAL and self.axis.state is DS402.OPERATION_ENABLED:
            self.axis.abort_connection()

    def _on_heartbeat(self, node: int, data, now: float) -> None:
        hc = self.values.get((0x1016, 1), 0)
        if hc and ((hc >> 16) & 0x7F) == node and len(data) >= 1:
            self._hb_consumer_last = now

    def _on_sync(self, now: float) -> None:
        if self.nmt != NMT_OPERATIONAL:
            return
        self._last_sync = now
        self.axis.advance(now)
        for p in self._rpdos:
            if p.pending is not None:
                data, p.pending = p.pending, None
                self._apply_rpdo(p, data, now)
        self.axis.advance(now)
        for p in self._tpdos:
            if p.cob is None or p.ttype > 240:
                continue
            if p.ttype == 0:
                data = self._pack_tpdo(p)
                if data != p.last_data:
                    self._send_tpdo(p, data, now)
                continue
            p.sync_count += 1
            if p.sync_count >= p.ttype:
                p.sync_count = 0
                self._send_tpdo(p, self._pack_tpdo(p), now)

    def _comm_lost(self, code: int, now: float) -> None:
        self._emcy(code)
        if self.axis.state is DS402.OPERATION_ENABLED or code == EMCY_HEARTBEAT:
            self.axis.abort_connection(code)

    # ---- internals: PDOs ----------------------------------------------------------------------------------
    def _parse_pdo(self, tx: bool, k: int) -> None:
        com, mp = (0x1800 + k, 0x1A00 + k) if tx else (0x1400 + k, 0x1600 + k)
        p = (self._tpdos if tx else self._rpdos)[k]
        p.cob = None
        p.mapping = []
        if (com, 1) not in self._vars:
            return
        c = self.values[(com, 1)]
        p.ttype = self.values.get((com, 2), 255)
        p.inhibit_s = self.values.get((com, 3), 0) * 1e-4
        p.event_s = self.values.get((com, 5), 0) * 1e-3
        n = self.values.get((mp, 0), 0)
        length = 0
        for j in range(1, n + 1):
            e = self.values.get((mp, j), 0)
            v = self._vars.get(((e >> 16) & 0xFFFF, (e >> 8) & 0xFF))
            if v is None or v.st is None:
                return
            p.mapping.append(v)
            length += v.st.size
        p.length = length
        p.last_data = None
        p.pending = None
        p.sync_count = 0
        if not (c & 0x80000000) and p.mapping:
            p.cob = c & 0x7FF

    def _pack_tpdo(self, p: _Pdo) -> bytes:
        self.axis.sync_actuals()
        vals = self.values
        return b"".join(v.st.pack(vals[(v.index, v.sub)]) for v in p.mapping)

    def _send_tpdo(self, p: _Pdo, data: bytes, now: float) -> None:
        p.last_data = data
        p.last_sent = now
        if not self.drop_tpdo:
            self._emit(p.cob, data, now)

    def _event_tpdo(self, p: _Pdo, now: float) -> None:
        if now - p.last_sent < p.inhibit_s:
            return
        data = self._pack_tpdo(p)
        if data != p.last_data or (p.event_s > 0 and now - p.last_sent >= p.event_s):
            self._send_tpdo(p, data, now)

    def _on_rpdo(self, p: _Pdo, data: bytes, now: float) -> None:
        if len(data) < p.length:
            self._emcy(EMCY_PDO_LENGTH)
            return
        if p.ttype <= 240:
            p.pending = data
        else:
            self._apply_rpdo(p, data, now)

    def _apply_rpdo(self, p: _Pdo, data: bytes, now: float) -> None:
        off = 0
        for v in p.mapping:
            val = v.st.unpack_from(data, off)[0]
            off += v.st.size
            self._write_local(v, val, now)

    # ---- internals: object dictionary ---------------------------------------------------------------------
    def _write_local(self, v: ODVar, val, now: float) -> int:
        """Write a value with its side effects; returns 0 or an SDO abort code."""
        key = (v.index, v.sub)
        idx, sub = key
        if v.lo is not None and isinstance(val, (int, float)) and val < v.lo:
            return ABORT_LOW
        if v.hi is not None and isinstance(val, (int, float)) and val > v.hi:
            return ABORT_HIGH
        if idx == 0x6060:
            if val not in (0, MODE_CSV):
                return ABORT_RANGE
            self.values[key] = val
            self.values[(0x6061, 0)] = val
            return 0
        if 0x1400 <= idx <= 0x1403 or 0x1800 <= idx <= 0x1803:
            tx = idx >= 0x1800
            p = (self._tpdos if tx else self._rpdos)[idx & 3]
            if sub == 1:
                old = self.values[key]
                if not (old & 0x80000000) and not (val & 0x80000000) and (old & 0x7FF) != (val & 0x7FF):
                    return ABORT_RANGE  # COB-ID may change only while the PDO is not valid
                if not (val & 0x80000000):
                    mp = (0x1A00 if tx else 0x1600) + (idx & 3)
                    if self.values.get((mp, 0), 0) == 0:
                        return ABORT_PARAM_INCOMPATIBLE  # cannot validate a PDO without a mapping
            elif sub == 2 and 241 <= val <= 251:
                return ABORT_RANGE
            self.values[key] = val
            self._parse_pdo(tx, idx & 3)
            return 0
        if 0x1600 <= idx <= 0x1603 or 0x1A00 <= idx <= 0x1A03:
            tx = idx >= 0x1A00
            if sub == 0:
                if val > 8:
                    return ABORT_RANGE
                bits = 0
                for j in range(1, val + 1):
                    e = self.values.get((idx, j), 0)
                    m = self._vars.get(((e >> 16) & 0xFFFF, (e >> 8) & 0xFF))
                    if m is None or not m.mappable or m.st is None or (e & 0xFF) != m.bits:
                        return ABORT_NOT_MAPPABLE
                    if (not tx and m.access in ("ro", "const")) or (tx and m.access == "wo"):
                        return ABORT_NOT_MAPPABLE
                    bits += m.bits
                if bits > 64:
                    return ABORT_PDO_LENGTH
            elif self.values.get((idx, 0), 0) != 0:
                return ABORT_PARAM_INCOMPATIBLE  # mapping entries change only while sub 0 is 0
            self.values[key] = val
            self._parse_pdo(tx, idx & 3)
            return 0
        if idx == 0x2F00:
            self.values[key] = val
            if sub == 1:
                self.drop_tpdo = bool(val)
            elif sub == 2:
                self.heartbeat_stopped = bool(val)
            elif sub == 3 and val:
                self.axis.fault(val)
            elif sub == 4:
                self.delay_s = val * 1e-6
            elif sub == 5 and val:
                self.jump_position(val)
            elif sub == 6 and val:
                self.go_bus_off(val * 1e-3, now)
            elif sub == 7:
                self.ignore_rpdo = bool(val)
            elif sub == 8:
                self.axis.stalled = bool(val)
            return 0
        if key == (0x1016, 1):
            self._hb_consumer_last = None  # armed by the next heartbeat
        self.values[key] = val
        if idx == 0x6040:
            self.axis.controlword(val)
        elif idx == 0x1017 and val:
            self._hb_next = now
        return 0

    # ---- internals: CiA 402 -------------------------------------------------------------------------------
    def _emcy(self, code: int) -> None:
        if self.nmt not in (NMT_PREOP, NMT_OPERATIONAL):
            return
        reg = self.values.get((0x1001, 0), 0) & 0xFF
        if code:
            self._errors.insert(0, code)
            del self._errors[4:]
            if (0x1003, 0) in self._vars:
                self.values[(0x1003, 0)] = len(self._errors)
                for k, c in enumerate(self._errors):
                    self.values[(0x1003, k + 1)] = c
        cob = self.values.get((0x1014, 0), 0x80 + self.node_id)
        if not cob & 0x80000000:
            self._emit(cob & 0x7FF, struct.pack("<HB5x", code, reg), self.axis.t)

    # ---- internals: SDO server (retinject.drivers.can.sdo_server) ----------------------------------------------------
    def _sdo_write(self, var: ODVar, val) -> int:
        return self._write_local(var, val, self.axis.t)

    def _sdo_tx(self, data: bytes) -> None:
        self._emit(COB_SDO_TX + self.node_id, data, self.axis.t)

    # ---- internals: output --------------------------------------------------------------------------------
    def _emit(self, cob: int, data: bytes, now: float) -> None:
        m = can.Message(arbitration_id=cob, data=data, is_extended_id=False)
        if self.delay_s > 0:
            self._delayed.append((now + self.delay_s, m))
        else:
            self._out.append(m)

    def _flush(self, now: float) -> list[can.Message]:
        dq = self._delayed
        while dq and dq[0][0] <= now:
            self._out.append(dq.popleft()[1])
        if not self._out:
            return []
        out, self._out = self._out, []
        return out


from retinject.drivers.can.drive_runner import DriveSimRunner, nodes_in_use  # noqa: E402,F401  (their home before the split)
