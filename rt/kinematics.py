"""Needle kinematics: insertion speed (along the needle axis) and axial Z speed <-> axis velocities.

``K`` (n_axes x 2, from ``robot.kinematics``) maps ``[v_insert, v_z]`` (m/s) to axis velocities (m/s);
axis positions map back to (insertion travel s, z) by the least-squares inverse of ``K``. In the
simulator the axes form a Cartesian stage that carries the needle: tip = tip0 + axis positions (x, y, z).
All in SI units; drive counts are the driver's business (``robot.counts_per_mm``).
"""
from __future__ import annotations

import numpy as np


class Kinematics:
    def __init__(self, K) -> None:
        K = np.asarray(K, dtype=np.float64)
        if K.ndim != 2 or K.shape[1] != 2:
            raise ValueError(f"kinematics matrix must be n_axes x 2, got shape {K.shape}")
        self.K = K
        self.K_pinv = np.linalg.pinv(K)  # 2 x n_axes
        self.n_axes = K.shape[0]

    @classmethod
    def from_config(cls, cfg) -> "Kinematics":
        return cls(cfg.robot.kinematics)

    def axis_velocity(self, v_insert: float, v_z: float, out: np.ndarray) -> np.ndarray:
        """Write axis velocities (m/s) into ``out`` (n_axes,), no allocation."""
        K = self.K
        for i in range(self.n_axes):
            out[i] = K[i, 0] * v_insert + K[i, 1] * v_z
        return out

    def insertion_of_axes(self, axis_pos: np.ndarray) -> tuple[float, float]:
        """(s_insert, z) in m from axis positions (m) or velocities (m/s)."""
        P = self.K_pinv
        s = 0.0
        z = 0.0
        for i in range(self.n_axes):
            s += P[0, i] * axis_pos[i]
            z += P[1, i] * axis_pos[i]
        return s, z
