"""The browser console's WebSocket protocol: what a client may send, checked before anything acts on it.

Client -> view, one JSON object per text message (at most ``MAX_MESSAGE`` bytes):

| op | fields | what |
|---|---|---|
| ``auth`` | ``token`` (string) | become an operator on this connection (the token of ``view.token`` or the one printed at start) |
| ``command`` | ``id`` (int), ``cmd`` (one of ``COMMANDS``), ``p`` (number, ``start`` only) | an operator command, sent through the daemon's operator socket exactly as ``retinject ctl`` sends it |
| ``frame_shown`` | ``seq`` (int) | the page drew frame ``seq`` (the view measures estimate -> shown latency) |
| ``ping`` | ``id`` (int, optional) | answered with ``pong`` |

View -> client: ``hello`` (read-only or not, geometry, history), ``status`` (~20 Hz), ``estimate`` (per frame),
``event``, ``reply`` (to a command: the daemon's answer), ``auth``, ``error``, and binary frames: a 4-byte
big-endian header length, the JSON header (``op: frame``, sequence, times, overlays) and the JPEG B-scan.

``parse(raw)`` returns ``(message, "")`` or ``(None, why)``: the view answers ``why`` as an ``error`` and logs
it; nothing a client sends raises.
"""
from __future__ import annotations

import json
import math

MAX_MESSAGE = 4096  # bytes of one client message
COMMANDS = ("start", "pause", "resume", "stop", "retract", "inject", "estop", "reset")
URGENT = ("stop", "estop")  # never wait behind another command
P_RANGE = (0.05, 0.95)  # the range `retinject ctl start --p` accepts (the daemon checks it against the envelope too)
_FIELDS = {"auth": {"op", "token"}, "command": {"op", "id", "cmd", "p"}, "frame_shown": {"op", "seq"},
           "ping": {"op", "id"}}


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and -2**53 < v < 2**53


def parse(raw) -> tuple[dict | None, str]:
    """Check one client message (``str`` or ``bytes`` as received)."""
    if isinstance(raw, (bytes, bytearray, memoryview)):
        return None, "binary messages are not accepted: send JSON text"
    if not isinstance(raw, str):
        return None, f"unexpected message type {type(raw).__name__}"
    if len(raw.encode("utf-8", "replace")) > MAX_MESSAGE:
        return None, f"message too long (more than {MAX_MESSAGE} bytes)"
    if raw.count("[") + raw.count("{") > 8:
        return None, "message nested too deeply"
    try:
        msg = json.loads(raw)
    except (ValueError, RecursionError):
        return None, "not JSON"
    if not isinstance(msg, dict):
        return None, "expected a JSON object"
    op = msg.get("op")
    if not isinstance(op, str) or op not in _FIELDS:
        return None, f"unknown op {str(op)[:40]!r}; expected one of {', '.join(_FIELDS)}"
    extra = set(msg) - _FIELDS[op]
    if extra:
        return None, f"{op}: unknown field(s) {', '.join(sorted(str(k)[:40] for k in extra))}"
    if op == "auth":
        if not isinstance(msg.get("token"), str) or not 0 < len(msg["token"]) <= 256:
            return None, "auth: token must be a non-empty string"
    elif op == "command":
        if not _int(msg.get("id")):
            return None, "command: id must be an integer"
        cmd = msg.get("cmd")
        if not isinstance(cmd, str) or cmd not in COMMANDS:
            return None, f"command: unknown command {str(cmd)[:40]!r}; expected one of {', '.join(COMMANDS)}"
        if "p" in msg and msg["p"] is not None:
            p = msg["p"]
            if cmd != "start":
                return None, f"command: p goes with start (the target of the insertion it starts), not {cmd}"
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p) \
                    or not P_RANGE[0] <= p <= P_RANGE[1]:
                return None, f"command: p={str(p)[:20]} out of range: expected {P_RANGE[0]} <= p <= {P_RANGE[1]} (0 ILM, 1 RPE)"
    elif op == "frame_shown":
        if not _int(msg.get("seq")):
            return None, "frame_shown: seq must be an integer"
    elif op == "ping":
        if "id" in msg and not _int(msg["id"]):
            return None, "ping: id must be an integer"
    return msg, ""
