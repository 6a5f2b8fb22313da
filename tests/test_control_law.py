"""Velocity law (paper eq. 3), braking distance, hold law, feedback ring, Ruckig smoother."""
import math

import numpy as np
import pytest

from retinject.rt.control import law
from retinject.rt.control.latency import FeedbackRing
from retinject.rt.control.smoothing import VelocitySmoother

V_MAX, V_MIN, ALPHA = 0.3e-3, 0.03e-3, 0.1
TH = 490e-6


def speed(dist, rel, th=TH, v_min=V_MIN):
    return law.virtual_layer_speed(dist, th, rel, V_MAX, v_min, ALPHA)


def test_eq3_above_ilm_is_v_max():
    assert speed(300e-6, -0.5) == V_MAX
    assert speed(10e-6, -0.01) == V_MAX  # still above the ILM: full speed regardless of the distance


def test_eq3_proportional_inside():
    # dist/thickness = 0.4 -> 0.4 v_max (paper: |dist / (d_rpe - d_ilm)| * v_max)
    assert speed(0.4 * TH, 0.2) == pytest.approx(0.4 * V_MAX)
    assert speed(0.25 * TH, 0.35) == pytest.approx(0.25 * V_MAX)
    # closer means slower
    assert speed(0.3 * TH, 0.3) < speed(0.5 * TH, 0.1)


def test_eq3_stop_within_alpha_and_past_layer():
    assert speed(0.1 * TH, 0.5) == 0.0  # ratio == alpha: stop
    assert speed(0.05 * TH, 0.55) == 0.0
    assert speed(-0.2 * TH, 0.8) == 0.0  # past the layer: never push on
    assert law.arrived(0.1 * TH, TH, ALPHA) and law.arrived(-1e-6, TH, ALPHA)
    assert not law.arrived(0.2 * TH, TH, ALPHA)


def test_eq3_v_min_floor_prevents_stall():
    # ratio 0.11 -> 0.033 mm/s by eq. 3; with a 0.05 mm/s floor it moves at 0.05
    assert speed(0.11 * TH, 0.4, v_min=0.05e-3) == pytest.approx(0.05e-3)
    assert speed(0.11 * TH, 0.4, v_min=0.0) == pytest.approx(0.11 * V_MAX)
    assert speed(3.0 * TH, 0.1) == V_MAX  # never above v_max


@pytest.mark.parametrize("dist,th,rel", [(math.nan, TH, 0.2), (1e-4, 0.0, 0.2), (1e-4, -1e-4, 0.2), (1e-4, TH, math.nan), (1e-4, math.nan, 0.1)])
def test_eq3_bad_input_stops(dist, th, rel):
    assert speed(dist, rel, th=th) == 0.0
    assert not law.arrived(dist, th, ALPHA) or dist != dist or th <= 0


def test_braking_distance_matches_ruckig():
    a, j, dt = 2e-3, 40e-3, 0.002
    for v in (0.03e-3, 0.3e-3, 0.5e-3):
        sm = VelocitySmoother(dt, 1e-3, a, j)
        sm.reset(v, 0.0)
        d = 0.0
        for _ in range(2000):
            v_prev = sm.v0
            sm.update(0.0, 0.0)
            d += 0.5 * (v_prev + sm.v0) * dt
        assert d == pytest.approx(law.braking_distance(v, a, j), rel=0.03, abs=2e-8)


def test_fixed_point_speed():
    a, j = 2e-3, 40e-3
    assert law.fixed_point_speed(100e-6, 0.3e-3, 0.3e-3, a, j) == 0.3e-3
    assert law.fixed_point_speed(law.braking_distance(0.3e-3, a, j) * 0.99, 0.3e-3, 0.3e-3, a, j) == 0.0
    assert law.fixed_point_speed(-5e-6, 0.0, 0.3e-3, a, j) == 0.0
    assert law.fixed_point_speed(math.nan, 0.0, 0.3e-3, a, j) == 0.0


def test_hold_speed_both_ways_deadband_and_limit():
    g, vm, db = 2.0, 0.05e-3, 2e-6
    assert law.hold_speed(10e-6, g, vm, db) == pytest.approx(20e-6)
    assert law.hold_speed(-10e-6, g, vm, db) == pytest.approx(-20e-6)
    assert law.hold_speed(1.5e-6, g, vm, db) == 0.0
    assert law.hold_speed(1e-3, g, vm, db) == vm
    assert law.hold_speed(-1e-3, g, vm, db) == -vm
    assert law.hold_speed(math.nan, g, vm, db) == 0.0


def test_feedback_ring_interpolates_and_wraps():
    r = FeedbackRing(8)
    assert math.isnan(r.interp(5)[0]) and not r.interp(5)[2]
    for k in range(20):  # wraps around more than twice
        r.push(k * 10, k * 1.0, -k * 2.0)
    s, z, ok = r.interp(155)
    assert ok and s == pytest.approx(15.5) and z == pytest.approx(-31.0)
    s, z, ok = r.interp(190)
    assert ok and s == 19.0
    s, z, ok = r.interp(500)  # after the newest: newest, not ok
    assert s == 19.0 and not ok
    s, z, ok = r.interp(0)  # older than the ring holds: the oldest, not ok
    assert s == 12.0 and not ok
    r.push(5, 99.0, 99.0)  # older sample: ignored
    assert r.interp(190)[0] == 19.0
    with pytest.raises(ValueError, match="at least 2"):
        FeedbackRing(1)


def test_smoother_rejects_bad_limits_and_survives_nan():
    with pytest.raises(ValueError, match="positive"):
        VelocitySmoother(0.002, 0.0, 1.0, 1.0)
    sm = VelocitySmoother(0.002, 5e-4, 2e-3, 40e-3)
    for _ in range(200):
        assert sm.update(3e-4, 0.0)
    assert sm.v0 == pytest.approx(3e-4)
    v = sm.v0
    assert not sm.update(math.nan, 0.0)  # error result, no exception, jerk-limited slowdown
    assert 0 < sm.v0 < v
    assert sm.update(0.0, 0.0)
    vs = [sm.v0]
    for _ in range(500):
        sm.update(0.0, 0.0)
        vs.append(sm.v0)
    assert abs(vs[-1]) < 1e-12 and sm.at_rest()
    assert np.all(np.abs(np.diff(vs)) <= 2e-3 * 0.002 * (1 + 1e-9))


def test_braking_distance_while_still_accelerating():
    a, j, dt = 2e-3, 40e-3, 0.002
    sm = VelocitySmoother(dt, 1e-3, a, j)
    for _ in range(40):  # speeding up toward 0.5 mm/s, acceleration not yet back to zero
        sm.update(0.5e-3, 0.0)
    assert sm.a0 > 1e-3
    v, acc = sm.v0, sm.a0
    d = 0.0
    for _ in range(2000):
        v_prev = sm.v0
        sm.update(0.0, 0.0)
        d += 0.5 * (v_prev + sm.v0) * dt
    assert d == pytest.approx(law.braking_distance(v, a, j, acc), rel=0.03)
    assert law.braking_distance(v, a, j, acc) > law.braking_distance(v, a, j)
    assert law.braking_distance(-v, a, j, -acc) == law.braking_distance(v, a, j, acc)
