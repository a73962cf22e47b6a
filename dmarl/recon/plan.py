"""Planning a rebuild: which pose mode and which picture pairs (pure, no I/O).

``choose_modes`` picks known or free poses and the pairing for the pictures at hand (and
says why); ``select_pairs`` lists the index pairs to match: every pair, the nearest recorded
positions, neighbours in capture order, or (known poses with viewing distances) the pairs
whose views overlap (:mod:`dmarl.recon.guided`). Imports: numpy, dmarl.core.geometry,
dmarl.errors, dmarl.recon (data, pairs, guided).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dmarl.core.geometry import intrinsics_matrix
from dmarl.errors import ReconstructionError
from dmarl.recon import guided
from dmarl.recon import pairs as pairing
from dmarl.recon.data import PAIR_MODES, POSE_MODES, ImageInput, Intrinsics, PairMode, PoseMode, ReconOptions

EXHAUSTIVE_MAX = 40
"""Automatic pairing matches every pair up to this many pictures (780 pairs), then
switches to spatial (or sequential without poses): beyond it exhaustive cost dominates."""


def choose_modes(images: Sequence[ImageInput], options: ReconOptions) -> tuple[PoseMode, PairMode, str]:
    """The pose and pairing modes for these pictures, and why (see docs/reconstruct.md)."""
    n = len(images)
    with_pose = sum(1 for im in images if im.pose is not None)
    reasons: list[str] = []
    poses: PoseMode
    if options.poses is not None:
        if options.poses not in POSE_MODES:
            raise ReconstructionError(
                f"unknown pose mode {options.poses!r}: expected one of {', '.join(POSE_MODES)}"
            )
        poses = options.poses
        if poses in ("known", "prior") and with_pose < n:
            raise ReconstructionError(
                f"--poses {poses} needs every picture's pose, but {n - with_pose} of {n} have none: "
                "use --poses free"
            )
        reasons.append(f"poses {poses} (asked)")
    elif with_pose == n and any(im.pose_is_prior for im in images):
        poses = "prior"
        reasons.append(
            "poses prior: the recorded poses are where the drones were sent (a real link, or a "
            "simulator logging commanded poses), not where the pictures were taken, so SfM rebuilds "
            "from the pictures and the model is aligned to the poses' centres and orientations"
        )
    elif with_pose == n:
        poses = "known"
        reasons.append(
            "poses known: the recording holds every picture's pose, so triangulating with them gives "
            "one metric model in the world frame with every face joined, faster than SfM"
        )
    else:
        poses = "free"
        reasons.append(f"poses free: {n - with_pose} of {n} pictures have no recorded pose")
    pairs: PairMode
    if options.pairs is not None:
        if options.pairs not in PAIR_MODES:
            raise ReconstructionError(
                f"unknown pairing {options.pairs!r}: expected one of {', '.join(PAIR_MODES)}"
            )
        pairs = options.pairs
        if pairs in ("spatial", "overlap") and with_pose < n:
            raise ReconstructionError(
                f"--pairs {pairs} needs recorded positions, but {n - with_pose} of {n} pictures have none: "
                "use --pairs sequential or exhaustive"
            )
        if pairs == "overlap" and not all(im.depth_m for im in images):
            raise ReconstructionError(
                "--pairs overlap needs each picture's expected viewing distance (a dmarl recording "
                "gives it): use --pairs spatial"
            )
        reasons.append(f"pairs {pairs} (asked)")
    elif poses == "known" and all(im.pose is not None and im.depth_m for im in images):
        pairs = "overlap"
        reasons.append(
            f"pairs overlap: the recorded poses and viewing distances say which views share at least "
            f"{options.min_overlap:.0%}"
        )
    elif n <= EXHAUSTIVE_MAX:
        pairs = "exhaustive"
        reasons.append(f"pairs exhaustive: {n} pictures (<= {EXHAUSTIVE_MAX}), every pair is cheap")
    elif with_pose == n:
        pairs = "spatial"
        reasons.append(f"pairs spatial: {n} pictures, nearest recorded positions keep matching linear")
    else:
        pairs = "sequential"
        reasons.append(f"pairs sequential: {n} pictures without positions, neighbours in capture order")
    return poses, pairs, "; ".join(reasons)


def select_pairs(
    images: Sequence[ImageInput], mode: PairMode, options: ReconOptions, intrinsics: Intrinsics
) -> pairing.Pairs:
    """Index pairs to match for ``mode``."""
    if mode == "exhaustive":
        return pairing.exhaustive_pairs(len(images))
    if mode == "overlap":
        k = intrinsics_matrix(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        known = [im.pose for im in images if im.pose is not None]
        depths = [float(im.depth_m or 0.0) for im in images]
        return guided.overlap_pairs(
            known,
            k,
            (intrinsics.width, intrinsics.height),
            depths,
            options.min_overlap,
            options.overlap_max_angle_deg,
            options.overlap_neighbors,
        )
    if mode == "spatial":
        poses = [im.pose for im in images]
        if any(p is None for p in poses):
            raise ReconstructionError("spatial pairing needs every picture's recorded position")
        centers = np.array([p.translation for p in poses if p is not None])
        axes = np.array([p.rotation[:, 2] for p in poses if p is not None])
        return pairing.spatial_pairs(centers, axes, options.spatial_neighbors, options.spatial_max_angle_deg)
    return pairing.sequential_pairs(
        [im.drone for im in images], [im.t_ns for im in images], options.sequential_overlap
    )
