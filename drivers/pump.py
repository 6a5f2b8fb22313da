"""Syringe pump driver (pyserial) and a simulated pump that speaks the same protocol.

Protocol family: **New Era Pump Systems "basic mode" RS-232** (NE-300/500/1000/1002X/4000 and the
compatible Syringe Pump Pro / WPI AL-1000 clones), 8N1, 19200 baud by default. A command is
``<address><COMMAND>[ <parameter>]\\r`` (address 0-99, parameter a number of at most four digits plus the
decimal point, or a unit word); every reply is ``STX <2-digit address> <status> [data] ETX`` where the
status letter is ``I`` infusing, ``W`` withdrawing, ``S`` stopped, ``P`` paused, ``T`` timed pause,
``U`` user wait, ``X`` purging, or ``A`` alarm followed by ``?R`` (reset), ``?S`` (motor stalled), ``?T``
(communication timeout), ``?E`` (program error) or ``?O`` (out of range). Errors appear as data: ``?``
(unrecognised command), ``?NA`` (not applicable now), ``?OOR`` (out of range), ``?COM`` (bad packet),
``?IGN`` (ignored). The subset used here:

    DIA <mm>          syringe inner diameter (stopped only)
    RAT <n> UM        infusion rate in ul/min (UM ul/min, MM ml/min, UH ul/h, MH ml/h)
    VOL UL | VOL <n>  volume units, then the volume to dispense (the pump stops when it is reached)
    DIR INF           direction: infuse
    CLD INF           clear the infused-volume counter
    RUN / STP         start / stop
    DIS               dispensed volume: data ``I<infused>W<withdrawn><UL|ML>``

``SyringePump`` is the driver (blocking request/reply; it runs in the daemon, never in the control
process). ``PumpService`` turns the controller's ``pump_cmd`` level into driver calls and the driver's
answers into ``(PumpState, infused_ul)`` for the feedback record; it never raises. ``SimPumpDevice`` is
the pump's firmware model (byte stream in, replies out, infusion over an injected clock) and
``SimPumpSerial`` a pyserial-compatible port object around it (URL ``sim://``); any other URL goes to
``serial.serial_for_url`` (``/dev/ttyUSB0``, ``rfc2217://host:port``, ``loop://`` ...).
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

from retinject.vocab.errors import UserError
from retinject.vocab.records import PumpCmd, PumpState

#: command lines the simulated pump keeps (``SimPumpDevice.commands``)
COMMAND_LOG = 256
STX = b"\x02"
ETX = b"\x03"
_STATUS = {"I": "infusing", "W": "withdrawing", "S": "stopped", "P": "paused", "T": "timed pause",
           "U": "user wait", "X": "purging", "A": "alarm"}
_ALARMS = {"R": "pump was reset (power interrupted)", "S": "motor stalled", "T": "communication timeout",
           "E": "program error", "O": "program out of range"}
_ERRORS = {"?": "unrecognised command", "?NA": "command not applicable now", "?OOR": "value out of range",
           "?COM": "invalid communications packet", "?IGN": "command ignored"}
_RATE_UNITS = {"UM": 1.0, "MM": 1000.0, "UH": 1.0 / 60.0, "MH": 1000.0 / 60.0}  # -> ul/min


class PumpError(UserError):
    """The pump did not answer, answered garbage, reported an alarm or refused a command."""


def ne_number(x: float) -> str:
    """A number as the pump takes it: at most four digits plus a decimal point (e.g. 4.610, 100.0, 1000)."""
    x = float(x)
    if not (x >= 0.0) or x >= 9999.5:
        raise PumpError(f"pump value {x!r} cannot be written with four digits")
    for decimals in (3, 2, 1, 0):
        s = f"{x:.{decimals}f}"
        if len(s.replace(".", "")) <= 4:
            return s
    return f"{x:.0f}"


# ----------------------------------------------------------------------------------------- simulation
class SimPumpDevice:
    """Firmware model of a New Era pump. ``feed(bytes)`` returns the reply bytes; time from ``now_s``."""

    MAX_RATE_UL_MIN = 5000.0  # for the default small syringe

    def __init__(self, now_s=time.monotonic, address: int = 0) -> None:
        self.now_s = now_s
        self.address = int(address)
        self.diameter_mm = 0.0
        self.rate_ul_min = 0.0
        self.volume_target_ul = 0.0
        self.volume_units = "UL"
        self.direction = "INF"
        self.running = False
        self._t_run = 0.0
        self._infused_before = 0.0  # infused up to the last start
        self.alarm = ""  # "" or one of _ALARMS keys
        # the last command lines received (for tests); bounded: the daemon polls the pump for as long as it runs
        self.commands: deque[str] = deque(maxlen=COMMAND_LOG)
        self._buf = b""

    # state
    def infused_ul(self) -> float:
        v = self._infused_before
        if self.running:
            v += self.rate_ul_min * (self.now_s() - self._t_run) / 60.0
            if self.volume_target_ul > 0.0 and v >= self.volume_target_ul:
                v = self.volume_target_ul
                self._infused_before = v
                self.running = False
        return v

    def stall(self) -> None:
        """Simulate a motor stall: the pump stops and reports alarm ?S."""
        self._infused_before = self.infused_ul()
        self.running = False
        self.alarm = "S"

    def _status(self) -> str:
        if self.alarm:
            return "A"
        self.infused_ul()  # updates running when the target is reached
        return "I" if self.running else "S"

    def _reply(self, data: str = "") -> bytes:
        st = self._status()
        if st == "A":
            data = "?" + self.alarm
        return STX + f"{self.address:02d}{st}{data}".encode("ascii") + ETX

    def feed(self, data: bytes) -> bytes:
        """Bytes from the host; the replies to every complete command line."""
        self._buf += data
        out = b""
        while b"\r" in self._buf:
            line, self._buf = self._buf.split(b"\r", 1)
            out += self._handle(line.decode("ascii", "replace").strip())
        return out

    def _handle(self, line: str) -> bytes:
        self.commands.append(line)
        i = 0
        while i < len(line) and line[i].isdigit():
            i += 1
        addr = int(line[:i]) if i else 0
        if addr != self.address:
            return b""  # another pump on the line
        parts = line[i:].split()
        if not parts:
            return self._reply()
        cmd, args = parts[0].upper(), parts[1:]
        if self.alarm:  # in alarm only STP (which clears it) is acted on; everything is answered with the alarm
            if cmd == "STP":
                rep = self._reply()
                self.alarm = ""
                return rep
            return self._reply()
        try:
            if cmd == "DIA":
                if not args:
                    return self._reply(ne_number(self.diameter_mm))
                if self.running:
                    return self._reply("?NA")
                d = float(args[0])
                if not (0.1 <= d <= 50.0):
                    return self._reply("?OOR")
                self.diameter_mm = d
            elif cmd == "RAT":
                if not args:
                    return self._reply(f"{ne_number(self.rate_ul_min)}UM")
                unit = args[1].upper() if len(args) > 1 else "UM"
                if unit not in _RATE_UNITS:
                    return self._reply("?")
                r = float(args[0]) * _RATE_UNITS[unit]
                if not (0.0 < r <= self.MAX_RATE_UL_MIN):
                    return self._reply("?OOR")
                if self.running:  # rate change while running: continue from here
                    self._infused_before = self.infused_ul()
                    self._t_run = self.now_s()
                self.rate_ul_min = r
            elif cmd == "VOL":
                if not args:
                    return self._reply(f"{ne_number(self.volume_target_ul)}UL")
                if args[0].upper() in ("UL", "ML"):
                    self.volume_units = args[0].upper()
                else:
                    v = float(args[0]) * (1000.0 if self.volume_units == "ML" else 1.0)
                    if not (0.0 <= v <= 9999.0):
                        return self._reply("?OOR")
                    self.volume_target_ul = v
            elif cmd == "DIR":
                if not args or args[0].upper() not in ("INF", "WDR"):
                    return self._reply("?")
                self.direction = args[0].upper()
            elif cmd == "CLD":
                if self.running:
                    return self._reply("?NA")
                self._infused_before = 0.0
            elif cmd == "RUN":
                if self.diameter_mm <= 0.0 or self.rate_ul_min <= 0.0 or self.direction != "INF":
                    return self._reply("?NA")
                if not self.running:
                    if self.volume_target_ul > 0.0 and self._infused_before >= self.volume_target_ul:
                        return self._reply()  # target already reached: stays stopped
                    self.running = True
                    self._t_run = self.now_s()
            elif cmd == "STP":
                self._infused_before = self.infused_ul()
                self.running = False
            elif cmd == "DIS":
                v = self.infused_ul()
                return self._reply(f"I{ne_number(v)}W0.000UL")
            else:
                return self._reply("?")
        except ValueError:
            return self._reply("?COM")
        return self._reply()


class SimPumpSerial:
    """pyserial-compatible port object (``write``/``read``/``read_until``/``in_waiting``) for SimPumpDevice."""

    def __init__(self, device: SimPumpDevice | None = None, timeout: float | None = 1.0) -> None:
        self.device = device if device is not None else SimPumpDevice()
        self.timeout = timeout
        self.is_open = True
        self._rx = b""
        self.port = "sim://"

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise PumpError("simulated pump port is closed")
        self._rx += self.device.feed(bytes(data))
        return len(data)

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        out, self._rx = self._rx[:size], self._rx[size:]
        return out

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        i = self._rx.find(expected)
        if i < 0:
            out, self._rx = self._rx, b""  # a real port would wait for the timeout here
            return out
        out, self._rx = self._rx[: i + len(expected)], self._rx[i + len(expected):]
        return out

    def reset_input_buffer(self) -> None:
        self._rx = b""

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False


def open_port(url: str, baudrate: int = 19200, timeout_s: float = 2.0, now_s=time.monotonic):
    """``sim://`` -> SimPumpSerial (clock ``now_s``); anything else -> ``serial.serial_for_url`` (8N1)."""
    if url.startswith("sim://"):
        return SimPumpSerial(SimPumpDevice(now_s=now_s), timeout=timeout_s)
    import serial

    try:
        return serial.serial_for_url(url, baudrate=baudrate, bytesize=8, parity="N", stopbits=1, timeout=timeout_s)
    except (serial.SerialException, ValueError, OSError) as e:
        raise PumpError(f"cannot open pump port {url!r}: {e}") from None


# ----------------------------------------------------------------------------------------- driver
@dataclass
class PumpStatus:
    state: PumpState
    infused_ul: float
    status: str  # the pump's status word (infusing, stopped, alarm ...)
    alarm: str = ""  # alarm text ("" none)


class SyringePump:
    """New Era basic-mode driver over any pyserial-like ``port`` (see module docstring)."""

    def __init__(self, port, address: int = 0, timeout_s: float = 2.0) -> None:
        if not (0 <= int(address) <= 99):
            raise PumpError(f"pump address {address!r} must be 0..99")
        self.port = port
        self.address = int(address)
        self.timeout_s = float(timeout_s)
        self.target_ul = 0.0

    @classmethod
    def from_config(cls, cfg, now_s=time.monotonic) -> "SyringePump":
        p = cfg.pump
        return cls(open_port(p.url, p.baudrate, p.timeout_s, now_s), p.address, p.timeout_s)

    def command(self, text: str) -> tuple[str, str]:
        """Send one command; (status letter, data). PumpError on no/garbled reply, alarm or refusal."""
        line = f"{self.address}{text}\r".encode("ascii")
        try:
            self.port.reset_input_buffer()
            self.port.write(line)
            reply = self.port.read_until(ETX)
        except PumpError:
            raise
        except Exception as e:  # serial.SerialException, OSError from the port
            raise PumpError(f"pump port error on {text!r}: {e}") from None
        if not reply:
            raise PumpError(f"pump did not answer {text!r} within {self.timeout_s:g} s")
        start = reply.rfind(STX)
        if start < 0 or not reply.endswith(ETX) or len(reply) < start + 5:
            raise PumpError(f"pump answered {text!r} with a garbled reply {reply!r}")
        body = reply[start + 1: -1].decode("ascii", "replace")
        addr, status, data = body[:2], body[2], body[3:]
        if not addr.isdigit() or int(addr) != self.address:
            raise PumpError(f"reply from pump address {addr!r}, expected {self.address:02d}")
        if status not in _STATUS:
            raise PumpError(f"pump answered {text!r} with unknown status {status!r}")
        if status == "A":
            raise PumpError(f"pump alarm: {_ALARMS.get(data[1:2], data)}")
        if data.startswith("?"):
            raise PumpError(f"pump refused {text!r}: {_ERRORS.get(data, data)}")
        return status, data

    def configure(self, diameter_mm: float, rate_ul_min: float, volume_ul: float) -> None:
        """Stop, then set syringe diameter (mm), infusion rate (ul/min) and volume (ul); clear the counter."""
        self.command("STP")
        self.command(f"DIA {ne_number(diameter_mm)}")
        self.command(f"RAT {ne_number(rate_ul_min)} UM")
        self.command("VOL UL")
        self.command(f"VOL {ne_number(volume_ul)}")
        self.command("DIR INF")
        self.command("CLD INF")
        self.target_ul = float(volume_ul)

    def start(self) -> None:
        self.command("RUN")

    def stop(self) -> None:
        self.command("STP")

    @staticmethod
    def _parse_dis(data: str) -> float:
        try:
            i = data.index("I")
            w = data.index("W")
            v = float(data[i + 1: w])
        except ValueError:
            raise PumpError(f"pump DIS reply {data!r} is not I<volume>W<volume><units>") from None
        return v * (1000.0 if data.endswith("ML") else 1.0)

    def infused_ul(self) -> float:
        """Volume infused since the last configure (ul)."""
        return self._parse_dis(self.command("DIS")[1])

    def status(self) -> PumpStatus:
        """One DIS round trip: state (INFUSING / DONE / IDLE, FAULT on an alarm) and infused volume."""
        try:
            st, data = self.command("DIS")
        except PumpError as e:
            if "alarm" in str(e):
                return PumpStatus(PumpState.FAULT, float("nan"), "alarm", str(e))
            raise
        vol = self._parse_dis(data)
        if st == "I":
            state = PumpState.INFUSING
        elif self.target_ul > 0 and vol >= self.target_ul * (1 - 1e-3):
            state = PumpState.DONE
        else:
            state = PumpState.IDLE
        return PumpStatus(state, vol, _STATUS[st])

    def close(self) -> None:
        try:
            self.command("STP")
        except PumpError:
            pass
        try:
            self.port.close()
        except Exception:
            pass


class PumpService:
    """Daemon side: follow the controller's ``pump_cmd`` level, report (PumpState, infused_ul). Never raises.

    ``configure()`` once before an insertion; ``service(pump_cmd)`` every few tens of ms outside the
    control process. A PumpError latches FAULT with its message in ``error``.
    """

    def __init__(self, pump: SyringePump, diameter_mm: float, rate_ul_min: float, volume_ul: float) -> None:
        self.pump = pump
        self.diameter_mm, self.rate_ul_min, self.volume_ul = diameter_mm, rate_ul_min, volume_ul
        self.state = PumpState.UNKNOWN
        self.infused = 0.0
        self.error = ""
        self._started = False

    @classmethod
    def from_config(cls, cfg, now_s=time.monotonic) -> "PumpService":
        p = cfg.pump
        return cls(SyringePump.from_config(cfg, now_s), p.syringe_diameter_mm, p.rate_ul_min, p.volume_ul)

    def configure(self) -> PumpState:
        try:
            self.pump.configure(self.diameter_mm, self.rate_ul_min, self.volume_ul)
            self.state = PumpState.IDLE
            self._started = False
        except PumpError as e:
            self._fail(e)
        return self.state

    def _fail(self, e: Exception) -> None:
        self.state = PumpState.FAULT
        self.error = str(e)

    def service(self, pump_cmd: int) -> tuple[PumpState, float]:
        if self.state == PumpState.FAULT:
            if pump_cmd == PumpCmd.STOP:
                try:
                    self.pump.stop()
                except PumpError:
                    pass
            return self.state, self.infused
        if self.state == PumpState.UNKNOWN:
            return self.state, self.infused
        try:
            if pump_cmd == PumpCmd.INFUSE and not self._started:
                self.pump.start()
                self._started = True
            elif pump_cmd == PumpCmd.STOP and self.state == PumpState.INFUSING:
                self.pump.stop()
            st = self.pump.status()
            self.state, self.infused = st.state, st.infused_ul
            if st.state == PumpState.FAULT:
                self.error = st.alarm
        except PumpError as e:
            self._fail(e)
        return self.state, self.infused
