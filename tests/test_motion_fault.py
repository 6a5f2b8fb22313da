"""MOTION_UNCERTAIN (reason 60) through the lockstep harness with the real perception (``perc_motion_blind``,
as ``ChaosHooks`` applies it): motion compensation on, a breathing eye; the retina's motion stops being
measured mid-insertion while needle and layers still are; the motion model coasts and the controller stops,
jerk-limited, once its uncertainty passes ``safety.max_motion_sigma_um`` - within the fault suite's bound."""
from __future__ import annotations

from pathlib import Path

import pytest

MODEL = Path(__file__).resolve().parents[1] / "models" / "onnx" / "segmenter.onnx"


@pytest.mark.slow
@pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing")
def test_motion_blind_stops_with_motion_uncertain_within_its_bound():
    from retinject.experiments import chaos
    from retinject.experiments.faults import SCENARIOS
    from retinject.experiments.lockstep import TrialSpec, run_trial, trial_config
    from retinject.vocab.states import Reason, State

    sc = SCENARIOS["perc_motion_blind"]
    spec = TrialSpec(seed=3, p=0.6, v_max_mm_s=0.3, robot="can", estimates="perception", processing_ms=50.0,
                     max_s=60.0, ablation="motion_blind", overrides=dict(sc.overrides))
    cfg = trial_config(spec)
    assert cfg.control.motion_compensation
    plan = [dict(f) for f in sc.plan]
    hooks = chaos.ChaosHooks(plan, int(spec.max_s * cfg.control.rate_hz) + 2)
    out = run_trial(spec, hooks=hooks)
    assert hooks.fired, out["transitions"]  # the fault fired in INSERT
    t_fire = hooks.fired[0]["fired_ns"]
    rec = hooks.rec[:hooks.n]
    stop = rec[(rec["t_ns"] >= t_fire) & (rec["reason"] != 0) & (rec["state"] == int(State.STOPPING))]
    assert len(stop), out["transitions"]
    assert int(stop["reason"][0]) == int(Reason.MOTION_UNCERTAIN), out["transitions"]
    detected_ms = (int(stop["t_ns"][0]) - t_fire) / 1e6
    print(f"perc_motion_blind (lockstep): MOTION_UNCERTAIN {detected_ms:.0f} ms after the fault (bound {sc.bound_ms:.0f} ms)")
    assert 0 < detected_ms <= sc.bound_ms, detected_ms
    assert int(rec["state"][-1]) == int(State.FAULT)
    assert (rec["tip_z"] < rec["rpe_z"]).all()  # never at the RPE (simulator truth, every cycle)
    assert abs(float(rec["v_cmd"][-1])) < 1e-9  # at rest
