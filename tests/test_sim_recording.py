"""Recording and replay (MCAP), truncated and corrupt files, and ``retinject simulate``."""
import json
import math

import numpy as np
import pytest

from retinject.drivers.oct.recording import RecordingError, RecordingReader, RecordingWriter
from retinject.drivers.oct.sources import ReplaySource, SimOctSource
from retinject.drivers.sim.world import SimWorld
from retinject.cli import main
from retinject.config import load_config

U45 = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)])
# a smaller scan keeps files small and tests fast (same physical width and depth range of the retina)
SMALL = ["scan.n_ascans=250", "scan.lateral_um=16", "scan.n_rows=512"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    cfg = load_config(overrides=SMALL)
    w = SimWorld(cfg, seed=4)
    tip0 = w.tip0_xyz_m
    src = SimOctSource(w, lambda t: tip0 + U45 * 0.4e-3 * t * 1e-9)
    path = tmp_path_factory.mktemp("rec") / "r.mcap"
    frames = []
    with RecordingWriter(path, w.geom, labels=True, ground_truth=True, info={"seed": 4}) as wr:
        for _ in range(5):
            f = src.next_frame()
            frames.append((f.image.copy(), f.labels.copy(), f.t_acq_ns, f.frame_seq, f.truth))
            wr.write(f.image, f.t_acq_ns, f.frame_seq, f.labels, f.truth)
    return path, frames, w.geom


def test_replay_returns_exactly_what_was_recorded(recorded):
    path, frames, geom = recorded
    src = ReplaySource(path)
    assert src.geom == geom and src.reader.info["seed"] == "4"
    img = np.empty(geom.shape, np.uint8)
    for image, labels, t, seq, truth in frames:
        fr = src.next_frame(img_out=img)
        assert fr.image is img and np.array_equal(img, image)
        assert np.array_equal(fr.labels, labels)
        assert fr.t_acq_ns == t and fr.frame_seq == seq and fr.truth == truth
    assert src.next_frame() is None and src.truncated is None
    assert src.frame_period_ns == 115_000_000


def test_truncated_file_readable_up_to_last_complete_frame(recorded, tmp_path):
    path, frames, _ = recorded
    data = path.read_bytes()
    # cut in the middle of frame 3's image: frames 0..2 complete
    sizes = []
    for cut in range(len(data) // 2, len(data), max(1, len(data) // 40)):
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        r = RecordingReader(p)
        got = r.read_all()
        assert r.truncated and "truncated after" in r.truncated
        for g, f in zip(got, frames):
            assert np.array_equal(g.image, f[0]) and g.frame_seq == f[3]
        sizes.append(len(got))
        with pytest.raises(RecordingError, match="cut.mcap: truncated after"):
            RecordingReader(p, allow_truncated=False).read_all()
    assert sizes == sorted(sizes) and sizes[0] >= 2 and sizes[-1] in (4, 5)
    p = tmp_path / "head.mcap"
    p.write_bytes(data[:200])
    with pytest.raises(RecordingError, match="head.mcap"):
        RecordingReader(p).read_all()


def test_corrupt_and_foreign_files_rejected(recorded, tmp_path):
    path, _, _ = recorded
    data = bytearray(path.read_bytes())
    i = len(data) // 2
    data[i:i + 64] = bytes(64)
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="bad.mcap: corrupt"):
        RecordingReader(p).read_all()
    q = tmp_path / "x.mcap"
    q.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="x.mcap: not an MCAP"):
        RecordingReader(q)
    with pytest.raises(RecordingError, match="no such recording"):
        ReplaySource(tmp_path / "missing.mcap")
    # an MCAP file without the retinject metadata
    from mcap.writer import Writer

    o = tmp_path / "other.mcap"
    with open(o, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(RecordingError, match="retinject.scan metadata"):
        RecordingReader(o)


def test_writer_rejects_wrong_frames(tmp_path, recorded):
    _, frames, geom = recorded
    with RecordingWriter(tmp_path / "w.mcap", geom, labels=True, ground_truth=True) as w:
        with pytest.raises(Exception, match="must be uint8"):
            w.write(np.zeros((5, 10, 10), np.uint8), 0, 0, frames[0][1], frames[0][4])
        with pytest.raises(RecordingError, match="labels"):
            w.write(frames[0][0], 0, 0, None, frames[0][4])
    with pytest.raises(RecordingError, match="cannot create"):
        RecordingWriter(tmp_path / "no" / "dir" / "w.mcap", geom)


def test_simulate_command_deterministic_with_all_phases(tmp_path, capsys):
    args = ["simulate", "--frames", "14", "--seed", "9", "--json", "--png"] + sum((["--set", s] for s in SMALL), [])
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames"] == 14 and all(summary["phases"][p] > 0 for p in ("outside", "border", "inside"))
    assert summary["puncture_frame"] is not None and len(summary["pngs"]) == 3
    assert (tmp_path / "a" / "frame_0013.png").stat().st_size > 10_000
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    a = (tmp_path / "a" / "recording.mcap").read_bytes()
    b = (tmp_path / "b" / "recording.mcap").read_bytes()
    assert a == b  # same seed -> the same data
    frames = RecordingReader(tmp_path / "a" / "recording.mcap").read_all()
    assert len(frames) == 14 and frames[0].truth["phase"] == "outside" and frames[-1].truth["phase"] == "inside"


@pytest.mark.parametrize("extra, msg", [
    (["--frames", "0"], "--frames"),
    (["--final-depth", "3"], "--final-depth"),
    (["--set", "sim.frame_period_ms=0"], "sim.frame_period_ms"),
    (["--png-frames", "99"], "--png-frames"),
])
def test_simulate_bad_arguments(tmp_path, capsys, extra, msg):
    rc = main(["simulate", "--out", str(tmp_path / "o"), "--frames", "3"] + extra)
    assert rc == 2 and msg in capsys.readouterr().err


def test_replay_loop_and_bad_output_buffer(recorded):
    path, frames, geom = recorded
    src = ReplaySource(path, loop=True)
    ts = [src.next_frame().t_acq_ns for _ in range(len(frames) + 2)]
    assert np.all(np.diff(ts) == 115_000_000)  # looping continues the time line
    with pytest.raises(Exception, match="img_out"):
        src.next_frame(img_out=np.zeros((5, 4, 4), np.uint8))
