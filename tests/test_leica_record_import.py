"""``retinject leica-sim`` + ``retinject record`` over loopback (.mcap replays through the replay source, .npy),
and ``retinject import-reference`` (scale detection, padding, refusals)."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from retinject.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--set", "scan.n_rows=128", "--set", "scan.n_ascans=100", "--set", "scan.axial_um=26.4",
         "--set", "scan.lateral_um=40", "--set", "sim.frame_period_ms=40"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def scanner():
    procs = []

    def start(*extra):
        for _ in range(3):
            port = free_port()
            p = subprocess.Popen([sys.executable, "-m", "retinject.cli", "leica-sim", "--port", str(port), *SMALL, *extra],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
            procs.append(p)
            if p.stdout.readline().startswith("leica-sim ready"):
                return port
            p.kill()
        raise AssertionError("leica-sim did not start")

    yield start
    for p in procs:
        if p.poll() is None:
            p.terminate()
        try:
            p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()


def record(tmp_path, port, out, *extra):
    r = subprocess.run([sys.executable, "-m", "retinject.cli", "record", "--source", "leica", "--host", "127.0.0.1",
                        "--port", str(port), "--out", str(out), "--json", *SMALL, *extra],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    return r, (json.loads(r.stdout.strip().splitlines()[-1]) if r.stdout.strip() else None)


def test_record_mcap_from_the_simulated_scanner_and_replay_it(tmp_path, scanner):
    port = scanner()
    out = tmp_path / "leica.mcap"
    r, s = record(tmp_path, port, out, "--frames", "6")
    assert r.returncode == 0, r.stderr
    assert s["volumes"] == 6 and s["dropped"] == 0 and s["stream"]["connects"] == 1
    assert 30 < s["period_ms"]["median"] < 50  # the scanner's 40 ms
    from retinject.drivers.oct.replay_source import ReplaySource
    from retinject.config import load_config

    cfg = load_config(None, [x for x in SMALL if x != "--set"] + ["daemon.oct_source=replay", f"daemon.replay_file={out}"])
    src = ReplaySource.from_config(cfg)
    src.open()
    frames = []
    while (f := src.next_frame()) is not None:
        frames.append(f)
    src.close()
    assert len(frames) == 6 and frames[0].image.shape == (5, 128, 100)
    assert all(b.t_acq_ns > a.t_acq_ns for a, b in zip(frames, frames[1:]))
    assert frames[0].image.mean() > 5  # a rendered eye, not an empty volume


def test_record_npy_and_fault_counters(tmp_path, scanner):
    port = scanner("--bad-header-every", "9")
    out = tmp_path / "leica.npy"
    r, s = record(tmp_path, port, out, "--frames", "5")
    assert r.returncode == 0, r.stderr
    a = np.load(out)
    assert a.shape == (5, 5, 128, 100) and a.dtype == np.uint8
    assert s["dropped"] >= 1 and s["stream"]["dropped"]["bad_header"] >= 1


def test_record_without_a_scanner_says_why(tmp_path):
    r, s = record(tmp_path, free_port(), tmp_path / "x.mcap", "--frames", "2", "--timeout", "1")
    assert r.returncode == 1
    assert "no volume recorded" in r.stderr and "Traceback" not in r.stderr
    assert s["volumes"] == 0 and s["stream"]["connect_failures"] >= 1
    assert not (tmp_path / "x.mcap").exists()


def test_record_geometry_mismatch_is_refused_clearly(tmp_path, scanner, capsys):
    port = scanner()
    r, s = record(tmp_path, port, tmp_path / "x.npy", "--frames", "1", "--timeout", "1.5", "--set", "scan.n_ascans=99",
                  "--set", "scan.lateral_um=40.404")
    assert r.returncode == 1
    assert "100 A-scans" in s["last_drop_reason"] and "configured 128 x 99" in s["last_drop_reason"]
    assert main(["record", "--out", str(tmp_path / "y.txt")]) == 2
    assert "expected a .mcap" in capsys.readouterr().err


def _ref_run(tmp_path, scale=1.0, n=3, shape=(5, 1024, 1024)):
    d = tmp_path / "run"
    (d / "oct_volumes").mkdir(parents=True)
    (d / "seg_images").mkdir()
    rng = np.random.default_rng(0)
    vols = []
    for i in range(n):
        v = rng.integers(0, 256, shape).astype(np.float64)
        vols.append(v)
        np.save(d / "oct_volumes" / f"volume_{i * 2 + 1}.npy", v / 255.0 * scale if scale != 255.0 else v)
    (d / "oct_volumes" / "notes.txt").write_text("x")
    return d, vols


@pytest.mark.parametrize("scale", [1.0, 255.0])
def test_import_reference_detects_scale_and_removes_padding(tmp_path, scale, capsys):
    d, vols = _ref_run(tmp_path, scale)
    out = tmp_path / "ref.mcap"
    assert main(["import-reference", str(d), "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["volumes"] == 3 and s["scale"] == ("0..1" if scale == 1.0 else "0..255")
    assert s["skipped_files"] == ["notes.txt"]
    from retinject.drivers.oct.recording import RecordingReader

    rec = RecordingReader(out)
    frames = rec.read_all()
    assert [f.frame_seq for f in frames] == [1, 3, 5]
    for f, v in zip(frames, vols):
        assert np.array_equal(f.image, v[:, :, 12:1012].astype(np.uint8))
    assert rec.info["source"] == "reference" and rec.info["not_imported"] == "seg_images"


def test_import_reference_refuses_what_does_not_fit(tmp_path, capsys):
    d, _ = _ref_run(tmp_path, n=1, shape=(5, 1024, 1000))
    assert main(["import-reference", str(d), "--out", str(tmp_path / "a.mcap")]) == 2
    err = capsys.readouterr().err
    assert "shape (5, 1024, 1000), expected (5, 1024, 1024)" in err and "--pad" in err
    assert not (tmp_path / "a.mcap").exists()
    d2 = tmp_path / "r2"
    (d2 / "oct_volumes").mkdir(parents=True)
    np.save(d2 / "oct_volumes" / "volume_0.npy", np.full((5, 1024, 1024), 300.0))
    assert main(["import-reference", str(d2), "--out", str(tmp_path / "b.mcap")]) == 2
    assert "neither 0..1 nor 0..255" in capsys.readouterr().err
    (d2 / "oct_volumes" / "volume_0.npy").write_bytes(b"not numpy")
    assert main(["import-reference", str(d2), "--out", str(tmp_path / "b.mcap")]) == 2
    assert "cannot be read" in capsys.readouterr().err
    assert main(["import-reference", str(tmp_path / "nowhere"), "--out", str(tmp_path / "b.mcap")]) == 2
    assert "not a directory" in capsys.readouterr().err
