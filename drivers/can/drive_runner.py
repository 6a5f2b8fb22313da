"""Serving simulated drives (``retinject.drivers.can.drive_sim.SimDrive``) on a python-can bus.

``DriveSimRunner(bus, drives)``: ``start()`` a real-time thread (used by ``retinject drive-sim`` in its own
process), or ``poll_once(now_s)`` for deterministic lockstep runs (no threads, no sleeps: drain the bus, hand
every frame to every drive, step them, send their frames). ``nodes_in_use(bus, nodes)``: which node ids another
device already serves on a bus (a simulated drive must never join as a duplicate).

Lockstep with python-can's ``virtual`` interface (or ``retinject.drivers.can.localbus.LocalBus``) in one process:
``master_bus = can.Bus(interface="virtual", channel="x")``, ``runner = DriveSimRunner(can.Bus(interface="virtual",
channel="x"), drives)``, then per period ``master.cycle(...); runner.poll_once(t)``; pass
``pump=lambda: runner.poll_once(clock())`` to ``Cia402Master.configure``. The simulated world reads axis
positions either with ``on_step(now_s, runner)`` (a callback after every poll) or from ``positions_out``: a
caller-owned float64 array of shape (n_drives,) (may be a view into shared memory) that the runner overwrites
with positions in metres after every poll.
"""
from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import can

from retinject.vocab.cia402 import COB_SDO_RX, COB_SDO_TX, PRODUCED_BASES

if TYPE_CHECKING:
    from retinject.drivers.can.drive_sim import SimDrive


def nodes_in_use(bus: can.BusABC, nodes, listen_s: float = 0.3, probe_s: float = 0.05) -> dict[int, str]:
    """Which of ``nodes`` another device already serves on ``bus`` (node id -> what gave it away).

    Listens ``listen_s`` for any frame with a COB-ID that a device of one of those node ids produces (its
    TPDOs, EMCY, SDO answers, heartbeat / boot-up): a running system shows itself within a cycle, an idle one
    within a heartbeat period. When the bus stayed silent (no master either, whose SDO exchanges a probe could
    disturb), each node id is also asked for its device type (SDO upload of 0x1000): a configured-but-silent
    drive answers within ``probe_s``. Two devices with one node id on a bus corrupt each other's frames; a
    simulated drive must never join as a duplicate."""
    ids = {int(n) for n in nodes}
    own = {base + n: n for n in ids for base in PRODUCED_BASES}
    found: dict[int, str] = {}
    heard = False
    t_end = time.monotonic() + max(0.0, float(listen_s))
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(min(left, 0.05))
        if m is None or m.is_error_frame:
            continue
        heard = True
        if not m.is_extended_id and m.arbitration_id in own:
            n = own[m.arbitration_id]
            found.setdefault(n, f"frame 0x{m.arbitration_id:03X} heard")
    if heard or found:
        return found
    for n in sorted(ids):
        bus.send(can.Message(arbitration_id=COB_SDO_RX + n, data=bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]),
                             is_extended_id=False))
    t_end = time.monotonic() + max(0.0, float(probe_s))
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(min(left, 0.02))
        if m is None or m.is_error_frame or m.is_extended_id:
            continue
        n = own.get(m.arbitration_id)
        if n is not None:
            found.setdefault(n, f"frame 0x{m.arbitration_id:03X} heard" if m.arbitration_id != COB_SDO_TX + n
                             else "answered an SDO upload of 0x1000")
    return found


class DriveSimRunner:
    """Serves ``drives`` on ``bus``: ``start()``/``stop()`` a real-time thread, or ``poll_once(now_s)`` in
    lockstep. ``positions_out``: optional float64 array (n_drives,) overwritten with positions in m after each
    poll; ``on_step(now_s, runner)``: optional callback after each poll. ``clock``: seconds, monotonic."""

    def __init__(self, bus: can.BusABC, drives: list[SimDrive], *, step_period_s: float = 0.001,
                 positions_out=None, on_step=None, clock=time.monotonic) -> None:
        if not drives:
            raise ValueError("DriveSimRunner needs at least one drive")
        ids = [d.node_id for d in drives]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate node ids {ids}")
        if positions_out is not None and len(positions_out) != len(drives):
            raise ValueError(f"positions_out has {len(positions_out)} entries for {len(drives)} drives")
        self.bus = bus
        self.drives = list(drives)
        self.step_period_s = float(step_period_s)
        self.positions_out = positions_out
        self.on_step = on_step
        self.clock = clock
        self.send_errors = 0
        self.frames_in = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def _send(self, out: list[can.Message]) -> None:
        if not out:
            return
        many = getattr(self.bus, "send_many", None)
        try:
            if many is not None and len(out) > 1:
                many(out)
                return
        except can.CanError:
            self.send_errors += len(out)
            return
        for m in out:
            try:
                self.bus.send(m)
            except can.CanError:
                self.send_errors += 1

    def _publish(self, now_s: float) -> None:
        po = self.positions_out
        if po is not None:
            for i, d in enumerate(self.drives):
                po[i] = d.position_m
        if self.on_step is not None:
            self.on_step(now_s, self)

    def poll_once(self, now_s: float, max_frames: int = 1000) -> int:
        """Lockstep: handle every frame waiting on the bus, step every drive, send; returns frames handled."""
        n = 0
        out: list[can.Message] = []
        while n < max_frames:
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            n += 1
            for d in self.drives:
                out += d.handle(msg, now_s)
        for d in self.drives:
            out += d.step(now_s)
        self._send(out)
        self.frames_in += n
        self._publish(now_s)
        return n

    def run(self, stop: threading.Event | None = None, poll_period_s: float = 0.0) -> None:
        """Real-time loop until ``stop`` is set. ``poll_period_s == 0``: block on the bus and answer every frame
        as it arrives, timers every step period. ``poll_period_s > 0``: sleep, then handle everything that
        arrived, step and send, every ``poll_period_s`` (adds up to that much latency, but a sender never has
        to wake this process: on these KVM guests a cross-CPU wake-up costs the sender ~20-60 us per frame)."""
        stop = stop or self._stop
        clock = self.clock
        if poll_period_s > 0:
            nxt = clock()
            while not stop.is_set():
                self.poll_once(clock())
                nxt += poll_period_s
                dt = nxt - clock()
                if dt > 0:
                    time.sleep(dt)
                else:
                    nxt = clock()
            return
        next_step = clock()
        while not stop.is_set():
            now = clock()
            wait = next_step - now
            msg = self.bus.recv(wait if wait > 0 else 0.0)
            # every frame that is already waiting is handled before the timers run: the frames arrived while
            # this process was not running (a host pause, a busy CPU), and a real drive would have seen them
            # on time; stepping first would take that pause for a lost SYNC / heartbeat of the master
            burst = 0
            while msg is not None:
                now = clock()
                self.frames_in += 1
                for d in self.drives:
                    self._send(d.handle(msg, now))
                burst += 1
                if burst >= 1000:  # a flood must not starve the drives' own timers
                    break
                msg = self.bus.recv(0.0)
            now = clock()
            if now >= next_step:
                for d in self.drives:
                    self._send(d.step(now))
                self._publish(now)
                next_step += self.step_period_s
                if next_step < now:
                    next_step = now + self.step_period_s

    def start(self) -> "DriveSimRunner":
        if self._thread is not None:
            raise RuntimeError("runner already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="drive-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> "DriveSimRunner":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
