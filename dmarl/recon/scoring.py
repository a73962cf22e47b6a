"""Scores of a reconstructed point cloud against the true surface (pure numpy, no I/O).

Tanks-and-Temples style, at a distance threshold ``tau``:

- **precision**: share of the reconstructed points within ``tau`` of the true surface;
- **recall = completeness**: share of the reference surface samples within ``tau`` of a
  reconstructed point;
- **F-score**: their harmonic mean; **accuracy**: the median point-to-surface distance.

The caller decides what is scored (:mod:`dmarl.recon.truth` crops the points to the
object and picks the reference surface: the part of the object the pictures saw) and gives
the exact point-to-surface distances; this module only counts. Per-face scores assign each
point to the face label of its nearest reference sample. Free-pose models are first brought
into the world frame by a similarity (:func:`umeyama`) fitted to the true camera centres.

Imports: numpy, scipy.spatial.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

NO_FACE = ""
"""Face label of a point with no reference sample nearby."""


# ----------------------------------------------------------------------------- neighbours


def nearest_within(query: npt.ArrayLike, ref: npt.ArrayLike, radius: float) -> tuple[F64, I64]:
    """Distance to, and index of, the nearest ``ref`` point of each ``query`` point.

    Only neighbours closer than ``radius`` are looked for: beyond it the distance is
    ``inf`` and the index -1. Exact (a k-d tree, scipy's ``cKDTree``, queried on every core
    with the radius as its bound).
    """
    q = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(ref, dtype=np.float64).reshape(-1, 3)
    if radius <= 0:
        raise ValueError(f"radius must be positive, got {radius}")
    best = np.full(len(q), np.inf)
    best_idx = np.full(len(q), -1, dtype=np.int64)
    if len(q) == 0 or len(r) == 0:
        return best, best_idx
    d, idx = cKDTree(r).query(q, k=1, distance_upper_bound=radius, workers=-1)
    inside = d < radius
    best[inside] = d[inside]
    best_idx[inside] = idx[inside]
    return best, best_idx


# ----------------------------------------------------------------------------- scores


@dataclass
class FaceScore:
    points: int
    samples: int
    accuracy_m: float
    precision: float
    completeness: float
    fscore: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "points": self.points,
            "samples": self.samples,
            "accuracy_m": _r(self.accuracy_m),
            "precision": _r(self.precision),
            "completeness": _r(self.completeness),
            "fscore": _r(self.fscore),
        }


@dataclass
class CloudScore:
    """Scores at one ``tau``: the headline group (the flown faces), every face, and the
    whole reference surface with every scored point."""

    tau_m: float
    flown: FaceScore
    """Points assigned to, and samples of, the headline faces (see ``score_cloud``)."""
    overall: FaceScore
    """Every scored point (including those near no reference sample) and every sample."""
    faces: dict[str, FaceScore] = field(default_factory=dict)
    flown_faces: tuple[str, ...] = ()

    @property
    def fscore(self) -> float:
        return self.flown.fscore

    @property
    def completeness(self) -> float:
        return self.flown.completeness

    @property
    def precision(self) -> float:
        return self.flown.precision

    @property
    def accuracy_m(self) -> float:
        return self.flown.accuracy_m

    def to_dict(self) -> dict[str, Any]:
        head = self.flown.to_dict()
        return {
            "tau_m": self.tau_m,
            "fscore": head["fscore"],
            "precision": head["precision"],
            "completeness": head["completeness"],
            "accuracy_m": head["accuracy_m"],
            "flown_faces": list(self.flown_faces),
            "flown": head,
            "seen_surface": self.overall.to_dict(),
            "faces": {k: v.to_dict() for k, v in sorted(self.faces.items())},
        }


def f_score(precision: float, recall: float) -> float:
    """Harmonic mean of precision and recall (0 when both are 0)."""
    s = precision + recall
    return 0.0 if s <= 0 else 2.0 * precision * recall / s


def score_cloud(
    points: npt.ArrayLike,
    point_dist_m: npt.ArrayLike,
    samples: npt.ArrayLike,
    sample_faces: npt.ArrayLike,
    tau_m: float,
    flown_faces: tuple[str, ...] | None = None,
    assign_radius_m: float | None = None,
) -> CloudScore:
    """Precision, completeness, F-score and accuracy of a cloud: per face, for the group
    ``flown_faces`` (default: every label) and for everything.

    ``point_dist_m`` (N,) is each point's exact distance to the true surface; ``samples``
    (M, 3) the reference surface samples and ``sample_faces`` (M,) their face labels. A
    point belongs to the face of its nearest sample within ``assign_radius_m`` (default
    ``3 * tau_m``); points with none count only in ``overall``.
    """
    if tau_m <= 0:
        raise ValueError(f"tau must be positive, got {tau_m}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pd = np.asarray(point_dist_m, dtype=np.float64).reshape(-1)
    s = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    sf = np.asarray(sample_faces).reshape(-1).astype(str)
    if len(pd) != len(p) or len(sf) != len(s):
        raise ValueError("points/point_dist_m and samples/sample_faces lengths differ")
    radius = 3.0 * tau_m if assign_radius_m is None else assign_radius_m
    sample_hit = nearest_within(s, p, tau_m)[0] <= tau_m
    _, nearest = nearest_within(p, s, radius)
    point_face = np.where(nearest >= 0, sf[np.maximum(nearest, 0)], NO_FACE)
    point_ok = pd <= tau_m

    def one(pmask: npt.NDArray[np.bool_], smask: npt.NDArray[np.bool_]) -> FaceScore:
        n_p, n_s = int(pmask.sum()), int(smask.sum())
        prec = float(point_ok[pmask].mean()) if n_p else 0.0
        comp = float(sample_hit[smask].mean()) if n_s else 0.0
        acc = float(np.median(pd[pmask])) if n_p else float("nan")
        return FaceScore(n_p, n_s, acc, prec, comp, f_score(prec, comp))

    labels = tuple(str(f) for f in np.unique(sf))
    group = labels if flown_faces is None else tuple(flown_faces)
    faces = {f: one(point_face == f, sf == f) for f in labels}
    flown = one(np.isin(point_face, group), np.isin(sf, group))
    overall = one(np.ones(len(p), dtype=bool), np.ones(len(s), dtype=bool))
    return CloudScore(tau_m=tau_m, flown=flown, overall=overall, faces=faces, flown_faces=group)


# ----------------------------------------------------------------------------- alignment


@dataclass(frozen=True)
class Similarity:
    """``x_world = scale * rotation @ x_model + translation``."""

    scale: float
    rotation: F64
    translation: F64

    def apply(self, x: npt.ArrayLike) -> F64:
        pts = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        out: F64 = self.scale * pts @ self.rotation.T + self.translation
        return out


def umeyama(src: npt.ArrayLike, dst: npt.ArrayLike, with_scale: bool = True) -> Similarity:
    """Least-squares similarity taking ``src`` (N, 3) onto ``dst`` (N, 3) (Umeyama 1991).

    Needs at least 3 points not on one line; raises ValueError otherwise.
    """
    a = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(a) != len(b) or len(a) < 3:
        raise ValueError(f"umeyama needs >= 3 corresponding points, got {len(a)} and {len(b)}")
    ma, mb = a.mean(0), b.mean(0)
    a0, b0 = a - ma, b - mb
    var_a = float((a0**2).sum() / len(a))
    cov = b0.T @ a0 / len(a)
    u, d, vt = np.linalg.svd(cov)
    if d[1] <= 1e-12 * max(d[0], 1e-300):
        raise ValueError("umeyama: the points are (nearly) collinear; the rotation is undetermined")
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rot = u @ np.diag(sign) @ vt
    scale = float((d * sign).sum() / var_a) if with_scale else 1.0
    trans = mb - scale * rot @ ma
    return Similarity(scale, rot, trans)


def align_to_priors(
    centers: npt.ArrayLike,
    rotations: npt.ArrayLike,
    prior_centers: npt.ArrayLike,
    prior_rotations: npt.ArrayLike,
    sigma_m: float,
    sigma_rad: float,
    iterations: int = 5,
) -> Similarity:
    """The similarity taking a model's cameras (centres (N, 3), camera-to-world rotations
    (N, 3, 3)) onto noisy priors, fitting centres and orientations together.

    Maximum likelihood for independent Gaussian errors of ``sigma_m`` per axis on the prior
    centres and ``sigma_rad`` per axis on the prior orientations: the centres alone fix the
    rotation only as well as the cameras are spread out (a 1 m grid against centimetres of
    error), each camera's orientation adds its own measurement of it. Starts from Umeyama
    on the centres; each iteration solves the rotation in closed form (SVD of the weighted
    sum of both cross-covariances) and then the scale and translation.
    """
    a = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(prior_centers, dtype=np.float64).reshape(-1, 3)
    rm = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    rp = np.asarray(prior_rotations, dtype=np.float64).reshape(-1, 3, 3)
    if not (len(a) == len(b) == len(rm) == len(rp)):
        raise ValueError("align_to_priors: model and prior cameras differ in number")
    if not (sigma_m > 0 and sigma_rad > 0):
        raise ValueError(f"align_to_priors: sigmas must be positive, got {sigma_m} m and {sigma_rad} rad")
    sim = umeyama(a, b)
    ma, mb = a.mean(0), b.mean(0)
    a0, b0 = a - ma, b - mb
    orient = np.einsum("nij,nkj->ik", rp, rm)  # sum of R_prior @ R_model^T
    scale = sim.scale
    rot = sim.rotation
    for _ in range(iterations):
        m = 2.0 * scale * (b0.T @ a0) / sigma_m**2 + orient / sigma_rad**2
        u, _, vt = np.linalg.svd(m)
        d = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)))])
        rot = u @ d @ vt
        scale = float(((a0 @ rot.T) * b0).sum() / max((a0**2).sum(), 1e-300))
    return Similarity(scale, rot, mb - scale * rot @ ma)


@dataclass
class CenterError:
    """Camera-centre error of a free-pose model after similarity alignment."""

    cameras: int
    scale: float
    median_m: float
    rmse_m: float
    max_m: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "cameras": self.cameras,
            "scale": _r(self.scale, 6),
            "median_m": _r(self.median_m, 5),
            "rmse_m": _r(self.rmse_m, 5),
            "max_m": _r(self.max_m, 5),
        }


def residual_error(sim: Similarity, estimated: npt.ArrayLike, true: npt.ArrayLike) -> CenterError:
    """Camera-centre error left after a given similarity."""
    err = np.linalg.norm(sim.apply(estimated) - np.asarray(true, dtype=np.float64).reshape(-1, 3), axis=1)
    return CenterError(
        len(err), sim.scale, float(np.median(err)), float(np.sqrt((err**2).mean())), float(err.max())
    )


def center_error(estimated: npt.ArrayLike, true: npt.ArrayLike) -> tuple[CenterError, Similarity]:
    """Align ``estimated`` camera centres to ``true`` ones (Umeyama) and measure the rest."""
    sim = umeyama(estimated, true)
    err = np.linalg.norm(sim.apply(estimated) - np.asarray(true, dtype=np.float64), axis=1)
    return (
        CenterError(
            cameras=len(err),
            scale=sim.scale,
            median_m=float(np.median(err)),
            rmse_m=float(np.sqrt((err**2).mean())),
            max_m=float(err.max()),
        ),
        sim,
    )


@dataclass
class PoseError:
    """Camera poses against the true ones: position (m) and rotation (degrees) errors."""

    cameras: int
    position_mean_m: float
    position_median_m: float
    position_max_m: float
    rotation_mean_deg: float
    rotation_median_deg: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "cameras": self.cameras,
            "position_mean_m": _r(self.position_mean_m, 5),
            "position_median_m": _r(self.position_median_m, 5),
            "position_max_m": _r(self.position_max_m, 5),
            "rotation_mean_deg": _r(self.rotation_mean_deg, 4),
            "rotation_median_deg": _r(self.rotation_median_deg, 4),
        }


def pose_error(
    centers: npt.ArrayLike,
    rotations: npt.ArrayLike,
    true_centers: npt.ArrayLike,
    true_rotations: npt.ArrayLike,
) -> PoseError:
    """Errors of estimated camera-to-world poses (centres (N, 3), rotations (N, 3, 3)) against
    the true ones, in the same (world) frame: no alignment here."""
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    tc = np.asarray(true_centers, dtype=np.float64).reshape(-1, 3)
    tr = np.asarray(true_rotations, dtype=np.float64).reshape(-1, 3, 3)
    if not len(c) == len(r) == len(tc) == len(tr):
        raise ValueError("pose_error: estimated and true poses differ in number")
    if len(c) == 0:
        nan = float("nan")
        return PoseError(0, nan, nan, nan, nan, nan)
    pos = np.linalg.norm(c - tc, axis=1)
    rel = np.einsum("nji,njk->nik", r, tr)  # R_est^T R_true
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.degrees(np.arccos(cos))
    return PoseError(
        len(c),
        float(pos.mean()),
        float(np.median(pos)),
        float(pos.max()),
        float(ang.mean()),
        float(np.median(ang)),
    )


def _r(x: float, nd: int = 4) -> float | None:
    return None if not np.isfinite(x) else round(float(x), nd)
