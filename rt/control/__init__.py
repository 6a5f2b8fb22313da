"""Control: velocity law, safety envelope, supervisor, Ruckig smoothing, latency compensation.

``Controller`` (``retinject.rt.control.controller``) is the one object the control process uses; the records it
reads and writes are in ``retinject.vocab.records``.
"""
from .controller import Controller
from retinject.vocab.records import COMMAND_DTYPE, FEEDBACK_DTYPE, PumpCmd, PumpState, empty_command, empty_feedback

__all__ = ["Controller", "COMMAND_DTYPE", "FEEDBACK_DTYPE", "PumpCmd", "PumpState", "empty_command", "empty_feedback"]
