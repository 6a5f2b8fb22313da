"""Synthetic labelled B5-scans with exact ground truth, for warm-up, kernel tests and property tests.

Not the simulator (``drivers/sim``): a deliberately simple geometric scene - tilted, curved ILM and RPE
surfaces (optionally dented near the needle), a 45 deg cylindrical needle whose top surface is seen in the
slices its cross-section reaches, its shadow hiding the layers below it, label bands of a few rows, and a
plain intensity image (dark vitreous, grey retina, bright RPE and needle, dark shadow, multiplicative
speckle). Rows/A-scans are full-resolution scan units; truth surfaces are continuous rows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinject.vocab.scan import ScanGeometry


@dataclass
class SynthCase:
    labels: np.ndarray  # uint8 (S, R, A)
    image: np.ndarray  # uint8 (S, R, A)
    ilm: np.ndarray  # (S, A) true ILM row
    rpe: np.ndarray  # (S, A) true RPE row
    shadow: np.ndarray  # bool (S, A): needle present in that A-scan (layers below it hidden)
    needle_top: np.ndarray  # (S, A) top-surface row, NaN where no needle
    tip_slice: int  # slice nearest the needle centre (-1: no needle)
    tip_ascan: float
    tip_row: float


def synth_case(
    geom: ScanGeometry = ScanGeometry(),
    seed: int = 0,
    *,
    needle: bool = True,
    depth_rows: float = 60.0,
    tip_ascan: float | None = None,
    flip: bool = False,
    centre_slice_offset: float = 0.0,
    radius_um: float = 100.0,
    angle_deg: float = 45.0,
    band: int = 3,
    ilm_visible_under_shaft: float = 0.0,
    dent_rows: float = 20.0,
    noise: float = 0.25,
) -> SynthCase:
    """One scene. ``depth_rows``: tip depth below the (undented) ILM along the tip A-scan, < 0 above it.

    ``centre_slice_offset``: needle axis y offset in slices from the middle slice. ``flip``: the needle
    enters from the right (mirror image). Deterministic for a seed.
    """
    rng = np.random.default_rng(seed)
    ns, nr, na = geom.shape
    sp = geom.spacing
    a = np.arange(na, dtype=float)
    s_idx = np.arange(ns, dtype=float)
    # layers (rows): base + tilt + curvature + a small change across slices
    base = nr * rng.uniform(0.15, 0.25)
    tilt = rng.uniform(-0.1, 0.1) * nr / na
    curv = rng.uniform(-1.0, 1.0) * 0.1 * nr / (na * na)
    ytilt = rng.uniform(-0.5, 0.5)
    ilm0 = base + tilt * (a - na / 2) + curv * (a - na / 2) ** 2
    ilm = ilm0[None, :] + ytilt * (s_idx[:, None] - (ns - 1) / 2)
    thick = nr * rng.uniform(0.13, 0.16) * (1.0 + 0.05 * np.sin(2 * np.pi * a / na * rng.uniform(0.5, 2.0)))[None, :]
    rpe = ilm + thick
    ilm = ilm.copy()
    shadow = np.zeros((ns, na), bool)
    top = np.full((ns, na), np.nan)
    t_slice, t_a, t_r = -1, np.nan, np.nan
    if needle:
        ang = np.deg2rad(angle_deg)
        ta = tip_ascan if tip_ascan is not None else na * rng.uniform(0.5, 0.65)
        ti = int(np.clip(round(ta), 0, na - 1))
        # depth of the axis tip so that the top surface of the centre slice ends depth_rows below the ILM
        r_rows = radius_um * 1e-6 / sp.axial_m
        tr_top = ilm0[ti] + depth_rows
        slope = np.tan(ang) * sp.lateral_m / sp.axial_m  # rows per A-scan
        yc = (ns - 1) / 2 + centre_slice_offset
        if dent_rows > 0 and depth_rows > -5:
            # the ILM is pushed down around the entry point
            x_entry = ta - (tr_top - ilm0[ti]) / slope
            dent = dent_rows * np.exp(-0.5 * ((a - x_entry) / (0.04 * na)) ** 2)
            ilm = ilm + dent[None, :]
        for s in range(ns):
            dy_m = (s - yc) * sp.slice_m
            if abs(dy_m) >= radius_um * 1e-6:
                continue
            drop = (r_rows - np.sqrt(max(r_rows**2 - (dy_m / sp.axial_m) ** 2, 0.0))) / np.cos(ang)  # off-centre: lower
            # ... and ends at the same axial station (a blunt cannula's flat end, as the renderer draws it): the
            # end point moved along the normal, back by drop cos(a) sin(a) (m, axially scaled) laterally
            end = ta - drop * np.cos(ang) * np.sin(ang) * sp.axial_m / sp.lateral_m
            cols = a <= end
            z = tr_top + drop + slope * (a - ta)
            ok = cols & (z >= 0) & (z < nr - band)
            top[s, ok] = z[ok]
            shadow[s, ok] = True
        t_slice = int(np.argmin(np.abs(s_idx - yc))) if np.isfinite(top).any() else -1
        if t_slice >= 0:
            okc = np.flatnonzero(np.isfinite(top[t_slice]))
            if okc.size:
                last = okc[-1]
                t_a = float(last)
                t_r = float(top[t_slice, last])
            else:
                t_slice = -1
    rpe = np.maximum(rpe, ilm + 10)
    if flip:
        ilm, rpe, shadow, top = ilm[:, ::-1].copy(), rpe[:, ::-1].copy(), shadow[:, ::-1].copy(), top[:, ::-1].copy()
        if t_slice >= 0:
            t_a = na - 1 - t_a
    labels = np.zeros(geom.shape, np.uint8)
    img = np.full(geom.shape, 12.0)
    rows = np.arange(nr)[:, None]
    for s in range(ns):
        il = np.round(ilm[s]).astype(int)
        rp = np.round(rpe[s]).astype(int)
        tp = np.where(np.isfinite(top[s]), np.round(np.nan_to_num(top[s], nan=-1e6)), -10**6).astype(int)
        retina = (rows >= il[None, :]) & (rows < rp[None, :])
        img[s][retina] = 90.0
        rpe_band = (rows >= rp[None, :]) & (rows < rp[None, :] + 12)
        img[s][rpe_band] = 200.0
        ilm_band = (rows >= il[None, :]) & (rows < il[None, :] + 4)
        img[s][ilm_band] = 150.0
        needle_body = shadow[s][None, :] & (rows >= tp[None, :])
        img[s][needle_body] = 6.0
        needle_band = shadow[s][None, :] & (rows >= tp[None, :]) & (rows < tp[None, :] + 5)
        img[s][needle_band] = 250.0
        for c in range(na):
            if shadow[s, c]:
                labels[s, tp[c] : tp[c] + band, c] = 1
                if il[c] < tp[c] or rng.random() < ilm_visible_under_shaft:
                    labels[s, il[c] : min(il[c] + band, tp[c]) if il[c] < tp[c] else il[c] + band, c] = 2
            else:
                labels[s, il[c] : il[c] + band, c] = 2
                labels[s, rp[c] : rp[c] + band, c] = 3
    img *= rng.gamma(1.0 / noise**2, noise**2, size=img.shape) if noise > 0 else 1.0
    image = np.clip(img, 0, 255).astype(np.uint8)
    return SynthCase(labels, image, ilm, rpe, shadow, top, t_slice, t_a, t_r)


def pool_labels(labels: np.ndarray, pr: int, pc: int) -> np.ndarray:
    """Coarse labels the way the segmenter is trained (tools/train/data.coarse_labels): a (pr x pc) block
    takes the highest-priority class present in it, needle > ILM > RPE > background."""
    ns, nr, na = labels.shape
    hv, wv = nr // pr, na // pc
    b = labels[:, : hv * pr, : wv * pc].reshape(ns, hv, pr, wv, pc)
    rank = np.array([0, 3, 2, 1], np.uint8)[np.minimum(b, 3)]
    best = rank.max(axis=(2, 4))
    return np.array([0, 3, 2, 1], np.uint8)[best]


# --------------------------------------------------------------------------------------------------------------
# Label volumes with the shapes of real annotations (annotators' polylines rasterised 3 rows thick)

#: kinds of annotation-shaped scenes: the needle's relative depth at the tip and how much of the layers is labelled
ANNOTATION_KINDS = ("deep", "shallow", "split", "partial")


@dataclass
class AnnotationCase:
    labels: np.ndarray  # uint8 (S, R, A), classes 0..3
    ilm: np.ndarray  # (S, A) true ILM row (the annotated polyline, defined over the whole width)
    rpe: np.ndarray  # (S, A) true RPE row
    needle_top: np.ndarray  # (S, A) needle top-surface polyline row as labelled, NaN where not labelled
    tip_slice: int  # slice nearest the needle's axis
    tip_ascan: float  # the needle's end in that slice (A-scan)
    tip_row: float  # (row)
    rel_depth: float  # (tip - ILM) / (RPE - ILM) at the tip A-scan of the tip slice
    crossing_ascan: float  # where the needle passes the ILM (the hook's end), A-scan
    params: dict


def draw_polyline(lab, s, xs, ys, value, thickness=3, keep=()):
    """Rasterise the polyline (xs, ys) (A-scan, row; continuous) into lab[s] the way the Supervisely loader does
    (``retinject.tools.train.supervisely.rasterize_polyline``): samples every 0.25 px, at each the pixels of column
    round(x), rows round(y) .. round(y) + thickness - 1 (the band starts at the line). ``keep``: label values
    not to overwrite (empty: the later line wins)."""
    _, nr, na = lab.shape
    pts_x, pts_y = [], []
    for i in range(len(xs) - 1):
        n = max(2, int(np.ceil(4 * max(abs(xs[i + 1] - xs[i]), abs(ys[i + 1] - ys[i])))) + 1)
        t = np.linspace(0.0, 1.0, n)
        pts_x.append(xs[i] + t * (xs[i + 1] - xs[i]))
        pts_y.append(ys[i] + t * (ys[i + 1] - ys[i]))
    if not pts_x:
        return
    px = np.floor(np.concatenate(pts_x) + 0.5).astype(np.int64)
    py = np.floor(np.concatenate(pts_y) + 0.5).astype(np.int64)
    for d in range(thickness):
        y = py + d
        ok = (px >= 0) & (px < na) & (y >= 0) & (y < nr)
        yy, xx = y[ok], px[ok]
        if len(keep):
            free = ~np.isin(lab[s, yy, xx], keep)
            yy, xx = yy[free], xx[free]
        lab[s, yy, xx] = value


def _runs(mask):
    """(start, stop) of the True runs of a 1-D bool array."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def annotation_case(geom: ScanGeometry = ScanGeometry(), seed: int = 0, kind: str = "deep", *,
                    rel_depth: float | None = None, run_past_crossing: float | None = None,
                    ilm_visible_under_shaft: float = 0.25, rpe_visible_under_shaft: float = 0.2,
                    truncate: bool | None = None, priority: bool | None = None) -> AnnotationCase:
    """A label volume shaped like the public dataset's annotations, with its polylines as the truth.

    The needle (top-surface polyline of a 42 gauge needle, 100 um across) enters from the top edge running down
    and to the right at 45 deg and ends at the tip; the slices its cross-section does not reach (0 and/or 4,
    the axis lies within +/- 0.6 slices of the middle) have no needle, the others see its top lower and ending
    earlier, at the same axial station (a blunt cannula's flat end, as the renderer draws it). The ILM is pushed
    down where the needle enters and hooks onto the shaft there (the ILM polyline ends at the needle). Under the shaft the layers are labelled in random runs (ILM ~25 %, RPE ~20 %
    of the A-scans); under the needle's thin end (its last 5-20 A-scans) and beyond the tip they are labelled.
    Layers: ILM around row 174 +/- 40, tilted up to ~250 rows over the scan, curved; thickness 133-172 rows,
    thinner under the tip; the RPE pressed down locally (up to ~18 rows) by a needle close to it. Rows/A-scans are full-res (sizes scale with the scan).

    ``kind``: "deep" (relative depth 0.75-1.0, the needle running 30-55 A-scans past its ILM crossing),
    "shallow" (0.1-0.7), "split" (ILM and RPE labelled on both sides of the shadow, split in two by it),
    "partial" (layers labelled only from some way right of the needle's crossing, and in half the cases only up
    to 0-30 A-scans past the tip; the other kinds label from the crossing in 70 % of the cases, else from near
    the left edge).
    ``truncate``: some slices' needle polyline stops near the ILM crossing (the annotator did not follow the
    needle into the tissue there; one slice runs on to its end); default: half the deep cases.
    ``priority``: classes drawn needle > ILM > RPE as the Supervisely loader does (default 70 %), else in a
    random order, the later line winning where lines overlap. Deterministic for a seed.
    """
    if kind not in ANNOTATION_KINDS:
        raise ValueError(f"kind {kind!r} is not one of {ANNOTATION_KINDS}")
    rng = np.random.default_rng(seed)
    ns, nr, na = geom.shape
    sp = geom.spacing
    a = np.arange(na, dtype=float)
    slope = np.tan(np.deg2rad(45.0)) * sp.lateral_m / sp.axial_m  # rows per A-scan
    rs = nr / 1024.0  # sizes below are for the reference 1024-row, 1000-A-scan scan
    cs = na / 1000.0
    ilm_base = nr * 0.17 + rng.uniform(-40, 40) * rs
    tilt = rng.uniform(-0.25, 0.25) * rs / cs
    curv = rng.uniform(-1.0, 1.0) * 60.0 * rs / (na / 2) ** 2
    normal = ilm_base + tilt * (a - na / 2) + curv * (a - na / 2) ** 2
    thick0 = rng.uniform(133, 172) * rs
    thick = thick0 * (1.0 + 0.04 * np.sin(2 * np.pi * a / na * rng.uniform(0.5, 2.0) + rng.uniform(0, 6.3)))
    rpe1 = normal + thick
    ta = rng.uniform(0.5, 0.7) * na
    ti = int(round(ta))
    w_hook = rng.uniform(8, 20) * cs  # lateral decay of the hook (A-scans)
    thin = rng.uniform(0.0, 0.2)  # retina thinner under the tip: the ILM pushed down by this fraction
    n_t, r_t = normal[ti] + thin * thick[ti] * 0.5, rpe1[ti]
    if kind == "deep":
        rd = rel_depth if rel_depth is not None else rng.uniform(0.75, 1.0)
        L = run_past_crossing if run_past_crossing is not None else rng.uniform(30, 55) * cs
    else:
        rd = rel_depth if rel_depth is not None else rng.uniform(0.1, 0.7)
        L = run_past_crossing
        if L is None:  # the needle meets the ILM pushed down 5-30 rows at the crossing
            amp = rng.uniform(5, 30) * rs
            L = 20.0 * cs
            for _ in range(30):  # fixed point: the crossing's A-scan depends on where the tip ends up
                ilm_t = n_t + amp * np.exp(-L / w_hook)
                tip = ilm_t + rd * (r_t - ilm_t)
                L = max(3.0, (tip - (float(np.interp(ta - L, a, normal)) + amp)) / slope)
    xc = ta - L
    e = np.exp(-L / w_hook)
    n_c = float(np.interp(xc, a, normal))
    # the tip at relative depth rd of the hooked ILM and the RPE at its A-scan; the hook's depth at the crossing
    # is the needle's row there: tip = (1 - rd) (n_t + e (tip - slope L - n_c)) + rd r_t
    tip = ((1 - rd) * (n_t - e * (slope * L + n_c)) + rd * r_t) / (1.0 - (1 - rd) * e)
    amp = tip - slope * L - n_c
    hook = amp * np.exp(-np.clip(a - xc, 0, None) / w_hook)
    dent = thin * thick * 0.5 * np.exp(-0.5 * ((a - ta) / (0.06 * na)) ** 2)
    ilm1 = normal + hook + dent
    # the RPE is barely deformed, except under a needle close to it, which presses it down locally
    press = rng.uniform(0, 4) + (rng.uniform(0, 14) * (rd - 0.6) / 0.4 if rd > 0.6 else 0.0)
    w_press = rng.uniform(8, 25) * cs
    rpe1 = rpe1 + press * rs * np.exp(-0.5 * ((a - ta) / w_press) ** 2)
    ytilt = rng.uniform(-1.0, 1.0) * rs
    s_idx = np.arange(ns, dtype=float)
    dy = ytilt * (s_idx[:, None] - (ns - 1) / 2)
    ilm = ilm1[None, :] + dy
    rpe = rpe1[None, :] + dy
    # the needle: a cylinder 100 um across, its axis off the middle slice by up to 0.6 slices
    radius = 50e-6 / sp.axial_m
    yc = (ns - 1) / 2 + rng.uniform(-0.6, 0.6)
    top = np.full((ns, na), np.nan)
    ends = np.full(ns, np.nan)
    drops = np.zeros(ns)
    for s in range(ns):
        dyr = (s - yc) * sp.slice_m / sp.axial_m
        if abs(dyr) >= radius * 0.95:
            continue
        drop = (radius - np.sqrt(radius**2 - dyr**2)) * np.sqrt(2.0)  # off the axis: lower, ending earlier
        end = ta - 0.5 * drop * sp.axial_m / sp.lateral_m  # the same axial station (45 deg: back drop/2, in metres)
        z = tip + drop + slope * (a - ta)
        ok = (a <= end) & (z >= 0)
        top[s, ok] = z[ok]
        ends[s] = end
        drops[s] = drop
    ts = int(np.argmin(np.abs(s_idx - yc)))
    t_a = float(ends[ts])
    t_r = float(tip + drops[ts] + slope * (t_a - ta))
    ilm_at = float(np.interp(t_a, a, ilm[ts]))
    rpe_at = float(np.interp(t_a, a, rpe[ts]))
    if priority is None:
        priority = rng.random() < 0.7
    order = [3, 2, 1] if priority else [int(v) for v in rng.permutation(3) + 1]  # drawing order, later wins
    if truncate is None:
        truncate = kind == "deep" and rng.random() < 0.5
    seen = [s for s in range(ns) if np.isfinite(ends[s])]
    shadow_end = ends.copy()  # the shadow (and the layers' visibility) follow the physical needle
    cut = np.zeros(ns, bool)
    if truncate and len(seen) > 1:
        full = int(rng.choice(seen))
        for s in seen:
            cut[s] = s != full and rng.random() < 0.7
        if not cut.any():
            cut[int(rng.choice([s for s in seen if s != full]))] = True
        for s in np.flatnonzero(cut):
            stop = xc + rng.uniform(0.0, 10.0) * cs
            top[s, a > stop] = np.nan
    thin_end = rng.uniform(5, 20) * cs
    if kind == "split":
        x_lab0 = rng.uniform(0.0, 0.15) * na
    elif kind == "partial":
        x_lab0 = xc + rng.uniform(0.1, 0.5) * L
    else:
        x_lab0 = xc if rng.random() < 0.7 else rng.uniform(0.0, 0.15) * na
    if kind == "partial" and rng.random() < 0.5:  # labelled only up to a little past the tip
        x_lab1 = min(na - 1.0, ta + rng.uniform(0, 30) * cs)
    else:
        x_lab1 = na - 1 - rng.uniform(0.0, 0.2) * na
    labels = np.zeros(geom.shape, np.uint8)
    for s in range(ns):
        needle_here = np.isfinite(shadow_end[s]) & (a <= shadow_end[s]) & (tip + drops[s] + slope * (a - ta) >= 0)
        under = needle_here & (a < shadow_end[s] - thin_end)
        for cls in order:
            keep = [1] if priority and cls != 1 else []
            if cls == 1:
                ok = np.isfinite(top[s])
                if ok.any():
                    draw_polyline(labels, s, a[ok], top[s, ok], 1, keep=keep)
                continue
            surf = ilm[s] if cls == 2 else rpe[s]
            shadowed = under & (surf > tip + drops[s] + slope * (a - ta))
            p_vis = ilm_visible_under_shaft if cls == 2 else rpe_visible_under_shaft
            vis = (a >= x_lab0) & (a <= x_lab1)
            sh = np.flatnonzero(shadowed)
            seen_under = np.zeros(na, bool)
            c = int(sh[0]) if sh.size else 0
            while sh.size and c <= sh[-1]:  # runs of visibility under the shaft (~p_vis of its A-scans)
                ln = int(rng.integers(4, 16))
                if rng.random() < p_vis:
                    seen_under[c:c + ln] = True
                c += ln
            vis &= ~shadowed | seen_under
            for a0, a1 in _runs(vis):
                if a1 - a0 >= 2:
                    draw_polyline(labels, s, a[a0:a1], surf[a0:a1], cls, keep=keep)
    rel = (t_r - ilm_at) / (rpe_at - ilm_at)
    params = dict(kind=kind, rel_depth_set=float(rd), run_past_crossing=float(L), hook_rows=float(amp),
                  label_from=float(x_lab0), truncated=[int(v) for v in np.flatnonzero(cut)], order=order,
                  axis_slice=float(yc))
    return AnnotationCase(labels, ilm, rpe, top, ts, t_a, t_r, float(rel), float(xc), params)
