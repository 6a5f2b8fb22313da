"""Fault messages an operator can act on (issue 14): the CiA 301/402 vocabulary, the CAN master's latched fault
in words, and the daemon's fault facts (node, axis, code and meaning, reason, the state it hit)."""
from __future__ import annotations

import numpy as np
import pytest

from retinject.drivers.can.sdo_abort import abort_description, sdo_abort_text
from retinject.vocab.cia402 import axis_name, drive_fact, emcy_text
from retinject.drivers.can.drive_sim import DriveSimRunner, SimDrive
from retinject.drivers.can.localbus import LocalBus
from retinject.rt.daemon import faultinfo
from retinject.rt.daemon.channels import FAULT_DTYPE


@pytest.mark.parametrize("code, words", [(0x8700, "SYNC"), (0x8130, "heartbeat"), (0x8611, "following error"),
                                         (0x5530, "data storage"), (0x2310, "over-current"), (0x0000, "no error"),
                                         (0x7FFF, "additional modules"), (0xABCD, "unknown")])
def test_every_emcy_code_has_a_meaning_specific_or_its_class(code, words):
    assert words in emcy_text(code)


def test_sdo_abort_texts_come_from_one_table_and_unknown_codes_say_so():
    from retinject.drivers.can import sdo_client

    assert sdo_abort_text(0x06020000) == "Object does not exist"
    assert abort_description(0x06090011) == "SDO abort 0x06090011 (Subindex does not exist)"
    assert sdo_client.abort_description is abort_description  # the master's SDO client uses the same table
    assert sdo_abort_text(0x12345678) == "unknown abort code"
    assert axis_name(0) == "x" and axis_name(2) == "z" and axis_name(5) == "axis 5"


def test_drive_fact_names_the_node_axis_and_what_the_code_means():
    assert drive_fact("DRIVE_EMCY", 1, 0, 0x8700) == "node 1 (axis x): EMCY 0x8700 (sync controller (the drive lost the master's SYNC))"
    assert "statusword 0x0008 (FAULT)" in drive_fact("DRIVE_FAULT", 2, 1, 0x0008)
    assert "NMT pre-operational" in drive_fact("DRIVE_FAULT", 3, 2, 0x7F)
    assert drive_fact("BUS_OFF", 0, -1, 0).startswith("the bus:")
    assert drive_fact("NONE", 0, -1, 0) == ""


def test_fault_facts_and_message_for_a_drive_fault_and_a_controller_fault():
    rec = np.zeros((), FAULT_DTYPE)
    rec["reason"], rec["state"], rec["drive_reason"] = 42, 3, 42  # DRIVE_EMCY in INSERT
    rec["node"], rec["axis"], rec["code"] = 2, 1, 0x5530
    rec["emcy"][1] = 0x5530
    f = faultinfo.facts(rec, [1, 2, 3])
    assert f["reason"] == "DRIVE_EMCY" and f["state"] == "INSERT"
    assert f["drive"]["node"] == 2 and f["drive"]["axis"] == "y" and f["drive"]["code_hex"] == "0x5530"
    assert f["emcy"] == {"2": "0x5530 data storage (class of 0x5500)"}
    assert faultinfo.message(f) == "in INSERT: node 2 (axis y): EMCY 0x5530 (data storage (class of 0x5500))"
    rec2 = np.zeros((), FAULT_DTYPE)
    rec2["reason"], rec2["state"] = 32, 2  # ESTIMATE_STALE in APPROACH, no drive fault
    f2 = faultinfo.facts(rec2, [1, 2, 3])
    assert "drive" not in f2 and faultinfo.message(f2).startswith("in APPROACH: the newest usable estimate")
    rec3 = np.zeros((), FAULT_DTYPE)
    rec3["reason"], rec3["state"] = 999, 77  # values outside the enums: printed, not a crash
    assert faultinfo.message(faultinfo.facts(rec3, [1])) == "in 77"


def test_master_describes_an_injected_emcy_with_node_axis_and_meaning():
    """Lockstep: a drive raises a fault with EMCY 0x8611; the master's feedback names node, axis, code, meaning."""
    from retinject.drivers.can.cia402_master import Cia402Master
    from retinject.config import load_config
    from retinject.vocab.clock import SimClock

    cfg = load_config().with_overrides({"can.interface": "virtual", "can.channel": "fi1", "can.probe_ms": 0})
    clock = SimClock()
    drives = [SimDrive(n, start_s=0.0) for n in (1, 2, 3)]
    runner = DriveSimRunner(LocalBus("fi1"), drives)
    m = Cia402Master(cfg, bus=LocalBus("fi1"), clock=clock)

    def pump():
        clock.advance(1_000_000)
        runner.poll_once(clock.now_ns() * 1e-9)

    try:
        m.configure(pump=pump)
        m.activate()
        v = np.zeros(3)
        for k in range(20):
            fb = m.cycle(v)
            for _ in range(2):
                pump()
            if k == 5:
                drives[2].raise_fault(0x8611)
        assert fb.describe() == "DRIVE_EMCY: node 3 (axis z): EMCY 0x8611 (following error)", fb.describe()
        assert fb.fault_axis == 2 and fb.fault_node == 3
    finally:
        m.shutdown(pump=pump)
