"""Fuzzing CAN frames into the CiA 402 master (``retinject.drivers.can.cia402_master.Cia402Master.cycle``) and into the
simulated drive (``retinject.drivers.can.drive_sim.SimDrive.handle``).

Lockstep on python-can's in-process ``virtual`` bus with a simulated clock (deterministic, no threads): the
master is configured against three simulated drives, then random frames (any COB-ID, our own COB-IDs with
random lengths and contents, remote/error/extended frames) are put on the bus between cycles.

Properties: ``cycle`` never raises, returns in bounded time, its feedback stays finite, and a malformed
frame with one of the master's COB-IDs is reported as a fault fact (never ignored silently into a wrong
position); ``SimDrive.handle``/``step`` never raise and the drive's queues stay bounded."""
from __future__ import annotations

import itertools
import time

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from retinject.drivers.can.drive_sim import DriveSimRunner, SimDrive
from retinject.config import load_config
from retinject.vocab.clock import SimClock
from retinject.vocab.states import Reason

SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NODES = (1, 2, 3)
_chan = itertools.count()


def frame_strategy(ids=st.integers(min_value=0, max_value=0x7FF)):
    return st.builds(
        lambda cob, data, kind: can.Message(
            arbitration_id=(cob | 0x1000000) if kind == "ext" else cob, data=b"" if kind == "rtr" else data,
            is_extended_id=kind == "ext", is_remote_frame=kind == "rtr", is_error_frame=kind == "err",
            dlc=len(data) if kind != "rtr" else 0),
        ids, st.binary(max_size=8), st.sampled_from(["std"] * 6 + ["ext", "rtr", "err"]))


OUR_COBS = sorted({b + n for n in NODES for b in (0x80, 0x180, 0x280, 0x700)} | {0x000, 0x080})
frames = st.lists(st.one_of(frame_strategy(), frame_strategy(st.sampled_from(OUR_COBS))), max_size=30)


class Lockstep:
    """Master + drives on one virtual channel, a third participant to inject frames, a simulated clock."""

    def __init__(self):
        ch = f"fuzz{next(_chan)}"
        self.cfg = load_config().with_overrides({"can.interface": "virtual", "can.channel": ch})
        self.clock = SimClock(1_000_000_000)
        self.drives = [SimDrive(n, start_s=1.0) for n in NODES]
        self.runner = DriveSimRunner(can.Bus(interface="virtual", channel=ch), self.drives,
                                     clock=lambda: self.clock.now_ns() * 1e-9)
        self.inject = can.Bus(interface="virtual", channel=ch)
        from retinject.drivers.can.cia402_master import Cia402Master

        self.master = Cia402Master(self.cfg, bus=can.Bus(interface="virtual", channel=ch), clock=self.clock)

        def pump():
            self.clock.advance(200_000)
            self.runner.poll_once(self.clock.now_ns() * 1e-9)

        self.master.configure(pump=pump)
        self.master.activate()
        self.period = self.master.period_ns

    def cycle(self, v=(0.0, 0.0, 0.0)):
        self.clock.advance(self.period)
        t0 = time.perf_counter()
        fb = self.master.cycle(np.asarray(v, float))
        dt = time.perf_counter() - t0
        self.runner.poll_once(self.clock.now_ns() * 1e-9)
        return fb, dt

    def close(self):
        self.master.shutdown()
        for b in (self.inject, self.runner.bus):
            b.shutdown()


def test_lockstep_baseline_has_no_fault():
    ls = Lockstep()
    try:
        for _ in range(50):
            fb, _ = ls.cycle((1e-4, 0.0, 1e-4))
        assert fb.ok and int(fb.reason) == 0, fb.describe()
    finally:
        ls.close()


@SETTINGS
@given(batch=st.lists(frames, min_size=1, max_size=5))
def test_master_survives_random_frames(batch):
    ls = Lockstep()
    try:
        worst = 0.0
        for fs in batch:
            for m in fs:
                ls.inject.send(m)
            fb, dt = ls.cycle((1e-4, 0.0, 1e-4))
            worst = max(worst, dt)
            assert np.isfinite(fb.pos_m).all() and np.isfinite(fb.vel_m_s).all()
        for _ in range(5):
            fb, dt = ls.cycle()
            worst = max(worst, dt)
        assert worst < 0.5, f"one cycle took {worst * 1e3:.1f} ms"
        r = int(fb.reason)
        assert r == 0 or Reason(r).is_fault
        if not fb.ok:  # a fault is a named fact with a reason
            assert r != 0, fb.describe()
    finally:
        ls.close()


@SETTINGS
@given(node=st.sampled_from(NODES), data=st.binary(max_size=8).filter(lambda d: len(d) != 8))
def test_malformed_tpdo_is_a_fault_fact(node, data):
    ls = Lockstep()
    try:
        ls.cycle()
        ls.inject.send(can.Message(arbitration_id=0x180 + node, data=data, is_extended_id=False))
        fb, _ = ls.cycle()
        assert int(fb.reason) == int(Reason.BAD_FRAME) and fb.fault_node == node and not fb.ok
        assert fb.bad_frames >= 1
    finally:
        ls.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fs=st.lists(frame_strategy(st.one_of(st.integers(min_value=0, max_value=0x7FF),
                                              st.sampled_from([0x000, 0x080, 0x601, 0x201, 0x701, 0x77F]))),
                   max_size=200),
       operational=st.booleans())
def test_sim_drive_handle_never_raises(fs, operational):
    d = SimDrive(1, start_s=0.0)
    now = 0.0
    d.step(now)
    if operational:
        d.handle(can.Message(arbitration_id=0, data=bytes([0x01, 1]), is_extended_id=False), now)
    for k, m in enumerate(fs):
        now += 0.0005
        out = d.handle(m, now)
        assert isinstance(out, list) and all(isinstance(x, can.Message) for x in out)
        assert all(len(x.data) <= 8 and 0 <= x.arbitration_id <= 0x7FF for x in out)
        if k % 8 == 0:
            d.step(now)
    d.step(now + 0.01)
    assert len(d._delayed) <= 10_000 and len(d._out) <= 10_000
    assert np.isfinite(d.position_counts) and np.isfinite(d.velocity_counts_s)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(reqs=st.lists(st.binary(min_size=0, max_size=8), max_size=60))
def test_sim_drive_sdo_server_fuzz(reqs):
    """Random SDO requests (pre-operational): answers are 8-byte frames on 0x580+id, never an exception."""
    d = SimDrive(5, start_s=0.0)
    d.step(0.0)
    now = 0.0
    for r in reqs:
        now += 0.001
        for x in d.handle(can.Message(arbitration_id=0x605, data=r, is_extended_id=False), now):
            if x.arbitration_id == 0x585:
                assert len(x.data) == 8
