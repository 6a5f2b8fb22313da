"""The per-eye motion diagnosis (``retinject experiment motion --trace / --replay``): its statistics on a
synthetic recording whose errors are known, the offline replay, the command line and its bad input."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from retinject.experiments import motion_trace as mt


def _synthetic(frame_sd_m: float, seed: int = 0, wrong_every: int = 0, seconds: float = 20.0) -> dict:
    """An eye breathing 40 um at 0.3 Hz and pulsing 8 um at 1.2 Hz, seen at 8.7 Hz, each frame off by one
    common error (SD ``frame_sd_m``) plus 0.5 um per slice; every ``wrong_every``-th frame 60 um off."""
    from retinject.config import load_config

    cfg = load_config()
    ns, acq = cfg.scan_geometry().n_slices, float(cfg.sim.frame_period)
    rng = np.random.default_rng(seed)
    t_acq = (np.arange(int(seconds / acq)) * acq * 1e9 + 0.5 * acq * 1e9).astype(np.int64)
    t_sl = mt.slice_times_ns(t_acq, ns, acq)
    z = lambda t: 40e-6 * np.sin(2 * math.pi * 0.3 * t) + 8e-6 * np.sin(2 * math.pi * 1.2 * t + 1.0)
    truth = z(t_sl * 1e-9)
    common = rng.normal(0.0, frame_sd_m, len(t_acq))
    if wrong_every:
        common[wrong_every::wrong_every] += 60e-6
    off = truth - truth[0] + common[:, None] + rng.normal(0.0, 0.5e-6, truth.shape)
    rec = {"t_acq_ns": t_acq, "t_slices_ns": t_sl, "off_m": off, "truth_m": truth,
           "live": np.zeros((len(t_acq), len(mt.LIVE_FIELDS))), "started": t_acq * 1e-9 >= 8.0,
           "overrides_json": np.array(json.dumps({}))}
    rec["live"] = mt.replay(rec)
    return rec


def test_statistics_of_a_known_recording():
    rec = _synthetic(3e-6, wrong_every=40)
    a = mt.analyse(rec)
    # the frame-common error is what the frames carry (the wrong frames inflate its SD a little), white
    assert 3.0 <= a["frame_common_sd_um"] <= 12.0 and a["within_frame_sd_um"] <= 1.0, a
    assert abs(a["frame_lag1"]) < 0.3 and a["wrong_frames"] >= 3, a
    # the estimator, after its warm-up, predicts the next frame better than the motion itself varies
    m = a["model_1f"]
    assert m["n"] > 100 and 0.5 < m["rms_um"] < 15.0, a
    quiet = mt.analyse(_synthetic(0.3e-6))
    assert quiet["model_1f"]["rms_um"] < m["rms_um"], (quiet, a)  # less measurement error, smaller error


def test_replay_follows_the_configuration(tmp_path):
    rec = _synthetic(3e-6)
    mt.save(rec, tmp_path / "trace-7.npz")
    back = mt.load(tmp_path / "trace-7.npz")
    assert set(back) >= {"off_m", "truth_m", "live", "started"} and np.array_equal(back["off_m"], rec["off_m"])
    same = mt.replay(back)
    assert np.allclose(same, rec["live"], equal_nan=True)  # deterministic
    other = mt.replay(back, {"motion.meas_noise_um": 20.0})  # the override reaches the estimator
    assert not np.allclose(other[:, 1], same[:, 1], equal_nan=True)
    with pytest.raises(Exception, match="meas_noise"):
        mt.replay(back, {"motion.meas_noise_um": -1.0})


def test_command_line_replays_traces_and_refuses_bad_input(tmp_path):
    mt.save(_synthetic(3e-6), tmp_path / "trace-3.npz")
    cmd = [sys.executable, "-m", "retinject.cli", "experiment", "motion"]
    r = subprocess.run(cmd + ["--replay", str(tmp_path), "--set", "motion.meas_noise_um=4", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout.strip().splitlines()[-1])["rows"][0]
    assert row["replayed"]["model_1f"]["n"] > 100 and "eye 3:" in r.stdout
    (tmp_path / "bad").mkdir()
    np.savez(tmp_path / "bad" / "trace-1.npz", x=np.zeros(3))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    for args, part in ((["--replay", str(tmp_path / "bad")], "not a motion trace"),
                       (["--replay", str(tmp_path / "junk.npz")], "--replay"),
                       (["--replay", str(tmp_path / "none")], "no trace"),
                       (["--trace", "1", "--ablation", "nope"], "--ablation"),
                       (["--trace", "1", "--replay", str(tmp_path)], "one at a time")):
        r = subprocess.run(cmd + args, capture_output=True, text=True, timeout=120)
        assert r.returncode != 0 and part in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)


@pytest.mark.slow
def test_trace_of_one_eye_records_what_the_estimator_took_in(tmp_path):
    """Slow (one lockstep trial): the recorded offsets replay to the published model, and the truth is the eye's."""
    rec, res = mt.trace_eye(1, "breathing_heartbeat_mc")
    assert len(rec["off_m"]) > 100 and rec["started"].any() and rec["truth_m"].shape == rec["off_m"].shape
    a = mt.analyse(rec)
    assert a["meas_sd_um"] < 15.0 and a["model_1f"]["rms_um"] < 20.0, a
    r = mt.analyse(rec, mt.replay(rec))
    assert abs(r["model_1f"]["rms_um"] - a["model_1f"]["rms_um"]) < 1.5, (a, r)
    assert mt.outcome(res)["final"][0] is not None
