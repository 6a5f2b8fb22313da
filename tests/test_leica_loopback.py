"""The Leica source against the simulated scanner over loopback: volumes, time stamps, acks and the stream's
faults (drops, bad headers, disconnects, stalls, a scanner that is not there yet)."""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from retinject.drivers.oct.leica import LeicaParams, LeicaSource
from retinject.drivers.oct.sources import FrameStamp, OctSource
from retinject.drivers.sim.leica_scanner import LeicaScannerSim, ScannerFaults
from retinject.vocab.scan import ScanGeometry, Spacing

GEOM = ScanGeometry(5, 64, 50, Spacing())
PERIOD_NS = 20_000_000


class CountingSource(OctSource):
    """Volume k is filled with (k * 7 + slice) % 251: what arrives tells which volume and slice it was."""

    def __init__(self):
        super().__init__()
        self.geom = GEOM
        self.frame_period_ns = PERIOD_NS
        self.k = 0
        self.next_t = None

    @classmethod
    def from_config(cls, cfg, *, clock=None):
        return cls()

    def _read_internal(self, img, timeout_s):
        now = time.monotonic_ns()
        if self.next_t is None:
            self.next_t = now + PERIOD_NS
        if now < self.next_t:
            time.sleep(min(timeout_s or 0.0, (self.next_t - now) / 1e9))
            if time.monotonic_ns() < self.next_t:
                return None
        self.next_t += PERIOD_NS
        for s in range(GEOM.n_slices):
            img[s] = (self.k * 7 + s) % 251
        self.k += 1
        return FrameStamp(now, self.k - 1)


def volume_id(img) -> int:
    k7 = int(img[0, 0, 0])
    for s in range(GEOM.n_slices):
        assert np.all(img[s] == (k7 + s) % 251), "a slice of another volume"
    return k7


class Server:
    def __init__(self, faults=None, port=0, **kw):
        self.srv = LeicaScannerSim(CountingSource(), port=port, faults=faults or ScannerFaults(), **kw)
        self.port = self.srv.port
        self.stop = threading.Event()
        self.t = threading.Thread(target=self.srv.serve, args=(self.stop,), daemon=True)
        self.t.start()

    def close(self):
        self.stop.set()
        self.t.join(10)
        self.srv.close()


@pytest.fixture
def server_factory():
    made = []

    def make(**kw):
        s = Server(**kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def source(port, **over) -> LeicaSource:
    p = LeicaParams(host="127.0.0.1", port=port, n_slices=5, n_rows=64, n_ascans=50, stall_timeout_s=0.5,
                    backoff_min_s=0.05, backoff_max_s=0.2, **over)
    s = LeicaSource(p, GEOM, PERIOD_NS, on_event=lambda k, t: None)
    s.open()
    return s


def read_n(src, n, timeout_s=10.0):
    img = np.zeros(GEOM.shape, np.uint8)
    got = []
    end = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        st = src.read_into(img, 0.05)
        if st is not None:
            got.append((st, volume_id(img)))
    return got


def test_volumes_arrive_whole_and_in_order(server_factory):
    srv = server_factory()
    with source(srv.port) as src:
        got = read_n(src, 8)
        assert len(got) == 8
        ids = [v for _, v in got]
        assert all((b - a) % 251 == 7 for a, b in zip(ids, ids[1:])), ids  # consecutive volumes, none lost
        ts = [st.t_acq_ns for st, _ in got]
        assert all(b > a for a, b in zip(ts, ts[1:]))
        gaps = np.diff(ts[1:])
        assert abs(np.median(gaps) - PERIOD_NS) < 5_000_000, gaps  # one period apart (the median: load jitters single gaps)
        assert src.stats.dropped == 0
        st = src.client.stats
        assert st.acks_sent == st.messages >= 40
    time.sleep(0.1)
    assert srv.srv.stats.acks >= 30  # the scanner heard the "Received frame" answers


def test_dropped_bscans_drop_their_volumes(server_factory):
    srv = server_factory(faults=ScannerFaults(drop_every=7))
    with source(srv.port) as src:
        got = read_n(src, 6)
        assert len(got) == 6
        assert src.stats.dropped >= 2
        assert src.client.stats.dropped["missing_index"] + src.client.stats.dropped["frame_jump"] >= 2


def test_bad_headers_are_counted_not_raised(server_factory):
    srv = server_factory(faults=ScannerFaults(bad_header_every=6))
    with source(srv.port) as src:
        got = read_n(src, 6)
        assert len(got) == 6
        assert src.client.stats.dropped["bad_header"] >= 2
        assert src.stats.last_drop_reason.startswith("bad_header")


def test_disconnect_reconnects_with_backoff(server_factory):
    srv = server_factory(faults=ScannerFaults(disconnect_after_s=0.3))
    with source(srv.port) as src:
        got = read_n(src, 30)
        assert len(got) == 30
        assert src.stats.reconnects >= 1 and src.client.stats.disconnects >= 1


def test_stall_is_detected_and_the_stream_resumes(server_factory):
    srv = server_factory(faults=ScannerFaults(stall_after_s=0.3, stall_s=1.2))
    with source(srv.port) as src:
        t0 = time.monotonic()
        got = read_n(src, 40, timeout_s=20)
        assert len(got) == 40
        assert src.client.stats.disconnects >= 1  # no byte for stall_timeout_s: connection made anew
        gaps = [(b.t_acq_ns - a.t_acq_ns) / 1e9 for (a, _), (b, _) in zip(got, got[1:])]
        assert max(gaps) > 1.0 and time.monotonic() - t0 < 20


def test_scanner_not_there_yet_then_up():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    src = source(port)
    try:
        img = np.zeros(GEOM.shape, np.uint8)
        assert src.read_into(img, 0.3) is None  # refused: a state, not an exception
        assert src.client.stats.connect_failures >= 1
        srv = Server(port=port)
        try:
            got = read_n(src, 3)
            assert len(got) == 3
        finally:
            srv.close()
    finally:
        src.close()


def test_wrong_geometry_is_dropped_with_a_clear_reason(server_factory):
    srv = server_factory()
    p = LeicaParams(host="127.0.0.1", port=srv.port, n_slices=5, n_rows=64, n_ascans=49)
    src = LeicaSource(p, ScanGeometry(5, 64, 49, Spacing()), PERIOD_NS, on_event=lambda k, t: None)
    try:
        img = np.zeros((5, 64, 49), np.uint8)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            assert src.read_into(img, 0.05) is None
        assert src.stats.dropped >= 5
        assert "50 A-scans" in src.stats.last_drop_reason and "configured 64 x 49" in src.stats.last_drop_reason
    finally:
        src.close()


def test_config_section_and_registry():
    from retinject.drivers.oct.sources import source_class
    from retinject.config import ConfigError, load_config

    assert source_class("leica") is LeicaSource
    cfg = load_config(None, ["daemon.oct_source=leica", "leica.host=10.0.0.2", "leica.port=2001",
                             "leica.window_lo=1000", "leica.window_hi=40000", "leica.latency_ms=20"])
    src = LeicaSource.from_config(cfg)
    assert (src.params.host, src.params.port, src.params.window_lo, src.params.window_hi) == ("10.0.0.2", 2001, 1000, 40000)
    assert src.params.latency_s == pytest.approx(0.02) and src.frame_period_ns == 115_000_000
    assert src.geom.shape == (5, 1024, 1000)
    for ov, msg in ((["leica.depth_mm=3.0"], "leica.depth_mm=3 mm does not match"),
                    (["leica.bscans_per_volume=4"], "differs from scan.n_slices=5"),
                    (["leica.window_lo=5000", "leica.window_hi=4000"], "must be below leica.window_hi"),
                    (["leica.port=0"], "out of range")):
        with pytest.raises(ConfigError, match=msg):
            load_config(None, ["daemon.oct_source=leica", *ov])
    # the section is checked only where the scanner is used
    assert load_config(None, ["leica.depth_mm=3.0"]).leica.depth_mm == 3.0
