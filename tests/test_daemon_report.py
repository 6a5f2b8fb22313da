"""Report of a synthetic run written with the telemetry writer; retinject report CLI."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from retinject.run_report import make_report
from retinject.rt.daemon.telemetry import (CYCLE_DTYPE, FRAME_DTYPE, TOPIC_BSCAN, TOPIC_CYCLE, TOPIC_FRAME, TOPIC_LABELS,
                                 TelemetryError, TelemetryWriter)
from retinject.vocab.states import Reason, State


def synthetic_run(path, seconds=6.0, missed_at=1234):
    """A plausible insertion: approach at 0.3 mm/s, slow down in the retina, hold at p = 0.6."""
    n = int(seconds * 500)
    c = np.zeros(n, CYCLE_DTYPE)
    c["cycle"] = np.arange(n)
    c["t_ns"] = 1_000_000_000 + np.arange(n) * 2_000_000
    c["t_ns"][missed_at:] += 2_000_000  # one skipped period
    c["missed"][missed_at:] = 1
    rng = np.random.default_rng(0)
    c["lateness_ns"] = rng.gamma(2.0, 2000, n).astype(np.int64)
    c["cost_ns"] = rng.gamma(3.0, 10000, n).astype(np.int64)
    t = (c["t_ns"] - c["t_ns"][0]) / 1e9
    ilm, rpe = 600e-6, 1090e-6
    target = ilm + 0.6 * (rpe - ilm)
    tip = np.empty(n)
    z = 450e-6
    v = np.empty(n)
    for i in range(n):
        d = target - z
        vi = 0.3e-3 if z < ilm else 0.3e-3 * max(0.0, abs(d) / (rpe - ilm) - 0.1) / 0.9
        v[i], tip[i] = vi, z
        z += vi * 0.002 * np.sin(np.pi / 4)
    c["v_cmd_m_s"] = v
    c["v_meas_m_s"] = np.concatenate([[0], v[:-1]])
    c["tip_z_pred_m"] = tip
    c["state"] = np.where(tip < ilm, State.APPROACH, np.where(v > 0, State.INSERT, State.HOLD))
    c["est_age_ns"] = 60_000_000
    nf = int(seconds * 9)
    f = np.zeros(nf, FRAME_DTYPE)
    for k in FRAME_DTYPE.names:
        if FRAME_DTYPE[k].kind == "f":
            f[k] = np.nan
    f["frame_seq"] = np.arange(nf)
    f["t_acq_ns"] = 1_000_000_000 + (np.arange(nf) * 111_000_000)
    f["t_frame_done_ns"] = f["t_acq_ns"] + 57_000_000
    f["t_seg_done_ns"] = f["t_frame_done_ns"] + 6_000_000
    f["t_geom_done_ns"] = f["t_seg_done_ns"] + 3_000_000
    f["t_pub_ns"] = f["t_geom_done_ns"] + 100_000
    idx = np.searchsorted(c["t_ns"], f["t_acq_ns"]).clip(0, n - 1)
    f["tip_z_m"] = tip[idx] + rng.normal(0, 5e-6, nf)
    f["ilm_z_m"], f["rpe_z_m"], f["target_p"] = ilm, rpe, 0.6
    f["target_z_m"] = target
    f["rel_depth"] = (f["tip_z_m"] - ilm) / (rpe - ilm)
    f["tip_row"], f["ilm_row"], f["rpe_row"] = f["tip_z_m"] / 3.3e-6, ilm / 3.3e-6, rpe / 3.3e-6
    f["tip_ascan"] = 500
    f["gt_tip_z_m"], f["gt_ilm_z_m"], f["gt_rpe_z_m"] = tip[idx], ilm, rpe
    with TelemetryWriter(path) as w:
        w.add_channel(TOPIC_CYCLE, CYCLE_DTYPE)
        w.add_channel(TOPIC_FRAME, FRAME_DTYPE, time_field="t_acq_ns")
        for i in range(0, n, 50):
            w.write_records(TOPIC_CYCLE, c[i:i + 50])
        w.write_records(TOPIC_FRAME, f)
        prev = None
        for i in range(n):
            if c["state"][i] != prev:
                prev = int(c["state"][i])
                w.write_event(int(c["t_ns"][i]), "state", f"-> {State(prev).name}", state=State(prev).name,
                              reason=Reason.ILM_CONTACT.name if prev == State.INSERT else None)
        w.write_event(int(c["t_ns"][-1]), "fault", "synthetic fault for the test", reason="OVERRUN")
        for k in (0, nf // 2, nf - 1):
            img = rng.integers(0, 80, (512, 500), dtype=np.uint8)
            lab = np.zeros((512, 500), np.uint8)
            lab[int(ilm / 3.3e-6 / 2), :] = 2
            lab[int(rpe / 3.3e-6 / 2), :] = 3
            w.write_image(TOPIC_BSCAN, int(f["t_acq_ns"][k]), k, img, slice_index=2, row_step=2, col_step=2)
            w.write_image(TOPIC_LABELS, int(f["t_acq_ns"][k]), k, lab, slice_index=2, row_step=2, col_step=2)
    return n, nf


def test_report_of_synthetic_run(tmp_path):
    p = tmp_path / "run.mcap"
    n, nf = synthetic_run(p)
    res = make_report(p, tmp_path / "rep")
    names = sorted(x.split("/")[-1] for x in res["images"])
    assert names == ["bscans.png", "depth.png", "speed_state.png", "timing.png"]
    for x in res["images"]:
        b = open(x, "rb").read()
        assert b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) > 10_000
    page = open(res["html"]).read()
    assert all(nm in page for nm in names) and "synthetic fault" in page and "INSERT" in page
    s = res["summary"]
    assert s["cycles"] == n and s["cycle_gaps"] == 0 and s["missed_periods"] == 1 and s["frames"] == nf
    assert s["perception_ms"]["p50"] == pytest.approx(9.1, abs=0.01)
    assert 0.4 < s["final_relative_depth"] < 0.8 and s["final_state"] in ("INSERT", "HOLD")
    assert s["faults"] == ["synthetic fault for the test"] and not s["truncated"]


def _cli(*a):
    return subprocess.run([sys.executable, "-m", "retinject.cli", "report", *a], capture_output=True, text=True, timeout=120)


def test_report_cli_and_errors(tmp_path, capsys):
    from retinject.cli import main

    p = tmp_path / "run.mcap"
    synthetic_run(p, seconds=2.0)
    assert main(["report", str(p), "--out", str(tmp_path / "o"), "--json", "--bscans", "1"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["summary"]["cycles"] == 1000
    assert main(["report", str(p), "--bscans", "99"]) == 2 and "--bscans" in capsys.readouterr().err
    r = _cli(str(tmp_path / "missing.mcap"))
    assert r.returncode == 2 and "no such file" in r.stderr
    (tmp_path / "junk.mcap").write_bytes(b"\x00" * 100)
    r = _cli(str(tmp_path / "junk.mcap"))
    assert r.returncode == 2 and "not a readable MCAP" in r.stderr and "Traceback" not in r.stderr
    empty = tmp_path / "empty.mcap"
    TelemetryWriter(empty).close()
    with pytest.raises(TelemetryError, match="nothing to report"):
        make_report(empty, tmp_path / "e")
