"""CiA 402 master for the robot axes: start-up over SDO/NMT, then a cyclic CSV exchange of plain CAN frames.

``Cia402Master(cfg, bus=None)``: the bus comes from ``cfg.can`` (``interface``, ``channel``, ``bitrate``) through
python-can, so a SocketCAN/PEAK/Kvaser adapter, ``virtual`` or the test bus ``retinject_uds`` need no code
change; or pass an open ``can.BusABC``. Lifecycle (ros2_control style):

- ``UNCONFIGURED`` (no comms) --``configure()``--> ``INACTIVE``: drives in OPERATION ENABLED, feedback flowing,
  every cycle sends target velocity 0 whatever it is given (a motion command is never sent while inactive).
- ``INACTIVE`` --``activate()``--> ``ACTIVE``: ``cycle()`` sends the given axis velocities (after the limit checks).
- ``deactivate()`` back to ``INACTIVE``; ``shutdown()`` from any state: quick stop, wait for standstill, disable
  voltage (SWITCH ON DISABLED), stop the drives' heartbeat consumers, NMT pre-operational; it never raises and
  leaves the drives disabled (use ``with Cia402Master(cfg) as m:`` or call it from ``finally``/a signal handler;
  if the process is SIGKILLed the drives stop themselves: their heartbeat consumer / SYNC watchdog fires).

``configure(pump=None)`` (outside the real-time loop): NMT reset communication, wait for every boot-up, check
device type 0x1000 (profile 402) and identity 0x1018 (``can.vendor_id``/``product_code`` if set), CSV support
0x6502, map the PDOs by SDO (RPDO1 = controlword + target velocity, sync; TPDO1 = position + velocity actual,
every SYNC; TPDO2 = statusword on change + event timer), heartbeat producer 0x1017, heartbeat consumer 0x1016 on
the master's own heartbeat, SYNC period 0x1006, abort-connection option 0x6007 = quick stop, quick-stop option
0x605A and deceleration 0x6085, mode 0x6060 = 9, fault reset (fault code 0x603F logged) when a drive starts in
FAULT, the 402 walk to OPERATION ENABLED, NMT start. All nodes advance in parallel through one small SDO client
(no threads, no canopen notifier), so 3 drives are up in well under a second. Every failure raises
``Cia402StartupError`` naming the node, the object and what the drive answered. In a lockstep run, give
``pump`` (called while waiting for answers, e.g. ``lambda: runner.poll_once(clock.now_s())``) and a simulated
``clock``.

``cycle(axis_vel_m_s, now_ns=None) -> CanFeedback`` (inside the control cycle, at ``control.rate_hz``): drains the
received frames without blocking (TPDOs, EMCY, heartbeats, error frames), updates the feedback, checks limits,
then sends one RPDO per axis (preallocated messages, data rewritten in place) and the SYNC (so the set-points act
at this SYNC; the TPDOs answering it are read by the next cycle: feedback is one period old), plus the master
heartbeat. The work is one Numba kernel (``drivers.can.cycle_kernel``) over preallocated state; on the test bus
``retinject_uds`` it also reads and writes the sockets itself (its *raw port*: no python-can ``Message`` objects,
one ``send`` per peer); on any other python-can bus Python feeds it the received messages and sends the
preallocated ones (``send_many`` when the bus offers it). It never raises: faults are facts in the feedback
(``reason`` a ``retinject.vocab.states.Reason``, ``fault_node``,
``fault_code``), latched until ``recover()``. Facts: drive left OPERATION ENABLED (DRIVE_FAULT, code = statusword,
or the NMT state if the heartbeat says not operational), EMCY (DRIVE_EMCY, code), heartbeat lost
(HEARTBEAT_LOST), TPDO1 missing more than ``can.tpdo_timeout_cycles`` (TPDO_TIMEOUT), error frames / error
passive / failed send (CAN_ERROR), bus-off (BUS_OFF), a position step larger than the velocity limit allows
(POSITION_JUMP), position beyond ``robot.axis_travel`` (POSITION_LIMIT), a commanded axis velocity beyond
``robot.axis_v_limit`` or not finite (SPEED_LIMIT; the set-point is clamped), a malformed frame with one of our
COB-IDs (BAD_FRAME), a drive whose answers to the response probes (an SDO upload of 0x1018:1..4 every
``can.probe_ms``) come later than ``can.max_response_ms`` ``can.late_responses`` times in a row (CAN_LATENCY:
a steady delay of its frames, which leaves no TPDO gap), an axis whose measured position does not follow the
integrated set-points within ``robot.following_window_um`` + ``robot.following_lag_ms`` x its recent peak
commanded speed (FOLLOWING_ERROR, code = the error in counts: a stalled or decoupled drive that accepts commands
and stands still, or one that moves by itself). With ``can.quick_stop_on_fault`` the driver itself
quick-stops all axes on the first fault.
Limits are checked in drive units (counts, counts/s).

Bus load: computed from the mapping at ``control.rate_hz`` and ``can.bitrate`` (``bus_load``, logged by
``configure``); a configuration above 50 % is refused with a ``ConfigError``.
"""
from __future__ import annotations

import logging
import struct
import time
from enum import IntEnum

import can
import numpy as np

from drivers.can import cycle_kernel as K
from drivers.can.busload import MAX_LOAD, BusLoad, cyclic_load
from drivers.can.cia402 import abort_description, drive_fact, emcy_text
from drivers.can.drive_sim import DS402, state_of_statusword
from retinject.vocab.errors import ConfigError
from retinject.vocab.errors import UserError
from retinject.vocab.states import Reason

log = logging.getLogger(__name__)

NMT_OPERATIONAL = K.NMT_OPERATIONAL
OTHER_MASTER_LISTEN_S = 0.1  # start-up listens this long for another master (its SYNC / heartbeat) first
TPDO2_EVENT_MS = 100  # statusword TPDO event timer (it is also sent on every change)
_U16 = struct.Struct("<H")
_RPDO = struct.Struct("<Hi")  # controlword, target velocity
_EMCY = struct.Struct("<H")
_REC = struct.Struct("<BBBBId64s")  # the kernel's wire record (drivers.can.testbus format)
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = K.CW_QUICK_STOP
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = K.CW_ENABLE_OPERATION
CW_FAULT_RESET = 0x80
# plain ints / module globals for the Python side of the cycle
_OE = int(DS402.OPERATION_ENABLED)
_R_NONE = int(Reason.NONE)
_run_cycle = K.run_cycle
_BUS_ERROR = can.BusState.ERROR
_BUS_PASSIVE = can.BusState.PASSIVE
_BUS_OFF, _CAN_ERROR = Reason.BUS_OFF, Reason.CAN_ERROR



class Lifecycle(IntEnum):
    UNCONFIGURED = 0
    INACTIVE = 1
    ACTIVE = 2


class Cia402StartupError(UserError):
    """Start-up/shutdown step failed; the message names the node, the object and the drive's answer."""


class _SdoAbort(Exception):
    def __init__(self, code: int):
        self.code = code


_abort_text = abort_description  # one table of SDO abort texts: drivers.can.cia402 (canopen's)


class CanFeedback:
    """What one cycle learned (index = axis, in ``can.nodes`` order); every array is a view of the cycle kernel's
    preallocated state (``drivers.can.cycle_kernel``), so nothing is copied per cycle.

    Arrays: ``pos_m`` (m), ``vel_m_s`` (m/s), ``pos_counts``, ``vel_counts`` (counts, counts/s), ``statusword``,
    ``state`` (``DS402``), ``nmt`` (last heartbeat state), ``fresh`` (cycles since the axis's last TPDO1),
    ``emcy`` (last EMCY code), ``response_ns`` (last response-probe round trip, ns),
    ``following_error_counts`` (expected minus measured position, counts; 0 while not supervised).
    Scalars: ``cycle``, ``t_ns``, ``lifecycle``, ``ok`` (all axes enabled and fresh, no
    fault latched), ``commanding`` (this cycle's set-points were the caller's), ``quick_stop``, ``reason``
    (first latched fault, ``Reason``), ``fault_node``, ``fault_code``, ``clamped`` (a set-point was limited this
    cycle), ``bus_state`` (0 active, 1 error passive, 2 bus-off), counters ``rx_frames``, ``bad_frames``,
    ``send_errors``.
    """

    def __init__(self, n: int, S: np.ndarray, F: np.ndarray) -> None:
        self.n_axes = n
        self._S = S
        ax = S[K.AX0:K.AX0 + K.NA * n].reshape(K.NA, n)
        fx = F[K.FX0:K.FX0 + K.NX * n].reshape(K.NX, n)
        self.pos_m = fx[K.X_POS_M]
        self.vel_m_s = fx[K.X_VEL_M_S]
        self.following_error_counts = fx[K.X_FE]
        self.pos_counts = ax[K.A_POS]
        self.vel_counts = ax[K.A_VEL]
        self.statusword = ax[K.A_SW]
        self.state = ax[K.A_ST]
        self.nmt = ax[K.A_NMT]
        self.fresh = ax[K.A_FRESH]
        self.emcy = ax[K.A_EMCY]
        self.response_ns = ax[K.A_LAT_NS]
        self.cycle = 0
        self.t_ns = 0
        self.lifecycle = Lifecycle.UNCONFIGURED
        self.reason = Reason.NONE
        self.fault_node = 0
        self.fault_axis = -1
        self.fault_code = 0

    def _flag(i):  # property factory over one slot of S
        return property(lambda self: bool(self._S[i]), lambda self, v: self._S.__setitem__(i, 1 if v else 0))

    def _count(i):
        return property(lambda self: int(self._S[i]), lambda self, v: self._S.__setitem__(i, int(v)))

    ok = _flag(K.G_OK)
    commanding = _flag(K.G_COMMANDING)
    clamped = _flag(K.G_CLAMPED)
    quick_stop = _flag(K.G_QS)
    bus_state = _count(K.G_BUS_STATE)
    rx_frames = _count(K.G_RX)
    bad_frames = _count(K.G_BAD)
    send_errors = _count(K.G_SEND_ERRORS)
    del _flag, _count

    def describe(self) -> str:
        """One line for logs (not for the cycle)."""
        if self.reason == Reason.NONE:
            return "ok" if self.ok else "not ok (no fault latched)"
        return f"{Reason(self.reason).name}: " + drive_fact(Reason(self.reason).name, self.fault_node,
                                                           self.fault_axis, self.fault_code)


class Cia402Master:
    """CiA 402 CSV master for ``cfg.can.nodes`` (see the module docstring). ``clock``: an ``retinject.vocab.clock`` object
    (``now_ns``); default real time."""

    def __init__(self, cfg, bus: can.BusABC | None = None, clock=None) -> None:
        c, r = cfg.can, cfg.robot
        self.cfg = cfg
        self.nodes = list(c.nodes)
        n = self.n_axes = len(self.nodes)
        if c.master_node_id in self.nodes:
            raise ConfigError(f"can.master_node_id={c.master_node_id} is also a drive in can.nodes {self.nodes}")
        self.rate_hz = float(cfg.control.rate_hz)
        self.period_ns = int(round(1e9 / self.rate_hz))
        self.counts_per_m = float(r.counts_per_mm) * 1e3
        self.v_limit_counts = float(r.axis_v_limit) * self.counts_per_m
        self.travel_counts = float(r.axis_travel) * self.counts_per_m
        self.hb_consumer_ns = int(c.heartbeat_consumer_ms) * 1_000_000
        self.tpdo_timeout = int(c.tpdo_timeout_cycles)
        # a position step between two TPDOs larger than twice what the velocity limit allows in the time
        # between them, plus 20 counts and 50 ms of travel at the limit, is a jump (time, not cycles: a
        # stalled loop sends no SYNC; the allowance covers a drive that samples late, e.g. a simulated drive
        # whose process was paused: 0.05 mm with the default 1 mm/s limit)
        self.jump_counts_min = 20.0 + 0.05 * self.v_limit_counts
        self.jump_counts_per_ns = 2.0 * self.v_limit_counts * 1e-9
        self.hb_every = max(1, int(round(c.heartbeat_producer_ms * 1e-3 * self.rate_hz)))
        periodic = [(2, 1000.0 / TPDO2_EVENT_MS)] * n + [(1, 1000.0 / c.heartbeat_producer_ms)] * (n + 1)
        if c.probe_ms > 0:  # response probes: request and answer, 8 bytes each, per drive
            periodic += [(8, 1000.0 / c.probe_ms)] * (2 * n)
        frames = ([0] if c.sync_producer else []) + [6] * n + [8] * n
        self.bus_load: BusLoad = cyclic_load(self.rate_hz, int(c.bitrate), frames, periodic)
        if self.bus_load.load > MAX_LOAD:
            raise ConfigError(f"refusing the CAN configuration: {self.bus_load} (lower control.rate_hz, raise "
                              f"can.bitrate or use fewer axes)")
        if clock is None:
            from retinject.vocab.clock import MonotonicClock

            clock = MonotonicClock()
        self.clock = clock
        self._own_bus = bus is None
        self.bus = bus
        # all per-cycle state lives in three preallocated arrays shared with the cycle kernel (layout: K.layout)
        self._max_drain = 16 + 8 * n
        lay = K.layout(n, self._max_drain)
        self._buf = np.zeros(lay["buf"], np.uint8)
        self._txmv = memoryview(self._buf)
        self._tx0 = lay["tx0"]
        S = self._S = np.zeros(lay["S"], np.int64)
        F = self._F = np.zeros(lay["F"])
        S[K.G_N] = n
        S[K.G_FAULT_AXIS] = -1
        S[K.G_QS_ON_FAULT] = 1 if c.quick_stop_on_fault else 0
        S[K.G_SYNC] = 1 if c.sync_producer else 0
        S[K.G_MAX_DRAIN] = self._max_drain
        S[K.G_RX0] = lay["fd0"]
        S[K.G_TX0] = lay["tx0"]
        S[K.G_POLL0] = lay["poll0"]
        S[K.G_TMPL0] = lay["tmpl0"]
        S[K.G_LFD] = -1
        S[K.G_PROBE_EVERY] = max(1, round(c.probe_ms * 1e-3 * self.rate_hz)) if c.probe_ms > 0 else 0
        S[K.G_LATE_N] = int(c.late_responses)
        F[K.P_JUMP_MIN] = self.jump_counts_min
        F[K.P_JUMP_PER_NS] = self.jump_counts_per_ns
        F[K.P_HB_LIM_NS] = self.hb_consumer_ns
        F[K.P_TPDO_LIM] = self.tpdo_timeout
        F[K.P_TRAVEL] = self.travel_counts
        F[K.P_VLIM] = self.v_limit_counts
        F[K.P_CPM] = self.counts_per_m
        F[K.P_INV_CPM] = 1.0 / self.counts_per_m
        F[K.P_RESP_LIM_NS] = int(c.max_response_ms) * 1_000_000
        # motion supervision: window (counts) + lag allowance (s) x the recent peak commanded axis speed
        self.following_window_counts = float(r.following_window) * self.counts_per_m
        self.following_lag_s = float(r.following_lag_ms) * 1e-3
        F[K.P_FE_MIN] = self.following_window_counts
        F[K.P_FE_LAG_S] = self.following_lag_s
        self.fb = CanFeedback(n, S, F)
        self.lifecycle = Lifecycle.UNCONFIGURED
        self._pump = None
        self._lockstep_pump = None
        # COB-ID -> (kind, axis); kinds 1 TPDO1, 2 TPDO2, 3 EMCY, 4 heartbeat (also as kind << 8 | axis for the kernel)
        self._cob: dict[int, tuple[int, int]] = {}
        S[K.LUT0:K.LUT0 + K.LUT_N] = -1
        for i, nid in enumerate(self.nodes):
            for kind, base in ((1, 0x180), (2, 0x280), (3, 0x80), (4, 0x700), (5, 0x580)):
                self._cob[base + nid] = (kind, i)
                S[K.LUT0 + base + nid] = kind << 8 | i
        # the truth per axis: rows of S (views), written by start-up code and the kernel
        ax = S[K.AX0:K.AX0 + K.NA * n].reshape(K.NA, n)
        self._last_hb_ns = ax[K.A_LAST_HB]
        self._have_pos = ax[K.A_HAVE_POS]
        self._pos = ax[K.A_POS]
        self._vel = ax[K.A_VEL]
        self._sw = ax[K.A_SW]
        self._st = ax[K.A_ST]
        self._nmt = ax[K.A_NMT]
        self._fresh = ax[K.A_FRESH]
        self._emcy = ax[K.A_EMCY]
        self._tpdo_ns = ax[K.A_TPDO_NS]
        self._cmd_counts = ax[K.A_CMD]
        self._vin = np.zeros(n)
        # preallocated frames: wire records for the kernel, python-can messages for other buses and quick_stop()
        self._sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
        self._hb = can.Message(arbitration_id=0x700 + c.master_node_id, data=bytearray([NMT_OPERATIONAL]),
                               is_extended_id=False)
        self._rpdo = [can.Message(arbitration_id=0x200 + nid, data=bytearray(6), is_extended_id=False)
                      for nid in self.nodes]
        probe = bytes([0x40, K.PROBE_INDEX & 0xFF, K.PROBE_INDEX >> 8, 1, 0, 0, 0, 0])
        self._probe = [can.Message(arbitration_id=0x600 + nid, data=bytearray(probe), is_extended_id=False)
                       for nid in self.nodes]
        recs = [(0x200 + nid, 6, b"") for nid in self.nodes] + ([(0x80, 0, b"")] if c.sync_producer else [])
        for k, (cob, dlc, data) in enumerate(recs):
            _REC.pack_into(self._buf, self._tx0 + k * K.REC, K.KIND_FRAME, 0, dlc, 0, cob, 0.0, data)
        tmpl = [(0x700 + c.master_node_id, 1, bytes([NMT_OPERATIONAL]))] + [(0x600 + nid, 8, probe) for nid in self.nodes]
        for k, (cob, dlc, data) in enumerate(tmpl):
            _REC.pack_into(self._buf, lay["tmpl0"] + k * K.REC, K.KIND_FRAME, 0, dlc, 0, cob, 0.0, data)
        base = list(self._rpdo) + ([self._sync] if c.sync_producer else [])
        self._out_sync = base
        self._out_sync_hb = base + [self._hb]
        self._send_many = None
        self._attach_raw()
        self._state_check_every = max(1, int(self.rate_hz // 50))
        self.startup_s = float("nan")

    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    @lifecycle.setter
    def lifecycle(self, v: Lifecycle) -> None:
        self._lifecycle = v
        self._configured = v is not Lifecycle.UNCONFIGURED
        self._active = v is Lifecycle.ACTIVE
        self._S[K.G_ACTIVE] = 1 if self._active else 0
        self.fb.lifecycle = v

    @property
    def _qs(self) -> bool:
        """Quick stop latched (all axes get controlword 0x02 and velocity 0 until ``recover()``)."""
        return bool(self._S[K.G_QS])

    @_qs.setter
    def _qs(self, v: bool) -> None:
        self._S[K.G_QS] = 1 if v else 0

    # ---- helpers ------------------------------------------------------------------------------------------
    def _open_bus(self) -> None:
        if self.bus is None:
            c = self.cfg.can
            try:
                self.bus = can.Bus(interface=c.interface, channel=c.channel, bitrate=c.bitrate)
            except Exception as e:  # python-can raises several kinds for a missing adapter
                raise Cia402StartupError(f"cannot open CAN interface {c.interface!r} channel {c.channel!r}: {e}") from None

    def _now_s(self) -> float:
        """Time for start-up timeouts: the injected clock in lockstep (a pump advances it), else real time
        (so that a simulated clock that nobody advances can never make a wait endless)."""
        if self._pump is not None:
            return self.clock.now_ns() * 1e-9
        return time.monotonic()

    def _send(self, cob: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        except can.CanError as e:
            raise Cia402StartupError(f"CAN send of 0x{cob:03X} failed: {e}") from None

    def _recv_wait(self, timeout_s: float):
        if self._pump is None:
            return self.bus.recv(timeout_s)
        m = self.bus.recv(0.0)
        if m is None:
            self._pump()
            m = self.bus.recv(0.0)
        return m

    def _note_startup_frame(self, m) -> None:
        """Frames that are not the awaited answer: log EMCY and track heartbeats during start-up."""
        kind_axis = self._cob.get(m.arbitration_id)
        if kind_axis is None or m.is_error_frame:
            return
        kind, i = kind_axis
        if kind == 3 and len(m.data) >= 2:
            code = _EMCY.unpack_from(m.data)[0]
            if code:
                log.warning("node %d: EMCY 0x%04X %s (outside the cycle)", self.nodes[i], code, emcy_text(code))
        elif kind == 4 and len(m.data) >= 1:
            self._last_hb_ns[i] = self.clock.now_ns()
            self._nmt[i] = m.data[0]
        elif kind == 2 and len(m.data) == 2:
            sw = _U16.unpack_from(m.data)[0]
            self._sw[i] = sw
            self._st[i] = int(state_of_statusword(sw))

    # ---- SDO client: one generator per node, all nodes advanced together ----------------------------------
    def _run_jobs(self, jobs: dict[int, object], what: str, timeout: float | None = None,
                  isolate: bool = False) -> dict[int, object]:
        """Run per-node generators that yield SDO requests (8 bytes) and receive the answer frame.
        ``isolate``: a failing node gets its error (an Exception) as result instead of stopping the others."""
        timeout = float(self.cfg.can.startup_timeout_s) if timeout is None else timeout
        results: dict[int, object] = {}
        cur: dict[int, tuple] = {}  # node -> (generator, request, deadline, description)

        def advance(nid, gen, answer):
            try:
                req = gen.send(answer)
            except StopIteration as st:
                results[nid] = st.value
                cur.pop(nid, None)
                return
            except Cia402StartupError as e:
                if not isolate:
                    raise
                results[nid] = e
                cur.pop(nid, None)
                return
            if req[0] == "sdo":
                self._send(0x600 + nid, req[1])
                cur[nid] = (gen, req, self._now_s() + timeout, req[2])
            elif req[0] == "sleep":
                cur[nid] = (gen, req, self._now_s() + req[1], "sleep")

        for nid, gen in jobs.items():
            advance(nid, gen, None)
        while cur:
            m = self._recv_wait(0.002)
            now = self._now_s()
            if m is not None:
                cob = m.arbitration_id
                nid = cob - 0x580
                if 0x581 <= cob <= 0x5FF and nid in cur and cur[nid][1][0] == "sdo" and not m.is_error_frame:
                    req, d = cur[nid][1][1], m.data
                    # an answer names the object it answers: one to another request (a response probe of the
                    # cycle, still in flight) is not this request's answer
                    if len(d) < 4 or bytes(d[1:4]) == req[1:4] or (d[0] & 0xC0) == 0:  # (segments name none)
                        advance(nid, cur[nid][0], m)
                else:
                    self._note_startup_frame(m)
            for nid, (gen, req, deadline, desc) in list(cur.items()):
                if now >= deadline:
                    if req[0] == "sleep":
                        advance(nid, gen, None)
                    else:
                        gen.close()
                        err = Cia402StartupError(f"node {nid}: no SDO answer to {desc} within {timeout:g} s ({what})")
                        if not isolate:
                            raise err
                        results[nid] = err
                        cur.pop(nid, None)
        return results

    @staticmethod
    def _sdo_write(nid: int, idx: int, sub: int, fmt: str, value: int, name: str):
        raw = struct.pack(fmt, value)
        n = len(raw)
        req = bytes([0x23 | ((4 - n) << 2), idx & 0xFF, idx >> 8, sub]) + raw + bytes(4 - n)
        desc = f"writing 0x{idx:04X}:{sub} ({name}) = {value}"
        ans = yield ("sdo", req, desc)
        d = ans.data
        if len(d) >= 8 and d[0] == 0x80:
            code = struct.unpack_from("<I", d, 4)[0]
            raise Cia402StartupError(f"node {nid}: {desc}: drive answered {_abort_text(code)}")
        if len(d) < 4 or d[0] != 0x60 or (d[1] | d[2] << 8) != idx or d[3] != sub:
            raise Cia402StartupError(f"node {nid}: {desc}: unexpected SDO answer {bytes(d).hex()}")

    @staticmethod
    def _sdo_read(nid: int, idx: int, sub: int, fmt: str | None, name: str, missing_ok: bool = False):
        desc = f"reading 0x{idx:04X}:{sub} ({name})"
        ans = yield ("sdo", bytes([0x40, idx & 0xFF, idx >> 8, sub, 0, 0, 0, 0]), desc)
        d = ans.data
        if len(d) >= 8 and d[0] == 0x80:
            code = struct.unpack_from("<I", d, 4)[0]
            if missing_ok and code in (0x06020000, 0x06090011):
                return None
            raise Cia402StartupError(f"node {nid}: {desc}: drive answered {_abort_text(code)}")
        if len(d) < 8 or (d[0] & 0xE0) != 0x40 or (d[1] | d[2] << 8) != idx or d[3] != sub:
            raise Cia402StartupError(f"node {nid}: {desc}: unexpected SDO answer {bytes(d).hex()}")
        if d[0] & 0x02:  # expedited
            n = 4 - ((d[0] >> 2) & 3) if d[0] & 0x01 else 4
            raw = bytes(d[4:4 + n])
        else:  # segmented
            size = struct.unpack_from("<I", d, 4)[0] if d[0] & 0x01 else None
            buf = bytearray()
            t = 0
            while True:
                ans = yield ("sdo", bytes([0x60 | t << 4, 0, 0, 0, 0, 0, 0, 0]), desc + " (segment)")
                s = ans.data
                if len(s) >= 8 and s[0] == 0x80:
                    raise Cia402StartupError(f"node {nid}: {desc}: drive answered {_abort_text(struct.unpack_from('<I', s, 4)[0])}")
                if len(s) < 8 or (s[0] & 0xE0) != 0 or ((s[0] >> 4) & 1) != t:
                    raise Cia402StartupError(f"node {nid}: {desc}: bad SDO segment {bytes(s).hex()}")
                buf += s[1:8 - ((s[0] >> 1) & 7)]
                t ^= 1
                if s[0] & 0x01:
                    break
                if len(buf) > 4096:
                    raise Cia402StartupError(f"node {nid}: {desc}: answer longer than 4096 bytes")
            raw = bytes(buf[:size] if size is not None else buf)
            if fmt is None:
                return raw
        if fmt is None:
            return raw
        if len(raw) < struct.calcsize(fmt):
            raise Cia402StartupError(f"node {nid}: {desc}: answered {len(raw)} bytes, expected {struct.calcsize(fmt)}")
        return struct.unpack_from(fmt, raw)[0]

    def _wait_state(self, nid: int, want: DS402, step: str):
        timeout = float(self.cfg.can.startup_timeout_s)
        t_end = self._now_s() + timeout
        while True:
            sw = yield from self._sdo_read(nid, 0x6041, 0, "<H", "statusword")
            st = state_of_statusword(sw)
            if st is want:
                return sw
            if st in (DS402.FAULT, DS402.FAULT_REACTION_ACTIVE) and want is not DS402.FAULT:
                code = yield from self._sdo_read(nid, 0x603F, 0, "<H", "error code", missing_ok=True)
                raise Cia402StartupError(f"node {nid}: {step}: statusword 0x6041 = 0x{sw:04X} ({st.name}), "
                                         f"error code 0x603F = 0x{(code or 0):04X}, expected {want.name}")
            if self._now_s() > t_end:
                raise Cia402StartupError(f"node {nid}: {step}: statusword 0x6041 = 0x{sw:04X} ({st.name}) after "
                                         f"{timeout:g} s, expected {want.name}")
            yield ("sleep", 0.001)

    def _enable(self, nid: int):
        """Fault reset if needed, then the 402 walk to OPERATION ENABLED (all over SDO)."""
        W = self._sdo_write
        sw = yield from self._sdo_read(nid, 0x6041, 0, "<H", "statusword")
        st = state_of_statusword(sw)
        if st is DS402.FAULT_REACTION_ACTIVE:
            sw = yield from self._wait_state(nid, DS402.FAULT, "waiting for the fault reaction to end")
            st = DS402.FAULT
        if st is DS402.FAULT:
            code = yield from self._sdo_read(nid, 0x603F, 0, "<H", "error code", missing_ok=True)
            log.warning("node %d: in FAULT at start-up, error code 0x603F = 0x%04X; fault reset", nid, code or 0)
            yield from W(nid, 0x6040, 0, "<H", 0x00, "controlword")
            yield from W(nid, 0x6040, 0, "<H", CW_FAULT_RESET, "controlword (fault reset)")
            t_end = self._now_s() + float(self.cfg.can.startup_timeout_s)
            while True:
                sw = yield from self._sdo_read(nid, 0x6041, 0, "<H", "statusword")
                st = state_of_statusword(sw)
                if st is not DS402.FAULT:
                    break
                if self._now_s() > t_end:
                    raise Cia402StartupError(f"node {nid}: fault reset: still FAULT (statusword 0x6041 = 0x{sw:04X}, "
                                             f"error code 0x603F = 0x{(code or 0):04X})")
                yield ("sleep", 0.001)
        yield from W(nid, 0x60FF, 0, "<i", 0, "target velocity")
        if st is DS402.QUICK_STOP_ACTIVE or st is DS402.OPERATION_ENABLED:
            yield from W(nid, 0x6040, 0, "<H", CW_DISABLE_VOLTAGE, "controlword (disable voltage)")
            yield from self._wait_state(nid, DS402.SWITCH_ON_DISABLED, "disable voltage")
        yield from W(nid, 0x6040, 0, "<H", CW_SHUTDOWN, "controlword (shutdown)")
        yield from self._wait_state(nid, DS402.READY_TO_SWITCH_ON, "shutdown -> READY TO SWITCH ON")
        yield from W(nid, 0x6040, 0, "<H", CW_SWITCH_ON, "controlword (switch on)")
        yield from self._wait_state(nid, DS402.SWITCHED_ON, "switch on -> SWITCHED ON")
        yield from W(nid, 0x6040, 0, "<H", CW_ENABLE_OPERATION, "controlword (enable operation)")
        sw = yield from self._wait_state(nid, DS402.OPERATION_ENABLED, "enable operation -> OPERATION ENABLED")
        pos = yield from self._sdo_read(nid, 0x6064, 0, "<i", "position actual value")
        return sw, pos

    def _setup_node(self, nid: int):
        c, r = self.cfg.can, self.cfg.robot
        W, R = self._sdo_write, self._sdo_read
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
        if modes is not None and not modes & (1 << 8):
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
            yield from W(nid, 0x1006, 0, "<I", int(round(1e6 / self.rate_hz)), "communication cycle period (us)")
        yield from W(nid, 0x6007, 0, "<h", 3, "abort connection option code (quick stop)")
        yield from W(nid, 0x605A, 0, "<h", c.quick_stop_option, "quick stop option code")
        yield from W(nid, 0x6085, 0, "<I", int(round(r.quick_stop_decel * self.counts_per_m)), "quick stop deceleration")
        yield from W(nid, 0x6060, 0, "<b", 9, "modes of operation (CSV)")
        t_end = self._now_s() + float(c.startup_timeout_s)
        while True:
            mode = yield from R(nid, 0x6061, 0, "<b", "modes of operation display")
            if mode == 9:
                break
            if self._now_s() > t_end:
                raise Cia402StartupError(f"node {nid}: modes of operation display 0x6061 = {mode}, expected 9 (CSV)")
            yield ("sleep", 0.001)
        return (yield from self._enable(nid))

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def configure(self, pump=None) -> None:
        """Start-up to OPERATION ENABLED (outside the loop); -> INACTIVE. Raises ``Cia402StartupError``."""
        if self.lifecycle is not Lifecycle.UNCONFIGURED:
            raise RuntimeError(f"configure() in lifecycle {self.lifecycle.name}")
        self._pump = self._lockstep_pump = pump
        t0 = time.monotonic()
        K.warm()
        self._open_bus()
        if pump is None:  # real time: refuse to take over drives that another master commands (nothing sent yet;
            try:          # no shutdown either: its disable commands would reach the other master's drives)
                self._refuse_if_other_master(OTHER_MASTER_LISTEN_S)
            except Cia402StartupError:
                self._pump = None
                if self._own_bus and self.bus is not None:
                    self.bus.shutdown()
                    self.bus = None
                raise
        try:
            for _ in range(1000):
                if self._recv_wait(0.0) is None:
                    break
            # NMT reset communication: comm objects back to defaults, application (and any FAULT) kept
            booted = set()
            for nid in self.nodes:
                self._send(0x000, bytes([0x82, nid]))
            t_end = self._now_s() + float(self.cfg.can.startup_timeout_s)
            while len(booted) < self.n_axes:
                m = self._recv_wait(0.002)
                if m is not None and not m.is_error_frame and (m.arbitration_id & 0x780) == 0x700 \
                        and len(m.data) >= 1 and m.data[0] == 0x00 and (m.arbitration_id & 0x7F) in self.nodes:
                    booted.add(m.arbitration_id & 0x7F)
                if self._now_s() > t_end:
                    missing = [n for n in self.nodes if n not in booted]
                    raise Cia402StartupError(f"node(s) {missing}: no boot-up (0x700+id, 0x00) within "
                                             f"{self.cfg.can.startup_timeout_s:g} s of NMT reset communication")
            res = self._run_jobs({nid: self._setup_node(nid) for nid in self.nodes}, "start-up")
            for nid in self.nodes:
                self._send(0x000, bytes([0x01, nid]))
            self._wait_operational()
        except BaseException:
            self._pump = None
            self.shutdown()
            raise
        self._take_enable_results(res)
        self._send_many = getattr(self.bus, "send_many", None)
        self._attach_raw()
        self._qs = False
        self._clear_fault()
        self.lifecycle = Lifecycle.INACTIVE
        self._pump = None
        self.startup_s = time.monotonic() - t0
        log.info("CiA 402 master: nodes %s OPERATION ENABLED in %.3f s; %s", self.nodes, self.startup_s, self.bus_load)

    def _refuse_if_other_master(self, window_s: float) -> None:
        """Listen ``window_s`` before start-up: a SYNC (0x080) or a heartbeat with our own master node id means
        another master is active on this bus (e.g. a second daemon); raise ``Cia402StartupError``."""
        own_hb = 0x700 + int(self.cfg.can.master_node_id)
        t_end = time.monotonic() + window_s
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return
            m = self.bus.recv(left)
            if m is None or m.is_error_frame or m.is_extended_id or m.is_remote_frame:
                continue
            what = "SYNC 0x080" if m.arbitration_id == 0x080 else (
                f"master heartbeat 0x{own_hb:03X}" if m.arbitration_id == own_hb else None)
            if what:
                c = self.cfg.can
                raise Cia402StartupError(f"another CANopen master is active on {c.interface} {c.channel} ({what} seen): "
                                         "refusing to take over the drives (is another retinject daemon running?)")

    def _take_enable_results(self, res: dict) -> None:
        now = self.clock.now_ns()
        for i, nid in enumerate(self.nodes):
            sw, pos = res[nid]
            self._sw[i] = sw
            self._st[i] = int(state_of_statusword(sw))
            self._pos[i] = pos
            self._vel[i] = 0
            self._fresh[i] = 0
            self._last_hb_ns[i] = now
            self._tpdo_ns[i] = now
            self._have_pos[i] = True
            self._cmd_counts[i] = 0
        self._S[K.G_FOLLOW] = 0  # motion supervision starts again from the measured positions
        self._publish()

    def _publish(self) -> None:
        """The SI feedback rows from the counts (the integer rows are the state itself)."""
        fb = self.fb
        inv = 1.0 / self.counts_per_m
        np.multiply(fb.pos_counts, inv, out=fb.pos_m)
        np.multiply(fb.vel_counts, inv, out=fb.vel_m_s)

    def _wait_operational(self) -> None:
        """After NMT start: wait for an 'operational' heartbeat of every node (drains older frames in order)."""
        nmt = self._nmt
        for i in range(self.n_axes):
            nmt[i] = 0
        t_end = self._now_s() + float(self.cfg.can.startup_timeout_s)
        while True:
            m = self._recv_wait(0.002)
            if m is not None:
                self._note_startup_frame(m)
            if all(x == NMT_OPERATIONAL for x in nmt):
                return
            if self._now_s() > t_end:
                bad = {self.nodes[i]: f"0x{nmt[i]:02X}" for i in range(self.n_axes) if nmt[i] != NMT_OPERATIONAL}
                raise Cia402StartupError(f"node(s) {list(bad)}: heartbeat NMT state {bad} after NMT start, "
                                         f"expected 0x05 (operational)")

    def activate(self) -> None:
        """INACTIVE -> ACTIVE (commands allowed). Refused while a fault is latched or an axis is not enabled."""
        fb = self.fb
        if self.lifecycle is not Lifecycle.INACTIVE:
            raise RuntimeError(f"activate() in lifecycle {self.lifecycle.name}")
        if fb.reason != Reason.NONE or self._qs:
            raise RuntimeError(f"activate() refused: fault latched ({fb.describe()}); call recover()")
        bad = [self.nodes[i] for i in range(self.n_axes) if self._st[i] != _OE]
        if bad:
            raise RuntimeError(f"activate() refused: node(s) {bad} not OPERATION ENABLED")
        self.lifecycle = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """ACTIVE -> INACTIVE: the next cycles send zero velocity (the drives ramp down)."""
        if self.lifecycle is Lifecycle.ACTIVE:
            self.lifecycle = Lifecycle.INACTIVE

    def recover(self, pump=None) -> None:
        """Outside the loop: clear the latched fault, fault-reset and re-enable every drive; -> INACTIVE.
        ``pump``: as for ``configure`` (default: the one given to ``configure``)."""
        if self.lifecycle is Lifecycle.UNCONFIGURED:
            raise RuntimeError("recover() before configure()")
        self._pump = pump or self._lockstep_pump
        try:
            res = self._run_jobs({nid: self._enable(nid) for nid in self.nodes}, "recover")
            for nid in self.nodes:
                self._send(0x000, bytes([0x01, nid]))
            self._wait_operational()
        finally:
            self._pump = None
        self._take_enable_results(res)
        self._qs = False
        self._clear_fault()
        self.fb.bus_state = 0
        self.lifecycle = Lifecycle.INACTIVE

    # ---- cycle --------------------------------------------------------------------------------------------
    def _fault(self, reason: Reason, axis: int, code: int) -> None:
        """Latch a fault found on the Python side (the kernel latches its own in the same slots)."""
        S = self._S
        if S[K.G_REASON] == _R_NONE:
            S[K.G_REASON] = int(reason)
            S[K.G_FAULT_AXIS] = axis
            S[K.G_FAULT_CODE] = code
            if S[K.G_QS_ON_FAULT]:
                S[K.G_QS] = 1
        self._sync_fault()

    def _sync_fault(self) -> None:
        """Mirror the latched fault into the feedback; a latched fault takes the commands away (ACTIVE -> INACTIVE)."""
        S, fb = self._S, self.fb
        if S[K.G_REASON] == _R_NONE:
            return
        fb.reason = Reason(int(S[K.G_REASON]))
        axis = int(S[K.G_FAULT_AXIS])
        fb.fault_node = self.nodes[axis] if axis >= 0 else 0
        fb.fault_axis = axis
        fb.fault_code = int(S[K.G_FAULT_CODE])
        if self._active:
            self.lifecycle = Lifecycle.INACTIVE

    def _clear_fault(self) -> None:
        S, fb = self._S, self.fb
        S[K.G_REASON], S[K.G_FAULT_AXIS], S[K.G_FAULT_CODE] = _R_NONE, -1, 0
        fb.reason, fb.fault_node, fb.fault_axis, fb.fault_code = Reason.NONE, 0, -1, 0

    def cycle(self, axis_vel_m_s, now_ns: int | None = None) -> CanFeedback:
        """One control period: read feedback, check, send set-points + SYNC. Never raises for faults.
        ``axis_vel_m_s``: (n_axes,) axis velocities in m/s (ignored unless ACTIVE); ``now_ns``: the loop's clock.
        The work is ``drivers.can.cycle_kernel.run_cycle``; on a raw port (the test bus) it also does the I/O."""
        fb = self.fb
        if not self._configured:
            fb.ok = False
            return fb
        now = self.clock.now_ns() if now_ns is None else now_ns
        fb.cycle += 1
        fb.t_ns = now
        S = self._S
        S[K.G_HB] = 0 if fb.cycle % self.hb_every else 1
        if fb.cycle % self._state_check_every == 0:
            self._check_bus_state()
        try:
            self._vin[:] = axis_vel_m_s
        except (TypeError, ValueError):  # not n numbers: nothing is commanded, and it is a fault
            self._vin[:] = np.nan
        raw = self._raw
        if raw is not None and raw.raw_port_usable:
            if raw.raw_port_generation != self._raw_gen:
                self._load_raw_fds()
            S[K.G_RAW] = 1
            _run_cycle(self._buf, S, self._F, self._vin, 0, now)
        else:
            S[K.G_RAW] = 0
            _run_cycle(self._buf, S, self._F, self._vin, self._feed(), now)
            self._send_messages()
        if S[K.G_EV]:
            self._events()
        return fb

    def _check_bus_state(self) -> None:
        st = self.bus.state
        if st is _BUS_ERROR:
            self.fb.bus_state = 2
            self._fault(_BUS_OFF, -1, 0)
        elif st is _BUS_PASSIVE:
            if self.fb.bus_state < 1:
                self.fb.bus_state = 1
            self._fault(_CAN_ERROR, -1, 0)

    def _feed(self) -> int:
        """Any python-can bus: drain received messages (non-blocking) into the kernel's records; returns bytes."""
        bus, buf, nrx, cap = self.bus, self._buf, 0, self._max_drain * K.REC
        pack = _REC.pack_into
        try:
            while nrx < cap:
                m = bus.recv(0.0)
                if m is None:
                    break
                d = m.data
                nd = len(d) if d is not None else 0
                flags = ((K.F_EXT if m.is_extended_id else 0) | (K.F_RTR if m.is_remote_frame else 0)
                         | (K.F_ERR if m.is_error_frame else 0))
                pack(buf, nrx, K.KIND_FRAME, flags, nd if nd < 255 else 255, 0, m.arbitration_id & 0xFFFFFFFF, 0.0,
                     bytes(d[:64]) if nd else b"")
                nrx += K.REC
        except Exception:  # noqa: BLE001 - a broken interface must not kill the loop
            self.fb.send_errors += 1
            self._fault(_CAN_ERROR, -1, 0)
        return nrx

    def _send_messages(self) -> None:
        """Any python-can bus: the kernel's set-points into the preallocated messages, then send them."""
        mv, t0, S = self._txmv, self._tx0 + K.DATA, self._S
        for i, msg in enumerate(self._rpdo):
            o = t0 + i * K.REC
            msg.data[0:6] = mv[o:o + 6]
        out = self._out_sync_hb if S[K.G_HB] else self._out_sync
        if S[K.G_PROBE_MASK]:
            mask, sub = int(S[K.G_PROBE_MASK]), int(S[K.G_PROBE_SUB])
            out = list(out)
            for i, msg in enumerate(self._probe):
                if mask >> i & 1:
                    msg.data[3] = sub
                    out.append(msg)
        bus = self.bus
        try:
            if self._send_many is not None:
                self._send_many(out)
            else:
                for msg in out:
                    bus.send(msg)
        except can.CanError:
            self._send_failed()

    def _send_failed(self) -> None:
        self.fb.send_errors += 1
        if self.bus.state is _BUS_ERROR:
            self.fb.bus_state = 2
            self._fault(_BUS_OFF, -1, 0)
        else:
            self._fault(_CAN_ERROR, -1, 0)

    def _attach_raw(self) -> None:
        """Use the bus's raw port (the test bus) when it has one and ``can.raw_port`` allows it."""
        bus = self.bus
        self._raw = bus if self.cfg.can.raw_port and hasattr(bus, "raw_port_fds") else None
        self._raw_gen = -1

    def _load_raw_fds(self) -> None:
        raw, S = self._raw, self._S
        gen = raw.raw_port_generation
        rx, tx, lfd = raw.raw_port_fds()
        rx, tx = rx[:K.MAX_FDS], tx[:K.MAX_FDS]
        f0 = int(S[K.G_RX0])
        S[f0:f0 + len(rx)] = rx
        S[f0 + K.MAX_FDS:f0 + K.MAX_FDS + len(tx)] = tx
        S[K.G_NRXFD], S[K.G_NTXFD], S[K.G_LFD] = len(rx), len(tx), lfd
        self._raw_gen = gen

    def _events(self) -> None:
        """What the kernel left for Python (rare): a new fault, and the raw port's membership / state changes."""
        S = self._S
        ev = int(S[K.G_EV])
        S[K.G_EV] = 0
        if ev & K.EV_FAULT:
            self._sync_fault()
        raw = self._raw
        if raw is None or not ev & ~K.EV_FAULT:
            return
        f0 = int(S[K.G_RX0])
        if ev & K.EV_DROPPED:
            raw.dropped += int(S[K.G_DROPPED])
            S[K.G_DROPPED] = 0
        if ev & K.EV_EOF:
            mask, S[K.G_EOF_MASK] = int(S[K.G_EOF_MASK]), 0
            for f in range(int(S[K.G_NRXFD])):
                if mask >> f & 1:
                    raw.raw_port_lost(int(S[f0 + f]))
        if ev & K.EV_TXGONE:
            mask, S[K.G_TXGONE_MASK] = int(S[K.G_TXGONE_MASK]), 0
            for f in range(int(S[K.G_NTXFD])):
                if mask >> f & 1:
                    raw.raw_port_tx_lost(int(S[f0 + K.MAX_FDS + f]))
        if ev & K.EV_STATE:
            raw.raw_port_state(int(S[K.G_STATE_CODE]))
        if ev & K.EV_NEWCOMER:  # the kernel held this cycle's frames back: send them to everyone, newcomer included
            try:
                raw.raw_send(bytes(self._txmv[self._tx0:self._tx0 + int(S[K.G_NTX])]))
            except can.CanError:
                self._send_failed()

    def quick_stop(self) -> None:
        """Quick stop every axis now (controlword 0x02 by RPDO + SYNC); latched until ``recover()``."""
        self._qs = True
        self.fb.quick_stop = True
        if self.lifecycle is Lifecycle.UNCONFIGURED or self.bus is None:
            return
        try:
            for msg in self._rpdo:
                _RPDO.pack_into(msg.data, 0, CW_QUICK_STOP, 0)
                self.bus.send(msg)
            if self.cfg.can.sync_producer:
                self.bus.send(self._sync)
        except can.CanError:
            self.fb.send_errors += 1

    # ---- shutdown -----------------------------------------------------------------------------------------
    def _disable_job(self, nid: int):
        W, R = self._sdo_write, self._sdo_read
        sw = yield from R(nid, 0x6041, 0, "<H", "statusword")
        st = state_of_statusword(sw)
        if st is DS402.OPERATION_ENABLED:
            yield from W(nid, 0x6040, 0, "<H", CW_QUICK_STOP, "controlword (quick stop)")
        # the master stops cycling now: switch the drive's watchdogs off so that they do not fire
        yield from W(nid, 0x1016, 1, "<I", 0, "consumer heartbeat time (off)")
        if self.cfg.can.sync_producer:
            yield from W(nid, 0x1006, 0, "<I", 0, "communication cycle period (off)")
        t_end = self._now_s() + min(2.0, float(self.cfg.can.startup_timeout_s))
        while self._now_s() < t_end:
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

    def shutdown(self, pump=None) -> dict[int, str]:
        """Leave every drive disabled (SWITCH ON DISABLED, NMT pre-operational); never raises. Returns the final
        state per node (or the error text). ``pump``: as for ``configure`` (default: the one given to it)."""
        out: dict[int, str] = {}
        if self.bus is None:
            self.lifecycle = Lifecycle.UNCONFIGURED
            return out
        self._qs = True
        pump = pump or self._pump or self._lockstep_pump
        self._pump = None
        try:
            if self.lifecycle is not Lifecycle.UNCONFIGURED:
                self.quick_stop()
            # all nodes together, isolated: one dead drive does not spoil the others
            self._pump = pump
            try:
                res = self._run_jobs({nid: self._disable_job(nid) for nid in self.nodes}, "shutdown",
                                     timeout=0.5, isolate=True)
            except Exception as e:  # noqa: BLE001 - shutdown must go on (e.g. the bus itself failed)
                res = {nid: e for nid in self.nodes}
            for nid in self.nodes:
                r = res.get(nid)
                if isinstance(r, DS402):
                    out[nid] = r.name
                else:
                    out[nid] = f"error: {r}"
                    log.error("shutdown: %s", r)
            for nid in self.nodes:
                try:
                    self.bus.send(can.Message(arbitration_id=0, data=bytes([0x80, nid]), is_extended_id=False))
                except Exception:  # noqa: BLE001
                    pass
        finally:
            self._pump = None
            self.lifecycle = Lifecycle.UNCONFIGURED
            self.fb.ok = False
            if self._own_bus and self.bus is not None:
                try:
                    self.bus.shutdown()
                except Exception:  # noqa: BLE001
                    pass
                self.bus = None
        return out

    def __enter__(self) -> "Cia402Master":
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()
