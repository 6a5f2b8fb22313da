"""The in-process lockstep bus: python-can semantics without deep copies."""
from __future__ import annotations

import can
import pytest

from retinject.drivers.can.localbus import LocalBus


def test_every_other_participant_gets_every_frame_in_order_and_a_reused_message_is_copied():
    a, b, c = LocalBus("lb1"), LocalBus("lb1"), LocalBus("lb1", receive_own_messages=True)
    other = LocalBus("lb2")
    try:
        msg = can.Message(arbitration_id=0x201, data=bytearray(6), is_extended_id=False)
        for k in range(5):
            msg.data[0] = k  # the sender rewrites its message in place, as the CiA 402 master does
            a.send(msg)
        for bus in (b, c):
            got = [bus.recv(0) for _ in range(5)]
            assert [m.data[0] for m in got] == list(range(5)) and all(m.arbitration_id == 0x201 for m in got)
            assert bus.recv(0) is None
        assert a.recv(0) is None and other.recv(0) is None  # not its own, not another channel
        c.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert c.recv(0).arbitration_id == 0x80 and a.recv(0).arbitration_id == 0x80  # own frames when asked
        assert b.recv(0.01).arbitration_id == 0x80 and b.recv(0.005) is None  # timeout > 0 with nothing: None
    finally:
        for bus in (a, b, c, other):
            bus.shutdown()


def test_filters_shutdown_and_bad_frames():
    a, b = LocalBus("lb3"), LocalBus("lb3", can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}])
    try:
        a.send(can.Message(arbitration_id=0x182, data=b"\x01", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x181, data=b"\x02", is_extended_id=False))
        assert b.recv(0.01).arbitration_id == 0x181 and b.recv(0) is None  # 0x182 filtered out
        with pytest.raises(ValueError, match="too long"):
            a.send(can.Message(arbitration_id=0x1, data=bytes(65), is_fd=True, is_extended_id=False))
        b.shutdown()
        a.send(can.Message(arbitration_id=0x181, data=b"\x03", is_extended_id=False))  # nobody left: fine
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x181, data=b"", is_extended_id=False))
