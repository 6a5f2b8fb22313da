"""``retinject leica-sim --follow``: the simulated scanner finds a daemon through its operator socket, reads the
simulated stage positions from the run's ``axes`` slot and publishes the ground truth (``_Follower``).

A follower that never attaches leaves the needle at its start in every image while the daemon's drives move:
APPROACH then runs until a drive's software position limit (the failure of
``test_daemon_leica.py::test_whole_insertion_over_the_leica_stream`` after the operator client moved to
``retinject.rt.daemon.opclient``). These tests need no daemon: a real operator server answers ``status``."""
from __future__ import annotations

import os
import threading
import time

import numpy as np

from retinject.rt.daemon import channels as ch
from retinject.rt.daemon.operator import OperatorServer
from retinject.rt.daemon.shm import SeqlockSlot
from retinject.vocab.clock import MonotonicClock


class FakeSimSource:
    """The simulator hooks the follower uses: the tip history and the ground truth at a time."""

    def __init__(self):
        self.tips: list[tuple[int, np.ndarray]] = []
        self.last_sim_frame = None

    def record_tip(self, t_ns, pos):
        self.tips.append((int(t_ns), np.array(pos, np.float64)))

    def last_truth(self):
        return None

    def truth_at(self, t_ns):
        tip = self.tips[-1][1] if self.tips else np.zeros(3)
        return tip, 1e-3, 1.4e-3


class StatusServer:
    """An operator socket that answers ``status`` with the run's shared-memory prefix (a thread polls it)."""

    def __init__(self, path, prefix):
        self.srv = OperatorServer(path, lambda req: {"state": "APPROACH", "shm_prefix": prefix})
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._loop, daemon=True)
        self.t.start()

    def _loop(self):
        while not self._stop.is_set():
            self.srv.poll(0.02)

    def close(self):
        self._stop.set()
        self.t.join(5)
        self.srv.close()


def test_follower_attaches_and_feeds_the_stage_positions(tmp_path):
    from retinject.commands.leica_sim import _Follower

    prefix = f"rjt{os.getpid()}_{os.urandom(3).hex()}"
    axes = SeqlockSlot(ch.AXES_DTYPE, name=f"{prefix}_axes", create=True)
    truth = SeqlockSlot(ch.TRUTH_DTYPE, name=f"{prefix}_truth", create=True)
    server = StatusServer(str(tmp_path / "op.sock"), prefix)
    src = FakeSimSource()
    clock = MonotonicClock()
    fol = _Follower(str(tmp_path / "op.sock"), src, clock)
    try:
        rec = np.zeros((), ch.AXES_DTYPE)
        rec["t_ns"] = clock.now_ns()
        rec["pos_m"][:3] = (1.5e-3, -0.2e-3, 0.1e-3)
        axes.write(rec)
        out = np.zeros((), ch.TRUTH_DTYPE)
        deadline = time.monotonic() + 10.0  # the watcher asks every 0.5 s; generous for a loaded machine
        while time.monotonic() < deadline and not (src.tips and truth.read(out) > 0):
            fol.tick()
            time.sleep(0.002)
        assert fol.attaches == 1, ("the follower never attached to the daemon's shared memory",
                                   getattr(fol, "watch_error", None))
        assert fol.watch_error is None, fol.watch_error
        assert src.tips, "the stage positions never reached the simulated scanner"
        assert src.tips[-1][0] == int(rec["t_ns"])
        np.testing.assert_allclose(src.tips[-1][1], (1.5e-3, -0.2e-3, 0.1e-3))
        np.testing.assert_allclose(out["axis_pos_m"], (1.5e-3, -0.2e-3, 0.1e-3))
        # a newer stage position follows
        rec["t_ns"] = clock.now_ns()
        rec["pos_m"][0] = 2.0e-3
        axes.write(rec)
        fol.tick()
        assert src.tips[-1][1][0] == 2.0e-3
    finally:
        fol.close()
        server.close()
        for s in (axes, truth):
            s.close()
            s.unlink()


def test_follower_without_a_daemon_keeps_waiting_quietly(tmp_path):
    from retinject.commands.leica_sim import _Follower

    src = FakeSimSource()
    fol = _Follower(str(tmp_path / "nobody.sock"), src, MonotonicClock())
    try:
        t_end = time.monotonic() + 1.2  # the watcher asks at least twice
        while time.monotonic() < t_end:
            fol.tick()
            time.sleep(0.01)
        assert fol.attaches == 0 and not src.tips
        assert fol.watch_error is None  # "no daemon yet" is not an error
        assert fol._t.is_alive()  # still watching for one
    finally:
        fol.close()
