"""Ground truth for simulated recordings: what to score a model against (pure numpy).

The true surface is the exposed surface of the scene's boxes
(:meth:`dmarl.world.scene.Scene.sample_surface` / ``distance_to_surface``). A model can only
be asked to rebuild what its pictures saw, so the **reference surface** is the part of the
object seen well by at least two pictures (two views are the least a triangulated point
needs): a surface sample counts when it projects inside the picture, faces the camera at an
incidence under :data:`MAX_INCIDENCE_DEG`, and no box hides it. The ground is not the
object and is never a reference; bottoms are never seen.

The **scored points** are those inside the object's bounding box dilated by ``margin_m``
(Tanks-and-Temples crops to a volume likewise); their distance is to the true surface
*including* the ground, so a correct ground point near the object's foot is not an error.

The headline F-score is over the **flown faces**: the faces the drones were assigned. The
tops the tilted cameras also see are scored and reported per face (``top``) and in the
``seen_surface`` total, not in the headline. Imports: numpy, dmarl.core, dmarl.world,
dmarl.recon.scoring.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dmarl.config import MissionConfig
from dmarl.core.geometry import Pose
from dmarl.recon.data import ImageInput, Intrinsics
from dmarl.recon.scoring import CloudScore, nearest_within, score_cloud
from dmarl.world.scene import Scene

F64 = npt.NDArray[np.float64]

MAX_INCIDENCE_DEG = 80.0
"""A surface sample seen more obliquely than this from a camera does not count as seen."""
MIN_VIEWS = 2
"""Pictures that must see a surface sample for it to be part of the reference."""
DEFAULT_MARGIN_M = 0.2
"""Dilation of the object's bounding box that crops the scored points."""
VISIBILITY_SPACING_M = 0.04
"""Spacing of the coarse samples on which visibility is decided (see ``seen_reference``)."""

_NORMALS = {
    "+x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "top": (0.0, 0.0, 1.0),
    "bottom": (0.0, 0.0, -1.0),
}


@dataclass(frozen=True)
class Reference:
    """The seen part of the true surface, sampled."""

    samples: F64
    labels: npt.NDArray[np.str_]
    spacing_m: float


def true_poses(cfg: MissionConfig, images: Sequence[ImageInput], scene: Scene | None = None) -> list[Pose]:
    """The pose each simulated picture was rendered from: its face, cell and recorded jitter
    variant under the recording's config (geometry only, nothing rendered). With
    ``scene.log_commanded_pose`` this differs from the logged (commanded) pose; otherwise
    it is the logged pose (``replay --verify`` checks that)."""
    from dmarl.world.viewcache import ViewCache

    views = ViewCache(cfg, scene, store=None)
    out = []
    for im in images:
        if im.face == "" or im.cell[0] < 0:
            if im.pose is None:
                raise ValueError(f"picture {im.name} has neither a cell nor a pose: no true pose")
            out.append(im.pose)  # not a grid picture (e.g. an added view): its pose is its own
            continue
        out.append(views.pose(im.face, im.cell, im.variant))
    return out


def sample_spacing(tau_m: float) -> float:
    """Sample spacing for a threshold: fine enough that sampling error is small against
    tau (tau / 2), never finer than 5 mm (memory on large scenes)."""
    return max(tau_m / 2.0, 0.005)


def seen_reference(
    scene: Scene,
    poses: Sequence[Pose],
    intrinsics: Intrinsics,
    spacing_m: float,
    min_views: int = MIN_VIEWS,
    visibility_spacing_m: float = VISIBILITY_SPACING_M,
) -> Reference:
    """Surface samples seen by at least ``min_views`` of the cameras (see module doc).

    Visibility is decided on a coarser sampling (``visibility_spacing_m``) and each sample
    takes the verdict of the nearest coarse sample of the same face: the occlusion test is
    the costly part, and visibility changes over centimetres, not millimetres.
    """
    pts, labels = scene.sample_surface(spacing_m)
    keep = labels != "bottom"
    pts, labels = pts[keep], labels[keep]
    coarse_step = max(spacing_m, visibility_spacing_m)
    if coarse_step <= spacing_m:
        return Reference(*_seen(pts, labels, poses, intrinsics, scene, min_views), spacing_m)
    cpts, clabels = scene.sample_surface(coarse_step)
    ckeep = clabels != "bottom"
    cpts, clabels = cpts[ckeep], clabels[ckeep]
    cseen = _seen_mask(cpts, clabels, poses, intrinsics, scene, min_views)
    seen = np.zeros(len(pts), dtype=bool)
    for lab in np.unique(labels):
        fine = np.nonzero(labels == lab)[0]
        coarse = np.nonzero(clabels == lab)[0]
        if len(coarse) == 0:
            continue
        _, nearest = nearest_within(pts[fine], cpts[coarse], 1.5 * coarse_step)
        found = nearest >= 0
        seen[fine[found]] = cseen[coarse[nearest[found]]]
    return Reference(pts[seen], labels[seen], spacing_m)


def _seen(
    pts: F64,
    labels: npt.NDArray[np.str_],
    poses: Sequence[Pose],
    intrinsics: Intrinsics,
    scene: Scene,
    min_views: int,
) -> tuple[F64, npt.NDArray[np.str_]]:
    m = _seen_mask(pts, labels, poses, intrinsics, scene, min_views)
    return pts[m], labels[m]


def _seen_mask(
    pts: F64,
    labels: npt.NDArray[np.str_],
    poses: Sequence[Pose],
    intrinsics: Intrinsics,
    scene: Scene,
    min_views: int,
) -> npt.NDArray[np.bool_]:
    normals = np.array([_NORMALS[str(lab)] for lab in labels]).reshape(-1, 3)
    views = np.zeros(len(pts), dtype=np.int64)
    cos_max = np.cos(np.radians(MAX_INCIDENCE_DEG))
    for pose in poses:
        cam = pose.inverse()
        pc = pts @ cam.rotation.T + cam.translation
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intrinsics.fx * pc[:, 0] / z + intrinsics.cx
            v = intrinsics.fy * pc[:, 1] / z + intrinsics.cy
        to_cam = pose.translation - pts
        dist = np.linalg.norm(to_cam, axis=1)
        facing = (normals * to_cam).sum(1) > cos_max * dist
        inside = (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
        idx = np.nonzero((z > 1e-6) & inside & facing)[0]
        if len(idx):
            hidden = _occluded(pts[idx] + 1e-6 * normals[idx], pose.translation, scene.box_lo, scene.box_hi)
            views[idx[~hidden]] += 1
    mask: npt.NDArray[np.bool_] = views >= min_views
    return mask


def _occluded(points: F64, eye: F64, lo: F64, hi: F64) -> npt.NDArray[np.bool_]:
    """Whether the segment from each point to ``eye`` passes through any box (slab test)."""
    out = np.zeros(len(points), dtype=bool)
    d = eye[None, :] - points
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        for b in range(len(lo)):
            t1 = (lo[b][None, :] - points) * inv
            t2 = (hi[b][None, :] - points) * inv
            # fmin/fmax skip the NaN of a point exactly on a slab plane with d = 0 there
            lo_t, hi_t = np.fmin(t1, t2), np.fmax(t1, t2)
            t_in = np.where(np.isnan(lo_t), -np.inf, lo_t).max(1)
            t_out = np.where(np.isnan(hi_t), np.inf, hi_t).min(1)
            out |= (t_in <= t_out) & (t_out > 1e-9) & (t_in < 1.0 - 1e-9)
    return out


def crop_mask(scene: Scene, xyz: npt.ArrayLike, margin_m: float = DEFAULT_MARGIN_M) -> npt.NDArray[np.bool_]:
    """Points inside the object's bounding box dilated by ``margin_m`` (z from the ground)."""
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    lo = scene.bbox_lo - margin_m
    hi = scene.bbox_hi + margin_m
    lo[2] = max(lo[2], -margin_m)
    return np.asarray(((p >= lo) & (p <= hi)).all(axis=1))


def flown_faces(drone_faces: Sequence[str]) -> tuple[str, ...]:
    """The headline group: the drones' faces."""
    return tuple(sorted(set(drone_faces)))


def score_against_scene(
    scene: Scene,
    xyz: npt.ArrayLike,
    reference: Reference,
    tau_m: float,
    drone_faces: Sequence[str],
    margin_m: float = DEFAULT_MARGIN_M,
) -> CloudScore:
    """Score world-frame points against the seen true surface (see module doc)."""
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    p = p[crop_mask(scene, p, margin_m)]
    dist = scene.distance_to_surface(p, include_ground=True) if len(p) else np.zeros(0)
    return score_cloud(
        p,
        dist,
        reference.samples,
        reference.labels,
        tau_m,
        flown_faces=flown_faces(drone_faces),
    )
