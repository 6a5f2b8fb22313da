"""The Leica EnFocus B-scan stream (the scanner of the paper's Leica Proveo 8 set-up) as an OCT source.

``retinject.drivers.oct.leica_protocol`` holds the protocol (message format, header parsing, B5 assembly, the uint16 ->
uint8 window, the time stamps) and its parser; this module the TCP side and the source:

* ``LeicaClient`` owns the socket: connect with retries, reconnect with exponential backoff after a refused
  or lost connection or a stall (no byte for ``stall_timeout_s``); ``poll(timeout_s)`` returns the next
  complete volume or ``None``. ``LeicaSource`` is the ``OctSource`` on top of it.
"""
from __future__ import annotations

import logging
import os
import socket
import time

from retinject.drivers.oct.leica_convert import convert_bscan, intensity_lut, warm_kernels
from retinject.drivers.oct.leica_protocol import (_SO_TIMESTAMPNS, _TIMESPEC, ACK_RECEIVED, ACK_WAITING, END_PAD, LeicaParams,
                                                  LeicaStats, StreamParser, Volume, encode_header, encode_message)
from retinject.drivers.oct.sources import FrameStamp, OctSource, OctSourceError
from retinject.vocab.scan import ScanGeometry

log = logging.getLogger("retinject.leica")

#: the protocol's names are re-exported: ``retinject.drivers.oct.leica`` is the one module a user of the source imports
__all__ = ["LeicaClient", "LeicaSource", "ACK_RECEIVED", "ACK_WAITING", "END_PAD", "LeicaParams", "LeicaStats",
           "StreamParser", "Volume", "convert_bscan", "encode_header", "encode_message", "intensity_lut", "warm_kernels"]


class LeicaClient:
    """The TCP side: connect (with retries), receive into the parser's buffers, acknowledge, reconnect with
    exponential backoff after a refused / lost connection or a stall. ``poll`` never raises for network or
    stream faults; they are counted in ``stats`` and reported through ``on_event``."""

    def __init__(self, params: LeicaParams, clock=None, on_event=None, on_drop=None):
        from retinject.vocab.clock import MonotonicClock

        self.p = params
        self.clock = clock or MonotonicClock()
        self.stats = LeicaStats()
        self._on_event = on_event
        self.parser = StreamParser(params, stats=self.stats, on_event=self._emit, on_drop=on_drop)
        self.sock: socket.socket | None = None
        self._pending: socket.socket | None = None  # a connection attempt in progress
        self._pending_t = 0.0
        self._kts = False  # kernel receive time stamps on
        self._backoff = params.backoff_min_s
        self._next_try = 0.0
        self._last_byte = 0.0
        self.connected_since: float | None = None
        self.last_error = ""
        self._closed = False

    def _emit(self, kind: str, text: str) -> None:
        if self._on_event is not None:
            self._on_event(kind, text)
        else:
            log.warning("leica: %s", text)

    # ------------------------------------------------------------------ connection
    def _connect(self, deadline: float) -> bool:
        """Non-blocking connect: start an attempt when the backoff allows, then wait for it at most until
        ``deadline`` (a poll's timeout; an unreachable scanner never blocks the caller for the whole
        ``connect_timeout_s``)."""
        import errno
        import select

        now = time.monotonic()
        p = self.p
        s = self._pending
        if s is None:
            if now < self._next_try:
                return False
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)  # before connect: window scaling
            except OSError:
                pass
            s.setblocking(False)
            try:
                err = s.connect_ex((p.host, p.port))
            except OSError as e:  # an address that does not resolve
                err = e.errno or -1
                self._connect_failed(s, e.strerror or str(e))
                return False
            if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
                self._connect_failed(s, os.strerror(err))
                return False
            self._pending, self._pending_t = s, now
        try:
            _, w, _ = select.select([], [s], [], max(0.0, min(deadline - now, 0.05)))
        except (OSError, ValueError) as e:
            self._connect_failed(s, str(e))
            return False
        if not w:
            if time.monotonic() - self._pending_t > p.connect_timeout_s:
                self._connect_failed(s, f"no answer within leica.connect_timeout_s = {p.connect_timeout_s:g} s")
            return False
        err = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self._connect_failed(s, os.strerror(err))
            return False
        self._pending = None
        s.setblocking(True)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._kts = False
        if not getattr(self.clock, "simulated", False):
            try:  # the kernel's arrival time of the bytes: right even when this process was not running then
                s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._kts = True
            except OSError:
                pass
        self.sock = s
        self.stats.connects += 1
        self._backoff = p.backoff_min_s
        now = time.monotonic()
        self._last_byte = now
        self.connected_since = now
        self.last_error = ""
        self._emit("connected", f"connected to the scanner at {p.host}:{p.port}")
        return True

    def _connect_failed(self, s, err: str) -> None:
        p = self.p
        try:
            s.close()
        except OSError:
            pass
        self._pending = None
        self.stats.connect_failures += 1
        if self.stats.connect_failures == 1 or err != self.last_error:
            self._emit("connect", f"cannot connect to the scanner at {p.host}:{p.port}: {err}; retrying "
                                  f"every {self._backoff:.1f} s and less often up to {p.backoff_max_s:.1f} s")
        self.last_error = err
        self._next_try = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2, p.backoff_max_s)

    def _lost(self, reason: str, text: str) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
        self.sock = None
        self.connected_since = None
        self.stats.disconnects += 1
        self.parser.reset_stream(reason)
        self._emit(reason, f"{text}; reconnecting in {self._backoff:.1f} s")
        self._next_try = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2, self.p.backoff_max_s)

    @property
    def connected(self) -> bool:
        return self.sock is not None

    # ------------------------------------------------------------------ receive
    def poll(self, timeout_s: float) -> Volume | None:
        """Receive until a volume is complete or ``timeout_s`` has passed (0: what is there now). Returns the
        volume (valid until the next one is complete) or None."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        pr = self.parser
        first = True
        while not self._closed:
            v = pr.pop_volume()
            if v is not None:
                return v
            now = time.monotonic()
            if now >= deadline and not first:
                return None
            first = False
            if self.sock is None and not self._connect(deadline):
                if self._pending is None:
                    wait = min(deadline, self._next_try) - time.monotonic()
                    if wait > 0:
                        time.sleep(min(wait, 0.05))
                continue
            s = self.sock
            s.settimeout(min(max(deadline - time.monotonic(), 0.0005), 0.1))
            try:
                if self._kts:
                    n, anc, _, _ = s.recvmsg_into([pr.recv_buffer()], 64)
                else:
                    n, anc = s.recv_into(pr.recv_buffer()), None
            except (socket.timeout, BlockingIOError, InterruptedError):
                if time.monotonic() - self._last_byte > self.p.stall_timeout_s:
                    self._lost("stalled", f"no data from the scanner for {self.p.stall_timeout_s:.1f} s")
                continue
            except OSError as e:
                self._lost("disconnected", f"connection to the scanner lost: {e.strerror or e}")
                continue
            if n == 0:
                self._lost("disconnected", "the scanner closed the connection")
                continue
            t = self._arrival_ns(anc)
            self._last_byte = time.monotonic()
            pr.commit(n, t)
            acks = pr.pop_acks()
            if acks:
                try:
                    s.sendall(b"".join(acks))
                except OSError as e:
                    self._lost("disconnected", f"cannot acknowledge to the scanner: {e.strerror or e}")
        return None

    def _arrival_ns(self, anc) -> int:
        """When the last of the received bytes arrived, on the injected clock: the kernel's time stamp
        (CLOCK_REALTIME, moved to the monotonic clock) where there is one, else now."""
        now = self.clock.now_ns()
        for level, kind, data in anc or ():
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = _TIMESPEC.unpack_from(data)
                t = sec * 1_000_000_000 + nsec - (time.time_ns() - time.monotonic_ns())
                return t if now - 1_000_000_000 < t <= now else now  # a clock step: trust now
        return now

    def close(self) -> None:
        self._closed = True
        if self._pending is not None:
            self._pending.close()
            self._pending = None
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
            self.sock = None


class LeicaSource(OctSource):
    """The live scanner as an ``OctSource`` (``daemon.oct_source = "leica"``; parameters from the ``leica``
    and ``scan`` sections). ``open`` builds the client and makes one connection attempt (a scanner that is
    not up yet is retried in ``read_into``: not an error); ``read_into`` receives within its timeout and
    copies the newest whole volume into ``img``. Drops and reconnects are counted in ``stats``; the
    detailed counters are ``client.stats`` (``LeicaStats``)."""

    def __init__(self, params: LeicaParams, geom: ScanGeometry, frame_period_ns: int, *, clock=None,
                 on_event=None):
        super().__init__(clock)
        if geom.shape != (params.n_slices, params.n_rows, params.n_ascans):
            raise OctSourceError(f"leica: scan geometry {geom.shape} differs from the stream's expected "
                                 f"{(params.n_slices, params.n_rows, params.n_ascans)}")
        self.params = params
        self.geom = geom
        self.frame_period_ns = int(frame_period_ns)
        self._user_event = on_event
        self.client: LeicaClient | None = None
        self._last_t = -1
        self.path = f"{params.host}:{params.port}"

    @classmethod
    def from_config(cls, cfg, *, clock=None, **over) -> "LeicaSource":
        try:
            params = LeicaParams.from_config(cfg, **over)
            intensity_lut(params.window_lo, params.window_hi)
        except (AttributeError, ValueError, TypeError) as e:
            raise OctSourceError(f"leica: bad parameters: {e}") from None
        return cls(params, cfg.scan_geometry(), int(round(float(cfg.leica.frame_period_ms) * 1e6)), clock=clock)

    def _on_drop(self, reason: str, text: str) -> None:
        self._drop(f"{reason}: {text}"[:190])

    def _event(self, kind: str, text: str) -> None:
        if self._user_event is not None:
            self._user_event(kind, text)
        else:
            log.warning("leica: %s", text)

    def _open(self) -> None:
        warm_kernels()
        prio = self.params.fifo_priority
        if prio > 0:  # the stream must be read when it arrives, whatever else runs at normal priority
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            except (AttributeError, OSError) as e:
                log.warning("leica: SCHED_FIFO %d not available (%s): reading the stream at normal priority", prio, e)
        self.client = LeicaClient(self.params, clock=self.clock, on_event=self._event, on_drop=self._on_drop)
        self.client.poll(0.0)  # one attempt now (its failure is reported, and retried while reading)

    def _read_internal(self, img, timeout_s):
        c = self.client
        while True:
            v = c.poll(0.1 if timeout_s is None else timeout_s)
            self.stats.reconnects = max(0, c.stats.connects - 1)
            if v is not None or timeout_s is not None or self._closed:
                break
        if v is None:
            return None
        img[...] = v.image
        t = max(int(v.t_acq_ns), self._last_t + 1)  # never back (a late first B-scan cannot reorder them)
        self._last_t = t
        return FrameStamp(t, int(v.seq))

    def _close(self) -> None:
        if self.client is not None:
            self.client.close()
