"""The compiled kernel of :mod:`dmarl.recon.mvs` (numba; imported only through it, on first
use): the depth search's scores for one reference picture, every neighbour and depth offset
in one pass, without the whole-lattice temporaries of the numpy version.

Imports: math, numpy, numba.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _box_sum(src: Any, half: int, tmp: Any, out: Any) -> None:
    """Sum over the (2 half + 1)^2 window around each cell, edges repeated ("nearest"):
    running sums along the rows, then down the columns (scipy.ndimage's uniform filter, which
    the numpy path uses, also runs sums, columns first: the two agree to rounding)."""
    rows, cols = src.shape
    for y in range(rows):
        acc = 0.0
        for dx in range(-half, half + 1):
            acc += src[y, min(max(dx, 0), cols - 1)]
        tmp[y, 0] = acc
        for x in range(1, cols):
            acc += src[y, min(x + half, cols - 1)] - src[y, max(x - half - 1, 0)]
            tmp[y, x] = acc
    for x in range(cols):
        out[0, x] = 0.0
    for dy in range(-half, half + 1):
        yy = min(max(dy, 0), rows - 1)
        for x in range(cols):
            out[0, x] += tmp[yy, x]
    for y in range(1, rows):
        add = min(y + half, rows - 1)
        sub = max(y - half - 1, 0)
        for x in range(cols):
            out[y, x] = out[y - 1, x] + tmp[add, x] - tmp[sub, x]


@numba.njit(cache=True, nogil=True)
def score_depths(
    grays: Any,
    nbrs: Any,
    a: Any,
    b: Any,
    d0: Any,
    have: Any,
    ref_img: Any,
    mr: Any,
    vr: Any,
    offsets: Any,
    win: int,
    scores: Any,
    seen_by: Any,
) -> None:
    """Add each neighbour's NCC to ``scores`` (offsets, rows, cols; NaN where none yet) and
    count it in ``seen_by``, as ``dmarl.recon.mvs.densify_one``'s numpy loop does.

    ``grays`` (pictures, h, w) float32; ``nbrs`` the neighbours' indices into it; ``a`` (N, 3)
    and ``b`` (N, rows, cols, 3): the projection of lattice point X(d) into neighbour n is
    (a + d b) / (a_2 + d b_2); ``d0`` the prior depth, ``have`` where there is one (and
    texture); ``ref_img``, ``mr``, ``vr`` the reference's lattice values, window means and
    variances.
    """
    rows, cols = d0.shape
    h, w = grays.shape[1], grays.shape[2]
    half = win // 2
    area = float(win * win)
    samp = np.empty((rows, cols))
    sq = np.empty((rows, cols))
    cross = np.empty((rows, cols))
    valid = np.empty((rows, cols))
    ok = np.empty((rows, cols), np.bool_)
    tmp = np.empty((rows, cols))
    s_samp = np.empty((rows, cols))
    s_sq = np.empty((rows, cols))
    s_cross = np.empty((rows, cols))
    s_valid = np.empty((rows, cols))
    for ni in range(nbrs.shape[0]):
        g = grays[nbrs[ni]]
        for oi in range(offsets.shape[0]):
            off = offsets[oi]
            for y in range(rows):
                for x in range(cols):
                    v = 0.0
                    sample = 0.0
                    inside = False
                    if have[y, x]:
                        d = d0[y, x] + off
                        den = a[ni, 2] + d * b[ni, y, x, 2]
                        if den > 1e-6:
                            inside = True
                            xn = (a[ni, 0] + d * b[ni, y, x, 0]) / den - 0.5
                            yn = (a[ni, 1] + d * b[ni, y, x, 1]) / den - 0.5
                            x0 = math.floor(xn)
                            y0 = math.floor(yn)
                            if x0 >= 0 and y0 >= 0 and x0 < w - 1 and y0 < h - 1:
                                xi, yi = int(x0), int(y0)
                                fx, fy = xn - x0, yn - y0
                                sample = (
                                    g[yi, xi] * (1 - fx) * (1 - fy)
                                    + g[yi, xi + 1] * fx * (1 - fy)
                                    + g[yi + 1, xi] * (1 - fx) * fy
                                    + g[yi + 1, xi + 1] * fx * fy
                                )
                                v = 1.0
                    ok[y, x] = inside
                    samp[y, x] = sample
                    sq[y, x] = sample * sample
                    cross[y, x] = sample * ref_img[y, x]
                    valid[y, x] = v
            _box_sum(samp, half, tmp, s_samp)
            _box_sum(sq, half, tmp, s_sq)
            _box_sum(cross, half, tmp, s_cross)
            _box_sum(valid, half, tmp, s_valid)
            for y in range(rows):
                for x in range(cols):
                    if not ok[y, x] or s_valid[y, x] / area <= 0.999:
                        continue
                    mn = s_samp[y, x] / area
                    vn = s_sq[y, x] / area - mn * mn
                    if not vn > 1.0:
                        continue
                    cov = s_cross[y, x] / area - mn * mr[y, x]
                    ncc = cov / math.sqrt(max(vr[y, x] * vn, 1e-12))
                    cur = scores[oi, y, x]
                    scores[oi, y, x] = (0.0 if math.isnan(cur) else cur) + ncc
                    seen_by[oi, y, x] += 1


@numba.njit(cache=True, nogil=True)
def rasterise(
    p: Any,
    vals: Any,
    inv: Any,
    ok: Any,
    j0: Any,
    j1: Any,
    i0: Any,
    i1: Any,
    c0: float,
    cstep: float,
    r0: float,
    rstep: float,
    out: Any,
) -> None:
    """``dmarl.recon.mvs.prior_inverse_depth``'s rasterisation: each triangle's lattice
    points inside it get the barycentric interpolation of its vertices' values (a later
    triangle overwrites an earlier one on a shared edge, as the numpy version does)."""
    rows, cols = out.shape
    for t in range(p.shape[0]):
        if not ok[t]:
            continue
        for ii in range(max(i0[t], 0), min(i1[t], rows - 1) + 1):
            qy = r0 + ii * rstep - p[t, 0, 1]
            for jj in range(max(j0[t], 0), min(j1[t], cols - 1) + 1):
                qx = c0 + jj * cstep - p[t, 0, 0]
                b1 = inv[t, 0, 0] * qx + inv[t, 0, 1] * qy
                b2 = inv[t, 1, 0] * qx + inv[t, 1, 1] * qy
                b0 = 1.0 - b1 - b2
                if b0 >= -1e-9 and b1 >= -1e-9 and b2 >= -1e-9:
                    out[ii, jj] = b0 * vals[t, 0] + b1 * vals[t, 1] + b2 * vals[t, 2]
