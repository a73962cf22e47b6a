"""Known-pose geometry for matching: which pictures overlap, which matches the poses allow.

Pure numpy, no I/O. With every picture's pose recorded there is nothing to estimate between
two pictures: their fundamental matrix is known, so

- **pairing by overlap** (:func:`overlap_pairs`): a picture's view is sampled on a grid of
  rays cut at the expected viewing distance (``depth_m``, and 1.5x it for what lies behind),
  projected into the other picture; two pictures are paired when enough of either's view
  lands inside the other (in front of its camera);
- **verification by the poses** (:func:`allowed_matches`): a putative match is kept when
  both points lie within ``band_px`` of each other's epipolar line (the symmetric epipolar
  distance) and the two rays meet in front of both cameras, instead of a RANSAC fit of a
  model that is already known.

Conventions: pixel coordinates are COLMAP's (the upper-left pixel's centre is (0.5, 0.5));
poses are camera-to-world (``dmarl.core.geometry.Pose``); ``k`` is the 3x3 intrinsic
matrix shared by all pictures. Imports: numpy, dmarl.core.geometry.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from dmarl.core.geometry import Pose

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

GRID = (8, 6)
"""Rays per picture (columns, rows) sampled for the overlap test."""


def fundamental(a: Pose, b: Pose, k: F64) -> F64:
    """F with ``x_b^T F x_a = 0`` for the pixel coordinates of one world point in a and b."""
    r = b.rotation.T @ a.rotation  # cam_b from cam_a
    t = b.rotation.T @ (a.translation - b.translation)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    k_inv = np.linalg.inv(k)
    f: F64 = k_inv.T @ (tx @ r) @ k_inv
    return f


def _homogeneous(x: npt.ArrayLike) -> F64:
    p = np.asarray(x, dtype=np.float64).reshape(-1, 2)
    return np.hstack([p, np.ones((len(p), 1))])


def epipolar_distance(xa: npt.ArrayLike, xb: npt.ArrayLike, f: F64) -> F64:
    """Symmetric epipolar distance of matched points (the larger of the two point-to-line
    distances, pixels), one per row of ``xa`` / ``xb``."""
    ha, hb = _homogeneous(xa), _homogeneous(xb)
    la = ha @ f.T  # lines in b
    lb = hb @ f  # lines in a
    num = np.abs((hb * la).sum(axis=1))
    da = num / np.maximum(np.hypot(lb[:, 0], lb[:, 1]), 1e-12)
    db = num / np.maximum(np.hypot(la[:, 0], la[:, 1]), 1e-12)
    out: F64 = np.maximum(da, db)
    return out


def ray_depths(xa: npt.ArrayLike, xb: npt.ArrayLike, a: Pose, b: Pose, k: F64) -> tuple[F64, F64]:
    """Depths along each camera's optical axis of the closest approach of the two rays
    (the midpoint triangulation); negative means behind that camera."""
    k_inv = np.linalg.inv(k)
    ca, cb = _homogeneous(xa) @ k_inv.T, _homogeneous(xb) @ k_inv.T  # camera rays, z = 1
    ra, rb = ca @ a.rotation.T, cb @ b.rotation.T  # world directions
    w = a.translation - b.translation
    aa, bb, cc = (ra * ra).sum(1), (ra * rb).sum(1), (rb * rb).sum(1)
    d, e = (ra * w).sum(1), (rb * w).sum(1)
    den = aa * cc - bb * bb
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (bb * e - cc * d) / den
        t = (aa * e - bb * d) / den
    bad = ~np.isfinite(s) | ~np.isfinite(t)  # parallel rays: no depth
    s[bad], t[bad] = -1.0, -1.0
    return s, t  # rays have z = 1 in their camera, so the parameter is the depth


def allowed_matches(
    matches: npt.ArrayLike,
    xa: npt.ArrayLike,
    xb: npt.ArrayLike,
    a: Pose,
    b: Pose,
    k: F64,
    band_px: float,
) -> I64:
    """The rows of ``matches`` (M, 2: index into ``xa``, index into ``xb``) the poses allow:
    within ``band_px`` of the epipolar lines and in front of both cameras."""
    m = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    if len(m) == 0:
        return m
    pa = np.asarray(xa, dtype=np.float64)[m[:, 0]]
    pb = np.asarray(xb, dtype=np.float64)[m[:, 1]]
    ok = epipolar_distance(pa, pb, fundamental(a, b, k)) <= band_px
    za, zb = ray_depths(pa, pb, a, b, k)
    ok &= (za > 0) & (zb > 0)
    out: I64 = m[ok]
    return out


def view_overlap(
    a: Pose, b: Pose, k: F64, size: tuple[int, int], depth_m: float, max_angle_deg: float = 180.0
) -> float:
    """Share of picture a's grid of rays, cut at ``depth_m`` and ``1.5 * depth_m`` along a's
    optical axis, that picture b sees (inside its frame, in front of it, and from a
    direction at most ``max_angle_deg`` away from a's: features match little beyond)."""
    w, h = size
    u = (np.arange(GRID[0]) + 0.5) * w / GRID[0]
    v = (np.arange(GRID[1]) + 0.5) * h / GRID[1]
    pix = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
    rays = _homogeneous(pix) @ np.linalg.inv(k).T  # z = 1
    cos_max = np.cos(np.radians(max_angle_deg))
    seen = 0
    for depth in (depth_m, 1.5 * depth_m):
        world = (rays * depth) @ a.rotation.T + a.translation
        cam = (world - b.translation) @ b.rotation
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = (cam @ k.T)[:, :2] / z[:, None]
        inside = (z > 0) & (proj[:, 0] >= 0) & (proj[:, 0] <= w) & (proj[:, 1] >= 0) & (proj[:, 1] <= h)
        da, db = world - a.translation, world - b.translation
        cos = (da * db).sum(1) / np.maximum(np.linalg.norm(da, axis=1) * np.linalg.norm(db, axis=1), 1e-12)
        seen += int((inside & (cos >= cos_max)).sum())
    return seen / (2 * len(pix))


def overlap_pairs(
    poses: Sequence[Pose],
    k: F64,
    size: tuple[int, int],
    depth_m: Sequence[float],
    min_overlap: float,
    max_angle_deg: float = 180.0,
    neighbors: int | None = None,
) -> list[tuple[int, int]]:
    """Index pairs ``(i, j)``, ``i < j``, whose views overlap by at least ``min_overlap``
    either way (``depth_m``: each picture's expected viewing distance); with ``neighbors``,
    each picture keeps only its best-overlapping partners, a pair staying when either
    picture kept it (so the pairs grow linearly with the pictures)."""
    n = len(poses)
    score = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            score[i, j] = score[j, i] = max(
                view_overlap(poses[i], poses[j], k, size, depth_m[i], max_angle_deg),
                view_overlap(poses[j], poses[i], k, size, depth_m[j], max_angle_deg),
            )
    out: set[tuple[int, int]] = set()
    for i in range(n):
        cand = [j for j in np.argsort(-score[i], kind="stable") if j != i and score[i, j] >= min_overlap]
        for j in cand[: neighbors if neighbors is not None else n]:
            out.add((min(i, int(j)), max(i, int(j))))
    return sorted(out)
