"""The cross-process test bus ``retinject_uds``: delivery, order, crashes, latency, error states, CLI tools."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import can
import numpy as np
import pytest

from retinject.drivers.can.testbus import CAN_ERR_BUSOFF, CAN_ERR_CRTL, UdsBus, channel_dir


@pytest.fixture(autouse=True)
def can_dir(short_tmp, monkeypatch):
    monkeypatch.setenv("RETINJECT_CAN_DIR", str(short_tmp / "can"))
    return short_tmp / "can"


def _bus(ch="t", **kw):
    return can.Bus(interface="retinject_uds", channel=ch, **kw)


def _recv_all(bus, n, timeout=3.0):
    out = []
    t_end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < t_end:
        m = bus.recv(0.05)
        if m is not None:
            out.append(m)
    return out


_PEER = textwrap.dedent("""
    import sys, time, can
    b = can.Bus(interface="retinject_uds", channel=sys.argv[1])
    mode = sys.argv[2]
    print("ready", flush=True)
    if mode == "echo":          # answer every frame with id+1, same data
        while True:
            m = b.recv(1.0)
            if m is not None:
                b.send(can.Message(arbitration_id=m.arbitration_id + 1, data=m.data, is_extended_id=False))
    elif mode == "burst":       # 500 numbered frames, then wait to be killed
        sys.stdin.readline()
        for k in range(500):
            b.send(can.Message(arbitration_id=0x100, data=k.to_bytes(2, "little"), is_extended_id=False))
        print("sent", flush=True)
        time.sleep(60)
    elif mode == "deaf":        # joins and never reads
        time.sleep(60)
""")


def _spawn(ch, mode):
    p = subprocess.Popen([sys.executable, "-c", _PEER, ch, mode], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "ready"
    return p


def test_interface_is_registered_and_every_other_participant_receives_in_order():
    a, b, c = _bus(), _bus(), _bus()
    try:
        assert isinstance(a, UdsBus) and a.peers == 2
        for k in range(200):
            a.send(can.Message(arbitration_id=0x200 + (k % 3), data=[k & 0xFF, k >> 8], is_extended_id=False))
        for rx in (b, c):
            got = _recv_all(rx, 200)
            assert len(got) == 200
            assert [m.data[0] | m.data[1] << 8 for m in got] == list(range(200))
            assert all(m.is_rx and not m.is_extended_id for m in got)
        assert a.recv(0.0) is None  # not its own frames
        b.send(can.Message(arbitration_id=0x1ABCDEF, data=b"\x01", is_extended_id=True))
        m = a.recv(1.0)
        assert m.arbitration_id == 0x1ABCDEF and m.is_extended_id and bytes(m.data) == b"\x01"
        assert c.recv(1.0).arbitration_id == 0x1ABCDEF
    finally:
        for x in (a, b, c):
            x.shutdown()


def test_receive_own_messages_and_send_many_keep_order():
    a = _bus(receive_own_messages=True)
    b = _bus()
    try:
        msgs = [can.Message(arbitration_id=0x300 + k, data=[k], is_extended_id=False) for k in range(40)]
        a.send_many(msgs)  # more than one packet's worth (MAX_BATCH) is split, order kept
        got = _recv_all(b, 40)
        assert [m.arbitration_id for m in got] == [0x300 + k for k in range(40)]
        own = _recv_all(a, 40)
        assert [m.arbitration_id for m in own] == [0x300 + k for k in range(40)] and not own[0].is_rx
    finally:
        a.shutdown()
        b.shutdown()


def test_across_processes_crashed_and_deaf_participants_never_block_others(can_dir):
    ch = "x"
    burst = _spawn(ch, "burst")
    deaf = _spawn(ch, "deaf")
    rx = _bus(ch)
    try:
        time.sleep(0.05)
        burst.stdin.write("go\n")
        burst.stdin.flush()
        assert burst.stdout.readline().strip() == "sent"
        got = _recv_all(rx, 500)
        assert [int.from_bytes(m.data, "little") for m in got] == list(range(500))  # per-sender order
        # the deaf peer never reads: our sends must neither block nor fail once its buffer is full
        t0 = time.monotonic()
        m = can.Message(arbitration_id=0x7, data=bytes(8), is_extended_id=False)
        for _ in range(5000):
            rx.send(m)
        assert time.monotonic() - t0 < 5.0
        assert rx.dropped > 0
        # crash the sender: its socket file stays behind; the next participant removes it and nobody blocks
        burst.send_signal(signal.SIGKILL)
        burst.wait(5)
        deaf.send_signal(signal.SIGKILL)
        deaf.wait(5)
        stale = list(channel_dir(ch).glob("p-*.sock"))
        assert len(stale) == 3  # two dead ones + ours
        late = _bus(ch)
        try:
            assert late.peers == 1 and len(list(channel_dir(ch).glob("p-*.sock"))) == 2
            rx.send(can.Message(arbitration_id=0x55, data=b"ok", is_extended_id=False))
            assert bytes(late.recv(2.0).data) == b"ok"
        finally:
            late.shutdown()
    finally:
        for p in (burst, deaf):
            if p.poll() is None:
                p.kill()
                p.wait()
        rx.shutdown()


def test_cross_process_latency_is_measured_and_small():
    echo = _spawn("lat", "echo")
    bus = _bus("lat")
    try:
        time.sleep(0.05)
        rtt = []
        for k in range(300):
            t0 = time.perf_counter_ns()
            bus.send(can.Message(arbitration_id=0x10, data=k.to_bytes(4, "little"), is_extended_id=False))
            m = bus.recv(1.0)
            t1 = time.perf_counter_ns()
            assert m is not None and m.arbitration_id == 0x11 and int.from_bytes(m.data, "little") == k
            rtt.append((t1 - t0) / 2e3)  # one-way ~ half the round trip, us
            time.sleep(0.001)
        med, p99 = np.median(rtt), np.percentile(rtt, 99)
        print(f"retinject_uds one-way latency (half round trip, Python echo peer): median {med:.0f} us, p99 {p99:.0f} us")
        assert med < 2000  # generous: a loaded 2-core VM; typical values are 30-100 us
    finally:
        echo.kill()
        echo.wait()
        bus.shutdown()


def test_injected_bus_states_are_visible_as_state_and_error_frames():
    a, b = _bus(), _bus()
    try:
        UdsBus.inject_state("t", can.BusState.PASSIVE)
        for bus in (a, b):
            m = bus.recv(1.0)
            assert m.is_error_frame and m.arbitration_id & CAN_ERR_CRTL and m.data[1] & 0x30
            assert bus.state is can.BusState.PASSIVE
        b.state = can.BusState.ERROR  # bus-off on one participant
        m = b.recv(1.0)
        assert m.is_error_frame and m.arbitration_id & CAN_ERR_BUSOFF
        with pytest.raises(can.CanOperationError, match="bus-off"):
            b.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
        a.send(can.Message(arbitration_id=2, data=b"", is_extended_id=False))
        assert b.recv(0.1) is None  # a bus-off controller hears nothing
        b.state = can.BusState.ACTIVE
        assert b.recv(0.5).is_error_frame  # "restarted"
        a.send(can.Message(arbitration_id=3, data=b"", is_extended_id=False))
        assert b.recv(1.0).arbitration_id == 3
        with pytest.raises(ValueError, match="BusState"):
            a.state = "bus-off"
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("bad", ["", "a/b", "..", "x\0y"])
def test_bad_channel_names_are_refused_clearly(bad):
    with pytest.raises(ValueError, match="plain name"):
        _bus(bad)


def _default_sigint():
    """In the child before exec: SIGINT back to its default, whatever this test process inherited (a shell
    starts background jobs with SIGINT ignored, and an ignored signal survives exec: Python would then install
    no KeyboardInterrupt handler and ``can.logger`` could not be stopped by Ctrl-C)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _end(p: subprocess.Popen, sig=signal.SIGINT, wait_s: float = 10.0) -> float | None:
    """Stop ``p`` with ``sig``; returns how long it took, or None if it had to be killed (SIGTERM, SIGKILL)."""
    if p.poll() is not None:
        return 0.0
    t0 = time.monotonic()
    p.send_signal(sig)
    try:
        p.wait(wait_s)
        return time.monotonic() - t0
    except subprocess.TimeoutExpired:
        p.terminate()
        try:
            p.wait(2.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)
        return None


def _unread_bytes(sock) -> int:
    """Bytes this end sent that the peer has not read yet (SIOCOUTQ on a Unix socket)."""
    import fcntl
    import struct
    import termios

    return struct.unpack("i", fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0"))[0]


def test_python_can_logger_and_player_work_on_it(tmp_path):
    """can.player feeds can.logger over the test bus; the logger ends promptly on SIGINT (KeyboardInterrupt in its
    recv loop). Deterministic: the test waits until the logger has read every frame (its connection's unread
    bytes are 0) instead of sleeping, and every process it starts is ended, also when an assertion fails."""
    env = dict(os.environ)
    log_file = tmp_path / "in.asc"
    log_file.write_text(
        "date Sat Dec 12 10:00:00.000 am 2026\nbase hex  timestamps absolute\nno internal events logged\n"
        "   0.000000 1  181             Rx   d 8 01 02 03 04 05 06 07 08\n"
        "   0.010000 1  281             Rx   d 2 37 02\n"
        "   0.020000 1  701             Rx   d 1 05\n")
    out = tmp_path / "out.log"
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "retinject_uds", "-c", "cli", "-f", str(out)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              preexec_fn=_default_sigint)
    me = None
    took = None
    try:
        t_end = time.monotonic() + 60
        while len(list(channel_dir("cli").glob("p-*.sock"))) < 1 and time.monotonic() < t_end and logger.poll() is None:
            time.sleep(0.05)
        assert logger.poll() is None, logger.communicate()[0]
        r = subprocess.run([sys.executable, "-m", "can.player", "-i", "retinject_uds", "-c", "cli", str(log_file)],
                           env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        # the player has exited, its frames wait in the logger's connection; a frame of ours after them: once
        # the logger has read it (no unread bytes left on our connection) it has also read the player's
        me = _bus("cli")
        me.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
        socks = list(me._tx.values())
        assert socks, "the logger is not on the bus"
        t_end = time.monotonic() + 30
        while any(_unread_bytes(s) for s in socks) and time.monotonic() < t_end:
            time.sleep(0.01)
        assert not any(_unread_bytes(s) for s in socks), "the logger did not read its frames within 30 s"
        time.sleep(0.05)
    finally:
        if me is not None:
            me.shutdown()
        took = _end(logger, signal.SIGINT)
    output = logger.communicate()[0] if logger.stdout else ""
    assert took is not None, f"can.logger did not end within 10 s of SIGINT (killed): {output}"
    text = out.read_text()
    assert "181#0102030405060708" in text.replace(" ", "") and "281#3702" in text and "701#05" in text


def test_a_blocked_recv_wakes_up_for_a_signal(tmp_path):
    """The receive path wakes for signals: a process blocked in ``recv()`` with no timeout ends on SIGINT
    (KeyboardInterrupt reaches its loop) and on SIGTERM within seconds, and the test ends it in any case."""
    code = textwrap.dedent("""
        import can, sys
        import retinject.drivers.can.testbus  # noqa: F401  (registers the interface)
        bus = can.Bus(interface="retinject_uds", channel="sig")
        print("ready", flush=True)
        try:
            while True:
                bus.recv()  # blocks without a timeout
        except KeyboardInterrupt:
            print("interrupted", flush=True)
        finally:
            bus.shutdown()
    """)
    env = dict(os.environ)
    for sig, want_rc in ((signal.SIGINT, 0), (signal.SIGTERM, -signal.SIGTERM)):
        p = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, preexec_fn=_default_sigint)
        try:
            assert p.stdout.readline().strip() == "ready"
            time.sleep(0.2)
            took = _end(p, sig, wait_s=10.0)
            assert took is not None and took < 5.0, f"{sig.name}: did not end"
            assert p.returncode == want_rc, (sig.name, p.returncode, p.stdout.read())
        finally:
            _end(p, signal.SIGKILL, wait_s=5.0)
            if p.stdout:
                p.stdout.close()


def test_record_port_is_an_optional_interface_that_only_the_test_bus_offers():
    """The master asks a bus for its record port once: python-can buses have none; the test bus's port sends whole
    wire records to its peers, refuses anything else clearly, and hands back what a reader found."""
    from retinject.drivers.can.localbus import LocalBus
    from retinject.drivers.can.record_port import RecordPort, record_port
    from retinject.drivers.can.wire import KIND_FRAME, REC, RECORD, STATE_CODE

    v, lb = can.Bus(interface="virtual", channel="rp"), LocalBus("rp")
    a, b = _bus("rp"), _bus("rp")
    try:
        assert record_port(v) is None and record_port(lb) is None and record_port(object()) is None
        port = record_port(a)
        assert isinstance(port, RecordPort) and port.usable
        rx, tx, lfd = port.fds()
        assert len(rx) == len(tx) == 1 and lfd >= 0
        gen = port.generation
        port.send_records(RECORD.pack(KIND_FRAME, 0, 2, 0, 0x181, 0.0, b"\x01\x02"))
        m = b.recv(1.0)
        assert m.arbitration_id == 0x181 and bytes(m.data) == b"\x01\x02"
        for bad in (b"", b"x" * 79, bytes(REC * 33)):
            with pytest.raises(ValueError, match="records"):
                port.send_records(bad)
        port.apply_state(STATE_CODE[can.BusState.PASSIVE])
        assert a.state is can.BusState.PASSIVE and not port.usable  # the error frame waits: recv's turn
        assert a.recv(0.0).is_error_frame and port.usable
        port.apply_state(99)  # unknown code: ignored
        port.count_dropped(3)
        assert a.dropped == 3
        port.tx_lost(tx[0])
        assert port.generation > gen and port.fds()[1] == []
    finally:
        for x in (v, lb, a, b):
            x.shutdown()
