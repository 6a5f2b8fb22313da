"""A CAN bus that crosses processes on one host: python-can interface ``retinject_uds``.

``can.Bus(interface="retinject_uds", channel="retinject0")`` joins channel ``retinject0``; every participant
(bus instance, in any process of this host) receives every frame the others send, like a real CAN bus
(not its own frames unless ``receive_own_messages=True``). ``python -m can.logger -i retinject_uds -c X`` and
``python -m can.player -i retinject_uds -c X file.log`` work unchanged (entry point in pyproject.toml).

Design (why not datagrams or a broker):
- A channel is a directory, ``$RETINJECT_CAN_DIR/<channel>`` (default ``/tmp/retinject-can/<channel>``), holding
  one listening ``SOCK_SEQPACKET`` Unix socket per participant (``p-<pid>-<n>.sock``). A new participant connects
  to every socket it finds; each pair shares one connection. Unix *datagram* sockets were rejected: the kernel
  limits a receiver's queue to ``net.unix.max_dgram_qlen`` datagrams (10 on these machines), so a receiver
  delayed by one host pause (~5 ms) would lose frames. Seqpacket connections keep message boundaries and
  per-connection order and are limited by bytes (the socket buffer, ~hundreds of frames) instead. A broker
  process was rejected because it adds a scheduling hop to every frame and is a single point of failure.
- Per-sender order: one connection per pair, in order. No global order across senders is promised.
- A dead participant never blocks the others: every send is non-blocking (``MSG_DONTWAIT``); a peer whose buffer
  is full loses that frame (counted in ``dropped``), a peer that closed or crashed (EOF / EPIPE) is forgotten,
  and a stale socket file of a crashed process (connection refused) is removed by the next participant joining.
- Receiving waits in one ``epoll`` over all connections plus the listening socket (``fileno()`` is the epoll fd,
  so python-can's asyncio Notifier works too). ``recv(timeout=0)`` costs one ``epoll_wait`` when idle: cheap
  enough for a 500 Hz loop.
- Bus errors are injectable, visible through python-can's ``state`` (``can.BusState``) and error frames in
  SocketCAN's convention (``is_error_frame``, id bit 0x04 controller problem with data[1] 0x10/0x20 RX/TX error
  passive, id bit 0x40 bus-off). ``UdsBus.inject_state(channel, state)`` sets it on every participant of a
  channel (from any process), ``bus.state = ...`` on one. In ``BusState.ERROR`` (bus-off) ``send`` raises
  ``can.CanOperationError`` and received frames are discarded, as a controller that left the bus would.

Wire format: one fixed 80-byte record per frame (``retinject.drivers.can.wire``); kind 0 = CAN frame, kind 1 = state
injection. A packet carries one record, or up to ``MAX_BATCH`` records from ``send_many`` (an extension of this
bus: one system call for all frames of a control cycle; a system call after a sleep is most of the driver's cost
per cycle, see ``benchmarks/bench_can.py``). Receivers see the frames one by one, in order.

Record port: ``bus.record_port()`` gives a ``retinject.drivers.can.record_port.RecordPort`` over this participant's
sockets, for a caller that reads and writes the wire records itself (the CiA 402 master's cycle kernel: one
``recv`` per packet and one ``send`` per peer, no ``Message`` objects).
"""
from __future__ import annotations

import collections
import errno
import os
import select
import socket
import time
from pathlib import Path

import can
from can import BusState, CanOperationError, Message

from retinject.drivers.can.record_port import RecordPort
from retinject.drivers.can.wire import (CODE_STATE as _CODE_STATE, F_BRS as _F_BRS, F_ERR as _F_ERR, F_ESI as _F_ESI,
                              F_EXT as _F_EXT, F_FD as _F_FD, F_RTR as _F_RTR, KIND_FRAME as _KIND_FRAME,
                              KIND_STATE as _KIND_STATE, MAX_BATCH, MAX_DATA, RECORD as _PKT,
                              STATE_CODE as _STATE_CODE)
# SocketCAN error frame convention (linux/can/error.h)
CAN_ERR_CRTL = 0x00000004
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
_SNDBUF = 1 << 20
_NO_FDS: list = []
_RECV_SIZE = _PKT.size * MAX_BATCH
_new_message = object.__new__


def rx_message(arb: int, ext: bool, rtr: bool, err: bool, fd: bool, brs: bool, esi: bool, dlc: int, data,
               channel: str) -> Message:
    """A received ``can.Message`` (timestamp now, ``is_rx``), its slots filled directly: ``Message.__init__``
    validates and converts every field (~6 us on a cold cache); these fields were validated by the sender's
    ``Message`` already (same object, same types)."""
    m = _new_message(Message)
    m.timestamp = time.time()
    m.arbitration_id = arb
    m.is_extended_id = ext
    m.is_remote_frame = rtr
    m.is_error_frame = err
    m.is_fd = fd
    m.bitrate_switch = brs
    m.error_state_indicator = esi
    m.dlc = dlc
    m.data = bytearray(data)
    m.channel = channel
    m.is_rx = True
    return m


class _SignalWakeup:
    """One process-wide self-pipe installed with ``signal.set_wakeup_fd`` (main thread only, and only when the
    application has none of its own, e.g. asyncio's): every bus of this process also waits on its read end, so a
    signal that arrives just before ``epoll_wait`` blocks (the C handler has run, the Python handler is pending)
    wakes the wait at once and the Python handler runs - python-can's ``can.logger`` ends on the
    ``KeyboardInterrupt`` of Ctrl-C / SIGINT that reaches its ``recv`` loop."""

    rfd = -1
    wfd = -1
    users = 0

    @classmethod
    def acquire(cls) -> int:
        """The read fd to wait on, or -1 (not the main thread, or the application has its own wakeup fd)."""
        import signal
        import threading

        if cls.rfd >= 0:
            cls.users += 1
            return cls.rfd
        if threading.current_thread() is not threading.main_thread():
            return -1
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)
        try:
            old = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        except (ValueError, OSError):
            os.close(r)
            os.close(w)
            return -1
        if old != -1:  # someone else's: put it back and do without
            signal.set_wakeup_fd(old)
            os.close(r)
            os.close(w)
            return -1
        cls.rfd, cls.wfd, cls.users = r, w, 1
        return r

    @classmethod
    def release(cls) -> None:
        import signal
        import threading

        if cls.rfd < 0:
            return
        cls.users -= 1
        if cls.users > 0:
            return
        if threading.current_thread() is threading.main_thread():
            try:
                old = signal.set_wakeup_fd(-1)
                if old not in (-1, cls.wfd):  # not ours any more: leave the other in place
                    signal.set_wakeup_fd(old)
            except (ValueError, OSError):
                pass
            for fd in (cls.rfd, cls.wfd):
                try:
                    os.close(fd)
                except OSError:
                    pass
            cls.rfd = cls.wfd = -1
        else:  # cannot uninstall from here: keep the pipe for the next bus
            cls.users = 0

    @classmethod
    def drain(cls) -> None:
        try:
            while os.read(cls.rfd, 512):
                pass
        except OSError:
            pass


def channel_dir(channel: str) -> Path:
    """Directory of a channel: ``$RETINJECT_CAN_DIR/<channel>`` or ``/tmp/retinject-can/<channel>``."""
    name = str(channel)
    if not name or "/" in name or name in (".", "..") or "\0" in name:
        raise ValueError(f"retinject_uds: channel {channel!r} must be a plain name (no '/')")
    base = os.environ.get("RETINJECT_CAN_DIR") or "/tmp/retinject-can"
    return Path(base) / name


class UdsBus(can.BusABC):
    """python-can bus over Unix seqpacket sockets in a directory (see the module docstring).

    ``channel``: channel name. ``receive_own_messages``: also deliver this participant's own frames to itself.
    Counters: ``dropped`` (frames a full peer buffer refused), ``peers`` (current connections).
    """

    _counter = 0

    def __init__(self, channel: str = "retinject0", can_filters=None, receive_own_messages: bool = False,
                 **kwargs) -> None:
        self._dir = channel_dir(channel)
        try:
            self._dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise can.CanInitializationError(f"retinject_uds: cannot create {self._dir}: {e}") from None
        UdsBus._counter += 1
        self._path = self._dir / f"p-{os.getpid()}-{UdsBus._counter}-{time.monotonic_ns() % 1000000}.sock"
        self.channel_info = f"retinject_uds {channel} ({self._path.name})"
        self.channel = str(channel)
        self._own = bool(receive_own_messages)
        self._local: collections.deque[Message] = collections.deque()
        self._state = BusState.ACTIVE
        self._peers: dict[int, socket.socket] = {}  # every connection (read side)
        self._tx: dict[int, socket.socket] = {}  # those still open for sending
        self._ready: list[int] = []
        self.dropped = 0
        self._generation = 0  # bumped on every membership change (the record port's fds are stale then)
        self._ep = select.epoll()
        self._lsock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._lsock.bind(str(self._path))
            self._lsock.listen(128)
        except OSError as e:
            self._lsock.close()
            self._ep.close()
            raise can.CanInitializationError(f"retinject_uds: cannot listen on {self._path}: {e}") from None
        self._lsock.setblocking(False)
        self._lfd = self._lsock.fileno()
        self._lfds = [self._lfd]
        self._ep.register(self._lfd, select.EPOLLIN)
        self._wake_fd = _SignalWakeup.acquire()  # a signal wakes a blocked recv (see _SignalWakeup)
        if self._wake_fd >= 0:
            self._ep.register(self._wake_fd, select.EPOLLIN)
        for p in sorted(self._dir.glob("p-*.sock")):
            if p != self._path:
                self._connect(p)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # ---- membership -------------------------------------------------------------------------------------
    def _add_peer(self, s: socket.socket) -> None:
        s.setblocking(False)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SNDBUF)
        except OSError:
            pass
        self._peers[s.fileno()] = s
        self._tx[s.fileno()] = s
        self._ep.register(s.fileno(), select.EPOLLIN)
        self._generation += 1

    def _connect(self, path: Path) -> None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        s.setblocking(False)
        try:
            s.connect(str(path))
        except (ConnectionRefusedError, FileNotFoundError):
            s.close()
            try:  # nobody listens there: a crashed participant's socket file
                path.unlink()
            except OSError:
                pass
            return
        except OSError:  # backlog full or other trouble: skip this peer
            s.close()
            return
        self._add_peer(s)

    def _accept(self) -> None:
        while True:
            try:
                s, _ = self._lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self._add_peer(s)

    def _drop_peer(self, fd: int) -> None:
        s = self._peers.pop(fd, None)
        self._tx.pop(fd, None)
        self._generation += 1
        if s is not None:
            try:
                self._ep.unregister(fd)
            except (OSError, ValueError):
                pass
            s.close()
        if fd in self._ready:
            self._ready.remove(fd)

    @property
    def peers(self) -> int:
        """Number of other participants connected (accepts pending joiners first)."""
        self._accept()
        return len(self._peers)

    # ---- python-can interface ---------------------------------------------------------------------------
    @property
    def state(self) -> BusState:
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        """Inject a bus state on this participant (queues the matching error frame)."""
        self._set_state(new_state)

    def _set_state(self, new_state: BusState) -> None:
        if not isinstance(new_state, BusState):
            raise ValueError(f"retinject_uds: state must be a can.BusState, got {new_state!r}")
        old, self._state = self._state, new_state
        if new_state is old:
            return
        if new_state is BusState.PASSIVE:
            self._local.append(Message(timestamp=time.time(), arbitration_id=CAN_ERR_CRTL, is_error_frame=True,
                                       data=bytes([0, CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0]),
                                       channel=self.channel))
        elif new_state is BusState.ERROR:
            self._local.clear()
            self._local.append(Message(timestamp=time.time(), arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                                       data=bytes(8), channel=self.channel))
        elif old is BusState.ERROR:
            self._local.append(Message(timestamp=time.time(), arbitration_id=CAN_ERR_RESTARTED, is_error_frame=True,
                                       data=bytes(8), channel=self.channel))

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Non-blocking fan-out to all peers; never waits for a slow or dead peer (``timeout`` is ignored)."""
        self._fanout(self._encode(msg))

    def send_many(self, msgs) -> None:
        """Send several frames as one packet (one system call per peer); same semantics as ``send`` each."""
        if len(msgs) > MAX_BATCH:
            for k in range(0, len(msgs), MAX_BATCH):
                self.send_many(msgs[k:k + MAX_BATCH])
            return
        self._fanout(b"".join([self._encode(m) for m in msgs]))

    def _fanout(self, pkt: bytes) -> None:
        if self._is_shutdown:
            raise CanOperationError("retinject_uds: bus is shut down")
        if self._state is BusState.ERROR:
            raise CanOperationError("retinject_uds: bus-off, frame not sent", errno.ENETDOWN)
        # a participant joined: it must get this frame, as on a real bus (~1 us check; select(), not a shared poll
        # object, because python-can users such as canopen send from several threads)
        if select.select(self._lfds, _NO_FDS, _NO_FDS, 0.0)[0]:
            self._accept()
        gone = None
        for fd, s in self._tx.items():
            try:
                s.send(pkt, socket.MSG_DONTWAIT)
            except BlockingIOError:
                self.dropped += 1
            except OSError:
                gone = [fd] if gone is None else gone + [fd]
        if gone:
            # the peer closed: stop sending to it, but keep reading what it sent before (until EOF)
            for fd in gone:
                self._tx.pop(fd, None)
            self._generation += 1

    def _encode(self, msg: Message) -> bytes:
        flags = ((_F_EXT if msg.is_extended_id else 0) | (_F_RTR if msg.is_remote_frame else 0)
                 | (_F_ERR if msg.is_error_frame else 0) | (_F_FD if msg.is_fd else 0)
                 | (_F_BRS if msg.bitrate_switch else 0) | (_F_ESI if msg.error_state_indicator else 0))
        data = msg.data
        n = len(data) if data is not None else 0
        if n > MAX_DATA:
            raise ValueError(f"retinject_uds: frame data too long ({n} bytes)")
        dlc = msg.dlc if msg.is_remote_frame else n
        pkt = _PKT.pack(_KIND_FRAME, flags, dlc, 0, msg.arbitration_id, 0.0, bytes(data) if n else b"")
        if self._own:
            self._local.append(Message(timestamp=time.time(), arbitration_id=msg.arbitration_id,
                                       is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                                       is_error_frame=msg.is_error_frame, is_fd=msg.is_fd, dlc=dlc,
                                       data=bytes(data) if n else b"", channel=self.channel, is_rx=False))
        return pkt

    def _recv_internal(self, timeout: float | None):
        if self._local:
            return self._local.popleft(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            while self._ready:
                fd = self._ready[-1]
                if fd == self._lfd:
                    self._ready.pop()
                    self._accept()
                    continue
                if fd == self._wake_fd:  # a signal came: its Python handler runs as soon as this returns
                    self._ready.pop()
                    _SignalWakeup.drain()
                    if timeout == 0 or (deadline is not None and time.monotonic() >= deadline):
                        return None, False
                    continue
                s = self._peers.get(fd)
                if s is None:
                    self._ready.pop()
                    continue
                try:
                    pkt = s.recv(_RECV_SIZE, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    self._ready.pop()
                    if timeout == 0 and not self._ready:
                        # this peer was drained; anything newer is picked up by the next call's epoll
                        return None, False
                    continue
                except OSError:
                    self._drop_peer(fd)
                    continue
                if not pkt:  # EOF: the peer left or crashed
                    self._drop_peer(fd)
                    continue
                if len(pkt) == _PKT.size:
                    msg = self._decode(pkt)
                    if msg is not None:
                        return msg, False
                else:
                    for k in range(0, len(pkt) - _PKT.size + 1, _PKT.size):
                        msg = self._decode(pkt, k)
                        if msg is not None:
                            self._local.append(msg)
                if self._local:
                    return self._local.popleft(), False
            if deadline is None:
                wait = -1
            else:
                wait = deadline - time.monotonic()
                if wait < 0:
                    wait = 0
            try:
                events = self._ep.poll(wait, 64)
            except InterruptedError:
                events = ()
            if not events:
                if wait == 0 or (deadline is not None and time.monotonic() >= deadline):
                    return None, False
                continue
            self._ready = [fd for fd, _ in events]

    def _decode(self, pkt: bytes, off: int = 0) -> Message | None:
        kind, flags, dlc, st, arb, _ts, data = _PKT.unpack_from(pkt, off)
        if kind == _KIND_STATE:
            state = _CODE_STATE.get(st)
            if state is not None:
                self._set_state(state)
            return None
        if kind != _KIND_FRAME or self._state is BusState.ERROR or dlc > MAX_DATA:
            return None
        rtr = bool(flags & _F_RTR)
        return rx_message(arb, bool(flags & _F_EXT), rtr, bool(flags & _F_ERR), bool(flags & _F_FD),
                          bool(flags & _F_BRS), bool(flags & _F_ESI), dlc, b"" if rtr else data[:dlc], self.channel)

    def recv(self, timeout: float | None = None) -> Message | None:
        """As ``BusABC.recv`` (software filters honoured), with a short path for ``timeout=0`` and no filters."""
        if self._filters is None and timeout == 0:
            return self._recv_internal(0.0)[0]
        return super().recv(timeout)

    def fileno(self) -> int:
        return self._ep.fileno()

    def record_port(self) -> "UdsRecordPort":
        """This participant's sockets as a ``RecordPort`` (see ``retinject.drivers.can.record_port``)."""
        return UdsRecordPort(self)

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        for fd in list(self._peers):
            self._drop_peer(fd)
        for fd in (self._lfd, self._wake_fd):
            try:
                if fd >= 0:
                    self._ep.unregister(fd)
            except (OSError, ValueError):
                pass
        if self._wake_fd >= 0:
            self._wake_fd = -1
            _SignalWakeup.release()
        self._lsock.close()
        self._ep.close()
        try:
            self._path.unlink()
        except OSError:
            pass

    @staticmethod
    def _detect_available_configs():
        base = Path(os.environ.get("RETINJECT_CAN_DIR") or "/tmp/retinject-can")
        if not base.is_dir():
            return []
        return [{"interface": "retinject_uds", "channel": d.name} for d in sorted(base.iterdir()) if d.is_dir()]

    # ---- fault injection --------------------------------------------------------------------------------
    @classmethod
    def inject_state(cls, channel: str, state: BusState) -> None:
        """From any process: put every participant of ``channel`` into ``state`` (ERROR = bus-off)."""
        b = cls(channel)
        try:
            pkt = _PKT.pack(_KIND_STATE, 0, 0, _STATE_CODE[state], 0, time.time(), b"")
            for s in list(b._peers.values()):
                try:
                    s.send(pkt, socket.MSG_DONTWAIT)
                except OSError:
                    pass
        finally:
            b.shutdown()


class UdsRecordPort(RecordPort):
    """The ``RecordPort`` of one ``UdsBus`` participant: its peer connections, read and written in wire records by
    the caller (the cycle kernel); what needs Python (membership, injected states) comes back through the methods."""

    __slots__ = ("bus",)

    def __init__(self, bus: UdsBus) -> None:
        self.bus = bus

    @property
    def generation(self) -> int:
        return self.bus._generation

    @property
    def usable(self) -> bool:
        """No software filters, no own-message loopback, no queued local (error) frames, not bus-off, not shut down."""
        b = self.bus
        return not b._local and b._state is not BusState.ERROR and b._filters is None and not b._own \
            and not b._is_shutdown

    def fds(self) -> tuple[list[int], list[int], int]:
        b = self.bus
        b._accept()
        return list(b._peers), list(b._tx), b._lfd

    def lost(self, fd: int) -> None:
        self.bus._drop_peer(fd)

    def tx_lost(self, fd: int) -> None:
        b = self.bus
        if b._tx.pop(fd, None) is not None:
            b._generation += 1

    def apply_state(self, code: int) -> None:
        state = _CODE_STATE.get(code)
        if state is not None:
            self.bus._set_state(state)

    def send_records(self, pkt: bytes) -> None:
        if not pkt or len(pkt) % _PKT.size or len(pkt) > _RECV_SIZE:
            raise ValueError(f"retinject_uds: raw packet of {len(pkt)} bytes is not 1..{MAX_BATCH} records")
        self.bus._fanout(pkt)

    def count_dropped(self, n: int) -> None:
        self.bus.dropped += int(n)
