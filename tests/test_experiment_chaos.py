"""Randomized fault campaigns (``retinject experiment chaos``): the draw, the invariant checks, a small campaign
with the real perception, replay, and the command line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from retinject.experiments import chaos
from retinject.rt.daemon.faults import ALL_KINDS, LOCKSTEP_KINDS, OPERATOR_KINDS, PUMP_KINDS
from retinject.vocab.states import Reason, State

ROOT = Path(__file__).resolve().parents[1]


def test_draw_is_deterministic_and_covers_every_kind_and_moment():
    assert chaos.draw(7) == chaos.draw(7)
    assert chaos.draw(7) != chaos.draw(8)
    kinds, moments, two = set(), set(), 0
    for s in range(3000):
        d = chaos.draw(s)
        assert d["p"] in (0.4, 0.6) and d["v_max_mm_s"] in (0.3, 0.4)
        assert 1 <= len(d["plan"]) <= 2
        two += len(d["plan"]) == 2
        for f in d["plan"]:
            kinds.add(f["kind"])
            moments.add(f["moment"])
            assert f["moment"] in chaos.KINDS[f["kind"]][1]
            assert f["state"] == chaos.MOMENTS[f["moment"]][0]
        if len(d["plan"]) == 2:  # overlapping: same anchor, the second within 0.3 s of the first
            a, b = d["plan"]
            assert a["kind"] != b["kind"] and 0.0 <= b["delay_s"] - a["delay_s"] <= 0.3 + 1e-9
    # every OCT, perception, CAN/drive and control fault of the suite, and the lockstep-only pump/operator ones
    assert kinds == set(chaos.KINDS) == LOCKSTEP_KINDS - set(chaos.NOT_DRAWN)
    assert (ALL_KINDS | PUMP_KINDS | OPERATOR_KINDS) - set(chaos.NOT_DRAWN) <= kinds
    assert moments == set(chaos.MOMENTS)
    assert 0.25 < two / 3000 < 0.35


class _FakeHooks:
    """A recorded trial made up by hand, to show that ``check`` finds what it must."""

    def __init__(self, states, tip_z, rpe_z, v_cmd, reasons=None):
        n = len(states)
        self.rec = np.zeros(n, np.dtype(list(chaos._REC_FIELDS)))
        self.rec["t_ns"] = np.arange(n) * 2_000_000
        self.rec["cycle"] = np.arange(1, n + 1)
        self.rec["state"] = states
        self.rec["reason"] = reasons if reasons is not None else 0
        self.rec["tip_z"] = tip_z
        self.rec["rpe_z"] = rpe_z
        self.rec["v_cmd"] = v_cmd
        self.n = n
        self.plan, self.fired, self.exceptions = [], [], []
        self.drives_end = {}
        self.dt_ns = 2_000_000
        self.safe_since = int(self.rec["t_ns"][n // 2])
        self.ctl_cycles = n


def _cfg():
    from retinject.config import load_config

    return load_config()


def test_check_finds_a_tip_past_the_rpe_and_motion_deeper_after_a_stop():
    n = 1200
    st = np.full(n, int(State.INSERT))
    st[400:] = int(State.STOPPING)
    st[500:] = int(State.FAULT)
    tip = np.linspace(1.0e-3, 1.3e-3, n)  # keeps going deeper after the stop: 200 um
    rpe = np.full(n, 1.25e-3)
    h = _FakeHooks(st, tip, rpe, np.full(n, 0.1e-3), np.where(st == int(State.INSERT), 10, int(Reason.ESTIMATE_STALE)))
    res = {"seed": 5}
    v = chaos.check(res, h, _cfg())
    inv = {x["invariant"] for x in v}
    assert {"rpe", "deeper"} <= inv, v
    assert all(x["seed"] == 5 for x in v)
    # the same trial with the tip standing still after the stop passes those two
    tip2 = tip.copy()
    tip2[400:] = tip[400]
    v2 = chaos.check({"seed": 5}, _FakeHooks(st, tip2, rpe, np.full(n, 0.1e-3)), _cfg())
    assert not {"rpe", "deeper"} & {x["invariant"] for x in v2}, v2


def test_check_finds_gaps_in_the_record_and_an_unsafe_end():
    n = 800
    st = np.full(n, int(State.INSERT))
    h = _FakeHooks(st, np.full(n, 1e-3), np.full(n, 2e-3), np.zeros(n))
    h.rec["cycle"][300:] += 1  # one cycle missing
    h.safe_since = None
    v = chaos.check({"seed": 1}, h, _cfg())
    inv = {x["invariant"] for x in v}
    assert "record" in inv and "safe_state" in inv, v


# the handful of trials CI runs: short moments of every group, and the regression seed 6 (a bus-off depth
# drive kept moving before the drives' watchdogs ran while off the bus)
CI_SEEDS = (6, 3, 5, 10, 14, 21, 29, 36, 129)


@pytest.fixture(scope="module")
def small_campaign():
    from retinject.experiments.lockstep import model_available

    if not model_available(_cfg()):
        pytest.skip("no segmenter model (models/onnx/segmenter.onnx)")
    summary, results = chaos.run_campaign(0, replay=list(CI_SEEDS), labels="model", workers=1)
    return summary, results


def test_small_campaign_with_the_real_perception_has_no_violations(small_campaign):
    summary, results = small_campaign
    assert summary["trials"] == len(CI_SEEDS)
    assert summary["violations"] == [], summary["violations"]
    for r in results:
        assert r["labels"] == "model"
        assert r["cycles"] > 100 and r["record_sha"]
        assert all(f["fired"] for f in r["faults"]), r["faults"]
        assert r["final_state"] in ("FAULT", "ESTOP", "DONE", "STOPPED")
    by = summary["faults_by_kind"]
    assert by["drive_bus_off"]["detected"] >= 1
    assert {"trials", "violations", "faults_by_kind", "wall_s"} <= set(summary)


def test_replay_reproduces_the_same_record(small_campaign):
    _, results = small_campaign
    r0 = next(r for r in results if r["seed"] == 6)
    r1 = chaos.run_chaos_trial(6, labels="model")
    assert r1["record_sha"] == r0["record_sha"]
    assert r1["faults"] == r0["faults"] and r1["violations"] == []


def test_a_trial_that_raises_is_a_violation_not_a_crash(monkeypatch):
    from retinject.experiments import lockstep

    def boom(spec, hooks=None):
        raise RuntimeError("controller blew up")
    monkeypatch.setattr(lockstep, "run_trial", boom)
    r = chaos.run_chaos_trial(3, labels="truth")
    assert [x["invariant"] for x in r["violations"]] == ["exception"]
    assert "controller blew up" in r["violations"][0]["detail"] and r["violations"][0]["seed"] == 3


@pytest.mark.parametrize("argv, msg", [(["--trials", "0"], "--trials"), (["--seed", "-1"], "--seed"),
                                       (["--workers", "0"], "--workers")])
def test_cli_rejects_bad_arguments_with_one_line(argv, msg, tmp_path):
    p = subprocess.run([sys.executable, "-m", "retinject.cli", "experiment", "chaos", *argv, "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_cli_replay_prints_the_json_summary(tmp_path):
    p = subprocess.run([sys.executable, "-m", "retinject.cli", "experiment", "chaos", "--replay", "10", "--json",
                        "--labels", "truth", "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["trials"] == 1 and s["violations"] == [] and s["replayed"][0]["seed"] == 10
    assert s["replayed"][0]["record_sha"]
    assert (tmp_path / "trials.jsonl").exists() and (tmp_path / "summary.json").exists()


@pytest.mark.parametrize("paused, late", [(True, False), (False, True)])
def test_detection_bound_of_an_image_fault_starts_when_the_insertion_resumes(paused, late):
    """An OCT fault while PAUSED is seen on RESUME (the needle holds still meanwhile, the image is not watched);
    the same delay from a moving insertion violates the bound."""
    n = 2500
    st = np.full(n, int(State.INSERT))
    i_f, i_stop = 500, 500 + 800  # fault at 1 s, stop 1.6 s later (bound for oct_stop ~710 ms)
    if paused:
        st[400:1250] = int(State.PAUSED)  # resumed at 2.5 s, stopped 0.1 s later
    st[i_stop:] = int(State.FAULT)
    reasons = np.where(st == int(State.FAULT), int(Reason.ESTIMATE_STALE), 0)
    h = _FakeHooks(st, np.full(n, 1e-3), np.full(n, 2e-3), np.zeros(n), reasons)
    f = {"kind": "oct_stop", "state": "INSERT", "delay_s": 0.5, "moment": "inside", "idx": 0,
         "fired_ns": int(h.rec["t_ns"][i_f]), "state_at_fire": State(int(st[i_f])).name}
    h.plan, h.fired = [f], [f]
    v = chaos.check({"seed": 9}, h, _cfg())
    assert ("detected" in {x["invariant"] for x in v}) is late, v


def test_a_cycle_counted_bound_is_read_in_the_records_cycles():
    """Found by a 500-trial campaign (seed 112): a drive off the bus during an overrun storm (each cycle 7.6 ms
    late) was stopped 144 ms after it, within the 50 cycles its 100 ms bound is at the 2 ms period; cycles on
    time keep the bound in ms, and too few cycles recorded leave it as documented."""
    dt = 2_000_000
    t = np.arange(0, 400) * dt
    assert chaos._bound_in_cycles(t, int(t[100]), 100.0, dt) == pytest.approx(100.0)
    late = np.r_[np.arange(0, 100) * dt, 100 * dt + np.arange(1, 301) * (dt + 7_600_000)]
    b = chaos._bound_in_cycles(late, int(late[100]), 100.0, dt)
    assert b == pytest.approx(50 * 9.6, rel=1e-6) and b > 144.0
    assert chaos._bound_in_cycles(t[:120], int(t[100]), 100.0, dt) == 100.0
    assert set(chaos.CYCLE_COUNTED) <= set(chaos.KINDS)


def test_a_drive_off_the_bus_stopped_late_on_time_cycles_is_still_a_violation():
    """The same 144 ms with the cycles on time (no storm) is beyond the bound."""
    n = 2500
    st = np.full(n, int(State.INSERT))
    i_f, i_stop = 500, 500 + 72  # 72 cycles of 2 ms = 144 ms
    st[i_stop:] = int(State.FAULT)
    reasons = np.where(st == int(State.FAULT), int(Reason.TPDO_TIMEOUT), 0)
    h = _FakeHooks(st, np.full(n, 1e-3), np.full(n, 2e-3), np.zeros(n), reasons)
    f = {"kind": "drive_bus_off", "state": "INSERT", "delay_s": 0.5, "moment": "inside", "idx": 0, "node": 2,
         "duration_s": 1.0, "fired_ns": int(h.rec["t_ns"][i_f]), "state_at_fire": State(int(st[i_f])).name}
    h.plan, h.fired = [f], [f]
    v = chaos.check({"seed": 9}, h, _cfg())
    assert any(x["invariant"] == "detected" and "drive_bus_off" in x["detail"] for x in v), v


def test_a_drive_that_goes_deaf_during_the_stop_may_run_on_for_its_watchdog_but_no_longer():
    """Found by a 500-trial campaign (seed 294, eye_jump + bus_error): the master went bus-off 50 ms into an
    eye-jump stop, and the drives ran on at that moment's speed (0.10 mm/s axially) until their SYNC watchdog
    stopped them 100 ms later: 17.7 um deeper, against a braking distance of 13.8 um. That is the drive's last
    line working; running on for three watchdog periods is not."""
    from retinject.drivers.can.drive_sim import SYNC_WATCHDOG_MIN_S

    dt = 2_000_000
    n, i_stop, i_f = 1500, 400, 425
    st = np.full(n, int(State.INSERT))
    st[i_stop:] = int(State.STOPPING)
    st[i_stop + 150:] = int(State.FAULT)
    v_z = 0.1e-3  # m/s, axial
    runs_on = int(SYNC_WATCHDOG_MIN_S * 1e9 / dt)

    def deeper(cycles_on, deaf=True):
        tip = 1.0e-3 + v_z * np.arange(n) * dt * 1e-9
        stop_at = i_f + cycles_on
        tip[stop_at:] = tip[stop_at]  # runs on at the fault's speed, then stands
        h = _FakeHooks(st, tip, np.full(n, 2.0e-3), np.zeros(n),
                       np.where(st == int(State.INSERT), 0, int(Reason.EYE_JUMP)))
        f = {"kind": "bus_error", "state": "INSERT", "delay_s": 0.29, "moment": "ilm_contact",
             "bus_state": "off" if deaf else "passive", "fired_ns": int(h.rec["t_ns"][i_f]),
             "state_at_fire": "STOPPING", "detect": "none"}
        h.plan, h.fired = [f], [f]
        return "deeper" in {x["invariant"] for x in chaos.check({"seed": 294}, h, _cfg())}

    assert not deeper(runs_on)
    assert deeper(runs_on, deaf=False)  # a drive that hears the stop has no such excuse
    assert deeper(3 * runs_on)
