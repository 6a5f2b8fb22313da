"""Surface extraction: first occurrence of each class along every A-scan, and its sub-pixel refinement.

Labels are ``uint8`` (n_slices, rows, cols) at the network's resolution; a surface is the first row of its
class along an A-scan (labels are bands whose top row is the surface). Rows returned by ``coarse_rows`` and
``refine_rows`` are in FULL-resolution row units: label row ``r`` covers full rows ``[r*rs, (r+1)*rs)``, its
centre ``r*rs + (rs-1)/2`` is the coarse value, and the refinement looks for the strongest dark-to-bright
edge (positive depth gradient) within a few rows of it on the full-resolution A-scans of that label column.

All kernels: ``@njit(cache=True, nogil=True)``, no allocation (outputs are preallocated by the caller).
"""
from __future__ import annotations

import numpy as np
from numba import njit

N_CLASSES = 3  # needle, ILM, RPE (label values 1, 2, 3)


@njit(cache=True, nogil=True)
def _word_bytes(x, s, r, c0, first):
    """The 8 bytes of the 64-bit word x (little-endian: byte k is column c0 + k of row r, slice s), branch-free:
    first[v, s, c] = min(first[v, s, c], r); background and values > 3 go to the scratch slot 0."""
    for k in range(8):
        v = (x >> np.uint64(8 * k)) & np.uint64(0xFF)
        if v > np.uint64(3):
            v = np.uint64(0)
        f = first[v, s, c0 + k]
        first[v, s, c0 + k] = r if r < f else f


@njit(cache=True, nogil=True)
def _scan_word(flat, i0, plane, nc, first):
    """Record the label bytes flat[i0:i0+8] of a word that may straddle image rows (first = min(first, r))."""
    for k in range(8):
        i = i0 + k
        s = i // plane
        rem = i - s * plane
        r = rem // nc
        c = rem - r * nc
        v = flat[i]
        if v != 0 and v < 4:
            if first[v, s, c] > r:
                first[v, s, c] = r


@njit(cache=True, nogil=True)
def first_occurrence(labels, first, blk):
    """First row of each class along every A-scan: first[k, s, c] for k = 1 (needle), 2 (ILM), 3 (RPE), or -1.

    ``first``: int32 output (4, S, >=C) (slot 0 unused); ``blk``: int64 work array of >= 512
    entries. Pass 1 streams the C-contiguous volume as 64-bit words in 64-byte blocks and records the
    blocks that hold any label (one vectorised OR per block); pass 2 looks only at the non-zero words of
    those blocks. Cost: one read of the volume plus work proportional to the labelled pixels. Values > 3
    are ignored. Returns the number of labelled 64-byte blocks.
    """
    ns, nr, nc = labels.shape
    big = nr + 1
    for k in range(1, 4):
        for s in range(ns):
            for c in range(nc):
                first[k, s, c] = big
    total = ns * nr * nc
    plane = nr * nc
    flat = labels.reshape(total)
    nw = total // 8
    words = flat[: nw * 8].view(np.uint64)
    nblk = nw // 8
    nb = 0
    aligned = nc % 8 == 0  # rows are whole words: the word one row up is words[w - wpr]
    wpr = nc // 8
    chunk = 512  # blocks per chunk (32 KiB): pass 2 runs while the chunk is still in L1/L2
    for b0 in range(0, nblk, chunk):
        b1 = min(b0 + chunk, nblk)
        m = 0
        for b in range(b0, b1):
            w0 = b * 8
            acc = (words[w0] | words[w0 + 1] | words[w0 + 2] | words[w0 + 3]
                   | words[w0 + 4] | words[w0 + 5] | words[w0 + 6] | words[w0 + 7])
            if acc != np.uint64(0):
                blk[m] = b
                m += 1
        nb += m
        for j in range(m):
            w0 = blk[j] * 8
            for w in range(w0, w0 + 8):
                x = words[w]
                if x != np.uint64(0):
                    # the same bytes one image row up (same slice) were recorded already: thick bands cost once
                    if aligned and w >= wpr and words[w - wpr] == x and (w * 8) % plane >= nc:
                        continue
                    i0 = w * 8
                    s = i0 // plane
                    rem = i0 - s * plane
                    r = rem // nc
                    c0 = rem - r * nc
                    if c0 + 8 <= nc:  # the word lies within one image row
                        _word_bytes(x, s, r, c0, first)
                    else:
                        _scan_word(flat, i0, plane, nc, first)
    for i in range(nblk * 64, total):  # tail bytes (sizes not a multiple of 64)
        s = i // plane
        rem = i - s * plane
        r = rem // nc
        c = rem - r * nc
        v = flat[i]
        if v != 0 and v < 4:
            if first[v, s, c] > r:
                first[v, s, c] = r
    return _finish_first(first, ns, nc, big, nb)


@njit(cache=True, nogil=True)
def _finish_first(first, ns, nc, big, nb):
    for k in range(1, 4):
        for s in range(ns):
            for c in range(nc):
                if first[k, s, c] == big:
                    first[k, s, c] = -1
    return nb


@njit(cache=True, nogil=True)
def coarse_rows(first_k, row_scale, out):
    """Label rows -> full-resolution rows (pixel centre), NaN where absent. first_k int32 (S, C) -> out (S, >=C)."""
    ns, nc = first_k.shape[0], first_k.shape[1]
    off = 0.5 * (row_scale - 1.0)
    for s in range(ns):
        for c in range(nc):
            r = first_k[s, c]
            out[s, c] = r * row_scale + off if r >= 0 else np.nan


@njit(cache=True, nogil=True)
def edge_refine_ascan(intens, s, a0, a1, centre, half_window, smooth, min_contrast, work):
    """Sub-pixel row of the strongest positive depth edge near ``centre`` on full-res A-scans [a0, a1) of slice s.

    Edge score at row r: mean(I[r : r+smooth]) - mean(I[r-smooth : r]) averaged over the A-scans; the
    first bright row of the band is the surface (same convention as the labels). Returns NaN if the best
    score is below ``min_contrast`` (intensity units) or the window leaves the volume. ``work``: float64
    scratch of >= n_rows entries (each row's sum over the A-scans is formed once).
    """
    nr = intens.shape[1]
    lo = int(np.floor(centre - half_window))
    hi = int(np.ceil(centre + half_window))
    if lo < smooth:
        lo = smooth
    if hi > nr - smooth:
        hi = nr - smooth
    if hi - lo < 1 or a1 <= a0:
        return np.nan
    for q in range(lo - smooth, hi + smooth):
        acc = 0.0
        for a in range(a0, a1):
            acc += intens[s, q, a]
        work[q] = acc
    sp = 0.0
    sm = 0.0
    for k in range(smooth):
        sp += work[lo + k]
        sm += work[lo - 1 - k]
    best = -1e30
    best_r = -1
    prev = 0.0
    nxt_needed = False
    # scores at best_r-1 and best_r+1 for the parabola
    s_left = 0.0
    s_best = 0.0
    s_right = 0.0
    inv = 1.0 / (smooth * (a1 - a0))
    for r in range(lo, hi + 1):
        if r > lo:  # slide both windows down one row
            sp += work[r + smooth - 1] - work[r - 1]
            sm += work[r - 1] - work[r - 1 - smooth]
        score = (sp - sm) * inv
        if nxt_needed:
            s_right = score
            nxt_needed = False
        if score > best:
            best = score
            best_r = r
            s_left = prev if r > lo else score
            s_best = score
            s_right = score
            nxt_needed = True
        prev = score
    if best < min_contrast or best_r < 0:
        return np.nan
    den = s_left - 2.0 * s_best + s_right
    delta = 0.0
    if den < 0.0:
        delta = 0.5 * (s_left - s_right) / den
        if delta > 0.5:
            delta = 0.5
        elif delta < -0.5:
            delta = -0.5
    return best_r + delta


@njit(cache=True, nogil=True)
def refine_rows(intens, coarse, row_scale, col_scale, half_window, smooth, min_contrast, max_ascans, offset, out, work):
    """Refine every finite coarse row (S, C) on full-res intensities; keep the coarse value where no edge is found.

    Label column c covers full-res A-scans [c*cs, (c+1)*cs); at most ``max_ascans`` central ones are averaged.
    The search spans the label pixel's own rows plus ``half_window`` rows either side: the labels say which
    pixel holds the surface, the intensities where in it. A refined row is the edge's row minus ``offset``
    (rows; the edge detector's calibrated lag behind the surface). ``work``: float64 scratch of >= n_rows entries.
    Returns the number of refined points.
    """
    return refine_rows_range(intens, coarse, row_scale, col_scale, half_window, smooth, min_contrast, max_ascans,
                             offset, 0, coarse.shape[1], out, work)


@njit(cache=True, nogil=True)
def refine_rows_range(intens, coarse, row_scale, col_scale, half_window, smooth, min_contrast, max_ascans, offset,
                      c0, c1, out, work):
    """``refine_rows`` over label columns [c0, c1) only (other columns of ``out`` untouched); ``out`` may be
    ``coarse`` itself (each value is read before it is written)."""
    ns, nc = coarse.shape[0], coarse.shape[1]
    na = intens.shape[2]
    if c0 < 0:
        c0 = 0
    if c1 > nc:
        c1 = nc
    n = 0
    for s in range(ns):
        for c in range(c0, c1):
            v = coarse[s, c]
            if not np.isfinite(v):
                out[s, c] = np.nan
                continue
            a_mid = (c + 0.5) * col_scale
            w = col_scale if col_scale < max_ascans else float(max_ascans)
            a0 = int(np.floor(a_mid - 0.5 * w + 0.5))
            a1 = a0 + max(1, int(w + 0.5))
            if a0 < 0:
                a0 = 0
            if a1 > na:
                a1 = na
            hw = half_window + 0.5 * (row_scale - 1.0)  # the label pixel's rows plus the slack
            r = edge_refine_ascan(intens, s, a0, a1, v, hw, smooth, min_contrast, work)
            if np.isfinite(r):
                out[s, c] = r - offset
                n += 1
            else:
                out[s, c] = v
    return n


@njit(cache=True, nogil=True)
def edge_visible(intens, s, c, row, row_scale, col_scale, half_window, smooth, min_contrast, max_ascans, work):
    """True if the full-res A-scans of label column c (slice s) show a dark-to-bright edge of at least
    ``min_contrast`` within the label pixel at full-res ``row`` (+/- ``half_window`` rows): the surface the label
    names is seen there (in the needle's shadow it is not). Same window as ``refine_rows``."""
    na = intens.shape[2]
    a_mid = (c + 0.5) * col_scale
    w = col_scale if col_scale < max_ascans else float(max_ascans)
    a0 = int(np.floor(a_mid - 0.5 * w + 0.5))
    a1 = a0 + max(1, int(w + 0.5))
    if a0 < 0:
        a0 = 0
    if a1 > na:
        a1 = na
    hw = half_window + 0.5 * (row_scale - 1.0)
    return np.isfinite(edge_refine_ascan(intens, s, a0, a1, row, hw, smooth, min_contrast, work))
