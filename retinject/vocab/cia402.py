"""The CANopen vocabulary (CiA 301 communication, CiA 402 drive profile) shared by the master
(``retinject.drivers.can.cia402_master``), its cycle kernel (``retinject.drivers.can.cycle_kernel``), the simulated drive
(``retinject.drivers.can.drive_sim``) and the daemon's fault texts (``retinject.rt.daemon.faultinfo``): every constant
and every table is defined here once, apart from any node (as canopen keeps its vocabulary apart from its nodes).

- CiA 402 power states ``DS402``, their statusword patterns ``SW_PATTERN`` and ``state_of_statusword(sw)``;
  statusword bits ``SW_*``; controlword commands ``CW_*`` and bits; mode ``MODE_CSV``.
- NMT: states ``NMT_*`` (as a heartbeat reports them) with ``NMT_NAMES``, commands ``NMT_CMD_*``.
- COB-ID bases ``COB_*`` of the predefined connection set (function code + node id).
- ``EMCY_CODES`` / ``emcy_text(code)``: the meaning of an EMCY error code (0x603F / 0x1003 use the same codes):
  the specific CiA 301 / CiA 402 (IEC 61800-7-201) entry when there is one, else its class (the high byte, then
  the high nibble), e.g. ``0x8700`` -> "sync controller (the drive lost the master's SYNC)"; ``EMCY_*`` names
  the codes the simulated drives send.
- ``ABORT_*`` SDO abort codes (their CiA 301 texts: ``retinject.drivers.can.sdo_abort``, from the ``canopen``
  package's table, which the vocabulary may not import).
- ``axis_name(i)``: "x", "y", "z" for the axes in ``can.nodes`` order (the Cartesian stage), else "axis <i>".
- ``drive_fact(reason, node, axis, code)``: what the CAN master's latched fault says, in words (the meaning
  of ``code`` depends on the reason: an EMCY code, a statusword, an NMT state, a position step in counts ...).
"""
from __future__ import annotations

from enum import IntEnum

# ---- CiA 402 power state machine ---------------------------------------------------------------------------


class DS402(IntEnum):
    """CiA 402 power states (the drive's state machine; the master's feedback ``state``)."""

    UNKNOWN = 0
    NOT_READY = 1
    SWITCH_ON_DISABLED = 2
    READY_TO_SWITCH_ON = 3
    SWITCHED_ON = 4
    OPERATION_ENABLED = 5
    QUICK_STOP_ACTIVE = 6
    FAULT_REACTION_ACTIVE = 7
    FAULT = 8


#: statusword bits 0-3, 5, 6 per state (bit 4 voltage enabled, bit 9 remote, bit 12 CSV "follows command" apart)
SW_PATTERN = {
    DS402.NOT_READY: 0x0000,
    DS402.SWITCH_ON_DISABLED: 0x0040,
    DS402.READY_TO_SWITCH_ON: 0x0021,
    DS402.SWITCHED_ON: 0x0033,
    DS402.OPERATION_ENABLED: 0x0037,
    DS402.QUICK_STOP_ACTIVE: 0x0017,
    DS402.FAULT_REACTION_ACTIVE: 0x001F,
    DS402.FAULT: 0x0008,
}
SW_REMOTE = 0x0200  # bit 9: controlled over the network
SW_TARGET_REACHED = 0x0400  # bit 10
SW_INTERNAL_LIMIT = 0x0800  # bit 11: internal limit active (software position limit)
SW_FOLLOWS_COMMAND = 0x1000  # bit 12 in CSV: the drive follows the target velocity


def state_of_statusword(sw: int) -> DS402:
    """CiA 402 state encoded in a statusword."""
    m = sw & 0x4F
    if m == 0x00:
        return DS402.NOT_READY
    if m == 0x40:
        return DS402.SWITCH_ON_DISABLED
    if m == 0x0F:
        return DS402.FAULT_REACTION_ACTIVE
    if m == 0x08:
        return DS402.FAULT
    m = sw & 0x6F
    if m == 0x21:
        return DS402.READY_TO_SWITCH_ON
    if m == 0x23:
        return DS402.SWITCHED_ON
    if m == 0x27:
        return DS402.OPERATION_ENABLED
    if m == 0x07:
        return DS402.QUICK_STOP_ACTIVE
    return DS402.UNKNOWN


# controlword commands (CiA 402 table "device control commands") and the bits a drive decodes
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80
CW_BIT_SWITCH_ON, CW_BIT_ENABLE_VOLTAGE, CW_BIT_QUICK_STOP, CW_BIT_ENABLE_OPERATION = 0x01, 0x02, 0x04, 0x08
CW_BIT_FAULT_RESET = 0x80

MODE_CSV = 9  # modes of operation 0x6060: cyclic synchronous velocity
SUPPORTS_CSV = 1 << 8  # 0x6502 supported drive modes: bit 8 = CSV

# ---- CiA 301 NMT and the predefined connection set ---------------------------------------------------------
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0x00, 0x04, 0x05, 0x7F
NMT_NAMES = {NMT_BOOT: "boot-up", NMT_STOPPED: "stopped", NMT_OPERATIONAL: "operational", NMT_PREOP: "pre-operational"}
NMT_CMD_START, NMT_CMD_STOP, NMT_CMD_PREOP, NMT_CMD_RESET_NODE, NMT_CMD_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82

COB_NMT = 0x000
COB_SYNC = 0x080  # also the EMCY base (EMCY of node n: 0x080 + n)
COB_EMCY = 0x080
COB_TPDO1, COB_TPDO2, COB_TPDO3, COB_TPDO4 = 0x180, 0x280, 0x380, 0x480
COB_RPDO1 = 0x200
COB_SDO_TX = 0x580  # server -> client (the drive's answers)
COB_SDO_RX = 0x600  # client -> server (requests to the drive)
COB_HEARTBEAT = 0x700  # NMT error control: boot-up and heartbeat
#: COB-ID bases of what a CANopen device with node id n transmits: EMCY, TPDO1..4, SDO answers, NMT error control
PRODUCED_BASES = (COB_EMCY, COB_TPDO1, COB_TPDO2, COB_TPDO3, COB_TPDO4, COB_SDO_TX, COB_HEARTBEAT)

# ---- SDO abort codes (CiA 301 table 22) ---------------------------------------------------------------------
ABORT_TOGGLE = 0x05030000
ABORT_TIMEOUT = 0x05040000
ABORT_COMMAND = 0x05040001
ABORT_READ_WO = 0x06010001
ABORT_WRITE_RO = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_PARAM_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_NO_SUB = 0x06090011
ABORT_RANGE = 0x06090030
ABORT_HIGH = 0x06090031
ABORT_LOW = 0x06090032
ABORT_GENERAL = 0x08000000

# ---- EMCY (CiA 301 sec. 7.2.7, CiA 402) --------------------------------------------------------------------
EMCY_NO_ERROR = 0x0000
EMCY_HEARTBEAT = 0x8130
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_PDO_LENGTH = 0x8210
EMCY_VELOCITY = 0x8400
EMCY_FOLLOWING = 0x8611
EMCY_POSITION_LIMIT = 0x8612
EMCY_SYNC_LOST = 0x8700

#: EMCY error codes (CiA 301 sec. 7.2.7.1 table 21, CiA 402 / IEC 61800-7-201 annex) with their meaning;
#: the simulated drives (``retinject.drivers.can.drive_sim``) send 0x8130, 0x8140, 0x8210, 0x8400, 0x8611, 0x8612, 0x8700.
EMCY_CODES: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x2100: "current, device input side",
    0x2200: "current inside the device",
    0x2300: "current, device output side",
    0x2310: "continuous over-current",
    0x2320: "short circuit / earth leakage",
    0x2330: "earth leakage",
    0x2340: "short circuit",
    0x3000: "voltage",
    0x3100: "mains voltage",
    0x3110: "mains over-voltage",
    0x3120: "mains under-voltage",
    0x3130: "phase failure",
    0x3200: "voltage inside the device",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3300: "output voltage",
    0x4000: "temperature",
    0x4100: "ambient temperature",
    0x4200: "device temperature",
    0x4210: "excess temperature, device",
    0x4300: "drive temperature",
    0x4310: "excess temperature, drive",
    0x5000: "device hardware",
    0x5100: "supply",
    0x5500: "data storage",
    0x6000: "device software",
    0x6100: "internal software",
    0x6200: "user software",
    0x6300: "data set",
    0x6320: "parameter error",
    0x7000: "additional modules",
    0x7100: "power",
    0x7120: "motor",
    0x7121: "motor blocked",
    0x7300: "sensor",
    0x7305: "incremental sensor 1 fault",
    0x7310: "speed sensor",
    0x7320: "position sensor",
    0x8000: "monitoring",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error (the drive lost the master's heartbeat)",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8300: "torque control",
    0x8311: "excess torque",
    0x8400: "velocity speed controller (target velocity beyond the maximum motor speed 0x6080)",
    0x8500: "position controller",
    0x8600: "positioning controller",
    0x8611: "following error",
    0x8612: "reference limit (software position limit 0x607D)",
    0x8700: "sync controller (the drive lost the master's SYNC)",
    0x8800: "winding controller",
    0x8900: "process data monitoring",
    0x8A00: "control",
    0x9000: "external error",
    0xF000: "additional functions",
    0xFF00: "device specific",
}
_EMCY_CLASSES = {0x0: "error reset / no error", 0x1: "generic error", 0x2: "current", 0x3: "voltage",
                 0x4: "temperature", 0x5: "device hardware", 0x6: "device software", 0x7: "additional modules",
                 0x8: "monitoring", 0x9: "external error", 0xF: "additional functions / device specific"}


def emcy_text(code: int) -> str:
    """Meaning of an EMCY error code (CiA 301 / 402); a code without an entry gets its class."""
    code = int(code) & 0xFFFF
    t = EMCY_CODES.get(code)
    if t is not None:
        return t
    for key in (code & 0xFFF0, code & 0xFF00):
        t = EMCY_CODES.get(key)
        if t is not None:
            return f"{t} (class of 0x{key:04X})"
    return f"{_EMCY_CLASSES.get(code >> 12, 'unknown')} (class)"


def axis_name(axis: int) -> str:
    """Axis ``axis`` (index in ``can.nodes``) of the Cartesian stage: x, y, z."""
    return ("x", "y", "z")[axis] if 0 <= axis < 3 else f"axis {axis}"


def drive_fact(reason: str, node: int, axis: int, code: int) -> str:
    """The CAN master's latched fault in words: which drive, and what ``code`` means for that ``reason``
    (a ``retinject.vocab.states.Reason`` name). '' when no drive fault is latched."""
    if not reason or reason == "NONE":
        return ""
    who = f"node {node} (axis {axis_name(axis)})" if node else "the bus"
    code = int(code)
    if reason == "DRIVE_EMCY":
        what = f"EMCY 0x{code & 0xFFFF:04X} ({emcy_text(code)})"
    elif reason == "DRIVE_FAULT":
        if 0 <= code <= 0x7F and code in NMT_NAMES:
            what = f"heartbeat says NMT {NMT_NAMES[code]} (0x{code:02X}), not operational"
        else:
            what = f"left OPERATION ENABLED: statusword 0x{code & 0xFFFF:04X} ({state_of_statusword(code).name})"
    elif reason == "HEARTBEAT_LOST":
        what = "no heartbeat within can.heartbeat_consumer_ms"
    elif reason == "TPDO_TIMEOUT":
        what = f"no position/velocity TPDO for {code} cycles (can.tpdo_timeout_cycles)"
    elif reason == "POSITION_JUMP":
        what = f"position step of {code} counts between two TPDOs"
    elif reason == "POSITION_LIMIT":
        what = "position beyond robot.axis_travel_mm"
    elif reason == "SPEED_LIMIT":
        what = "axis set-point beyond robot.axis_v_limit"
    elif reason == "BAD_FRAME":
        what = f"malformed frame with COB-ID 0x{code & 0x7FF:03X}"
    elif reason == "CAN_LATENCY":
        what = f"answers {code} ms late, several in a row (can.max_response_ms)"
    elif reason in ("CAN_ERROR", "BUS_OFF"):
        what = f"error frame id 0x{code:08X}" if code else "CAN controller error / failed send"
    else:
        what = f"code 0x{code:X}"
    return f"{who}: {what}"
