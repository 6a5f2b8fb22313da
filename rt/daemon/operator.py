"""Operator interface: a Unix-domain-socket JSON-lines protocol between ``retinject ctl`` and the daemon.

Request: one line of UTF-8 JSON, ``{"cmd": "<command>", ...}\\n`` with the command one of
``COMMANDS``. Reply: one line, ``{"ok": true, "cmd": ..., ...}`` from the daemon's handler, or
``{"ok": false, "error": "<reason>"}``. A connection may carry several requests. A line longer than
``MAX_LINE`` bytes, bytes that are not UTF-8 JSON, or a non-object are answered with an error and the
connection is closed; a handler that raises is answered with an error. Nothing a client sends can stop
the daemon.

The server runs in the daemon's (parent's) supervision loop: ``poll(timeout_s)`` is non-blocking
(``selectors``), handles whatever is ready and returns. Start-up refuses to take over a socket another
daemon is listening on, removes a stale socket file left by a crash, and never deletes a non-socket file.
"""
from __future__ import annotations

import errno
import json
import os
import selectors
import socket
import stat
import time
from typing import Callable

from retinject.errors import UserError

COMMANDS = ("start", "pause", "resume", "stop", "retract", "estop", "inject", "status", "reset")
MAX_LINE = 4096  # bytes per request line
MAX_CLIENTS = 16
IDLE_TIMEOUT_S = 60.0


class OperatorError(UserError):
    """Socket in use, no daemon listening, no answer ...: one line for the operator."""


class _Conn:
    __slots__ = ("sock", "inbuf", "outbuf", "closing", "last")

    def __init__(self, sock):
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.closing = False
        self.last = time.monotonic()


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
    """Non-blocking JSON-lines server. ``handler(request: dict) -> dict`` runs in the caller's thread (of
    ``poll``) for every valid request; its result is merged into ``{"ok": True, "cmd": ...}``."""

    def __init__(self, path: str, handler: Callable[[dict], dict], mode: int = 0o660):
        self.path = str(path)
        self.handler = handler
        self.requests = 0
        self.errors = 0
        if len(os.fsencode(self.path)) > 107:
            raise OperatorError(f"operator socket path too long (max 107 bytes): {self.path}")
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
            self._lsock.listen(8)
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
        """Handle whatever is ready within ``timeout_s``; returns the number of requests handled."""
        handled = 0
        if self._closed:
            return 0
        try:
            events = self._sel.select(timeout_s)
        except (OSError, ValueError):
            return 0
        for key, mask in events:
            if key.data is None:
                self._accept()
                continue
            c: _Conn = key.data
            if mask & selectors.EVENT_READ:
                handled += self._read(c)
            if mask & selectors.EVENT_WRITE and c.sock.fileno() >= 0:
                self._write(c)
        now = time.monotonic()
        for c in list(self._conns.values()):
            if now - c.last > IDLE_TIMEOUT_S:
                self._drop(c)
        return handled

    def _accept(self) -> None:
        try:
            s, _ = self._lsock.accept()
        except OSError:
            return
        if len(self._conns) >= MAX_CLIENTS:
            try:
                s.send(b'{"ok": false, "error": "too many operator connections"}\n')
            except OSError:
                pass
            s.close()
            return
        s.setblocking(False)
        c = _Conn(s)
        self._conns[s.fileno()] = c
        self._sel.register(s, selectors.EVENT_READ, c)

    def _read(self, c: _Conn) -> int:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._drop(c)
            return 0
        if not data:
            self._drop(c)
            return 0
        c.last = time.monotonic()
        if c.closing:
            return 0
        c.inbuf += data
        n = 0
        while True:
            i = c.inbuf.find(b"\n")
            if i < 0:
                if len(c.inbuf) > MAX_LINE:
                    self._fail(c, f"request longer than {MAX_LINE} bytes")
                break
            line = bytes(c.inbuf[:i])
            del c.inbuf[:i + 1]
            if len(line) > MAX_LINE:
                self._fail(c, f"request longer than {MAX_LINE} bytes")
                break
            if not line.strip():
                continue
            n += 1
            if not self._request(c, line):
                break
        return n

    def _request(self, c: _Conn, line: bytes) -> bool:
        """Answer one line; False when the connection must close."""
        self.requests += 1
        try:
            req = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            self._fail(c, "request is not UTF-8 JSON")
            return False
        if not isinstance(req, dict):
            self._fail(c, "request must be a JSON object like {\"cmd\": \"status\"}")
            return False
        cmd = req.get("cmd")
        if cmd not in COMMANDS:
            self.errors += 1
            self._send(c, {"ok": False, "error": f"unknown command {cmd!r}; expected one of {', '.join(COMMANDS)}"})
            return True
        try:
            res = self.handler(req)
            reply = {"ok": True, "cmd": cmd}
            if isinstance(res, dict):
                reply.update(res)
        except Exception as e:  # the daemon's handler must never take the daemon down
            self.errors += 1
            reply = {"ok": False, "cmd": cmd, "error": f"command failed: {type(e).__name__}: {e}"}
        self._send(c, reply)
        return True

    def _fail(self, c: _Conn, why: str) -> None:
        self.errors += 1
        self._send(c, {"ok": False, "error": why})
        c.closing = True
        c.inbuf.clear()
        if not c.outbuf:
            self._drop(c)

    def _send(self, c: _Conn, obj: dict) -> None:
        try:
            c.outbuf += (json.dumps(obj, default=str) + "\n").encode()
        except (TypeError, ValueError) as e:
            c.outbuf += (json.dumps({"ok": False, "error": f"reply not serialisable: {e}"}) + "\n").encode()
        self._write(c)

    def _write(self, c: _Conn) -> None:
        if c.outbuf:
            try:
                k = c.sock.send(c.outbuf)
                del c.outbuf[:k]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(c)
                return
        if c.sock.fileno() < 0:
            return
        if c.outbuf:
            self._sel.modify(c.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, c)
        elif c.closing:
            self._drop(c)
        else:
            self._sel.modify(c.sock, selectors.EVENT_READ, c)

    def _drop(self, c: _Conn) -> None:
        fd = c.sock.fileno()
        if fd >= 0:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
            self._conns.pop(fd, None)
            c.sock.close()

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


def send_command(path: str, cmd: str, timeout: float = 2.0, **args) -> dict:
    """Send one command to the daemon on ``path`` and return its reply (a dict with ``ok``).

    Raises ``OperatorError`` with a clear message when no daemon listens or it does not answer."""
    if cmd not in COMMANDS:
        raise OperatorError(f"unknown command {cmd!r}; expected one of {', '.join(COMMANDS)}")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    s.settimeout(timeout)
    try:
        try:
            s.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError):
            raise OperatorError(f"no retinject daemon is listening on {path} (is 'retinject run' running?)") from None
        except OSError as e:
            if e.errno in (errno.ENOTSOCK, errno.EACCES, errno.EPERM):
                raise OperatorError(f"cannot connect to {path}: {e.strerror}") from None
            raise OperatorError(f"cannot connect to {path}: {e}") from None
        req = dict(args)
        req["cmd"] = cmd
        s.sendall((json.dumps(req) + "\n").encode())
        buf = bytearray()
        deadline = time.monotonic() + timeout
        while b"\n" not in buf:
            s.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                chunk = s.recv(65536)
            except socket.timeout:
                raise OperatorError(f"the daemon on {path} did not answer {cmd!r} within {timeout:g} s") from None
            if not chunk:
                raise OperatorError(f"the daemon on {path} closed the connection without answering {cmd!r}")
            buf += chunk
            if len(buf) > 1 << 20:
                raise OperatorError("reply too long")
        try:
            reply = json.loads(buf[:buf.index(b"\n")].decode())
        except ValueError:
            raise OperatorError(f"the daemon on {path} sent an unreadable reply") from None
        if not isinstance(reply, dict):
            raise OperatorError(f"the daemon on {path} sent an unexpected reply")
        return reply
    finally:
        s.close()
