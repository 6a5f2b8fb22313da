"""Cia402Master against simulated drives in another process (``retinject drive-sim``) over ``retinject_uds``;
and canopen's BaseNode402 as an independent master of the same simulated drives."""
from __future__ import annotations

import logging
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from retinject.vocab.cia402 import DS402, state_of_statusword
from retinject.drivers.can.cia402_master import Cia402Master, Cia402StartupError, Lifecycle
from retinject.drivers.can.drive_sim import DEFAULT_EDS
from retinject.drivers.can.testbus import UdsBus
from retinject.config import ConfigError, load_config
from retinject.vocab.states import Reason

CH = "mtest"
NODES = (1, 2, 3)
PERIOD = 0.002
TPDO_N = 25


@pytest.fixture(scope="module")
def drives():
    from retinject.drivers.can import cycle_kernel

    cycle_kernel.warm()  # compile (fresh clone) or load the kernel before start-up is timed
    d = tempfile.mkdtemp(prefix="rj-can-", dir="/tmp")  # short: AF_UNIX paths (conftest.short_tmp)
    old = os.environ.get("RETINJECT_CAN_DIR")
    os.environ["RETINJECT_CAN_DIR"] = str(d)
    p = subprocess.Popen([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", CH, "--nodes", "1,2,3",
                          "--poll-us", "0"], stdout=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.startswith("drive-sim ready"), line
        yield p
    finally:
        p.send_signal(signal.SIGTERM)  # Ctrl-C/SIGTERM must end it cleanly
        out, _ = p.communicate(timeout=10)
        assert p.returncode == 0 and '"nodes": [1, 2, 3]' in out
        if old is None:
            os.environ.pop("RETINJECT_CAN_DIR", None)
        else:
            os.environ["RETINJECT_CAN_DIR"] = old
        shutil.rmtree(d, ignore_errors=True)


class Injector:
    """A second participant on the bus: SDO to the drives (fault injection via 0x2F00), NMT, listening."""

    def __init__(self):
        self.bus = UdsBus(CH)
        self.emcy: list[tuple[int, int]] = []
        self.answers: dict[int, bytes] = {}

    def drain(self):
        while (m := self.bus.recv(0.0)) is not None:
            self._note(m)

    def _note(self, m):
        c = m.arbitration_id
        if 0x81 <= c <= 0xFF and len(m.data) >= 2:
            self.emcy.append((c - 0x80, struct.unpack_from("<H", m.data)[0]))
        elif 0x581 <= c <= 0x5FF and len(m.data) == 8:
            w = getattr(self, "_want", None)
            if w is not None and w == (c - 0x580, m.data[1], m.data[2], m.data[3]):
                self.answers[c - 0x580] = bytes(m.data)

    def request(self, node, data):
        self.drain()  # the master's SDO answers are heard here too: forget them first
        self.answers.pop(node, None)
        self._want = (node, data[1], data[2], data[3])
        self.bus.send(can.Message(arbitration_id=0x600 + node, data=data, is_extended_id=False))

    def write_req(self, node, idx, sub, fmt, val):
        raw = struct.pack(fmt, val)
        self.request(node, bytes([0x23 | ((4 - len(raw)) << 2), idx & 0xFF, idx >> 8, sub]) + raw + bytes(4 - len(raw)))

    def read_req(self, node, idx, sub):
        self.request(node, bytes([0x40, idx & 0xFF, idx >> 8, sub, 0, 0, 0, 0]))

    def wait(self, node, timeout=1.0):
        t_end = time.monotonic() + timeout
        while node not in self.answers and time.monotonic() < t_end:
            m = self.bus.recv(0.01)
            if m is not None:
                self._note(m)
        return self.answers.get(node)

    def write(self, node, idx, sub, fmt, val):
        self.write_req(node, idx, sub, fmt, val)
        r = self.wait(node)
        assert r is not None and r[0] == 0x60, (node, hex(idx), r)

    def read(self, node, idx, sub, fmt):
        self.read_req(node, idx, sub)
        r = self.wait(node)
        assert r is not None and r[0] & 0xE3 == 0x43, (node, hex(idx), r)
        return struct.unpack_from(fmt, r, 4)[0]

    def reset_all(self):
        """NMT reset node (clears injected faults, drives back to SWITCH ON DISABLED), wait for the boot-ups."""
        self.drain()
        self.bus.send(can.Message(arbitration_id=0, data=[0x81, 0], is_extended_id=False))
        seen, t_end = set(), time.monotonic() + 3
        while len(seen) < 3 and time.monotonic() < t_end:
            m = self.bus.recv(0.05)
            if m is not None and 0x701 <= m.arbitration_id <= 0x703 and bytes(m.data) == b"\x00":
                seen.add(m.arbitration_id - 0x700)
        assert seen == set(NODES)
        self.emcy.clear()

    def close(self):
        self.bus.shutdown()


@pytest.fixture
def inj(drives):
    i = Injector()
    i.reset_all()
    yield i
    UdsBus.inject_state(CH, can.BusState.ACTIVE)
    i.close()


def cfg_for(**over):
    base = {"can.channel": CH, "can.tpdo_timeout_cycles": 100, "can.heartbeat_consumer_ms": 1000}
    base.update({k.replace("__", "."): v for k, v in over.items()})
    return load_config(overrides={k: v for k, v in base.items()})


def run(m, v, seconds, each=None):
    """Cycle at 500 Hz for ``seconds`` (absolute deadlines); ``each(k, t, fb)`` after every cycle."""
    nxt = time.monotonic()
    fb = None
    for k in range(int(seconds / PERIOD)):
        fb = m.cycle(v)
        if each is not None and each(k, time.monotonic(), fb):
            break
        nxt += PERIOD
        dt = nxt - time.monotonic()
        if dt > 0:
            time.sleep(dt)
    return fb


def drive_states(inj):
    out = {}
    for n in NODES:
        sw = inj.read(n, 0x6041, 0, "<H")
        out[n] = (state_of_statusword(sw), inj.read(n, 0x606C, 0, "<i"))
    return out


def test_startup_csv_following_position_feedback_and_shutdown_disabled(inj):
    m = Cia402Master(cfg_for())
    try:
        m.configure()
        print(f"start-up to OPERATION ENABLED for 3 drives: {m.startup_s * 1e3:.0f} ms; {m.bus_load}")
        assert m.startup_s < 1.0
        assert m.lifecycle is Lifecycle.INACTIVE
        v = np.array([0.5e-3, 0.0, -0.2e-3])
        fb = run(m, v, 0.2)  # inactive: the set-points must not be sent
        assert fb.ok and not fb.commanding and np.all(np.abs(fb.pos_counts) <= 1)
        m.activate()
        p0 = fb.pos_m.copy()
        t0 = time.monotonic()
        fb = run(m, v, 1.0)
        dt = time.monotonic() - t0
        assert fb.ok, fb.describe()
        assert fb.commanding and fb.vel_m_s == pytest.approx(v, abs=1e-7)
        assert fb.pos_m - p0 == pytest.approx(v * dt, abs=3e-5)  # lag + acceleration + one period of age
        assert list(fb.state) == [DS402.OPERATION_ENABLED] * 3 and fb.fresh.max() <= 3
        with pytest.raises(RuntimeError, match="activate"):
            m.activate()
        m.deactivate()
        fb = run(m, v, 0.3)
        assert fb.vel_m_s == pytest.approx(0, abs=1e-9)  # inactive again: zero set-points, ramped down
    finally:
        final = m.shutdown()
    assert final == {1: "SWITCH_ON_DISABLED", 2: "SWITCH_ON_DISABLED", 3: "SWITCH_ON_DISABLED"}
    assert {n: s for n, (s, v) in drive_states(inj).items()} == {n: DS402.SWITCH_ON_DISABLED for n in NODES}
    assert m.cycle(np.zeros(3)).ok is False  # unconfigured: nothing sent, not ok


# (name, how to inject, expected reason, allowed detection time in s beyond the configured window)
FAULTS = [
    ("emcy_fault", lambda inj, m: inj.write_req(2, 0x2F00, 3, "<H", 0x8611), {Reason.DRIVE_EMCY, Reason.DRIVE_FAULT}, 0.08),
    ("heartbeat_stops", lambda inj, m: inj.write_req(1, 0x2F00, 2, "<B", 1), {Reason.HEARTBEAT_LOST}, 0.25 + 0.05 + 0.06),
    ("tpdo_dropped", lambda inj, m: inj.write_req(3, 0x2F00, 1, "<B", 1), {Reason.TPDO_TIMEOUT}, (TPDO_N + 1) * PERIOD + 0.04),
    ("drive_bus_off", lambda inj, m: inj.write_req(2, 0x2F00, 6, "<I", 300), {Reason.TPDO_TIMEOUT, Reason.CAN_LATENCY},
     (TPDO_N + 1) * PERIOD + 0.04),
    ("position_jump", lambda inj, m: inj.write_req(1, 0x2F00, 5, "<i", 5000), {Reason.POSITION_JUMP}, 0.06),
    ("error_passive", lambda inj, m: UdsBus.inject_state(CH, can.BusState.PASSIVE), {Reason.CAN_ERROR}, 0.06),
    ("master_bus_off", lambda inj, m: setattr(m.bus, "state", can.BusState.ERROR), {Reason.BUS_OFF}, 0.06),
    # a steady delay of every frame of drive 2 (30 ms: its onset gap is below the TPDO timeout, so only the
    # response probes can see it: 3 late answers at 20 ms spacing, each late after 20 ms)
    ("drive_delay_30ms", lambda inj, m: inj.write_req(2, 0x2F00, 4, "<I", 30000), {Reason.CAN_LATENCY}, 0.12),
    ("drive_delay_50ms", lambda inj, m: inj.write_req(1, 0x2F00, 4, "<I", 50000),
     {Reason.CAN_LATENCY, Reason.TPDO_TIMEOUT}, 0.12),
    # drive 1 accepts its set-points (0.3 mm/s) and reports OPERATION ENABLED but does not move: motion
    # supervision, bound window / v + lag = 30 um / 0.3 mm/s + 100 ms = 0.2 s (+ the SDO and a cycle)
    ("drive_not_following", lambda inj, m: inj.write_req(1, 0x2F00, 8, "<B", 1), {Reason.FOLLOWING_ERROR}, 0.2 + 0.06),
]


@pytest.mark.parametrize("name,inject,reasons,window", FAULTS, ids=[f[0] for f in FAULTS])
def test_injected_fault_is_detected_in_time_and_ends_in_quick_stop(inj, name, inject, reasons, window):
    # TPDO timeout 25 cycles (50 ms): shorter windows flake on a loaded 2-core VM (host pauses of ~20 ms). The
    # 30 ms delay's subject is the response probes: its onset gap (30 ms) plus such a pause passed 50 ms under
    # load and the TPDO timeout fired first (3 of 6 loaded runs), so that case gets 60 cycles (120 ms)
    tpdo_n = 60 if name == "drive_delay_30ms" else TPDO_N
    m = Cia402Master(cfg_for(can__tpdo_timeout_cycles=tpdo_n, can__heartbeat_consumer_ms=250))
    try:
        m.configure()
        m.activate()
        v = np.array([0.3e-3, 0.2e-3, -0.2e-3])
        fb = run(m, v, 0.3)
        assert fb.ok, fb.describe()
        t_inj = [None]
        t_det = [None]

        def each(k, t, fb):
            if k == 0:
                inject(inj, m)
                t_inj[0] = time.monotonic()
            if t_det[0] is None and fb.reason != Reason.NONE:
                t_det[0] = t
            inj.drain()
            return t_det[0] is not None and t - t_det[0] > 0.4

        fb = run(m, v, 2.0, each)
        assert t_det[0] is not None, f"{name}: not detected"
        assert Reason(fb.reason) in reasons, fb.describe()
        detect = t_det[0] - t_inj[0]
        print(f"{name}: {Reason(fb.reason).name} node {fb.fault_node} detected after {detect * 1e3:.1f} ms "
              f"(allowed {window * 1e3:.0f} ms)")
        assert detect <= window
        assert fb.quick_stop and not fb.commanding and not fb.ok
        if name == "master_bus_off":
            m.bus.state = can.BusState.ACTIVE  # the master could not send its quick stop: the drives stop
            time.sleep(0.35)                   # themselves when its heartbeat stays away (0x1016 -> 0x6007)
        if name == "drive_bus_off":
            time.sleep(0.1)
        states = drive_states(inj)
        for n, (s, vel) in states.items():
            assert s in (DS402.QUICK_STOP_ACTIVE, DS402.FAULT), (name, n, s)
            assert vel == 0, (name, n, vel)
    finally:
        m.shutdown()


def test_drive_fault_then_fault_reset_and_recover(inj):
    m = Cia402Master(cfg_for())
    try:
        m.configure()
        m.activate()
        v = np.array([0.2e-3, 0.0, 0.0])
        run(m, v, 0.2)
        inj.write_req(2, 0x2F00, 3, "<H", 0x8611)
        fb = run(m, v, 0.5)
        assert fb.reason == Reason.DRIVE_EMCY and fb.fault_node == 2 and fb.fault_code == 0x8611
        assert m.lifecycle is Lifecycle.INACTIVE  # the latched fault took the commands away
        assert fb.state[1] == DS402.FAULT and fb.state[0] == DS402.QUICK_STOP_ACTIVE and fb.emcy[1] == 0x8611
        with pytest.raises(RuntimeError, match="fault latched"):
            m.activate()
        m.recover()
        assert m.lifecycle is Lifecycle.INACTIVE and m.fb.reason == Reason.NONE
        m.activate()
        fb = run(m, v, 0.4)
        assert fb.ok and fb.vel_m_s[0] == pytest.approx(0.2e-3, abs=1e-8)
    finally:
        m.shutdown()


def test_startup_resets_a_drive_found_in_fault_and_logs_its_code(inj, caplog):
    inj.write(3, 0x2F00, 3, "<H", 0x5530)  # drive 3 in FAULT before start-up
    assert state_of_statusword(inj.read(3, 0x6041, 0, "<H")) is DS402.FAULT
    m = Cia402Master(cfg_for())
    try:
        with caplog.at_level(logging.WARNING, logger="retinject.drivers.can.cia402_master"):
            m.configure()
        assert "node 3: in FAULT at start-up, error code 0x603F = 0x5530; fault reset" in caplog.text
        assert list(m.fb.state) == [DS402.OPERATION_ENABLED] * 3
    finally:
        m.shutdown()


def test_startup_failures_name_the_node_the_object_and_the_answer(inj):
    m = Cia402Master(cfg_for(can__vendor_id=0x1234))
    with pytest.raises(Cia402StartupError, match=r"node 1: identity 0x1018:1 \(vendor-ID\) = 0x00000E7A, "
                                                  r"expected 0x00001234"):
        m.configure()
    assert m.lifecycle is Lifecycle.UNCONFIGURED
    m = Cia402Master(cfg_for(can__nodes=[1, 2, 9], can__startup_timeout_s=0.3))
    with pytest.raises(Cia402StartupError, match=r"node\(s\) \[9\]: no boot-up"):
        m.configure()
    m = Cia402Master(cfg_for(can__interface="no_such_interface"))
    with pytest.raises(Cia402StartupError, match="cannot open CAN interface 'no_such_interface'"):
        m.configure()


def test_bus_load_is_computed_and_refused_above_half():
    m = Cia402Master(cfg_for(), bus=None)
    assert 0.40 < m.bus_load.load < 0.48 and "45.0 %" in str(m.bus_load)  # 41.0 % cyclic + 4.0 % response probes
    assert "41.0 %" in str(Cia402Master(cfg_for(can__probe_ms=0)).bus_load)
    with pytest.raises(ConfigError, match="refusing the CAN configuration: CAN bus load 180.2 %"):
        Cia402Master(load_config(overrides=["can.bitrate=250000"]))
    with pytest.raises(ConfigError, match="master_node_id"):
        Cia402Master(load_config(overrides=["can.master_node_id=2"]))


_KILLED = textwrap.dedent("""
    import time, numpy as np
    from retinject.config import load_config
    from retinject.drivers.can.cia402_master import Cia402Master
    m = Cia402Master(load_config(overrides={"can.channel": "%s"}))
    m.configure(); m.activate()
    v = np.array([0.5e-3, 0.3e-3, 0.2e-3]); nxt = time.monotonic(); k = 0
    while True:
        m.cycle(v); k += 1
        if k == 100: print("moving", flush=True)
        nxt += 0.002; time.sleep(max(0.0, nxt - time.monotonic()))
""")


def test_control_process_sigkilled_drives_stop_themselves(inj):
    p = subprocess.Popen([sys.executable, "-c", _KILLED % CH], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "moving"
        time.sleep(0.1)
        inj.drain()
        inj.emcy.clear()
        p.send_signal(signal.SIGKILL)
        p.wait(5)
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            states = drive_states(inj)
            if all(s is DS402.QUICK_STOP_ACTIVE and v == 0 for s, v in states.values()):
                break
            time.sleep(0.05)
        assert all(s is DS402.QUICK_STOP_ACTIVE and v == 0 for s, v in states.values()), states
        codes = {c for _, c in inj.emcy}
        assert codes & {0x8130, 0x8700}, inj.emcy  # heartbeat lost / SYNC lost
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def fake_active_master():
    """A master 'configured' on a private virtual channel (no drives): garbage frames go straight into cycle()."""
    cfg = load_config(overrides=["can.interface=virtual", "can.channel=garbage"])
    bus = can.Bus(interface="virtual", channel="garbage-m")
    tx = can.Bus(interface="virtual", channel="garbage-m")
    m = Cia402Master(cfg, bus=bus)
    m.lifecycle = Lifecycle.ACTIVE
    yield m, tx
    bus.shutdown()
    tx.shutdown()


frames = st.builds(
    lambda cob, data, ext, rtr, err: can.Message(arbitration_id=cob, data=data, is_extended_id=ext,
                                                 is_remote_frame=rtr and not err, is_error_frame=err, dlc=len(data)),
    st.sampled_from([0x181, 0x182, 0x183, 0x281, 0x283, 0x81, 0x83, 0x701, 0x703, 0x40, 0x4]) | st.integers(0, 0x7FF),
    st.binary(max_size=8), st.booleans(), st.booleans(), st.booleans())


@settings(max_examples=150, deadline=None)
@given(st.lists(frames, max_size=30), st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3))
def test_garbage_frames_and_velocities_never_crash_the_master(fake_active_master, msgs, vel):
    m, tx = fake_active_master
    for msg in msgs:
        tx.send(msg)
    fb = m.cycle(np.array(vel))
    assert isinstance(fb.reason, int) and fb.pos_m.shape == (3,)
    assert all(abs(x) <= m.v_limit_counts for x in m._cmd_counts)  # never beyond the limit, whatever came in


def test_canopen_basenode402_drives_the_simulated_drive(inj):
    import canopen

    net = canopen.Network()
    net.connect(interface="retinject_uds", channel=CH)
    try:
        node = canopen.BaseNode402(1, str(DEFAULT_EDS))
        net.add_node(node)
        node.nmt.state = "PRE-OPERATIONAL"
        node.setup_402_state_machine()
        node.sdo[0x6060].raw = 9
        node.nmt.state = "OPERATIONAL"
        net.sync.start(0.01)
        node.rpdo[1].start(0.01)
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED" and node.op_mode == "CYCLIC SYNCHRONOUS VELOCITY"
        node.rpdo[1]["Target velocity"].raw = 4000
        time.sleep(0.4)
        assert node.sdo[0x606C].raw == 4000 and node.tpdo[1]["Velocity actual value"].raw == 4000
        p1 = node.tpdo[1]["Position actual value"].raw
        time.sleep(0.2)
        assert node.tpdo[1]["Position actual value"].raw > p1 + 500
        node.rpdo[1]["Target velocity"].raw = 0
        node.state = "SWITCH ON DISABLED"
        assert state_of_statusword(node.sdo[0x6041].raw) is DS402.SWITCH_ON_DISABLED
    finally:
        net.sync.stop()
        net.disconnect()


@pytest.fixture(scope="module")
def twin_masters(drives):
    """The same master twice, without drives: one on python-can's ``virtual`` bus (Message path), one on the
    test bus (the cycle kernel's raw port, on a channel of its own in the drives' directory); each with a sender
    of garbage."""
    cfg = load_config(overrides=["can.interface=virtual", "can.channel=twin"])
    vbus, vtx = can.Bus(interface="virtual", channel="twin-v"), can.Bus(interface="virtual", channel="twin-v")
    ubus = UdsBus("twin-u")
    utx = UdsBus("twin-u")
    mv, mu = Cia402Master(cfg, bus=vbus), Cia402Master(cfg, bus=ubus)
    assert mv._port_io is None and mu._port_io.port.bus is ubus  # the test bus offers its record port
    for m in (mv, mu):
        m.lifecycle = Lifecycle.ACTIVE
    yield mv, vtx, mu, utx, [0]
    for b in (vbus, vtx, ubus, utx):
        b.shutdown()


@settings(max_examples=120, deadline=None)
@given(st.lists(frames, max_size=30), st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3))
def test_raw_port_and_message_path_give_the_same_feedback(twin_masters, msgs, vel):
    """The raw port (kernel reads the sockets) and the python-can path (Python feeds the kernel) are one logic."""
    mv, vtx, mu, utx, clock = twin_masters
    for msg in msgs:
        vtx.send(msg)
        utx.send(msg)
    clock[0] += 2_000_000
    fv, fu = mv.cycle(np.array(vel), clock[0]), mu.cycle(np.array(vel), clock[0])
    for name in ("pos_counts", "vel_counts", "statusword", "state", "nmt", "fresh", "emcy", "pos_m"):
        assert np.array_equal(getattr(fv, name), getattr(fu, name)), name
    assert (fv.reason, fv.fault_node, fv.fault_code, fv.bad_frames, fv.rx_frames, fv.ok, fv.clamped) == \
        (fu.reason, fu.fault_node, fu.fault_code, fu.bad_frames, fu.rx_frames, fu.ok, fu.clamped)
    assert list(mv._cmd_counts) == list(mu._cmd_counts)
    # what the raw port sent is what the message path sent: RPDOs with the same set-points, then SYNC
    got = [utx.recv(0.5) for _ in range(4)]
    assert [g.arbitration_id for g in got] == [0x201, 0x202, 0x203, 0x80]
    want = [vtx.recv(0.5) for _ in range(4)]
    assert [bytes(g.data) for g in got] == [bytes(w.data) for w in want]
    while utx.recv(0.0) is not None or vtx.recv(0.0) is not None:  # heartbeats
        pass


def test_raw_port_serves_a_participant_joining_and_leaving_mid_run(inj):
    """A logger joining during the cyclic exchange gets the very next cycle's frames; one leaving is forgotten;
    the exchange with the drives goes on undisturbed."""
    m = Cia402Master(cfg_for())
    try:
        m.configure()
        assert m._port_io is not None and m._port_io.port.bus is m.bus
        m.activate()
        fb = run(m, np.zeros(3), 0.1)
        base_peers = m.bus.peers
        late = UdsBus(CH)
        fb = m.cycle(np.zeros(3))
        time.sleep(0.002)  # (the drives' SYNC watchdog allows no long pause here)
        ids = []
        while (msg := late.recv(0.0)) is not None:
            ids.append(msg.arbitration_id)
        assert 0x80 in ids and {0x201, 0x202, 0x203} <= set(ids), [hex(i) for i in ids]
        late.shutdown()
        fb = run(m, np.zeros(3), 0.1)
        assert fb.ok, fb.describe()
        assert m.bus.peers == base_peers
    finally:
        m.shutdown()


def test_the_master_imports_neither_the_simulated_drive_nor_the_test_bus():
    """Drivers by role: the real master shares its vocabulary with the simulated drive (``retinject.vocab.cia402``)
    and knows no bus type (the record port is asked for, not imported)."""
    code = ("import sys, retinject.drivers.can.cia402_master; "
            "print(sorted(m for m in sys.modules if m in ('retinject.drivers.can.drive_sim', 'retinject.drivers.can.sim_axis', "
            "'retinject.drivers.can.testbus', 'retinject.drivers.can.localbus') or m.startswith('rt.')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


@pytest.mark.parametrize("path", ["record port", "python-can messages"])
def test_a_steady_cycle_allocates_nothing_in_the_master(path, short_tmp, monkeypatch):
    """The cycle kernel over preallocated state: 2000 steady cycles (a TPDO in and the set-points out every
    cycle, faults latched, the probes' tail) leave no allocation behind in the master on either feeder; on the
    record port a cycle's transient peak is a few hundred bytes (ints, argument boxing), on the python-can path
    the bus itself copies every frame (freed again)."""
    import gc
    import tracemalloc

    from retinject.drivers.can.localbus import LocalBus

    monkeypatch.setenv("RETINJECT_CAN_DIR", str(short_tmp / "can"))
    cfg = cfg_for(can__channel="alloc")
    if path == "record port":
        bus, peer = UdsBus("alloc"), UdsBus("alloc")
    else:
        bus, peer = LocalBus("alloc"), LocalBus("alloc")
    m = Cia402Master(cfg, bus=bus)
    assert (m._port_io is not None) == (path == "record port")
    m.lifecycle = Lifecycle.ACTIVE
    v = np.array([1e-4, 0.0, -1e-4])
    tpdo = can.Message(arbitration_id=0x181, data=struct.pack("<ii", 0, 0), is_extended_id=False)
    t = [0]
    peaks = []
    traced = tracemalloc.get_traced_memory

    def cycles(k, measure=False):
        for _ in range(k):
            peer.send(tpdo)
            t[0] += 2_000_000
            if measure:
                tracemalloc.reset_peak()
                cur0 = traced()[0]
                m.cycle(v, t[0])
                peaks.append(traced()[1] - cur0)
            else:
                m.cycle(v, t[0])
            while peer.recv(0.0) is not None:
                pass

    try:
        cycles(200)  # warm: the faults of a bus without drives latch, the kernel is loaded
        gc.collect()
        tracemalloc.start()
        try:
            cycles(2000, measure=True)
            gc.collect()
            snap = tracemalloc.take_snapshot()
        finally:
            tracemalloc.stop()
        mine = [s for s in snap.statistics("filename")
                if s.traceback[0].filename.endswith(("drivers/can/cia402_master.py", "drivers/can/cycle_io.py",
                                                     "drivers/can/can_feedback.py"))]
        assert sum(s.size for s in mine) < 1024, [str(s) for s in mine]
        if path == "record port":  # (a few int objects and numba's argument boxing, freed in the cycle)
            assert np.median(peaks) < 256 and max(peaks) < 1024, (np.median(peaks), max(peaks))
        assert m.fb.rx_frames >= 2000
    finally:
        bus.shutdown()
        peer.shutdown()


@pytest.mark.parametrize("bad", [{"nodes": ()}, {"nodes": (1, 1)}, {"nodes": (0,)}, {"nodes": (1, 2.5)},
                                 {"rate_hz": 0.0}, {"rate_hz": float("nan")}, {"axis_v_limit": -1e-3},
                                 {"heartbeat_producer_ms": 0}, {"probe_ms": -1}, {"master_node_id": 128}])
def test_master_params_built_by_hand_are_checked(bad):
    """``CanMasterParams`` (what the example and a daemon hand the master) refuses nonsense with a clear
    ``ConfigError`` instead of a master that divides by zero or serves no axis."""
    from retinject.drivers.can.master_params import CanMasterParams

    kw = {"nodes": (1, 2, 3), "rate_hz": 500.0} | bad
    with pytest.raises(ConfigError, match="CAN master: "):
        CanMasterParams(**kw)


def test_master_params_from_the_configuration_match_it():
    from retinject.drivers.can.master_params import CanMasterParams

    cfg = load_config()
    p = CanMasterParams.from_config(cfg)
    assert p.nodes == tuple(cfg.can.nodes) and p.rate_hz == cfg.control.rate_hz
    assert p.v_limit_counts == cfg.robot.axis_v_limit * cfg.robot.counts_per_mm * 1e3
    assert Cia402Master(p, bus=None).bus_load.load == Cia402Master(cfg, bus=None).bus_load.load
