"""A simulated Leica EnFocus scanner: B5-scans from any ``OctSource`` (normally the simulator) served as the
scanner's TCP stream (protocol in ``drivers/oct/leica.py``), with the stream's faults on demand.

API::

    srv = LeicaScannerSim(source, host="127.0.0.1", port=0, faults=ScannerFaults(...), on_tick=None)
    srv.port                     # the bound port (port=0: a free one)
    srv.serve(stop_event)        # until stop_event is set (or faults.exit_after_s); one client at a time
    srv.stats                    # volumes, bscans, bytes, acks received, clients, faults injected

Each volume the source delivers (``read_into`` in real time: the simulator renders a whole B5-scan at the
end of its acquisition window) is sent as ``n_slices`` messages, one per B-scan, with running frame numbers
(``FRAMENUMBER % FRAMECOUNT`` = the slice), ``LINECOUNT`` = A-scans, ``LINELENGTH`` = rows; uint8 samples go
out as uint16 ``x * 257`` (the client's default window 0..65535 maps them back exactly). The B-scans of a
volume go out back to back when its render is done, i.e. half a frame period after the middle of its
acquisition: a client that should stamp the volumes right is configured with ``leica.latency_ms`` = half the
frame period (``retinject leica-sim`` prints it). ``on_tick(now_ns)`` is called about every millisecond
while waiting (the command feeds the stage positions to the simulator there).

Faults (``ScannerFaults``; counts are in B-scans, from the start of the server):

* ``drop_every``: leave out every n-th B-scan (its volume cannot complete),
* ``bad_header_every``: every n-th B-scan goes out with a damaged header (label length, EXPECTEDBYTES, or a
  field cut short, in turn),
* ``slow_kbps``: write at most this many kB/s (a congested link: volumes take longer than a period),
* ``stall_after_s`` / ``stall_s``: after this long stop sending for this long (the connection stays open),
* ``disconnect_after_s``: close the connection this long after it opened (once; the client reconnects),
* ``exit_after_s``: stop serving altogether (a scanner PC that goes away).
"""
from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from retinject.drivers.oct.leica import ACK_RECEIVED, ACK_WAITING, encode_header, encode_message


@dataclass
class ScannerFaults:
    drop_every: int = 0
    bad_header_every: int = 0
    slow_kbps: float = 0.0
    stall_after_s: float = 0.0
    stall_s: float = 0.0
    disconnect_after_s: float = 0.0
    exit_after_s: float = 0.0


@dataclass
class ScannerStats:
    volumes: int = 0
    bscans: int = 0
    bytes: int = 0
    acks: int = 0
    waits: int = 0
    clients: int = 0
    dropped_bscans: int = 0
    bad_headers: int = 0
    stalls: int = 0
    disconnects: int = 0
    volumes_unsent: int = 0  # volumes rendered while no client was connected
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("volumes", "bscans", "bytes", "acks", "waits", "clients", "dropped_bscans",
                                            "bad_headers", "stalls", "disconnects", "volumes_unsent")}
        d.update(self.extra)
        return d


def damage_header(msg: bytes, kind: int) -> bytes:
    """A message with a malformed header: 0 absurd label length, 1 EXPECTEDBYTES smaller than its header,
    2 the header cut short (the next message follows at once)."""
    m = bytearray(msg)
    if kind == 0:
        i = 4 + 13 + 8  # the second field's label length
        m[i:i + 4] = (1 << 30).to_bytes(4, "little")
    elif kind == 1:
        m[21:25] = (12).to_bytes(4, "little")
    else:
        m = m[:60]
    return bytes(m)


class LeicaScannerSim:
    """The simulated scanner's server (see the module docstring)."""

    def __init__(self, source, host: str = "127.0.0.1", port: int = 0, faults: ScannerFaults | None = None,
                 on_tick=None, max_volumes: int = 0):
        self.source = source
        self.faults = faults or ScannerFaults()
        self.on_tick = on_tick
        self.max_volumes = int(max_volumes)
        self.stats = ScannerStats()
        self._ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._ls.bind((host, int(port)))
        self._ls.listen(1)
        self._ls.settimeout(0.001)
        self.host, self.port = self._ls.getsockname()[:2]
        self._conn: socket.socket | None = None
        self._conn_t = 0.0
        self._disconnected_once = False
        self._fn = 0  # running frame number
        self._bscan_count = 0
        self._ack_buf = bytearray()
        self._t0 = 0.0
        self._vbuf = None  # the fast path's preallocated volume of messages
        self._vshape = None

    # ------------------------------------------------------------------ client handling
    def _accept(self) -> None:
        try:
            c, _ = self._ls.accept()
        except (socket.timeout, BlockingIOError):
            return
        except OSError:
            return
        if self._conn is not None:  # one client at a time: the newer one wins
            self._close_conn()
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c.settimeout(5.0)
        self._conn = c
        self._conn_t = time.monotonic()
        self.stats.clients += 1

    def _close_conn(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
        self._conn = None

    def _read_acks(self) -> None:
        c = self._conn
        if c is None:
            return
        try:
            c.setblocking(False)
            while True:
                b = c.recv(4096)
                if not b:
                    self._close_conn()
                    return
                self._ack_buf += b
        except (BlockingIOError, socket.timeout):
            pass
        except OSError:
            self._close_conn()
            return
        finally:
            if self._conn is not None:
                self._conn.settimeout(5.0)
        buf = bytes(self._ack_buf)
        self.stats.acks += buf.count(ACK_RECEIVED)
        self.stats.waits += buf.count(ACK_WAITING)
        keep = max(buf.rfind(ACK_RECEIVED) + len(ACK_RECEIVED), buf.rfind(ACK_WAITING) + len(ACK_WAITING), 0)
        self._ack_buf = bytearray(buf[keep:][-64:])

    def _send(self, data: bytes) -> bool:
        c = self._conn
        if c is None:
            return False
        try:
            kbps = self.faults.slow_kbps
            if kbps > 0:
                step = max(256, int(kbps * 1000 / 100))  # 10 ms worth of bytes per write
                for i in range(0, len(data), step):
                    c.sendall(data[i:i + step])
                    time.sleep(step / (kbps * 1000))
            else:
                c.sendall(data)
        except OSError:
            self._close_conn()
            return False
        self.stats.bytes += len(data)
        return True

    # ------------------------------------------------------------------ volumes
    def _send_volume(self, img: np.ndarray) -> None:
        f = self.faults
        ns = img.shape[0]
        if not (f.drop_every or f.bad_header_every):
            self._send_volume_fast(img)
            return
        samples = np.empty(img.shape[1:], np.uint16)
        for k in range(ns):
            fn = self._fn
            self._fn = (self._fn + 1) & 0xFFFFFFFF
            self._bscan_count += 1
            if f.drop_every and self._bscan_count % f.drop_every == 0:
                self.stats.dropped_bscans += 1
                continue
            np.multiply(img[k], np.uint16(257), out=samples, dtype=np.uint16)
            msg = encode_message(fn, samples, frame_count=ns)
            if f.bad_header_every and self._bscan_count % f.bad_header_every == 0:
                msg = damage_header(msg, self.stats.bad_headers % 3)
                self.stats.bad_headers += 1
            if not self._send(msg):
                return
            self.stats.bscans += 1
        self.stats.volumes += 1

    def _send_volume_fast(self, img: np.ndarray) -> None:
        """The whole volume's messages built in one preallocated buffer (samples written transposed, in place)
        and sent with one ``sendall``: a scanner that is not itself the bottleneck on a loaded machine."""
        ns, nr, na = img.shape
        if self._vbuf is None or self._vshape != img.shape:
            hlen = len(encode_message(0, np.zeros((1, 1), np.uint16))) - 2  # header + pad (fixed-width fields)
            self._mlen = hlen + nr * na * 2
            self._hlen = hlen
            self._vbuf = bytearray(ns * self._mlen)
            self._vshape = img.shape
            self._views = [np.frombuffer(self._vbuf, "<u2", nr * na, k * self._mlen + hlen).reshape(na, nr)
                           for k in range(ns)]
        for k in range(ns):
            fn = self._fn
            self._fn = (self._fn + 1) & 0xFFFFFFFF
            self._bscan_count += 1
            head = encode_header([("EXPECTEDBYTES", self._mlen), ("FRAMENUMBER", fn), ("FRAMECOUNT", ns),
                                  ("LINECOUNT", na), ("LINELENGTH", nr), ("AIMFRAMES", 0), ("ENDFRAMEHEADER", None)])
            o = k * self._mlen
            self._vbuf[o:o + len(head)] = head
            self._vbuf[o + len(head):o + self._hlen] = bytes(self._hlen - len(head))
            np.multiply(img[k].T, np.uint16(257), out=self._views[k], dtype=np.uint16)
        if self._send(memoryview(self._vbuf)):
            self.stats.bscans += ns
            self.stats.volumes += 1

    def serve(self, stop: threading.Event | None = None) -> None:
        """Serve until ``stop`` is set, ``faults.exit_after_s`` has passed or ``max_volumes`` were sent."""
        stop = stop or threading.Event()
        f = self.faults
        g = self.source.geom
        img = np.zeros(g.shape, np.uint8)
        self._t0 = time.monotonic()
        stalled = False
        self._fn = 1000 * g.n_slices  # a scanner that has been running for a while
        try:
            while not stop.is_set():
                now = time.monotonic()
                el = now - self._t0
                if f.exit_after_s and el >= f.exit_after_s:
                    break
                if self._conn is None:
                    self._accept()
                else:
                    self._read_acks()
                    if (f.disconnect_after_s and not self._disconnected_once and self._conn is not None
                            and now - self._conn_t >= f.disconnect_after_s):
                        self._disconnected_once = True
                        self.stats.disconnects += 1
                        self._close_conn()
                if self.on_tick is not None:
                    self.on_tick()
                st = self.source.read_into(img, 0.001)
                if st is None:
                    continue
                if f.stall_s and f.stall_after_s <= el < f.stall_after_s + f.stall_s:
                    if not stalled:
                        stalled = True
                        self.stats.stalls += 1
                    continue
                if self._conn is None:
                    self.stats.volumes_unsent += 1
                    self._fn = (self._fn + g.n_slices) & 0xFFFFFFFF  # the scanner keeps counting
                    continue
                # a volume in a fresh connection starts wherever the counter is (the client synchronises)
                self._send_volume(img)
                if self.max_volumes and self.stats.volumes >= self.max_volumes:
                    break
        finally:
            self._close_conn()
            try:
                self._ls.close()
            except OSError:
                pass

    def close(self) -> None:
        self._close_conn()
        try:
            self._ls.close()
        except OSError:
            pass
