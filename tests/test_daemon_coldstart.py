"""The first start on a fresh machine (issue 14): the daemon with an empty Numba cache.

Numba keeps its ``cache=True`` kernels in ``__pycache__`` next to each module, or in ``$NUMBA_CACHE_DIR``; these
tests point ``NUMBA_CACHE_DIR`` at an empty directory, so every kernel of every child compiles during start-up
(tens of seconds on 2 cores), as on a fresh clone. Start-up must reach IDLE with every drive enabled and no
fault: no watchdog may be armed, and no drive enabled, while a process still compiles. The CI test goes to IDLE
and stops; the slow one runs the whole insertion."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
pytestmark = pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing")


def _cache_files(d: Path) -> list[Path]:
    return [p for p in d.rglob("*") if p.suffix in (".nbi", ".nbc")]


def _start_cold(tmp_path, *extra):
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    sock = str(tmp_path / "op.sock")
    cmd = [sys.executable, "-m", "retinject.cli", "run", "--json", "--run-dir", str(tmp_path / "runs"), "--socket", sock,
           "--set", f"can.channel=cold{os.getpid()}{tmp_path.name[-6:]}", *extra]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
                         start_new_session=True)
    return p, sock, cache


def _stop(p: subprocess.Popen) -> tuple[str, str]:
    """End the daemon (SIGTERM: a controlled stop), kill it if it does not end; returns (stdout, stderr)."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        return p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        return p.communicate(timeout=10)


def _status(sock):
    from retinject.rt.daemon.opclient import send_command

    try:
        return send_command(sock, "status", timeout=1.0)
    except Exception:  # noqa: BLE001 - not listening yet
        return None


def test_cold_numba_cache_start_reaches_idle_with_every_drive_enabled(tmp_path):
    """CI's cold start: empty cache -> IDLE (INIT -> IDLE needs every drive in OPERATION ENABLED and fresh
    feedback), stays there without a fault for 3 s (longer than every watchdog), then a controlled stop."""
    p, sock, cache = _start_cold(tmp_path, "--set", "control.auto_start=false", "--set", "daemon.max_duration_s=600")
    out = err = ""
    try:
        assert not _cache_files(cache)
        t0 = time.monotonic()
        st = None
        while time.monotonic() - t0 < 400 and p.poll() is None:
            st = _status(sock)
            if st and st.get("state") != "INIT":
                break
            time.sleep(0.2)
        assert st is not None and st.get("state") == "IDLE", (st, p.poll())
        time.sleep(3.0)
        st = _status(sock)
        assert st and st["state"] == "IDLE" and st["fault"] is None, st
    finally:
        out, err = _stop(p)
    assert p.returncode == 0, err[-2000:]
    assert "Traceback" not in err
    s = json.loads(out.strip().splitlines()[-1])
    assert s["fault"] is None and not s["fault_events"], s
    assert any(x.startswith("IDLE (DRIVES_READY)") for x in s["states"]), s["states"]
    assert all(h["stage"] == 4 for h in s["processes"].values()), s["processes"]
    assert _cache_files(cache), "nothing was compiled into the empty cache: this was not a cold start"
    print(f"cold start-up {s['startup_s']:.1f} s")


@pytest.mark.slow
def test_cold_numba_cache_whole_insertion_succeeds(tmp_path):
    """The README's main command on a fresh machine: empty cache, the whole autonomous insertion."""
    p, sock, cache = _start_cold(tmp_path, "--set", "daemon.max_duration_s=600")
    try:
        out, err = p.communicate(timeout=900)
    finally:
        if p.poll() is None:
            _stop(p)
    assert p.returncode == 0, err[-2000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stop_reason"] == "done" and s["success"], s
    assert s["fault"] is None, s["fault"]
    assert _cache_files(cache)
    print(f"cold start-up {s['startup_s']:.1f} s, final error {s['final_error_um']:.1f} um")
