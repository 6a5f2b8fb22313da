"""Closed loop on the simulated eye: accuracy, RPE safety, latency compensation, hold, fixed point."""
import numpy as np
import pytest

from retinject.harness import LATENCY_MODELS, make_trial, rigid_trial, sim_config
from retinject.harness.trials import main
from retinject.vocab.states import Command as C
from retinject.vocab.states import State as S


def trial(p, vm, period=0.115, lc=True, latency="fast", seed=0, **o):
    cfg = sim_config({"control.target_p": p, "control.v_max_mm_s": vm, "control.latency_compensation": lc,
                      "sim.randomize_eye": seed > 0, "pump.volume_ul": 10.0, **o})
    return make_trial(cfg, period, LATENCY_MODELS[latency](period), seed=seed)


@pytest.mark.parametrize("p", [0.4, 0.6])
@pytest.mark.parametrize("vm", [0.3, 0.4])
def test_default_eye_reaches_layer_within_8um(p, vm):
    lp = trial(p, vm)
    r = lp.run(40.0)
    assert r.final_state == "DONE" and r.injected, r.transitions
    assert abs(r.err_at_inject_um) <= 8.0
    assert r.err_abs_mean_inject_um <= 8.0  # held on the layer during the whole injection
    assert not r.past_rpe and r.max_rel_depth < 0.9
    # the tissue dented and punctured on the way (the model's deformation was exercised)
    assert lp.tissue.punctured


def test_latency_compensation_reduces_overshoot_at_9_and_4_hz():
    """Pipeline latency (rest of the frame + 67 ms processing): compensation keeps the overshoot past the
    layer small at both frame rates; without it the overshoot grows with the frame period."""
    res = {}
    for period in (0.115, 0.25):
        for lc in (True, False):
            ov = []
            for p, vm in ((0.4, 0.4),):
                r = trial(p, vm, period, lc, latency="pipeline").run(40.0, until_state=S.INJECTED, record=False)
                assert not r.past_rpe
                ov.append(r.overshoot_um)
            res[(period, lc)] = float(np.mean(ov))
    print(res)
    for period in (0.115, 0.25):
        assert res[(period, True)] < res[(period, False)]
    assert res[(0.25, False)] - res[(0.25, True)] > 2.0  # clearly better at 4 Hz
    assert res[(0.25, True)] < 8.0


def test_hold_corrects_both_ways_when_the_retina_moves():
    # the rigid eye's layers move 25 um down then 25 um up while the controller holds: corrections both ways
    off = lambda t: 0.0 if t < 6.0 else (25e-6 if t < 8.0 else -25e-6)  # noqa: E731
    cfg = sim_config({"control.auto_inject": False, "control.hold_s": 0.2})
    lp = rigid_trial(cfg, offset_m=off, start_height_m=0.1e-3)
    lp.begin(14.0)
    assert lp.run_until(S.HOLD, 6.0) == S.HOLD
    while lp.clock.now_ns() < 12e9:
        lp.cycle()
    assert lp.out["state"] == S.HOLD
    lp.finish()
    log = lp.log
    t, v, err = log[:, 0], log[:, 2], -log[:, 10]
    assert v[(t > 6.0) & (t < 8.0)].max() > 5e-6  # deeper after the layers went down
    assert v[(t > 8.0) & (t < 10.0)].min() < -5e-6  # back up after they went up
    assert abs(err[-1]) < 8e-6


def test_fixed_point_baseline_misses_the_deformed_layer():
    errs = {}
    for method in ("virtual_layer", "fixed_point"):
        cfg = sim_config({"control.method": method, "control.target_p": 0.6, "pump.volume_ul": 10.0})
        r = make_trial(cfg, 0.115).run(40.0, until_state=S.INJECTED, record=False)
        assert r.injected and not r.past_rpe
        errs[method] = abs(r.err_at_inject_um)
    assert errs["fixed_point"] > 3 * errs["virtual_layer"]
    assert errs["fixed_point"] > 15.0


def test_operator_retract_after_injection():
    cfg = sim_config({"control.auto_retract": False, "pump.volume_ul": 5.0})
    lp = make_trial(cfg, 0.115)
    lp.begin(40.0)
    assert lp.run_until(S.INJECTED, 30.0) == S.INJECTED
    for _ in range(500):  # waits for the operator
        assert lp.cycle() == S.INJECTED
    assert lp.cycle(C.RETRACT) == S.RETRACT
    assert lp.run_until(S.DONE, 10.0) == S.DONE
    r = lp.finish()
    assert lp.tissue.ground_truth().rel_depth < 0  # out of the retina
    assert r.injected


def test_motion_compensation_follows_breathing():
    import math as m

    br = lambda t: 80e-6 * m.sin(2 * m.pi * 0.25 * t)  # noqa: E731
    res = {}
    for mc in (True, False):
        cfg = sim_config({"control.motion_compensation": mc, "pump.volume_ul": 30.0, "control.target_p": 0.5})
        lp = rigid_trial(cfg, offset_m=br)
        r = lp.run(40.0, until_state=S.INJECTED)
        res[mc] = r
    assert res[True].injected
    assert res[True].err_abs_mean_inject_um < 8.0
    # without compensation the same eye is injected too, but the breathing carries the layer away from the tip
    # during the injection (measured: 37 um mean |error| against 1.2 um): both runs must inject for the comparison
    assert res[False].injected, res[False].transitions
    assert res[False].err_abs_mean_inject_um > 15.0
    assert res[False].err_abs_mean_inject_um > 4.0 * res[True].err_abs_mean_inject_um


def test_cli_bad_override_is_one_line(capsys):
    assert main(["--set", "control.v_max_mm_s=9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "v_max_mm_s" in err
    assert main(["--seeds", "0", "--compare"]) == 2
