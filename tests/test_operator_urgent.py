"""The operator socket's urgent lane (issue 20, socket_churn): ``stop``/``estop`` reach the daemon through
``<socket>.urgent`` while the normal socket is churned and held by idle clients; SIGUSR1 is an e-stop."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from retinject.rt.daemon import operator as op
from retinject.rt.daemon.opclient import connect, send_command
from retinject.rt.daemon.operator import (MAX_CLIENTS, URGENT_IDLE_TIMEOUT_S, URGENT_MAX_CLIENTS, OperatorError,
                                OperatorServer, urgent_path)

#: the fault suite's bound for an e-stop under churn (socket_churn); this test's own client, server and the
#: churning process share the two loaded cores, so it is held here with the same figure, not a tighter one
BOUND_MS = 500.0


class TwoLanes:
    """Both sockets served as the daemon's parent loop serves them: urgent first, then the normal one, then a
    20 ms wait on the urgent lane (instead of a sleep); handler as the daemon's (records the command)."""

    def __init__(self, path):
        self.seen: list[tuple[str, str]] = []
        self.srv = OperatorServer(path, lambda r: self.handle("normal", r))
        self.urgent = OperatorServer(urgent_path(path), lambda r: self.handle("urgent", r), urgent=True)
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._loop, daemon=True)
        self.t.start()

    def handle(self, lane, req):
        self.seen.append((lane, req["cmd"]))
        if req["cmd"] == "status":
            return {"state": "INSERT"}
        return {"accepted": True, "state": "ESTOP" if req["cmd"] == "estop" else "STOPPING"}

    def _loop(self):
        while not self._stop.is_set():
            self.urgent.poll(0.0)
            self.srv.poll(0.0)
            time.sleep(0.004)  # the parent's other work (telemetry drain ...)
            self.urgent.wait(0.02)

    def close(self):
        self._stop.set()
        self.t.join(5)
        self.srv.close()
        self.urgent.close()


@pytest.fixture
def lanes(tmp_path):
    d = TwoLanes(str(tmp_path / "op.sock"))
    try:
        yield d
    finally:
        d.close()


_CHURN = """
import socket, sys, time
path, keep = sys.argv[1], int(sys.argv[2])
held, n = [], 0
print("started", flush=True)
while True:
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.setblocking(False)
    try:
        c.connect(path)
    except OSError:
        c.close()
        continue
    held.append(c)
    n += 1
    if n % 64 == 0:
        print(n, flush=True)
    if len(held) > keep:
        held.pop(0).close()
"""


def _hold_idle(path, n):
    held = []
    for _ in range(n):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(2.0)
        try:
            s.connect(path)
            held.append(s)
        except OSError:
            s.close()
    return held


def test_estop_under_churn_and_idle_clients_takes_the_urgent_lane(lanes):
    """A process churning connections on the normal socket as fast as it can (its backlog full most of the
    time: a client there waits for a free slot, 2.5 s seen in the fault suite) and 20 idle clients: every
    e-stop and stop is answered through the urgent lane within the bound."""
    path = lanes.srv.path
    held = _hold_idle(path, MAX_CLIENTS + 4)
    churn = subprocess.Popen([sys.executable, "-c", _CHURN, path, "20"], stdout=subprocess.PIPE, text=True)
    try:
        assert churn.stdout.readline().strip() == "started"
        churned = int(churn.stdout.readline())  # the churn is on
        times = []
        for cmd in ("estop", "stop") * 6:
            t0 = time.monotonic()
            r = send_command(path, cmd, timeout=5.0)
            times.append((time.monotonic() - t0) * 1e3)
            assert r["ok"] is True and r["accepted"] is True, r
        churned = max(churned, int(churn.stdout.readline()))
    finally:
        churn.kill()
        churn.wait(5)
        churn.stdout.close()
        for s in held:
            s.close()
    assert churned >= 64
    urgent = [c for lane, c in lanes.seen if lane == "urgent"]
    assert urgent == ["estop", "stop"] * 6, lanes.seen  # all of them through the urgent lane
    assert max(times) < BOUND_MS, sorted(times)


def test_urgent_lane_takes_only_stop_and_estop(lanes):
    path = urgent_path(lanes.srv.path)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(2.0)
    s.connect(path)
    s.sendall(b'{"cmd": "start"}\n{"cmd": "estop"}\n')
    buf = b""
    while True:
        b = s.recv(4096)
        if not b:
            break
        buf += b
    s.close()
    lines = buf.decode().splitlines()
    assert len(lines) == 1, lines  # refused and closed: the estop behind it on that connection is not read
    r = json.loads(lines[0])
    assert r["ok"] is False and "only stop and estop" in r["error"], r
    assert ("urgent", "start") not in lanes.seen
    # status and the other commands still work through the normal socket (send_command takes it for them)
    assert send_command(lanes.srv.path, "status")["state"] == "INSERT"
    assert lanes.seen[-1] == ("normal", "status")


def test_urgent_lane_has_its_own_small_budget(lanes):
    """Idle connections on the urgent lane: at most URGENT_MAX_CLIENTS held (the longest idle evicted), each
    closed after URGENT_IDLE_TIMEOUT_S; an e-stop still goes through."""
    path = urgent_path(lanes.srv.path)
    held = _hold_idle(path, 3 * URGENT_MAX_CLIENTS)
    try:
        deadline = time.monotonic() + 3.0
        while lanes.urgent.evicted < 2 * URGENT_MAX_CLIENTS and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(lanes.urgent._conns) <= URGENT_MAX_CLIENTS
        r = send_command(lanes.srv.path, "estop", timeout=2.0)
        assert r["ok"] and lanes.seen[-1] == ("urgent", "estop")
        deadline = time.monotonic() + URGENT_IDLE_TIMEOUT_S + 3.0
        while lanes.urgent._conns and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not lanes.urgent._conns
    finally:
        for s in held:
            s.close()


def test_client_falls_back_to_the_normal_socket(tmp_path):
    """A daemon without the urgent lane (an older one, or the lane's socket removed): stop goes to the normal
    socket; with neither socket: one clear error; a lane full on both sides: alternated until the timeout."""
    path = str(tmp_path / "op.sock")
    seen = []
    srv = OperatorServer(path, lambda r: seen.append(r["cmd"]) or {"accepted": True})
    stop = threading.Event()
    t = threading.Thread(target=lambda: [srv.poll(0.01) for _ in iter(stop.is_set, True)], daemon=True)
    t.start()
    try:
        s, lane = connect(path, "estop", timeout=1.0)
        s.close()
        assert lane == "normal"
        assert send_command(path, "stop", timeout=2.0)["ok"] and seen[-1] == "stop"
    finally:
        stop.set()
        t.join(5)
        srv.close()
    with pytest.raises(OperatorError, match="no retinject daemon is listening"):
        send_command(path, "estop", timeout=1.0)
    with pytest.raises(OperatorError, match="no retinject daemon is listening"):
        send_command(path, "status", timeout=1.0)
    # both backlogs full and nobody accepting: tries both lanes in turn, gives up at the timeout
    ls = []
    for p, backlog in ((path, 1), (urgent_path(path), 1)):
        x = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        x.bind(p)
        x.listen(backlog)
        ls.append(x)
    fill = []
    try:
        for p in (path, urgent_path(path)):
            while True:
                c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                c.setblocking(False)
                try:
                    c.connect(p)
                    fill.append(c)
                except BlockingIOError:
                    c.close()
                    break
        t0 = time.monotonic()
        with pytest.raises(OperatorError, match="did not accept the connection within"):
            connect(path, "estop", timeout=0.3)
        assert 0.25 < time.monotonic() - t0 < 2.0
        ls[1].accept()[0].close()  # one slot frees on the urgent lane: taken
        s, lane = connect(path, "estop", timeout=1.0)
        s.close()
        assert lane == "urgent"
    finally:
        for c in fill + ls:
            c.close()


def test_socket_path_leaves_room_for_the_urgent_lane(tmp_path):
    long = str(tmp_path / ("s" * 200))[:op.MAX_PATH - len(op.URGENT_SUFFIX) + 1]
    srv = None
    with pytest.raises(OperatorError, match="too long"):
        srv = OperatorServer(urgent_path(long), lambda r: {}, urgent=True)
    assert srv is None


MODEL = os.path.join(os.path.dirname(__file__), "..", "models", "onnx", "segmenter.onnx")


@pytest.mark.skipif(not os.path.exists(MODEL), reason="shipped segmenter model missing")
@pytest.mark.usefixtures("warm_numba_cache")
def test_urgent_stop_and_sigusr1_estop_against_a_running_insertion(tmp_path):
    """The whole daemon mid-insertion, its normal socket churned and held by 20 idle clients: ``stop`` is
    served through the urgent lane (STOPPING at once), then SIGUSR1 (no socket at all) e-stops it."""
    from retinject.config import load_config
    from retinject.experiments import faults as fx
    from retinject.rt.daemon.daemon import Daemon

    sock = str(tmp_path / "op.sock")
    cfg = load_config().with_overrides({
        "control.auto_start": True, "control.auto_retract": False, "daemon.max_duration_s": 150.0,
        "daemon.keep_running": True,
        "can.channel": f"urg{os.getpid()}_{tmp_path.name[-6:]}", "daemon.socket": sock,
        "sim.frame_period_ms": float(os.environ.get("RETINJECT_FAULTS_FRAME_MS", "300"))})
    d = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True)
    notes: dict = {}

    def wait_state(states, timeout):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            r = fx._timed(sock, "status", timeout=2.0)
            if r.get("state") in states:
                return r["state"]
            time.sleep(0.05)
        return None

    def attack():
        churn = held = None
        try:
            if not fx._wait_state(sock, "APPROACH", 150.0):
                notes["error"] = "APPROACH never reached"
                return
            held = _hold_idle(sock, MAX_CLIENTS + 4)
            churn = subprocess.Popen([sys.executable, "-c", _CHURN, sock, "20"], stdout=subprocess.PIPE, text=True)
            churn.stdout.readline()
            notes["churned_before"] = int(churn.stdout.readline())
            t0 = time.monotonic()
            notes["stop"] = send_command(sock, "stop", timeout=5.0)
            notes["stop_ms"] = (time.monotonic() - t0) * 1e3
            notes["stopped"] = wait_state(("STOPPED",), 10.0)
            t0 = time.monotonic()
            os.kill(os.getpid(), signal.SIGUSR1)
            notes["estopped"] = wait_state(("ESTOP",), 5.0)
            notes["estop_ms"] = (time.monotonic() - t0) * 1e3
        except Exception as e:  # reported by the assertions below
            notes["error"] = f"{type(e).__name__}: {e}"
        finally:
            if churn is not None:
                churn.kill()
                churn.wait(5)
                churn.stdout.close()
            for s in held or ():
                s.close()
            os.kill(os.getpid(), signal.SIGTERM)  # end the serving daemon

    t = threading.Thread(target=attack, daemon=True)
    t.start()
    s = d.run()
    t.join(30)
    print(f"urgent stop answered after {notes.get('stop_ms', float('nan')):.1f} ms, SIGUSR1 -> ESTOP seen after "
          f"{notes.get('estop_ms', float('nan')):.1f} ms (status polled on the churned socket), "
          f"{notes.get('churned_before')} connections churned before")
    assert "error" not in notes, notes
    assert notes["stop"]["ok"] and notes["stop"]["accepted"], notes["stop"]
    assert notes["stop"]["reason"] == "OPERATOR_STOP", notes["stop"]  # the controller's verdict, applied
    assert notes["stop_ms"] < BOUND_MS, notes  # connect + the controller's acknowledgement
    assert d._urgent.requests >= 1  # through the urgent lane
    assert notes["stopped"] == "STOPPED" and notes["estopped"] == "ESTOP", notes
    assert any(e["text"].startswith("SIGUSR1: e-stop") for e in d.events), [e["text"] for e in d.events]
    assert "ESTOP (OPERATOR_ESTOP)" in s["states"], s["states"]
    assert not os.path.exists(urgent_path(sock)) and not os.path.exists(sock)  # both removed at the end
