"""The reconstruction pipeline: pictures (+ poses) in, a COLMAP project and a PLY out.

Stages, each timed (``ReconResult.seconds``) and announced through ``on_stage``:

1. ``write``: pictures into ``<out>/images/`` (recorded JPEG bytes as they are);
2. ``extract``: SIFT (OpenCV's by default, :mod:`dmarl.recon.known`, each picture's kept in
   the view store and read back by later rebuilds; or COLMAP's) with the recorded
   intrinsics (one shared PINHOLE camera, fixed);
3. ``match``: the pairs :mod:`dmarl.recon.plan` selects, matched; with known poses the
   matches are verified by the poses (epipolar band, cheirality) instead of RANSAC;
4. ``map``: known poses -> COLMAP's point triangulator (one metric model, poses fixed);
   free poses -> incremental (or global) SfM, each model then aligned to the recorded
   camera centres by a similarity when the pictures hold poses; prior poses (where the
   drones were sent) -> the same SfM, each model aligned to the recorded centres and
   orientations together (:func:`dmarl.recon.scoring.align_to_priors`);
5. ``export``: ``<out>/sparse/0`` (COLMAP model; free runs may add ``sparse/1`` ...) and
   the PLY of the points in the world frame;
6. ``dense`` / ``densify``: patch-match stereo + fusion into ``<out>/dense/fused.ply``
   where pycolmap has CUDA; without CUDA, a model in the world frame (known poses, or the
   largest free-pose model aligned to the recorded poses) is densified on the CPU
   (:mod:`dmarl.recon.mvs`, into ``<out>/dense/cpu_dense.ply``); otherwise the model stays
   sparse and the result says so. The PLY holds the sparse and the dense points.

The output folder is a standard COLMAP project (``database.db``, ``images/``,
``sparse/<k>/``), so COLMAP's GUI opens it as is. Imports: numpy, dmarl.recon (pycolmap only
through dmarl.recon.colmap).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from dmarl.core.geometry import Pose, intrinsics_matrix
from dmarl.errors import ReconstructionError
from dmarl.recon import colmap, guided, known, mvs
from dmarl.recon.data import (
    ImageInput,
    Intrinsics,
    PoseMode,
    ReconOptions,
    ReconResult,
    SparseModel,
)
from dmarl.recon.plan import choose_modes, select_pairs
from dmarl.recon.ply import write_ply
from dmarl.recon.scoring import Similarity, align_to_priors, center_error, residual_error
from dmarl.words import counted

if TYPE_CHECKING:
    from dmarl.world.store import ViewStore

STAGES: tuple[str, ...] = ("write", "extract", "match", "map", "export", "dense", "densify")

MIN_FEATURES = 32
"""A picture with fewer SIFT features than this cannot be matched reliably."""
MIN_OBSERVATIONS = 10
"""A picture counts as registered when at least this many of its features are points of
the model (a known-pose picture that triangulates nothing adds nothing)."""

StageCallback = Callable[[str], None]


def _check_inputs(images: Sequence[ImageInput], intrinsics: Intrinsics) -> None:
    if len(images) < 2:
        raise ReconstructionError(f"a reconstruction needs at least 2 pictures, found {len(images)}")
    names = [im.name for im in images]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ReconstructionError(f"picture names must be unique, {dup!r} appears twice")
    for im in images:
        if "/" in im.name or "\\" in im.name or im.name.startswith("."):
            raise ReconstructionError(f"bad picture name {im.name!r}: expected a plain file name")
        if im.pose is not None and not (
            np.isfinite(im.pose.rotation).all() and np.isfinite(im.pose.translation).all()
        ):
            raise ReconstructionError(
                f"picture {im.name} has a recorded pose that is not finite: the recording is "
                "damaged (dmarl doctor lists its problems)"
            )
        if im.rgb is not None and im.rgb.shape[:2] != (intrinsics.height, intrinsics.width):
            raise ReconstructionError(
                f"picture {im.name} is {im.rgb.shape[1]}x{im.rgb.shape[0]}, expected "
                f"{intrinsics.width}x{intrinsics.height} (the recorded intrinsics)"
            )


class _Timer:
    def __init__(self, on_stage: StageCallback | None) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}
        """Process CPU time per stage (all threads): comparable on a busy machine."""
        self.on_stage = on_stage

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        if self.on_stage is not None:
            self.on_stage(name)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            self.cpu_seconds[name] = self.cpu_seconds.get(name, 0.0) + time.process_time() - c0


def _cam_from_world(im: ImageInput) -> npt.NDArray[np.float64]:
    assert im.pose is not None
    inv = im.pose.inverse()
    return np.hstack([inv.rotation, inv.translation[:, None]])


def reconstruct(
    images: Sequence[ImageInput],
    intrinsics: Intrinsics,
    out_dir: Path,
    options: ReconOptions | None = None,
    ply_path: Path | None = None,
    on_stage: StageCallback | None = None,
    store: ViewStore | Literal["env"] | None = "env",
) -> ReconResult:
    """Rebuild a sparse (and, with CUDA, dense) model from pictures; see the module doc.

    ``out_dir`` is emptied of a previous model and becomes a COLMAP project; the PLY goes to
    ``ply_path`` (default ``out_dir / "points.ply"``). Raises ReconstructionError when the
    pictures cannot make a model (too few, no features, no matches), naming what was found.
    ``store``: where OpenCV SIFT is kept between rebuilds (``"env"``: the view store the
    environment names, ``ViewStore.from_env``; None: none); the model is the same bit for
    bit either way.
    """
    opts = options or ReconOptions()
    _check_inputs(images, intrinsics)
    poses, pair_mode, reason = choose_modes(images, opts)
    opts = replace(opts, poses=poses, pairs=pair_mode)
    if poses == "known" and opts.verify == "poses" and opts.matcher == "guided":
        guided.warm_up()  # numba's first call, on a core SIFT leaves free
    out_dir = Path(out_dir)
    ply = Path(ply_path) if ply_path is not None else out_dir / "points.ply"
    timer = _Timer(on_stage)
    notes: list[str] = []
    index = {im.name: k for k, im in enumerate(images)}

    with colmap.colmap_log(opts.verbose):
        with timer.stage("write"):
            image_dir, database = _fresh_project(out_dir)
            for im in images:
                if im.jpeg is not None:
                    (image_dir / im.name).write_bytes(im.jpeg)
                else:
                    assert im.rgb is not None
                    colmap.write_rgb(im.rgb, image_dir / im.name)
        sift_from_store = 0
        with timer.stage("extract"):
            names = [im.name for im in images]
            if opts.extractor == "opencv":
                sift, sift_from_store = known.opencv_sift(images, opts, _open_store(store, notes), notes)
                keypoints = colmap.write_features(database, image_dir, names, intrinsics, sift)
            else:
                keypoints = colmap.extract_features(
                    database,
                    image_dir,
                    names,
                    intrinsics,
                    opts.max_features,
                    opts.num_threads,
                    opts.peak_threshold,
                )
        usable = [n for n in names if keypoints.get(n, 0) >= MIN_FEATURES]
        if len(usable) < 2:
            raise ReconstructionError(
                f"no usable pictures: {len(names) - len(usable)} of {len(names)} have fewer than "
                f"{MIN_FEATURES} SIFT features (most: {max(keypoints.values(), default=0)}); "
                "expected textured surfaces (is the scene featureless?)"
            )
        if len(usable) < len(names):
            notes.append(
                f"{counted(len(names) - len(usable), 'picture')} with fewer than {MIN_FEATURES} features"
            )
        with timer.stage("match"):
            index_pairs = select_pairs(images, pair_mode, opts, intrinsics)
            ok = set(usable)
            name_pairs = [(names[i], names[j]) for i, j in index_pairs if names[i] in ok and names[j] in ok]
            if poses == "known" and opts.verify == "poses":
                verified = known.match_known(
                    images, intrinsics, database, name_pairs, out_dir / "pairs.txt", opts
                )
            else:
                verified = colmap.match_pairs(
                    database, name_pairs, out_dir / "pairs.txt", opts.num_threads, opts.seed
                )
        if verified == 0:
            raise ReconstructionError(
                f"no picture pair shares enough features: 0 of {len(name_pairs)} pairs verified "
                f"(expected overlapping pictures with at least {colmap.MIN_INLIERS} matches)"
            )
        sparse_root = out_dir / "sparse"
        with timer.stage("map"):
            if poses == "known":
                cfw = {im.name: _cam_from_world(im) for im in images}
                model_dirs = [
                    colmap.triangulate_known(
                        database,
                        image_dir,
                        sparse_root / "0",
                        cfw,
                        opts.num_threads,
                        opts.seed,
                        opts.two_view_tracks,
                        opts.point_refinements,
                    )
                ]
            else:
                model_dirs = colmap.map_free(
                    database, image_dir, sparse_root, opts.mapper, opts.num_threads, opts.seed
                )
        if not model_dirs:
            raise ReconstructionError(
                f"COLMAP's {opts.mapper} mapper made no model from {counted(len(names), 'picture')} "
                f"({counted(verified, 'verified pair')}): too little overlap, or try --poses known"
            )
        with timer.stage("export"):
            models = [colmap.read_model(d, index) for d in model_dirs]
            result = _assemble(images, models, poses, opts)
            if result.points == 0:
                raise ReconstructionError(
                    f"the model has no 3D points ({verified} verified pairs): expected pictures that overlap"
                )
        dense_state, dense_xyz, dense_rgb = _dense(
            opts, poses, images, model_dirs, models, image_dir, out_dir, intrinsics, timer, result
        )
        with timer.stage("export"):
            cloud_xyz = np.concatenate([result.xyz, dense_xyz])
            cloud_rgb = np.concatenate([result.rgb, dense_rgb])
            write_ply(ply, cloud_xyz, cloud_rgb)
        if dense_state == "sparse-only" and opts.dense != "off":
            notes.append(SPARSE_ONLY_NOTE)

    return ReconResult(
        out_dir=str(out_dir),
        model_dir=str(model_dirs[0]),
        ply=str(ply),
        pictures=len(images),
        registered=result.registered,
        points=result.points,
        mean_reprojection_error_px=result.reproj,
        mean_track_length=result.track,
        poses=poses,
        pairs=pair_mode,
        mapper=opts.mapper if poses != "known" else None,
        choice_reason=reason,
        num_pairs=len(name_pairs),
        verified_pairs=verified,
        models=len(models),
        model_sizes=[m.stats.registered for m in models],
        connected=len(models) == 1 and models[0].stats.registered == len(images),
        seconds=timer.seconds,
        cpu_seconds=timer.cpu_seconds,
        dense=dense_state,
        dense_points=len(dense_xyz),
        cloud_points=len(cloud_xyz),
        notes=notes + result.notes,
        xyz=cloud_xyz,
        registered_index=result.registered_index,
        centers=result.centers,
        aligned=result.aligned,
        center_errors=result.center_errors,
        rotations=result.rotations,
        camera_index=result.camera_index,
        sift_from_store=sift_from_store,
    )


def _open_store(store: ViewStore | Literal["env"] | None, notes: list[str]) -> ViewStore | None:
    """The store to keep SIFT in; an unusable one is a note, not an error (a rebuild does
    not need it)."""
    if store != "env":
        return store
    from dmarl.errors import CacheError
    from dmarl.world.store import ViewStore

    try:
        return ViewStore.from_env()
    except CacheError as e:
        notes.append(f"SIFT not kept between rebuilds: {e}")
        return None


def _dense(
    opts: ReconOptions,
    poses: PoseMode,
    images: Sequence[ImageInput],
    model_dirs: list[Path],
    models: list[SparseModel],
    image_dir: Path,
    out_dir: Path,
    intrinsics: Intrinsics,
    timer: _Timer,
    assembled: _Assembled,
) -> tuple[str, npt.NDArray[np.float64], npt.NDArray[np.uint8]]:
    """The dense stage: (state, points, colours) to add to the cloud (see the module doc)."""
    empty = (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8))
    cuda = colmap.has_cuda()
    if opts.dense == "off":
        return ("off", *empty)
    if opts.dense == "cuda" and not cuda:
        raise ReconstructionError(CUDA_MISSING)
    if opts.dense == "cpu" and poses != "known" and assembled.similarity is None:
        raise ReconstructionError(
            "--dense cpu needs a model in the world frame: known poses, or free poses aligned to recorded"
            " ones"
        )
    if cuda and opts.dense in ("auto", "cuda"):
        with timer.stage("dense"):
            xyz, rgb = colmap.dense(
                model_dirs[0], image_dir, out_dir / "dense", out_dir / "dense" / "fused.ply"
            )
        # fused points are in the model's frame: world with known poses, else via the similarity
        if poses == "known":
            return "cuda", xyz, rgb
        return ("cuda", assembled.similarity.apply(xyz), rgb) if assembled.similarity else ("cuda", *empty)
    model = models[0]
    sim = assembled.similarity
    if poses == "known":
        used = list(range(len(images)))
        pose_list = [im.pose for im in images if im.pose is not None]
        sparse_xyz = model.xyz
    elif sim is not None:
        # the largest free-pose model, brought into the world by its similarity
        used = [int(i) for i in model.registered]
        pose_list = [
            Pose(sim.rotation @ r, c) for r, c in zip(model.rotations, sim.apply(model.centers), strict=True)
        ]
        sparse_xyz = sim.apply(model.xyz)
    else:
        return ("sparse-only", *empty)
    position = {img: n for n, img in enumerate(used)}
    tracks = [
        np.array([position[int(i)] for i in t if int(i) in position], dtype=np.int64)
        for t in model.track_images
    ]
    with timer.stage("densify"):
        rgbs = [colmap.read_rgb(image_dir / images[i].name) for i in used]
        grays = [(rgb.astype(np.float32) @ _GREY).astype(np.float32) for rgb in rgbs]
        k = intrinsics_matrix(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        threads = opts.num_threads if opts.num_threads > 0 else (os.cpu_count() or 1)
        dopts = mvs.DensifyOptions(stride=opts.densify_stride)
        xyz, rgb = mvs.densify(grays, rgbs, pose_list, k, sparse_xyz, tracks, opts=dopts, threads=threads)
        (out_dir / "dense").mkdir(exist_ok=True)
        write_ply(out_dir / "dense" / "cpu_dense.ply", xyz, rgb)
    return "cpu", xyz, rgb


_GREY = np.array([0.299, 0.587, 0.114], dtype=np.float32)

SPARSE_ONLY_NOTE = (
    "pycolmap has no CUDA here: only the sparse model is built (dense patch-match stereo needs CUDA; "
    "the CPU densifier needs a model in the world frame)"
)


CUDA_MISSING = "--dense cuda: this pycolmap has no CUDA (use --dense auto, cpu or off)"


def clear_project(out_dir: Path) -> None:
    """Take the COLMAP parts of a previous model out of ``out_dir`` (database, pairs,
    images, sparse, dense); other files there are left alone."""
    for sub in ("images", "sparse", "dense"):
        if (out_dir / sub).exists():
            shutil.rmtree(out_dir / sub)
    for f in ("database.db", "database.db-shm", "database.db-wal", "pairs.txt"):
        (out_dir / f).unlink(missing_ok=True)


def _fresh_project(out_dir: Path) -> tuple[Path, Path]:
    """Empty the COLMAP parts of ``out_dir`` (database, images, sparse, dense)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    clear_project(out_dir)
    (out_dir / "images").mkdir()
    return out_dir / "images", out_dir / "database.db"


class _Assembled:
    def __init__(self) -> None:
        self.xyz = np.zeros((0, 3))
        self.rgb = np.zeros((0, 3), dtype=np.uint8)
        self.registered = 0
        self.points = 0
        self.reproj = 0.0
        self.track = 0.0
        self.registered_index = np.zeros(0, dtype=np.int64)
        self.centers = np.zeros((0, 3))
        self.rotations = np.zeros((0, 3, 3))
        self.camera_index = np.zeros(0, dtype=np.int64)
        self.aligned = True
        self.notes: list[str] = []
        self.center_errors: list[dict[str, Any]] = []
        self.similarity: Similarity | None = None
        """World-from-model similarity of the largest free-pose model (None if unaligned)."""


def _assemble(
    images: Sequence[ImageInput], models: list[SparseModel], poses: PoseMode, opts: ReconOptions
) -> _Assembled:
    """Merge the models into one world-frame cloud (free-pose models aligned to the
    recorded camera centres, prior-pose models to the recorded centres and orientations;
    if one cannot be aligned, only the largest model is kept)."""
    out = _Assembled()
    placed: list[tuple[SparseModel, npt.NDArray[np.float64], npt.NDArray[np.float64]]] = []
    turned: list[npt.NDArray[np.float64]] = []
    for k, m in enumerate(models):
        if poses == "known":
            placed.append((m, m.xyz, m.centers))
            turned.append(m.rotations)
            continue
        true = [images[i].pose for i in m.registered]
        sim = None
        if len(true) >= 3 and all(p is not None for p in true):
            recorded = np.array([p.translation for p in true if p is not None])
            try:
                err, sim = center_error(m.centers, recorded)
                if poses == "prior":
                    sim = align_to_priors(
                        m.centers,
                        m.rotations,
                        recorded,
                        np.array([p.rotation for p in true if p is not None]),
                        opts.prior_position_sigma_m,
                        np.radians(opts.prior_rotation_sigma_deg),
                    )
                    err = residual_error(sim, m.centers, recorded)
                out.center_errors.append({"model": k, **err.to_dict()})
            except ValueError:
                sim = None
        if sim is not None:
            placed.append((m, sim.apply(m.xyz), sim.apply(m.centers)))
            turned.append(np.einsum("ij,njk->nik", sim.rotation, m.rotations))
            if k == 0:
                out.similarity = sim
        elif k == 0:
            out.aligned = False
            placed.append((m, m.xyz, m.centers))
            turned.append(m.rotations)
        else:
            out.notes.append(f"model {k} could not be aligned to the recorded poses: left out of the PLY")
    if not out.aligned and len(placed) > 1:
        out.notes.append("the largest model could not be aligned to recorded poses: the PLY holds it alone")
        placed = placed[:1]
    n_obs = np.zeros(len(images), dtype=np.int64)
    for m, _, _ in placed:
        for t in m.track_images:
            n_obs[t] += 1
    out.xyz = np.concatenate([x for _, x, _ in placed])
    out.rgb = np.concatenate([m.rgb for m, _, _ in placed])
    out.centers = np.concatenate([c for _, _, c in placed])
    out.rotations = np.concatenate(turned[: len(placed)]).reshape(-1, 3, 3)
    out.camera_index = np.concatenate([m.registered for m, _, _ in placed]).astype(np.int64)
    out.points = len(out.xyz)
    point_err = np.concatenate([m.error_px for m, _, _ in placed])
    out.reproj = float(point_err.mean()) if len(point_err) else 0.0
    lengths = [len(t) for m, _, _ in placed for t in m.track_images]
    out.track = float(np.mean(lengths)) if lengths else 0.0
    reg = np.concatenate([m.registered for m, _, _ in placed])
    out.registered_index = np.unique(reg[n_obs[reg] >= MIN_OBSERVATIONS])
    out.registered = len(out.registered_index)
    if len(models) > 1:
        out.notes.append(
            f"free-pose SfM split the pictures into {len(models)} models "
            f"({', '.join(str(m.stats.registered) for m in models)} pictures)"
        )
    return out
