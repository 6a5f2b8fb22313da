"""Operator interface: a Unix-domain-socket JSON-lines protocol between ``retinject ctl`` and the daemon.

Request: one line of UTF-8 JSON, ``{"cmd": "<command>", ...}\\n`` with the command one of ``COMMANDS``.
Reply: one line, ``{"ok": true, "cmd": ..., ...}`` from the daemon's handler, or ``{"ok": false, "cmd": ...,
"error": "<reason>", ...}`` (a refused command, a failed handler, a bad request). A connection may carry
several requests; they are answered in order (a command the controller has to acknowledge first holds the
requests behind it on that connection). A line longer than ``MAX_LINE`` bytes, nested deeper than
``MAX_DEPTH``, bytes that are not UTF-8 JSON, or a non-object are answered with an error and the
connection is closed.

Nothing a client sends can stop the daemon, nor keep another client from being served:

* every request is handled inside ``try``: an exception (the parser's RecursionError included) answers that
  request or drops that connection, never leaves ``poll``;
* memory per connection is bounded: input to ``MAX_LINE`` + one read, output to ``MAX_OUTPUT`` (while a
  client does not read, its further requests are not read either; one that makes no progress reading its
  replies for ``WRITE_TIMEOUT_S`` is dropped);
* ``MAX_CLIENTS`` connections are held; a new connection is accepted anyway, its first request (already
  waiting in the socket when ``connect`` returned) answered at once, and the connection that has been idle
  the longest is evicted to make room. A connection without a complete request for ``IDLE_TIMEOUT_S`` is
  closed;
* work per ``poll`` is bounded (``MAX_REQUESTS_PER_POLL`` requests round-robin over the connections,
  ``MAX_ACCEPTS_PER_POLL`` accepts); ``stop`` and ``estop`` requests are served beyond that budget.

The urgent lane. A client that floods or churns connections fills the listen backlog of the socket it
attacks, and a new connection then waits for a free slot (it used to wait 2.5 s behind a churner). So the
daemon listens on a second socket, ``urgent_path(path)`` = ``<path>.urgent`` (same owner and mode), that
takes only ``stop`` and ``estop`` (anything else: an error reply, closed), holds ``URGENT_MAX_CLIENTS``
connections, closes one without a complete request after ``URGENT_IDLE_TIMEOUT_S``, and that the daemon
polls first and waits on between its loop iterations (``wait``): a connection there wakes the parent at
once. ``retinject.rt.daemon.opclient.send_command`` (``retinject ctl`` and every other client) sends ``stop``/``estop`` there first and
falls back to the normal socket, alternating between the two while both backlogs are full. A third path
that needs no socket at all: SIGUSR1 to the daemon's main process is an e-stop (``retinject.rt.daemon.daemon``).

The server runs in the daemon's (parent's) supervision loop: ``poll(timeout_s)`` is non-blocking
(``selectors``), handles whatever is ready and returns. Start-up refuses to take over a socket another
daemon is listening on, removes a stale socket file left by a crash, and never deletes a non-socket file.
"""
from __future__ import annotations

import json
import os
import selectors
import socket
import stat
import time
from typing import Callable

from retinject.vocab.errors import UserError

COMMANDS = ("start", "pause", "resume", "stop", "retract", "estop", "inject", "status", "reset")
URGENT = ("stop", "estop")  # served beyond the per-poll budget, and the only commands of the urgent lane
URGENT_SUFFIX = ".urgent"  # the urgent lane's socket: <socket>.urgent
URGENT_MAX_CLIENTS = 4  # connections the urgent lane holds
URGENT_IDLE_TIMEOUT_S = 1.0  # an urgent connection without a complete request for this long: closed
MAX_LINE = 4096  # bytes per request line
MAX_DEPTH = 16  # nesting of JSON arrays/objects in a request
MAX_CLIENTS = 16  # connections held (a new one evicts the longest idle)
IDLE_TIMEOUT_S = 5.0  # no complete request for this long: closed
MAX_OUTPUT = 64 * 1024  # bytes of replies queued for one connection: beyond, it is dropped
SOFT_OUTPUT = 16 * 1024  # above this, that connection's further requests wait (not read) until it reads
WRITE_TIMEOUT_S = 2.0  # replies queued and none taken for this long: the slow reader is dropped
MAX_REQUESTS_PER_POLL = 32  # over all connections, round-robin (urgent ones beyond)
MAX_ACCEPTS_PER_POLL = 64
LISTEN_BACKLOG = 128
URGENT_BACKLOG = 16
MAX_PATH = 107  # bytes in sockaddr_un.sun_path
_READ = 65536


def urgent_path(path: str) -> str:
    """The urgent lane's socket path for the operator socket ``path``."""
    return str(path) + URGENT_SUFFIX


class OperatorError(UserError):
    """Socket in use, no daemon listening, no answer ...: one line for the operator."""


class Pending:
    """A reply the handler cannot give at once (a command the controller must acknowledge): the server calls
    ``check()`` on every ``poll`` until it returns the reply dict (merged like a handler's result), or
    answers ``{"ok": false, "error": timeout_error}`` after ``timeout_s``. Requests behind it on the same
    connection wait."""

    __slots__ = ("check", "deadline", "timeout_error")

    def __init__(self, check: Callable[[], "dict | None"], timeout_s: float = 1.0,
                 timeout_error: str = "no answer from the controller in time") -> None:
        self.check = check
        self.deadline = time.monotonic() + float(timeout_s)
        self.timeout_error = timeout_error


def nesting_depth(line: bytes, limit: int = MAX_DEPTH) -> int:
    """Deepest nesting of JSON arrays/objects in ``line`` (brackets inside strings do not count), scanning
    no further than ``limit + 1`` levels: a check before ``json.loads``, which recurses."""
    if line.count(b"[") + line.count(b"{") <= limit:
        return 0 if limit >= 0 else 1
    depth = deepest = 0
    in_str = esc = False
    for b in line:
        if in_str:
            if esc:
                esc = False
            elif b == 0x5C:  # backslash
                esc = True
            elif b == 0x22:
                in_str = False
        elif b == 0x22:
            in_str = True
        elif b == 0x5B or b == 0x7B:
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    return deepest
        elif b == 0x5D or b == 0x7D:
            depth -= 1
    return deepest


class _Conn:
    __slots__ = ("sock", "fd", "inbuf", "outbuf", "closing", "last", "t_write", "pending", "pending_cmd", "events",
                 "requests")

    def __init__(self, sock):
        self.sock = sock
        self.fd = sock.fileno()
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.closing = False
        self.last = time.monotonic()  # accept or the last complete request
        self.t_write = self.last  # the last time output was taken (or queued onto an empty buffer)
        self.pending: Pending | None = None
        self.pending_cmd = None
        self.events = 0  # selector interest currently registered (0: not registered)
        self.requests = 0

    def idle(self) -> bool:
        return self.pending is None and not self.outbuf and not self.inbuf


def _probe(path: str) -> bool:
    """True if something accepts connections on ``path``."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(path)
        return True
    except OSError:
        return False
    finally:
        s.close()


class OperatorServer:
    """Non-blocking JSON-lines server. ``handler(request: dict)`` runs in the caller's thread (of ``poll``) for
    every valid request and returns a dict (merged into ``{"ok": True, "cmd": ...}``; ``"ok": False`` with an
    ``"error"`` refuses) or a ``Pending``. Counters: ``requests``, ``errors``, ``dropped`` (slow readers,
    idle, evicted), ``evicted``. ``urgent=True``: the urgent lane (``URGENT`` commands only, its own small
    connection budget and idle timeout; see the module docstring)."""

    def __init__(self, path: str, handler: Callable[[dict], "dict | Pending"], mode: int = 0o660,
                 urgent: bool = False):
        self.path = str(path)
        self.handler = handler
        self.urgent = bool(urgent)
        self.commands = URGENT if urgent else COMMANDS
        self.max_clients = URGENT_MAX_CLIENTS if urgent else MAX_CLIENTS
        self.idle_timeout_s = URGENT_IDLE_TIMEOUT_S if urgent else IDLE_TIMEOUT_S
        self.requests = 0
        self.errors = 0
        self.dropped = 0
        self.evicted = 0
        self._rr = 0
        if not self.path:
            raise OperatorError("operator socket path is empty")
        if len(os.fsencode(self.path)) > MAX_PATH:
            raise OperatorError(f"operator socket path too long (max {MAX_PATH - len(URGENT_SUFFIX)} bytes: the urgent "
                                f"lane adds {URGENT_SUFFIX!r}): {self.path}")
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            st = None
        if st is not None:
            if not stat.S_ISSOCK(st.st_mode):
                raise OperatorError(f"operator socket path {self.path} exists and is not a socket; refusing to remove it")
            if _probe(self.path):
                raise OperatorError(f"another daemon is already listening on {self.path}")
            os.unlink(self.path)  # stale socket from a crashed daemon
        d = os.path.dirname(self.path) or "."
        if not os.path.isdir(d):
            raise OperatorError(f"operator socket directory {d} does not exist")
        self._lsock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            self._lsock.bind(self.path)
            os.chmod(self.path, mode)
            self._lsock.listen(URGENT_BACKLOG if urgent else LISTEN_BACKLOG)
        except OSError as e:
            self._lsock.close()
            raise OperatorError(f"cannot listen on operator socket {self.path}: {e.strerror or e}") from None
        self._lsock.setblocking(False)
        self._ino = os.stat(self.path).st_ino
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._lsock, selectors.EVENT_READ, None)
        self._conns: dict[int, _Conn] = {}
        self._closed = False

    # -- loop --------------------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle whatever is ready within ``timeout_s``; returns the number of requests handled. Never raises
        because of what a client sent."""
        if self._closed:
            return 0
        try:
            events = self._sel.select(timeout_s)
        except (OSError, ValueError):
            return 0
        budget = [MAX_REQUESTS_PER_POLL]
        handled = 0
        accept = False
        for key, mask in events:
            if key.data is None:
                accept = True
                continue
            c: _Conn = key.data
            if self._conns.get(c.fd) is not c:
                continue
            try:
                if mask & selectors.EVENT_WRITE:
                    self._write(c)
                if mask & selectors.EVENT_READ and self._conns.get(c.fd) is c:
                    self._read(c)
            except Exception as e:  # noqa: BLE001 - a client must never take the server down
                self._abort(c, e)
        if accept:
            handled += self._accept_all(budget)
        handled += self._serve_all(budget)
        now = time.monotonic()
        for c in list(self._conns.values()):
            if c.outbuf and now - c.t_write > WRITE_TIMEOUT_S:
                self._drop(c)  # a client that does not read its replies
            elif c.pending is None and now - c.last > self.idle_timeout_s:
                self._drop(c)
        return handled

    def wait(self, timeout_s: float) -> int:
        """Serve for ``timeout_s`` (the daemon's loop waits here instead of sleeping): returns as soon as the time
        is over, having answered whatever arrived meanwhile, at once; a reply the controller must acknowledge
        first is checked every 2 ms. Returns the number of requests handled."""
        t_end = time.monotonic() + max(0.0, float(timeout_s))
        n = 0
        while not self._closed:
            rem = t_end - time.monotonic()
            if rem <= 0:
                break
            busy = any(c.pending is not None for c in self._conns.values())
            n += self.poll(min(rem, 0.002) if busy else rem)
        return n

    def _accept_all(self, budget) -> int:
        handled = 0
        for _ in range(MAX_ACCEPTS_PER_POLL):
            try:
                s, _ = self._lsock.accept()
            except OSError:
                break
            try:
                s.setblocking(False)
                c = _Conn(s)
                self._conns[c.fd] = c
                # its request is usually already waiting: read and answer it now, before anything can evict it
                self._read(c)
                if self._conns.get(c.fd) is c:
                    handled += self._serve(c, budget, first=True)
                if self._conns.get(c.fd) is c:
                    self._interest(c)
            except Exception as e:  # noqa: BLE001
                if s.fileno() >= 0 and s.fileno() in self._conns:
                    self._abort(self._conns[s.fileno()], e)
                else:
                    s.close()
                continue
            if len(self._conns) > self.max_clients:
                self._evict(keep=c)
        return handled

    def _evict(self, keep: _Conn) -> None:
        """Too many connections: close the one idle the longest (else the least recently active)."""
        others = [x for x in self._conns.values() if x is not keep]
        if not others:
            return
        idle = [x for x in others if x.idle()]
        victim = min(idle or others, key=lambda x: x.last)
        try:
            victim.sock.send(b'{"ok": false, "error": "closed: too many operator connections (this one idle the longest)"}\n')
        except OSError:
            pass
        self.evicted += 1
        self._drop(victim)

    def _read(self, c: _Conn) -> None:
        if c.closing or c.pending is not None or len(c.inbuf) > MAX_LINE or len(c.outbuf) > SOFT_OUTPUT:
            return
        try:
            data = c.sock.recv(_READ)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        if not data:
            if c.inbuf and b"\n" in c.inbuf:
                c.closing = True  # half-closed after sending: answer what is complete, then close
                c.inbuf = c.inbuf[:c.inbuf.rindex(b"\n") + 1]
                return
            self._drop(c)
            return
        c.inbuf += data

    def _serve_all(self, budget) -> int:
        """Round-robin: one request per connection per round until the budget is spent (urgent ones beyond)."""
        handled = 0
        conns = list(self._conns.values())
        if not conns:
            return 0
        k = self._rr % len(conns)
        self._rr += 1
        conns = conns[k:] + conns[:k]
        for _ in range(64):
            progressed = False
            for c in conns:
                if self._conns.get(c.fd) is not c:
                    continue
                try:
                    n = self._serve(c, budget, once=True)
                except Exception as e:  # noqa: BLE001
                    self._abort(c, e)
                    continue
                handled += n
                progressed = progressed or n > 0
            if not progressed:
                break
        for c in list(self._conns.values()):
            try:
                self._interest(c)
            except Exception as e:  # noqa: BLE001
                self._abort(c, e)
        return handled

    def _serve(self, c: _Conn, budget, once: bool = False, first: bool = False) -> int:
        """Resolve ``c``'s pending reply and answer complete lines (one with ``once``); returns requests done."""
        n = 0
        while self._conns.get(c.fd) is c:
            if c.pending is not None:
                p = c.pending
                res = p.check()
                if res is None:
                    if time.monotonic() < p.deadline:
                        return n
                    res = {"ok": False, "error": p.timeout_error}
                c.pending = None
                self._reply(c, c.pending_cmd, res)
                continue
            if c.closing and not c.inbuf:
                if not c.outbuf:
                    self._drop(c)
                return n
            if len(c.outbuf) > SOFT_OUTPUT:
                return n  # backpressure: it must read first
            i = c.inbuf.find(b"\n")
            if i < 0:
                if len(c.inbuf) > MAX_LINE:
                    self._fail(c, f"request longer than {MAX_LINE} bytes")
                return n
            if i > MAX_LINE:
                self._fail(c, f"request longer than {MAX_LINE} bytes")
                return n
            line = bytes(c.inbuf[:i])
            if not line.strip():
                del c.inbuf[:i + 1]
                continue
            if budget[0] <= 0 and not (first and c.requests == 0) and not any(f'"{u}"'.encode() in line for u in URGENT):
                return n
            del c.inbuf[:i + 1]
            budget[0] -= 1
            n += 1
            c.requests += 1
            c.last = time.monotonic()
            self._request(c, line)
            if once:
                return n
        return n

    def _request(self, c: _Conn, line: bytes) -> None:
        """Answer one line (or leave a Pending on ``c``); a bad request closes the connection."""
        self.requests += 1
        if nesting_depth(line) > MAX_DEPTH:
            self._fail(c, f"request nested deeper than {MAX_DEPTH} levels")
            return
        try:
            req = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError):
            self._fail(c, "request is not UTF-8 JSON")
            return
        if not isinstance(req, dict):
            self._fail(c, "request must be a JSON object like {\"cmd\": \"status\"}")
            return
        cmd = req.get("cmd")
        if not isinstance(cmd, str) or cmd not in self.commands:
            shown = repr(cmd) if len(repr(cmd)) <= 40 else repr(cmd)[:37] + "..."
            if self.urgent:  # nothing but stop/estop here: the lane must stay free for them
                self._fail(c, f"the urgent socket takes only {' and '.join(URGENT)}, not {shown}; "
                              "send other commands to the operator socket")
                return
            self.errors += 1
            self._send(c, {"ok": False, "error": f"unknown command {shown}; expected one of {', '.join(COMMANDS)}"})
            return
        try:
            res = self.handler(req)
        except Exception as e:  # noqa: BLE001 - the daemon's handler must never take the daemon down
            self.errors += 1
            self._send(c, {"ok": False, "cmd": cmd, "error": f"command failed: {type(e).__name__}: {e}"})
            return
        if isinstance(res, Pending):
            c.pending = res
            c.pending_cmd = cmd
            return
        self._reply(c, cmd, res)

    def _reply(self, c: _Conn, cmd, res) -> None:
        reply = {"ok": True, "cmd": cmd}
        if isinstance(res, dict):
            reply.update(res)
        if reply.get("ok") is not True:
            reply["ok"] = False
            self.errors += 1
            if not isinstance(reply.get("error"), str) or not reply["error"]:
                reply["error"] = "refused (no reason given)"
        self._send(c, reply)

    def _fail(self, c: _Conn, why: str) -> None:
        self.errors += 1
        self._send(c, {"ok": False, "error": why})
        c.closing = True
        c.inbuf.clear()
        if not c.outbuf and self._conns.get(c.fd) is c:
            self._drop(c)

    def _send(self, c: _Conn, obj: dict) -> None:
        try:
            data = (json.dumps(obj, default=str) + "\n").encode()
        except (TypeError, ValueError, RecursionError) as e:
            data = (json.dumps({"ok": False, "error": f"reply not serialisable: {type(e).__name__}"}) + "\n").encode()
        if not c.outbuf:
            c.t_write = time.monotonic()
        c.outbuf += data
        if len(c.outbuf) > MAX_OUTPUT:
            self._drop(c)  # never reached with the backpressure above; the hard bound all the same
            return
        self._write(c)

    def _write(self, c: _Conn) -> None:
        if c.outbuf:
            try:
                k = c.sock.send(c.outbuf)
                if k:
                    del c.outbuf[:k]
                    c.t_write = time.monotonic()
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(c)
                return
        if c.closing and not c.outbuf and not c.inbuf and c.pending is None:
            self._drop(c)

    def _interest(self, c: _Conn) -> None:
        """Register what ``c`` waits for: READ while it may send more, WRITE while replies are queued."""
        if self._conns.get(c.fd) is not c:
            return
        ev = 0
        if not c.closing and c.pending is None and len(c.inbuf) <= MAX_LINE and len(c.outbuf) <= SOFT_OUTPUT:
            ev |= selectors.EVENT_READ
        if c.outbuf:
            ev |= selectors.EVENT_WRITE
        if ev == c.events:
            return
        if c.events and ev:
            self._sel.modify(c.sock, ev, c)
        elif ev:
            self._sel.register(c.sock, ev, c)
        else:
            self._sel.unregister(c.sock)
        c.events = ev

    def _abort(self, c: _Conn, e: BaseException) -> None:
        """An unexpected error while serving ``c``: that connection goes, the server stays."""
        self.errors += 1
        try:
            c.sock.send((json.dumps({"ok": False, "error": f"internal error: {type(e).__name__}"}) + "\n").encode())
        except Exception:  # noqa: BLE001
            pass
        self._drop(c)

    def _drop(self, c: _Conn) -> None:
        if self._conns.get(c.fd) is not c:
            return
        del self._conns[c.fd]
        self.dropped += 1
        if c.events:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError, OSError):
                pass
            c.events = 0
        try:
            c.sock.close()
        except OSError:
            pass

    def close(self) -> None:
        """Close all connections and remove the socket file (only if it is still ours). Idempotent."""
        if self._closed:
            return
        self._closed = True
        for c in list(self._conns.values()):
            self._drop(c)
        if self._lsock.fileno() >= 0:
            try:
                self._sel.unregister(self._lsock)
            except (KeyError, ValueError):
                pass
            self._lsock.close()
            try:
                if os.stat(self.path).st_ino == self._ino:
                    os.unlink(self.path)
            except FileNotFoundError:
                pass
        self._sel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
