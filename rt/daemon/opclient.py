"""The operator socket's client: the one path by which every front end (``retinject ctl``, the fault suite, the
browser console) sends a command to the daemon. ``stop`` and ``estop`` go to the urgent lane first
(``retinject.rt.daemon.operator`` describes the protocol, its limits and the lane)."""
from __future__ import annotations

import errno
import json
import socket
import time

from retinject.rt.daemon.operator import COMMANDS, URGENT, OperatorError, urgent_path

__all__ = ["OperatorError", "connect", "send_command"]


def _try_connect(path: str):
    """One non-blocking connect to ``path``: the connected socket, ``None`` while its listen backlog is full
    (a connection flood: the daemon accepts a batch every poll), or raises ``OSError``."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    s.setblocking(False)
    try:
        s.connect(path)  # a Unix socket connects at once or not at all (EAGAIN), never "in progress"
        return s
    except (BlockingIOError, InterruptedError):
        s.close()
        return None
    except OSError as e:
        s.close()
        if e.errno in (errno.EAGAIN, errno.EINTR):
            return None
        raise


def connect(path: str, cmd: str = "status", timeout: float = 2.0) -> "tuple[socket.socket, str]":
    """A connection to the daemon on operator socket ``path`` for ``cmd``: ``(socket, lane)`` with lane
    ``"urgent"`` or ``"normal"``. ``stop``/``estop`` go to the urgent lane (``urgent_path(path)``) first and
    to the normal socket when that lane is missing (an older daemon) or full; while both backlogs are full the
    two are tried in turn, every millisecond, until ``timeout``. Raises ``OperatorError`` with a clear message."""
    path = str(path)
    lanes = [(urgent_path(path), "urgent"), (path, "normal")] if cmd in URGENT else [(path, "normal")]
    deadline = time.monotonic() + timeout
    gone: set[str] = set()
    while True:
        for p, lane in lanes:
            if lane in gone:
                continue
            try:
                s = _try_connect(p)
            except (FileNotFoundError, ConnectionRefusedError):
                if lane == "normal":
                    if "urgent" in gone or len(lanes) == 1:
                        raise OperatorError(f"no retinject daemon is listening on {path} (is 'retinject run' running?)") from None
                gone.add(lane)  # the urgent lane alone is still worth trying
                continue
            except OSError as e:
                if lane == "urgent":
                    gone.add(lane)
                    continue
                if e.errno in (errno.ENOTSOCK, errno.EACCES, errno.EPERM):
                    raise OperatorError(f"cannot connect to {path}: {e.strerror}") from None
                raise OperatorError(f"cannot connect to {path}: {e}") from None
            if s is not None:
                s.settimeout(max(0.01, deadline - time.monotonic()))
                return s, lane
        if len(gone) == len(lanes):
            raise OperatorError(f"no retinject daemon is listening on {path} (is 'retinject run' running?)")
        if time.monotonic() >= deadline:
            raise OperatorError(f"the daemon on {path} did not accept the connection within {timeout:g} s")
        time.sleep(0.001 if cmd in URGENT else 0.005)


def send_command(path: str, cmd: str, timeout: float = 2.0, **args) -> dict:
    """Send one command to the daemon on ``path`` and return its reply (a dict with ``ok``). The one client
    path of every operator front end (``retinject ctl``, the browser console): ``stop`` and ``estop`` take the
    urgent lane (``connect``).

    Raises ``OperatorError`` with a clear message when no daemon listens or it does not answer."""
    if cmd not in COMMANDS:
        raise OperatorError(f"unknown command {cmd!r}; expected one of {', '.join(COMMANDS)}")
    s, _lane = connect(path, cmd, timeout)
    try:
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
            except OSError as e:
                raise OperatorError(f"the daemon on {path} dropped the connection: {e.strerror or e}") from None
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
