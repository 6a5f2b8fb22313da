"""Velocity laws (pure functions, SI units, scalar floats, no allocation).

``virtual_layer_speed`` is eq. 3 of Arikan et al. (ICRA 2025) with a floor ``v_min`` so that the
needle cannot stall above the target layer:

    v = v_max                          while the tip is above the ILM (rel_depth < 0)
    v = |dist / thickness| * v_max     while |dist / thickness| > alpha (and the layer is still below)
    v = 0                              otherwise (arrived, or past the layer: the hold corrects it)

``dist`` is the signed axial distance target - tip (> 0: target still deeper), ``thickness`` the
retina thickness (RPE - ILM) at the tip's A-scan. Speeds are along the needle axis (m/s).
"""
from __future__ import annotations

import math


def virtual_layer_speed(dist_m: float, thickness_m: float, rel_depth: float, v_max: float, v_min: float, alpha: float) -> float:
    """Insertion speed (m/s, >= 0) of paper eq. 3 with the ``v_min`` floor. NaN/invalid input -> 0."""
    if not (thickness_m > 0.0) or dist_m != dist_m or rel_depth != rel_depth:
        return 0.0
    if rel_depth < 0.0:
        return v_max
    if dist_m <= 0.0:
        return 0.0
    ratio = dist_m / thickness_m
    if ratio <= alpha:
        return 0.0
    v = ratio * v_max
    if v > v_max:
        v = v_max
    if v < v_min:
        v = v_min
    return v


def arrived(dist_m: float, thickness_m: float, alpha: float) -> bool:
    """Eq. 3's stop condition: |dist/thickness| <= alpha, or already past the layer."""
    if not (thickness_m > 0.0) or dist_m != dist_m:
        return False
    return dist_m <= 0.0 or dist_m / thickness_m <= alpha


def braking_distance(v: float, a_max: float, j_max: float, a_now: float = 0.0) -> float:
    """Distance (m) a jerk-limited stop from speed ``v`` needs under a_max/j_max limits. ``a_now`` is the
    current acceleration (signed like ``v``: > 0 still speeding up); it is first brought to zero at j_max."""
    if v < 0.0:
        v, a_now = -v, -a_now
    d = 0.0
    if a_now > 0.0:  # still accelerating: ramp the acceleration down first
        t1 = a_now / j_max
        d = v * t1 + 0.5 * a_now * t1 * t1 - j_max * t1 * t1 * t1 / 6.0
        v = v + 0.5 * a_now * t1
    if v <= 0.0:
        return d
    if v >= a_max * a_max / j_max:
        return d + 0.5 * v * (v / a_max + a_max / j_max)
    return d + v * math.sqrt(v / j_max)


def fixed_point_speed(remaining_m: float, v_cmd: float, v_max: float, a_max: float, j_max: float, a_cmd: float = 0.0) -> float:
    """Baseline: constant ``v_max`` until the remaining travel is within the braking distance, then 0."""
    if remaining_m != remaining_m or remaining_m <= braking_distance(v_cmd, a_max, j_max, a_cmd):
        return 0.0
    return v_max


def hold_speed(err_axis_m: float, gain: float, v_hold_max: float, deadband_m: float) -> float:
    """Hold on the layer: corrective speed (m/s, either sign) = gain * error along the needle axis,
    zero inside the dead band, limited to +/- ``v_hold_max``."""
    if err_axis_m != err_axis_m:
        return 0.0
    if -deadband_m <= err_axis_m <= deadband_m:
        return 0.0
    v = gain * err_axis_m
    if v > v_hold_max:
        return v_hold_max
    if v < -v_hold_max:
        return -v_hold_max
    return v
