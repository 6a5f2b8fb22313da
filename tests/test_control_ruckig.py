"""Ruckig limits over whole insertions: no velocity, acceleration or jerk above the limits in the command stream."""
import numpy as np
import pytest

from retinject.harness import make_trial, rigid_trial, sim_config
from retinject.vocab.states import State as S

DT = 0.002


def check_stream(lp):
    c = lp.controller
    log = lp.log
    v, a, vz = log[:, 2], log[:, 3], log[:, 4]
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(a))
    assert np.max(np.abs(v)) <= c.env.v_limit * (1 + 1e-9)
    assert np.max(np.abs(vz)) <= c.env.v_limit * (1 + 1e-9)
    assert np.max(np.abs(a)) <= c.a_max * (1 + 1e-6)
    # acceleration and jerk from the velocity stream itself (what the drives receive)
    acc = np.diff(v) / DT
    assert np.max(np.abs(acc)) <= c.a_max * (1 + 1e-3)
    jerk = np.diff(a) / DT
    assert np.max(np.abs(jerk)) <= c.j_max * (1 + 1e-6)
    jerk_v = np.diff(v, 2) / DT**2
    assert np.max(np.abs(jerk_v)) <= c.j_max * (1 + 1e-2)
    az = np.diff(vz) / DT
    assert np.max(np.abs(az)) <= c.a_max * (1 + 1e-3)


@pytest.mark.parametrize("method", ["virtual_layer", "fixed_point"])
def test_limits_over_whole_insertion_on_simulated_eye(method):
    cfg = sim_config({"control.method": method, "control.v_max_mm_s": 0.4, "pump.volume_ul": 10.0})
    lp = make_trial(cfg, 0.115, seed=0)
    r = lp.run(40.0)
    assert r.final_state == "DONE", r.transitions
    states = set(lp.log[:, 1].astype(int))
    assert {S.APPROACH, S.INSERT, S.HOLD, S.INJECT, S.INJECTED, S.RETRACT, S.DONE} <= states
    check_stream(lp)


def test_limits_with_motion_compensation_and_a_fault_stop():
    import math

    cfg = sim_config({"control.motion_compensation": True, "safety.max_insertion_um": 200.0})
    lp = rigid_trial(cfg, offset_m=lambda t: 60e-6 * math.sin(2 * math.pi * 0.3 * t))
    r = lp.run(30.0)
    assert r.final_reason == "MAX_INSERTION"
    assert np.max(np.abs(lp.log[:, 4])) > 20e-6  # the Z axis did move
    check_stream(lp)
