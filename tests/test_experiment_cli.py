"""``retinject experiment``: reduced experiments end to end, and bad arguments giving clear errors."""
from __future__ import annotations

import json

import pytest

from retinject.cli import main


def _last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_targeting_reduced_end_to_end(tmp_path, capsys):
    rc = main(["experiment", "targeting", "--trials", "1", "--p", "0.6", "--vmax", "0.4", "--workers", "1",
               "--estimates", "truth", "--robot", "lag", "--set", "pump.volume_ul=5", "--set", "control.hold_s=0.5",
               "--out", str(tmp_path), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    s = _last_json(out)
    cells = {(c["method"], c["p"]): c for c in s["cells"]}
    vl = cells[("virtual_layer", 0.6)]
    fp = cells[("fixed_point", 0.6)]
    assert vl["n"] == 1 and fp["n"] == 1 and vl["errors"] == 0
    assert vl["success"] == 1 and vl["final_error_um_mean"] < 30.0
    for k in ("trials", "cells", "summary", "report"):
        assert (tmp_path / s["files"][k].split("/")[-1]).exists()
    assert (tmp_path / "final_error_baseline.png").exists() and (tmp_path / "traces.png").exists()
    trials = [json.loads(x) for x in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert {t["seed"] for t in trials} == {0} and all("spec" in t for t in trials)
    assert "paper" in out and "virtual_layer" in out


def test_accuracy_reduced_end_to_end(tmp_path, capsys):
    rc = main(["experiment", "accuracy", "--frames", "4", "--labels", "truth", "--out", str(tmp_path), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    s = _last_json(out)
    assert set(s["phases"]) >= {"outside", "border", "inside", "deep", "all"}
    allp = s["phases"]["all"]
    assert allp["n"] == 4 and allp["found"] >= 3
    deep = s["phases"]["deep"]  # the fourth sample is drawn deep (relative depth >= 0.72)
    assert deep["n"] >= 1 and deep["n"] <= s["phases"]["inside"]["n"]
    assert allp["tip"]["abs_mean"] < 20.0 and allp["ilm"]["abs_mean"] < 30.0
    assert (tmp_path / "accuracy_table.csv").exists() and (tmp_path / "accuracy.json").exists()
    assert "paper" in out


@pytest.mark.parametrize("argv, msg", [
    (["targeting", "--trials", "0"], "--trials"),
    (["targeting", "--methods", "nearest"], "method"),
    (["targeting", "--p", "1.5"], "argument --p: '1.5': every value must be within 0.05 .. 0.95"),
    (["targeting", "--vmax", "3"], "argument --vmax"),
    (["targeting", "--ablation", "nope"], "ablation"),
    (["targeting", "--set", "control.bogus=1"], "bogus"),
    (["targeting", "--workers", "0"], "--workers"),
    (["targeting", "--labels", "truth", "--mode", "realtime"], "realtime"),
    (["accuracy", "--frames", "1"], "--frames"),
    ([], "choose an experiment"),
])
def test_bad_arguments_are_one_line_errors(argv, msg, capsys, tmp_path):
    rc = main(["experiment", *argv, "--out", str(tmp_path)] if argv else ["experiment"])
    err = capsys.readouterr().err
    assert rc == 2
    assert msg in err and "Traceback" not in err


def test_unparseable_list_is_an_argparse_error(capsys):
    assert main(["experiment", "targeting", "--p", "abc"]) == 2  # main() returns argparse's status
    assert "comma-separated" in capsys.readouterr().err
    for bad in (",", " , ", "nan", "inf,0.5"):  # issue 20: "--p ," was a StopIteration traceback
        assert main(["experiment", "targeting", "--p", bad]) == 2, bad
        err = capsys.readouterr().err
        assert "--p" in err and "Traceback" not in err, err


def test_faults_dispatch_or_clear_message(capsys):
    import importlib.util

    if importlib.util.find_spec("retinject.experiments.faults") is not None:
        pytest.skip("the fault suite is installed; its own tests cover it")
    rc = main(["experiment", "faults"])
    assert rc == 2
    assert "not available" in capsys.readouterr().err


@pytest.mark.slow
def test_lockstep_and_realtime_agree_on_sampled_seeds(tmp_path, capsys):
    """Two sampled trials in both modes (the whole daemon in real time, then lockstep with the daemon's measured
    perception latency): same success / RPE outcome and final errors within 10 um. Needs the trained model."""
    from retinject.config import load_config
    from retinject.experiments.lockstep import model_usable

    ok, why = model_usable(load_config())
    if not ok:
        pytest.skip(f"needs a trained segmenter: {why}")
    rc = main(["experiment", "targeting", "--compare-realtime", "2", "--methods", "virtual_layer", "--p", "0.6",
               "--vmax", "0.4", "--labels", "model", "--set", "pump.volume_ul=5", "--set", "control.hold_s=0.5",
               "--out", str(tmp_path), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    c = _last_json(out)["comparison"]
    assert c["n"] == 2 and c["agree"] == 2, out
