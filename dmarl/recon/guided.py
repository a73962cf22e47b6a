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
  model that is already known;
- **matching guided by the poses** (:func:`guided_matches`): the nearest neighbours are
  sought only among the pairs the poses allow (COLMAP's ratio test, distance limit and
  cross-check among those), so each keypoint is compared with the few dozen that lie in
  its epipolar band instead of every keypoint of the other picture. A numba kernel
  (``_guided_kernels.py``, compiled on first use); :func:`guided_available` says whether
  numba imports.

Conventions: pixel coordinates are COLMAP's (the upper-left pixel's centre is (0.5, 0.5));
poses are camera-to-world (``dmarl.core.geometry.Pose``); ``k`` is the 3x3 intrinsic
matrix shared by all pictures. Imports: numpy, dmarl.core.geometry; numba through
``_guided_kernels`` (on first use).
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Sequence
from typing import Any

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


MAX_RATIO = 0.8
"""COLMAP's SIFT ratio test (``SiftMatchingOptions.max_ratio``)."""
MAX_DISTANCE = 0.7
"""COLMAP's SIFT distance limit: the angle between the two descriptors, radians."""
CELL_PX = 16.0
"""Guided matching: side of the grid cells that keypoints are binned in (speed only)."""


def guided_available() -> bool:
    """Whether numba imports (the guided matcher's kernel needs it)."""
    from dmarl.features import mih

    return mih.available()


_KERNEL: list[Any] = []


def warm_up() -> threading.Thread:
    """Load the matcher's compiled kernel now, on a daemon thread, so that it is ready when
    the first pair is matched: numba's first call in a process costs about 0.6 s even from
    its on-disk cache (numba sets up its typing and numpy support), and the rebuild's SIFT
    extraction, in OpenCV with the GIL released, leaves a core for it. Nothing is computed
    that the answer depends on; a failure here is left to the real call to report."""

    def run() -> None:
        try:
            if guided_available():
                x = np.array([[10.5, 10.5], [20.5, 20.5]])
                d = np.full((2, 128), 45, dtype=np.uint8)
                pose = Pose(np.eye(3), np.zeros(3))
                other = Pose(np.eye(3), np.array([0.1, 0.0, 0.0]))
                guided_matches(x, d, x, d, pose, other, np.eye(3), 2.0)
        except Exception:  # a warm-up only: the real call raises what is wrong
            pass

    thread = threading.Thread(target=run, name="dmarl-numba-warm-up", daemon=True)
    thread.start()
    return thread


def guided_matches(
    xa: npt.ArrayLike,
    da: npt.ArrayLike,
    xb: npt.ArrayLike,
    db: npt.ArrayLike,
    a: Pose,
    b: Pose,
    k: F64,
    band_px: float,
    max_ratio: float = MAX_RATIO,
    max_distance: float = MAX_DISTANCE,
) -> I64:
    """Matches (M, 2: index into ``xa``, index into ``xb``) of uint8 SIFT descriptors
    (COLMAP's L1-root form, norm 512) among the pairs :func:`allowed_matches` would allow.

    For each keypoint of a, its best partner by dot product among the keypoints of b that
    the poses allow with it; kept when the angle acos(dot / 512^2) is at most
    ``max_distance`` and below ``max_ratio`` times the second best's (a lone candidate is
    compared against a dot of 0, as COLMAP does), and when the same holds from b's side
    (cross-check). Ties fail the ratio test. Rows in increasing index of a. Releases the
    GIL: pairs can be matched on worker threads. The same answer as the definition computed
    over every pair (tested), up to rounding for a point within about 1e-13 px of the band's
    edge or at an epipole. Raises ValueError for arrays of the wrong shape or type and for
    non-finite keypoints, poses or band.
    """
    pa = _points(xa, "xa")
    pb = _points(xb, "xb")
    ua = _descriptors(da, len(pa), "da")
    ub = _descriptors(db, len(pb), "db")
    if ua.shape[1] != ub.shape[1]:
        raise ValueError(f"descriptors of different lengths: {ua.shape[1]} and {ub.shape[1]}")
    if not (np.isfinite(band_px) and band_px >= 0):
        raise ValueError(f"bad epipolar band {band_px}: expected a finite distance >= 0 in pixels")
    for name, pose in (("a", a), ("b", b)):
        if not (np.isfinite(pose.rotation).all() and np.isfinite(pose.translation).all()):
            raise ValueError(f"the pose of picture {name} is not finite")
    if len(pa) == 0 or len(pb) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if not _KERNEL:
        _KERNEL.append(importlib.import_module("dmarl.recon._guided_kernels").match)
    k_inv = np.linalg.inv(k)
    ra = np.ascontiguousarray(_homogeneous(pa) @ k_inv.T @ a.rotation.T)
    rb = np.ascontiguousarray(_homogeneous(pb) @ k_inv.T @ b.rotation.T)
    w = np.ascontiguousarray(a.translation - b.translation)
    out = np.empty((min(len(pa), len(pb)), 2), dtype=np.int64)
    f = np.ascontiguousarray(fundamental(a, b, k))
    extent = float(np.ptp(pb, axis=0).max()) if len(pb) else 0.0
    cell = max(CELL_PX, extent / 1024)  # at most ~1024 x 1024 cells, whatever the coordinates
    n = _KERNEL[0](
        pa, ua, pb, ub, f, float(band_px), ra, rb, w, cell, float(max_ratio), float(max_distance), out
    )
    result: I64 = out[:n].copy()
    return result


def _points(x: npt.ArrayLike, name: str) -> F64:
    p = np.asarray(x, dtype=np.float64)
    if p.size == 0:
        return np.zeros((0, 2))
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name}: expected keypoint positions of shape (N, 2), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name}: keypoint positions must be finite")
    return np.ascontiguousarray(p)


def _descriptors(d: npt.ArrayLike, n: int, name: str) -> npt.NDArray[np.uint8]:
    u = np.asarray(d)
    if u.size == 0 and n == 0:
        return np.zeros((0, u.shape[-1] if u.ndim == 2 else 128), dtype=np.uint8)
    if u.dtype != np.uint8 or u.ndim != 2 or len(u) != n:
        raise ValueError(f"{name}: expected uint8 descriptors of shape ({n}, D), got {u.dtype} {u.shape}")
    return np.ascontiguousarray(u)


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
