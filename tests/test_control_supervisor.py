"""Supervisor: every operator command in every state, allowed and refused, on the real controller."""
import pytest

from retinject.harness import rigid_trial, sim_config
from retinject.vocab.records import CF_REFUSED
from retinject.rt.control.supervisor import Supervisor, command_allowed, transition_allowed
from retinject.vocab.states import Command as C
from retinject.vocab.states import Reason as R
from retinject.vocab.states import Refusal
from retinject.vocab.states import State as S


def cfg(**o):
    base = {"control.auto_start": False, "control.auto_inject": False, "control.auto_retract": False, "control.hold_s": 0.2,
            "control.v_max_mm_s": 0.4, "pump.volume_ul": 5.0, "control.retract_mm": 0.2}
    base.update({f"control.{k}": v for k, v in o.items()})
    return sim_config(base)


def loop_in(state):
    """A closed loop (rigid eye) driven into ``state``."""
    lp = rigid_trial(cfg(), start_height_m=0.08e-3)
    lp.begin(60.0, record=False)
    if state == S.INIT:
        lp.robot.ok = False
        lp.cycle()
        return lp
    lp.run_until(S.IDLE)
    lp.run_until(S.IDLE, 0.3)  # let an estimate arrive
    for _ in range(100):
        if lp.controller.has_est:
            break
        lp.cycle()
    if state == S.IDLE:
        return lp
    if state == S.ESTOP:
        assert lp.cycle(C.ESTOP) == S.ESTOP
        return lp
    assert lp.cycle(C.START) == S.APPROACH
    if state == S.APPROACH:
        return lp
    if state == S.STOPPING:
        for _ in range(150):  # up to speed first, so the stop lasts ~100 cycles
            lp.cycle()
        assert lp.cycle(C.STOP) == S.STOPPING
        return lp
    if state == S.FAULT:  # a stop for a fault (the daemon's: a child died) ends in FAULT
        lp.cycle(C.STOP, R.PERCEPTION_DEAD)
        assert lp.run_until(S.FAULT, 2.0) == S.FAULT and lp.out["reason"] == R.PERCEPTION_DEAD
        return lp
    if state == S.STOPPED:  # an operator stop (nothing failed) ends in STOPPED
        lp.cycle(C.STOP)
        assert lp.run_until(S.STOPPED, 2.0) == S.STOPPED and lp.out["reason"] == R.OPERATOR_STOP
        return lp
    if state == S.HOMING:
        for _ in range(150):  # away from the start pose (still above the ILM)
            lp.cycle()
        lp.cycle(C.STOP)
        assert lp.run_until(S.STOPPED, 2.0) == S.STOPPED
        assert lp.cycle(C.RESET) == S.HOMING  # stopped before the ILM: a reset brings the needle back to its start pose
        return lp
    assert lp.run_until(S.INSERT, 10.0) == S.INSERT
    if state == S.INSERT:
        return lp
    if state == S.PAUSED:
        assert lp.cycle(C.PAUSE) == S.PAUSED
        return lp
    assert lp.run_until(S.HOLD, 20.0) == S.HOLD
    if state == S.HOLD:
        return lp
    assert lp.cycle(C.INJECT) == S.INJECT
    if state == S.INJECT:
        return lp
    assert lp.run_until(S.INJECTED, 20.0) == S.INJECTED
    if state == S.INJECTED:
        return lp
    assert lp.cycle(C.RETRACT) == S.RETRACT
    if state == S.RETRACT:
        return lp
    assert lp.run_until(S.DONE, 20.0) == S.DONE
    return lp


# (state, command) -> expected state right after, for the accepted ones; written out by hand
ACCEPTED = {
    (S.IDLE, C.START): S.APPROACH,
    (S.APPROACH, C.PAUSE): S.PAUSED, (S.INSERT, C.PAUSE): S.PAUSED, (S.HOLD, C.PAUSE): S.PAUSED,
    (S.PAUSED, C.RESUME): S.INSERT,  # paused from INSERT
    (S.APPROACH, C.STOP): S.STOPPING, (S.INSERT, C.STOP): S.STOPPING, (S.PAUSED, C.STOP): S.STOPPING,
    (S.HOLD, C.STOP): S.STOPPING, (S.INJECT, C.STOP): S.STOPPING, (S.INJECTED, C.STOP): S.STOPPING,
    (S.RETRACT, C.STOP): S.STOPPING,
    (S.APPROACH, C.RETRACT): S.RETRACT, (S.INSERT, C.RETRACT): S.RETRACT, (S.PAUSED, C.RETRACT): S.RETRACT,
    (S.HOLD, C.RETRACT): S.RETRACT, (S.INJECTED, C.RETRACT): S.RETRACT, (S.FAULT, C.RETRACT): S.RETRACT,
    (S.STOPPED, C.RETRACT): S.RETRACT,
    (S.HOLD, C.INJECT): S.INJECT,
    # a reset: back to the start pose (already there in IDLE: INIT at once, waiting to be armed); refused in
    # DONE here because this trial's short retraction (0.2 mm) leaves the needle in the retina
    # (FAULT and ESTOP here: stopped right after the start, still at the start pose)
    (S.IDLE, C.RESET): S.INIT, (S.FAULT, C.RESET): S.INIT, (S.ESTOP, C.RESET): S.INIT, (S.STOPPED, C.RESET): S.INIT,
    (S.HOMING, C.STOP): S.STOPPING,
}
for st in S:
    if st != S.ESTOP:
        ACCEPTED[(st, C.ESTOP)] = S.ESTOP

@pytest.mark.parametrize("state", list(S), ids=[s.name for s in S])
def test_commands_in_state(state):
    """Every refused command leaves the state as it is (recorded); every accepted one goes where it should."""
    lp = loop_in(state)
    assert lp.controller.state == state
    refused = [c for c in C if c != C.NONE and (state, c) not in ACCEPTED]
    for n, cmd in enumerate(refused, 1):
        assert lp.cycle(cmd) == state, f"{cmd.name} in {state.name} should be refused"
        assert lp.out["flags"] & CF_REFUSED and lp.out["refused_cmd"] == cmd
        assert lp.controller.refused_count == n
        assert lp.controller.refusal == (Refusal.WRONG_STATE if not command_allowed(state, cmd) else Refusal.TRANSITION)
    lp.cycle()
    assert not lp.out["flags"] & CF_REFUSED and lp.out["refused_cmd"] == 0
    for cmd in [c for c in C if (state, c) in ACCEPTED]:
        lp = loop_in(state)
        at_rest = lp.controller.smoother.at_rest()
        got = lp.cycle(cmd)
        out = lp.out
        want = ACCEPTED[(state, cmd)]
        if want == S.STOPPING and at_rest:  # a stop from rest completes in the same cycle
            want = S.STOPPED
        assert got == want, f"{cmd.name} in {state.name}"
        assert not out["flags"] & CF_REFUSED and out["refused_cmd"] == 0
        assert out["reason"] != R.NONE
        if cmd == C.ESTOP:
            assert out["quick_stop"] == 1 and out["reason"] == R.OPERATOR_ESTOP


def test_start_refused_without_fresh_estimate():
    lp = rigid_trial(cfg())
    lp.estimates.enabled = False
    lp.begin(10.0, record=False)
    lp.run_until(S.IDLE)
    for _ in range(50):
        lp.cycle()
    assert lp.cycle(C.START) == S.IDLE and lp.out["refused_cmd"] == C.START
    assert lp.controller.refusal == Refusal.NO_FRESH_ESTIMATE


@pytest.mark.parametrize("reason,final", [(R.OPERATOR_STOP, S.STOPPED), (R.SIGNAL_STOP, S.STOPPED),
                                          (R.MAX_DURATION, S.STOPPED), (R.PERCEPTION_DEAD, S.FAULT),
                                          (R.TELEMETRY_FAULT, S.FAULT)])
def test_controlled_stop_ends_in_stopped_unless_a_fault(reason, final):
    """A stop records its own reason; it ends in FAULT only when that reason is a fault (issue 20, item 12)."""
    lp = loop_in(S.APPROACH)
    for _ in range(150):
        lp.cycle()
    assert lp.cycle(C.STOP, reason) == S.STOPPING and lp.out["reason"] == reason
    assert lp.run_until(final, 3.0) == final and lp.out["reason"] == reason
    assert abs(lp.out["v_insert_m_s"]) < 1e-12
    assert lp.cycle(C.RETRACT) == S.RETRACT  # the operator may back out after either


def test_resume_returns_to_paused_state_and_pause_holds_still():
    lp = loop_in(S.APPROACH)
    lp.cycle(C.PAUSE)
    for _ in range(300):
        lp.cycle()
    assert abs(lp.out["v_insert_m_s"]) < 1e-12
    assert lp.cycle(C.RESUME) == S.APPROACH and lp.out["reason"] == R.OPERATOR_RESUME


def test_transition_table():
    assert transition_allowed(S.INSERT, S.HOLD) and not transition_allowed(S.IDLE, S.HOLD)
    assert not transition_allowed(S.INJECT, S.RETRACT)  # stop the pump first
    for st in S:
        assert transition_allowed(st, S.ESTOP) == (st != S.ESTOP)
    assert not transition_allowed(S.ESTOP, S.IDLE) and not transition_allowed(S.DONE, S.APPROACH)
    sup = Supervisor()
    assert not sup.go(S.HOLD, R.TARGET_REACHED, 1) and sup.illegal == 1 and sup.state == S.INIT
    assert sup.go(S.IDLE, R.DRIVES_READY, 2) and sup.reason == R.DRIVES_READY and sup.since_ns == 2


def _stop_time_s(late_periods: int) -> tuple[float, float]:
    """STOP at full approach speed; every cycle after it takes ``1 + late_periods`` control periods (overruns).
    Returns (simulated time to rest, travel during the stop in m)."""
    lp = loop_in(S.APPROACH)
    for _ in range(150):
        lp.cycle()
    ctl = lp.controller
    s0 = lp.robot.tip_xyz()[2]
    t0 = lp.clock.now_ns()
    st = lp.cycle(C.STOP)
    assert st == S.STOPPING
    while st == S.STOPPING and lp.clock.now_ns() - t0 < 2e9:
        lp.robot.step(ctl.dt * late_periods)  # the drives hold the last set-point while the cycle overruns
        lp.clock.advance(ctl.dt_ns * late_periods)
        st = lp.cycle()
    return (lp.clock.now_ns() - t0) * 1e-9, lp.robot.tip_xyz()[2] - s0


def test_a_stop_decelerates_in_real_time_when_cycles_overrun():
    """Regression (found by ``retinject experiment chaos``, seed 129): during an overrun storm each control step
    covered 3 periods but the smoother advanced one, so the jerk-limited stop took 3x as long and travelled 3x
    as far (10 um past the braking distance at 0.1 mm/s)."""
    t1, d1 = _stop_time_s(0)
    t3, d3 = _stop_time_s(2)
    assert d1 > 5e-6  # it was moving
    assert abs(t3 - t1) <= 0.02, (t1, t3)  # the same stop in time (a few late periods of rounding)
    assert d3 <= d1 * 1.15 + 1e-6, (d1, d3)
