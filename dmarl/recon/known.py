"""Feature stages of a rebuild around COLMAP's database: OpenCV SIFT in, and with known
poses, matches verified by the poses instead of RANSAC.

``opencv_sift`` describes every picture with :func:`dmarl.features.cv.extract_sift` on
worker threads (OpenCV releases the GIL; several times cheaper than COLMAP's CPU SIFT,
docs/reconstruct.md); :func:`dmarl.recon.colmap.write_features` stores the result.
``match_known`` matches each pair among the keypoints its recorded poses allow
(:func:`dmarl.recon.guided.guided_matches`, on worker threads: the kernel releases the GIL),
or with ``matcher = "colmap"`` (or without numba) runs COLMAP's nearest-neighbour matcher
without geometric verification and keeps the matches
:func:`dmarl.recon.guided.allowed_matches` allows. Imports: numpy, dmarl (features.cv,
core.geometry, recon).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import numpy.typing as npt

from dmarl.core.geometry import intrinsics_matrix
from dmarl.recon import colmap, guided
from dmarl.recon.data import ImageInput, Intrinsics, ReconOptions


def opencv_sift(
    images: Sequence[ImageInput], opts: ReconOptions
) -> list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]]:
    """OpenCV SIFT of every picture, on worker threads (OpenCV releases the GIL)."""
    from dmarl.features import cv

    def one(im: ImageInput) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        rgb = im.rgb if im.rgb is not None else cv.decode_jpeg(im.jpeg or b"")
        return cv.extract_sift(rgb, opts.max_features, opts.sift_contrast)

    threads = opts.num_threads if opts.num_threads > 0 else (os.cpu_count() or 1)
    with cv.own_threads_only(), ThreadPoolExecutor(max(1, threads)) as pool:
        return list(pool.map(one, images))


def match_known(
    images: Sequence[ImageInput],
    intrinsics: Intrinsics,
    database: Path,
    name_pairs: Sequence[tuple[str, str]],
    pairs_file: Path,
    opts: ReconOptions,
) -> int:
    """Nearest-neighbour matches verified by the recorded poses (no RANSAC: the geometry of
    every pair is known); the number of pairs with enough of them."""
    pose = {im.name: im.pose for im in images}
    k = intrinsics_matrix(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    if opts.matcher == "guided" and guided.guided_available():
        pairs_file.write_text("".join(f"{a} {b}\n" for a, b in name_pairs), encoding="utf-8")
        feats = colmap.read_features(database)

        def one(pair: tuple[str, str]) -> npt.NDArray[np.int64]:
            a, b = pair
            pa, pb = pose[a], pose[b]
            assert pa is not None and pb is not None
            (xa, da), (xb, db) = feats[a], feats[b]
            return guided.guided_matches(xa, da, xb, db, pa, pb, k, opts.epipolar_px)

        threads = opts.num_threads if opts.num_threads > 0 else (os.cpu_count() or 1)
        with ThreadPoolExecutor(max(1, threads)) as pool:
            kept = dict(zip(name_pairs, pool.map(one, name_pairs), strict=True))
        colmap.write_matches(database, kept)
        return colmap.write_verified(database, kept)
    raw = colmap.match_unverified(database, name_pairs, pairs_file, opts.num_threads)
    where = colmap.keypoint_positions(database)
    kept = {}
    for (a, b), m in raw.items():
        pa, pb = pose[a], pose[b]
        assert pa is not None and pb is not None
        kept[(a, b)] = guided.allowed_matches(m, where[a], where[b], pa, pb, k, opts.epipolar_px)
    return colmap.write_verified(database, kept)
