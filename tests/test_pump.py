"""Syringe pump: New Era protocol over the simulated pump and over a real pyserial port (a pty)."""
import os
import threading

import pytest
import serial

from retinject.drivers.pump import (PumpError, PumpService, SimPumpDevice, SimPumpSerial, SyringePump, ne_number, open_port)
from retinject.vocab.errors import UserError
from retinject.vocab.records import PumpCmd, PumpState


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def sim(addr=0):
    clk = Clock()
    dev = SimPumpDevice(now_s=clk, address=addr)
    return SyringePump(SimPumpSerial(dev), address=addr), dev, clk


def test_numbers_have_at_most_four_digits():
    assert ne_number(4.61) == "4.610" and ne_number(100) == "100.0" and ne_number(1000) == "1000"
    assert ne_number(0.1) == "0.100" and ne_number(12.345) == "12.35"
    for bad in (-1.0, 10000.0, float("nan")):
        with pytest.raises(PumpError, match="four digits"):
            ne_number(bad)


def test_configure_and_infuse_volume_at_rate():
    pump, dev, clk = sim()
    pump.configure(4.61, 1000.0, 100.0)  # paper: 0.1 ml at 1 ml/min
    assert list(dev.commands) == ["0STP", "0DIA 4.610", "0RAT 1000 UM", "0VOL UL", "0VOL 100.0", "0DIR INF", "0CLD INF"]
    assert dev.diameter_mm == 4.61 and dev.rate_ul_min == 1000.0 and dev.volume_target_ul == 100.0
    pump.start()
    clk.t = 3.0
    st = pump.status()
    assert st.state == PumpState.INFUSING and st.infused_ul == pytest.approx(50.0)
    clk.t = 7.0
    st = pump.status()
    assert st.state == PumpState.DONE and st.infused_ul == pytest.approx(100.0)


def test_service_follows_pump_cmd_level():
    pump, dev, clk = sim()
    svc = PumpService(pump, 4.61, 600.0, 10.0)
    assert svc.service(PumpCmd.INFUSE) == (PumpState.UNKNOWN, 0.0)  # not configured: does nothing
    assert svc.configure() == PumpState.IDLE
    assert svc.service(PumpCmd.NONE)[0] == PumpState.IDLE
    assert svc.service(PumpCmd.INFUSE)[0] == PumpState.INFUSING
    clk.t = 0.5
    st, vol = svc.service(PumpCmd.INFUSE)
    assert st == PumpState.INFUSING and vol == pytest.approx(5.0)
    assert dev.commands.count("0RUN") == 1  # started once, not every call
    st, vol = svc.service(PumpCmd.STOP)
    assert st == PumpState.IDLE and not dev.running
    clk.t = 5.0
    assert svc.service(PumpCmd.NONE)[1] == pytest.approx(5.0)  # stopped: no more volume


def test_stall_alarm_latches_fault():
    pump, dev, clk = sim()
    svc = PumpService(pump, 4.61, 1000.0, 100.0)
    svc.configure()
    svc.service(PumpCmd.INFUSE)
    clk.t = 1.0
    dev.stall()
    st, _ = svc.service(PumpCmd.INFUSE)
    assert st == PumpState.FAULT and "stalled" in svc.error
    assert svc.service(PumpCmd.STOP)[0] == PumpState.FAULT  # latched


def test_refusals_and_garbage_are_clear_errors():
    pump, dev, clk = sim()
    with pytest.raises(PumpError, match="out of range"):
        pump.command("DIA 99")
    with pytest.raises(PumpError, match="unrecognised"):
        pump.command("FOO")
    pump.configure(4.61, 100.0, 10.0)
    pump.start()
    with pytest.raises(PumpError, match="not applicable"):
        pump.command("DIA 3")  # diameter cannot change while running
    assert issubclass(PumpError, UserError)

    class Garbled(SimPumpSerial):
        def read_until(self, expected=b"\n", size=None):
            super().read_until(expected, size)
            return self.reply

    g = Garbled(SimPumpDevice())
    g.reply = b"\x02XX\x03"
    with pytest.raises(PumpError, match="garbled"):
        SyringePump(g).command("DIS")
    g.reply = b"\x0207S\x03"
    with pytest.raises(PumpError, match="address '07'"):
        SyringePump(g).command("DIS")
    g.reply = b"\x0200Q\x03"
    with pytest.raises(PumpError, match="unknown status"):
        SyringePump(g).command("DIS")
    g.reply = b"\x0200SI1x0W0UL\x03"
    with pytest.raises(PumpError, match="not I<volume>"):
        SyringePump(g).infused_ul()

    class Silent(SimPumpSerial):
        def read_until(self, expected=b"\n", size=None):
            return b""

    with pytest.raises(PumpError, match="did not answer"):
        SyringePump(Silent(SimPumpDevice()), timeout_s=0.1).command("DIS")
    svc = PumpService(SyringePump(Silent(SimPumpDevice())), 4.61, 100.0, 10.0)
    assert svc.configure() == PumpState.FAULT and "did not answer" in svc.error


def test_other_address_is_ignored_and_bad_address_rejected():
    pump, dev, clk = sim(addr=3)
    assert pump.command("DIS")[0] == "S"
    assert dev.commands[-1] == "3DIS"
    assert SimPumpDevice(address=1).feed(b"0DIS\r") == b""  # addressed to another pump: no reply
    with pytest.raises(PumpError, match="0..99"):
        SyringePump(SimPumpSerial(), address=100)


def test_open_port_errors_are_pump_errors():
    with pytest.raises(PumpError, match="cannot open pump port"):
        open_port("/dev/does-not-exist-pump", 19200, 0.1)
    with pytest.raises(PumpError, match="cannot open pump port"):
        open_port("nosuchscheme://x")
    assert isinstance(open_port("sim://"), SimPumpSerial)


def test_over_a_real_serial_port():
    """The driver through pyserial on a pseudo-terminal, the simulated pump firmware on the other side."""
    master, slave = os.openpty()
    name = os.ttyname(slave)
    dev = SimPumpDevice(now_s=Clock())
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            import select

            r, _, _ = select.select([master], [], [], 0.05)
            if r:
                data = os.read(master, 256)
                rep = dev.feed(data)
                if rep:
                    os.write(master, rep)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        port = open_port(name, 19200, 1.0)
        assert isinstance(port, serial.Serial)
        pump = SyringePump(port, timeout_s=1.0)
        pump.configure(4.61, 1000.0, 100.0)
        pump.start()
        dev.now_s.t = 1.2
        st = pump.status()
        assert st.state == PumpState.INFUSING and st.infused_ul == pytest.approx(20.0)
        pump.close()
        assert dev.commands[-1] == "0STP"
    finally:
        stop.set()
        th.join(1.0)
        os.close(master)
        os.close(slave)


def test_the_simulated_pump_keeps_a_bounded_command_log():
    """The daemon polls the pump for as long as it runs (a soak: hours): the simulated device keeps the last
    ``COMMAND_LOG`` lines, not all of them (it grew the daemon's RSS by ~2.7 MB/h)."""
    from retinject.drivers.pump import COMMAND_LOG

    dev = SimPumpDevice()
    for i in range(3 * COMMAND_LOG):
        dev.feed(f"0VOL {i}\r".encode())
    assert len(dev.commands) == COMMAND_LOG and dev.commands[-1] == f"0VOL {3 * COMMAND_LOG - 1}"
