"""CAN bus load of the cyclic exchange, worst case (maximum bit stuffing), classic CAN 2.0A/B.

Bits of one data frame with ``n`` data bytes (ISO 11898-1): the stuffed part (SOF, identifier, control, data,
CRC) is ``34 + 8n`` bits with an 11-bit identifier (``54 + 8n`` with a 29-bit one) and gains at most one stuff
bit per 4 bits after the first: ``floor((stuffed - 1) / 4)``; the unstuffed tail (CRC delimiter, ACK, EOF,
intermission) is 13 bits. So 55 bits for a SYNC (0 bytes), 115 for 6 bytes, 135 for 8 bytes.
"""
from __future__ import annotations

from dataclasses import dataclass

MAX_LOAD = 0.5  # refuse configurations above this fraction of the bitrate


def frame_bits(n_bytes: int, extended: bool = False) -> int:
    """Worst-case bits on the wire of one classic CAN data frame with ``n_bytes`` (0..8) of data."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN frames carry 0..8 data bytes, got {n_bytes}")
    stuffed = (54 if extended else 34) + 8 * n_bytes
    return stuffed + (stuffed - 1) // 4 + 13


@dataclass(frozen=True)
class BusLoad:
    rate_hz: float
    bitrate: int
    bits_per_cycle: float  # cyclic frames per control period (SYNC + RPDOs + synchronous TPDOs)
    bits_per_s: float  # including the periodic traffic (heartbeats, event-timer TPDOs)
    load: float  # fraction of the bitrate

    def __str__(self) -> str:
        return (f"CAN bus load {100 * self.load:.1f} % of {self.bitrate / 1e3:.0f} kbit/s at {self.rate_hz:g} Hz "
                f"({self.bits_per_cycle:.0f} bits/cycle, {self.bits_per_s / 1e3:.1f} kbit/s worst-case stuffing; "
                f"limit {100 * MAX_LOAD:.0f} %)")


def cyclic_load(rate_hz: float, bitrate: int, cyclic_frame_bytes: list[int],
                periodic: list[tuple[int, float]] = ()) -> BusLoad:
    """Load of ``cyclic_frame_bytes`` (data length of every frame sent once per cycle) at ``rate_hz`` plus
    ``periodic`` frames given as (data bytes, frequency in Hz)."""
    if rate_hz <= 0 or bitrate <= 0:
        raise ValueError(f"rate ({rate_hz} Hz) and bitrate ({bitrate} bit/s) must be positive")
    per_cycle = float(sum(frame_bits(n) for n in cyclic_frame_bytes))
    bps = per_cycle * rate_hz + sum(frame_bits(n) * f for n, f in periodic)
    return BusLoad(rate_hz, bitrate, per_cycle, bps, bps / bitrate)
