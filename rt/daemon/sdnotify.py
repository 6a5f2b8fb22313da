"""systemd notifications (``sd_notify``) without a dependency: READY=1, WATCHDOG=1, STATUS=, STOPPING=1.

Messages go as one datagram to the AF_UNIX socket named in ``$NOTIFY_SOCKET`` (a path, or ``@name`` for
the abstract namespace). Not under systemd (no ``$NOTIFY_SOCKET``) every call is a no-op returning False.
Failures never raise: a notification is advisory, the daemon must not stop because systemd went away.
"""
from __future__ import annotations

import os
import socket


class SdNotifier:
    """One notifier per process. ``enabled`` tells whether systemd listens."""

    def __init__(self, env: dict | None = None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self._addr = None
        self._sock = None
        if addr and (addr[0] in "/@"):
            self._addr = "\0" + addr[1:] if addr[0] == "@" else addr
        self._wd_usec = 0
        try:
            usec = int(env.get("WATCHDOG_USEC", "0"))
            pid = env.get("WATCHDOG_PID")
            if usec > 0 and (pid is None or int(pid) == os.getpid()):
                self._wd_usec = usec
        except ValueError:
            pass

    @property
    def enabled(self) -> bool:
        return self._addr is not None

    def watchdog_interval_s(self) -> float | None:
        """Seconds within which WATCHDOG=1 must be sent (None: no watchdog). Send at half of it."""
        return self._wd_usec / 1e6 if self._wd_usec else None

    def notify(self, message: str) -> bool:
        """Send a raw ``KEY=VALUE\\n...`` message; True if it went out."""
        if self._addr is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(message.encode("utf-8", "replace"), self._addr)
            return True
        except OSError:
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={_one_line(status)}" if status else ""))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_one_line(text)}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return str(text).replace("\n", " ")[:400]
