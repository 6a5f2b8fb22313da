"""Motion supervision (issue 20, item 6): commanded motion that does not happen stops the insertion.

The attack of the issue: ``robot.kinematics=[[0,0],[0,0],[0,0]]`` was accepted and the controller commanded
0.3 mm/s for the whole run while nothing moved. Now (1) the configuration refuses a kinematics that cannot move
the needle, (2) the controller compares its integrated set-points with the measured travel every cycle
(MOTION_MISMATCH within window / v + lag), (3) the CAN driver does the same per axis (FOLLOWING_ERROR, tested
against simulated drives in ``tests/test_can_master.py`` and in the whole daemon by the fault suite's
``drive_not_following``)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from retinject.config import ConfigError, load_config
from retinject.harness import sim_config
from retinject.rt.control.controller import Controller
from retinject.rt.control.following import MotionSupervisor
from retinject.vocab.records import PumpState, empty_command, empty_feedback
from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate
from retinject.vocab.states import Command, Reason, State

ROOT = Path(__file__).resolve().parents[1]


class Plant:
    """Rigid layers, an axis that follows the set-points exactly unless ``stalled`` (then it stands still) or
    ``drift`` (m/s of motion nobody commanded); estimates every 57 cycles, 30 ms late."""

    def __init__(self, ctl):
        self.c = ctl
        self.est, self.fb, self.out = empty_estimate(), empty_feedback(), empty_command()
        self.fb["drives_ok"] = 1
        self.fb["pump_state"] = int(PumpState.IDLE)
        self.s = 0.0
        self.k = 0
        self.seq = 0
        self.stalled = False
        self.drift = 0.0

    def step(self, cmd=0):
        c, est, fb, out = self.c, self.est, self.fb, self.out
        self.k += 1
        t = self.k * c.dt_ns
        if self.k % 57 == 0:
            self.seq += 1
            tacq = t - 30_000_000
            sa = c.ring.interp(tacq)[0]
            est["frame_seq"] = self.seq
            est["t_acq_ns"] = tacq
            est["flags"] = F_NEEDLE_FOUND | F_LAYERS_FOUND
            est["tip_z_m"] = 0.5e-3 + (sa if sa == sa else 0.0) * c.sin_a
            est["ilm_z_m"] = 1.0e-3
            est["rpe_z_m"] = 1.49e-3
            est["confidence"] = 1.0
            est["tip_conf"] = est["ilm_conf"] = est["rpe_conf"] = 1.0
            est["ilm_median_z_m"] = 1.0e-3
        fb["t_ns"] = t
        fb["s_m"] = self.s
        c.step(t, est, fb, cmd, out)
        if not self.stalled:
            self.s += float(out["v_insert_m_s"]) * c.dt
        self.s += self.drift * c.dt
        return State(int(out["state"]))

    def run_until(self, pred, max_s):
        for _ in range(int(max_s / self.c.dt)):
            st = self.step()
            if pred(st):
                return self.k * self.c.dt
        return None


def _ctl(**over):
    return Controller.from_config(sim_config({"control.auto_start": True, **over}))


def test_a_needle_that_does_not_move_stops_within_the_bound():
    c = _ctl()
    p = Plant(c)
    assert p.run_until(lambda st: st == State.APPROACH, 5.0) is not None
    # wait until the insertion runs at v_max, then the axis stops following (commands accepted, no motion)
    assert p.run_until(lambda st: float(p.out["v_insert_m_s"]) >= 0.999 * c.v_max, 2.0) is not None
    t0 = p.k * c.dt
    p.stalled = True
    t1 = p.run_until(lambda st: st in (State.STOPPING, State.FAULT), 2.0)
    assert t1 is not None, "a needle that does not follow its commands was not stopped"
    sf = c.params
    bound = sf.max_motion_error_m / c.v_max + sf.motion_lag_s + 2 * c.dt
    print(f"no motion at {c.v_max * 1e3:.1f} mm/s detected after {(t1 - t0) * 1e3:.0f} ms (bound {bound * 1e3:.0f} ms)")
    assert t1 - t0 <= bound
    assert int(p.out["reason"]) == Reason.MOTION_MISMATCH
    assert not p.out["flags"] & (1 << 4)  # no back-off with axes that do not follow
    p.run_until(lambda st: st == State.FAULT, 2.0)
    assert State(int(p.out["state"])) == State.FAULT


def test_uncommanded_motion_stops_too():
    c = _ctl(**{"control.auto_start": False})
    p = Plant(c)
    assert p.run_until(lambda st: st == State.IDLE, 2.0) is not None
    for _ in range(500):  # idle, holding still: no fault
        assert p.step() == State.IDLE
    p.drift = 0.1e-3  # the stage creeps at 0.1 mm/s with zero set-points
    t0 = p.k * c.dt
    t1 = p.run_until(lambda st: st in (State.STOPPING, State.FAULT), 2.0)
    assert t1 is not None and int(p.out["reason"]) == Reason.MOTION_MISMATCH
    assert t1 - t0 <= c.params.max_motion_error_m / 0.1e-3 + 2 * c.dt


def test_a_following_needle_is_never_flagged_through_a_whole_insertion():
    c = _ctl(**{"control.auto_inject": True, "control.auto_retract": True, "control.hold_s": 0.5})
    p = Plant(c)
    seen = set()
    infusing = 0
    for _ in range(int(40.0 / c.dt)):
        st = p.step()
        seen.add(st)
        if st in (State.DONE, State.FAULT, State.STOPPING):
            break
        if st == State.INJECT:  # the pump infuses for 0.1 s
            infusing += 1
            p.fb["pump_state"] = int(PumpState.INFUSING if infusing < 50 else PumpState.DONE)
    assert st == State.DONE, (st, Reason(int(p.out["reason"])).name, seen)
    assert abs(c.motion.err_s) < 5e-6


def test_supervisor_tolerates_a_host_pause_below_the_lag():
    m = MotionSupervisor(30e-6, 0.1)
    v = 0.5e-3
    t, s = 1_000_000, 0.0
    m.check(t, s, 0.0, True)
    m.sent(v, 0.0, True)
    for _ in range(100):  # following, 2 ms period
        t += 2_000_000
        assert not m.check(t, s, 0.0, True)
        s += v * 2e-3
        m.sent(v, 0.0, True)
    t += 80_000_000  # an 80 ms pause of the loop: the feedback is one sample old, the set-point kept acting
    assert not m.check(t, s, 0.0, True)
    with pytest.raises(ValueError):
        MotionSupervisor(0.0, 0.1)


@pytest.mark.parametrize("kin,match", [
    ("[[0,0],[0,0],[0,0]]", "insertion column"),  # the attack of the issue: nothing moves
    ("[[0.5,0],[0,0],[0.5,1]]", "length"),  # 1 mm/s commanded, 0.71 mm/s moved
    ("[[0.70710678,0.70710678],[0,0],[0.70710678,0.70710678]]", "parallel"),  # rank 1
    ("[[0.70710678,3.0],[0,0],[0.70710678,1.0]]", "axis_v_limit"),  # beyond the driver's axis limit
])
def test_kinematics_that_cannot_move_the_needle_are_refused(kin, match):
    with pytest.raises(ConfigError, match=match):
        load_config(overrides=[f"robot.kinematics={kin}"])


def test_retinject_config_refuses_the_zero_kinematics_and_a_retract_speed_above_the_limit():
    for ov, what in (("robot.kinematics=[[0,0],[0,0],[0,0]]", "robot.kinematics"),
                     ("control.retract_speed_mm_s=2.0", "safety.v_limit_mm_s")):
        p = subprocess.run([sys.executable, "-m", "retinject.cli", "config", "--set", ov], capture_output=True,
                           text=True, cwd=ROOT, timeout=60)
        assert p.returncode == 2 and what in p.stderr and "Traceback" not in p.stderr, p.stderr
    cfg = load_config(overrides=["robot.kinematics=[[0.70710678,0],[0,0],[0.70710678,0]]"])  # no Z axis: allowed
    assert np.allclose(cfg.robot.kinematics[2], [0.70710678, 0.0])
    with pytest.raises(ConfigError, match="motion_compensation"):
        load_config(overrides=["robot.kinematics=[[0.70710678,0],[0,0],[0.70710678,0]]",
                               "control.motion_compensation=true"])
