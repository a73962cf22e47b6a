"""The pycolmap edge: one function per COLMAP stage, working on ``Path``s (hloc style).

This is the only module of the package that imports ``pycolmap`` (ruff's ``banned-api``
keeps it so); everything it returns is numpy or plain Python. Measured on pycolmap 4.2.1:

- intrinsics are the recorded ones: camera model PINHOLE, ``CameraMode.SINGLE`` (one
  shared camera), ``camera_params`` given as the string ``"fx,fy,cx,cy"``; focal length and
  principal point are held fixed in every bundle adjustment (cameras that only translate
  parallel to a face cannot determine the focal length);
- known poses: a ``Reconstruction`` with one trivial rig and one trivial frame per image,
  each frame registered with ``cam_from_world = Pose.inverse()``, then
  ``triangulate_points`` (COLMAP's point triangulator: poses stay fixed);
- ``patch_match_stereo`` raises without CUDA: check :func:`has_cuda` first.

COLMAP logs through glog to stderr; :func:`colmap_log` silences it unless verbose. pycolmap
raises plain ``RuntimeError`` / ``ValueError``; those become
:class:`~dmarl.errors.ReconstructionError` with the stage named.

Imports: numpy, pycolmap, dmarl.errors, dmarl.recon.data.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.errors import ReconstructionError
from dmarl.recon.data import Intrinsics, Mapper, ModelStats, SparseModel
from dmarl.stopping import handlers_kept, signals_held
from dmarl.words import counted

# pycolmap's import puts glog's handler over SIGTERM's (kept back), and a Ctrl-C during it
# came out as pycolmap's "Cannot import the C++ backend" (held until the import is done)
with signals_held(), handlers_kept():
    import pycolmap

MIN_INLIERS = 15
"""Inlier matches for a verified pair (COLMAP's default ``min_num_inliers``)."""


def version() -> str:
    return str(pycolmap.__version__)


def has_cuda() -> bool:
    """Whether this pycolmap build can run patch-match stereo (dense MVS)."""
    return bool(pycolmap.has_cuda)


@contextlib.contextmanager
def colmap_log(verbose: bool) -> Iterator[None]:
    """COLMAP's glog output at INFO when verbose, otherwise only fatal messages."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 3
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


@contextlib.contextmanager
def _stage(name: str) -> Iterator[None]:
    try:
        yield
    except (RuntimeError, ValueError) as e:
        raise ReconstructionError(f"COLMAP {name} failed: {e}") from None


# ----------------------------------------------------------------------------- stages


def write_rgb(rgb: npt.NDArray[np.uint8], path: Path) -> None:
    """Write an RGB uint8 (H, W, 3) picture losslessly (PNG) for COLMAP to read."""
    bitmap = pycolmap.Bitmap.from_array(np.ascontiguousarray(rgb))
    if not bitmap.write(path, delinearize_colorspace=False):
        raise ReconstructionError(f"could not write picture {path}")


def extract_features(
    database: Path,
    image_dir: Path,
    names: Sequence[str],
    intrinsics: Intrinsics,
    max_features: int,
    num_threads: int,
    peak_threshold: float = 0.0067,
) -> dict[str, int]:
    """SIFT features of every named picture into ``database``; keypoints per picture.

    One shared PINHOLE camera with the recorded intrinsics.
    """
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = intrinsics.colmap_params()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.sift.max_num_features = max_features
    extraction.sift.peak_threshold = peak_threshold
    with _stage("feature extraction"):
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=list(names),
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
    db = pycolmap.Database.open(database)
    try:
        out = {im.name: int(db.num_keypoints_for_image(im.image_id)) for im in db.read_all_images()}
        cams = db.read_all_cameras()
    finally:
        db.close()
    missing = sorted(set(names) - set(out))
    if missing:
        raise ReconstructionError(
            f"COLMAP could not read {counted(len(missing), 'picture')}, e.g. {missing[0]}"
        )
    if len(cams) != 1 or cams[0].model_name != "PINHOLE":
        raise ReconstructionError(f"expected one shared PINHOLE camera in the database, found {len(cams)}")
    return out


def write_features(
    database: Path,
    image_dir: Path,
    names: Sequence[str],
    intrinsics: Intrinsics,
    features: Sequence[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]],
) -> dict[str, int]:
    """Register the pictures (one shared PINHOLE camera) and store features computed
    elsewhere: OpenCV keypoints (x, y, size, angle_deg; shifted by half a pixel to COLMAP's
    convention) and SIFT descriptors (turned into COLMAP's L1-root uint8 form, the form its
    own extractor stores). Keypoints per picture."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = intrinsics.colmap_params()
    with _stage("picture import"):
        pycolmap.Database.open(database).close()
        pycolmap.import_images(database, image_dir, pycolmap.CameraMode.SINGLE, list(names), reader)
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        missing = sorted(set(names) - set(ids))
        if missing:
            raise ReconstructionError(
                f"COLMAP could not read {counted(len(missing), 'picture')}, e.g. {missing[0]}"
            )
        for name, (kps, desc) in zip(names, features, strict=True):
            k = np.zeros((len(kps), 4), dtype=np.float32)
            k[:, :2] = kps[:, :2] + 0.5
            k[:, 2] = kps[:, 2] / 2
            k[:, 3] = np.radians(kps[:, 3])
            d = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
            u8 = np.minimum(np.round(np.sqrt(d) * 512.0), 255).astype(np.uint8)
            db.write_keypoints(ids[name], k)
            db.write_descriptors(
                ids[name],
                pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(u8)),
            )
    finally:
        db.close()
    return {name: len(kps) for name, (kps, _) in zip(names, features, strict=True)}


def match_pairs(
    database: Path,
    pairs: Sequence[tuple[str, str]],
    pairs_file: Path,
    num_threads: int,
    seed: int,
) -> int:
    """Match and geometrically verify the given picture pairs; number of verified pairs."""
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = MIN_INLIERS
    verification.ransac.random_seed = seed
    with _stage("feature matching"):
        pycolmap.match_image_pairs(
            database,
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
    return verified_pairs(database)


def match_unverified(
    database: Path, pairs: Sequence[tuple[str, str]], pairs_file: Path, num_threads: int
) -> dict[tuple[str, str], npt.NDArray[np.int64]]:
    """Nearest-neighbour SIFT matches of the given pairs, without geometric verification
    (known poses verify them instead); ``(name_a, name_b) -> (M, 2)`` keypoint indices."""
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.skip_geometric_verification = True
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    with _stage("feature matching"):
        pycolmap.match_image_pairs(
            database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
        )
    return {
        pair: np.asarray(m, dtype=np.int64).reshape(-1, 2)
        for pair, m in _by_pair(database, lambda db: db.read_all_matches())
    }


def _by_pair(
    database: Path, read: Callable[[Any], tuple[list[int], list[Any]]]
) -> list[tuple[tuple[str, str], Any]]:
    """What ``read`` gives per image pair of the database, keyed by the pictures' names."""
    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, values = read(db)
    finally:
        db.close()
    out = []
    for pid, value in zip(ids, values, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        out.append(((names[a], names[b]), value))
    return out


def keypoint_positions(database: Path) -> dict[str, npt.NDArray[np.float64]]:
    """Every picture's keypoint positions (N, 2), COLMAP pixel convention."""
    db = pycolmap.Database.open(database)
    try:
        return {
            im.name: np.asarray(db.read_keypoints(im.image_id), dtype=np.float64)[:, :2]
            for im in db.read_all_images()
        }
    finally:
        db.close()


def read_features(database: Path) -> dict[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.uint8]]]:
    """Every picture's keypoint positions (N, 2; COLMAP pixel convention) and uint8 SIFT
    descriptors (N, 128; COLMAP's L1-root form)."""
    db = pycolmap.Database.open(database)
    try:
        out = {}
        for im in db.read_all_images():
            xy = np.asarray(db.read_keypoints(im.image_id), dtype=np.float64)[:, :2]
            raw = np.asarray(db.read_descriptors(im.image_id).data, dtype=np.uint8)
            desc = raw.reshape(len(xy), -1) if len(xy) else np.zeros((0, 128), dtype=np.uint8)
            out[im.name] = (np.ascontiguousarray(xy), np.ascontiguousarray(desc))
        return out
    finally:
        db.close()


def write_matches(database: Path, matches: Mapping[tuple[str, str], npt.NDArray[np.int64]]) -> None:
    """Store matches found outside COLMAP (the putative ones, as its matcher stores them)."""
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for (a, b), m in matches.items():
            db.write_matches(ids[a], ids[b], np.ascontiguousarray(m, dtype=np.uint32).reshape(-1, 2))
    finally:
        db.close()


def write_verified(database: Path, verified: Mapping[tuple[str, str], npt.NDArray[np.int64]]) -> int:
    """Store matches verified by the known poses as calibrated two-view geometries (the
    correspondences the point triangulator follows); the number with >= MIN_INLIERS."""
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        db.clear_two_view_geometries()
        n = 0
        for (a, b), m in verified.items():
            if len(m) < MIN_INLIERS:
                continue
            geom = pycolmap.TwoViewGeometry()
            geom.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geom.inlier_matches = np.ascontiguousarray(m, dtype=np.uint32)
            db.write_two_view_geometry(ids[a], ids[b], geom)
            n += 1
    finally:
        db.close()
    return n


def verified_pairs(database: Path) -> int:
    """Picture pairs with at least :data:`MIN_INLIERS` verified matches."""
    db = pycolmap.Database.open(database)
    try:
        _, geoms = db.read_two_view_geometries()
    finally:
        db.close()
    return sum(1 for g in geoms if len(g.inlier_matches) >= MIN_INLIERS)


def matched_graph(database: Path) -> list[tuple[str, str, int]]:
    """Verified pairs as ``(name_a, name_b, inliers)``."""
    out = []
    for (a, b), g in _by_pair(database, lambda db: db.read_two_view_geometries()):
        n = len(g.inlier_matches)
        if n >= MIN_INLIERS:
            out.append((a, b, n))
    return out


def triangulate_known(
    database: Path,
    image_dir: Path,
    out_dir: Path,
    cam_from_world: Mapping[str, npt.NDArray[np.float64]],
    num_threads: int,
    seed: int,
    two_view_tracks: bool = False,
    refinements: int = 5,
) -> Path:
    """Known-pose model: points triangulated with every picture's pose held fixed, then
    ``refinements`` rounds of bundle adjustment of the points.

    ``cam_from_world`` maps picture names to 3x4 ``[R | t]`` world-to-camera matrices.
    Writes a COLMAP model to ``out_dir`` and returns it.
    """
    db = pycolmap.Database.open(database)
    try:
        cameras = db.read_all_cameras()
        images = db.read_all_images()
    finally:
        db.close()
    rec = pycolmap.Reconstruction()
    for cam in cameras:
        rec.add_camera_with_trivial_rig(cam)
    for im in sorted(images, key=lambda i: i.image_id):
        if im.frame_id != im.image_id:  # pragma: no cover - COLMAP numbers them alike
            raise ReconstructionError("unexpected database layout: frame ids differ from image ids")
        pose = pycolmap.Rigid3d(np.asarray(cam_from_world[im.name], dtype=np.float64))
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id), pose
        )
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.random_seed = seed
    options.triangulation.ignore_two_view_tracks = not two_view_tracks
    options.ba_global_max_refinements = refinements
    out_dir.mkdir(parents=True, exist_ok=True)
    with _stage("point triangulation"):
        result = pycolmap.triangulate_points(rec, database, image_dir, out_dir, options=options)
    result.write(out_dir)
    return out_dir


def map_free(
    database: Path,
    image_dir: Path,
    out_root: Path,
    mapper: Mapper,
    num_threads: int,
    seed: int,
) -> list[Path]:
    """Free-pose structure from motion; the models it wrote, largest first.

    Intrinsics stay fixed at the recorded ones. COLMAP may split the pictures into several
    models (``out_root/0``, ``out_root/1``, ...) when their match graph is not connected.
    """
    out_root.mkdir(parents=True, exist_ok=True)
    with _stage(f"{mapper} mapping"):
        if mapper == "incremental":
            inc = pycolmap.IncrementalPipelineOptions()
            inc.num_threads = num_threads
            inc.random_seed = seed
            inc.ba_refine_focal_length = False
            inc.ba_refine_principal_point = False
            inc.ba_refine_extra_params = False
            inc.min_model_size = 3
            models = pycolmap.incremental_mapping(database, image_dir, out_root, options=inc)
        else:
            glob = pycolmap.GlobalPipelineOptions()
            glob.num_threads = num_threads
            glob.random_seed = seed
            glob.min_model_size = 3
            ba = glob.mapper.bundle_adjustment
            ba.refine_focal_length = False
            ba.refine_principal_point = False
            ba.refine_extra_params = False
            models = pycolmap.global_mapping(database, image_dir, out_root, options=glob)
    ranked = sorted(models.items(), key=lambda kv: (-kv[1].num_reg_images(), kv[0]))
    # COLMAP may start a later model from pictures an earlier one already holds: keep only
    # models that add pictures
    kept: list[tuple[int, pycolmap.Reconstruction]] = []
    covered: set[str] = set()
    for key, rec in ranked:
        names = {im.name for im in rec.images.values() if im.has_pose}
        if names - covered:
            kept.append((key, rec))
            covered |= names
    ranked = kept
    paths = []
    for rank, (_, rec) in enumerate(ranked):
        path = out_root / f"_model{rank}"
        path.mkdir(parents=True, exist_ok=True)
        rec.write(path)
        paths.append(path)
    # renumber so that out_root/0 is the largest model, as a user expects
    for child in out_root.iterdir():
        if child.is_dir() and child.name.isdigit():
            _rmtree(child)
    final = []
    for rank, path in enumerate(paths):
        target = out_root / str(rank)
        path.rename(target)
        final.append(target)
    return final


def read_model(model_dir: Path, name_index: Mapping[str, int]) -> SparseModel:
    """A COLMAP model as numpy: points, colours, errors, tracks, registered cameras.

    ``name_index`` maps picture names to their index in the caller's input list.
    """
    with _stage("model reading"):
        rec = pycolmap.Reconstruction(model_dir)
    image_index = {iid: name_index[im.name] for iid, im in rec.images.items()}
    n = rec.num_points3D()
    xyz = np.zeros((n, 3))
    rgb = np.zeros((n, 3), dtype=np.uint8)
    err = np.zeros(n)
    tracks: list[npt.NDArray[np.int64]] = []
    for k, p in enumerate(rec.points3D.values()):
        xyz[k] = p.xyz
        rgb[k] = p.color
        err[k] = p.error
        tracks.append(np.array(sorted({image_index[e.image_id] for e in p.track.elements}), dtype=np.int64))
    reg_ids = sorted(rec.reg_image_ids(), key=lambda iid: image_index[iid])
    registered = np.array([image_index[i] for i in reg_ids], dtype=np.int64)
    centers = np.array([rec.image(i).projection_center() for i in reg_ids], dtype=np.float64).reshape(-1, 3)
    stats = ModelStats(
        registered=len(reg_ids),
        points=n,
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()) if n else 0.0,
        mean_track_length=float(rec.compute_mean_track_length()) if n else 0.0,
        observations=int(rec.compute_num_observations()),
    )
    rotations = np.array(
        [np.asarray(rec.image(i).cam_from_world().matrix())[:, :3].T for i in reg_ids], dtype=np.float64
    ).reshape(-1, 3, 3)
    return SparseModel(stats, xyz, rgb, err, tracks, registered, centers, rotations)


def dense(
    model_dir: Path, image_dir: Path, dense_dir: Path, fused_ply: Path
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint8]]:
    """Patch-match stereo and fusion (CUDA only); the fused points and colours.

    Undistorts into ``dense_dir`` (COLMAP workspace layout), runs patch-match stereo with
    geometric consistency and fuses the depth maps into ``fused_ply``.
    """
    if not has_cuda():
        raise ReconstructionError("dense reconstruction needs pycolmap built with CUDA")
    with _stage("dense reconstruction"):
        pycolmap.undistort_images(dense_dir, model_dir, image_dir)
        pycolmap.patch_match_stereo(dense_dir)
        fused = pycolmap.stereo_fusion(fused_ply, dense_dir, output_type="PLY")
    pts = list(fused.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    return xyz, rgb


def read_rgb(path: Path) -> npt.NDArray[np.uint8]:
    """A picture as RGB uint8 (H, W, 3)."""
    bitmap = pycolmap.Bitmap.read(path, as_rgb=True)
    if bitmap is None:
        raise ReconstructionError(f"could not read picture {path}")
    out: npt.NDArray[np.uint8] = np.asarray(bitmap.to_array(), dtype=np.uint8).reshape(
        bitmap.height, bitmap.width, 3
    )
    return out


def _rmtree(path: Path) -> None:
    for child in path.iterdir():
        if child.is_dir():
            _rmtree(child)
        else:
            child.unlink()
    path.rmdir()
