"""The two feeders of the cycle kernel (``retinject.drivers.can.cycle_kernel``): how its wire records meet a bus.

- ``MessageIO``: any python-can bus. ``feed()`` drains the received ``Message`` objects (non-blocking) into the
  kernel's receive region; ``send()`` copies the kernel's set-points into preallocated messages (RPDOs, SYNC,
  master heartbeat, response probes; data rewritten in place) and sends them (``send_many`` where the bus offers
  it). Also the messages ``Cia402Master.quick_stop`` sends.
- ``PortIO``: a bus's optional ``RecordPort`` (``retinject.drivers.can.record_port``; the test bus has one). ``ready()``
  says whether the kernel may do this cycle's I/O itself (and loads the port's fds into the kernel state when
  they changed); ``events(ev)`` hands what the kernel found (end of file, failed sends, injected bus states,
  dropped frames, a participant waiting to join) back to the port, outside the hot path.

Both write only into the preallocated arrays of the master (``buf``, ``S``); failures are reported through the
master's ``fault(reason, axis, code)`` and ``send_failed()`` callbacks. ``init_records`` writes the constant
parts of the transmit records (COB-IDs, lengths, templates) once.
"""
from __future__ import annotations

from typing import Callable

import can
import numpy as np

from retinject.drivers.can import cycle_kernel as K
from retinject.vocab.cia402 import COB_HEARTBEAT, COB_RPDO1, COB_SDO_RX, COB_SYNC, NMT_OPERATIONAL
from retinject.drivers.can.record_port import RecordPort
from retinject.drivers.can.wire import F_ERR, F_EXT, F_RTR, KIND_FRAME, RECORD
from retinject.vocab.states import Reason

_CAN_ERROR = Reason.CAN_ERROR


def probe_request() -> bytes:
    """The response probe: expedited SDO upload of ``K.PROBE_INDEX`` sub 1 (the kernel rewrites the sub-index)."""
    return bytes([0x40, K.PROBE_INDEX & 0xFF, K.PROBE_INDEX >> 8, 1, 0, 0, 0, 0])


def init_records(buf: np.ndarray, lay: dict, nodes, master_node_id: int, sync_producer: bool) -> None:
    """The constant parts of the kernel's transmit records: one RPDO per axis (+ SYNC) at ``tx0``; the master
    heartbeat and one response probe per axis as templates at ``tmpl0`` (layout ``K.layout``)."""
    recs = [(COB_RPDO1 + nid, 6, b"") for nid in nodes] + ([(COB_SYNC, 0, b"")] if sync_producer else [])
    for k, (cob, dlc, data) in enumerate(recs):
        RECORD.pack_into(buf, lay["tx0"] + k * K.REC, KIND_FRAME, 0, dlc, 0, cob, 0.0, data)
    tmpl = [(COB_HEARTBEAT + master_node_id, 1, bytes([NMT_OPERATIONAL]))] + \
        [(COB_SDO_RX + nid, 8, probe_request()) for nid in nodes]
    for k, (cob, dlc, data) in enumerate(tmpl):
        RECORD.pack_into(buf, lay["tmpl0"] + k * K.REC, KIND_FRAME, 0, dlc, 0, cob, 0.0, data)


class MessageIO:
    """The kernel on any python-can bus (see the module docstring). ``buf``/``S``: the master's kernel state."""

    def __init__(self, bus, buf: np.ndarray, S: np.ndarray, nodes, master_node_id: int, sync_producer: bool,
                 fault: Callable[[Reason, int, int], None], send_failed: Callable[[], None]) -> None:
        self.bus = bus
        self._buf = buf
        self._txmv = memoryview(buf)
        self._S = S
        self._tx0 = int(S[K.G_TX0])
        self._cap = int(S[K.G_MAX_DRAIN]) * K.REC
        self._fault = fault
        self._send_failed = send_failed
        self.sync = can.Message(arbitration_id=COB_SYNC, data=b"", is_extended_id=False)
        self.hb = can.Message(arbitration_id=COB_HEARTBEAT + master_node_id, data=bytearray([NMT_OPERATIONAL]),
                              is_extended_id=False)
        self.rpdo = [can.Message(arbitration_id=COB_RPDO1 + nid, data=bytearray(6), is_extended_id=False)
                     for nid in nodes]
        probe = probe_request()
        self._probe = [can.Message(arbitration_id=COB_SDO_RX + nid, data=bytearray(probe), is_extended_id=False)
                       for nid in nodes]
        base = list(self.rpdo) + ([self.sync] if sync_producer else [])
        self._out_sync = base
        self._out_sync_hb = base + [self.hb]
        self._send_many = getattr(bus, "send_many", None)  # python-can's optional batch send (the test bus has it)

    def feed(self) -> int:
        """Drain received messages (non-blocking) into the kernel's records; returns the bytes held."""
        bus, buf, nrx, cap = self.bus, self._buf, 0, self._cap
        pack = RECORD.pack_into
        try:
            while nrx < cap:
                m = bus.recv(0.0)
                if m is None:
                    break
                d = m.data
                nd = len(d) if d is not None else 0
                flags = ((F_EXT if m.is_extended_id else 0) | (F_RTR if m.is_remote_frame else 0)
                         | (F_ERR if m.is_error_frame else 0))
                pack(buf, nrx, KIND_FRAME, flags, nd if nd < 255 else 255, 0, m.arbitration_id & 0xFFFFFFFF, 0.0,
                     bytes(d[:64]) if nd else b"")
                nrx += K.REC
        except Exception:  # noqa: BLE001 - a broken interface must not kill the loop
            self._S[K.G_SEND_ERRORS] += 1
            self._fault(_CAN_ERROR, -1, 0)
        return nrx

    def send(self) -> None:
        """The kernel's set-points into the preallocated messages, then send them."""
        mv, t0, S = self._txmv, self._tx0 + K.DATA, self._S
        for i, msg in enumerate(self.rpdo):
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


class PortIO:
    """The kernel on a bus's ``RecordPort`` (see the module docstring)."""

    def __init__(self, port: RecordPort, buf: np.ndarray, S: np.ndarray, send_failed: Callable[[], None]) -> None:
        self.port = port
        self._S = S
        self._txmv = memoryview(buf)
        self._tx0 = int(S[K.G_TX0])
        self._send_failed = send_failed
        self._gen = -1

    def ready(self) -> bool:
        """The kernel may do this cycle's I/O on the port (its fds are loaded into the kernel state)."""
        port = self.port
        if not port.usable:
            return False
        if port.generation != self._gen:
            self._load_fds()
        return True

    def _load_fds(self) -> None:
        port, S = self.port, self._S
        gen = port.generation
        rx, tx, lfd = port.fds()
        rx, tx = rx[:K.MAX_FDS], tx[:K.MAX_FDS]
        f0 = int(S[K.G_RX0])
        S[f0:f0 + len(rx)] = rx
        S[f0 + K.MAX_FDS:f0 + K.MAX_FDS + len(tx)] = tx
        S[K.G_NRXFD], S[K.G_NTXFD], S[K.G_LFD] = len(rx), len(tx), lfd
        self._gen = gen

    def events(self, ev: int) -> None:
        """Hand the kernel's port events (``ev``: ``K.EV_*`` bits other than ``EV_FAULT``) to the port."""
        port, S = self.port, self._S
        f0 = int(S[K.G_RX0])
        if ev & K.EV_DROPPED:
            port.count_dropped(int(S[K.G_DROPPED]))
            S[K.G_DROPPED] = 0
        if ev & K.EV_EOF:
            mask, S[K.G_EOF_MASK] = int(S[K.G_EOF_MASK]), 0
            for f in range(int(S[K.G_NRXFD])):
                if mask >> f & 1:
                    port.lost(int(S[f0 + f]))
        if ev & K.EV_TXGONE:
            mask, S[K.G_TXGONE_MASK] = int(S[K.G_TXGONE_MASK]), 0
            for f in range(int(S[K.G_NTXFD])):
                if mask >> f & 1:
                    port.tx_lost(int(S[f0 + K.MAX_FDS + f]))
        if ev & K.EV_STATE:
            port.apply_state(int(S[K.G_STATE_CODE]))
        if ev & K.EV_NEWCOMER:  # the kernel held this cycle's frames back: send them to everyone, newcomer included
            try:
                port.send_records(bytes(self._txmv[self._tx0:self._tx0 + int(S[K.G_NTX])]))
            except can.CanError:
                self._send_failed()
