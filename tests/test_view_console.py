"""The browser console's server against a stand-in daemon (a real ``OperatorServer`` on a Unix socket): the
page, Host and Origin checks, the token, bad messages, commands through the operator socket, slow clients."""
from __future__ import annotations

import asyncio
import json
import threading
import time
import urllib.error
import urllib.request

import pytest

pytest.importorskip("websockets")

from retinject.rt.daemon.operator import OperatorServer  # noqa: E402
from retinject.view.console import QUEUE, ConsoleServer  # noqa: E402

TOKEN = "console-test-token-123"


class _Daemon:
    """An operator socket that records every request and accepts it."""

    def __init__(self, path):
        self.requests = []
        self.srv = OperatorServer(path, self.handle)
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def handle(self, req):
        self.requests.append(req)
        if req["cmd"] == "status":
            return {"state": "IDLE"}
        return {"accepted": True, "from_state": "IDLE", "state": "ESTOP" if req["cmd"] == "estop" else "APPROACH"}

    def _run(self):
        while not self.stop.is_set():
            self.srv.poll(0.02)

    def close(self):
        self.stop.set()
        self.t.join(5)
        self.srv.close()


@pytest.fixture
def console(tmp_path, request):
    """A console server on its own loop thread; ``indirect`` parameter ``"raising"``: its event callback raises."""
    sock = str(tmp_path / "op.sock")
    d = _Daemon(sock)
    loop = asyncio.new_event_loop()
    events = []

    def on_event(k, t):
        events.append((k, t))
        if getattr(request, "param", None) == "raising":
            raise RuntimeError("the event sink is gone")

    srv = ConsoleServer("127.0.0.1", 0, TOKEN, sock, 4, ["http://trusted.example"],
                        hello=lambda op: {"op": "hello", "operator": op, "history": []}, on_shown=lambda s: None,
                        on_event=on_event)
    ready = threading.Event()

    def run():
        asyncio.set_event_loop(loop)
        loop.run_until_complete(srv.start())
        ready.set()
        loop.run_forever()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert ready.wait(10)
    async def shutdown():  # the server, then every task left on the loop (no coroutine outlives the loop)
        await srv.close()
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    try:
        yield srv, d, loop, events
    finally:
        asyncio.run_coroutine_threadsafe(shutdown(), loop).result(20)
        loop.call_soon_threadsafe(loop.stop)
        th.join(5)
        loop.close()
        d.close()


def _ws(srv, **kw):
    from websockets.sync.client import connect

    return connect(f"ws://127.0.0.1:{srv.port}/ws", open_timeout=5, max_size=2**23, **kw)


def _until(ws, op, timeout=5.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        m = ws.recv(timeout=max(0.01, t_end - time.monotonic()))
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == op:
                return j
    raise AssertionError(f"no {op}")


def test_page_is_served_from_the_package_with_the_estop_notice(console):
    srv, *_ = console
    r = urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/", timeout=5)
    html = r.read().decode()
    assert r.headers["Content-Type"].startswith("text/html") and "frame-ancestors 'none'" in r.headers["Content-Security-Policy"]
    flat = " ".join(html.split()).lower()
    assert 'id="estop"' in html and "not the robot's hardware emergency stop" in flat and "software stop" in flat
    assert "http://" not in html.split("<script>")[1].replace("http://host:port", "")  # nothing fetched from elsewhere
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/etc/passwd", timeout=5)
    assert e.value.code == 404
    req = urllib.request.Request(f"http://127.0.0.1:{srv.port}/", headers={"Host": "evil.example:80"})
    with pytest.raises(urllib.error.HTTPError) as e:  # DNS rebinding: another name for this address
        urllib.request.urlopen(req, timeout=5)
    assert e.value.code == 421


def test_origin_is_checked(console):
    srv, *_ = console
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as e:
        _ws(srv, origin="http://evil.example")
    assert e.value.response.status_code == 403
    for ok in (f"http://127.0.0.1:{srv.port}", f"http://localhost:{srv.port}", "http://trusted.example", None):
        with _ws(srv, **({"origin": ok} if ok else {})) as ws:
            assert _until(ws, "hello")["operator"] is False


def test_commands_need_the_token_and_go_through_the_operator_socket(console):
    srv, d, _, events = console
    with _ws(srv) as ws:
        _until(ws, "hello")
        ws.send(json.dumps({"op": "command", "id": 1, "cmd": "start", "p": 0.5}))
        e = _until(ws, "error")
        assert "read-only" in e["error"] and e["id"] == 1
        ws.send(json.dumps({"op": "auth", "token": "wrong-token-000"}))
        assert _until(ws, "auth")["operator"] is False
        time.sleep(0.2)
        assert d.requests == []  # nothing reached the daemon
        ws.send(json.dumps({"op": "auth", "token": TOKEN}))
        assert _until(ws, "auth")["operator"] is True
        ws.send(json.dumps({"op": "command", "id": 2, "cmd": "start", "p": 0.4}))
        r = _until(ws, "reply")
        assert r["id"] == 2 and r["ok"] and r["accepted"] and r["state"] == "APPROACH", r
        ws.send(json.dumps({"op": "command", "id": 3, "cmd": "estop"}))
        r = _until(ws, "reply")
        assert r["id"] == 3 and r["state"] == "ESTOP"
    assert [q["cmd"] for q in d.requests] == ["start", "estop"] and d.requests[0]["p"] == 0.4
    assert any("wrong operator token" in t for _, t in events) and any("console command estop" in t for _, t in events)


@pytest.mark.parametrize("console", ["raising"], indirect=True)
def test_an_event_sink_that_raises_keeps_no_command_from_the_daemon(console):
    srv, d, _, events = console
    with _ws(srv) as ws:
        _until(ws, "hello")
        ws.send(json.dumps({"op": "auth", "token": TOKEN}))
        assert _until(ws, "auth")["operator"] is True
        ws.send(json.dumps({"op": "command", "id": 7, "cmd": "estop"}))
        r = _until(ws, "reply")
        assert r["id"] == 7 and r["ok"] and r["state"] == "ESTOP", r
    assert [q["cmd"] for q in d.requests] == ["estop"] and any("console command estop" in t for _, t in events)


def test_broadcasts_from_another_thread_reach_every_client_in_order(console):
    """The view's publisher thread broadcasts; the clients' queues are touched on the loop's thread only."""
    srv, *_ = console
    with _ws(srv) as a, _ws(srv) as b:
        _until(a, "hello")
        _until(b, "hello")
        t_end = time.monotonic() + 5
        while len(srv.clients) < 2 and time.monotonic() < t_end:
            time.sleep(0.01)

        def publish():
            for i in range(50):
                srv.broadcast({"op": "estimate", "i": i})
            srv.broadcast_frame({"op": "frame", "seq": 1}, b"\xff\xd8jpeg")

        th = threading.Thread(target=publish)
        th.start()
        th.join(10)
        for ws in (a, b):
            got, frame = [], None
            while len(got) < 50 or frame is None:
                m = ws.recv(timeout=5)
                if isinstance(m, str):
                    got.append(json.loads(m)["i"])
                else:
                    frame = m
            assert got == list(range(50))
            n = int.from_bytes(frame[:4], "big")
            assert json.loads(frame[4:4 + n]) == {"op": "frame", "seq": 1} and frame[4 + n:] == b"\xff\xd8jpeg"


def test_bad_messages_are_answered_and_logged_never_fatal(console):
    srv, d, _, events = console
    with _ws(srv) as ws:
        _until(ws, "hello")
        for bad in ("not json", "[1]", json.dumps({"op": "command", "id": 1, "cmd": "format-disk"}), "{" * 300,
                    json.dumps({"op": "command", "id": 1, "cmd": "start", "p": 3})):
            ws.send(bad)
            assert _until(ws, "error")["error"]
        ws.send(b"\x00\x01binary")
        assert "binary" in _until(ws, "error")["error"]
        ws.send(json.dumps({"op": "ping", "id": 9}))
        assert _until(ws, "pong")["id"] == 9  # still served
    assert srv.bad_messages >= 6 and d.requests == []
    with _ws(srv) as ws:  # too many wrong tokens: the connection is closed
        _until(ws, "hello")
        from websockets.exceptions import ConnectionClosed

        with pytest.raises(ConnectionClosed):
            for _ in range(20):
                ws.send(json.dumps({"op": "auth", "token": "nope-nope-nope"}))
                ws.recv(timeout=2)


def test_slow_client_holds_bounded_memory_and_client_limit(console):
    import contextlib

    from websockets.exceptions import InvalidStatus

    srv, d, loop, _ = console
    with contextlib.ExitStack() as st:
        st.enter_context(_ws(srv))  # never reads
        time.sleep(0.3)
        big = b"\xff" * 200_000

        def flood():
            for i in range(400):
                srv.broadcast({"op": "estimate", "i": i, "pad": "x" * 500})
                srv.broadcast({"op": "status", "i": i}, "status")
                srv.broadcast_frame({"op": "frame", "seq": i}, big)

        loop.call_soon_threadsafe(flood)
        time.sleep(1.0)
        cl = list(srv.clients)
        assert cl, "client dropped too early"
        for c in cl:  # at most the newest frame and status, and QUEUE ordered messages
            assert len(c.queue) <= QUEUE and len(c.latest) <= 2
        for _ in range(3):  # max_clients = 4
            st.enter_context(_ws(srv))
        with pytest.raises(InvalidStatus) as e:
            _ws(srv)
        assert e.value.response.status_code == 503
