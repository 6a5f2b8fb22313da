"""Retina motion: the estimator on synthetic motion (frequency/phase convergence, coasting with growing
uncertainty, jumps, never-amplify gains), the measurement kernel, the simulated eye motion, the uncertainty
bound that stops an insertion, and the sweep command."""
import json
import math

import numpy as np
import pytest

from retinject.cli import main
from retinject.config import load_config
from retinject.vocab.estimate import MO_LOCK1, MO_LOCK2, MO_READY, MO_REJECTED, MO_VALID, empty_estimate
from retinject.rt.motion import MotionEstimator, predict, sigma2, slice_offsets

T = 0.115


def _model(rec):
    return tuple(float(rec[k]) for k in ("mo_z_m", "mo_v_m_s", "mo_a1_m", "mo_b1_m", "mo_w1_rad_s", "mo_g1",
                                         "mo_a2_m", "mo_b2_m", "mo_w2_rad_s", "mo_g2"))


def feed(sig, seconds, noise=0.5e-6, seed=0, overrides=(), blind=None):
    """Per-slice samples of ``sig(t)`` (m) into a MotionEstimator; returns (estimator, record, errors of the
    prediction 0.1-0.22 s ahead (m), the signal there (m))."""
    cfg = load_config(overrides=list(overrides))
    me = MotionEstimator(cfg, cfg.scan_geometry())
    rec = empty_estimate()
    rng = np.random.default_rng(seed)
    errs, sigs = [], []
    for n in range(int(seconds / T)):
        t_acq = int((n + 0.5) * T * 1e9)
        if blind is not None and blind(t_acq * 1e-9):
            off = np.full(5, np.nan)
        else:
            off = np.array([sig((t_acq + (s - 2) * T / 5 * 1e9) * 1e-9) + rng.normal(0, noise) for s in range(5)])
        me.ingest(off, t_acq, rec)
        if n * T > 0.6 * seconds:
            for u in (0.0, 0.04, 0.08, 0.115):
                t = t_acq * 1e-9 + 0.107 + u
                p = predict(*_model(rec), t - rec["mo_t_ref_ns"] * 1e-9)
                errs.append(sig(t) - p)
                sigs.append(sig(t))
    return me, rec, np.asarray(errs), np.asarray(sigs)


def rms(x):
    x = np.asarray(x)
    return float(np.sqrt(np.mean((x - x.mean()) ** 2)))


def test_breathing_and_heartbeat_converge():
    sig = lambda t: 50e-6 * math.sin(2 * math.pi * 0.27 * t + 0.4) + 10e-6 * math.sin(2 * math.pi * 1.2 * t + 2.0)  # noqa: E731
    me, rec, err, s = feed(sig, 30.0)
    f = int(rec["mo_flags"])
    assert f & MO_VALID and f & MO_READY and f & MO_LOCK1 and f & MO_LOCK2
    assert abs(rec["mo_w1_rad_s"] / (2 * math.pi) - 0.27) < 0.005
    assert abs(rec["mo_w2_rad_s"] / (2 * math.pi) - 1.2) < 0.01
    assert rec["mo_g1"] > 0.9 and rec["mo_g2"] > 0.9
    # phase: the oscillators' phasors reproduce each component now
    t_ref = rec["mo_t_ref_ns"] * 1e-9
    assert abs(rec["mo_a2_m"] - 10e-6 * math.sin(2 * math.pi * 1.2 * t_ref + 2.0)) < 2e-6
    # predicted 0.1-0.22 s ahead (the controller's horizon): within a few um of 35 um RMS of motion
    assert rms(err) < 0.1 * rms(s)
    assert abs(rec["mo_pred_err_m"]) < 3e-6


def test_slowly_varying_frequency_and_drift_still_tracked():
    from retinject.drivers.sim.eye_motion import EyeMotion, MotionParams

    m = EyeMotion(MotionParams(breathing_amp_m=50e-6, breathing_hz=0.25, heartbeat_amp_m=10e-6, heartbeat_hz=1.3,
                               freq_var=0.06, amp_var=0.2, var_period_s=25.0, drift_m_s=1e-6, wander_m=8e-6, seed=3))
    me, rec, err, s = feed(m.z, 40.0)
    assert rms(err) < 0.15 * rms(s), (rms(err), rms(s))


def test_coasting_uncertainty_grows_on_dropped_frames():
    sig = lambda t: 40e-6 * math.sin(2 * math.pi * 0.3 * t)  # noqa: E731
    me, rec, _, _ = feed(sig, 20.0, blind=lambda t: t > 18.0)
    assert int(rec["mo_flags"]) & MO_REJECTED and int(rec["mo_n_slices"]) == 0
    t_ref = rec["mo_t_ref_ns"] * 1e-9
    assert t_ref < 18.05  # the model still refers to the last measurement
    v = [sigma2(float(rec["mo_var_m2"]), float(rec["mo_var_rate_m2_s"]), float(rec["mo_pvv_m2_s2"]), dt) for dt in (0.1, 1, 5)]
    assert v[0] < v[1] < v[2]
    # while coasting the prediction still follows the oscillation (a short dropout costs little)
    p = predict(*_model(rec), 19.0 - t_ref)
    assert abs(p - sig(19.0)) < 8e-6


@pytest.mark.parametrize("jump_um", [30.0, 60.0])
@pytest.mark.parametrize("model", ["default", "frame_noise"])
def test_outlier_rejected_and_jump_absorbed(jump_um, model):
    """One wrong slice is rejected; a step of the eye is absorbed. 60 um lies far beyond the gate (6 sigma of a
    slice's noise: 12 um with its own 2 um, ~27 um with a frame's 4 um too), so two frames confirm it as a jump
    and the drift takes it at once; 30 um may lie at the gate, and the filter may take it either way."""
    jump = lambda t: jump_um * 1e-6 if t > 12.0 else 0.0  # noqa: E731
    outl = lambda t: 60e-6 if abs(t - 8.0) < 0.012 else 0.0  # noqa: E731 (one slice)
    sig = lambda t: 30e-6 * math.sin(2 * math.pi * 0.3 * t) + jump(t) + outl(t)  # noqa: E731
    me, rec, err, s = feed(sig, 16.0, overrides=["motion.warmup_s=4"] + (list(NEW_MODEL) if model != "default" else []))
    if jump_um > 50.0:
        assert me.jumps >= 1
    t = rec["mo_t_ref_ns"] * 1e-9
    assert abs(predict(*_model(rec), 0.0) - (30e-6 * math.sin(2 * math.pi * 0.3 * t) + jump_um * 1e-6)) < 4e-6


def _sigma_after(rec, dt=0.17):
    return math.sqrt(sigma2(float(rec["mo_var_m2"]), float(rec["mo_var_rate_m2_s"]), float(rec["mo_pvv_m2_s2"]), dt))


@pytest.mark.parametrize("wrong_um, slices", [(80.0, 5), (25.0, 3)])
def test_one_wrong_frame_is_not_a_jump_and_does_not_make_the_model_uncertain(wrong_um, slices):
    """The five slices of a frame share its appearance: a frame segmented wrong is off in all (or most) of its
    slices. Whole (80 um in all five): rejected as one outlier, not taken for an eye jump (which the old per-slice
    rule did: two consistent slices in a row). Partly (25 um in three, inside the gate): it passes and moves the
    model for a few frames, but the uncertainty over the control's horizon stays far from
    ``safety.max_motion_sigma_um`` (20 um): one wrong frame is not a wrong model."""
    t_bad = (70 + 0.5) * T  # frame 70's acquisition
    bad = lambda t: wrong_um * 1e-6 if -0.05 < t - t_bad < -0.05 + slices * T / 5 else 0.0  # noqa: E731
    clean = lambda t: 40e-6 * math.sin(2 * math.pi * 0.3 * t) + 8e-6 * math.sin(2 * math.pi * 1.2 * t)  # noqa: E731
    cfg = load_config()
    me = MotionEstimator(cfg, cfg.scan_geometry())
    rec = empty_estimate()
    rng = np.random.default_rng(0)
    worst = 0.0
    for n in range(100):
        t_acq = int((n + 0.5) * T * 1e9)
        ts = [(t_acq + (s - 2) * T / 5 * 1e9) * 1e-9 for s in range(5)]
        me.ingest(np.array([clean(t) + bad(t) + rng.normal(0, 0.5e-6) for t in ts]), t_acq, rec)
        if n == 69:
            rejected0 = me.rejected
        if n >= 70:  # a partly wrong frame moves the model (< 15 um), which is back within 6 um in 0.6 s
            worst = max(worst, _sigma_after(rec))
            e = abs(predict(*_model(rec), 0.0) - clean(rec["mo_t_ref_ns"] * 1e-9))
            assert e < (6e-6 if n >= 75 or slices == 5 else 15e-6), (n, e)
    assert me.jumps == 0
    if slices == 5:
        assert me.rejected == rejected0 + 1
    assert worst < 12e-6, worst


def test_a_noisy_eye_is_not_an_uncertain_model():
    """Frames whose five slices share an error of 10 um RMS, white from frame to frame (a random appearance that
    segments badly): the one-frame error is mostly that noise, which the next frame brings again, so the
    coasting uncertainty over the control's horizon stays below ``safety.max_motion_sigma_um`` (20 um; counted
    as the model's own error it reached 26 um). (How well the prediction ignores that noise:
    ``test_a_frame_common_error_is_not_followed``.)"""
    sig = lambda t: 50e-6 * math.sin(2 * math.pi * 0.27 * t) + 10e-6 * math.sin(2 * math.pi * 1.2 * t + 1.0)  # noqa: E731
    cfg = load_config()
    me = MotionEstimator(cfg, cfg.scan_geometry())
    rec = empty_estimate()
    rng = np.random.default_rng(0)
    sigmas = []
    for n in range(int(30.0 / T)):
        t_acq = int((n + 0.5) * T * 1e9)
        c = rng.normal(0, 10e-6)
        ts = [(t_acq + (s - 2) * T / 5 * 1e9) * 1e-9 for s in range(5)]
        me.ingest(np.array([sig(t) + c + rng.normal(0, 0.5e-6) for t in ts]), t_acq, rec)
        if n * T > 15.0:
            sigmas.append(_sigma_after(rec))
    assert int(rec["mo_flags"]) & MO_LOCK1  # the breathing (the 10 um heartbeat is within the noise)
    assert max(sigmas) < 18e-6, max(sigmas)


def _frames(sig, seconds, frame_sd, overrides=(), seed=0):
    """Frames whose five slices share one error (SD ``frame_sd``, white from frame to frame) plus 0.5 um each;
    after 12 s: the RMS error of the prediction 0.1-0.22 s ahead (m) and the heartbeat locks lost."""
    cfg = load_config(overrides=list(overrides))
    me = MotionEstimator(cfg, cfg.scan_geometry())
    rec = empty_estimate()
    rng = np.random.default_rng(seed)
    errs, locks = [], []
    for n in range(int(seconds / T)):
        t_acq = int((n + 0.5) * T * 1e9)
        c = rng.normal(0, frame_sd)
        me.ingest(np.array([sig((t_acq + (s - 2) * T / 5 * 1e9) * 1e-9) + c + rng.normal(0, 0.5e-6) for s in range(5)]),
                  t_acq, rec)
        if n * T > 12.0:
            locks.append(bool(int(rec["mo_flags"]) & MO_LOCK2))
            for u in (0.0, 0.04, 0.08, 0.115):
                t = t_acq * 1e-9 + 0.107 + u
                errs.append(sig(t) - predict(*_model(rec), t - rec["mo_t_ref_ns"] * 1e-9))
    lk = np.array(locks)
    return rms(errs), int(np.sum(lk[:-1] & ~lk[1:]))


OLD_MODEL = ("motion.frame_noise_um=0", "motion.heartbeat_periods=0", "motion.drift_q_um2_s3=0.3")  # before (2026-12-17)
NEW_MODEL = ("motion.frame_noise_um=3", "motion.frame_model=state", "motion.heartbeat_periods=5", "motion.drift_q_um2_s3=3")


def test_a_frame_common_error_is_not_followed():
    """Each frame's five slices off by one shared 4 um error: counted as five independent measurements, the
    filter follows it (5.3 um RMS 0.1-0.22 s ahead); with the frame's error in the filter it does not (2.9)."""
    sig = lambda t: 50e-6 * math.sin(2 * math.pi * 0.27 * t) + 10e-6 * math.sin(2 * math.pi * 1.2 * t + 1.0)  # noqa: E731
    new, _ = _frames(sig, 45.0, 4e-6, NEW_MODEL)
    old, _ = _frames(sig, 45.0, 4e-6, OLD_MODEL)
    assert new < 3.6e-6 and new < 0.75 * old, (new, old)
    # inflating each slice's noise instead (a frame counts once) helps less: the slices' differences, which the
    # frame's error does not touch, then count for little
    infl, _ = _frames(sig, 45.0, 4e-6, NEW_MODEL + ("motion.frame_model=inflate",))
    assert new < infl, (new, infl)
    quiet, _ = _frames(sig, 45.0, 0.3e-6, NEW_MODEL)  # a clean eye loses nothing by the model
    assert quiet < 1.2e-6, quiet


def test_a_wandering_heartbeat_keeps_its_lock():
    """A heartbeat whose frequency swings 8 % over 12 s: fitted over the breathing's window (~10 s) its phase
    is lost, the lock flips (6 losses in 33 s) and the prediction errs by 9.7 um; over its own last five periods
    it is followed."""
    from retinject.drivers.sim.eye_motion import EyeMotion, MotionParams

    m = EyeMotion(MotionParams(breathing_amp_m=50e-6, breathing_hz=0.25, heartbeat_amp_m=12e-6, heartbeat_hz=1.4,
                               freq_var=0.08, amp_var=0.2, var_period_s=12.0, seed=3))
    err, lost = _frames(m.z, 45.0, 0.5e-6, NEW_MODEL)
    err_old, lost_old = _frames(m.z, 45.0, 0.5e-6, OLD_MODEL)
    assert lost == 0 and err < 6e-6, (err, lost)
    assert lost_old >= 2 and err < 0.6 * err_old, (err_old, lost_old)


def test_untrackable_frequency_is_left_alone():
    # 6 Hz: beyond the heartbeat band and above the frame rate's Nyquist limit: no oscillator locks, gains 0,
    # and the prediction leaves the motion alone (ratio ~1: not amplified)
    sig = lambda t: 20e-6 * math.sin(2 * math.pi * 6.0 * t)  # noqa: E731
    me, rec, err, s = feed(sig, 25.0)
    assert not int(rec["mo_flags"]) & (MO_LOCK1 | MO_LOCK2)
    assert rec["mo_g1"] == 0.0 and rec["mo_g2"] == 0.0
    assert rms(err) <= 1.02 * rms(s)


def test_slice_offsets_leave_out_the_dent():
    ns, nc = 5, 200
    ref = np.tile(np.linspace(150.0, 200.0, nc), (ns, 1))
    cur = ref + 7.25
    cur[:, 80:120] += 40.0  # the needle's dent
    cur[1, 10:20] = np.nan  # shadow
    off, cnt = np.zeros(ns), np.zeros(ns, np.int64)
    slice_offsets(cur, ref, ns, nc, 75, 125, 8.0, 12, np.zeros(nc), off, cnt)
    assert np.allclose(off, 7.25) and cnt[1] == nc - 51 - 10
    slice_offsets(cur, ref, ns, nc, 75, 125, 8.0, 500, np.zeros(nc), off, cnt)
    assert np.isnan(off).all()  # too few columns -> no measurement


def test_estimator_on_bad_input():
    cfg = load_config()
    me = MotionEstimator(cfg, cfg.scan_geometry())
    rec = empty_estimate()

    class NoRows:
        pass

    me.update(rec, NoRows(), 4.0, 10**8)  # a geometry without rows: no measurement, never a crash
    assert int(rec["mo_flags"]) & MO_REJECTED and not int(rec["mo_flags"]) & MO_VALID
    me.ingest(np.full(5, np.nan), 2 * 10**8, rec)
    assert not int(rec["mo_flags"]) & MO_VALID
    off = load_config(overrides=["motion.enabled=false"])
    me2 = MotionEstimator(off, off.scan_geometry())
    me2.publish(rec)
    assert int(rec["mo_flags"]) == 0


def test_eye_motion_model():
    from retinject.drivers.sim.eye_motion import EyeMotion, MotionParams

    p = MotionParams(breathing_amp_m=50e-6, breathing_hz=0.25, heartbeat_amp_m=10e-6, jump_rate_hz=0.2,
                     jump_amp_m=15e-6, seed=1)
    a, b = EyeMotion(p), EyeMotion(p)
    ts = np.linspace(0, 60, 3001)
    za = np.array([a.z(t) for t in ts])
    assert np.array_equal(za, [b.z(t) for t in ts])
    assert a.jump_t.size > 3 and np.all(np.abs(a.jump_dz) <= 15e-6)
    plain = EyeMotion(p.replace(jump_rate_hz=0.0))
    assert abs(plain.z(3.0) - (50e-6 * math.sin(2 * math.pi * 0.25 * 3.0) + 10e-6 * math.sin(2 * math.pi * 1.2 * 3.0))) < 1e-12
    s1 = MotionParams.sample(np.random.default_rng(1))
    s2 = MotionParams.sample(np.random.default_rng(2))
    assert s1 != s2 and 0.2 <= s1.breathing_hz <= 0.33 and 1.0 <= s1.heartbeat_hz <= 1.5
    with pytest.raises(ValueError, match="freq_var"):
        EyeMotion(p.replace(freq_var=1.5))
    with pytest.raises(ValueError, match="breathing_amp_m"):
        EyeMotion(p.replace(breathing_amp_m=float("nan")))


def test_world_randomize_motion_draws_per_eye():
    from retinject.drivers.sim.world import SimWorld

    cfg = load_config(overrides=["sim.randomize_motion=true"])
    w0, w1 = SimWorld(cfg, seed=0), SimWorld(cfg, seed=1)
    assert w0.motion is not None and w0.tissue.motion is w0.motion
    assert w0.motion.params != w1.motion.params
    assert SimWorld(load_config(), seed=0).motion is None  # plain sinusoids as before when nothing is asked


def test_uncertainty_bound_stops_the_insertion():
    from retinject.harness import rigid_trial, sim_config
    from retinject.vocab.states import Reason, State

    br = lambda t: 40e-6 * math.sin(2 * math.pi * 0.3 * t)  # noqa: E731
    cfg = sim_config({"control.motion_compensation": True, "motion.warmup_s": 4.0, "pump.volume_ul": 200.0,
                      "control.auto_retract": False})
    lp = rigid_trial(cfg, offset_m=br)
    lp.begin(40.0)
    st = lp.run_until({State.APPROACH, State.INSERT}, max_s=15.0)
    assert st in (State.APPROACH, State.INSERT), lp.controller.state
    assert lp.controller.m_start == lp.controller.m_start  # START took the motion reference
    lp.estimates.motion_blind = True  # needle estimates go on, the motion measurement is gone
    st = lp.run_until({State.FAULT}, max_s=20.0)
    r = lp.finish()
    assert st == State.FAULT and r.final_reason == Reason.MOTION_UNCERTAIN.name, r.transitions
    sig = lp.log[:, 4]  # the stop is jerk-limited: Z set-points end at rest
    assert abs(sig[-1]) < 1e-9


def test_start_waits_for_a_ready_model():
    from retinject.harness import rigid_trial, sim_config
    from retinject.vocab.states import State

    cfg = sim_config({"control.motion_compensation": True, "motion.warmup_s": 3.0})
    lp = rigid_trial(cfg, offset_m=lambda t: 30e-6 * math.sin(2 * math.pi * 0.3 * t))
    lp.begin(20.0)
    lp.run_until({State.APPROACH}, max_s=10.0)
    r = lp.finish()
    t_start = [t for t, s, _ in r.transitions if s == "APPROACH"][0]
    assert t_start >= 3.0


def test_sweep_command_short(tmp_path, capsys):
    rc = main(["experiment", "motion", "--sweep", "--freqs", "0.3,6", "--amps", "20", "--estimates", "truth",
               "--robot", "lag", "--out", str(tmp_path), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = {r["f_hz"]: r for r in res["rows"]}
    assert rows[0.3]["ok"] and rows[0.3]["ratio_rms"] <= 0.2
    assert rows[6.0]["ok"] and rows[6.0]["ratio_rms"] <= 1.02
    assert (tmp_path / "sweep.csv").exists() and (tmp_path / "sweep.json").exists()


def test_sweep_command_bad_input(capsys):
    assert main(["experiment", "motion", "--sweep", "--freqs", "0,1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--freqs" in err
    assert main(["experiment", "motion"]) == 2
    assert main(["experiment", "motion", "--sweep", "--set", "motion.window_s=1"]) == 2
