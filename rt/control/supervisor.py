"""Supervisor state machine: explicit states, the allowed transitions, a reason for each one.

Operator commands are accepted only in the states listed in ``COMMAND_FROM``; anything else is refused
(and recorded by the controller). Automatic transitions (ILM contact, target reached, hold settled,
injection done, retract done, stop finished, faults) go through ``Supervisor.go`` too, which checks
them against ``ALLOWED`` so an illegal jump is impossible (it is refused and counted, never raised).
FAULT/STOPPING/ESTOP are reachable from every state. A stop ends in FAULT when its reason is a fault
(``Reason.is_fault``), else in STOPPED (operator stop, signal, time limit: nothing failed).
"""
from __future__ import annotations

from retinject.vocab.states import Command, Reason, State

S = State

#: operator command -> states in which it is accepted
COMMAND_FROM: dict[int, frozenset] = {
    Command.START: frozenset({S.IDLE}),
    Command.PAUSE: frozenset({S.APPROACH, S.INSERT, S.HOLD}),
    Command.RESUME: frozenset({S.PAUSED}),
    Command.STOP: frozenset({S.APPROACH, S.INSERT, S.PAUSED, S.HOLD, S.INJECT, S.INJECTED, S.RETRACT, S.HOMING}),
    Command.RETRACT: frozenset({S.APPROACH, S.INSERT, S.PAUSED, S.HOLD, S.INJECTED, S.FAULT, S.STOPPED}),
    Command.ESTOP: frozenset(s for s in State if s != S.ESTOP),
    Command.INJECT: frozenset({S.HOLD}),
    # a new insertion; the controller also refuses it while the needle may be in the tissue
    Command.RESET: frozenset({S.IDLE, S.DONE, S.FAULT, S.ESTOP, S.STOPPED}),
}

_ALL = frozenset(State)

#: state -> states it may go to (besides STOPPING/FAULT/ESTOP, which are always allowed)
ALLOWED: dict[int, frozenset] = {
    S.INIT: frozenset({S.IDLE}),
    S.IDLE: frozenset({S.APPROACH, S.HOMING}),
    S.APPROACH: frozenset({S.INSERT, S.HOLD, S.PAUSED, S.RETRACT}),  # HOLD: fixed point reached
    S.INSERT: frozenset({S.HOLD, S.PAUSED, S.RETRACT}),
    S.PAUSED: frozenset({S.APPROACH, S.INSERT, S.HOLD, S.RETRACT}),
    S.HOLD: frozenset({S.INJECT, S.PAUSED, S.RETRACT}),
    S.INJECT: frozenset({S.INJECTED}),
    S.INJECTED: frozenset({S.RETRACT}),
    S.RETRACT: frozenset({S.DONE}),
    S.DONE: frozenset({S.HOMING}),
    S.STOPPING: frozenset({S.STOPPED}),  # a controlled stop that was not a fault ends in STOPPED
    S.FAULT: frozenset({S.RETRACT, S.HOMING}),
    S.ESTOP: frozenset({S.HOMING}),
    S.STOPPED: frozenset({S.RETRACT, S.HOMING}),
    S.HOMING: frozenset({S.INIT}),
}
_ALWAYS = frozenset({S.STOPPING, S.FAULT, S.ESTOP})

#: states in which the needle moves on the image (estimate rules of the envelope apply)
IMAGE_GUIDED = frozenset({S.APPROACH, S.INSERT, S.HOLD, S.INJECT, S.INJECTED})
#: states in which the needle is (possibly) in the tissue and the depth rules apply
IN_TISSUE = frozenset({S.APPROACH, S.INSERT, S.PAUSED, S.HOLD, S.INJECT, S.INJECTED})


def command_allowed(state: int, cmd: int) -> bool:
    """True when the operator command ``cmd`` is accepted in ``state`` (Command.NONE: False)."""
    allowed = COMMAND_FROM.get(cmd)
    return allowed is not None and state in allowed


def transition_allowed(src: int, dst: int) -> bool:
    if dst == S.ESTOP:
        return src != S.ESTOP
    if dst in _ALWAYS:
        return src not in (S.ESTOP, S.DONE) and not (src == S.FAULT and dst == S.FAULT)
    return dst in ALLOWED.get(src, ())


class Supervisor:
    """Current state, the reason of the last transition and when it happened (ns)."""

    def __init__(self) -> None:
        self.state = int(S.INIT)
        self.reason = int(Reason.NONE)
        self.since_ns = 0
        self.transitions = 0
        self.illegal = 0  # automatic transitions refused by the table (a bug if ever > 0)

    def reset(self, now_ns: int) -> None:
        self.state = int(S.INIT)
        self.reason = int(Reason.NONE)
        self.since_ns = now_ns
        self.transitions = 0
        self.illegal = 0

    def go(self, dst: int, reason: int, now_ns: int) -> bool:
        """Transition to ``dst`` with ``reason`` if the table allows it; returns whether it happened."""
        if not transition_allowed(self.state, dst):
            self.illegal += 1
            return False
        self.state = int(dst)
        self.reason = int(reason)
        self.since_ns = now_ns
        self.transitions += 1
        return True
