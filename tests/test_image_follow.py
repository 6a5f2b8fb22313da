"""The images must follow the needle: a frozen image stream (the same pixels, new frame numbers and times)
stops the insertion with IMAGE_NOT_FOLLOWING (lockstep, real perception), and the check never fires on a
normal insertion."""
from __future__ import annotations

import numpy as np
import pytest

from retinject.experiments.chaos import ChaosHooks
from retinject.experiments.lockstep import TrialSpec, model_usable, run_trial
from retinject.config import load_config
from retinject.vocab.states import Reason, State

pytestmark = pytest.mark.skipif(not model_usable(load_config())[0], reason="shipped segmenter model missing")


def _trial(plan, seed=3):
    spec = TrialSpec(seed=seed, method="virtual_layer", p=0.6, v_max_mm_s=0.3, labels="model", max_s=25.0)
    hooks = ChaosHooks(plan, int(25.0 * 500) + 10)
    res = run_trial(spec, hooks=hooks)
    return res, hooks


def test_a_frozen_image_in_approach_stops_before_the_retina_is_reached():
    res, hooks = _trial([{"kind": "oct_freeze", "state": "APPROACH", "delay_s": 0.2}])
    assert res["final_reason"] == "IMAGE_NOT_FOLLOWING", res["transitions"]
    r = hooks.rec[:hooks.n]
    fired = hooks.fired[0]["fired_ns"]
    i_stop = int(np.argmax(r["reason"] == int(Reason.IMAGE_NOT_FOLLOWING)))
    from retinject.experiments.faults import SCENARIOS

    assert (r["t_ns"][i_stop] - fired) * 1e-6 <= SCENARIOS["oct_freeze"].bound_ms
    assert not res["rpe_breach"]
    # the stop is jerk-limited and ends at rest, in FAULT
    assert r["state"][-1] == int(State.FAULT) and abs(float(r["v_cmd"][-1])) < 1e-9


def test_a_frozen_image_while_the_robot_holds_still_is_not_a_fault_by_itself():
    """In HOLD the robot barely moves: nothing to judge (the estimates' age and validity still are)."""
    res, _ = _trial([{"kind": "oct_freeze", "state": "HOLD", "delay_s": 0.1, "frames": 4}])
    assert res["final_reason"] != "IMAGE_NOT_FOLLOWING", res["transitions"]


def test_the_check_is_silent_on_normal_insertions():
    for seed in (0, 1):
        res, _ = _trial([], seed=seed)
        assert res["final_state"] in ("INJECTED", "DONE"), res["transitions"]
        assert res["success"], (seed, res["final_error_um"])


def test_single_wrong_tips_stop_nothing(monkeypatch):
    """One wrong tip (100 um off, either way) every third frame while the robot advances: the check judges the
    median of three estimates, so none of them stops the insertion (a frame-to-frame check stopped good
    insertions on one wrong tip with randomized appearance: seeds 78 and 92 of motion_random_mc)."""
    from retinject.experiments import lockstep as L

    orig = L.PerceptionEstimates._perceive
    n = {"k": 0}

    def perceive(self, fr, t_done_ns, t_start, layers=None):
        orig(self, fr, t_done_ns, t_start, layers)
        n["k"] += 1
        k = n["k"] - 6  # APPROACH at 0.17 s, INSERT from 1.5 s to HOLD at 3.4 s (115 ms frames)
        if 0 <= k < 27 and k % 3 == 0:
            r = self.pending[-1][1]
            r["tip_z_m"] = float(r["tip_z_m"]) + (100e-6 if k % 6 else -100e-6)

    monkeypatch.setattr(L.PerceptionEstimates, "_perceive", perceive)
    res, _ = _trial([], seed=0)
    assert res["final_reason"] != "IMAGE_NOT_FOLLOWING", res["transitions"]
    assert res["final_state"] in ("INJECTED", "DONE"), res["transitions"]
    # and none of them was steered by (safety.max_tip_jump_um 60: the tip against the robot)
    assert res["tip_jumps"] == 9, res["tip_jumps"]
    assert res["success"], res["final_error_um"]


def _shift_tips_from(monkeypatch, state: str, shift_m: float):
    """From the first frame acquired in ``state`` on, every tip estimate is ``shift_m`` off (+ deeper)."""
    from retinject.experiments import lockstep as L
    from retinject.vocab.states import State as S

    orig = L.PerceptionEstimates._perceive
    on = {"t": None}

    def perceive(self, fr, t_done_ns, t_start, layers=None):
        orig(self, fr, t_done_ns, t_start, layers)
        if on["t"] is not None and fr.t_acq_ns >= on["t"]:
            r = self.pending[-1][1]
            r["tip_z_m"] = float(r["tip_z_m"]) + shift_m

    monkeypatch.setattr(L.PerceptionEstimates, "_perceive", perceive)
    orig_step = L.TrialRecorder.cycle

    def cycle(self, loop, t_ns, st, gt, new):
        if on["t"] is None and st == int(S[state]):
            on["t"] = t_ns
        orig_step(self, loop, t_ns, st, gt, new)

    monkeypatch.setattr(L.TrialRecorder, "cycle", cycle)


def test_a_tip_cut_short_for_good_in_hold_is_never_steered_by(monkeypatch):
    """The tip cut short at the ILM in every frame from HOLD on (250 um shallower: the needle inside a saturated
    retina is invisible): steering by it would drive the needle 250 um deeper. It is never taken, the estimate
    in use ages, and the insertion stops (ESTIMATE_STALE) where it was."""
    _shift_tips_from(monkeypatch, "HOLD", -250e-6)
    res, _ = _trial([], seed=0)
    assert res["final_reason"] == "ESTIMATE_STALE", res["transitions"]
    assert res["tip_jumps"] >= 3
    assert not res["rpe_breach"] and res["max_rel_depth"] < 0.75, res["max_rel_depth"]
