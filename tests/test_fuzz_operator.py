"""Fuzzing the operator socket (``retinject.rt.daemon.operator.OperatorServer``): random bytes, random JSON, valid and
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

from retinject.rt.daemon.operator import COMMANDS, MAX_LINE, OperatorServer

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


def test_many_clients_beyond_the_limit_are_evicted_not_fatal():
    from retinject.rt.daemon.operator import MAX_CLIENTS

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


# ------------------------------------------------------------------------------------------------ framing, nesting
from retinject.rt.daemon.operator import MAX_DEPTH, MAX_OUTPUT, Pending, nesting_depth  # noqa: E402


def _depth(v) -> int:
    """Reference nesting depth of a Python JSON value (an array/object is one level)."""
    if isinstance(v, list):
        return 1 + max((_depth(x) for x in v), default=0)
    if isinstance(v, dict):
        return 1 + max((_depth(x) for x in v.values()), default=0)
    return 0


_bracket_text = st.text(alphabet='[]{}"\\ ab', max_size=12)  # strings full of brackets, quotes and escapes


@st.composite
def nested(draw, max_depth=3 * MAX_DEPTH):
    """A JSON value nested to a random depth, each level an array or an object, with bracket-laden strings."""
    d = draw(st.integers(0, max_depth))
    v = draw(st.one_of(st.integers(), _bracket_text, st.none()))
    for _ in range(d):
        if draw(st.booleans()):
            v = [v] + draw(st.lists(_bracket_text, max_size=2))
        else:
            v = {draw(_bracket_text): v}
    return v


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(v=nested(), extra=st.lists(st.tuples(_bracket_text, _bracket_text), max_size=3))
def test_nesting_depth_matches_the_parser(v, extra):
    """The pre-parse check counts exactly the nesting json.loads would recurse into (brackets in strings
    do not count), so nothing within the bound is refused and nothing beyond it reaches the parser."""
    obj = {"cmd": "status", "x": v, **dict(extra)}
    line = json.dumps(obj).encode()
    want = _depth(obj)
    got = nesting_depth(line)
    assert (got > MAX_DEPTH) == (want > MAX_DEPTH), (want, got)
    if want > MAX_DEPTH:
        assert got == MAX_DEPTH + 1  # stops scanning as soon as the bound is passed


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(depths=st.lists(st.integers(1, 3 * MAX_DEPTH), min_size=1, max_size=5), brackets_in_strings=st.booleans())
def test_nested_requests_on_the_wire(depths, brackets_in_strings):
    """Requests nested to random depths on one connection: within the bound answered, the first beyond it
    refused (``nested deeper``) and the connection closed; the server never raises and still answers."""
    h = Harness()
    try:
        reqs = []
        for i, d in enumerate(depths):
            v = "[{" * 50 if brackets_in_strings else 0
            for _ in range(d - 1):  # d levels with the outer object
                v = [v]
            reqs.append({"cmd": "status", "x": v, "i": i})
        c = _client(h.path, h)
        rep = _pump(h, [c], [b"".join(json.dumps(r).encode() + b"\n" for r in reqs)])[0]
        c.close()
        lines = [json.loads(x) for x in bytes(rep).splitlines()]
        ok_prefix = 0
        for d in depths:
            if d > MAX_DEPTH:
                break
            ok_prefix += 1
        assert [x["ok"] for x in lines[:ok_prefix]] == [True] * ok_prefix
        if ok_prefix < len(depths):
            assert len(lines) == ok_prefix + 1 and "nested deeper" in lines[-1]["error"], lines
        else:
            assert len(lines) == len(depths)
        assert len(h.seen) == ok_prefix
        h.poll(5)
        c = _client(h.path, h)
        rep = _pump(h, [c], [b'{"cmd": "status"}\n'])[0]
        c.close()
        assert json.loads(bytes(rep).splitlines()[0])["ok"] is True
    finally:
        h.close()


class DeferHarness(Harness):
    """Commands answered after a random number of polls (like the controller's acknowledgement)."""

    def __init__(self, delays):
        super().__init__()
        self.delays = list(delays)

    def handle(self, req):
        self.seen.append(req)
        if req["cmd"] == "status":
            return {"state": "IDLE", "echo": req.get("x")}
        n = [self.delays.pop(0) if self.delays else 0]
        x = req.get("x")

        def check():
            n[0] -= 1
            return {"accepted": True, "echo": x} if n[0] < 0 else None

        return Pending(check, timeout_s=30.0)


@SETTINGS
@given(cmds=st.lists(st.sampled_from(COMMANDS), min_size=1, max_size=12),
       delays=st.lists(st.integers(0, 4), max_size=12),
       eol=st.sampled_from([b"\n", b"\r\n"]), blank=st.booleans(),
       cuts=st.lists(st.integers(1, 40), min_size=1, max_size=8))
def test_framing_every_request_answered_once_in_order(cmds, delays, eol, blank, cuts):
    """Several requests per write, split at random byte boundaries, LF or CRLF, blank lines between, some
    replies deferred for a few polls: every request is answered exactly once, in order, as one JSON line."""
    h = DeferHarness(delays)
    try:
        payload = b"".join(json.dumps({"cmd": c, "x": i}).encode() + eol + (eol if blank else b"")
                           for i, c in enumerate(cmds))
        c = _client(h.path, h)
        pieces, k = [], 0
        for n in cuts * (len(payload) // max(1, sum(cuts)) + 1):
            if k >= len(payload):
                break
            pieces.append(payload[k:k + n])
            k += n
        got = bytearray()
        for p in pieces:
            c.sendall(p)
            h.poll(1)
            try:
                got += c.recv(READ_CHUNK)
            except BlockingIOError:
                pass
        t_end = time.monotonic() + 5
        while got.count(b"\n") < len(cmds) and time.monotonic() < t_end:
            h.poll(1)
            try:
                got += c.recv(READ_CHUNK)
            except BlockingIOError:
                time.sleep(0.001)
        c.close()
        lines = [json.loads(x) for x in bytes(got).splitlines()]
        assert [x.get("echo") for x in lines] == list(range(len(cmds))), lines
        assert all(x["ok"] and x["cmd"] == c for x, c in zip(lines, cmds))
        for conn in h.srv._conns.values():
            assert len(conn.outbuf) <= MAX_OUTPUT
    finally:
        h.close()
