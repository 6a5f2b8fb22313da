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

from retinject.rt.daemon.operator import MAX_LINE, OperatorError, OperatorServer
from retinject.rt.daemon.opclient import send_command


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
        if req["cmd"] == "inject":  # as the daemon answers a command the controller refused
            return {"ok": False, "accepted": False, "refusal": "WRONG_STATE", "state": "IDLE",
                    "error": "inject refused: not accepted in IDLE (accepted in HOLD)"}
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
    r = _ctl("inject", "--socket", daemon.srv.path)  # refused: said so, exit 1 (issue 20 item 7)
    assert r.returncode == 1 and "inject refused: not accepted in IDLE" in r.stderr and "ok" not in r.stdout
    r = _ctl("inject", "--socket", daemon.srv.path, "--json")
    assert r.returncode == 1 and json.loads(r.stdout.strip().splitlines()[-1])["refusal"] == "WRONG_STATE"
    r = _ctl("status", "--socket", str(tmp_path / "nothing.sock"))
    assert r.returncode == 2 and "no retinject daemon is listening" in r.stderr and "Traceback" not in r.stderr


def _hold_idle(path, n):
    held = []
    for _ in range(n):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(path)
        held.append(s)
    return held


def test_idle_clients_cannot_lock_out_estop(daemon):
    """Issue 20 item 2: sixteen (or more) idle connections used to refuse every command, e-stop included, for
    the 60 s idle timeout. Now a new client is always served and the longest-idle connection makes room."""
    from retinject.rt.daemon.operator import IDLE_TIMEOUT_S, MAX_CLIENTS

    p = daemon.srv.path
    held = _hold_idle(p, MAX_CLIENTS + 4)
    try:
        deadline = time.monotonic() + 5
        while daemon.srv.evicted < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert len(daemon.srv._conns) <= MAX_CLIENTS
        t0 = time.monotonic()
        for cmd in ("estop", "stop", "status", "estop"):
            r = send_command(p, cmd, timeout=2.0)
            assert "too many" not in json.dumps(r)
        assert time.monotonic() - t0 < 2.0
        assert daemon.seen[-4:] == ["estop", "stop", "status", "estop"]
        # the evicted ones were told why; the rest go after the (short) idle timeout
        assert b"too many operator connections" in held[0].recv(4096)
        deadline = time.monotonic() + IDLE_TIMEOUT_S + 3
        while daemon.srv._conns and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not daemon.srv._conns
    finally:
        for s in held:
            s.close()
    assert IDLE_TIMEOUT_S <= 10.0


def test_connection_churn_does_not_lock_out_estop(daemon):
    """A client reconnecting idle connections in a loop (the old lock-out: reconnect every 59 s) cannot keep an
    e-stop from being answered."""
    from retinject.rt.daemon.operator import MAX_CLIENTS

    p = daemon.srv.path
    stop = threading.Event()
    churned = [0]

    def churn():
        held = []
        while not stop.is_set():
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(0.5)
            try:
                s.connect(p)
            except OSError:
                s.close()
                continue
            held.append(s)
            churned[0] += 1
            if len(held) > MAX_CLIENTS:
                held.pop(0).close()
        for s in held:
            s.close()

    t = threading.Thread(target=churn, daemon=True)
    t.start()
    try:
        while churned[0] < 3 * MAX_CLIENTS:
            time.sleep(0.01)
        for _ in range(10):
            assert send_command(p, "estop", timeout=2.0)["ok"] is False  # the test handler raises for estop ...
        assert daemon.seen.count("estop") == 10  # ... but every one reached it
    finally:
        stop.set()
        t.join(5)


def test_client_that_never_reads_is_dropped_with_bounded_memory(daemon):
    """Issue 20 item 3: a client sending status requests without reading the replies grew the daemon's memory
    without bound. Its output is bounded; it is dropped once it makes no progress; others are served."""
    from retinject.rt.daemon.operator import MAX_LINE, MAX_OUTPUT, WRITE_TIMEOUT_S

    p = daemon.srv.path
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(p)
    s.setblocking(False)
    line = b'{"cmd": "status"}\n'
    sent = 0
    peak_out = peak_in = 0
    t_end = time.monotonic() + WRITE_TIMEOUT_S + 3
    closed = False
    while time.monotonic() < t_end:
        try:
            sent += s.send(line * 200)
        except BlockingIOError:
            time.sleep(0.01)
        except OSError:
            closed = True
            break
        for c in list(daemon.srv._conns.values()):
            peak_out = max(peak_out, len(c.outbuf))
            peak_in = max(peak_in, len(c.inbuf))
    assert sent > 100_000  # it did flood
    assert peak_out <= MAX_OUTPUT and peak_in <= MAX_LINE + 65536
    deadline = time.monotonic() + 5
    while not closed and daemon.srv.dropped == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert daemon.srv.dropped >= 1
    s.close()
    assert send_command(p, "status")["ok"] is True


def test_nested_json_is_refused_not_fatal(daemon):
    """Issue 20 item 1: 1500 nested brackets (3001 bytes, under MAX_LINE) raised RecursionError out of the server."""
    p = daemon.srv.path
    for payload in (b"[" * 1500 + b"]" * 1500, b'{"a":' * 700 + b"1" + b"}" * 700, b'{"cmd": "status", "x": ' + b"[" * 2000):
        out = _raw(p, payload + b"\n")
        r = json.loads(out.splitlines()[0])
        assert r["ok"] is False and ("nested deeper" in r["error"] or "longer than" in r["error"]), r
    # brackets inside strings do not count; moderate nesting is fine
    r = json.loads(_raw(p, json.dumps({"cmd": "status", "x": "[" * 3000, "y": [[[1]]]}).encode()[:4000] + b"\n").splitlines()[0])
    assert r["ok"] is True or "longer" in r["error"]
    r = json.loads(_raw(p, json.dumps({"cmd": "status", "x": "[" * 2000, "y": [[[1]]]}).encode() + b"\n").splitlines()[0])
    assert r["ok"] is True and r["state"] == "IDLE"
    assert send_command(p, "status")["ok"] is True


def test_handler_errors_of_every_kind_are_answered():
    """Whatever the handler raises (RecursionError, KeyError ...) is an error reply, never out of poll."""
    import tempfile

    d = tempfile.mkdtemp(prefix="rjop")
    path = os.path.join(d, "op.sock")

    def bad(req):
        raise {"start": RecursionError, "stop": KeyError, "pause": ZeroDivisionError}.get(req["cmd"], ValueError)("x")

    with OperatorServer(path, bad) as srv:
        stop = threading.Event()
        t = threading.Thread(target=lambda: [srv.poll(0.02) for _ in iter(stop.is_set, True)], daemon=True)
        t.start()
        try:
            for c in ("start", "stop", "pause", "status"):
                r = send_command(path, c)
                assert r["ok"] is False and "command failed" in r["error"]
        finally:
            stop.set()
            t.join(2)
    os.rmdir(d)


MODEL = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "models", "onnx", "segmenter.onnx")


@pytest.mark.skipif(not os.path.exists(MODEL), reason="shipped segmenter model missing")
@pytest.mark.usefixtures("warm_numba_cache")
def test_socket_attacks_against_a_running_insertion(tmp_path):
    """Issue 20 items 1, 2, 3, 7 against the whole daemon mid-insertion: nested JSON (it used to exit rc 1),
    48 idle connections (they locked out every command), a client that never reads (RSS grew ~10 MB/s),
    connection churn, and commands in the wrong state (they answered ok). The insertion completes (DONE)
    with every control cycle in the telemetry."""
    import numpy as np

    from retinject.config import load_config
    from retinject.experiments import faults as fx
    from retinject.rt.daemon.daemon import Daemon
    from retinject.rt.daemon.telemetry import read_run

    sock = str(tmp_path / "op.sock")
    cfg = load_config().with_overrides({
        "control.auto_start": True, "control.auto_retract": False, "daemon.max_duration_s": 150.0,
        "can.channel": f"op{os.getpid()}_{tmp_path.name[-6:]}", "daemon.socket": sock,
        "sim.frame_period_ms": float(os.environ.get("RETINJECT_FAULTS_FRAME_MS", "300"))})
    d = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True)
    notes: dict = {}

    def attack():
        try:
            if not fx._wait_state(sock, "APPROACH", 150.0):
                notes["error"] = "APPROACH never reached"
                return
            notes["nested"] = fx.attack_nested_json(sock)
            notes["flood"] = fx.attack_idle_flood(sock, final="start")  # a wrong-state command under the flood
            notes["slow"] = fx.attack_slow_reader(sock, rss_pid=os.getpid())
            notes["churn"] = fx.attack_churn(sock, seconds=1.5, final="resume")  # wrong state: nothing is paused
            notes["state_at_end"] = fx._timed(sock, "status").get("state")
            notes["finish"] = fx._finish_insertion(sock)
        except Exception as e:  # reported by the assertions below
            notes["error"] = f"{type(e).__name__}: {e}"

    t = threading.Thread(target=attack, daemon=True)
    t.start()
    s = d.run()
    t.join(30)
    assert "error" not in notes, notes
    assert s["stop_reason"] == "done", (s["stop_reason"], s["states"], notes)
    # the attacks happened while the needle was moving in the eye
    assert notes["state_at_end"] in ("APPROACH", "INSERT", "HOLD", "INJECT"), notes
    for r in notes["nested"]["replies"]:
        assert '"ok": false' in r and ("nested deeper" in r or "longer than" in r), r
    fl = notes["flood"]
    assert fl["held"] >= 40 and all(p["ok"] and p["_ms"] < 1000 for p in fl["probes"]), fl
    assert fl["final"]["ok"] is False and fl["final"]["refusal"] == "WRONG_STATE", fl["final"]
    sl = notes["slow"]
    assert sl["sent_bytes"] > 20_000 and sl["dropped_after_s"] is not None, sl  # > 1000 requests, none read
    assert sl["dropped_after_s"] <= fx.SLOW_READER_DROP_S and sl["rss_growth_mb"] < 20.0, sl
    ch = notes["churn"]
    assert ch["connections"] > 48 and all(p["ok"] for p in ch["probes"]), ch
    assert ch["final"]["ok"] is False and "not accepted in" in ch["final"]["error"], ch["final"]
    assert notes["finish"]["ok"] and notes["finish"]["state"] == "RETRACT", notes["finish"]
    run = read_run(s["telemetry"])
    assert not run["_meta"]["truncated"]
    cyc = run["/control/cycle"]
    assert np.all(np.diff(cyc["cycle"]) == 1), "control cycles missing from the telemetry"
    assert s["states"][0] == "INIT (NONE)" and s["states"][-1] == "DONE (RETRACT_DONE)", s["states"]
