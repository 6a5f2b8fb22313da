"""Whole-system fault injection mid-insertion: every row of docs/FAULTS.md (``SCENARIOS``) as a test.

Each runs the whole daemon (real processes, the CAN test bus, simulated drives/eye/OCT) with one fault and
checks it against the table (``retinject.experiments.faults.check``): detected within its bound, the stop
the table says (jerk-limited or quick), the needle never at the RPE nor beyond the maximum insertion (truth),
the reason in ``/control/cycle``, drives disabled, an operator message in ``/events``, no control cycle
missing (except after SIGKILL of the control process). ~20-60 s each on the loaded 2-core machine: the
representative subset (``ci=True``) runs in CI, the rest is ``slow`` (all of them: ``retinject experiment
faults``)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from retinject.experiments.faults import SCENARIOS, check, run_scenario

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
pytestmark = [pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing"),
              pytest.mark.usefixtures("warm_numba_cache")]

#: the shared 2-core CI box is loaded (perception then lags beyond 4 frames of 115 ms and no insertion starts);
#: the suite's subject is the reaction to faults, so the tests run at a 300 ms OCT frame period (bounds that
#: contain frame periods scale with it). ``retinject experiment faults`` runs the real 115 ms by default.
#: Every row's fault comes before INJECT, so the injection is 10 ul (0.6 s at 1 ml/min) instead of 6 s.
OVERRIDES = {"sim.frame_period_ms": float(os.environ.get("RETINJECT_FAULTS_FRAME_MS", "300")), "pump.volume_ul": 10.0}

PARAMS = [pytest.param(n, id=n, marks=() if sc.ci else (pytest.mark.slow,)) for n, sc in SCENARIOS.items()]


@pytest.mark.parametrize("name", PARAMS)
def test_fault_mid_insertion_ends_in_a_safe_stop(name, tmp_path):
    sc = SCENARIOS[name]
    assert {sc.state} | {f.get("state") for f in sc.plan} <= {"APPROACH", "INSERT"}, "the short injection (OVERRIDES)"
    r = run_scenario(sc, tmp_path / name, overrides=OVERRIDES)
    bad = check(sc, r)
    assert not bad, f"{name}: {bad}\n{ {k: v for k, v in r.items() if k != 'notes'} }\nnotes: {r.get('notes')}"


def test_every_scenario_is_in_the_docs_table():
    text = (ROOT / "docs" / "FAULTS.md").read_text()
    missing = [n for n in SCENARIOS if f"(`{n}`)" not in text]
    assert not missing, f"scenarios without a row in docs/FAULTS.md: {missing}"


def test_every_fault_kind_has_a_scenario():
    from retinject.rt.daemon.faults import ALL_KINDS

    used = {f["kind"] for sc in SCENARIOS.values() for f in sc.plan}
    assert ALL_KINDS <= used, f"fault kinds without a whole-system scenario: {sorted(ALL_KINDS - used)}"


def test_check_catches_violations():
    """The checker is not a rubber stamp: a result past the RPE, late, with lost cycles fails."""
    sc = SCENARIOS["drive_fault"]
    good = {"telemetry_readable": True, "reached_state": True, "max_depth_rel_rpe_um": -200.0, "max_travel_um": 300.0,
            "lost_cycles": 0, "detected_ms": 10.0, "reason": "DRIVE_EMCY", "reaction": "quick", "drives_stopped": True,
            "drives_disabled": True, "message": "STOPPING (DRIVE_EMCY)", "notes": {}}
    assert check(sc, good) == []
    for k, v in (("max_depth_rel_rpe_um", 5.0), ("detected_ms", 500.0), ("lost_cycles", 3), ("reason", "OVERRUN"),
                 ("reaction", "jerk"), ("drives_disabled", False), ("message", None), ("max_travel_um", 5000.0),
                 ("reached_state", False), ("drives_stopped", False)):
        assert check(sc, good | {k: v}), k


def test_enospc_is_judged_from_what_survives_the_full_disk(tmp_path):
    """The disk filled before the chunk holding INSERT reached the file: the row is judged from the daemon's own
    events and summary (issue 14), and it still fails when those do not show INSERT either."""
    import numpy as np

    from retinject.experiments.faults import analyse
    from retinject.rt.daemon.channels import CYCLE_RECORD
    from retinject.rt.daemon.telemetry import TelemetryWriter
    from retinject.vocab.states import State

    path = tmp_path / "run.mcap"
    tw = TelemetryWriter(path, fsync=False)
    tw.add_channel("/control/cycle", CYCLE_RECORD)
    recs = np.zeros(100, CYCLE_RECORD)
    recs["cycle"] = np.arange(100)
    recs["t_ns"] = 1_000_000_000 + np.arange(100) * 2_000_000
    recs["state"] = int(State.APPROACH)  # the file ends before INSERT
    tw.write_records("/control/cycle", recs)
    tw.close()
    t_fault = int(recs["t_ns"][-1]) + 300_000_000
    events = [{"t_ns": t_fault + 40_000_000, "kind": "fault", "text": "telemetry: write failed: No space left on device (in INSERT)"}]
    summary = {"telemetry": str(path), "min_rpe_margin_um": 400.0, "processes": {"control": {"stage": 4}},
               "states": ["APPROACH (OPERATOR_START)", "INSERT (ILM_CONTACT)", "STOPPING (TELEMETRY_FAULT) in INSERT",
                          "FAULT (TELEMETRY_FAULT) in INSERT"]}
    sc = SCENARIOS["telemetry_enospc"]
    r = analyse(sc, summary, t_fault, events) | {"notes": {}}
    assert r["reached_state"] and r["reached_state_from"] == "daemon events"
    assert r["detected_ms"] == 40.0 and r["reason"] == "TELEMETRY_FAULT" and r["final_state"] == "FAULT"
    assert check(sc, r) == [], check(sc, r)
    bare = summary | {"states": ["APPROACH (OPERATOR_START)", "FAULT (TELEMETRY_FAULT) in APPROACH"]}
    r2 = analyse(sc, bare, t_fault, events) | {"notes": {}}
    assert not r2["reached_state"] and any("never reached INSERT" in v for v in check(sc, r2))
