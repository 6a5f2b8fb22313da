"""The daemon's side of operator commands: one command at a time to the control process, each answered with
the controller's own verdict (accepted, or refused and why), never a blind "ok".

The parent writes ``(seq, cmd, reason)`` into the ``opcmd`` slot; the control process applies it in its next
cycle and writes ``(seq, accepted, refusal, state before/after)`` into ``opack`` (``retinject.rt.daemon.channels``).
Commands are queued (at most ``max_queued``) and sent one after the other, so that none overwrites another
in the single slot before the controller has read it. ``stop`` and ``estop`` never wait: they are sent at
once; a command they overtake before the controller read it is answered ``superseded``. A command without an
acknowledgement within ``ack_timeout_s`` (the control process is gone or hung) is answered with that.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from retinject.rt.control.supervisor import COMMAND_FROM
from retinject.rt.daemon.channels import OPACK_DTYPE, OPCMD_DTYPE
from retinject.vocab.states import Command, Reason, Refusal, State

URGENT = (int(Command.STOP), int(Command.ESTOP))


def _name(enum, v: int) -> str:
    return enum(v).name if v in enum._value2member_map_ else str(v)


@dataclass
class CommandItem:
    """One command on its way; ``result`` is the reply dict once known (``ok`` True/False)."""

    cmd: int
    reason: int = 0
    origin: str = "operator"
    seq: int = 0
    t_sent: float = 0.0
    result: dict | None = None
    extra: dict = field(default_factory=dict)
    p: float = math.nan  # a START's target relative depth for this insertion (NaN: keep)


def refusal_text(cmd: int, refusal: int, state: int) -> str:
    """The operator's one line for a refused command."""
    c, st = _name(Command, cmd).lower(), _name(State, state)
    if refusal == Refusal.WRONG_STATE:
        ok_in = sorted(s.name for s in COMMAND_FROM.get(cmd, ()))
        return f"{c} refused: not accepted in {st} (accepted in {', '.join(ok_in) or 'no state'})"
    if refusal == Refusal.DRIVES_NOT_READY:
        return f"{c} refused in {st}: the drives are not ready (not enabled, or their feedback is not valid)"
    if refusal == Refusal.NO_FRESH_ESTIMATE:
        return (f"{c} refused in {st}: no fresh valid estimate yet (the first usable B5-scan must be younger than "
                "safety.max_estimate_age_frames frame periods)")
    if refusal == Refusal.SUPERSEDED:
        return f"{c} not applied: a stop overtook it before the controller read it"
    if refusal == Refusal.TRANSITION:
        return f"{c} refused in {st}: the transition table does not allow it now"
    return f"{c} refused in {st} ({_name(Refusal, refusal)})"


class CommandLink:
    """Queue + acknowledgements over the ``opcmd``/``opack`` slots. ``on_result(item)`` is called once per
    command when its verdict is known (the daemon records it as an event)."""

    def __init__(self, opcmd_slot, opack_slot, *, ack_timeout_s: float = 1.0, max_queued: int = 8,
                 on_result: Callable[[CommandItem], None] | None = None, clock=time.monotonic) -> None:
        self._slot = opcmd_slot
        self._ack_slot = opack_slot
        self._rec = np.zeros((), OPCMD_DTYPE)
        self._ack = np.zeros((), OPACK_DTYPE)
        self._ack_ver = 0
        self.ack_timeout_s = float(ack_timeout_s)
        self.max_queued = int(max_queued)
        self.on_result = on_result
        self._clock = clock
        self.seq = 0
        self.queue: deque[CommandItem] = deque()
        self.inflight: list[CommandItem] = []
        self.last_refused: dict | None = None
        self.counts = {"sent": 0, "accepted": 0, "refused": 0, "superseded": 0, "busy": 0, "no_ack": 0}

    def submit(self, cmd: int, reason: int = 0, origin: str = "operator", p: float = math.nan) -> CommandItem:
        """Queue (or, for stop/estop, send at once) ``cmd``; returns the item (its ``result`` may already be set)."""
        it = CommandItem(int(cmd), int(reason), origin, p=float(p))
        if it.cmd in URGENT:
            self.service()  # take any verdict already there first
            self._send(it)
        elif len(self.queue) >= self.max_queued:
            self.counts["busy"] += 1
            self._resolve(it, {"ok": False, "accepted": False, "refusal": "BUSY",
                               "error": f"{_name(Command, it.cmd).lower()} refused: {len(self.queue)} commands already "
                                        "waiting for the controller"})
        else:
            self.queue.append(it)
        self.service()
        return it

    def service(self) -> None:
        """Read the newest acknowledgement, time out lost ones, send the next queued command."""
        v = self._ack_slot.version()
        if v != self._ack_ver and self._ack_slot.read(self._ack) > 0:
            self._ack_ver = v
            self._acknowledged(self._ack)
        now = self._clock()
        for it in list(self.inflight):
            if now - it.t_sent > self.ack_timeout_s:
                self.inflight.remove(it)
                self.counts["no_ack"] += 1
                self._resolve(it, {"ok": False, "accepted": False, "refusal": "NO_ACK",
                                   "error": f"{_name(Command, it.cmd).lower()}: no answer from the control process "
                                            f"within {self.ack_timeout_s:g} s (is it running?)"})
        if not self.inflight and self.queue:
            self._send(self.queue.popleft())

    def _send(self, it: CommandItem) -> None:
        self.seq += 1
        it.seq = self.seq
        it.t_sent = self._clock()
        r = self._rec
        r["seq"] = it.seq
        r["cmd"] = it.cmd
        r["reason"] = it.reason
        r["p"] = it.p
        r["t_ns"] = time.monotonic_ns()
        self._slot.write(r)
        self.inflight.append(it)
        self.counts["sent"] += 1

    def _acknowledged(self, ack) -> None:
        seq = int(ack["seq"])
        prev = {k[5:]: ack[k] for k in ack.dtype.names if k.startswith("prev_")}
        for it in sorted(self.inflight, key=lambda x: x.seq):
            if it.seq > seq:
                continue
            self.inflight.remove(it)
            a = ack if it.seq == seq else (prev if it.seq == int(prev["seq"]) else None)
            if a is None:  # overwritten in the slot before the controller read it (or its verdict was overwritten)
                self.counts["superseded"] += 1
                self._resolve(it, {"ok": False, "accepted": False, "refusal": "SUPERSEDED",
                                   "error": refusal_text(it.cmd, int(Refusal.SUPERSEDED), int(ack["state_before"]))})
                continue
            before, after = int(a["state_before"]), int(a["state"])
            if int(a["accepted"]):
                self.counts["accepted"] += 1
                self._resolve(it, {"ok": True, "accepted": True, "from_state": _name(State, before),
                                   "state": _name(State, after), "reason": _name(Reason, int(a["reason"]))})
            else:
                self.counts["refused"] += 1
                ref = int(a["refusal"])
                res = {"ok": False, "accepted": False, "refusal": _name(Refusal, ref), "state": _name(State, after),
                       "error": refusal_text(it.cmd, ref, before)}
                self.last_refused = {"cmd": _name(Command, it.cmd), "refusal": res["refusal"], "state": _name(State, before),
                                     "error": res["error"], "t_ns": int(a["t_ns"])}
                self._resolve(it, res)

    def _resolve(self, it: CommandItem, res: dict) -> None:
        it.result = res
        if self.on_result is not None:
            self.on_result(it)
