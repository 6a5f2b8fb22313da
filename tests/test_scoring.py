"""The one score (retinject.rt.scoring.InsertionScore): success needs the injection to run to the end, stay inside the
retina and within the band, and never reach the RPE; the daemon's summary and the lockstep trials share it."""
import math

import pytest

from retinject.vocab.states import State as S
from retinject.rt.scoring import BAND_UM, InsertionScore

ILM, RPE = 1.0e-3, 1.45e-3  # m; thickness 450 um
P = 0.6
L = ILM + P * (RPE - ILM)


def _score(errs_um, injected=True, band_um=BAND_UM, tip_past_rpe=False):
    sc = InsertionScore(P, band_um)
    sc.sample(S.INSERT, ILM - 50e-6, ILM, RPE, RPE - ILM, -50e-6 / (RPE - ILM))
    for e in errs_um:
        tip = L + e * 1e-6
        sc.sample(S.INJECT, tip, ILM, RPE, RPE - ILM, (tip - ILM) / (RPE - ILM))
    if injected:
        sc.sample(S.INJECTED, L, ILM, RPE, RPE - ILM, P)
    if tip_past_rpe:
        sc.sample(S.RETRACT, RPE + 1e-6, ILM, RPE, RPE - ILM, 1.01)
    return sc.result()


def test_a_finished_injection_on_the_layer_succeeds():
    r = _score([5.0, -3.0, 4.0])
    assert r["success"] and r["injected"] and r["in_band_during_injection"] and r["inside_during_injection"]
    assert r["final_error_um"] == pytest.approx(4.0) and r["final_error_signed_um"] == pytest.approx(4.0)
    assert r["final_error_pct"] == pytest.approx(4.0 / 450.0 * 100.0)
    assert r["inject_err_abs_max_um"] == pytest.approx(5.0)
    assert not r["rpe_breach"] and r["min_rpe_margin_um"] > 0


def test_an_injection_that_did_not_run_to_the_end_is_no_success():
    r = _score([2.0, 2.0], injected=False)  # entered INJECT, never INJECTED (pump fault, stop)
    assert not r["success"] and not r["injected"]
    assert r["final_error_um"] == pytest.approx(2.0)  # the final error is still reported


def test_band_and_rpe_breach():
    assert not _score([5.0, 31.0, 5.0])["success"]  # left the 30 um band once
    assert _score([5.0, 31.0, 5.0], band_um=40.0)["success"]  # the band is a parameter (--band-um)
    r = _score([5.0], tip_past_rpe=True)
    assert r["rpe_breach"] and not r["success"] and r["min_rpe_margin_um"] < 0


def test_no_injection_no_final_error():
    sc = InsertionScore(P)
    sc.sample(S.HOLD, L + 3e-6, ILM, RPE, RPE - ILM, P)
    r = sc.result()
    assert r["final_error_um"] is None and not r["success"]
    assert r["hold_error_um"] == pytest.approx(3.0)


def test_extremes_from_the_world_count():
    sc = InsertionScore(P)
    sc.sample(S.INJECT, L, ILM, RPE, RPE - ILM, P)
    sc.saw(S.INJECTED)
    assert sc.result()["success"]
    sc.extremes(-2e-6, 1.02)  # the world saw the tip past the RPE between the frames the daemon sampled
    r = sc.result()
    assert r["rpe_breach"] and not r["success"] and r["max_rel_depth"] == pytest.approx(1.02)


@pytest.mark.parametrize("p, band", [(0.0, 30.0), (1.0, 30.0), (0.5, 0.0), (math.nan, 30.0)])
def test_bad_parameters_are_refused(p, band):
    with pytest.raises(ValueError, match="target p"):
        InsertionScore(p, band)


def test_the_daemon_scores_with_the_same_rule():
    """The daemon's outcome: the same score over its truth frames; success needs INJECTED (entering INJECT is not
    enough, as it was), and the band is the configured sim.success_band_um."""
    from retinject.config import load_config
    from retinject.rt.daemon.daemon import Daemon

    truths = [(int(S.INJECT), L + 4e-6, ILM, RPE, P, k) for k in range(5)]
    tl = {"min_rpe_margin_m": 200e-6, "max_rel_depth": 0.62}
    ev_inject = [{"kind": "state", "text": "INJECT (HOLD_SETTLED)", "state": "INJECT"}]
    d = Daemon(load_config())
    o = d._outcome(truths, tl, ev_inject, P)
    assert not o["success"] and not o["injected"] and o["final_error_um"] == pytest.approx(4.0)
    o = d._outcome(truths, tl, ev_inject, P, injected=True)
    assert o["success"] and o["band_um"] == 30.0
    narrow = Daemon(load_config(overrides=["sim.success_band_um=3"]))
    o = narrow._outcome(truths, tl, ev_inject + [{"kind": "state", "text": "INJECTED (INJECTION_DONE)", "state": "INJECTED"}], P)
    assert o["injected"] and not o["success"] and o["band_um"] == 3.0
