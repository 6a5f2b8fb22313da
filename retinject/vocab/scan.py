"""B5-scan conventions shared by every part: shape, label classes, spacing.

A B5-scan is an array of shape (n_slices, n_rows, n_ascans) = (slice, depth row, A-scan),
``uint8`` (or ``float32`` in [0, 1]). Rows grow downward (deeper). Labels have the same shape,
``uint8``: 0 background, 1 needle (top surface), 2 ILM, 3 RPE.

Scan coordinates (SI, metres), used by the simulator, geometry and control alike:
    x = ascan * spacing.lateral_m         (along the B-scan, needle runs toward +x)
    y = (slice - (n_slices - 1) / 2) * spacing.slice_m
    z = row * spacing.axial_m             (depth, +z is deeper)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LABEL_BACKGROUND = 0
LABEL_NEEDLE = 1
LABEL_ILM = 2
LABEL_RPE = 3
CLASS_NAMES = ("background", "needle", "ilm", "rpe")

#: Reference Leica EnFocus geometry.
REF_N_SLICES = 5
REF_N_ROWS = 1024
REF_N_ASCANS = 1000
REF_AXIAL_M = 3.379e-3 / 1024  # 3.30 um per row
REF_LATERAL_M = 4.0e-3 / 1000  # 4.0 um per A-scan
REF_SLICE_M = 25e-6  # five slices over 0.1 mm


class ScanError(ValueError):
    """A volume that is not a usable B5-scan (shape, dtype, values). Message says what is wrong."""


@dataclass(frozen=True)
class Spacing:
    """Voxel spacing in metres: axial (per row), lateral (per A-scan), between slices."""

    axial_m: float = REF_AXIAL_M
    lateral_m: float = REF_LATERAL_M
    slice_m: float = REF_SLICE_M

    def __post_init__(self) -> None:
        for name in ("axial_m", "lateral_m", "slice_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 < v < 1e-3):
                raise ScanError(f"spacing {name}={v!r} must be in (0, 1e-3) m")

    @classmethod
    def from_um(cls, axial_um: float, lateral_um: float, slice_um: float) -> "Spacing":
        return cls(axial_um * 1e-6, lateral_um * 1e-6, slice_um * 1e-6)

    def as_um(self) -> tuple[float, float, float]:
        return (self.axial_m * 1e6, self.lateral_m * 1e6, self.slice_m * 1e6)


@dataclass(frozen=True)
class ScanGeometry:
    """Shape of a B5-scan and its spacing."""

    n_slices: int = REF_N_SLICES
    n_rows: int = REF_N_ROWS
    n_ascans: int = REF_N_ASCANS
    spacing: Spacing = Spacing()

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.n_slices, self.n_rows, self.n_ascans)

    def x_of_ascan(self, ascan):
        return np.asarray(ascan) * self.spacing.lateral_m

    def y_of_slice(self, s):
        return (np.asarray(s) - (self.n_slices - 1) / 2.0) * self.spacing.slice_m

    def z_of_row(self, row):
        return np.asarray(row) * self.spacing.axial_m

    def row_of_z(self, z):
        return np.asarray(z) / self.spacing.axial_m

    def ascan_of_x(self, x):
        return np.asarray(x) / self.spacing.lateral_m

    def slice_of_y(self, y):
        return np.asarray(y) / self.spacing.slice_m + (self.n_slices - 1) / 2.0


def validate_volume(vol, geom: ScanGeometry | None = None, *, labels: bool = False, what: str = "volume") -> np.ndarray:
    """Check a B5 volume (intensities or labels) and return it as an ndarray; raise ScanError if unusable.

    Intensities: uint8, or float32/float64 in [0, 1] and finite. Labels: uint8 in {0,1,2,3}.
    With ``geom`` the shape must match it exactly; without, any (n_slices, rows, ascans) with sizes >= 1.
    """
    if not isinstance(vol, np.ndarray):
        raise ScanError(f"{what}: expected a numpy array, got {type(vol).__name__}")
    if vol.ndim != 3:
        raise ScanError(f"{what}: expected 3 dimensions (slice, row, A-scan), got shape {vol.shape}")
    if geom is not None and vol.shape != geom.shape:
        raise ScanError(f"{what}: shape {vol.shape} does not match the configured scan {geom.shape}")
    if min(vol.shape) < 1:
        raise ScanError(f"{what}: empty shape {vol.shape}")
    if labels:
        if vol.dtype != np.uint8:
            raise ScanError(f"{what}: labels must be uint8 (0..3), got dtype {vol.dtype}")
        mx = int(vol.max())
        if mx > 3:
            raise ScanError(f"{what}: label value {mx} is not a class (0 background, 1 needle, 2 ILM, 3 RPE)")
        return vol
    if vol.dtype == np.uint8:
        return vol
    if vol.dtype in (np.float32, np.float64):
        if not np.isfinite(vol).all():
            raise ScanError(f"{what}: contains NaN or inf")
        lo, hi = float(vol.min()), float(vol.max())
        if lo < 0.0 or hi > 1.0:
            raise ScanError(f"{what}: float intensities must lie in [0, 1], got [{lo:.3g}, {hi:.3g}]")
        return vol
    raise ScanError(f"{what}: dtype {vol.dtype} is not supported (uint8, or float32 in [0, 1])")
