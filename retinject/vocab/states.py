"""Supervisor states, operator commands, stop/fault reasons and command refusals: small integers that go through shared
memory and telemetry. Names are what the operator and the logs see."""
from __future__ import annotations

from enum import IntEnum


class State(IntEnum):
    INIT = 0  # drives not yet enabled
    IDLE = 1  # drives enabled, holding still, waiting for 'start'
    APPROACH = 2  # tip above the ILM, advancing at v_max
    INSERT = 3  # inside the retina, slowing down on the target layer
    PAUSED = 4  # operator pause: holding position
    HOLD = 5  # arrived at the target layer, holding while tissue settles
    INJECT = 6  # pump infusing, position held
    INJECTED = 7  # injection finished, waiting for the operator to retract
    RETRACT = 8  # backing out along the needle axis
    DONE = 9  # retracted, stopped
    STOPPING = 10  # controlled jerk-limited stop in progress (after a stop command or a fault)
    FAULT = 11  # stopped after a fault; needs operator acknowledgement/retract
    ESTOP = 12  # quick stop issued on the drives
    STOPPED = 13  # a controlled stop finished and nothing failed (operator stop, signal, time limit): at rest
    HOMING = 14  # after an operator reset: back to the start pose (out of the tissue), then INIT for a new insertion


class Command(IntEnum):
    NONE = 0
    START = 1
    PAUSE = 2
    RESUME = 3
    STOP = 4
    RETRACT = 5
    ESTOP = 6
    INJECT = 7  # start the injection manually (when auto-inject is off)
    RESET = 8  # end this insertion: (drives fault-reset and re-enabled if needed) back to the start pose, new insertion


class Reason(IntEnum):
    NONE = 0
    OPERATOR_START = 1
    OPERATOR_PAUSE = 2
    OPERATOR_RESUME = 3
    OPERATOR_STOP = 4
    OPERATOR_RETRACT = 5
    OPERATOR_ESTOP = 6
    ILM_CONTACT = 10  # tip reached the ILM: APPROACH -> INSERT
    TARGET_REACHED = 11
    HOLD_SETTLED = 12
    INJECTION_DONE = 13
    RETRACT_DONE = 14
    STOPPED = 15
    # faults (>= 32)
    ESTIMATE_STALE = 32
    ESTIMATE_INVALID = 33
    NO_NEEDLE = 34
    NO_LAYERS = 35
    MAX_REL_DEPTH = 36
    RPE_PROXIMITY = 37
    MAX_INSERTION = 38
    SPEED_LIMIT = 39
    RUCKIG_ERROR = 40
    DRIVE_FAULT = 41
    DRIVE_EMCY = 42
    HEARTBEAT_LOST = 43
    TPDO_TIMEOUT = 44
    CAN_ERROR = 45
    BUS_OFF = 46
    OVERRUN = 47
    SIGNAL = 48
    PERCEPTION_DEAD = 49
    POSITION_JUMP = 50
    EYE_JUMP = 51
    PUMP_FAULT = 52
    TELEMETRY_FAULT = 53
    WATCHDOG = 54
    BAD_FRAME = 55
    POSITION_LIMIT = 56
    CAN_LATENCY = 57  # a drive's answers steadily later than can.max_response_ms (delayed frames)
    FOLLOWING_ERROR = 58  # driver: an axis's measured position does not follow its commanded velocity
    MOTION_MISMATCH = 59  # controller: the measured needle travel does not follow the commanded insertion
    MOTION_UNCERTAIN = 60  # motion compensation: the retina motion prediction's uncertainty beyond safety.max_motion_sigma_um
    IMAGE_NOT_FOLLOWING = 61  # controller: the needle tip in the B5-scans did not move as the robot moved it (a frozen image)
    # non-fault reasons added after the first release (values below 32 that were free)
    OPERATOR_INJECT = 16  # operator started the injection (control.auto_inject off)
    DRIVES_READY = 17  # drives enabled: INIT -> IDLE
    AUTO_RETRACT = 18  # retract started automatically after the injection (control.auto_retract)
    # controlled stops that are not faults (they end in STOPPED, not FAULT)
    SIGNAL_STOP = 19  # SIGTERM / SIGINT to the daemon (or SIGTERM to the control process itself)
    MAX_DURATION = 20  # the run reached daemon.max_duration_s
    BENCH_DONE = 21  # a benchmark run's measuring time is over
    SHUTDOWN = 22  # the daemon asked the control process to exit while the needle moved
    OPERATOR_RESET = 23  # operator reset: DONE/FAULT/ESTOP/IDLE -> HOMING
    HOMED = 24  # back at the start pose: HOMING -> INIT (waits for the next insertion to be armed)

    @property
    def is_fault(self) -> bool:
        return self >= 32


class Refusal(IntEnum):
    """Why the controller refused an operator command (its acknowledgement to the daemon)."""

    NONE = 0
    WRONG_STATE = 1  # the command is not accepted in the current state (retinject.rt.control.supervisor.COMMAND_FROM)
    DRIVES_NOT_READY = 2  # the drives are not enabled / their feedback is not valid
    NO_FRESH_ESTIMATE = 3  # start needs a fresh valid estimate (a first B5-scan within the age limit)
    TRANSITION = 4  # the transition table refused the jump
    SUPERSEDED = 5  # a stop from the daemon itself (signal, shutdown) took the command's place in that cycle
