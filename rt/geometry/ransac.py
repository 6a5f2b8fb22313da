"""RANSAC fit of a straight 3D line to the needle's top-surface points (metres, scan coordinates).

Deterministic for a given seed (own xorshift64* generator, no global state), a fixed number of trials (the
cost is bounded: trials x min(n, max_score_points) distance evaluations, plus two least-squares refits on
the inliers). The line is returned as centroid (3) + unit direction (3) with the direction oriented deeper
(+z; +x when the line is horizontal). ``@njit(cache=True, nogil=True)``, no allocation.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def xorshift_next(state):
    """Advance a 1-element uint64 state array; return a float in [0, 1)."""
    x = state[0]
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    state[0] = x
    y = x * np.uint64(2685821657736338717)
    return (y >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True)
def seed_state(state, seed):
    """Seed the generator (never zero)."""
    x = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(0x632BE59BD9B4E019)
    if x == np.uint64(0):
        x = np.uint64(0x632BE59BD9B4E019)
    state[0] = x


@njit(cache=True, nogil=True)
def point_line_dist2(px, py, pz, cx, cy, cz, dx, dy, dz):
    """Squared distance of a point to the line c + t d (d unit)."""
    ux = px - cx
    uy = py - cy
    uz = pz - cz
    t = ux * dx + uy * dy + uz * dz
    ex = ux - t * dx
    ey = uy - t * dy
    ez = uz - t * dz
    return ex * ex + ey * ey + ez * ez


@njit(cache=True, nogil=True)
def fit_line_lsq(pts, n, mask, line):
    """Total least squares line through the points with mask != 0: centroid + principal axis -> line[0:6].

    Principal axis by power iteration on the 3x3 scatter matrix (deflation-free: the largest eigenvalue
    dominates for an elongated point set). Returns the number of points used (< 2: line untouched).
    """
    m = 0
    cx = 0.0
    cy = 0.0
    cz = 0.0
    for i in range(n):
        if mask[i]:
            cx += pts[i, 0]
            cy += pts[i, 1]
            cz += pts[i, 2]
            m += 1
    if m < 2:
        return m
    cx /= m
    cy /= m
    cz /= m
    sxx = sxy = sxz = syy = syz = szz = 0.0
    for i in range(n):
        if mask[i]:
            x = pts[i, 0] - cx
            y = pts[i, 1] - cy
            z = pts[i, 2] - cz
            sxx += x * x
            sxy += x * y
            sxz += x * z
            syy += y * y
            syz += y * z
            szz += z * z
    # start from the previous direction if it is usable (faster convergence), else the largest diagonal axis
    vx = line[3]
    vy = line[4]
    vz = line[5]
    if not (np.isfinite(vx) and np.isfinite(vy) and np.isfinite(vz)) or vx * vx + vy * vy + vz * vz < 0.5:
        vx, vy, vz = 0.0, 0.0, 0.0
        if sxx >= syy and sxx >= szz:
            vx = 1.0
        elif syy >= szz:
            vy = 1.0
        else:
            vz = 1.0
        vx += 0.1
        vz += 0.1
    for _ in range(40):
        wx = sxx * vx + sxy * vy + sxz * vz
        wy = sxy * vx + syy * vy + syz * vz
        wz = sxz * vx + syz * vy + szz * vz
        nn = np.sqrt(wx * wx + wy * wy + wz * wz)
        if nn <= 0.0:
            break
        wx /= nn
        wy /= nn
        wz /= nn
        diff = abs(wx - vx) + abs(wy - vy) + abs(wz - vz)
        vx, vy, vz = wx, wy, wz
        if diff < 1e-13:
            break
    nn = np.sqrt(vx * vx + vy * vy + vz * vz)
    if not nn > 0.0:
        return 0
    vx /= nn
    vy /= nn
    vz /= nn
    if vz < -1e-9 or (abs(vz) <= 1e-9 and vx < 0.0):
        vx, vy, vz = -vx, -vy, -vz
    line[0] = cx
    line[1] = cy
    line[2] = cz
    line[3] = vx
    line[4] = vy
    line[5] = vz
    return m


@njit(cache=True, nogil=True)
def mark_inliers(pts, n, line, thr, mask):
    """mask[i] = 1 where the point lies within ``thr`` (m) of the line. Returns the inlier count."""
    t2 = thr * thr
    k = 0
    for i in range(n):
        d2 = point_line_dist2(pts[i, 0], pts[i, 1], pts[i, 2], line[0], line[1], line[2], line[3], line[4], line[5])
        if d2 <= t2:
            mask[i] = 1
            k += 1
        else:
            mask[i] = 0
    return k


@njit(cache=True, nogil=True)
def ransac_line(pts, n, trials, thr, min_sep, seed, max_score_points, state, mask, line):
    """Fit a line to pts[:n] (metres). Returns the inlier count (0: no line); ``mask``/``line`` filled.

    Each trial draws two distinct points at least ``min_sep`` apart, scores the candidate line by its
    inlier count (on every ``stride``-th point when n > max_score_points; ties: smaller residual sum), then
    the best candidate is refined twice by least squares on its inliers.
    """
    for j in range(6):
        line[j] = np.nan
    if n < 2:
        for i in range(n):
            mask[i] = 0
        return 0
    seed_state(state, seed)
    stride = 1
    if max_score_points > 0 and n > max_score_points:
        stride = (n + max_score_points - 1) // max_score_points
    t2 = thr * thr
    best = -1
    best_cost = 1e300
    bi = -1
    bj = -1
    sep2 = min_sep * min_sep
    for _ in range(trials):
        i = int(xorshift_next(state) * n)
        j = int(xorshift_next(state) * n)
        if i >= n:
            i = n - 1
        if j >= n:
            j = n - 1
        if i == j:
            continue
        dx = pts[j, 0] - pts[i, 0]
        dy = pts[j, 1] - pts[i, 1]
        dz = pts[j, 2] - pts[i, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < sep2 or d2 <= 0.0:
            continue
        inv = 1.0 / np.sqrt(d2)
        dx *= inv
        dy *= inv
        dz *= inv
        cnt = 0
        cost = 0.0
        for k in range(0, n, stride):
            e2 = point_line_dist2(pts[k, 0], pts[k, 1], pts[k, 2], pts[i, 0], pts[i, 1], pts[i, 2], dx, dy, dz)
            if e2 <= t2:
                cnt += 1
                cost += e2
            else:
                cost += t2
        if cnt > best or (cnt == best and cost < best_cost):
            best = cnt
            best_cost = cost
            bi = i
            bj = j
    if bi < 0:
        for i in range(n):
            mask[i] = 0
        return 0
    dx = pts[bj, 0] - pts[bi, 0]
    dy = pts[bj, 1] - pts[bi, 1]
    dz = pts[bj, 2] - pts[bi, 2]
    inv = 1.0 / np.sqrt(dx * dx + dy * dy + dz * dz)
    line[0] = pts[bi, 0]
    line[1] = pts[bi, 1]
    line[2] = pts[bi, 2]
    line[3] = dx * inv
    line[4] = dy * inv
    line[5] = dz * inv
    k = mark_inliers(pts, n, line, thr, mask)
    for _ in range(2):
        if fit_line_lsq(pts, n, mask, line) < 2:
            break
        k = mark_inliers(pts, n, line, thr, mask)
    if k < 2:
        return 0
    return k


@njit(cache=True, nogil=True)
def refit_direction_by_slice(pts, pt_s, n, mask, n_slices, line, acc):
    """Re-estimate the line's direction (x-z plane) from the inliers' scatter about their OWN slice's centroid.

    Each slice sees its own generator of the needle's cylinder: parallel to the axis, at its own height. Pooled
    about one centroid (``fit_line_lsq``), slices at different heights with different extents - one labelled to
    the tip, the others stopping at the ILM crossing - tilt the line, and the tip extrapolated along it lands
    rows off. The within-slice scatter has no such term. Slices with fewer than 2 inliers do not count. The
    line's point is kept, the direction keeps its sense. ``acc``: float64 scratch (n_slices, >= 3). Returns the
    number of slices used (0: direction unchanged)."""
    for s in range(n_slices):
        acc[s, 0] = 0.0
        acc[s, 1] = 0.0
        acc[s, 2] = 0.0
    for k in range(n):
        if mask[k]:
            s = pt_s[k]
            acc[s, 0] += 1.0
            acc[s, 1] += pts[k, 0]
            acc[s, 2] += pts[k, 2]
    used = 0
    for s in range(n_slices):
        if acc[s, 0] >= 2.0:
            used += 1
            acc[s, 1] /= acc[s, 0]
            acc[s, 2] /= acc[s, 0]
    if used == 0:
        return 0
    sxx = 0.0
    sxz = 0.0
    szz = 0.0
    for k in range(n):
        if mask[k]:
            s = pt_s[k]
            if acc[s, 0] >= 2.0:
                u = pts[k, 0] - acc[s, 1]
                w = pts[k, 2] - acc[s, 2]
                sxx += u * u
                sxz += u * w
                szz += w * w
    if sxx + szz <= 0.0:
        return 0
    th = 0.5 * np.arctan2(2.0 * sxz, sxx - szz)  # principal axis of the pooled within-slice scatter
    ux = np.cos(th)
    uz = np.sin(th)
    if ux * line[3] + uz * line[5] < 0.0:
        ux = -ux
        uz = -uz
    line[3] = ux
    line[4] = 0.0
    line[5] = uz
    return used

