"""The controller's own parameters: frozen records in SI units, built once from the configuration.

``ControllerParams.from_config(cfg, frame_period_ns=None)`` is the only place that reads the configuration for
control (sections ``control``, ``safety``, ``motion``, ``robot``, ``pump`` and, for the default frame period,
``sim``); ``Controller`` and ``Envelope`` get these records and never see the configuration. The config object
is duck-typed (attribute access to its sections), nothing here imports ``retinject.config``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class EnvelopeParams:
    """The safety envelope's limits (``retinject.rt.control.envelope``), SI: m, m/s; counts; confidences 0..1."""

    max_estimate_age_frames: float = 4.0  # frame periods (the period is the controller's frame_period_ns)
    max_invalid_frames: int = 3
    max_rel_depth: float = 0.9
    min_rpe_distance_m: float = 30e-6
    max_insertion_m: float = 800e-6
    v_limit_m_s: float = 0.5e-3
    max_overruns_per_s: int = 50
    min_tip_confidence: float = 0.2
    min_layer_confidence: float = 0.2
    max_motion_sigma_m: float = 20e-6

    @classmethod
    def from_config(cls, cfg) -> EnvelopeParams:
        sf = cfg.safety
        return cls(max_estimate_age_frames=float(sf.max_estimate_age_frames), max_invalid_frames=int(sf.max_invalid_frames),
                   max_rel_depth=float(sf.max_rel_depth), min_rpe_distance_m=float(sf.min_rpe_distance),
                   max_insertion_m=float(sf.max_insertion), v_limit_m_s=float(sf.v_limit),
                   max_overruns_per_s=int(sf.max_overruns_per_s), min_tip_confidence=float(sf.min_tip_confidence),
                   min_layer_confidence=float(sf.min_layer_confidence), max_motion_sigma_m=float(sf.max_motion_sigma))


@dataclass(frozen=True)
class ControllerParams:
    """Everything ``retinject.rt.control.controller.Controller`` needs, SI (m, m/s, m/s^2, m/s^3, s, ns).

    ``frame_period_ns`` is the OCT frame period that the estimate-age limit (``safety.max_estimate_age_frames``)
    and the motion model's start margin are counted in: the OCT source's own period where the daemon knows it,
    by default ``sim.frame_period_ms``."""

    frame_period_ns: int
    rate_hz: float = 500.0
    method: str = "virtual_layer"  # virtual_layer | fixed_point
    target_p: float = 0.6
    v_max_m_s: float = 0.3e-3
    v_min_m_s: float = 0.03e-3
    alpha: float = 0.1
    a_max_m_s2: float = 2e-3
    j_max_m_s3: float = 40e-3
    latency_compensation: bool = True
    compression_prediction: bool = False
    hold_s: float = 2.0
    hold_gain: float = 2.0  # 1/s
    hold_tolerance_m: float = 8e-6
    hold_deadband_m: float = 2e-6
    hold_v_max_m_s: float = 0.05e-3
    auto_inject: bool = True
    auto_start: bool = False
    auto_retract: bool = False
    retract_m: float = 1e-3
    retract_speed_m_s: float = 0.5e-3
    motion_compensation: bool = False
    mc_gain: float = 4.0  # 1/s
    mc_lead_s: float = 6e-3  # motion.lead_ms
    min_confidence: float = 0.3
    backoff_m: float = 100e-6
    max_eye_jump_m: float = 150e-6
    image_follow_m: float = 100e-6
    max_tip_jump_m: float = 60e-6
    max_motion_error_m: float = 30e-6
    motion_lag_s: float = 0.1
    insertion_angle_deg: float = 45.0
    pump_volume_ul: float = 100.0
    pump_rate_ul_min: float = 1000.0
    pump_timeout_s: float = 1.0
    envelope: EnvelopeParams = field(default_factory=EnvelopeParams)

    def __post_init__(self) -> None:
        if not (isinstance(self.frame_period_ns, int) and self.frame_period_ns > 0):
            raise ValueError(f"frame period must be a positive number of ns, got {self.frame_period_ns!r}")
        if not self.rate_hz > 0:
            raise ValueError(f"control rate must be positive, got {self.rate_hz!r} Hz")

    @classmethod
    def from_config(cls, cfg, frame_period_ns: int | None = None) -> ControllerParams:
        """From a ``retinject.config.Config``; ``frame_period_ns`` (the OCT source's period) defaults to
        ``sim.frame_period_ms``."""
        c, sf, pump = cfg.control, cfg.safety, cfg.pump
        fp = int(round(float(cfg.sim.frame_period) * 1e9)) if frame_period_ns is None else int(frame_period_ns)
        return cls(
            frame_period_ns=fp, rate_hz=float(c.rate_hz), method=str(c.method), target_p=float(c.target_p),
            v_max_m_s=float(c.v_max), v_min_m_s=float(c.v_min), alpha=float(c.alpha), a_max_m_s2=float(c.a_max),
            j_max_m_s3=float(c.j_max), latency_compensation=bool(c.latency_compensation),
            compression_prediction=bool(c.compression_prediction), hold_s=float(c.hold_s), hold_gain=float(c.hold_gain),
            hold_tolerance_m=float(c.hold_tolerance), hold_deadband_m=float(c.hold_deadband),
            hold_v_max_m_s=float(c.hold_v_max), auto_inject=bool(c.auto_inject), auto_start=bool(c.auto_start),
            auto_retract=bool(c.auto_retract), retract_m=float(c.retract), retract_speed_m_s=float(c.retract_speed),
            motion_compensation=bool(c.motion_compensation), mc_gain=float(c.mc_gain), mc_lead_s=float(cfg.motion.lead),
            min_confidence=float(sf.min_confidence), backoff_m=float(sf.backoff), max_eye_jump_m=float(sf.max_eye_jump),
            image_follow_m=float(sf.image_follow), max_tip_jump_m=float(sf.max_tip_jump),
            max_motion_error_m=float(sf.max_motion_error), motion_lag_s=float(sf.motion_lag_ms) * 1e-3,
            insertion_angle_deg=float(cfg.robot.insertion_angle_deg), pump_volume_ul=float(pump.volume_ul),
            pump_rate_ul_min=float(pump.rate_ul_min), pump_timeout_s=float(pump.timeout_s),
            envelope=EnvelopeParams.from_config(cfg))

    def with_frame_period(self, frame_period_ns: int) -> ControllerParams:
        """The same parameters with another OCT frame period (ns)."""
        return replace(self, frame_period_ns=int(frame_period_ns))
