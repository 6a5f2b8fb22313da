"""Lockstep trials: the CAN robot in lockstep, determinism per seed, outcome definitions, paper inpainting."""
from __future__ import annotations

import math

import numpy as np
import pytest

from retinject.experiments.lockstep import (
    TrialError,
    TrialSpec,
    frame_errors,
    paper_fill,
    run_trial,
    trial_config,
)
from retinject.harness import CanRobot
from retinject.vocab.estimate import empty_estimate
from retinject.rt.kinematics import Kinematics

# a short insertion: small injection volume and hold, so a whole trial takes a few simulated seconds
SHORT = {"pump.volume_ul": 5.0, "control.hold_s": 0.5}


def _strip(r: dict) -> dict:
    return {k: v for k, v in r.items() if k not in ("wall_s", "perception_wall_ms_p50")}


def test_can_robot_moves_along_the_needle_axis():
    cfg = trial_config(TrialSpec(seed=0))
    rob = CanRobot(cfg)
    kin = Kinematics.from_config(cfg)
    try:
        rob.reset(np.zeros(3))
        vel = kin.axis_velocity(0.2e-3, 0.0, np.zeros(3))
        for _ in range(500):  # 1 s at 500 Hz, 0.2 mm/s along the axis
            rob.command(vel, False)
            rob.step(0.002)
        f = rob.feedback()
        s_m, _ = kin.insertion_of_axes(f.pos_m)
        fb = {"s_m": s_m, "drives_ok": int(f.ok)}
        tip = rob.tip_xyz()
        a = math.radians(cfg.robot.insertion_angle_deg)
        travel = float(np.hypot(tip[0], tip[2]))
        assert 0.17e-3 < travel < 0.2e-3  # minus the drives' velocity lag and acceleration ramp
        assert abs(tip[2] / tip[0] - math.tan(a)) < 1e-3
        assert abs(float(fb["s_m"]) - travel) < 2e-6  # feedback over the bus is at most a period old
        assert int(fb["drives_ok"]) == 1
    finally:
        rob.close()


def test_lockstep_trial_is_deterministic_and_succeeds():
    spec = TrialSpec(seed=3, method="virtual_layer", p=0.6, v_max_mm_s=0.4, labels="truth", robot="can",
                     overrides=dict(SHORT))
    a = run_trial(spec)
    b = run_trial(spec)
    assert _strip(a) == _strip(b)
    assert a["frames"] > 10 and a["frames_invalid"] == 0
    assert a["injected"] and a["success"], a["transitions"]
    assert a["final_error_um"] < 30.0 and not a["rpe_breach"]
    assert 0.4 < a["final_rel_depth"] < 0.8
    assert a["insertion_time_s"] > 0.5
    assert a["est_tip_abs_mean_um"] < 15.0


def test_seed_changes_the_eye():
    r1 = run_trial(TrialSpec(seed=1, estimates="truth", robot="lag", overrides=dict(SHORT)))
    r2 = run_trial(TrialSpec(seed=2, estimates="truth", robot="lag", overrides=dict(SHORT)))
    assert r1["eye"] != r2["eye"]
    assert r1["thickness_um"] != r2["thickness_um"]


def test_bad_specs_are_clear_errors():
    with pytest.raises(TrialError, match="method"):
        run_trial(TrialSpec(seed=0, method="nearest_layer"))
    with pytest.raises(TrialError, match="estimates"):
        run_trial(TrialSpec(seed=0, estimates="oracle", robot="lag"))
    with pytest.raises(TrialError, match="robot"):
        run_trial(TrialSpec(seed=0, estimates="truth", robot="hexapod"))
    with pytest.raises(TrialError, match="labels"):
        run_trial(TrialSpec(seed=0, labels="psychic"))


def test_frame_errors_rejects_unusable_estimates():
    rec = empty_estimate()
    rec["flags"] = 0
    assert frame_errors(None, None, rec, None) is None


def test_paper_fill_bridges_a_shadow_and_keeps_observations():
    nr, nc = 200, 120
    lab = np.zeros((nr, nc), np.uint8)
    true = 80.0 + 0.2 * np.arange(nc)  # a tilted straight layer
    for c in range(nc):
        r = int(round(true[c]))
        lab[r:r + 2, c] = 2
    obs = np.floor(true + 0.5).astype(np.float64)
    obs[50:70] = np.nan
    lab[:, 50:70] = 0  # the needle's shadow
    rows, how = paper_fill(lab, 2, obs, 1.0)
    assert how in ("opencv_ns", "bridge")
    assert np.array_equal(rows[:50], obs[:50]) and np.array_equal(rows[70:], obs[70:])
    assert np.all(np.isfinite(rows))
    assert np.max(np.abs(rows[50:70] - true[50:70])) < 6.0
