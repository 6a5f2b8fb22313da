"""The browser operator console: one page and its WebSocket on one port (default http://127.0.0.1:8080/).

``GET /`` serves ``static/console.html`` (shipped in the package: no build step, nothing fetched from the
internet); ``/ws`` is the WebSocket of ``retinject.view.protocol``. Everything is served by ``websockets``
on the view process's asyncio loop.

Security (issue 18):

* binds ``view.host`` (loopback by default); ``Host`` must name this server (DNS rebinding) and the
  WebSocket's ``Origin`` must be the page's own (or one of ``view.origins``; a client that sends none, i.e.
  not a browser, is let in): another web page in the operator's browser can neither read nor command;
* commands need the operator token on the connection (``auth``): without it the console is read-only and
  a command is refused with an error; five wrong tokens close the connection;
* every message is checked (``protocol.parse``: size, type, fields, command, p); a bad one is answered with
  an ``error`` and logged (rate-limited), never raised; more than ``RATE`` messages a second are refused;
* memory per client is bounded: the newest frame and status wait (older ones are replaced), at most
  ``QUEUE`` other messages (the oldest dropped); a client that has not taken a message for ``SEND_TIMEOUT_S``
  is closed; at most ``view.max_clients`` connections.

Commands go through ``retinject.rt.daemon.operator.send_command`` on the daemon's operator socket - the path
``retinject ctl`` takes - in worker threads: stop and e-stop on their own, so they never wait behind another
command. The reply is the daemon's (accepted, or refused with the controller's reason).
"""
from __future__ import annotations

import asyncio
import collections
import hmac
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from importlib import resources

from retinject.view import protocol

log = logging.getLogger("retinject.view")

QUEUE = 256  # ordered messages (estimates, events, replies) held per client
SEND_TIMEOUT_S = 10.0
RATE = 30  # client messages per second
MAX_BAD_TOKENS = 5
COMMAND_TIMEOUT_S = 3.0


def _urgent_priority() -> None:
    """The stop / e-stop workers run at nice 0 where the OS lets them (root), whatever the process was started
    at: a stop from the page must not wait for the machine to have idle time."""
    import os
    import threading

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 0)
    except OSError:
        pass


def page_bytes() -> bytes:
    return resources.files("retinject.view").joinpath("static/console.html").read_bytes()


class _Client:
    __slots__ = ("ws", "latest", "queue", "wake", "operator", "bad_tokens", "window", "count", "dropped", "peer")

    def __init__(self, ws) -> None:
        self.ws = ws
        self.latest: dict[str, object] = {}  # kind -> the newest message (frame, status): older ones replaced
        self.queue: collections.deque = collections.deque(maxlen=QUEUE)
        self.wake = asyncio.Event()
        self.operator = False
        self.bad_tokens = 0
        self.window = 0.0
        self.count = 0
        self.dropped = 0
        self.peer = str(getattr(ws, "remote_address", ""))

    def put(self, msg, kind: str | None = None) -> None:
        if kind is not None:
            self.latest[kind] = msg
        else:
            if len(self.queue) == self.queue.maxlen:
                self.dropped += 1
            self.queue.append(msg)
        self.wake.set()


class ConsoleServer:
    """``await start()`` then ``broadcast*`` from any thread; ``hello()`` builds a new client's first message (on
    the loop thread: it must not wait for anything)."""

    def __init__(self, host: str, port: int, token: str, socket_path: str, max_clients: int, origins: list[str],
                 hello, on_shown, on_event) -> None:
        self.host, self.port = host, port
        self.token = token
        self.socket_path = socket_path
        self.max_clients = max_clients
        self.extra_origins = list(origins)
        self.hello = hello
        self.on_shown = on_shown
        self.on_event = on_event  # (kind, text): a view event for the daemon's operator (logged, shown)
        self.clients: set[_Client] = set()
        self.page = page_bytes()
        self._urgent = ThreadPoolExecutor(2, thread_name_prefix="view-urgent", initializer=_urgent_priority)
        self._normal = ThreadPoolExecutor(2, thread_name_prefix="view-cmd")
        self._server = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._log_window = 0.0
        self._log_count = 0
        self.bad_messages = 0
        self.commands = 0

    async def start(self) -> None:
        from websockets.asyncio.server import serve

        self._loop, self._loop_thread = asyncio.get_running_loop(), threading.get_ident()
        self._server = await serve(self._handle, self.host, self.port, process_request=self._http,
                                   origins=None, max_size=64 * 1024, max_queue=8, write_limit=256 * 1024,
                                   compression=None, ping_interval=10, ping_timeout=20, open_timeout=5)
        self.port = self._server.sockets[0].getsockname()[1]
        hosts = {self.host, "127.0.0.1", "localhost"} if self.host in ("127.0.0.1", "localhost") else {self.host}
        self.allowed_hosts = {f"{h}:{self.port}" for h in hosts}
        self.allowed_origins = {f"http://{h}" for h in self.allowed_hosts} | set(self.extra_origins)

    # ------------------------------------------------------------------ HTTP
    def _http(self, conn, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        host = request.headers.get("Host", "")
        if host not in self.allowed_hosts:
            self._bad(f"HTTP request for host {host[:60]!r} refused (not this server)")
            return conn.respond(421, "wrong Host\n")
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            origin = request.headers.get("Origin")
            if origin is not None and origin not in self.allowed_origins:
                self._bad(f"WebSocket from origin {origin[:80]!r} refused")
                return conn.respond(403, "origin not allowed\n")
            if len(self.clients) >= self.max_clients:
                return conn.respond(503, f"too many clients (view.max_clients = {self.max_clients})\n")
            return None  # the WebSocket handshake
        if path in ("/", "/index.html"):
            body, ctype = self.page, "text/html; charset=utf-8"
        else:
            return conn.respond(404, "not found\n")
        return Response(200, "OK", Headers([
            ("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store"),
            ("X-Content-Type-Options", "nosniff"), ("X-Frame-Options", "DENY"), ("Referrer-Policy", "no-referrer"),
            ("Content-Security-Policy", "default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; "
                                        "script-src 'self' 'unsafe-inline'; connect-src 'self' ws: wss:; frame-ancestors 'none'"),
            ("Connection", "close")]), body)

    # ------------------------------------------------------------------ WebSocket
    async def _handle(self, ws) -> None:
        c = _Client(ws)
        self.clients.add(c)
        sender = asyncio.create_task(self._sender(c))
        try:
            c.put(json.dumps(self.hello(False)))
            async for raw in ws:
                await self._message(c, raw)
        except Exception as e:  # a connection error ends this client only
            log.debug("client %s: %s", c.peer, e)
        finally:
            self.clients.discard(c)
            sender.cancel()

    async def _sender(self, c: _Client) -> None:
        try:
            while True:
                await c.wake.wait()
                c.wake.clear()
                while c.queue or c.latest:
                    if c.queue:
                        m = c.queue.popleft()
                    else:
                        m = c.latest.pop(next(iter(c.latest)))
                    await asyncio.wait_for(c.ws.send(m), SEND_TIMEOUT_S)
        except asyncio.TimeoutError:
            self._bad(f"client {c.peer} did not take its messages for {SEND_TIMEOUT_S:g} s: closed")
            await c.ws.close(1008, "too slow")
        except asyncio.CancelledError:
            pass
        except Exception:
            pass

    def _error(self, c: _Client, why: str, id_=None) -> None:
        self._bad(f"client {c.peer}: {why}")
        c.put(json.dumps({"op": "error", "error": why, **({"id": id_} if id_ is not None else {})}))

    def _bad(self, text: str) -> None:
        self.bad_messages += 1
        now = time.monotonic()
        if now - self._log_window > 1.0:
            self._log_window, self._log_count = now, 0
        self._log_count += 1
        if self._log_count <= 5:  # a flood is not logged line by line
            log.warning("%s", text)
            self._note("view", text)

    def _note(self, kind: str, text: str) -> None:
        """A view event for the daemon's operator; nothing it raises keeps a command from being sent."""
        try:
            self.on_event(kind, text)
        except Exception as e:
            log.debug("event not noted: %s: %s", type(e).__name__, e)

    async def _message(self, c: _Client, raw) -> None:
        now = time.monotonic()
        if now - c.window > 1.0:
            c.window, c.count = now, 0
        c.count += 1
        if c.count > RATE:
            if c.count == RATE + 1:
                self._error(c, f"more than {RATE} messages per second: refused")
            return
        msg, why = protocol.parse(raw)
        if msg is None:
            self._error(c, why)
            return
        op = msg["op"]
        if op == "ping":
            c.put(json.dumps({"op": "pong", "id": msg.get("id")}))
        elif op == "frame_shown":
            self.on_shown(msg["seq"])
        elif op == "auth":
            if hmac.compare_digest(msg["token"].encode(), self.token.encode()):
                c.operator = True
                c.put(json.dumps({"op": "auth", "ok": True, "operator": True}))
            else:
                c.bad_tokens += 1
                self._error(c, "auth: wrong operator token (the console stays read-only)")
                c.put(json.dumps({"op": "auth", "ok": False, "operator": False}))
                if c.bad_tokens >= MAX_BAD_TOKENS:
                    await c.ws.close(1008, "too many wrong tokens")
        elif op == "command":
            if not c.operator:
                self._error(c, f"{msg['cmd']}: refused: read-only console (no operator token on this connection)",
                            msg["id"])
                return
            asyncio.get_running_loop().create_task(self._command(c, msg))

    async def _command(self, c: _Client, msg: dict) -> None:
        from retinject.rt.daemon.opclient import send_command

        cmd, id_ = msg["cmd"], msg["id"]
        extra = {"p": float(msg["p"])} if msg.get("p") is not None else {}
        pool = self._urgent if cmd in protocol.URGENT else self._normal
        self.commands += 1
        t0, t0_wall = time.monotonic_ns(), time.time_ns()
        self._note("operator", f"console command {cmd}" + (f" p={extra['p']:g}" if extra else "") + f" from {c.peer}")
        try:
            reply = await asyncio.get_running_loop().run_in_executor(
                pool, lambda: send_command(self.socket_path, cmd, timeout=COMMAND_TIMEOUT_S, **extra))
        except Exception as e:  # no daemon, no answer: said so, in one line
            reply = {"ok": False, "error": str(e)}
        reply = {k: v for k, v in reply.items() if k != "op"}
        c.put(json.dumps({"op": "reply", "id": id_, "cmd": cmd, "ms": round((time.monotonic_ns() - t0) / 1e6, 1),
                          "t_recv_ns": t0, "t_recv_wall_ns": t0_wall, **reply}, default=str))

    # ------------------------------------------------------------------ out
    def broadcast(self, msg: dict, kind: str | None = None) -> None:
        """To every client (``kind``: only the newest of that kind waits). From any thread: the message is
        encoded in the caller's, the clients' queues are touched only on the loop's."""
        if not self.clients:
            return
        self._fan_out(json.dumps(msg, default=str), kind)

    def broadcast_frame(self, header: dict, jpeg: bytes) -> None:
        """A B-scan frame: 4-byte big-endian header length, the JSON header, the JPEG. From any thread."""
        if not self.clients:
            return
        h = json.dumps(header).encode()
        self._fan_out(len(h).to_bytes(4, "big") + h + jpeg, "frame")

    def _fan_out(self, data, kind: str | None) -> None:
        if threading.get_ident() == self._loop_thread:
            for c in list(self.clients):
                c.put(data, kind)
        elif self._loop is not None:
            try:
                self._loop.call_soon_threadsafe(self._fan_out, data, kind)
            except RuntimeError:  # the loop is closed: nobody to send to
                pass

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            try:
                await asyncio.wait_for(self._server.wait_closed(), 3.0)
            except Exception:
                pass
        self._urgent.shutdown(wait=False, cancel_futures=True)
        self._normal.shutdown(wait=False, cancel_futures=True)
