"""The simulated CiA 402 drive as a pure model (frames in, frames out, no threads), and the lockstep path:
Cia402Master + DriveSimRunner.poll_once on python-can's ``virtual`` bus in one process with a simulated clock."""
from __future__ import annotations

import struct

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from retinject.vocab.cia402 import (DS402, EMCY_FOLLOWING, EMCY_HEARTBEAT, EMCY_POSITION_LIMIT, EMCY_SYNC_LOST,
                                EMCY_VELOCITY, state_of_statusword)
from retinject.drivers.can.drive_sim import DriveSimRunner, SimDrive

NID = 5


def M(cob, data=b""):
    return can.Message(arbitration_id=cob, data=bytes(data), is_extended_id=False)


class H:
    """Drives one SimDrive frame by frame at a simulated time."""

    def __init__(self, **kw):
        self.t = 0.0
        self.d = SimDrive(NID, **kw)
        self.out = list(self.d.step(0.0))  # boot-up

    def feed(self, msg):
        r = self.d.handle(msg, self.t)
        self.out += r
        return r

    def run(self, dt, sync_every=None, hb_every=None):
        """Advance ``dt`` s in 0.5 ms steps, optionally sending SYNC / master heartbeat periodically."""
        n = int(round(dt / 0.0005))
        for k in range(n):
            self.t += 0.0005
            if sync_every and k % int(round(sync_every / 0.0005)) == 0:
                self.feed(M(0x80))
            if hb_every and k % int(round(hb_every / 0.0005)) == 0:
                self.feed(M(0x77F, [5]))
            self.out += self.d.step(self.t)

    def sdo(self, data):
        r = [m for m in self.feed(M(0x600 + NID, data)) if m.arbitration_id == 0x580 + NID]
        assert len(r) == 1
        return bytes(r[0].data)

    def write(self, idx, sub, fmt, val):
        raw = struct.pack(fmt, val)
        r = self.sdo(bytes([0x23 | ((4 - len(raw)) << 2), idx & 0xFF, idx >> 8, sub]) + raw + bytes(4 - len(raw)))
        return 0 if r[0] == 0x60 else struct.unpack_from("<I", r, 4)[0]

    def read(self, idx, sub, fmt):
        r = self.sdo(bytes([0x40, idx & 0xFF, idx >> 8, sub, 0, 0, 0, 0]))
        assert r[0] & 0xE3 == 0x43, r.hex()
        return struct.unpack_from(fmt, r, 4)[0]

    def cw(self, value):
        assert self.write(0x6040, 0, "<H", value) == 0
        return state_of_statusword(self.d.statusword)

    def enable(self, mode=9):
        self.feed(M(0, [1, NID]))
        assert self.write(0x6060, 0, "<b", mode) == 0
        assert [self.cw(0x06), self.cw(0x07), self.cw(0x0F)] == [DS402.READY_TO_SWITCH_ON, DS402.SWITCHED_ON,
                                                                 DS402.OPERATION_ENABLED]

    def rpdo(self, cw, v):
        self.feed(M(0x200 + NID, struct.pack("<Hi", cw, v)))

    def emcys(self):
        return [struct.unpack_from("<H", m.data)[0] for m in self.out if m.arbitration_id == 0x80 + NID]

    def frames(self, cob):
        return [m for m in self.out if m.arbitration_id == cob]


def test_boot_up_nmt_heartbeat_and_identity():
    h = H()
    assert [bytes(m.data) for m in h.out] == [b"\x00"]  # boot-up
    assert h.read(0x1000, 0, "<I") == 0x00020192 and h.read(0x1018, 4, "<I") == 0x52490000 + NID
    assert h.write(0x1017, 0, "<H", 20) == 0
    h.run(0.1)
    hb = h.frames(0x700 + NID)[1:]
    assert 5 <= len(hb) <= 6 and all(bytes(m.data) == b"\x7f" for m in hb)  # pre-operational
    h.feed(M(0, [1, 0]))  # start all
    h.run(0.05)
    assert bytes(h.frames(0x700 + NID)[-1].data) == b"\x05"
    h.feed(M(0, [0x82, NID]))  # reset communication: boot-up again, heartbeat back to its default (off)
    assert bytes(h.d.step(h.t)[0].data) == b"\x00"
    assert h.read(0x1017, 0, "<H") == 0


def test_segmented_upload_and_sdo_abort_codes():
    h = H()
    r = h.sdo(bytes([0x40, 0x08, 0x10, 0, 0, 0, 0, 0]))
    assert r[0] == 0x41 and struct.unpack_from("<I", r, 4)[0] == len(b"retinject SimDrive CiA 402 CSV axis")
    name, t = b"", 0
    while True:
        s = h.sdo(bytes([0x60 | t << 4]) + bytes(7))
        name += s[1:8 - ((s[0] >> 1) & 7)]
        t ^= 1
        if s[0] & 1:
            break
    assert name == b"retinject SimDrive CiA 402 CSV axis"
    assert h.write(0x1234, 0, "<B", 1) == 0x06020000  # no such object
    assert h.write(0x1018, 9, "<I", 1) == 0x06090011  # no such sub-index
    assert h.write(0x6041, 0, "<H", 1) == 0x06010002  # read only
    assert h.write(0x6060, 0, "<b", 3) == 0x06090030  # only CSV (9) is supported
    assert h.write(0x6040, 0, "<I", 1) == 0x06070010  # length mismatch
    assert h.write(0x1600, 1, "<I", 0x60FF0020) == 0x06040043  # mapping while sub 0 != 0
    assert h.write(0x1A00, 0, "<B", 0) == 0
    for j in range(1, 4):
        assert h.write(0x1A00, j, "<I", 0x60640020) == 0
    assert h.write(0x1A00, 0, "<B", 3) == 0x06040042  # 96 bits > 64
    assert h.write(0x1A00, 1, "<I", 0x10080008) == 0
    assert h.write(0x1A00, 0, "<B", 1) == 0x06040041  # not mappable
    assert h.sdo(bytes([0xC0, 0, 0, 0, 0, 0, 0, 0]))[0] == 0x80  # block transfer refused with an abort


def test_pdo_mapping_by_sdo_changes_the_tpdo():
    h = H()
    h.feed(M(0, [1, NID]))
    for w in [(0x1800, 1, "<I", 0x80000000 | 0x185), (0x1A00, 0, "<B", 0), (0x1A00, 1, "<I", 0x60410010),
              (0x1A00, 0, "<B", 1), (0x1800, 1, "<I", 0x185)]:
        assert h.write(*w) == 0
    h.out.clear()
    h.feed(M(0x80))
    tp = h.frames(0x185)
    assert len(tp) == 1 and struct.unpack("<H", tp[0].data)[0] == h.d.statusword


def test_state_machine_quick_stop_options_fault_and_fault_reset():
    h = H()
    assert h.cw(0x0F) is DS402.SWITCH_ON_DISABLED  # no shortcut from switch on disabled
    h.enable()
    h.rpdo(0x0F, 10000)
    h.run(0.2, sync_every=0.002)
    assert abs(h.d.velocity_counts_s - 10000) < 1
    assert h.write(0x605A, 0, "<h", 6) == 0
    h.rpdo(0x02, 10000)  # quick stop: ramp on 0x6085 (100000 counts/s^2 -> 0.1 s), then stay (option 6)
    h.run(0.002, sync_every=0.002)
    assert h.d.state is DS402.QUICK_STOP_ACTIVE
    h.run(0.06, sync_every=0.002)
    assert 2000 < h.d.velocity_counts_s < 5000  # still ramping, at the quick stop deceleration
    h.run(0.1, sync_every=0.002)
    assert h.d.velocity_counts_s == 0 and h.d.state is DS402.QUICK_STOP_ACTIVE
    h.rpdo(0x0F, 0)
    h.run(0.004, sync_every=0.002)
    assert h.d.state is DS402.OPERATION_ENABLED  # option 6 allows going back
    assert h.write(0x605A, 0, "<h", 2) == 0
    h.rpdo(0x02, 0)
    h.run(0.004, sync_every=0.002)
    assert h.d.state is DS402.SWITCH_ON_DISABLED  # option 2: disabled after the ramp
    h.enable()
    h.rpdo(0x0F, 5000)
    h.run(0.1, sync_every=0.002)
    h.out.clear()
    h.d.raise_fault(EMCY_FOLLOWING)
    assert h.d.state is DS402.FAULT_REACTION_ACTIVE
    h.run(0.0005)  # frames from a Python hook leave with the next step()/handle()
    assert h.emcys() == [EMCY_FOLLOWING]
    h.run(0.2, sync_every=0.002)
    assert h.d.state is DS402.FAULT and h.d.velocity_counts_s == 0
    assert h.read(0x603F, 0, "<H") == EMCY_FOLLOWING and h.read(0x1003, 1, "<I") == EMCY_FOLLOWING
    assert h.cw(0x0F) is DS402.FAULT  # only a fault reset leaves FAULT
    assert h.cw(0x80) is DS402.SWITCH_ON_DISABLED and h.emcys()[-1] == 0
    assert h.read(0x603F, 0, "<H") == 0


def test_csv_velocity_tracking_lag_acceleration_limit_and_position():
    h = H()
    h.enable()
    a_max = h.read(0x60C5, 0, "<I")
    tau = h.read(0x2F01, 1, "<I") * 1e-6
    h.rpdo(0x0F, 15000)
    h.feed(M(0x80))
    h.run(0.01)  # acceleration-limited phase
    assert h.d.velocity_counts_s == pytest.approx(a_max * 0.01, rel=0.02)
    h.run(0.5, sync_every=0.002)
    assert h.d.velocity_counts_s == pytest.approx(15000, abs=1)
    p0, t0 = h.d.position_counts, h.t
    h.run(0.2, sync_every=0.002)
    assert h.d.position_counts - p0 == pytest.approx(15000 * (h.t - t0), rel=1e-6)
    # small step: first-order lag (no acceleration limit): 63 % after one time constant
    h.rpdo(0x0F, 15200)
    h.feed(M(0x80))
    h.run(tau)
    assert h.d.velocity_counts_s - 15000 == pytest.approx(200 * (1 - np.exp(-1)), abs=8)
    # TPDO1 on SYNC carries position and velocity actual
    h.out.clear()
    h.feed(M(0x80))
    pos, vel = struct.unpack("<ii", h.frames(0x180 + NID)[0].data)
    assert pos == round(h.d.position_counts) and vel == round(h.d.velocity_counts_s)
    assert h.d.position_m == pytest.approx(h.d.position_counts / 1e7)


def test_limits_raise_fault_with_standard_emcy_codes():
    h = H()
    h.enable()
    h.rpdo(0x0F, 30000)  # above max motor speed 0x6080 = 20000
    h.run(0.004, sync_every=0.002)
    assert h.emcys() == [EMCY_VELOCITY] and h.d.state in (DS402.FAULT_REACTION_ACTIVE, DS402.FAULT)
    h.run(0.01)
    assert h.cw(0x80) is DS402.SWITCH_ON_DISABLED
    assert h.write(0x60FF, 0, "<i", 0) == 0  # the old target would fault again at once
    h.enable()
    assert h.write(0x607D, 2, "<i", 500) == 0
    h.out.clear()
    h.rpdo(0x0F, 10000)
    h.run(0.2, sync_every=0.002)
    assert h.emcys() == [EMCY_POSITION_LIMIT] and h.d.state is DS402.FAULT
    assert h.d.position_counts < 1500  # stopped on the quick-stop ramp after crossing the limit


def test_heartbeat_consumer_and_sync_watchdog_stop_the_drive():
    h = H()
    assert h.write(0x1016, 1, "<I", (0x7F << 16) | 100) == 0
    assert h.write(0x605A, 0, "<h", 6) == 0  # quick stop and hold
    h.enable()
    h.rpdo(0x0F, 5000)
    h.run(0.2, sync_every=0.002, hb_every=0.05)
    assert h.d.state is DS402.OPERATION_ENABLED and h.emcys() == []
    h.run(0.1, sync_every=0.002)  # master heartbeat stops (SYNC goes on)
    h.run(0.06, sync_every=0.002)
    assert EMCY_HEARTBEAT in h.emcys() and h.d.state is DS402.QUICK_STOP_ACTIVE and h.d.velocity_counts_s == 0
    h2 = H()
    assert h2.write(0x1006, 0, "<I", 2000) == 0
    assert h2.write(0x605A, 0, "<h", 6) == 0
    h2.enable()
    h2.rpdo(0x0F, 5000)
    h2.run(0.1, sync_every=0.002)
    h2.run(0.09)  # SYNC stops: window 10 periods but at least SYNC_WATCHDOG_MIN_S (100 ms)
    assert h2.emcys() == [] and h2.d.state is DS402.OPERATION_ENABLED
    h2.run(0.02)
    assert h2.emcys() == [EMCY_SYNC_LOST] and h2.d.state is DS402.QUICK_STOP_ACTIVE


def test_a_drive_off_the_bus_is_stopped_by_its_own_watchdogs():
    """Regression (found by ``retinject experiment chaos``, seed 6): a drive that went bus-off kept moving at its
    last set-point until it came back, because its SYNC watchdog / heartbeat consumer were not run while off the
    bus; the depth axis then carried the needle ~200 um deeper after the master had quick-stopped the others."""
    for what in ("sync", "heartbeat"):
        h = H()
        if what == "sync":
            assert h.write(0x1006, 0, "<I", 2000) == 0
        else:
            assert h.write(0x1016, 1, "<I", (0x7F << 16) | 100) == 0
        assert h.write(0x605A, 0, "<h", 6) == 0
        h.enable()
        h.rpdo(0x0F, 5000)
        h.run(0.1, sync_every=0.002, hb_every=0.05)
        assert h.d.state is DS402.OPERATION_ENABLED and h.d.velocity_counts_s > 0
        h.d.go_bus_off(2.0, h.t)
        h.run(0.2, sync_every=0.002, hb_every=0.05)  # the master goes on, the drive hears none of it
        assert h.d.state is DS402.QUICK_STOP_ACTIVE and h.d.velocity_counts_s == 0, what
        assert h.d.bus_off_until > h.t  # still off the bus: stopped by itself


def test_fault_injection_hooks_by_sdo_object_0x2F00():
    h = H()
    h.enable()
    h.out.clear()
    assert h.write(0x2F00, 1, "<B", 1) == 0  # drop TPDOs
    h.run(0.02, sync_every=0.002)
    assert h.frames(0x180 + NID) == []
    assert h.write(0x2F00, 1, "<B", 0) == 0
    h.out.clear()
    # delay every frame by 3 ms (the answer to this very write is delayed too)
    assert h.feed(M(0x600 + NID, bytes([0x23, 0x00, 0x2F, 4]) + struct.pack("<I", 3000))) == []
    h.run(0.0035)
    assert len(h.frames(0x580 + NID)) == 1 and h.d.delay_s == pytest.approx(0.003)
    h.out.clear()
    r = h.feed(M(0x80))
    assert r == []
    h.run(0.0025)
    assert h.frames(0x180 + NID) == []
    h.run(0.001)
    assert len(h.frames(0x180 + NID)) == 1
    h.d.delay_s = 0.0
    p, pm = h.d.position_counts, h.d.position_m
    assert h.write(0x2F00, 5, "<i", 4000) == 0  # position jump: an encoder glitch
    assert h.d.position_counts == p + 4000 and h.read(0x6064, 0, "<i") == round(p + 4000)
    assert h.d.position_m == pm  # the motor did not move (regression: it used to teleport, chaos seed 1018)
    assert h.write(0x2F00, 6, "<I", 50) == 0  # bus-off for 50 ms
    h.out.clear()
    h.run(0.04, sync_every=0.002)
    assert h.out == [] and h.feed(M(0x600 + NID, [0x40, 0x41, 0x60, 0, 0, 0, 0, 0])) == []
    h.run(0.02, sync_every=0.002)
    assert 0x8140 in h.emcys()
    h.feed(M(0, [0x81, NID]))  # reset node clears injected faults
    assert not h.d.drop_tpdo and h.d.bus_off_until < 0


def test_constructor_rejects_bad_input_clearly(tmp_path):
    with pytest.raises(ValueError, match="1..127"):
        SimDrive(0)
    with pytest.raises(ValueError, match="cannot load EDS"):
        SimDrive(1, tmp_path / "missing.eds")
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000]\nParameterName=Device type\nObjectType=0x7\nDataType=0x0007\nAccessType=ro\nDefaultValue=0\n")
    with pytest.raises(ValueError, match="lacks object"):
        SimDrive(1, bad)


frames = st.builds(
    lambda cob, data, ext, rtr, err: can.Message(arbitration_id=cob if not ext else cob | 0x1000000, data=data,
                                                 is_extended_id=ext, is_remote_frame=rtr and not err,
                                                 is_error_frame=err, dlc=len(data)),
    st.sampled_from([0, 0x80, 0x77F, 0x200 + NID, 0x300 + NID, 0x600 + NID, 0x600 + NID, 0x700 + NID])
    | st.integers(0, 0x7FF),
    st.binary(max_size=8), st.booleans(), st.booleans(), st.booleans())


@settings(max_examples=120, deadline=None)
@given(st.lists(frames, max_size=40))
def test_garbage_frames_never_crash_the_drive(msgs):
    h = H()
    h.enable()
    for k, m in enumerate(msgs):
        h.t += 0.001
        h.feed(m)
        h.d.step(h.t)
    assert isinstance(h.d.statusword, int)


def _lockstep(seconds: float, vel_mm_s):
    """Master and drives in one process on python-can's virtual bus, simulated clock, no threads."""
    from retinject.drivers.can.cia402_master import Cia402Master
    from retinject.config import load_config
    from retinject.vocab.clock import SimClock

    ch = f"lockstep-{id(vel_mm_s)}"
    clock = SimClock(0)
    mbus = can.Bus(interface="virtual", channel=ch)
    dbus = can.Bus(interface="virtual", channel=ch)
    pos = np.zeros(3)
    runner = DriveSimRunner(dbus, [SimDrive(n) for n in (1, 2, 3)], positions_out=pos)

    def pump():
        clock.advance(250_000)
        runner.poll_once(clock.now_ns() * 1e-9)

    cfg = load_config(overrides=["can.interface=virtual"])
    m = Cia402Master(cfg, bus=mbus, clock=clock)
    try:
        m.configure(pump=pump)
        m.activate()
        v = np.asarray(vel_mm_s, float) * 1e-3
        trace = []
        for k in range(int(seconds * 500)):
            fb = m.cycle(v)
            for _ in range(8):  # 2 ms of simulated time in 0.25 ms steps
                pump()
            trace.append(fb.pos_m.copy())
        snap = dict(ok=fb.ok, desc=fb.describe(), vel=fb.vel_m_s.copy(), pos=fb.pos_m.copy(), fresh=fb.fresh.copy())
        return snap, np.array(trace), pos.copy(), m.shutdown()
    finally:
        m.shutdown()
        mbus.shutdown()
        dbus.shutdown()


def test_lockstep_master_and_drives_are_deterministic_and_follow_the_velocity():
    fb, trace, pos, final = _lockstep(1.0, [0.5, 0.0, -0.2])
    assert fb["ok"], fb["desc"]
    assert fb["vel"] == pytest.approx([0.5e-3, 0.0, -0.2e-3], abs=1e-7)
    assert pos == pytest.approx([0.5e-3, 0.0, -0.2e-3], abs=2e-5)  # 1 s at the speed, minus lag/acceleration
    assert fb["pos"] == pytest.approx(pos, abs=2e-6)  # feedback one period behind the model
    assert fb["fresh"].max() == 0
    assert final == {1: "SWITCH_ON_DISABLED", 2: "SWITCH_ON_DISABLED", 3: "SWITCH_ON_DISABLED"}
    _, trace2, pos2, _ = _lockstep(1.0, [0.5, 0.0, -0.2])
    assert np.array_equal(trace, trace2) and np.array_equal(pos, pos2)
