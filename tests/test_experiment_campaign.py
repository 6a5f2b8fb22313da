"""Campaign planning, aggregation and the parallel local-process runner."""
from __future__ import annotations

import pytest

from retinject.experiments import targeting
from retinject.experiments.campaign import run_many


def test_plan_covers_the_grid_with_paired_eyes():
    specs = targeting.plan(trials=3, seed0=10)
    assert len(specs) == 2 * 2 * 2 * 3
    cells = {(s.method, s.p, s.v_max_mm_s) for s in specs}
    assert len(cells) == 8
    for c in cells:
        assert sorted(s.seed for s in specs if (s.method, s.p, s.v_max_mm_s) == c) == [10, 11, 12]


def test_plan_ablations_change_what_they_say():
    specs = targeting.plan(trials=1, methods=["virtual_layer"], ps=[0.6], vmaxs=[0.3], ablations=list(targeting.ABLATIONS))
    by = {s.ablation: s for s in specs}
    assert by["no_latcomp"].overrides["control.latency_compensation"] is False
    assert by["paper_inpaint"].inpaint == "paper"
    assert by["rate_4hz"].overrides["sim.frame_period_ms"] == 250.0
    assert by["no_bounce"].overrides["sim.bounce_back"] is False
    assert by["breathing_mc"].overrides["control.motion_compensation"] is True
    assert by["breathing"].overrides["sim.breathing_amp_um"] > 0
    assert by["breathing_heartbeat_mc"].overrides["sim.heartbeat_amp_um"] == 10.0
    assert by["motion_random_mc"].overrides["sim.randomize_motion"] is True
    assert by["baseline"].overrides == {}


@pytest.mark.parametrize("kw, msg", [({"trials": 0}, "trials"), ({"methods": ["x"]}, "method"),
                                     ({"ps": [0.0]}, "p=0.0"), ({"vmaxs": [5.0]}, "v_max"),
                                     ({"ablations": ["fast"]}, "ablation"), ({"replay": [-1]}, "seed")])
def test_plan_rejects_bad_values(kw, msg):
    with pytest.raises(ValueError, match=msg):
        targeting.plan(**kw)


def test_summary_and_targets():
    def r(method, err, ok, seed):
        return {"ablation": "baseline", "method": method, "p": 0.6, "v_max_mm_s": 0.3, "seed": seed,
                "final_error_um": err, "final_error_pct": err / 4.5, "thickness_um": 450.0, "success": ok,
                "injected": True, "rpe_breach": False, "insertion_time_s": 3.0}
    res = [r("virtual_layer", 2.0, True, 0), r("virtual_layer", 4.0, True, 1),
           r("fixed_point", 60.0, False, 0), r("fixed_point", 20.0, True, 1)]
    rows = targeting.summarise(res)
    vl = next(x for x in rows if x["method"] == "virtual_layer" and x["p"] == "all")
    assert vl["n"] == 2 and vl["final_error_um_mean"] == pytest.approx(3.0) and vl["success"] == 2
    t = targeting.check_targets(rows)
    assert t["vl_mean_le_8um"] and t["vl_zero_rpe_breaches"] and t["fixed_point_worse"]


def test_local_process_pool_returns_results_in_spec_order():
    specs = targeting.plan(trials=2, methods=["virtual_layer"], ps=[0.6], vmaxs=[0.4], estimates="truth",
                           robot="lag", overrides={"pump.volume_ul": 5.0, "control.hold_s": 0.5})
    res, info = run_many(specs, workers=2, engine="local")
    assert info["engine"] == "local" and info["workers"] == 2
    assert [r["seed"] for r in res] == [0, 1]
    assert all(not r.get("error") and r["success"] for r in res), [r.get("error") for r in res]


def test_unknown_engine_is_rejected():
    with pytest.raises(ValueError, match="engine"):
        run_many([], engine="slurm")
