"""The whole daemon against the simulated Leica scanner over loopback (``daemon.oct_source = leica``): a full
insertion with the same outcome checks as with the in-process simulator (tests/test_daemon_system.py)."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from retinject.config import load_config

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
pytestmark = [pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing"),
              pytest.mark.usefixtures("warm_numba_cache")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_scanner(sock: str, *extra) -> tuple[subprocess.Popen, int]:
    """``retinject leica-sim`` on a free loopback port, following the daemon at ``sock``; returns once ready."""
    for _ in range(3):
        port = free_port()
        p = subprocess.Popen([sys.executable, "-m", "retinject.cli", "leica-sim", "--port", str(port), "--follow", sock,
                              *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        line = p.stdout.readline()
        if line.startswith("leica-sim ready"):
            return p, port
        p.kill()
        p.communicate(timeout=30)
    raise AssertionError(f"leica-sim did not start: {line!r}")


def stop_scanner(p: subprocess.Popen) -> dict:
    if p.poll() is None:
        p.terminate()
    try:
        out, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate(timeout=30)
    lines = [x for x in out.splitlines() if x.startswith("{")]
    assert lines, (out, err)
    return json.loads(lines[-1])


def leica_cfg(tmp_path, port, **ov):
    base = {"control.auto_start": True, "control.auto_retract": True, "daemon.max_duration_s": 90.0,
            "can.channel": f"t{os.getpid()}_{tmp_path.name[-8:]}", "daemon.socket": str(tmp_path / "op.sock"),
            "daemon.oct_source": "leica", "leica.host": "127.0.0.1", "leica.port": port,
            "leica.frame_period_ms": 115.0, "leica.latency_ms": 57.5, "pump.volume_ul": 10.0}
    base.update(ov)
    return load_config().with_overrides(base)


def test_whole_insertion_over_the_leica_stream(tmp_path):
    from retinject.rt.daemon.daemon import Daemon

    sock = str(tmp_path / "op.sock")
    scanner, port = start_scanner(sock)
    try:
        s = Daemon(leica_cfg(tmp_path, port), run_dir=str(tmp_path), progress=False, quiet=True).run()
    finally:
        sim = stop_scanner(scanner)
    states = " ".join(s["states"])
    # first: did the scanner follow the daemon's drives? (if not, the needle never moves in the images and
    # APPROACH runs to a drive's position limit: say so rather than only "fault")
    assert sim.get("daemon_attaches", 0) >= 1 and "follow_error" not in sim, ("the scanner never followed the daemon", sim)
    assert s["stop_reason"] == "done", (s, sim)
    for st in ("APPROACH", "INSERT", "HOLD", "INJECT", "RETRACT", "DONE"):
        assert st in states, states
    # the same outcome checks as the in-process simulator's end-to-end test
    assert not s["rpe_breached"]
    assert s["final_error_um"] is not None and s["final_error_um"] < 40.0, s
    assert 0.0 < s["final_relative_depth"] < 1.0
    assert s["frames"] >= 20
    assert sim["daemon_attaches"] >= 1 and sim["volumes"] >= s["frames"]
    assert sim["acks"] >= 5 * s["frames"] - 10  # the client acknowledged the B-scans
