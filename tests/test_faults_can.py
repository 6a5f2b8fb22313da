"""CAN faults at the driver level that the CAN tests (``tests/test_can_master.py``) do not cover: a second
master on the same bus (a second daemon) must be refused before it touches any drive, and the first master
must keep its drives."""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from retinject.drivers.can.cia402_master import Cia402Master, Cia402StartupError
from retinject.config import load_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def can_dir(short_tmp, monkeypatch):
    monkeypatch.setenv("RETINJECT_CAN_DIR", str(short_tmp / "can"))
    return short_tmp / "can"


def _cfg(ch):
    return load_config().with_overrides({"can.channel": ch})


def test_a_second_master_is_refused_and_the_first_keeps_its_drives(tmp_path):
    ch = "twomasters"
    srv = subprocess.Popen([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", ch, "--nodes", "1,2,3"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    first = None
    stop = threading.Event()
    try:
        line = srv.stdout.readline()
        if not line.startswith("drive-sim ready"):
            srv.kill()
            raise AssertionError(f"drive-sim did not start: {line!r}; stderr: {srv.communicate(timeout=30)[1][-2000:]}")
        first = Cia402Master(_cfg(ch))
        first.configure()
        first.activate()
        faults = []

        def loop():  # the first master's control loop, 500 Hz
            import numpy as np

            v = np.zeros(3)
            while not stop.is_set():
                fb = first.cycle(v)
                if int(fb.reason):
                    faults.append(fb.describe())
                time.sleep(0.002)

        t = threading.Thread(target=loop, daemon=True)
        t.start()
        time.sleep(0.3)
        second = Cia402Master(_cfg(ch))
        t0 = time.monotonic()
        with pytest.raises(Cia402StartupError, match=r"another CANopen master is active on retinject_uds twomasters "
                                                     r"\(SYNC 0x080 seen\)"):
            second.configure()
        assert time.monotonic() - t0 < 1.0
        time.sleep(0.3)
        assert not faults, faults  # the refused second master disturbed nothing
    finally:
        stop.set()
        time.sleep(0.05)
        if first is not None:
            first.shutdown()
        srv.terminate()
        srv.communicate(timeout=10)


def test_an_idle_bus_is_not_mistaken_for_another_master():
    """The listen window sees only the drives' own frames (heartbeats, boot-up): start-up proceeds."""
    a = can.Bus(interface="retinject_uds", channel="quiet")
    b = can.Bus(interface="retinject_uds", channel="quiet")
    try:
        m = Cia402Master(_cfg("quiet"), bus=a)
        b.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))  # a drive's heartbeat
        b.send(can.Message(arbitration_id=0x081, data=bytes(8), is_extended_id=False))  # a drive's EMCY
        m._refuse_if_other_master(0.1)  # no raise
    finally:
        a.shutdown()
        b.shutdown()
