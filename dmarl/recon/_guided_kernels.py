"""The compiled kernel of :func:`dmarl.recon.guided.guided_matches` (numba; imported only
through it, on first use).

A module-level function, so that numba's on-disk cache (``cache=True``) finds it again in
the next process instead of compiling it anew.

Imports: math, numpy, numba.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def match(
    xa: Any,
    da: Any,
    xb: Any,
    db: Any,
    f: Any,
    band: float,
    ra: Any,
    rb: Any,
    w: Any,
    cell: float,
    max_ratio: float,
    max_distance: float,
    out: Any,
) -> int:
    """Mutual nearest neighbours among the pairs the poses allow; rows of ``out`` filled.

    ``xa`` (Na, 2), ``xb`` (Nb, 2): keypoints (float64); ``da``, ``db``: uint8 descriptors
    (N, 128); ``f``: x_b^T F x_a = 0; ``ra``, ``rb``: each keypoint's ray direction in the
    world (z = 1 in its camera); ``w``: camera a's centre minus camera b's. A pair (i, j) is
    allowed when both points lie within ``band`` of each other's epipolar line and the rays'
    closest approach is in front of both cameras. Then COLMAP's rules, one way and the other:
    the best allowed partner by descriptor dot product (a tie fails the ratio test), kept when its
    angle acos(dot / 512^2) is at most ``max_distance`` and below ``max_ratio`` times the
    second best's (a lone partner is compared against a dot of 0); kept both ways.
    """
    na, nb = xa.shape[0], xb.shape[0]
    dim = da.shape[1]
    if na == 0 or nb == 0:
        return 0
    # b's keypoints in a grid of square cells (CSR): a line visits only the cells its band crosses
    ox, oy = xb[0, 0], xb[0, 1]
    mx, my = ox, oy
    for j in range(nb):
        ox, oy = min(ox, xb[j, 0]), min(oy, xb[j, 1])
        mx, my = max(mx, xb[j, 0]), max(my, xb[j, 1])
    ncols = int((mx - ox) // cell) + 1
    nrows = int((my - oy) // cell) + 1
    starts = np.zeros(ncols * nrows + 1, np.int64)
    cell_of = np.empty(nb, np.int64)
    for j in range(nb):
        c = int((xb[j, 1] - oy) // cell) * ncols + int((xb[j, 0] - ox) // cell)
        cell_of[j] = c
        starts[c + 1] += 1
    for c in range(ncols * nrows):
        starts[c + 1] += starts[c]
    fill = starts[:-1].copy()
    order = np.empty(nb, np.int64)
    for j in range(nb):
        order[fill[cell_of[j]]] = j
        fill[cell_of[j]] += 1
    # b's points copied in cell order: the inner loop below reads memory in sequence
    px = np.empty(nb)
    py = np.empty(nb)
    norm_b = np.empty(nb)  # the length of (F^T x_b)[:2]: the distance of x_a to b's line is |e| / it
    rbx = np.empty(nb)
    rby = np.empty(nb)
    rbz = np.empty(nb)
    cc_b = np.empty(nb)
    e_b = np.empty(nb)
    desc_b = np.empty((nb, dim), np.uint8)
    for p in range(nb):
        j = order[p]
        px[p], py[p] = xb[j, 0], xb[j, 1]
        l0 = f[0, 0] * xb[j, 0] + f[1, 0] * xb[j, 1] + f[2, 0]
        l1 = f[0, 1] * xb[j, 0] + f[1, 1] * xb[j, 1] + f[2, 1]
        norm_b[p] = math.hypot(l0, l1)
        rbx[p], rby[p], rbz[p] = rb[j, 0], rb[j, 1], rb[j, 2]
        cc_b[p] = rb[j, 0] * rb[j, 0] + rb[j, 1] * rb[j, 1] + rb[j, 2] * rb[j, 2]
        e_b[p] = rb[j, 0] * w[0] + rb[j, 1] * w[1] + rb[j, 2] * w[2]
        for k in range(dim):
            desc_b[p, k] = db[j, k]
    best_a = np.full(na, -1, np.int64)  # positions p in cell order
    dot1_a = np.zeros(na, np.int64)
    dot2_a = np.zeros(na, np.int64)
    best_b = np.full(nb, -1, np.int64)
    dot1_b = np.zeros(nb, np.int64)
    dot2_b = np.zeros(nb, np.int64)
    for i in range(na):
        l0 = f[0, 0] * xa[i, 0] + f[0, 1] * xa[i, 1] + f[0, 2]
        l1 = f[1, 0] * xa[i, 0] + f[1, 1] * xa[i, 1] + f[1, 2]
        l2 = f[2, 0] * xa[i, 0] + f[2, 1] * xa[i, 1] + f[2, 2]
        norm_a = math.hypot(l0, l1)
        if norm_a == 0.0:
            continue
        n0, n1, n2 = l0 / norm_a, l1 / norm_a, l2 / norm_a
        row_a = da[i]
        rax, ray, raz = ra[i, 0], ra[i, 1], ra[i, 2]
        aa = rax * rax + ray * ray + raz * raz
        d_i = rax * w[0] + ray * w[1] + raz * w[2]
        for r in range(nrows):
            y0 = oy + r * cell
            y1 = y0 + cell
            if n0 == 0.0:
                lo = min(n1 * y0, n1 * y1) + n2
                hi = max(n1 * y0, n1 * y1) + n2
                if lo > band or hi < -band:
                    continue
                c0, c1 = 0, ncols - 1
            else:
                xs0 = (-band - n1 * y0 - n2) / n0
                xs1 = (band - n1 * y0 - n2) / n0
                xs2 = (-band - n1 * y1 - n2) / n0
                xs3 = (band - n1 * y1 - n2) / n0
                xlo = min(min(xs0, xs1), min(xs2, xs3))
                xhi = max(max(xs0, xs1), max(xs2, xs3))
                if not (xlo <= xhi) or xhi < ox or xlo > mx:  # also NaN: nothing to visit
                    continue
                # clamped first: a nearly horizontal line gives x far beyond any integer
                c0 = int((max(xlo, ox) - ox) // cell)
                c1 = min(ncols - 1, int((min(xhi, mx) - ox) // cell))
            # the cells of a row are consecutive in cell order: one run of points
            for p in range(starts[r * ncols + c0], starts[r * ncols + c1 + 1]):
                e = abs(l0 * px[p] + l1 * py[p] + l2)
                if e > band * norm_a or e > band * norm_b[p]:
                    continue
                bb = rax * rbx[p] + ray * rby[p] + raz * rbz[p]
                den = aa * cc_b[p] - bb * bb
                if den == 0.0:
                    continue
                s = (bb * e_b[p] - cc_b[p] * d_i) / den
                t = (aa * e_b[p] - bb * d_i) / den
                if not (s > 0.0 and t > 0.0):
                    continue
                acc = 0
                for k in range(dim):  # exact in int64
                    acc += np.int32(row_a[k]) * np.int32(desc_b[p, k])  # type: ignore[assignment]
                _offer(best_a, dot1_a, dot2_a, i, p, acc)
                _offer(best_b, dot1_b, dot2_b, p, i, acc)
    norm = 1.0 / (512.0 * 512.0)
    n = 0
    for i in range(na):
        p = best_a[i]
        if p < 0 or best_b[p] != i:
            continue
        if not _passes(dot1_a[i], dot2_a[i], norm, max_ratio, max_distance):
            continue
        if not _passes(dot1_b[p], dot2_b[p], norm, max_ratio, max_distance):
            continue
        out[n, 0] = i
        out[n, 1] = order[p]
        n += 1
    return n


@numba.njit(cache=True, nogil=True, inline="always")
def _offer(best: Any, dot1: Any, dot2: Any, row: int, partner: int, dot: int) -> None:
    """A candidate partner with this dot product for ``row``: the best and second best kept
    (the first best stays on ties, and a tie fails the ratio test either way)."""
    if dot > dot1[row]:
        dot2[row] = dot1[row]
        dot1[row] = dot
        best[row] = partner
    elif dot > dot2[row]:
        dot2[row] = dot


@numba.njit(cache=True, nogil=True, inline="always")
def _passes(dot1: int, dot2: int, norm: float, max_ratio: float, max_distance: float) -> bool:
    best = math.acos(min(dot1 * norm, 1.0))
    if best > max_distance:
        return False
    second = math.acos(min(dot2 * norm, 1.0))
    return best < max_ratio * second
