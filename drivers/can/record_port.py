"""Record port: an optional, zero-copy interface a python-can bus may offer next to ``send``/``recv``.

A bus that carries frames as the fixed wire records of ``retinject.drivers.can.wire`` over file descriptors (the test bus
``retinject_uds``: one seqpacket connection per peer) can let a caller do the I/O itself: read the records from
the receive fds and write them to the send fds with plain system calls, without a python-can ``Message`` per
frame. The CiA 402 master's cycle kernel does exactly that when the bus offers a port (``record_port(bus)``);
on any other bus (SocketCAN, PEAK, Kvaser, ``virtual``) it uses ``Message`` objects. The user of a bus asks for
the port once and otherwise knows nothing of the bus's interface (python-can's rule).

Contract of a ``RecordPort``:

- ``fds()`` -> ``(receive fds, send fds, listening fd or -1)``: valid until ``generation`` changes. A caller
  polls the listening fd (readable: a participant waits to join) and then lets the bus accept it before sending,
  so that a newcomer gets the frames of that cycle (``send_records``), as on a real bus.
- ``usable``: the port may be used now; when false the caller uses ``recv``/``send`` for this cycle (queued
  local frames, software filters, bus-off ...).
- What the caller finds is handed back: ``lost(fd)`` (end of file on a receive fd: the peer left),
  ``tx_lost(fd)`` (a send failed: the peer closed), ``apply_state(code)`` (a bus-state record, ``wire.STATE_CODE``),
  ``count_dropped(n)`` (frames a full peer refused). ``send_records(pkt)`` sends whole records through the bus.
"""
from __future__ import annotations

from abc import ABC, abstractmethod


class RecordPort(ABC):
    """Zero-copy record I/O on a bus's file descriptors (see the module docstring)."""

    __slots__ = ()

    @property
    @abstractmethod
    def generation(self) -> int:
        """Bumped on every membership change (the fds of ``fds()`` are stale then)."""

    @property
    @abstractmethod
    def usable(self) -> bool:
        """The port may be used now (else use the bus's ``recv``/``send``)."""

    @abstractmethod
    def fds(self) -> tuple[list[int], list[int], int]:
        """(fds to read, fds to send to, listening fd or -1), valid until ``generation`` changes."""

    @abstractmethod
    def lost(self, fd: int) -> None:
        """A read found end of file (or an error) on ``fd``: the peer left."""

    @abstractmethod
    def tx_lost(self, fd: int) -> None:
        """A send to ``fd`` failed (the peer closed): stop sending to it, keep reading what it sent."""

    @abstractmethod
    def apply_state(self, code: int) -> None:
        """A read found a bus-state record with ``code`` (``retinject.drivers.can.wire.STATE_CODE``)."""

    @abstractmethod
    def send_records(self, pkt: bytes) -> None:
        """Send whole wire records (1..``wire.MAX_BATCH``) to every peer, newcomers included; raises ``can.CanError``."""

    @abstractmethod
    def count_dropped(self, n: int) -> None:
        """``n`` frames were refused by a full peer (counted by the bus)."""


def record_port(bus) -> RecordPort | None:
    """The record port ``bus`` offers (its ``record_port()`` method), else None (a plain python-can bus)."""
    get = getattr(bus, "record_port", None)
    port = get() if callable(get) else None
    return port if isinstance(port, RecordPort) else None
