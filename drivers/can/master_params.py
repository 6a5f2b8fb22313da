"""The CiA 402 master's parameters as one frozen record (``CanMasterParams.from_config(cfg)``).

``from_config`` only reads the configuration object (its ``can``, ``robot`` and ``control.rate_hz`` keys, see
``retinject/config.py`` for their meaning and ranges; duck-typed, no import of ``retinject.config``); SI units
(m, m/s, m/s^2, s), drive units (counts) where named so. The derived quantities the master checks in drive
units (``counts_per_m``, ``v_limit_counts`` ...) are properties.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from retinject.vocab.errors import ConfigError


@dataclass(frozen=True)
class CanMasterParams:
    nodes: tuple[int, ...]  # CANopen node ids of the axes, in axis order
    rate_hz: float  # control rate: one SYNC and one RPDO per axis per cycle
    interface: str = "retinject_uds"  # python-can interface and channel (used when no bus is given)
    channel: str = "retinject0"
    bitrate: int = 1_000_000  # bit/s
    master_node_id: int = 127  # node id of the master's own heartbeat (0x700 + id)
    heartbeat_producer_ms: int = 50  # the drives' heartbeat period (ms; CANopen's unit)
    heartbeat_consumer_ms: int = 250  # a drive whose heartbeat is older than this is lost (ms)
    tpdo_timeout_cycles: int = 25
    probe_ms: int = 20  # response-probe period (ms, 0 = off)
    max_response_ms: int = 20
    late_responses: int = 3
    startup_timeout_s: float = 3.0
    sync_producer: bool = True
    quick_stop_on_fault: bool = True
    quick_stop_option: int = 6  # the drives' 0x605A
    vendor_id: int = 0  # expected identity 0x1018:1 / :2 (0 = any)
    product_code: int = 0
    use_record_port: bool = True  # use the bus's record port when it offers one (config key can.raw_port)
    counts_per_mm: float = 10000.0
    axis_v_limit: float = 1e-3  # m/s per axis
    axis_travel: float = 0.01  # m (+/-) per axis
    following_window: float = 30e-6  # m
    following_lag_ms: float = 100.0
    quick_stop_decel: float = 0.01  # m/s^2 (the drives' 0x6085)

    def __post_init__(self) -> None:
        """A record built by hand (not through the validated configuration) is checked too: ``ConfigError``."""
        nodes = self.nodes
        if not 1 <= len(nodes) <= 8 or len(set(nodes)) != len(nodes) or \
                not all(isinstance(n, int) and 1 <= n <= 127 for n in nodes):
            raise ConfigError(f"CAN master: nodes {nodes!r} must be 1..8 distinct node ids in 1..127")
        if not 1 <= self.master_node_id <= 127:
            raise ConfigError(f"CAN master: master_node_id {self.master_node_id!r} must be in 1..127")
        for name in ("rate_hz", "counts_per_mm", "axis_v_limit", "axis_travel", "startup_timeout_s",
                     "heartbeat_producer_ms", "heartbeat_consumer_ms", "tpdo_timeout_cycles", "bitrate",
                     "max_response_ms", "late_responses", "following_window", "following_lag_ms", "quick_stop_decel"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"CAN master: {name} = {v!r} must be a positive number")
        if not (isinstance(self.probe_ms, int) and self.probe_ms >= 0):
            raise ConfigError(f"CAN master: probe_ms = {self.probe_ms!r} must be >= 0 (0 = off)")

    @classmethod
    def from_config(cls, cfg) -> "CanMasterParams":
        c, r = cfg.can, cfg.robot
        return cls(nodes=tuple(int(n) for n in c.nodes), rate_hz=float(cfg.control.rate_hz), interface=c.interface,
                   channel=c.channel, bitrate=int(c.bitrate), master_node_id=int(c.master_node_id),
                   heartbeat_producer_ms=int(c.heartbeat_producer_ms), heartbeat_consumer_ms=int(c.heartbeat_consumer_ms),
                   tpdo_timeout_cycles=int(c.tpdo_timeout_cycles), probe_ms=int(c.probe_ms),
                   max_response_ms=int(c.max_response_ms), late_responses=int(c.late_responses),
                   startup_timeout_s=float(c.startup_timeout_s), sync_producer=bool(c.sync_producer),
                   quick_stop_on_fault=bool(c.quick_stop_on_fault), quick_stop_option=int(c.quick_stop_option),
                   vendor_id=int(c.vendor_id), product_code=int(c.product_code), use_record_port=bool(c.raw_port),
                   counts_per_mm=float(r.counts_per_mm), axis_v_limit=float(r.axis_v_limit),
                   axis_travel=float(r.axis_travel), following_window=float(r.following_window),
                   following_lag_ms=float(r.following_lag_ms), quick_stop_decel=float(r.quick_stop_decel))

    @property
    def counts_per_m(self) -> float:
        return self.counts_per_mm * 1e3

    @property
    def v_limit_counts(self) -> float:
        """Axis velocity limit, counts/s."""
        return self.axis_v_limit * self.counts_per_m

    @property
    def travel_counts(self) -> float:
        return self.axis_travel * self.counts_per_m
