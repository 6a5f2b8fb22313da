"""Filling the ILM / RPE depth maps (n_slices x columns, full-res rows) where they are not observed.

The paper inpaints with OpenCV Navier-Stokes, a diffusion from the shadow's rim that flattens large
shadows. Here the layer is first fitted as one smooth surface over all five slices - a penalised cubic
B-spline along the A-scans (``n_knots`` intervals, second-difference penalty) times {1, slice offset}
across slices, robust (Huber IRLS) - so a shadow is bridged by the visible layer on both sides and by the
slices where the needle does not shadow it. The fit is then tied to the observed data: the residual (observed - fit) at both edges of each gap
and at the same A-scan in the nearest observed slices is interpolated by inverse squared distance (relaxing to
the fit far from any data), so the fill joins the observed layer without a step and follows local detail
(a dent) that the slices beside the shadow still see. Observed
values are kept as they are, except isolated one-column spikes, which are treated as missing.

All functions ``@njit(cache=True, nogil=True)``; work buffers come from the caller (no allocation).
"""
from __future__ import annotations

import numpy as np
from numba import njit

RIDGE_Y = 0.5  # ridge on the across-slice coefficients, relative to the data weight per coefficient


@njit(cache=True, nogil=True)
def despike(rows, ns, nc, spike):
    """Set to NaN values that differ by > spike from both column neighbours, which agree within spike/2."""
    n = 0
    for s in range(ns):
        for c in range(1, nc - 1):
            v = rows[s, c]
            a = rows[s, c - 1]
            b = rows[s, c + 1]
            if np.isfinite(v) and np.isfinite(a) and np.isfinite(b):
                if abs(v - a) > spike and abs(v - b) > spike and abs(a - b) < 0.5 * spike:
                    rows[s, c] = np.nan
                    n += 1
    return n


@njit(cache=True, nogil=True)
def restore_continuous(rows, snap, ns, nc, c0, c1, step, max_gap, line_c0, line_dr, line_hw, line_c_end):
    """Put back observed points that an outlier test dropped (finite in ``snap``, NaN in ``rows``) in label
    columns [c0, c1) where they continue the layer kept beside them: walking along each slice, both ways, a
    dropped point is restored when the last kept or restored point is at most ``max_gap`` columns away and at
    most ``step`` rows from it. Near the tip the needle deforms the layers (the ILM's hook and dent, the RPE
    pressed down) more sharply than the smooth fit can follow, and the observations there are the anatomy; a
    segmentation outlier (a bright band taken for the layer, speckle) is a separate run, entered by a jump.
    Points within ``line_hw`` rows of the needle line (row = line_c0 + line_dr * column) at columns up to
    ``line_c_end`` (the shaft) are not restored: there a layer label is the needle taken for the layer.
    Returns the number restored."""
    n = 0
    if c0 < 0:
        c0 = 0
    if c1 > nc:
        c1 = nc
    for s in range(ns):
        for d in (1, -1):
            c = 0 if d == 1 else nc - 1
            last_c = -1
            last_v = 0.0
            while 0 <= c < nc:
                v = snap[s, c]
                if np.isfinite(v):
                    if np.isfinite(rows[s, c]):
                        last_c = c
                        last_v = v
                    elif (c0 <= c < c1 and last_c >= 0 and abs(c - last_c) <= max_gap and abs(v - last_v) <= step
                          and not (c <= line_c_end and abs(v - (line_c0 + line_dr * c)) <= line_hw)):
                        rows[s, c] = v
                        n += 1
                        last_c = c
                        last_v = v
                    else:
                        last_c = -1  # a dropped point that does not continue the layer breaks the chain
                c += d
    return n


@njit(cache=True, nogil=True)
def _basis(x, h, n_int, b):
    """Uniform cubic B-spline values at x (knot spacing h, n_int intervals) -> b[0:4]; returns first index."""
    u = x / h
    i = int(np.floor(u))
    if i < 0:
        i = 0
    if i > n_int - 1:
        i = n_int - 1
    f = u - i
    f2 = f * f
    f3 = f2 * f
    g = 1.0 - f
    b[0] = g * g * g / 6.0
    b[1] = (3.0 * f3 - 6.0 * f2 + 4.0) / 6.0
    b[2] = (-3.0 * f3 + 3.0 * f2 + 3.0 * f + 1.0) / 6.0
    b[3] = f3 / 6.0
    return i


@njit(cache=True, nogil=True)
def _cholesky_solve(A, rhs, n):
    """Solve A x = rhs in place (A: SPD n x n, overwritten by its Cholesky factor; x returned in rhs). False if not SPD."""
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        A[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= A[i, k] * A[j, k]
            A[i, j] = v / d
    for i in range(n):
        v = rhs[i]
        for k in range(i):
            v -= A[i, k] * rhs[k]
        rhs[i] = v / A[i, i]
    for i in range(n - 1, -1, -1):
        v = rhs[i]
        for k in range(i + 1, n):
            v -= A[k, i] * rhs[k]
        rhs[i] = v / A[i, i]
    return True


@njit(cache=True, nogil=True)
def fit_surface(rows, ns, nc, n_knots, lam, huber, iters, A, rhs, coef, bb, fit):
    """Robust penalised tensor spline fit of rows[:ns, :nc] (NaN = missing) -> fit[:ns, :nc]. Returns n points used.

    Coefficients: n_b = n_knots + 3 spline weights for the mean surface and n_b for its linear change
    across slices. ``lam`` scales the second-difference penalty relative to the data weight per
    coefficient; ``huber`` (rows) is the IRLS threshold. A, rhs, coef: (>= 2 n_b)^2, (>= 2 n_b), (>= 2 n_b).
    Returns 0 if fewer than 4 points or the system is singular (fit untouched).
    """
    nb = n_knots + 3
    m = 2 * nb
    ridge_y = RIDGE_Y
    h = (nc - 1.0) / n_knots if nc > 1 else 1.0
    sc = 0.5 * (ns - 1.0)
    ss = sc if sc > 0.0 else 1.0
    npts = 0
    mean = 0.0
    for s in range(ns):
        for c in range(nc):
            if np.isfinite(rows[s, c]):
                npts += 1
                mean += rows[s, c]
    if npts < 4:
        return 0
    mean /= npts
    # columns used by the fit: at most ~max_cols (the spline has n_knots+3 weights per set)
    cstep = nc // (8 * (n_knots + 3))
    if cstep < 1:
        cstep = 1
    for it in range(iters):
        for i in range(m):
            rhs[i] = 0.0
            for j in range(m):
                A[i, j] = 0.0
        wsum = 0.0
        for c in range(0, nc, cstep):
            # the slices share the column's basis: accumulate their weighted moments first
            w0 = 0.0
            w1 = 0.0
            w2 = 0.0
            z0 = 0.0
            z1 = 0.0
            for s in range(ns):
                z = rows[s, c]
                if not np.isfinite(z):
                    continue
                g1 = (s - sc) / ss
                w = 1.0
                if it > 0:
                    r = abs(z - fit[s, c])
                    if r > huber:
                        w = huber / r
                zc = z - mean
                w0 += w
                w1 += w * g1
                w2 += w * g1 * g1
                z0 += w * zc
                z1 += w * g1 * zc
            if w0 == 0.0:
                continue
            wsum += w0
            i0 = _basis(float(c), h, n_knots, bb)
            for p in range(4):
                ip = i0 + p
                bp = bb[p]
                rhs[ip] += bp * z0
                rhs[nb + ip] += bp * z1
                for q in range(4):
                    iq = i0 + q
                    bq = bp * bb[q]
                    A[ip, iq] += w0 * bq
                    A[ip, nb + iq] += w1 * bq
                    A[nb + ip, iq] += w1 * bq
                    A[nb + ip, nb + iq] += w2 * bq
        # second-difference penalty on both coefficient sets, scaled to the data weight per coefficient
        pen = lam * wsum / nb
        for blk in range(2):
            o = blk * nb
            for k in range(nb - 2):
                # D row: [1, -2, 1] at k, k+1, k+2 ; add pen * D^T D
                i0 = o + k
                A[i0, i0] += pen
                A[i0, i0 + 1] += -2.0 * pen
                A[i0, i0 + 2] += pen
                A[i0 + 1, i0] += -2.0 * pen
                A[i0 + 1, i0 + 1] += 4.0 * pen
                A[i0 + 1, i0 + 2] += -2.0 * pen
                A[i0 + 2, i0] += pen
                A[i0 + 2, i0 + 1] += -2.0 * pen
                A[i0 + 2, i0 + 2] += pen
        # ridge on the across-slice change (the five slices span ~0.1 mm: the layer barely changes across
        # them, so where only some slices see it the others take its shape); tiny on the mean for stability
        for k in range(nb):
            A[nb + k, nb + k] += ridge_y * wsum / nb
            A[k, k] += 1e-9 * wsum / nb
        for i in range(m):
            coef[i] = rhs[i]
        if not _cholesky_solve(A, coef, m):
            return 0
        # evaluate (intermediate iterations only where the next one needs residuals)
        step = cstep if it < iters - 1 else 1
        for c in range(0, nc, step):
            i0 = _basis(float(c), h, n_knots, bb)
            f0 = mean
            f1 = 0.0
            for p in range(4):
                f0 += bb[p] * coef[i0 + p]
                f1 += bb[p] * coef[nb + i0 + p]
            for s in range(ns):
                fit[s, c] = f0 + f1 * (s - sc) / ss
    return npts


@njit(cache=True, nogil=True)
def _edge_residual(rows, fit, s, c_edge, step, nc, m_avg):
    """Mean residual of up to m_avg consecutive observed points from c_edge going in direction step."""
    acc = 0.0
    k = 0
    c = c_edge
    while 0 <= c < nc and k < m_avg and np.isfinite(rows[s, c]):
        acc += rows[s, c] - fit[s, c]
        k += 1
        c += step
    return acc / k if k > 0 else 0.0


@njit(cache=True, nogil=True)
def fill_gaps(rows, fit, ns, nc, dx_m, dy_m, decay_m, m_avg, out):
    """out = observed rows where present; in gaps fit + the observed-minus-fit residual interpolated from the
    nearest observations: the gap's two edges in the same slice (mean residual of up to m_avg points) and the
    same A-scan in the nearest observed slice above and below, weighted by inverse squared distance (m; label
    columns are dx_m apart, slices dy_m), plus a zero residual at distance decay_m (far from any data the fill
    relaxes to the smooth fit). Returns the number of filled points."""
    nf = 0
    w0 = 1.0 / (decay_m * decay_m)
    for s in range(ns):
        c = 0
        while c < nc:
            if np.isfinite(rows[s, c]):
                out[s, c] = rows[s, c]
                c += 1
                continue
            a = c
            while c < nc and not np.isfinite(rows[s, c]):
                c += 1
            b = c - 1  # gap is [a, b]
            has_l = a - 1 >= 0
            has_r = b + 1 < nc
            rl = _edge_residual(rows, fit, s, a - 1, -1, nc, m_avg) if has_l else 0.0
            rr = _edge_residual(rows, fit, s, b + 1, 1, nc, m_avg) if has_r else 0.0
            for k in range(a, b + 1):
                num = 0.0
                den = w0
                if has_l:
                    d = (k - (a - 1)) * dx_m
                    w = 1.0 / (d * d)
                    num += w * rl
                    den += w
                if has_r:
                    d = ((b + 1) - k) * dx_m
                    w = 1.0 / (d * d)
                    num += w * rr
                    den += w
                for step in (-1, 1):  # nearest observed slice on each side, same A-scan
                    s2 = s + step
                    while 0 <= s2 < ns and not np.isfinite(rows[s2, k]):
                        s2 += step
                    if 0 <= s2 < ns:
                        d = abs(s2 - s) * dy_m
                        w = 1.0 / (d * d)
                        num += w * (rows[s2, k] - fit[s2, k])
                        den += w
                out[s, k] = fit[s, k] + num / den
                nf += 1
    return nf


@njit(cache=True, nogil=True)
def nearest_observed_m(rows, ns, nc, s0, a0, col_scale, lateral_m, slice_m):
    """Distance (m) from (slice s0, full-res A-scan a0) to the nearest observed point of rows (inf if none)."""
    best = np.inf
    for s in range(ns):
        dy = (s - s0) * slice_m
        dy2 = dy * dy
        if dy2 >= best * best:
            continue
        for c in range(nc):
            if np.isfinite(rows[s, c]):
                dx = ((c + 0.5) * col_scale - 0.5 - a0) * lateral_m
                d2 = dx * dx + dy2
                if d2 < best * best:
                    best = np.sqrt(d2)
    return best


@njit(cache=True, nogil=True)
def quickselect_median(buf, n):
    """Median of buf[:n] (reorders buf in place; NaN if n == 0)."""
    if n <= 0:
        return np.nan
    k = n // 2
    lo = 0
    hi = n - 1
    while lo < hi:
        piv = buf[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while buf[i] < piv:
                i += 1
            while buf[j] > piv:
                j -= 1
            if i <= j:
                t = buf[i]
                buf[i] = buf[j]
                buf[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    med = buf[k]
    if n % 2 == 0:
        # lower middle: max of buf[:k]
        m2 = -np.inf
        for i in range(k):
            if buf[i] > m2:
                m2 = buf[i]
        med = 0.5 * (med + m2)
    return med
