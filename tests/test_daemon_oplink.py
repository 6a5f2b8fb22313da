"""retinject.rt.daemon.oplink: operator commands to the controller one at a time, each answered with its verdict."""
from __future__ import annotations

import numpy as np

from retinject.rt.daemon.channels import ACK_FIELDS, OPACK_DTYPE, OPCMD_DTYPE
from retinject.rt.daemon.oplink import CommandItem, CommandLink
from retinject.vocab.states import Command as C
from retinject.vocab.states import Reason as R
from retinject.vocab.states import Refusal
from retinject.vocab.states import State as S


class Slot:
    """A stand-in for SeqlockSlot (write/read/version)."""

    def __init__(self, dtype):
        self.rec = np.zeros((), dtype)
        self.ver = 0

    def write(self, rec):
        self.rec[...] = rec
        self.ver += 1
        return self.ver

    def read(self, out):
        out[...] = self.rec
        return self.ver

    def version(self):
        return self.ver


class FakeControl:
    """Reads the command slot like control_proc does and acknowledges (accepted unless told otherwise)."""

    def __init__(self, cmd_slot, ack_slot):
        self.cmd, self.ack = cmd_slot, ack_slot
        self.seen_seq = 0
        self.applied = []
        self.state = int(S.IDLE)
        self.a = np.zeros((), OPACK_DTYPE)

    def cycle(self, refuse: int = 0, next_state: int | None = None):
        r = self.cmd.rec
        if int(r["seq"]) == self.seen_seq:
            return
        self.seen_seq = int(r["seq"])
        self.applied.append((int(r["cmd"]), int(r["reason"])))
        for k in ACK_FIELDS:
            self.a["prev_" + k] = self.a[k]
        a = self.a
        a["seq"], a["cmd"], a["state_before"] = r["seq"], r["cmd"], self.state
        a["accepted"], a["refusal"] = (0, refuse) if refuse else (1, 0)
        if not refuse and next_state is not None:
            self.state = next_state
        a["state"], a["reason"] = self.state, int(R.OPERATOR_START)
        self.ack.write(a)


def _link(**kw):
    cmd, ack = Slot(OPCMD_DTYPE), Slot(OPACK_DTYPE)
    results = []
    link = CommandLink(cmd, ack, on_result=results.append, **kw)
    return link, FakeControl(cmd, ack), results


def test_accepted_and_refused_verdicts_with_reasons():
    link, ctl, results = _link()
    it = link.submit(C.START)
    assert it.result is None  # waits for the controller
    ctl.cycle(next_state=int(S.APPROACH))
    link.service()
    assert it.result == {"ok": True, "accepted": True, "from_state": "IDLE", "state": "APPROACH", "reason": "OPERATOR_START"}
    it = link.submit(C.START)
    ctl.cycle(refuse=int(Refusal.WRONG_STATE))
    link.service()
    r = it.result
    assert r["ok"] is False and r["refusal"] == "WRONG_STATE" and "not accepted in APPROACH (accepted in IDLE)" in r["error"]
    assert link.last_refused["cmd"] == "START" and len(results) == 2


def test_one_at_a_time_and_the_queue_is_bounded():
    link, ctl, _ = _link(max_queued=3)
    items = [link.submit(C.PAUSE) for _ in range(5)]
    assert len(link.inflight) == 1 and len(link.queue) == 3
    assert items[4].result["ok"] is False and items[4].result["refusal"] == "BUSY"
    for _ in range(4):  # each acknowledgement lets the next one go: none overwrites another in the slot
        ctl.cycle()
        link.service()
    assert [x.result["ok"] for x in items[:4]] == [True] * 4
    assert len(ctl.applied) == 4


def test_stop_and_estop_overtake_the_queue_and_carry_their_reason():
    link, ctl, _ = _link()
    p = link.submit(C.PAUSE)
    q = link.submit(C.RESUME)  # queued behind the pause
    s = link.submit(C.STOP, int(R.SIGNAL_STOP), origin="daemon")  # at once, overwriting the unread pause
    ctl.cycle()
    link.service()
    assert ctl.applied[0] == (int(C.STOP), int(R.SIGNAL_STOP))
    assert s.result["ok"] and p.result["refusal"] == "SUPERSEDED" and "overtook" in p.result["error"]
    ctl.cycle()
    link.service()  # the queued one still goes, after the stop (the controller judges it)
    assert q.result is not None and ctl.applied[-1][0] == int(C.RESUME)


def test_a_verdict_overtaken_in_the_ack_slot_is_not_lost():
    """The controller read the pause and, a cycle later, the estop, before the daemon looked: the pause's
    verdict is taken from the acknowledgement's prev_* fields, not reported as superseded."""
    link, ctl, _ = _link()
    p = link.submit(C.PAUSE)
    ctl.cycle(next_state=int(S.PAUSED))
    e = CommandItem(int(C.ESTOP))
    link._send(e)  # as submit() would, had the daemon not looked at the slot in between
    ctl.cycle(next_state=int(S.ESTOP))
    link.service()
    assert p.result["ok"] is True and p.result["state"] == "PAUSED"
    assert e.result["ok"] is True and e.result["state"] == "ESTOP"


def test_no_acknowledgement_times_out():
    t = [0.0]
    link, ctl, _ = _link(ack_timeout_s=1.0, clock=lambda: t[0])
    it = link.submit(C.RETRACT)
    t[0] = 1.5
    link.service()
    assert it.result["ok"] is False and it.result["refusal"] == "NO_ACK" and "control process" in it.result["error"]
