"""Simulated CiA 402 servo axes (cyclic synchronous velocity) and a runner that serves them on a CAN bus.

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
- SDO server: expedited and segmented upload/download, standard abort codes (0x06020000 no object, 0x06090011
  no sub-index, 0x06010002 read only, 0x06090030..32 value range, 0x06070010 length, 0x06040041/42/43 PDO mapping).
- 4 RPDOs / 4 TPDOs, configurable by SDO (0x1400/0x1600/0x1800/0x1A00; COB-ID bit 31 = not valid, mapping
  writable only while sub 0 is 0). Transmission types 0..240 synchronous (RPDO data act at the next SYNC, TPDOs
  sampled at every n-th SYNC), 254/255 event-driven (RPDO at once; TPDO on change, with inhibit time and event
  timer). Defaults: RPDO1 0x200+id = controlword 0x6040 + target velocity 0x60FF (6 bytes, type 1);
  TPDO1 0x180+id = position actual 0x6064 + velocity actual 0x606C (8 bytes, every SYNC); TPDO2 0x280+id =
  statusword 0x6041 (on change, event timer 100 ms). Statusword travels on change, not on every SYNC, because
  statusword + position + velocity (10 bytes) do not fit one classic frame and a second synchronous TPDO per
  axis would take the 500 Hz / 1 Mbit/s bus over 50 %.
- CiA 402 state machine: not ready -> switch on disabled -> ready to switch on -> switched on -> operation
  enabled, quick stop active (0x605A option code: 1..4 ramp then switch on disabled, 5..8 ramp and stay; 0x6085
  deceleration), fault reaction active (0x605E: 0 coast, else ramp) -> fault, fault reset (rising edge of bit 7,
  EMCY 0x0000). Mode 9 (CSV) only (0x6502); 0x6060 = other modes is refused (0x06090030).
- Dynamics in mode 9 while operation enabled: velocity follows 0x60FF with a first-order lag (0x2F01 sub 1,
  time constant in us) and the acceleration limit 0x60C5; position integrates velocity. Units: counts and
  counts/s (``counts_per_mm`` converts, ``position_m``). Limits raise FAULT with an EMCY: |target velocity| >
  max motor speed 0x6080 -> 0x8400 (velocity/speed controller), position outside the software limits 0x607D
  while moving outward -> 0x8612 (reference limit), short RPDO -> EMCY 0x8210 (PDO length error, no fault).
- Fault injection, as Python calls or by SDO to the simulation-only object 0x2F00 (so any process can inject
  into drives served elsewhere): sub 1 drop TPDOs, sub 2 stop heartbeat, sub 3 raise a fault with that EMCY code,
  sub 4 delay every outgoing frame (us), sub 5 position jump (counts), sub 6 go bus-off for that many ms (the
  drive neither sends nor hears; recovers with EMCY 0x8140), sub 7 ignore RPDOs, sub 8 stall (the drive accepts
  every command and reports OPERATION ENABLED but its axis does not move: a jammed or decoupled motor, velocity
  and position actual stay where they are; only the master's motion supervision can see it).

``DriveSimRunner(bus, drives)`` serves drives on a python-can bus: ``start()`` a real-time thread (used by
``retinject drive-sim`` in its own process), or ``poll_once(now_s)`` for deterministic lockstep runs (no threads,
no sleeps: drain the bus, hand every frame to every drive, step them, send their frames). Lockstep with
python-can's ``virtual`` interface in one process: ``master_bus = can.Bus(interface="virtual", channel="x")``,
``runner = DriveSimRunner(can.Bus(interface="virtual", channel="x"), drives)``, then per period
``master.cycle(...); runner.poll_once(t)``; pass ``pump=lambda: runner.poll_once(clock())`` to
``Cia402Master.configure``. The simulated world reads axis positions either with ``on_step(now_s, runner)``
(a callback after every poll) or from ``positions_out``: a caller-owned float64 array of shape (n_drives,)
(may be a view into shared memory) that the runner overwrites with positions in metres after every poll;
``drive.position_counts`` (the encoder's reading, as 0x6064 reports it) / ``drive.position_m`` (where the motor
really is) give them per drive; they differ only after an injected encoder glitch (``jump_position``).
"""
from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import deque
from enum import IntEnum
from pathlib import Path

import can

log = logging.getLogger(__name__)

DEFAULT_EDS = Path(__file__).with_name("retinject_drive.eds")

# ---- CANopen constants -------------------------------------------------------------------------------------
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0x00, 0x04, 0x05, 0x7F
EMCY_NO_ERROR = 0x0000
EMCY_PDO_LENGTH = 0x8210
EMCY_HEARTBEAT = 0x8130
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_SYNC_LOST = 0x8700
EMCY_VELOCITY = 0x8400
EMCY_FOLLOWING = 0x8611
EMCY_POSITION_LIMIT = 0x8612
MODE_CSV = 9
#: Shortest SYNC-loss window: 10 communication periods but never under 100 ms, so that a host pause of a
#: virtual CPU (milliseconds to ~20 ms on these KVM guests) is not taken for a dead master; the heartbeat
#: consumer (0x1016) is the second line.
SYNC_WATCHDOG_MIN_S = 0.100

ABORT_TOGGLE = 0x05030000
ABORT_TIMEOUT = 0x05040000
ABORT_COMMAND = 0x05040001
ABORT_READ_WO = 0x06010001
ABORT_WRITE_RO = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_PARAM_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_NO_SUB = 0x06090011
ABORT_RANGE = 0x06090030
ABORT_HIGH = 0x06090031
ABORT_LOW = 0x06090032
ABORT_GENERAL = 0x08000000


class DS402(IntEnum):
    """CiA 402 power states (also used by the master's feedback)."""

    UNKNOWN = 0
    NOT_READY = 1
    SWITCH_ON_DISABLED = 2
    READY_TO_SWITCH_ON = 3
    SWITCHED_ON = 4
    OPERATION_ENABLED = 5
    QUICK_STOP_ACTIVE = 6
    FAULT_REACTION_ACTIVE = 7
    FAULT = 8


# statusword bits 0-3, 5, 6 per state; bit 4 voltage enabled, bit 9 remote, bit 12 CSV "follows command value"
_SW_PATTERN = {
    DS402.NOT_READY: 0x0000,
    DS402.SWITCH_ON_DISABLED: 0x0040,
    DS402.READY_TO_SWITCH_ON: 0x0021,
    DS402.SWITCHED_ON: 0x0033,
    DS402.OPERATION_ENABLED: 0x0037,
    DS402.QUICK_STOP_ACTIVE: 0x0017,
    DS402.FAULT_REACTION_ACTIVE: 0x001F,
    DS402.FAULT: 0x0008,
}


def state_of_statusword(sw: int) -> DS402:
    """CiA 402 state encoded in a statusword."""
    m = sw & 0x4F
    if m == 0x00:
        return DS402.NOT_READY
    if m == 0x40:
        return DS402.SWITCH_ON_DISABLED
    if m == 0x0F:
        return DS402.FAULT_REACTION_ACTIVE
    if m == 0x08:
        return DS402.FAULT
    m = sw & 0x6F
    if m == 0x21:
        return DS402.READY_TO_SWITCH_ON
    if m == 0x23:
        return DS402.SWITCHED_ON
    if m == 0x27:
        return DS402.OPERATION_ENABLED
    if m == 0x07:
        return DS402.QUICK_STOP_ACTIVE
    return DS402.UNKNOWN


# data type -> struct format (CiA 301 basic types used here)
_FMT = {0x1: "<?", 0x2: "<b", 0x3: "<h", 0x4: "<i", 0x5: "<B", 0x6: "<H", 0x7: "<I", 0x8: "<f"}
_STRUCT = {k: struct.Struct(v) for k, v in _FMT.items()}
_STR_TYPES = (0x9, 0xA, 0xF)  # visible string, octet string, domain


class _Var:
    __slots__ = ("index", "sub", "name", "dt", "access", "default", "lo", "hi", "mappable", "st")

    def __init__(self, v) -> None:
        self.index, self.sub, self.name = v.index, v.subindex, v.name
        self.dt, self.access = v.data_type, v.access_type
        self.default = v.default if v.default is not None else (b"" if v.data_type in _STR_TYPES else 0)
        if v.data_type in _STR_TYPES and isinstance(self.default, str):
            self.default = self.default.encode("latin-1")
        self.lo, self.hi = v.min, v.max
        self.mappable = bool(v.pdo_mappable)
        self.st = _STRUCT.get(v.data_type)

    @property
    def bits(self) -> int:
        return self.st.size * 8 if self.st else 0


class _Pdo:
    __slots__ = ("num", "cob", "ttype", "inhibit_s", "event_s", "mapping", "length", "sync_count",
                 "last_sent", "last_data", "pending")

    def __init__(self, num: int) -> None:
        self.num = num
        self.cob = None
        self.ttype = 255
        self.inhibit_s = 0.0
        self.event_s = 0.0
        self.mapping: list[_Var] = []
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
        import canopen

        if not isinstance(node_id, int) or not 1 <= node_id <= 127:
            raise ValueError(f"CANopen node id must be 1..127, got {node_id!r}")
        if not counts_per_mm > 0:
            raise ValueError(f"counts_per_mm must be positive, got {counts_per_mm}")
        self.node_id = node_id
        self.counts_per_mm = float(counts_per_mm)
        path = Path(eds_path) if eds_path is not None else DEFAULT_EDS
        try:
            od = canopen.import_od(str(path), node_id)
        except Exception as e:  # the EDS parser raises many kinds
            raise ValueError(f"cannot load EDS {path}: {e}") from None
        self._vars: dict[tuple[int, int], _Var] = {}
        self._objects: dict[int, list[int]] = {}
        for obj in od.values():
            items = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else list(obj.values())
            for v in items:
                self._vars[(v.index, v.subindex)] = _Var(v)
                self._objects.setdefault(v.index, []).append(v.subindex)
        for need in ((0x6040, 0), (0x6041, 0), (0x6060, 0), (0x6064, 0), (0x606C, 0), (0x60FF, 0), (0x1017, 0)):
            if need not in self._vars:
                raise ValueError(f"EDS {path} lacks object 0x{need[0]:04X} (needed by a CiA 402 CSV drive)")
        self.values: dict[tuple[int, int], object] = {}
        self._t = float(start_s)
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
        self.stalled = False
        self.delay_s = 0.0
        self.bus_off_until = -1.0
        self.encoder_offset = 0.0  # counts added to the position actual value (injected encoder glitch)
        self._delayed.clear()
        self._reset_comm_state(now)
        self.state = DS402.SWITCH_ON_DISABLED
        self.pos = 0.0
        self.vel = 0.0
        self._cw_prev = 0
        self._limit_active = False
        self._target_reached = False
        self._sync_actuals()

    def _reset_comm_state(self, now: float) -> None:
        self.nmt = NMT_BOOT
        self._boot_pending = True
        self._sdo = None  # segmented transfer in progress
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
        keep_pos, keep_vel = self.pos, self.vel
        self._power_on(now)
        self.pos, self.vel = keep_pos, keep_vel  # the motor does not teleport on a reset
        self._sync_actuals()

    def _reset_comm(self, now: float) -> None:
        for k, v in self._vars.items():
            if 0x1000 <= k[0] < 0x2000:
                self.values[k] = v.default
        self._reset_comm_state(now)

    # ---- public model API ---------------------------------------------------------------------------------
    @property
    def position_counts(self) -> float:
        """The encoder's reading (what 0x6064 reports; includes an injected glitch), counts."""
        return self.pos + self.encoder_offset

    @property
    def velocity_counts_s(self) -> float:
        return self.vel

    @property
    def position_m(self) -> float:
        """Where the motor really is (m): the simulated world places the needle from this."""
        return self.pos / (self.counts_per_mm * 1e3)

    @property
    def statusword(self) -> int:
        sw = _SW_PATTERN[self.state] | 0x0200
        if self.state is DS402.OPERATION_ENABLED:
            sw |= 0x1000
            if self._target_reached:
                sw |= 0x0400
        if self._limit_active:
            sw |= 0x0800
        return sw

    @property
    def nmt_state(self) -> int:
        return self.nmt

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
                self._sdo_request(bytes(data))
        elif cob == (self.values.get((0x1005, 0), 0x80) & 0x7FF):
            self._on_sync(now_s)
        elif (cob & 0x780) == 0x700:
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
            self._advance(now_s)
            # the firmware's timers run on while the CAN controller is off the bus: it hears no SYNC and no
            # heartbeat, so its SYNC watchdog / heartbeat consumer stop the motor (0x6007) as for a dead master
            self._watchdogs(now_s)
            self._out.clear()
            return []
        self._advance(now_s)
        if self._boot_pending:
            self._boot_pending = False
            self._out.append(can.Message(arbitration_id=0x700 + self.node_id, data=b"\x00", is_extended_id=False))
            self.nmt = NMT_PREOP
            self._hb_next = now_s
        hb_ms = self.values[(0x1017, 0)]
        if hb_ms and now_s >= self._hb_next:
            self._hb_next = max(self._hb_next + hb_ms * 1e-3, now_s - hb_ms * 1e-3)
            if not self.heartbeat_stopped:
                self._out.append(can.Message(arbitration_id=0x700 + self.node_id, data=bytes([self.nmt]),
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
        self._fault(int(code) & 0xFFFF)

    def jump_position(self, counts: float) -> None:
        """Make the position actual value jump by ``counts`` (encoder glitch: the reading jumps, the motor
        does not move; a physical 0.5 mm step in one cycle is impossible for the stage)."""
        self.encoder_offset += float(counts)
        self._sync_actuals()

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
        if cs == 0x01:
            self.nmt = NMT_OPERATIONAL
        elif cs == 0x02:
            self.nmt = NMT_STOPPED
        elif cs == 0x80:
            self.nmt = NMT_PREOP
        elif cs == 0x81:
            self._reset_node(now)
        elif cs == 0x82:
            self._reset_comm(now)
        if was_op and self.nmt != NMT_OPERATIONAL and self.state is DS402.OPERATION_ENABLED:
            self._abort_connection(now)

    def _on_heartbeat(self, node: int, data, now: float) -> None:
        hc = self.values.get((0x1016, 1), 0)
        if hc and ((hc >> 16) & 0x7F) == node and len(data) >= 1:
            self._hb_consumer_last = now

    def _on_sync(self, now: float) -> None:
        if self.nmt != NMT_OPERATIONAL:
            return
        self._last_sync = now
        self._advance(now)
        for p in self._rpdos:
            if p.pending is not None:
                data, p.pending = p.pending, None
                self._apply_rpdo(p, data, now)
        self._advance(now)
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
        if self.state is DS402.OPERATION_ENABLED or code == EMCY_HEARTBEAT:
            self._abort_connection(now, code)

    def _abort_connection(self, now: float, code: int = EMCY_HEARTBEAT) -> None:
        opt = self.values.get((0x6007, 0), 3)
        if opt == 1:
            self._fault(code, send_emcy=False)
        elif opt == 2:
            if self.state in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON, DS402.OPERATION_ENABLED,
                              DS402.QUICK_STOP_ACTIVE):
                self.state = DS402.SWITCH_ON_DISABLED
        elif opt == 3:
            if self.state is DS402.OPERATION_ENABLED:
                self.state = DS402.QUICK_STOP_ACTIVE
            elif self.state in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON):
                self.state = DS402.SWITCH_ON_DISABLED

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
        self._sync_actuals()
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
    def _write_local(self, v: _Var, val, now: float) -> int:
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
                self._fault(val)
            elif sub == 4:
                self.delay_s = val * 1e-6
            elif sub == 5 and val:
                self.jump_position(val)
            elif sub == 6 and val:
                self.go_bus_off(val * 1e-3, now)
            elif sub == 7:
                self.ignore_rpdo = bool(val)
            elif sub == 8:
                self.stalled = bool(val)
            return 0
        if key == (0x1016, 1):
            self._hb_consumer_last = None  # armed by the next heartbeat
        self.values[key] = val
        if idx == 0x6040:
            self._controlword(val)
        elif idx == 0x1017 and val:
            self._hb_next = now
        return 0

    def _sync_actuals(self) -> None:
        v = self.values
        v[(0x6064, 0)] = max(-(2**31), min(2**31 - 1, int(round(self.pos + self.encoder_offset))))
        v[(0x606C, 0)] = max(-(2**31), min(2**31 - 1, int(round(self.vel))))
        v[(0x6041, 0)] = self.statusword

    # ---- internals: CiA 402 -------------------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        s = self.state
        rising_reset = bool(cw & 0x80) and not (self._cw_prev & 0x80)
        self._cw_prev = cw
        if s is DS402.FAULT:
            if rising_reset:
                self.state = DS402.SWITCH_ON_DISABLED
                self.values[(0x603F, 0)] = 0
                if (0x1001, 0) in self._vars:
                    self.values[(0x1001, 0)] = 0
                self._emcy(EMCY_NO_ERROR)
            self._sync_actuals()
            return
        if s in (DS402.FAULT_REACTION_ACTIVE, DS402.NOT_READY) or (cw & 0x80):
            return
        enabled = (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON, DS402.OPERATION_ENABLED, DS402.QUICK_STOP_ACTIVE)
        if (cw & 0x02) == 0:  # disable voltage
            if s in enabled:
                self.state = DS402.SWITCH_ON_DISABLED
        elif (cw & 0x06) == 0x02:  # quick stop
            if s is DS402.OPERATION_ENABLED:
                self.state = DS402.QUICK_STOP_ACTIVE
            elif s in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON):
                self.state = DS402.SWITCH_ON_DISABLED
        elif (cw & 0x07) == 0x06:  # shutdown
            if s in (DS402.SWITCH_ON_DISABLED, DS402.SWITCHED_ON, DS402.OPERATION_ENABLED):
                self.state = DS402.READY_TO_SWITCH_ON
        elif (cw & 0x0F) == 0x07:  # switch on / disable operation
            if s in (DS402.READY_TO_SWITCH_ON, DS402.OPERATION_ENABLED):
                self.state = DS402.SWITCHED_ON
        elif (cw & 0x0F) == 0x0F:  # enable operation
            if s in (DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON):
                self.state = DS402.OPERATION_ENABLED
            elif s is DS402.QUICK_STOP_ACTIVE and 5 <= self.values.get((0x605A, 0), 2) <= 8 and abs(self.vel) < 0.5:
                self.state = DS402.OPERATION_ENABLED
        self._sync_actuals()

    def _fault(self, code: int, send_emcy: bool = True) -> None:
        if self.state in (DS402.FAULT, DS402.FAULT_REACTION_ACTIVE):
            return
        self.values[(0x603F, 0)] = code
        if (0x1001, 0) in self._vars:
            reg = 0x01 | (0x10 if (code & 0xFF00) == 0x8100 else 0) | (0x80 if (code & 0xF000) in (0x6000, 0x7000, 0x8000) and (code & 0xFF00) != 0x8100 else 0)
            self.values[(0x1001, 0)] = reg
        enabled = self.state in (DS402.OPERATION_ENABLED, DS402.QUICK_STOP_ACTIVE)
        react = self.values.get((0x605E, 0), 2)
        self.state = DS402.FAULT_REACTION_ACTIVE if (enabled and react != 0) else DS402.FAULT
        if send_emcy:
            self._emcy(code)
        self._sync_actuals()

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
            self._emit(cob & 0x7FF, struct.pack("<HB5x", code, reg), self._t)

    def _advance(self, now: float) -> None:
        dt = now - self._t
        if dt <= 0:
            return
        self._t = now
        s = self.state
        vals = self.values
        tracking = s is DS402.OPERATION_ENABLED and vals[(0x6061, 0)] == MODE_CSV
        ramp = s in (DS402.QUICK_STOP_ACTIVE, DS402.FAULT_REACTION_ACTIVE)
        if self.stalled:  # commands accepted, the axis stands still (no fault of its own)
            self.vel = 0.0
            self._target_reached = False
            if ramp:
                self._ramp_done()
            self._sync_actuals()
            return
        if not tracking and self.vel == 0.0:
            if ramp:
                self._ramp_done()
            self._sync_actuals()
            return
        a_max = float(vals.get((0x60C5, 0), 200000) or 1e12)
        if tracking:
            target = vals[(0x60FF, 0)]
            vmax = vals.get((0x6080, 0), 0)
            if vmax and abs(target) > vmax:
                self._fault(EMCY_VELOCITY)
                return self._advance_after_fault(now, dt)
            tau = vals.get((0x2F01, 1), 5000) * 1e-6
        else:
            target = 0.0
            tau = 0.0
            if ramp and not (s is DS402.FAULT_REACTION_ACTIVE and vals.get((0x605E, 0), 2) == 0):
                a_max = float(vals.get((0x6085, 0), 100000) or a_max)
        n = max(1, min(2000, int(math.ceil(dt / 0.0005))))
        h = dt / n
        k = 1.0 - math.exp(-h / tau) if tau > 0 else 1.0
        dv_max = a_max * h
        v = self.vel
        pos = self.pos
        for _ in range(n):
            dv = (target - v) * k
            if dv > dv_max:
                dv = dv_max
            elif dv < -dv_max:
                dv = -dv_max
            v_new = v + dv
            pos += 0.5 * (v + v_new) * h
            v = v_new
        if not tracking and abs(v) < 1e-6:
            v = 0.0
        self.vel, self.pos = v, pos
        self._target_reached = tracking and abs(target - v) <= max(1.0, 0.01 * abs(target))
        self._limit_active = False
        if tracking:
            lo = vals.get((0x607D, 1), 0)
            hi = vals.get((0x607D, 2), 0)
            if lo < hi and ((pos > hi and v > 0) or (pos < lo and v < 0)):
                self._limit_active = True
                self._fault(EMCY_POSITION_LIMIT)
        if ramp and v == 0.0:
            self._ramp_done()
        self._sync_actuals()

    def _advance_after_fault(self, now: float, dt: float) -> None:
        self._t = now - dt
        self._advance(now)

    def _ramp_done(self) -> None:
        if self.state is DS402.FAULT_REACTION_ACTIVE:
            self.state = DS402.FAULT
        elif self.state is DS402.QUICK_STOP_ACTIVE and self.values.get((0x605A, 0), 2) in (0, 1, 2, 3, 4):
            self.state = DS402.SWITCH_ON_DISABLED

    # ---- internals: SDO server ----------------------------------------------------------------------------
    def _sdo_request(self, d: bytes) -> None:
        if len(d) < 8:
            if len(d) >= 4:
                self._sdo_abort(d[1] | d[2] << 8, d[3], ABORT_COMMAND)
            return
        ccs = d[0] >> 5
        idx, sub = d[1] | d[2] << 8, d[3]
        if ccs == 4:  # abort from the client
            self._sdo = None
            return
        if ccs == 1:  # initiate download
            self._sdo = None
            var = self._vars.get((idx, sub))
            code = self._check_access(idx, sub, var, write=True)
            if code:
                return self._sdo_abort(idx, sub, code)
            if d[0] & 0x02:  # expedited
                n = 4 - ((d[0] >> 2) & 3) if d[0] & 0x01 else 4
                code = self._store(var, d[4:4 + n])
                if code:
                    return self._sdo_abort(idx, sub, code)
            else:
                self._sdo = ["dl", idx, sub, bytearray(), 0]
            self._sdo_tx(bytes([0x60, d[1], d[2], sub, 0, 0, 0, 0]))
        elif ccs == 0:  # download segment
            st = self._sdo
            if st is None or st[0] != "dl":
                return self._sdo_abort(0, 0, ABORT_COMMAND)
            t = (d[0] >> 4) & 1
            if t != st[4]:
                self._sdo = None
                return self._sdo_abort(st[1], st[2], ABORT_TOGGLE)
            n = 7 - ((d[0] >> 1) & 7)
            st[3] += d[1:1 + n]
            st[4] ^= 1
            if d[0] & 0x01:
                self._sdo = None
                code = self._store(self._vars[(st[1], st[2])], bytes(st[3]))
                if code:
                    return self._sdo_abort(st[1], st[2], code)
            self._sdo_tx(bytes([0x20 | t << 4, 0, 0, 0, 0, 0, 0, 0]))
        elif ccs == 2:  # initiate upload
            self._sdo = None
            var = self._vars.get((idx, sub))
            code = self._check_access(idx, sub, var, write=False)
            if code:
                return self._sdo_abort(idx, sub, code)
            raw = self._encode(var)
            if len(raw) <= 4:
                self._sdo_tx(bytes([0x43 | ((4 - len(raw)) << 2), d[1], d[2], sub]) + raw + bytes(4 - len(raw)))
            else:
                self._sdo = ["ul", idx, sub, raw, 0]
                self._sdo_tx(bytes([0x41, d[1], d[2], sub]) + struct.pack("<I", len(raw)))
        elif ccs == 3:  # upload segment
            st = self._sdo
            if st is None or st[0] != "ul":
                return self._sdo_abort(0, 0, ABORT_COMMAND)
            t = (d[0] >> 4) & 1
            if t != st[4]:
                self._sdo = None
                return self._sdo_abort(st[1], st[2], ABORT_TOGGLE)
            chunk, st[3] = st[3][:7], st[3][7:]
            last = not st[3]
            st[4] ^= 1
            if last:
                self._sdo = None
            self._sdo_tx(bytes([(t << 4) | ((7 - len(chunk)) << 1) | (1 if last else 0)]) + chunk + bytes(7 - len(chunk)))
        else:  # block transfers are not supported
            self._sdo = None
            self._sdo_abort(idx, sub, ABORT_COMMAND)

    def _check_access(self, idx: int, sub: int, var, write: bool) -> int:
        if var is None:
            return ABORT_NO_SUB if idx in self._objects else ABORT_NO_OBJECT
        if write and var.access in ("ro", "const"):
            return ABORT_WRITE_RO
        if not write and var.access == "wo":
            return ABORT_READ_WO
        return 0

    def _encode(self, var: _Var) -> bytes:
        val = self.values[(var.index, var.sub)]
        if var.st is not None:
            return var.st.pack(val)
        return bytes(val) if not isinstance(val, str) else val.encode("latin-1")

    def _store(self, var: _Var, raw: bytes) -> int:
        if var.st is not None:
            if len(raw) != var.st.size:
                return ABORT_LENGTH
            val = var.st.unpack(raw)[0]
        else:
            val = bytes(raw)
        return self._write_local(var, val, self._t)

    def _sdo_tx(self, data: bytes) -> None:
        self._emit(0x580 + self.node_id, data, self._t)

    def _sdo_abort(self, idx: int, sub: int, code: int) -> None:
        self._sdo_tx(struct.pack("<BHBI", 0x80, idx, sub, code))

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


#: COB-ID bases of what a CANopen device with node id n transmits: EMCY, TPDO1..4, SDO answers, NMT error control
PRODUCED_BASES = (0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)


def nodes_in_use(bus: can.BusABC, nodes, listen_s: float = 0.3, probe_s: float = 0.05) -> dict[int, str]:
    """Which of ``nodes`` another device already serves on ``bus`` (node id -> what gave it away).

    Listens ``listen_s`` for any frame with a COB-ID that a device of one of those node ids produces (its
    TPDOs, EMCY, SDO answers, heartbeat / boot-up): a running system shows itself within a cycle, an idle one
    within a heartbeat period. When the bus stayed silent (no master either, whose SDO exchanges a probe could
    disturb), each node id is also asked for its device type (SDO upload of 0x1000): a configured-but-silent
    drive answers within ``probe_s``. Two devices with one node id on a bus corrupt each other's frames; a
    simulated drive must never join as a duplicate."""
    ids = {int(n) for n in nodes}
    own = {base + n: n for n in ids for base in PRODUCED_BASES}
    found: dict[int, str] = {}
    heard = False
    t_end = time.monotonic() + max(0.0, float(listen_s))
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(min(left, 0.05))
        if m is None or m.is_error_frame:
            continue
        heard = True
        if not m.is_extended_id and m.arbitration_id in own:
            n = own[m.arbitration_id]
            found.setdefault(n, f"frame 0x{m.arbitration_id:03X} heard")
    if heard or found:
        return found
    for n in sorted(ids):
        bus.send(can.Message(arbitration_id=0x600 + n, data=bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]),
                             is_extended_id=False))
    t_end = time.monotonic() + max(0.0, float(probe_s))
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(min(left, 0.02))
        if m is None or m.is_error_frame or m.is_extended_id:
            continue
        n = own.get(m.arbitration_id)
        if n is not None:
            found.setdefault(n, f"frame 0x{m.arbitration_id:03X} heard" if m.arbitration_id != 0x580 + n
                             else "answered an SDO upload of 0x1000")
    return found


class DriveSimRunner:
    """Serves ``drives`` on ``bus``: ``start()``/``stop()`` a real-time thread, or ``poll_once(now_s)`` in
    lockstep. ``positions_out``: optional float64 array (n_drives,) overwritten with positions in m after each
    poll; ``on_step(now_s, runner)``: optional callback after each poll. ``clock``: seconds, monotonic."""

    def __init__(self, bus: can.BusABC, drives: list[SimDrive], *, step_period_s: float = 0.001,
                 positions_out=None, on_step=None, clock=time.monotonic) -> None:
        if not drives:
            raise ValueError("DriveSimRunner needs at least one drive")
        ids = [d.node_id for d in drives]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate node ids {ids}")
        if positions_out is not None and len(positions_out) != len(drives):
            raise ValueError(f"positions_out has {len(positions_out)} entries for {len(drives)} drives")
        self.bus = bus
        self.drives = list(drives)
        self.step_period_s = float(step_period_s)
        self.positions_out = positions_out
        self.on_step = on_step
        self.clock = clock
        self.send_errors = 0
        self.frames_in = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def _send(self, out: list[can.Message]) -> None:
        if not out:
            return
        many = getattr(self.bus, "send_many", None)
        try:
            if many is not None and len(out) > 1:
                many(out)
                return
        except can.CanError:
            self.send_errors += len(out)
            return
        for m in out:
            try:
                self.bus.send(m)
            except can.CanError:
                self.send_errors += 1

    def _publish(self, now_s: float) -> None:
        po = self.positions_out
        if po is not None:
            for i, d in enumerate(self.drives):
                po[i] = d.position_m
        if self.on_step is not None:
            self.on_step(now_s, self)

    def poll_once(self, now_s: float, max_frames: int = 1000) -> int:
        """Lockstep: handle every frame waiting on the bus, step every drive, send; returns frames handled."""
        n = 0
        out: list[can.Message] = []
        while n < max_frames:
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            n += 1
            for d in self.drives:
                out += d.handle(msg, now_s)
        for d in self.drives:
            out += d.step(now_s)
        self._send(out)
        self.frames_in += n
        self._publish(now_s)
        return n

    def run(self, stop: threading.Event | None = None, poll_period_s: float = 0.0) -> None:
        """Real-time loop until ``stop`` is set. ``poll_period_s == 0``: block on the bus and answer every frame
        as it arrives, timers every step period. ``poll_period_s > 0``: sleep, then handle everything that
        arrived, step and send, every ``poll_period_s`` (adds up to that much latency, but a sender never has
        to wake this process: on these KVM guests a cross-CPU wake-up costs the sender ~20-60 us per frame)."""
        stop = stop or self._stop
        clock = self.clock
        if poll_period_s > 0:
            nxt = clock()
            while not stop.is_set():
                self.poll_once(clock())
                nxt += poll_period_s
                dt = nxt - clock()
                if dt > 0:
                    time.sleep(dt)
                else:
                    nxt = clock()
            return
        next_step = clock()
        while not stop.is_set():
            now = clock()
            wait = next_step - now
            msg = self.bus.recv(wait if wait > 0 else 0.0)
            # every frame that is already waiting is handled before the timers run: the frames arrived while
            # this process was not running (a host pause, a busy CPU), and a real drive would have seen them
            # on time; stepping first would take that pause for a lost SYNC / heartbeat of the master
            burst = 0
            while msg is not None:
                now = clock()
                self.frames_in += 1
                for d in self.drives:
                    self._send(d.handle(msg, now))
                burst += 1
                if burst >= 1000:  # a flood must not starve the drives' own timers
                    break
                msg = self.bus.recv(0.0)
            now = clock()
            if now >= next_step:
                for d in self.drives:
                    self._send(d.step(now))
                self._publish(now)
                next_step += self.step_period_s
                if next_step < now:
                    next_step = now + self.step_period_s

    def start(self) -> "DriveSimRunner":
        if self._thread is not None:
            raise RuntimeError("runner already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="drive-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> "DriveSimRunner":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
