"""Feature stages of a rebuild around COLMAP's database: OpenCV SIFT in, and with known
poses, matches verified by the poses instead of RANSAC.

``opencv_sift`` describes every picture with :func:`dmarl.features.cv.extract_sift` on
worker threads (OpenCV releases the GIL; several times cheaper than COLMAP's CPU SIFT,
docs/reconstruct.md); :func:`dmarl.recon.colmap.write_features` stores the result. SIFT of a
picture is a pure function of its bytes and the SIFT settings, so with a view store
(:class:`dmarl.world.store.ViewStore`, kind ``sift``) each picture is described once: a
second rebuild of a recording (other options, another output folder) or of another recording
holding the same pictures reads the keypoints and descriptors back, bit for bit, and only
describes the pictures it has not seen (key: :func:`sift_key`).
``match_known`` matches each pair among the keypoints its recorded poses allow
(:func:`dmarl.recon.guided.guided_matches`, on worker threads: the kernel releases the GIL),
or with ``matcher = "colmap"`` (or without numba) runs COLMAP's nearest-neighbour matcher
without geometric verification and keeps the matches
:func:`dmarl.recon.guided.allowed_matches` allows. Imports: numpy, dmarl (features.cv,
core.geometry, recon, world.store).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from dmarl.core.geometry import intrinsics_matrix
from dmarl.recon import colmap, guided
from dmarl.recon.data import ImageInput, Intrinsics, ReconOptions

if TYPE_CHECKING:
    from dmarl.world.store import ViewStore

Sift = tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]
"""Keypoints float32 (N, 4) and descriptors float32 (N, 128), as ``extract_sift`` gives them."""


_SOURCE: list[str] = []


def sift_key(im: ImageInput, opts: ReconOptions) -> str:
    """The view store address of a picture's SIFT: the SHA-256 of its bytes (the JPEG as
    recorded, or the raw pixels with their shape), the SIFT settings, the code fingerprint
    (which covers ``dmarl/features/cv.py``, OpenCV's version and the machine class:
    :func:`dmarl.world.store.code_fingerprint`), this module's source and every vector
    level OpenCV may dispatch on (its SSE, AVX2 and AVX-512 SIFT give different bits, so a
    store shared by such machines keeps their SIFT apart: :func:`dispatch_levels`)."""
    from dmarl.world.store import code_fingerprint, digest, dispatch_levels

    if not _SOURCE:
        try:
            _SOURCE.append(hashlib.sha256(Path(__file__).read_bytes()).hexdigest())
        except OSError:  # run from an archive: the code fingerprint still names the version
            _SOURCE.append("(source unreadable)")
        _SOURCE.append(dispatch_levels())

    if im.jpeg is not None:
        source, data = "jpeg", im.jpeg
    else:
        assert im.rgb is not None
        rgb = np.ascontiguousarray(im.rgb)
        source, data = f"rgb {rgb.dtype} {'x'.join(map(str, rgb.shape))}", rgb.tobytes()
    return digest(
        {
            "kind": "sift",
            "code": code_fingerprint(),
            "module": _SOURCE[0],
            "cpu": _SOURCE[1],
            "method": "opencv",
            "source": source,
            "picture": hashlib.sha256(data).hexdigest(),
            "max_features": opts.max_features,
            "contrast": opts.sift_contrast,
        }
    )


def _stored_sift(store: ViewStore, key: str) -> Sift | None:
    found = store.get("sift", key)
    if found is None or not {"keypoints", "descriptors"} <= set(found):
        return None
    kps, desc = found["keypoints"], found["descriptors"]
    if (
        kps.dtype != np.float32
        or desc.dtype not in (np.uint8, np.float32)
        or kps.ndim != 2
        or kps.shape[1] != 4
        or desc.shape != (kps.shape[0], 128)
    ):
        return None  # an entry of another layout: recomputed and replaced
    return np.array(kps, dtype=np.float32), np.array(desc, dtype=np.float32)


def _store_sift(store: ViewStore, key: str, sift: Sift) -> bool:
    kps, desc = sift
    # OpenCV's SIFT descriptors are whole numbers in 0..255 (it rounds them): a quarter of
    # the bytes as uint8, read back bit for bit; anything else is kept as it is
    small = desc.astype(np.uint8)
    exact = bool(
        desc.size == 0
        or (
            desc.min() >= 0
            and desc.max() <= 255
            and np.array_equal(small.astype(np.float32).view(np.uint32), desc.view(np.uint32))
        )
    )
    return store.put("sift", key, {"keypoints": kps, "descriptors": small if exact else desc})


def opencv_sift(
    images: Sequence[ImageInput],
    opts: ReconOptions,
    store: ViewStore | None = None,
    notes: list[str] | None = None,
) -> tuple[list[Sift], int]:
    """OpenCV SIFT of every picture, on worker threads (OpenCV releases the GIL), and how
    many of them came from ``store`` (each picture described there once). A store that
    cannot be read or written is not an error: the rebuild goes on without it, and says
    so in ``notes``."""
    from dmarl.errors import CacheError
    from dmarl.features import cv

    keys = [sift_key(im, opts) for im in images] if store is not None else []
    found: list[Sift | None] = [None] * len(images)
    if store is not None:
        for k, key in enumerate(keys):
            try:
                found[k] = _stored_sift(store, key)
            except CacheError as e:
                store = None  # unreadable folder: describe everything, keep nothing
                if notes is not None:
                    notes.append(f"SIFT not read from the view store: {e}")
                break
    todo = [k for k, f in enumerate(found) if f is None]

    def one(k: int) -> Sift:
        im = images[k]
        rgb = im.rgb if im.rgb is not None else cv.decode_jpeg(im.jpeg or b"")
        return cv.extract_sift(rgb, opts.max_features, opts.sift_contrast)

    if todo:
        threads = opts.num_threads if opts.num_threads > 0 else (os.cpu_count() or 1)
        with cv.own_threads_only(), ThreadPoolExecutor(max(1, min(threads, len(todo)))) as pool:
            for k, sift in zip(todo, pool.map(one, todo), strict=True):
                found[k] = sift
                if store is not None and not _store_sift(store, keys[k], sift) and store.write_failure:
                    if notes is not None:  # a full or read-only disk: the rebuild does not need it
                        notes.append(f"SIFT not kept between rebuilds: {store.write_failure}")
                    store = None
    out = [f for f in found if f is not None]
    assert len(out) == len(images)
    return out, len(images) - len(todo)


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
