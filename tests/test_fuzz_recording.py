"""Fuzzing the recorded-scan reader (``retinject.drivers.oct.recording.RecordingReader`` and ``ReplaySource``) with
random bytes, truncations, byte flips and overwritten runs of a small valid recording.

Property: opening and iterating either yields well-formed frames (uint8 of the recording's shape, labels
0..3) or raises ``RecordingError`` naming the file; never another exception, never a hang; peak memory
stays bounded (a corrupted length field must not make the reader allocate gigabytes)."""
from __future__ import annotations

import resource
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from retinject.drivers.oct.recording import RecordingError, RecordingReader, RecordingWriter
from retinject.vocab.scan import ScanGeometry, Spacing

SETTINGS = settings(max_examples=120, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
GEOM = ScanGeometry(2, 24, 20, Spacing(3.3e-6, 4e-6, 25e-6))


def _good_bytes(tmp_dir) -> bytes:
    p = tmp_dir / "good.mcap"
    rng = np.random.default_rng(1)
    with RecordingWriter(p, GEOM, labels=True, ground_truth=True, info={"source": "fuzz"}) as w:
        for k in range(3):
            truth = {"tip_xyz_m": [0.0, 0.0, 1e-4], "ilm_z_m": 2e-4, "rpe_z_m": 4e-4, "rel_depth": 0.1,
                     "phase": "outside"}
            w.write(rng.integers(0, 255, GEOM.shape, dtype=np.uint8), 1000 + k, k,
                    labels=rng.integers(0, 4, GEOM.shape, dtype=np.uint8), truth=truth)
    return p.read_bytes()


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return _good_bytes(tmp_path_factory.mktemp("rec"))


def _read_all(path) -> int:
    """Open and iterate; return the number of frames, or -1 on RecordingError."""
    t0 = time.monotonic()
    try:
        rec = RecordingReader(path)
        n = 0
        for fr in rec.frames():
            assert fr.image.dtype == np.uint8 and fr.image.shape == rec.geom.shape
            if fr.labels is not None:
                assert fr.labels.shape == rec.geom.shape and int(fr.labels.max(initial=0)) <= 3
            n += 1
        return n
    except RecordingError as e:
        assert str(path) in str(e)
        return -1
    finally:
        assert time.monotonic() - t0 < 10.0, "reader took too long"


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def test_the_good_recording_reads(good, tmp_path):
    p = tmp_path / "g.mcap"
    p.write_bytes(good)
    assert _read_all(p) == 3


@SETTINGS
@given(cut=st.integers(min_value=0, max_value=10 ** 6))
def test_truncated_recordings(good, tmp_path, cut):
    p = tmp_path / "t.mcap"
    p.write_bytes(good[: cut % (len(good) + 1)])
    n = _read_all(p)
    assert n <= 3


@SETTINGS
@given(edits=st.lists(st.tuples(st.integers(min_value=0, max_value=10 ** 6), st.binary(min_size=1, max_size=16)),
                      min_size=1, max_size=6))
# found by this test in a fresh-clone run of .ci/run (2026-12-25): a chunk's uncompressed size of 2^63 made the decompressor raise
# OverflowError, which escaped as a traceback
@example(edits=[(294, b"\x00" * 15 + b"\x80")])
def test_corrupted_recordings(good, tmp_path, edits):
    rss0 = _maxrss_mb()
    b = bytearray(good)
    for pos, data in edits:
        i = pos % len(b)
        b[i:i + len(data)] = data
    p = tmp_path / "c.mcap"
    p.write_bytes(bytes(b))
    _read_all(p)
    assert _maxrss_mb() - rss0 < 300.0, "a corrupted file made the reader allocate a lot of memory"


@SETTINGS
@given(data=st.binary(max_size=4000), magic=st.booleans())
def test_random_bytes(tmp_path, data, magic):
    p = tmp_path / "r.mcap"
    p.write_bytes((b"\x89MCAP0\r\n" if magic else b"") + data)
    assert _read_all(p) == -1 or magic


@SETTINGS
@given(cut=st.integers(min_value=0, max_value=10 ** 6))
def test_replay_source_on_truncated_files(good, tmp_path, cut):
    from retinject.drivers.oct.sources import ReplaySource

    p = tmp_path / "t.mcap"
    p.write_bytes(good[: cut % (len(good) + 1)])
    try:
        src = ReplaySource(p)
    except RecordingError:
        return
    assert src.geom.shape == GEOM.shape
