"""``retinject drive-sim`` refuses a bus on which its node ids are already served (issue 20, item 5).

The attack: a second ``drive-sim`` with the daemon's node ids joined the live bus without a word and the
running daemon went to FAULT (DRIVE_FAULT). Now it listens first (and, on a silent bus, asks each node id for
its device type) and exits 2 with a clear message, before sending anything a drive would send; the running
master never sees it."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from retinject.drivers.can.cia402_master import Cia402Master
from retinject.config import load_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def can_dir(short_tmp, monkeypatch):
    monkeypatch.setenv("RETINJECT_CAN_DIR", str(short_tmp / "can"))


def _drive_sim(ch, nodes, *extra):
    return subprocess.Popen([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", ch, "--nodes", nodes, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _stop(p):
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        return p.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()


def test_a_second_drive_sim_with_the_same_node_ids_is_refused_on_a_silent_bus():
    first = _drive_sim("adm1", "1,2,3")
    try:
        assert first.stdout.readline().startswith("drive-sim ready")
        # the first drives are powered but unconfigured (no heartbeat yet): only the SDO probe finds them
        second = subprocess.run([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", "adm1", "--nodes", "3,4",
                                 "--duration", "2"], capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert second.returncode == 2, second
        assert "node id(s) [3] already on the bus" in second.stderr and "Traceback" not in second.stderr
        assert "ready" not in second.stdout
        other = subprocess.run([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", "adm1", "--nodes", "4,5",
                                "--duration", "0.5"], capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert other.returncode == 0 and other.stdout.startswith("drive-sim ready"), other  # other ids: welcome
    finally:
        _stop(first)


def test_a_second_drive_sim_cannot_disturb_a_running_master():
    first = _drive_sim("adm2", "1,2,3")
    stop = threading.Event()
    m = None
    faults: list[str] = []
    try:
        assert first.stdout.readline().startswith("drive-sim ready")
        m = Cia402Master(load_config().with_overrides({"can.channel": "adm2"}))
        m.configure()
        m.activate()

        def loop():
            v = np.array([0.1e-3, 0.0, 0.1e-3])
            while not stop.is_set():
                fb = m.cycle(v)
                if int(fb.reason):
                    faults.append(fb.describe())
                    return
                time.sleep(0.002)

        t = threading.Thread(target=loop, daemon=True)
        t.start()
        time.sleep(0.3)
        t0 = time.monotonic()
        second = subprocess.run([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", "adm2", "--nodes", "1,2,3",
                                 "--duration", "3"], capture_output=True, text=True, cwd=ROOT, timeout=60)
        took = time.monotonic() - t0
        time.sleep(0.3)
        stop.set()
        t.join(5)
        assert second.returncode == 2 and "already on the bus" in second.stderr, second
        assert "frame 0x" in second.stderr and "ready" not in second.stdout
        assert not faults, f"the running master was disturbed: {faults}"
        print(f"second drive-sim refused after {took:.2f} s (process start included)")
    finally:
        stop.set()
        if m is not None:
            m.shutdown()
        _stop(first)


@pytest.mark.parametrize("argv,what", [
    (["--duration", "nan"], "finite"), (["--duration", "1e300"], "between 0 and"), (["--duration", "-1"], "between 0 and"),
    (["--duration", "inf"], "finite"), (["--poll-us", "nan"], "finite"), (["--channel", ""], "empty --channel"),
    (["--interface", " "], "empty --interface"),
])
def test_bad_numbers_and_empty_names_are_refused_at_once(argv, what):
    p = subprocess.run([sys.executable, "-m", "retinject.cli", "drive-sim", *argv], capture_output=True, text=True,
                       cwd=ROOT, timeout=30)
    assert p.returncode == 2 and what in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_a_daemon_refused_on_a_busy_bus_leaves_no_telemetry_and_no_summary(tmp_path):
    """Issue 20 item 13: the refusal printed a UserError plus a whole summary and left an MCAP."""
    import can

    from retinject.drivers.can.testbus import UdsBus

    bus = UdsBus("adm3")
    stop = threading.Event()

    def chatter():  # another device's heartbeat, every 20 ms
        while not stop.is_set():
            try:
                bus.send(can.Message(arbitration_id=0x705, data=b"\x05", is_extended_id=False))
            except can.CanError:
                pass
            time.sleep(0.02)

    t = threading.Thread(target=chatter, daemon=True)
    t.start()
    try:
        p = subprocess.run([sys.executable, "-m", "retinject.cli", "run", "--no-rt", "--json", "--run-dir",
                            str(tmp_path / "runs"), "--socket", str(tmp_path / "op.sock"), "--set", "can.channel=adm3"],
                           capture_output=True, text=True, cwd=ROOT, timeout=120)
    finally:
        stop.set()
        t.join(2)
        bus.shutdown()
    assert p.returncode == 2 and "is in use (frame 0x705 heard)" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert p.stdout.strip() == "", p.stdout
    assert not list(tmp_path.rglob("*.mcap")) and not (tmp_path / "op.sock").exists()
