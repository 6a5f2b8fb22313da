"""Operator socket: commands, garbage, huge lines, handler errors, second daemon, stale socket, ctl CLI."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from rt.daemon.operator import MAX_LINE, OperatorError, OperatorServer, send_command


class Daemonish:
    """An OperatorServer polled from a thread, with a handler that records commands."""

    def __init__(self, path):
        self.seen = []
        self.srv = OperatorServer(path, self.handle)
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._loop, daemon=True)
        self.t.start()

    def handle(self, req):
        self.seen.append(req["cmd"])
        if req["cmd"] == "estop":
            raise RuntimeError("drives unreachable")
        if req["cmd"] == "status":
            return {"state": "IDLE", "cycles": 42}
        return {"accepted": True}

    def _loop(self):
        while not self._stop.is_set():
            self.srv.poll(0.02)

    def close(self):
        self._stop.set()
        self.t.join(2)
        self.srv.close()


@pytest.fixture
def daemon(tmp_path):
    d = Daemonish(str(tmp_path / "op.sock"))
    yield d
    d.close()


def _raw(path, payload: bytes, timeout=2.0) -> bytes:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    s.connect(path)
    s.sendall(payload)
    out = b""
    try:
        while True:
            b = s.recv(65536)
            if not b:
                break
            out += b
            if out.count(b"\n") >= payload.count(b"\n") and payload.count(b"\n"):
                break
    except socket.timeout:
        pass
    s.close()
    return out


def test_commands_and_status(daemon):
    p = daemon.srv.path
    r = send_command(p, "status")
    assert r == {"ok": True, "cmd": "status", "state": "IDLE", "cycles": 42}
    for c in ("start", "pause", "resume", "stop", "retract"):
        assert send_command(p, c)["accepted"] is True
    assert daemon.seen == ["status", "start", "pause", "resume", "stop", "retract"]
    r = send_command(p, "estop")  # the handler raised: answered, daemon still alive
    assert r["ok"] is False and "drives unreachable" in r["error"]
    assert send_command(p, "status")["ok"] is True


def test_garbage_and_huge_messages_close_only_that_connection(daemon):
    p = daemon.srv.path
    out = _raw(p, b"\xff\xfe not json\n")
    assert json.loads(out)["ok"] is False and b"not UTF-8 JSON" in out
    out = _raw(p, b"[1, 2, 3]\n")
    assert b"JSON object" in out
    out = _raw(p, b'{"cmd": "launch"}\n{"cmd": "status"}\n')  # unknown command: error, connection stays
    lines = [json.loads(x) for x in out.splitlines()]
    assert lines[0]["ok"] is False and "unknown command" in lines[0]["error"] and lines[1]["state"] == "IDLE"
    out = _raw(p, b"x" * (MAX_LINE * 4), timeout=1.0)  # no newline, too long
    assert b"longer than" in out
    assert send_command(p, "status")["ok"] is True  # the daemon survived all of that
    assert daemon.srv.errors >= 4


def test_second_daemon_refused_and_stale_socket_removed(tmp_path):
    path = str(tmp_path / "op.sock")
    d = Daemonish(path)
    try:
        with pytest.raises(OperatorError, match="already listening"):
            OperatorServer(path, lambda r: {})
    finally:
        d.close()
    assert not os.path.exists(path)
    # a crashed daemon leaves its socket file behind: bound, never listening
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    s.close()
    assert os.path.exists(path)
    with OperatorServer(path, lambda r: {"x": 1}) as srv:
        threading.Thread(target=lambda: [srv.poll(0.05) for _ in range(40)], daemon=True).start()
        assert send_command(path, "status")["x"] == 1
    # a regular file is never removed
    with open(path, "w") as f:
        f.write("precious")
    with pytest.raises(OperatorError, match="not a socket"):
        OperatorServer(path, lambda r: {})
    assert open(path).read() == "precious"


def test_client_errors(tmp_path):
    with pytest.raises(OperatorError, match="no retinject daemon is listening"):
        send_command(str(tmp_path / "none.sock"), "status")
    with pytest.raises(OperatorError, match="unknown command"):
        send_command(str(tmp_path / "none.sock"), "fly")
    # a server that never answers
    path = str(tmp_path / "mute.sock")
    srv = OperatorServer(path, lambda r: {})  # never polled
    t0 = time.monotonic()
    with pytest.raises(OperatorError, match="did not answer"):
        send_command(path, "status", timeout=0.3)
    assert time.monotonic() - t0 < 2
    srv.close()


def _ctl(*args):
    return subprocess.run([sys.executable, "-m", "retinject.cli", "ctl", *args], capture_output=True, text=True, timeout=60)


def test_ctl_cli(daemon, tmp_path):
    r = _ctl("status", "--socket", daemon.srv.path, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["state"] == "IDLE"
    r = _ctl("start", "--socket", daemon.srv.path)
    assert r.returncode == 0 and "start: ok" in r.stdout
    r = _ctl("estop", "--socket", daemon.srv.path)
    assert r.returncode == 1 and "drives unreachable" in r.stderr
    r = _ctl("status", "--socket", str(tmp_path / "nothing.sock"))
    assert r.returncode == 2 and "no retinject daemon is listening" in r.stderr and "Traceback" not in r.stderr


def test_too_many_connections_are_refused_not_fatal(daemon):
    from rt.daemon.operator import MAX_CLIENTS

    p = daemon.srv.path
    held = []
    for _ in range(MAX_CLIENTS):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(p)
        held.append(s)
    deadline = time.monotonic() + 5
    while len(daemon.srv._conns) < MAX_CLIENTS and time.monotonic() < deadline:
        time.sleep(0.02)
    extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    extra.settimeout(3)
    extra.connect(p)
    assert b"too many operator connections" in extra.recv(4096)
    extra.close()
    for s in held:
        s.close()
    deadline = time.monotonic() + 5
    while daemon.srv._conns and time.monotonic() < deadline:
        time.sleep(0.02)
    assert send_command(p, "status")["ok"] is True
