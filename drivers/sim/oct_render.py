"""Simulated OCT: renders B5-scans (uint8) and exact labels from the tissue state and the needle pose.

API (stable)::

    r = OctRenderer(geom, seed=0, needle_radius_m=55e-6, angle_deg=45.0, randomize=False, **appearance)
    img, lab = r.render(tissue, tip_xyz_m, img_out=None, lab_out=None, frame_seed=None)
    r.render_layers(ilm_rows, rpe_rows, tips_xyz_m, img_out, lab_out=None, frame_seed=None)
    r.needle_rows(tips_xyz_m, out)           # (n_slices, n_ascans) int32 needle top rows (NO_NEEDLE if absent)
    Appearance.default() / Appearance.sample(rng)   # the per-frame appearance (domain randomisation)

``tip_xyz_m`` is (3,) or one tip per slice (n_slices, 3), m in scan coordinates (``rt/scan.py``);
``ilm_rows``/``rpe_rows`` are (n_slices, n_ascans) float rows (``Tissue.layer_rows``). ``lab_out=None``
skips the labels. ``frame_seed``: the frame's randomness (texture offsets, appearance when ``randomize``) is
drawn from it; without it from the renderer's own generator (seeded by ``seed``), so a renderer built with the
same seed and called in the same order gives identical frames.

Image model (log-intensity domain, 1 internal unit = 0.25 dB): per pixel
``v = retina_lut[relative depth] + rolloff[row] + speckle``, the needle's specular top surface and its echo
replacing it, tissue below the metal attenuated by ``shadow_db`` (shadow), then combined with an additive
noise floor (``max`` plus a log-sum correction) and mapped to uint8 by a display curve (gain, range, gamma).
Speckle is multiplicative and heavy-tailed (K-distributed intensity: exponential x gamma texture), pre-computed
as blurred complex fields (axial/lateral PSF baked into the texture) and sampled with random offsets per slice;
the layer profile is blurred axially per frame. Layers: bright NFL under the ILM, alternating plexiform /
nuclear bands, ELM, bright ellipsoid zone, bright RPE (its top edge is the RPE surface), choroid decaying below.

Labels (uint8, 0 background, 1 needle top surface, 2 ILM, 3 RPE): each surface is a band of
``label_band_rows`` (default 4) rows starting exactly at the surface row (``round`` of the float row), so the
first occurrence of a class along an A-scan is the surface's row. No layer label at or below the needle top
in a column the needle crosses (shadow); the needle band only where the needle's top surface is inside the image.

Needle: a cylinder of radius ``needle_radius_m`` along u = (cos a, 0, sin a) whose top generatrix in its own
plane y = tip_y ends at the tip (the bevel's sharp point). A slice at lateral offset dy sees it only when
|dy| < radius, its top surface lower by (radius - sqrt(radius^2 - dy^2)) along the normal, ending at the same
axial station; so the needle is absent in outer slices when the needle is laterally offset.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from numba import njit

from rt.scan import ScanGeometry, ScanError

NO_NEEDLE = 1 << 28  # needle_rows value where a column does not see the needle
_U = 4  # internal units per dB
_NF = 200  # noise-floor level in internal units
_LUT_PER_UNIT = 512  # retina LUT entries per unit of relative depth (ILM 0 .. RPE 1)
_LUT_UNITS = 3.0  # LUT covers relative depth [0, 3): retina, choroid, sclera
_NL = int(_LUT_PER_UNIT * _LUT_UNITS)
_TEX = 1024  # texture side (power of two)
_NE_MAX = 32  # needle echo LUT length


@dataclass(frozen=True)
class Appearance:
    """Per-frame appearance; ``sample`` draws it for domain randomisation. Units in the comments."""

    snr_db: float = 30.0  # dB, NFL above the noise floor
    gain_db: float = 0.0  # dB, overall signal gain
    display_range_db: float = 38.0  # dB, display dynamic range (black .. white)
    black_offset_db: float = -4.0  # dB, display black level relative to the noise floor
    gamma: float = 1.0  # 1, display gamma
    band_contrast: float = 1.0  # 1, scale of the layer-band modulation
    retina_atten_db: float = 6.0  # dB, attenuation from ILM to RPE
    choroid_db: float = -6.0  # dB, choroid level relative to the NFL
    choroid_decay_db: float = 22.0  # dB per retina thickness below the RPE
    rolloff_db: float = 5.0  # dB, sensitivity roll-off over the depth range
    speckle_gain: float = 1.0  # 1, scale of the log speckle
    texture: int = 0  # which pre-computed speckle texture (grain / tail), 0 .. 2
    axial_blur_rows: float = 1.0  # rows, sigma of the axial blur of the layer profile
    needle_db: float = 12.0  # dB, needle top surface above the NFL (specular)
    needle_echo_rows: int = 5  # rows, bright echo of the metal surface
    needle_gain_var_db: float = 3.0  # dB, variation of the needle brightness along the shaft
    shadow_db: float = 40.0  # dB, attenuation of the tissue signal below the metal

    RANGES = {
        "snr_db": (18.0, 40.0),
        "gain_db": (-6.0, 6.0),
        "display_range_db": (28.0, 50.0),
        "black_offset_db": (-10.0, 4.0),
        "gamma": (0.7, 1.4),
        "band_contrast": (0.5, 1.5),
        "retina_atten_db": (1.0, 14.0),
        "choroid_db": (-14.0, 0.0),
        "choroid_decay_db": (8.0, 40.0),
        "rolloff_db": (0.0, 12.0),
        "speckle_gain": (0.6, 1.4),
        "texture": (0, 2),
        "axial_blur_rows": (0.3, 3.0),
        "needle_db": (3.0, 20.0),
        "needle_echo_rows": (2, 12),
        "needle_gain_var_db": (0.0, 8.0),
        "shadow_db": (20.0, 60.0),
    }

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            lo, hi = self.RANGES[f.name]
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"Appearance.{f.name}={v!r} is out of range [{lo}, {hi}]")

    @classmethod
    def default(cls) -> "Appearance":
        return cls()

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "Appearance":
        kw = {}
        for f in fields(cls):
            lo, hi = cls.RANGES[f.name]
            if f.type in ("int", int):
                kw[f.name] = int(rng.integers(lo, hi + 1))
            else:
                kw[f.name] = float(rng.uniform(lo, hi))
        # keep the retina recognisable: not too low contrast at once
        kw["snr_db"] = max(kw["snr_db"], kw["display_range_db"] * 0.55)
        return cls(**kw)

    def replace(self, **kw) -> "Appearance":
        return replace(self, **kw)

    def as_dict(self) -> dict:
        return asdict(self)


# Retina reflectivity profile: (relative depth start, end, level dB relative to NFL peak). 0 = ILM, 1 = RPE.
_BANDS = (
    (0.00, 0.03, 0.0),  # ILM / NFL surface, brightest
    (0.03, 0.12, -3.0),  # NFL
    (0.12, 0.22, -9.0),  # GCL
    (0.22, 0.32, -5.0),  # IPL
    (0.32, 0.42, -13.0),  # INL (dark)
    (0.42, 0.49, -7.0),  # OPL
    (0.49, 0.71, -15.0),  # ONL (dark)
    (0.71, 0.74, -8.0),  # ELM
    (0.74, 0.80, -14.0),  # inner segments
    (0.80, 0.85, -1.0),  # ellipsoid zone (bright)
    (0.85, 0.93, -11.0),  # outer segments
    (0.93, 1.00, -6.0),  # interdigitation
    (1.00, 1.07, 1.0),  # RPE / Bruch complex (bright; its top edge is the RPE surface)
)


def _texture(rng: np.random.Generator, sig_ax: float, sig_lat: float, k_shape: float) -> np.ndarray:
    """Log-speckle texture (int8, 0.25 dB units, mean ~0): blurred complex Gaussian field intensity times a
    gamma-distributed local reflectivity (K-distributed, heavier tails for smaller ``k_shape``)."""
    n = _TEX
    f = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.fftfreq(n)[None, :]
    h = np.exp(-2 * (np.pi**2) * ((fy * sig_ax) ** 2 + (fx * sig_lat) ** 2))
    field = np.fft.ifft2(np.fft.fft2(f) * h)
    inten = np.abs(field) ** 2
    inten /= inten.mean()
    refl = rng.gamma(k_shape, 1.0 / k_shape, size=(n, n))
    db = 10 * np.log10(inten * refl + 1e-6)
    db -= np.median(db)
    return np.clip(np.round(db * _U), -127, 127).astype(np.int8)


@njit(cache=True, nogil=True)
def _needle_rows(tips, ys, xs, radius, ca, sa, axial, n_rows, ntop, ngain_db, gain_var, phase):
    ns, na = ntop.shape
    ta = sa / ca
    for s in range(ns):
        px = tips[s, 0]
        py = tips[s, 1]
        pz = tips[s, 2]
        dy = ys[s] - py
        if abs(dy) >= radius:
            for a in range(na):
                ntop[s, a] = NO_NEEDLE
                ngain_db[s, a] = 0
            continue
        e = radius - math.sqrt(radius * radius - dy * dy)
        ex = px - e * sa
        ez = pz + e * ca
        for a in range(na):
            x = xs[a]
            if x <= ex:
                z = ez + (x - ex) * ta
                r = int(math.floor(z / axial + 0.5))
                if r > n_rows:
                    r = n_rows
                ntop[s, a] = r
                # specular variation along the shaft (smooth, deterministic per frame phase)
                ngain_db[s, a] = int(_U * gain_var * math.sin(x * 9000.0 + phase) * math.sin(x * 2300.0 + 1.7 * phase))
            else:
                ntop[s, a] = NO_NEEDLE
                ngain_db[s, a] = 0


@njit(cache=True, nogil=True, fastmath=True)
def _render(img, ilm, kscale, ntop, ngain, base_lut, needle_lut, n_echo, shadow_u, rolloff, spk, noise_tex,
            offs, sgain16, noise_u, tone, noise_tone, corr):
    ns, nr, na = img.shape
    M = spk.shape[0] - 1
    nl = base_lut.shape[0] - 1
    for s in range(ns):
        oy1 = offs[s, 0]
        ox1 = offs[s, 1]
        oy2 = offs[s, 2]
        ox2 = offs[s, 3]
        # rows above every surface / below every structure: noise only
        lo = nr
        hi = 0
        for a in range(na):
            t = int(ilm[s, a])
            nt = ntop[s, a]
            if nt < t:
                t = nt
            if t < lo:
                lo = t
            b = int(ilm[s, a] + nl / kscale[s, a]) + 2
            if nt != NO_NEEDLE and nt + n_echo > b:
                b = nt + n_echo
            if b > hi:
                hi = b
        if lo < 0:
            lo = 0
        if hi > nr:
            hi = nr
        if lo > hi:
            lo = hi
        for row in range(nr):
            tr2 = (row + oy2) & M
            if row < lo or row >= hi:
                for a in range(na):
                    img[s, row, a] = noise_tone[noise_tex[tr2, (a + ox2) & M] + 128]
                continue
            tr1 = (row + oy1) & M
            roll = rolloff[row]
            for a in range(na):
                rel = (row - ilm[s, a]) * kscale[s, a]
                ri = np.int32(rel) + 1
                if rel < 0.0:
                    ri = 0
                if ri > nl:
                    ri = nl
                v = base_lut[ri]
                nd = row - ntop[s, a]
                if nd >= 0:
                    if nd < n_echo:
                        v = needle_lut[nd] + ngain[s, a]
                    else:
                        v -= shadow_u
                v += roll + ((np.int32(spk[tr1, (a + ox1) & M]) * sgain16) >> 4)
                n = noise_u + np.int32(noise_tex[tr2, (a + ox2) & M])
                d = v - n
                if d >= 0:
                    hv = v
                else:
                    hv = n
                    d = -d
                if d > 63:
                    d = 63
                hv += corr[d]
                if hv < 0:
                    hv = 0
                if hv > 1023:
                    hv = 1023
                img[s, row, a] = tone[hv]


@njit(cache=True, nogil=True)
def _labels(lab, ilm, rpe, ntop, band):
    ns, nr, na = lab.shape
    for s in range(ns):
        for row in range(nr):
            for a in range(na):
                lab[s, row, a] = 0
        for a in range(na):
            nt = ntop[s, a]
            lim = nr
            if nt != NO_NEEDLE:
                lim = nt
                if lim < 0:
                    lim = 0
                if 0 <= nt < nr:
                    e = nt + band
                    if e > nr:
                        e = nr
                    for r in range(nt, e):
                        lab[s, r, a] = 1
            if lim > nr:
                lim = nr
            ir = int(math.floor(ilm[s, a] + 0.5))
            if 0 <= ir < lim:
                e = ir + band
                if e > lim:
                    e = lim
                for r in range(ir, e):
                    lab[s, r, a] = 2
            rr = int(math.floor(rpe[s, a] + 0.5))
            if 0 <= rr < lim:
                e = rr + band
                if e > lim:
                    e = lim
                for r in range(rr, e):
                    lab[s, r, a] = 3


class OctRenderer:
    """Renders B5-scans and labels for one scan geometry (see the module docstring)."""

    def __init__(self, geom: ScanGeometry, seed: int = 0, *, needle_radius_m: float = 55e-6, angle_deg: float = 45.0,
                 label_band_rows: int = 4, randomize: bool = False, appearance: Appearance | None = None, **appearance_kw):
        if not (10e-6 <= needle_radius_m <= 500e-6):
            raise ValueError(f"needle_radius_m={needle_radius_m} must be in [10e-6, 500e-6] m")
        if not (10.0 <= angle_deg <= 80.0):
            raise ValueError(f"angle_deg={angle_deg} must be in [10, 80]")
        if not (1 <= int(label_band_rows) <= 16):
            raise ValueError(f"label_band_rows={label_band_rows} must be in [1, 16]")
        self.geom = geom
        self.needle_radius_m = float(needle_radius_m)
        self.angle_rad = math.radians(angle_deg)
        self.label_band_rows = int(label_band_rows)
        self.randomize = bool(randomize)
        base = appearance or Appearance()
        self.appearance = base.replace(**appearance_kw) if appearance_kw else base
        self._rng = np.random.default_rng(seed)
        trng = np.random.default_rng([int(seed), 0x0C7])
        self._tex = [_texture(trng, 1.0, 1.3, 4.0), _texture(trng, 1.6, 2.2, 2.0), _texture(trng, 0.7, 1.0, 1.3)]
        self._noise_tex = _texture(trng, 0.8, 0.9, 50.0)
        ns, nr, na = geom.shape
        sp = geom.spacing
        self._xs = np.arange(na, dtype=np.float64) * sp.lateral_m
        self._ys = (np.arange(ns, dtype=np.float64) - (ns - 1) / 2.0) * sp.slice_m
        self._ilm = np.empty((ns, na), np.float64)
        self._rpe = np.empty((ns, na), np.float64)
        self._kscale = np.empty((ns, na), np.float32)
        self._ilm32 = np.empty((ns, na), np.float32)
        self._ntop = np.empty((ns, na), np.int32)
        self._ngain = np.empty((ns, na), np.int32)
        self._tips = np.empty((ns, 3), np.float64)
        self._offs = np.empty((ns, 4), np.int64)
        self._base_lut = np.empty(_NL + 1, np.int32)
        self._needle_lut = np.empty(_NE_MAX, np.int32)
        self._rolloff = np.empty(nr, np.int32)
        self._tone = np.empty(1024, np.uint8)
        self._noise_tone = np.empty(256, np.uint8)
        d = np.arange(64) / _U
        self._corr = np.round(_U * 10 * np.log10(1 + 10 ** (-d / 10))).astype(np.int32)
        self._rel = (np.arange(_NL) + 0.5) / _LUT_PER_UNIT
        self._profile_cache: tuple | None = None
        self.last_appearance = self.appearance

    # ----- per-frame tables -----
    def _tables(self, ap: Appearance, mean_thickness_rows: float) -> None:
        rel = self._rel
        prof = np.full(_NL, -30.0)
        for r0, r1, lvl in _BANDS:
            prof[(rel >= r0) & (rel < r1)] = lvl * ap.band_contrast
        prof[rel < 1.0] -= ap.retina_atten_db * rel[rel < 1.0]
        below = rel >= 1.07
        prof[below] = ap.choroid_db - ap.retina_atten_db - ap.choroid_decay_db * (rel[below] - 1.07)
        # axial blur (sigma in rows -> relative-depth units of the mean thickness), only within the tissue
        sig = ap.axial_blur_rows / max(mean_thickness_rows, 10.0) * _LUT_PER_UNIT
        if sig > 0.3:
            k = np.arange(-int(3 * sig) - 1, int(3 * sig) + 2)
            ker = np.exp(-0.5 * (k / sig) ** 2)
            ker /= ker.sum()
            padded = np.concatenate([np.full(len(k), prof[0]), prof, np.full(len(k), prof[-1])])
            prof = np.convolve(padded, ker, mode="same")[len(k):-len(k)]
        sig_u = _NF + _U * (ap.snr_db + ap.gain_db)
        self._base_lut[0] = -10000  # vitreous: no tissue signal
        self._base_lut[1:] = np.round(sig_u + _U * prof).astype(np.int32)
        ne = min(int(ap.needle_echo_rows), _NE_MAX)
        self._n_echo = ne
        e = np.arange(_NE_MAX)
        nl = ap.needle_db - 14.0 * np.clip(e - 1, 0, None) / max(ne, 1)
        self._needle_lut[:] = np.round(sig_u + _U * nl).astype(np.int32)
        self._shadow_u = int(round(_U * ap.shadow_db))
        nr = self.geom.n_rows
        self._rolloff[:] = np.round(-_U * ap.rolloff_db * (np.arange(nr) / nr) ** 2).astype(np.int32)
        v = np.arange(1024) / _U
        black = _NF / _U + ap.black_offset_db
        x = np.clip((v - black) / ap.display_range_db, 0.0, 1.0) ** ap.gamma
        self._tone[:] = np.round(255 * x).astype(np.uint8)
        self._noise_tone[:] = self._tone[np.clip(_NF + np.arange(-128, 128), 0, 1023)]
        self._sgain16 = int(round(16 * ap.speckle_gain))

    def needle_rows(self, tips_xyz_m, out: np.ndarray | None = None) -> np.ndarray:
        """(n_slices, n_ascans) int32 rows of the needle's top surface per column; ``NO_NEEDLE`` where absent.
        Rows may be negative (needle above the image: the column is still shadowed)."""
        tips = self._tips_array(tips_xyz_m)
        out = self._ntop if out is None else out
        g = self.geom
        _needle_rows(tips, self._ys, self._xs, self.needle_radius_m, math.cos(self.angle_rad), math.sin(self.angle_rad),
                     g.spacing.axial_m, g.n_rows, out, self._ngain, 0.0, 0.0)
        return out

    def _tips_array(self, tips_xyz_m) -> np.ndarray:
        t = np.asarray(tips_xyz_m, dtype=np.float64)
        ns = self.geom.n_slices
        if t.shape == (3,):
            self._tips[:] = t
        elif t.shape == (ns, 3):
            self._tips[:] = t
        else:
            raise ScanError(f"needle tip: expected shape (3,) or ({ns}, 3), got {t.shape}")
        if not np.isfinite(self._tips).all():
            raise ScanError("needle tip: not finite")
        return self._tips

    def render(self, tissue, tip_xyz_m, img_out=None, lab_out=None, frame_seed=None, *, labels: bool = True):
        """Render the tissue's current state with the needle at ``tip_xyz_m``. Returns (img, lab or None)."""
        tissue.layer_rows(self._ilm, self._rpe)
        if lab_out is None and labels:
            lab_out = np.empty(self.geom.shape, np.uint8)
        return self.render_layers(self._ilm, self._rpe, tip_xyz_m, img_out, lab_out, frame_seed)

    def render_layers(self, ilm_rows, rpe_rows, tips_xyz_m, img_out=None, lab_out=None, frame_seed=None):
        """Render from explicit (n_slices, n_ascans) ILM/RPE rows. Returns (img, lab) (lab None if not given)."""
        g = self.geom
        shape2 = (g.n_slices, g.n_ascans)
        ilm_rows = np.asarray(ilm_rows, dtype=np.float64)
        rpe_rows = np.asarray(rpe_rows, dtype=np.float64)
        if ilm_rows.shape != shape2 or rpe_rows.shape != shape2:
            raise ScanError(f"layer rows: expected shape {shape2}, got {ilm_rows.shape} and {rpe_rows.shape}")
        if img_out is None:
            img_out = np.empty(g.shape, np.uint8)
        for name, arr in (("img_out", img_out), ("lab_out", lab_out)):
            if arr is not None and (arr.shape != g.shape or arr.dtype != np.uint8 or not arr.flags.c_contiguous):
                raise ScanError(f"{name}: expected a C-contiguous uint8 array of shape {g.shape}")
        rng = self._rng if frame_seed is None else np.random.default_rng(frame_seed)
        ap = Appearance.sample(rng) if self.randomize else self.appearance
        self.last_appearance = ap
        th = rpe_rows - ilm_rows
        if not (np.isfinite(th).all() and th.min() > 0.5):
            raise ScanError("layer rows: not finite, or RPE not below the ILM")
        mean_th = float(np.median(th))
        self._tables(ap, mean_th)
        np.divide(float(_LUT_PER_UNIT), th, out=self._kscale, casting="unsafe")
        self._ilm32[:] = ilm_rows
        tips = self._tips_array(tips_xyz_m)
        _needle_rows(tips, self._ys, self._xs, self.needle_radius_m, math.cos(self.angle_rad), math.sin(self.angle_rad),
                     g.spacing.axial_m, g.n_rows, self._ntop, self._ngain, ap.needle_gain_var_db,
                     float(rng.uniform(0, 2 * math.pi)))
        self._offs[:] = rng.integers(0, _TEX, size=(g.n_slices, 4))
        spk = self._tex[int(ap.texture)]
        _render(img_out, self._ilm32, self._kscale, self._ntop, self._ngain, self._base_lut, self._needle_lut,
                self._n_echo, self._shadow_u, self._rolloff, spk, self._noise_tex, self._offs, self._sgain16,
                _NF, self._tone, self._noise_tone, self._corr)
        if lab_out is not None:
            _labels(lab_out, ilm_rows, rpe_rows, self._ntop, self.label_band_rows)
        return img_out, lab_out
