"""Whole-eye axial motion of the simulated eye: breathing and heartbeat with slowly varying frequency and
amplitude, slow drift, and occasional abrupt jumps (saccade-like steps of a few um, far below the
``eye_jump`` fault of ``rt/daemon/faults.py``, which stays a fault).

``EyeMotion(params).z(t_s)`` is the axial offset in m at time t (s), deterministic in its parameters (the
jump times and sizes are drawn once from ``params.seed``). ``MotionParams.sample(rng, base)`` draws a
physiological motion per eye (``sim.randomize_motion``). Each oscillation is

    A(t) sin(phi(t)),  A(t) = A0 (1 + amp_var sin(2 pi t / T_a + psi_a)),
    phi(t) = 2 pi f0 t + phase + 2 pi f0 freq_var T_f / (2 pi) (1 - cos(2 pi t / T_f + psi_f)) + const,

i.e. the instantaneous frequency ``f0 (1 + freq_var sin(2 pi t / T_f + psi_f))``; drift is
``drift_rate t + wander sin(2 pi t / T_w + psi_w)``; a jump of size J at t_j adds J * smoothstep((t - t_j) / 30 ms).
SI units: m, s, Hz, rad.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

JUMP_RISE_S = 0.03  # s, duration of one abrupt jump (a saccade-like step)


@dataclass(frozen=True)
class MotionParams:
    breathing_amp_m: float = 0.0
    breathing_hz: float = 0.25
    breathing_phase_rad: float = 0.0
    heartbeat_amp_m: float = 0.0
    heartbeat_hz: float = 1.2
    heartbeat_phase_rad: float = 0.0
    freq_var: float = 0.0  # 1, relative swing of both frequencies
    amp_var: float = 0.0  # 1, relative swing of both amplitudes
    var_period_s: float = 20.0  # s, period of those slow swings
    drift_m_s: float = 0.0  # m/s, linear drift
    wander_m: float = 0.0  # m, amplitude of a slow wander
    wander_period_s: float = 60.0  # s
    jump_rate_hz: float = 0.0  # 1/s, mean rate of abrupt jumps (Poisson)
    jump_amp_m: float = 0.0  # m, jumps are uniform in +/- this
    seed: int = 0

    def replace(self, **kw) -> "MotionParams":
        return replace(self, **kw)

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def sample(cls, rng: np.random.Generator, base: "MotionParams | None" = None) -> "MotionParams":
        """A physiological motion: breathing 0.2-0.33 Hz, 0.6-1.4 x the base amplitude (50 um when the base has
        none), heartbeat 1.0-1.5 Hz, 0.6-1.4 x (10 um), frequencies swinging by up to 8 % and amplitudes by up
        to 25 % over 10-40 s, drift up to 1 um/s, wander up to 10 um, one jump of up to 15 um every ~20 s."""
        b = base or cls()
        u = rng.uniform
        br = b.breathing_amp_m if b.breathing_amp_m > 0 else 50e-6
        hb = b.heartbeat_amp_m if b.heartbeat_amp_m > 0 else 10e-6
        return cls(
            breathing_amp_m=br * u(0.6, 1.4), breathing_hz=u(0.2, 0.33), breathing_phase_rad=u(0, 2 * math.pi),
            heartbeat_amp_m=hb * u(0.6, 1.4), heartbeat_hz=u(1.0, 1.5), heartbeat_phase_rad=u(0, 2 * math.pi),
            freq_var=u(0.0, 0.08), amp_var=u(0.0, 0.25), var_period_s=u(10.0, 40.0),
            drift_m_s=u(-1e-6, 1e-6), wander_m=u(0.0, 10e-6), wander_period_s=u(30.0, 120.0),
            jump_rate_hz=1.0 / 20.0, jump_amp_m=15e-6, seed=int(rng.integers(2**31)),
        )


class EyeMotion:
    """The motion of one eye (see the module docstring)."""

    def __init__(self, params: MotionParams, horizon_s: float = 3600.0) -> None:
        self.params = p = params
        for name in ("breathing_amp_m", "heartbeat_amp_m", "breathing_hz", "heartbeat_hz", "freq_var", "amp_var",
                     "wander_m", "jump_rate_hz", "jump_amp_m"):
            v = getattr(p, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"MotionParams.{name}={v!r} must be a finite non-negative number")
        if not (p.var_period_s > 0 and p.wander_period_s > 0 and math.isfinite(p.drift_m_s)):
            raise ValueError("MotionParams: periods must be positive and the drift finite")
        if p.freq_var >= 1.0:
            raise ValueError(f"MotionParams.freq_var={p.freq_var} must be below 1")
        rng = np.random.default_rng([int(p.seed), 0x30E])
        self._ph = rng.uniform(0, 2 * math.pi, 6)  # phases of the slow swings
        if p.jump_rate_hz > 0 and p.jump_amp_m > 0:
            n = rng.poisson(p.jump_rate_hz * horizon_s)
            self.jump_t = np.sort(rng.uniform(2.0, horizon_s, n))
            self.jump_dz = rng.uniform(-p.jump_amp_m, p.jump_amp_m, n)
        else:
            self.jump_t = np.zeros(0)
            self.jump_dz = np.zeros(0)
        self._cum = np.concatenate([[0.0], np.cumsum(self.jump_dz)])

    def _osc(self, t, amp, f0, phase, k) -> float:
        p = self.params
        if amp == 0.0:
            return 0.0
        wf = 2 * math.pi / p.var_period_s
        pf, pa = self._ph[k], self._ph[k + 1]
        phi = 2 * math.pi * f0 * t + phase
        if p.freq_var:
            phi += 2 * math.pi * f0 * p.freq_var / wf * (math.cos(pf) - math.cos(wf * t + pf))
        a = amp * (1.0 + p.amp_var * math.sin(0.73 * wf * t + pa)) if p.amp_var else amp
        return a * math.sin(phi)

    def z(self, t_s: float) -> float:
        """Axial offset (m) at ``t_s`` (s)."""
        p = self.params
        t = float(t_s)
        m = self._osc(t, p.breathing_amp_m, p.breathing_hz, p.breathing_phase_rad, 0)
        m += self._osc(t, p.heartbeat_amp_m, p.heartbeat_hz, p.heartbeat_phase_rad, 2)
        m += p.drift_m_s * t
        if p.wander_m:
            m += p.wander_m * math.sin(2 * math.pi * t / p.wander_period_s + self._ph[4])
        if self.jump_t.size:
            i = int(np.searchsorted(self.jump_t, t, side="right"))
            m += self._cum[i]
            if i > 0:
                x = (t - self.jump_t[i - 1]) / JUMP_RISE_S
                if x < 1.0:  # the newest jump is still rising
                    m -= self.jump_dz[i - 1] * (1.0 - x * x * (3.0 - 2.0 * x))
        return m

    def velocity(self, t_s: float, h: float = 1e-4) -> float:
        """dz/dt (m/s) by a central difference."""
        return (self.z(t_s + h) - self.z(t_s - h)) / (2 * h)
