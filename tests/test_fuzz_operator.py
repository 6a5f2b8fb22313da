"""Fuzzing the operator socket (``rt.daemon.operator.OperatorServer``): random bytes, random JSON, valid and
invalid commands with random arguments, huge lines, partial lines, several clients at once, clients that
vanish mid-line. The server is polled in this thread (as in the daemon), clients are non-blocking.

Properties, per example: ``poll`` never raises and returns promptly; the handler only ever sees a dict whose
``cmd`` is one of ``COMMANDS``; every reply is one JSON object with ``ok``; a connection's input buffer never
grows beyond one line limit plus one read (bounded memory); after the clients leave, no connection is kept;
and a fresh client still gets a correct ``status`` answer (nothing a client sends can stop the daemon)."""
from __future__ import annotations

import json
import os
import socket
import tempfile
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rt.daemon.operator import COMMANDS, MAX_LINE, OperatorServer

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
READ_CHUNK = 65536


class Harness:
    def __init__(self):
        self.dir = tempfile.mkdtemp(prefix="rjop")
        self.path = os.path.join(self.dir, "op.sock")
        self.seen: list[dict] = []
        self.srv = OperatorServer(self.path, self.handle)
        self.max_inbuf = 0

    def handle(self, req):
        assert isinstance(req, dict) and req.get("cmd") in COMMANDS, req
        self.seen.append(req)
        if req.get("boom"):
            raise RuntimeError("handler failure")
        if req["cmd"] == "status":
            return {"state": "IDLE"}
        return {"accepted": True, "echo": req.get("x")}

    def poll(self, rounds=3):
        for _ in range(rounds):
            t0 = time.monotonic()
            self.srv.poll(0.0)
            assert time.monotonic() - t0 < 1.0, "poll blocked"
            for c in self.srv._conns.values():
                self.max_inbuf = max(self.max_inbuf, len(c.inbuf))

    def close(self):
        self.srv.close()
        try:
            os.rmdir(self.dir)
        except OSError:
            pass


def _client(path, h: "Harness | None" = None):
    """Non-blocking client; while the listen backlog is full, poll the server and retry (as a flood would)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.setblocking(False)
    for _ in range(200):
        try:
            s.connect(path)
            return s
        except (BlockingIOError, InterruptedError):
            if h is not None:
                h.poll()
            time.sleep(0.005)
    raise AssertionError("cannot connect: the server does not accept")


def _pump(h: Harness, socks, payloads, budget_s=3.0):
    """Send each client's payload in pieces while polling; collect everything sent back."""
    replies = [bytearray() for _ in socks]
    pending = [bytearray(p) for p in payloads]
    closed = [False] * len(socks)
    t_end = time.monotonic() + budget_s
    while time.monotonic() < t_end:
        busy = False
        for i, s in enumerate(socks):
            if pending[i] and not closed[i]:
                try:
                    k = s.send(pending[i][:8192])
                    del pending[i][:k]
                    busy = True
                except BlockingIOError:
                    busy = True
                except OSError:  # server closed us (too long, not JSON): fine
                    closed[i] = True
                    pending[i].clear()
        h.poll()
        for i, s in enumerate(socks):
            if closed[i]:
                continue
            try:
                b = s.recv(READ_CHUNK)
                if b:
                    replies[i] += b
                    busy = True
                else:
                    closed[i] = True
            except BlockingIOError:
                pass
            except OSError:
                closed[i] = True
        if not busy and not any(pending):
            break
    return replies


json_value = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=10),
                          lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
                          max_leaves=6)
request = st.one_of(
    st.builds(lambda c, x, boom: json.dumps({"cmd": c, "x": x, **({"boom": 1} if boom else {})}).encode(),
              st.sampled_from(COMMANDS), json_value, st.booleans()),
    st.builds(lambda c: json.dumps({"cmd": c}).encode(), st.text(max_size=12)),  # unknown commands
    json_value.map(lambda v: json.dumps(v).encode()),  # not objects, objects without cmd
    st.binary(max_size=300),  # garbage (may contain newlines: several lines)
    st.integers(min_value=MAX_LINE - 10, max_value=3 * MAX_LINE).map(lambda n: b"x" * n),  # huge line
)
client_payload = st.lists(st.tuples(request, st.booleans()), max_size=6).map(
    lambda rs: b"".join(r + (b"\n" if nl else b"") for r, nl in rs))


@SETTINGS
@given(payloads=st.lists(client_payload, min_size=1, max_size=4), vanish=st.booleans())
def test_operator_socket_fuzz(payloads, vanish):
    h = Harness()
    try:
        socks = [_client(h.path, h) for _ in payloads]
        if vanish:  # every client disappears right after sending, possibly mid-line
            for s, p in zip(socks, payloads):
                try:
                    s.send(p[:4096])
                except OSError:
                    pass
                s.close()
            h.poll(10)
            replies = []
        else:
            replies = _pump(h, socks, payloads)
            for s in socks:
                s.close()
        for r in replies:
            for line in bytes(r).splitlines():
                obj = json.loads(line)
                assert isinstance(obj, dict) and "ok" in obj, obj
                if not obj["ok"]:
                    assert isinstance(obj.get("error"), str) and obj["error"]
        # bounded memory: never more than a line limit plus one read buffered per connection
        assert h.max_inbuf <= MAX_LINE + READ_CHUNK
        h.poll(10)
        assert not h.srv._conns, "connections kept after the clients left"
        # still alive and answering
        c = _client(h.path, h)
        rep = _pump(h, [c], [b'{"cmd": "status"}\n'])[0]
        c.close()
        obj = json.loads(bytes(rep).splitlines()[0])
        assert obj == {"ok": True, "cmd": "status", "state": "IDLE"}
    finally:
        h.close()


def test_many_clients_beyond_the_limit_are_refused_not_fatal():
    from rt.daemon.operator import MAX_CLIENTS

    h = Harness()
    try:
        socks = [_client(h.path, h) for _ in range(MAX_CLIENTS + 8)]
        h.poll(40)
        assert len(h.srv._conns) <= MAX_CLIENTS
        for s in socks:
            s.close()
        h.poll(20)
        c = _client(h.path, h)
        rep = _pump(h, [c], [b'{"cmd": "status"}\n'])[0]
        c.close()
        assert json.loads(bytes(rep).splitlines()[0])["ok"]
    finally:
        h.close()
