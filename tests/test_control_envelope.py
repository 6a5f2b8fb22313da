"""Safety envelope: each rule triggers a jerk-limited stop with its reason (closed loop, rigid eye)."""
import math

import numpy as np
import pytest

from retinject.config import load_config
from retinject.harness import rigid_trial, sim_config
from retinject.rt.control.controller import Controller
from retinject.rt.control.envelope import Envelope
from retinject.rt.control.params import ControllerParams, EnvelopeParams
from retinject.vocab.records import CF_BACKOFF, CF_SPEED_CLAMPED, empty_command, empty_feedback
from retinject.vocab.estimate import empty_estimate
from retinject.vocab.states import Reason as R
from retinject.vocab.states import State as S

DT = 0.002


def loop(**o):
    base = {"control.hold_s": 0.3, "pump.volume_ul": 5.0}
    base.update(o)
    eye = base.pop("eye", {})
    return rigid_trial(sim_config(base), **eye)


def assert_jerk_limited(lp):
    log = lp.log
    c = lp.controller
    v, a = log[:, 2], log[:, 3]
    assert np.nanmax(np.abs(v)) <= c.env.v_limit * (1 + 1e-9)
    assert np.nanmax(np.abs(a)) <= c.a_max * (1 + 1e-6)
    assert np.nanmax(np.abs(np.diff(a))) / DT <= c.j_max * (1 + 1e-6)


def stop_reason(lp, until=S.FAULT, max_s=30.0):
    st = lp.run_until({until, S.DONE}, max_s)
    res = lp.finish()
    return st, res


def test_stale_estimate_stops():
    lp = loop(**{"safety.max_estimate_age_frames": 3.0})
    lp.begin(30.0)
    assert lp.run_until(S.INSERT, 10.0) == S.INSERT
    lp.estimates.enabled = False  # perception stalls
    t0 = lp.clock.now_ns()
    age0 = lp.out["est_age_ns"].item()
    while lp.out["state"] == S.INSERT:
        lp.cycle()
    assert lp.out["state"] == S.STOPPING and lp.out["reason"] == R.ESTIMATE_STALE
    limit = lp.controller.env.max_age_ns
    assert limit == pytest.approx(3 * 0.115e9)
    waited = lp.clock.now_ns() - t0
    assert age0 + waited > limit and age0 + waited - 2 * DT * 1e9 <= limit  # stops in the first cycle past the limit
    st, _ = stop_reason(lp)
    assert st == S.FAULT and lp.out["reason"] == R.ESTIMATE_STALE
    assert_jerk_limited(lp)


def test_invalid_frames_stop():
    lp = loop(**{"safety.max_invalid_frames": 2})
    lp.begin(30.0)
    lp.run_until(S.INSERT, 10.0)
    lp.estimates.dropout = 1.0  # every frame from now on: no needle
    st, _ = stop_reason(lp)
    assert st == S.FAULT and lp.out["reason"] == R.NO_NEEDLE
    assert_jerk_limited(lp)


def test_single_invalid_frame_is_tolerated():
    # up to 2 lost frames in a row are tolerated with an age limit of 5 frame periods
    lp = loop(**{"safety.max_invalid_frames": 3, "safety.max_estimate_age_frames": 5.0})
    lp.estimates.drop_frames = {8, 12, 13, 20, 21, 25}
    r = lp.run(30.0, until_state=S.INJECTED)
    assert r.reached, r.transitions


@pytest.mark.parametrize("field", ["tip_conf", "ilm_conf", "rpe_conf"])
def test_low_confidence_estimate_is_treated_as_stale(field):
    """A tip or layer the geometry is not confident of (filled far from any observation, an end resting on other
    slices alone) is not steered by: the trusted estimate in use ages and the stop is ESTIMATE_STALE, jerk-limited,
    although every frame is valid (overall confidence above min_confidence, so not ESTIMATE_INVALID)."""
    lp = loop(**{"safety.max_estimate_age_frames": 3.0, "safety.max_invalid_frames": 2})
    lp.begin(30.0)
    assert lp.run_until(S.INSERT, 10.0) == S.INSERT
    lp.estimates.low_conf = {field: 0.1, "confidence": 0.5}
    t0 = lp.clock.now_ns()
    while lp.out["state"] == S.INSERT:
        lp.cycle()
    assert lp.out["state"] == S.STOPPING and lp.out["reason"] == R.ESTIMATE_STALE
    assert lp.clock.now_ns() - t0 <= lp.controller.env.max_age_ns + 2 * DT * 1e9
    st, _ = stop_reason(lp)
    assert st == S.FAULT and lp.out["reason"] == R.ESTIMATE_STALE
    assert_jerk_limited(lp)


def test_low_confidence_for_a_frame_or_two_is_tolerated():
    lp = loop(**{"safety.max_estimate_age_frames": 5.0})
    lp.estimates.low_conf = {"rpe_conf": 0.05}
    lp.estimates.low_conf_frames = {8, 12, 13, 20, 21, 25}
    r = lp.run(30.0, until_state=S.INJECTED)
    assert r.reached, r.transitions


def test_envelope_trusts_by_each_confidence():
    env = Envelope(EnvelopeParams.from_config(load_config()), 0.115)
    assert env.trusted(0.9, 0.9, 0.9)
    for bad in ((0.1, 0.9, 0.9), (0.9, 0.1, 0.9), (0.9, 0.9, 0.1), (math.nan, 0.9, 0.9), (0.9, 0.9, math.nan)):
        assert not env.trusted(*bad), bad


def test_depth_limit_stops_and_backs_off():
    # (the tip-jump gate off: it would not take a tip that jumps 460 um against the robot; next test)
    lp = loop(**{"safety.max_tip_jump_um": 2000.0})
    lp.begin(30.0)
    lp.run_until(S.INSERT, 10.0)
    lp.estimates.tip_bias_m = 0.46e-3  # estimates now say the tip is 460 um deeper than it is
    while lp.out["state"] in (S.INSERT, S.HOLD):
        lp.cycle()
    assert lp.out["state"] == S.STOPPING and lp.out["reason"] == R.MAX_REL_DEPTH
    s0 = lp.fb["s_m"].item()
    saw_backoff = False
    while lp.out["state"] == S.STOPPING:
        lp.cycle()
        saw_backoff |= bool(lp.out["flags"] & CF_BACKOFF)
    assert lp.out["state"] == S.FAULT and saw_backoff
    backed = s0 - lp.fb["s_m"].item()
    assert backed == pytest.approx(lp.controller.backoff_dist, abs=15e-6)
    lp.finish()
    assert_jerk_limited(lp)


def test_a_tip_that_jumps_against_the_robot_is_not_taken():
    """The same 460 um jump with the gate on (safety.max_tip_jump_um 60): a rigid needle held by the robot cannot
    jump, so the estimates are not taken; the one in use ages and the insertion stops (ESTIMATE_STALE) without
    moving on the wrong tip."""
    lp = loop()
    lp.begin(30.0)
    lp.run_until(S.INSERT, 10.0)
    n0 = lp.controller.tip_jumps
    lp.estimates.tip_bias_m = 0.46e-3
    while lp.out["state"] in (S.INSERT, S.HOLD):
        lp.cycle()
    assert lp.out["state"] == S.STOPPING and lp.out["reason"] == R.ESTIMATE_STALE
    assert lp.controller.tip_jumps - n0 >= 3
    while lp.out["state"] == S.STOPPING:
        lp.cycle()
    assert lp.out["state"] == S.FAULT
    lp.finish()
    assert_jerk_limited(lp)


def test_the_tip_reference_is_built_anew_at_rest_but_not_in_an_insertion():
    """In IDLE (the robot at rest, no insertion) three estimates in a row that the gate refuses mean the reference
    is what is wrong (built from wrong estimates, or the needle moved by hand): it is built anew from the next
    ones, so the insertion can start; in an insertion they are never taken (test above)."""
    lp = loop(**{"control.auto_start": False})
    lp.begin(30.0)
    for _ in range(500):  # 1 s in IDLE: estimates taken, the reference built
        lp.cycle()
    assert lp.out["state"] == S.IDLE and lp.controller.f_n == 3
    lp.estimates.tip_bias_m = 0.2e-3  # from now on every tip is 200 um off (as if the needle had been moved)
    n0 = lp.controller.tip_jumps
    for _ in range(1000):
        lp.cycle()
    assert lp.out["state"] == S.IDLE
    assert lp.controller.tip_jumps - n0 == 3  # three refused, then the reference was rebuilt from the next three
    assert lp.controller.f_n == 3 and lp.controller.has_est
    age = (lp.clock.now_ns() - lp.controller.e_tacq) * 1e-9
    assert age < 0.5, age  # the estimate in use is fresh again: START is possible
    lp.finish()


def test_the_tip_reference_is_kept_while_paused_in_the_tissue():
    from retinject.vocab.states import Command

    lp = loop()
    lp.begin(30.0)
    lp.run_until(S.INSERT, 10.0)
    lp.cycle(int(Command.PAUSE))
    lp.run_until(S.PAUSED, 2.0)
    assert lp.out["state"] == S.PAUSED
    n0 = lp.controller.tip_jumps
    lp.estimates.tip_bias_m = -0.2e-3  # the tip cut short from now on: steering by it would go deeper
    for _ in range(1000):  # 2 s, ~17 frames
        lp.cycle()
    assert lp.controller.tip_jumps - n0 >= 12  # every one refused: no rebuild in the tissue
    lp.finish()


def test_rpe_proximity_stops_and_backs_off():
    # min RPE distance 250 um: the p=0.6 layer (196 um above the RPE) cannot be reached
    lp = loop(**{"safety.min_rpe_distance_um": 250.0})
    r = lp.run(30.0)
    assert r.final_state == "FAULT" and r.final_reason == "RPE_PROXIMITY"
    assert (lp.log[:, 11].astype(int) & CF_BACKOFF).any()
    assert not r.past_rpe and r.max_rel_depth < 0.6
    assert_jerk_limited(lp)


def test_max_insertion_stops():
    lp = loop(**{"safety.max_insertion_um": 100.0})
    r = lp.run(30.0)
    assert r.final_reason == "MAX_INSERTION" and r.final_state == "FAULT"
    travel = lp.controller.s_contact
    assert lp.fb["s_m"].item() - travel < 100e-6 + 20e-6  # stopped within a braking distance of the limit
    assert_jerk_limited(lp)


def test_drive_fault_stops():
    lp = loop()
    lp.begin(30.0)
    lp.run_until(S.INSERT, 10.0)
    lp.robot.ok = False
    lp.robot.fault_reason = R.HEARTBEAT_LOST
    lp.cycle()
    assert lp.out["state"] in (S.STOPPING, S.FAULT) and lp.out["reason"] == R.HEARTBEAT_LOST
    lp.cycle(5)  # RETRACT with faulted drives: refused
    assert lp.out["refused_cmd"] == 5


def test_overrun_storm_stops():
    lp = loop()
    lp.begin(30.0)
    lp.run_until(S.APPROACH, 5.0)
    lp.robot.overruns = 51
    lp.cycle()
    assert lp.out["reason"] == R.OVERRUN


def test_eye_jump_stops():
    jump = lambda t: 0.0 if t < 1.0 else 200e-6  # noqa: E731
    lp = loop(eye={"offset_m": jump})
    r = lp.run(30.0)
    assert r.final_reason == "EYE_JUMP"


def test_pump_stall_is_a_fault():
    lp = loop()
    lp.begin(40.0)
    assert lp.run_until(S.INJECT, 30.0) == S.INJECT
    for _ in range(30):
        lp.cycle()
    lp.pump_device.stall()
    st = lp.run_until(S.FAULT, 2.0)
    assert st == S.FAULT and lp.out["reason"] == R.PUMP_FAULT and lp.out["pump_cmd"] == 2


def test_speed_clamp_recorded():
    # motion compensation asked to follow a 0.8 mm/s eye drift (the drift part is not limited like the
    # oscillators): Z speed clamped to v_limit and recorded
    fast = lambda t: 0.8e-3 * t  # noqa: E731
    lp = loop(**{"control.motion_compensation": True, "safety.max_eye_jump_um": 2000.0, "control.mc_gain": 20.0,
                 "motion.warmup_s": 1.0}, eye={"offset_m": fast})
    lp.begin(5.0)
    for _ in range(2000):
        lp.cycle()
    lp.finish()
    flags = lp.log[:, 11].astype(int)
    assert (flags & CF_SPEED_CLAMPED).any()
    assert np.nanmax(np.abs(lp.log[:, 4])) <= lp.controller.env.v_limit * (1 + 1e-9)
    assert lp.controller.clamp_count > 0


def test_envelope_unit_rules():
    env = Envelope(EnvelopeParams.from_config(load_config(overrides=["safety.max_estimate_age_frames=3.0"])), 0.1)
    ok = dict(state=int(S.INSERT), drives_ok=1, drive_reason=0, fb_finite=True, overruns=0, has_est=True, age_ns=10**8,
              invalid_count=0, invalid_reason=int(R.NO_LAYERS), eye_jump=False, rel_depth=0.5, rpe_gap_m=100e-6,
              contacted=True, travel_m=100e-6)
    assert env.check(**ok) == (0, False)
    cases = [({"age_ns": 301_000_000}, R.ESTIMATE_STALE, False), ({"has_est": False}, R.ESTIMATE_STALE, False),
             ({"invalid_count": 3}, R.NO_LAYERS, False), ({"rel_depth": 0.91}, R.MAX_REL_DEPTH, True),
             ({"rpe_gap_m": 29e-6}, R.RPE_PROXIMITY, True), ({"travel_m": 801e-6}, R.MAX_INSERTION, False),
             ({"drives_ok": 0}, R.DRIVE_FAULT, False), ({"drives_ok": 0, "drive_reason": int(R.BUS_OFF)}, R.BUS_OFF, False),
             ({"fb_finite": False}, R.DRIVE_FAULT, False), ({"overruns": 51}, R.OVERRUN, False),
             ({"eye_jump": True}, R.EYE_JUMP, False), ({"image_stuck": True}, R.IMAGE_NOT_FOLLOWING, False)]
    for change, reason, back in cases:
        assert env.check(**{**ok, **change}) == (int(reason), back), change
    # estimate rules do not apply while retracting; depth rules do not either
    assert env.check(**{**ok, "state": int(S.RETRACT), "age_ns": 10**10, "rel_depth": 0.95}) == (0, False)
    assert env.clamp(1.0) == env.v_limit and env.clamp(-1.0) == -env.v_limit and env.clamp(1e-4) == 1e-4
    with pytest.raises(ValueError, match="frame period"):
        Envelope(EnvelopeParams.from_config(load_config()), 0.0)


def test_controller_never_raises_on_garbage():
    c = Controller.from_config(sim_config({}))
    est, fb, out = empty_estimate(), empty_feedback(), empty_command()
    rng = np.random.default_rng(1)
    fb["drives_ok"] = 1
    for k in range(3000):
        t = (k + 1) * 2_000_000
        if k % 50 == 0:
            est["frame_seq"] = k
            est["flags"] = rng.integers(0, 256)
            for f in ("tip_z_m", "ilm_z_m", "rpe_z_m", "confidence", "ilm_median_z_m"):
                est[f] = rng.choice([np.nan, np.inf, -1.0, 0.0, 1e-3, rng.normal(1e-3, 1e-3)])
            est["t_acq_ns"] = rng.choice([0, t, t + 10**9, t - 10**8])
        fb["t_ns"] = t
        fb["s_m"] = rng.choice([np.nan, 0.0, 1e-4, np.inf])
        fb["drives_ok"] = rng.integers(0, 2)
        c.step(t, est, fb, int(rng.integers(0, 9)), out)
        assert np.isfinite(out["v_insert_m_s"]) and abs(out["v_insert_m_s"]) <= c.env.v_limit


def test_wrong_record_types_are_named_once_at_first_step():
    c = Controller.from_config(sim_config({}))
    est, fb, out = empty_estimate(), empty_feedback(), empty_command()
    with pytest.raises(TypeError, match="expected a record of the control dtype"):
        c.step(1, est, np.zeros((), dtype=[("x", "f8")]), 0, out)
    with pytest.raises(TypeError, match="got list"):
        c.step(1, est, fb, 0, [])
    # read-only or one-element records still work (slow path)
    ro = empty_feedback()
    ro["drives_ok"] = 1
    ro.flags.writeable = False
    out1 = np.zeros(1, dtype=out.dtype)
    c.step(2_000_000, est, ro, 0, out1)
    assert out1[0]["state"] == S.IDLE and out1[0]["cycle"] == 1  # the refused calls changed nothing


def test_controller_takes_its_own_parameter_record():
    """The controller is built from a frozen ``ControllerParams`` record, not the configuration; the estimate-age
    limit counts in the frame period the record carries (the OCT source's), not sim.frame_period_ms."""
    import dataclasses

    cfg = sim_config({})
    with pytest.raises(TypeError, match="ControllerParams"):
        Controller(cfg)
    with pytest.raises(TypeError, match="EnvelopeParams"):
        Envelope(cfg, 0.115)
    p = ControllerParams.from_config(cfg)
    assert p.frame_period_ns == 115_000_000 and p.v_max_m_s == pytest.approx(0.3e-3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.v_max_m_s = 1.0
    with pytest.raises(ValueError, match="frame period"):
        ControllerParams.from_config(cfg, frame_period_ns=0)
    slow = Controller(p.with_frame_period(250_000_000))  # a 4 Hz source
    assert slow.env.max_age_ns == int(round(cfg.safety.max_estimate_age_frames * 0.25e9))
    assert Controller(p).env.max_age_ns == int(round(cfg.safety.max_estimate_age_frames * 0.115e9))


def test_eye_jump_reads_the_motion_models_position_not_the_median_ilm():
    """With a motion model in the records, EYE_JUMP compares its eye positions (the median ILM of a tilted retina
    moves with the columns the segmentation labels, 26 rows = 86 um between frames of a still eye under random
    appearance); without one, the median ILM; a change of source is not a jump."""
    from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, MO_VALID

    c = Controller.from_config(sim_config({}))
    c.reset(0)
    rec = empty_estimate()

    def take(k, med_um, eye_um=None):
        rec["flags"] = F_NEEDLE_FOUND | F_LAYERS_FOUND
        rec["tip_z_m"], rec["ilm_z_m"], rec["rpe_z_m"] = 0.9e-3, 0.6e-3, 1.05e-3
        rec["confidence"] = rec["tip_conf"] = rec["ilm_conf"] = rec["rpe_conf"] = 1.0
        rec["t_acq_ns"] = (k + 1) * 115_000_000
        rec["frame_seq"] = k
        rec["ilm_median_z_m"] = med_um * 1e-6
        rec["mo_flags"] = MO_VALID if eye_um is not None else 0
        rec["mo_z_m"], rec["mo_a1_m"], rec["mo_a2_m"] = ((eye_um or 0.0) - 3.0) * 1e-6, 2e-6, 1e-6
        t = rec.reshape(1).view(np.recarray)[0]
        assert c._take_estimate(t, (k + 2) * 115_000_000)
        return c.eye_jump

    assert not take(0, 590, 0.0)
    assert not take(1, 680, 0.0)  # the median jumps 90 um, the model's eye stays: no jump
    assert not take(2, 420, 5.0)  # 260 um: still the model's 5 um
    assert take(3, 590, 305.0)  # the model's eye moves 300 um: a jump
    c._forget_insertion()
    assert not take(4, 590)  # no model: the median
    assert take(5, 760)  # 170 um > safety.max_eye_jump_um (150)
    c._forget_insertion()
    assert not take(6, 590, 0.0)
    assert not take(7, 900)  # the source changed (model -> median): a new reference, not a jump
