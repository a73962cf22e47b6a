"""From a recording to a scored model: the pictures it holds, the rebuild, the files beside it.

``load_pictures`` reads a recording's ``Capture`` events (through the reader of
:mod:`dmarl.log.mcap_io`, never raw MCAP) into pipeline inputs; byte-identical pictures (a
simulated drone revisiting a cell shows a cached render again) are used once.
``rebuild_recording`` refuses a recording the doctor rejects (``require_sound``: a
RecordingError, one line naming ``dmarl recover``, before anything is written), runs
:func:`dmarl.recon.pipeline.reconstruct`, scores simulated recordings against the true scene
(:mod:`dmarl.recon.truth`) and stores the outputs beside the recording:

- ``<stem>.colmap/``: the COLMAP project (``database.db``, ``images/``, ``sparse/0/``,
  ``dense/`` with CUDA);
- ``<stem>.ply``: the point cloud in world metres (what ``dmarl view`` shows);
- ``<stem>.recon.json``: the summary, scores and the source's fingerprint (size, mtime,
  SHA-256) and options, which ``--all`` uses to skip up-to-date models.

A rebuild takes the old model away (the summary first) before it builds, and writes the
summary last: one that fails or is stopped leaves no old PLY or summary behind.

Imports: numpy, dmarl (config, log reader, the doctor's verdict, world, recon).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from dmarl import __version__
from dmarl.config import MissionConfig, from_recorded_dict
from dmarl.errors import ConfigError, ReconstructionError
from dmarl.recon.data import ImageInput, Intrinsics, ReconOptions, ReconResult
from dmarl.words import counted

if TYPE_CHECKING:
    from dmarl.log.mcap_io import Recording
    from dmarl.world.store import ViewStore

DEFAULT_TAU_M = 0.02
"""Distance threshold of the F-score, metres (2 cm)."""
SUMMARY_VERSION = 2
"""Version of the ``.recon.json`` layout."""
SOUND_SUMMARY_VERSION = 2
"""From this version a summary is written only for a recording the doctor finds sound
(version 1 was written for cut-off and damaged recordings too)."""
_FACE_CODE = {"+x": "px", "-x": "mx", "+y": "py", "-y": "my"}


@dataclass
class RecordingPictures:
    """The pictures of one recording, ready for the pipeline."""

    images: list[ImageInput]
    intrinsics: Intrinsics
    config: MissionConfig | None
    """The mission config written in the recording (None if it cannot be read back)."""
    captures: int
    """Capture events in the recording (>= len(images): duplicates are used once)."""
    simulated: bool
    """Every drone flew the simulator link: the true scene is known and the model is scored."""
    commanded: bool = False
    """The logged poses are where the drones were sent, not measured: some drone flew a
    link other than the simulator, or the simulator logged commanded poses
    (``scene.log_commanded_pose``). The automatic pose mode then refines them (``prior``)."""


@dataclass(frozen=True)
class Outputs:
    """Where a recording's model goes (see the module doc)."""

    project: Path
    ply: Path
    summary: Path

    @staticmethod
    def beside(recording: Path, out_dir: Path | None = None) -> Outputs:
        base = (out_dir if out_dir is not None else recording.parent) / recording.stem
        return Outputs(
            project=base.with_name(base.name + ".colmap"),
            ply=base.with_name(base.name + ".ply"),
            summary=base.with_name(base.name + ".recon.json"),
        )


def picture_name(index: int, drone: str, face: str, row: int, col: int) -> str:
    """File name of a recorded picture in the model: ``0007_drone_1_py_r2c0.jpg``."""
    return f"{index:04d}_{drone}_{_FACE_CODE.get(face, 'na')}_r{row}c{col}.jpg"


def load_pictures(path: Path) -> RecordingPictures:
    """The distinct pictures of a recording with their poses, cells and intrinsics."""
    from dmarl.log.mcap_io import open_recording

    return pictures_of(open_recording(path))


def pictures_of(rec: Recording) -> RecordingPictures:
    """``load_pictures`` of a recording already open."""
    from dmarl.log.events import Capture

    path = rec.path
    config = _config_of(rec.metadata)
    images: list[ImageInput] = []
    # the face plane lies standoff_m away horizontally; the camera looks tilt_deg below that
    depth_m = (
        None if config is None else config.camera.standoff_m / math.cos(math.radians(config.camera.tilt_deg))
    )
    commanded = config is not None and (
        any(d.link != "sim" for d in config.drones) or config.scene.log_commanded_pose
    )
    seen: set[bytes] = set()
    intrinsics: Intrinsics | None = None
    captures = 0
    events = 0
    for event in rec.events():
        events += 1
        if not isinstance(event, Capture):
            continue
        captures += 1
        k = Intrinsics(event.width, event.height, event.fx, event.fy, event.cx, event.cy)
        if intrinsics is None:
            intrinsics = k
        elif k != intrinsics:
            raise ReconstructionError(
                f"{path}: pictures with different intrinsics ({intrinsics} and {k}): "
                "expected one camera for the whole recording"
            )
        digest = hashlib.sha256(event.jpeg).digest()
        if digest in seen:
            continue
        seen.add(digest)
        images.append(
            ImageInput(
                name=picture_name(len(images), event.drone, event.face, event.row, event.col),
                jpeg=event.jpeg,
                pose=event.pose,
                face=event.face,
                cell=(event.row, event.col),
                drone=event.drone,
                t_ns=event.t_ns,
                depth_m=depth_m,
                variant=event.variant,
                pose_is_prior=commanded,
            )
        )
    if intrinsics is None:
        state = "" if rec.complete else " (the recording was cut short)"
        raise ReconstructionError(
            f"{path} holds no pictures (0 Capture events among {counted(events, 'event')}{state}): "
            "nothing to reconstruct; record a mission with `dmarl fly`"
        )
    if len(images) < 2:
        raise ReconstructionError(
            f"no usable pictures in {path}: its {counted(captures, 'capture')} hold "
            f"{counted(len(images), 'distinct picture')}, "
            "so nothing can be triangulated (a featureless scene looks the same from everywhere); "
            "expected pictures of textured surfaces from several viewpoints"
        )
    simulated = config is not None and all(d.link == "sim" for d in config.drones)
    return RecordingPictures(images, intrinsics, config, captures, simulated, commanded)


def _config_of(metadata: dict[str, str]) -> MissionConfig | None:
    raw = metadata.get("config_json", "")
    if not raw:
        return None
    try:
        return from_recorded_dict(json.loads(raw))
    except (json.JSONDecodeError, ConfigError):
        return None


def fingerprint(path: Path) -> dict[str, Any]:
    """Size, modification time and SHA-256 of a file (what ``--all`` compares)."""
    st = path.stat()
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": h.hexdigest()}


def built_from(recording: Path, summary: Path) -> bool | None:
    """Whether the model whose summary is ``summary`` was built from ``recording`` as it is
    now (its size, then its modification time, else its SHA-256); None without a readable
    summary naming its source."""
    try:
        src = json.loads(summary.read_text(encoding="utf-8")).get("source")
    except (OSError, ValueError, AttributeError):  # ValueError: not JSON, or not UTF-8 text
        return None
    if not isinstance(src, dict):
        return None
    st = recording.stat()
    if src.get("size") != st.st_size:
        return False
    if src.get("mtime_ns") == st.st_mtime_ns:
        return True
    return bool(src.get("sha256") == fingerprint(recording)["sha256"])


def options_key(options: ReconOptions, tau_m: float) -> dict[str, Any]:
    """The options that change a model or its score (verbosity does not)."""
    d = asdict(options)
    d.pop("verbose", None)
    d.pop("num_threads", None)
    d["tau_m"] = tau_m
    return d


def rebuild_recording(
    path: Path,
    out_dir: Path | None = None,
    options: ReconOptions | None = None,
    tau_m: float = DEFAULT_TAU_M,
    on_stage: Callable[[str], None] | None = None,
    store: ViewStore | Literal["env"] | None = "env",
) -> dict[str, Any]:
    """Rebuild a recording's model beside it (or in ``out_dir``); the summary as written.
    ``store``: where the pictures' SIFT is kept between rebuilds (``reconstruct``'s)."""
    from dmarl.replay.doctor import require_sound

    opts = options or ReconOptions()
    if not (math.isfinite(tau_m) and tau_m > 0):
        raise ReconstructionError(f"bad --tau {tau_m}: expected a positive, finite distance in metres")
    if opts.dense == "cuda":  # refused before the work, and before the old model is taken away
        from dmarl.recon.colmap import has_cuda
        from dmarl.recon.pipeline import CUDA_MISSING

        if not has_cuda():
            raise ReconstructionError(CUDA_MISSING)
    path = Path(path)
    t0 = time.perf_counter()
    if on_stage is not None:
        on_stage("read")
    # a recording the doctor rejects (cut off, damaged) is refused in its one line, before
    # anything is written: the model of an earlier rebuild stays as it was
    rec = require_sound(path)
    source = fingerprint(path)
    pics = pictures_of(rec)
    read_s = time.perf_counter() - t0
    outputs = Outputs.beside(path, out_dir)
    with _only_writer(outputs):
        return _rebuild(path, pics, outputs, opts, tau_m, on_stage, store, source, t0, read_s)


@contextlib.contextmanager
def _only_writer(outputs: Outputs) -> Iterator[None]:
    """Hold the model's folder for this rebuild alone (an advisory lock on the folder itself:
    two rebuilds into one place broke each other's database), and take its summary away
    first: a rebuild stopped midway leaves no summary, so ``--all`` never calls a half-rebuilt
    model up to date. Then the rest of the old model (``_take_away``): a rebuild that fails
    or is stopped leaves none of it, so ``dmarl view`` never shows the old PLY as this one's."""
    try:
        outputs.project.mkdir(parents=True, exist_ok=True)
        fd = os.open(outputs.project, os.O_RDONLY)
    except OSError as e:
        project = outputs.project
        blocker = next((a for a in (project, *project.parents) if a.exists() and not a.is_dir()), None)
        if blocker is not None:  # "File exists" / "Not a directory" said nothing of what to do
            raise ReconstructionError(
                f"cannot write the model folder {project}: {blocker} is a file, not a folder: "
                "move it away, or give --out another folder"
            ) from None
        raise ReconstructionError(
            f"cannot write the model folder {project}: {e.strerror}; give --out another folder"
        ) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ReconstructionError(
                f"another dmarl reconstruct is writing {outputs.project}: wait for it to finish, "
                "or give --out another folder"
            ) from None
        _take_away(outputs)
        yield
    finally:
        os.close(fd)  # releases the lock


def _take_away(outputs: Outputs) -> None:
    """The old model, summary first: then the PLY, what a killed rebuild left half-written
    and the COLMAP parts (``dmarl.recon.pipeline.clear_project``)."""
    from dmarl.recon.pipeline import clear_project

    try:
        outputs.summary.unlink(missing_ok=True)
        for f in (outputs.ply, *(p.with_name(p.name + ".tmp") for p in (outputs.ply, outputs.summary))):
            f.unlink(missing_ok=True)
        clear_project(outputs.project)
    except OSError as e:
        raise ReconstructionError(
            f"cannot take the old model away ({e.filename}: {e.strerror}): remove it, or give --out "
            "another folder"
        ) from None


def _rebuild(
    path: Path,
    pics: RecordingPictures,
    outputs: Outputs,
    opts: ReconOptions,
    tau_m: float,
    on_stage: Callable[[str], None] | None,
    store: ViewStore | Literal["env"] | None,
    source: dict[str, Any] | None,
    t0: float,
    read_s: float,
) -> dict[str, Any]:
    result = _run(pics, outputs, opts, on_stage, store)
    result.seconds = {"read": read_s, **result.seconds}
    summary: dict[str, Any] = {
        "summary_version": SUMMARY_VERSION,
        "recording": str(path),
        "source": source,
        "options": options_key(opts, tau_m),
        "dmarl_version": __version__,
        "captures": pics.captures,
        **result.summary(),
        "simulated": pics.simulated,
        "fscore": None,
        "completeness": None,
        "precision": None,
        "accuracy_m": None,
        "score": None,
    }
    if pics.simulated and pics.config is not None:
        if on_stage is not None:
            on_stage("score")
        ts = time.perf_counter()
        score = score_result(pics, result, tau_m)
        summary["seconds"]["score"] = round(time.perf_counter() - ts, 3)
        summary.update(score)
    summary["seconds"]["total"] = round(time.perf_counter() - t0, 3)
    summary["ply"] = str(outputs.ply)
    summary["project"] = str(outputs.project)
    tmp = outputs.summary.with_name(outputs.summary.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, outputs.summary)
    return summary


def _run(
    pics: RecordingPictures,
    outputs: Outputs,
    opts: ReconOptions,
    on_stage: Callable[[str], None] | None,
    store: ViewStore | Literal["env"] | None = "env",
) -> ReconResult:
    from dmarl.recon.pipeline import reconstruct

    return reconstruct(
        pics.images,
        pics.intrinsics,
        outputs.project,
        opts,
        ply_path=outputs.ply,
        on_stage=on_stage,
        store=store,
    )


def score_result(pics: RecordingPictures, result: ReconResult, tau_m: float) -> dict[str, Any]:
    """Scores of a model of a simulated recording (JSON-ready; see dmarl.recon.truth)."""
    from dmarl.recon import truth
    from dmarl.world.scene import build_scene

    assert pics.config is not None
    scene = build_scene(pics.config)
    poses = truth.true_poses(pics.config, pics.images, scene)
    ref = truth.seen_reference(scene, poses, pics.intrinsics, truth.sample_spacing(tau_m))
    faces = sorted({im.face for im in pics.images if im.face})
    out: dict[str, Any] = {}
    if result.aligned:
        cs = truth.score_against_scene(scene, result.xyz, ref, tau_m, faces).to_dict()
        out = {k: cs[k] for k in ("fscore", "completeness", "precision", "accuracy_m")}
        out["score"] = cs
    else:
        out["score"] = None
        out["score_note"] = "the model could not be aligned to the world: not scored"
    if result.poses != "known":
        # the pipeline aligned each model to the recorded centres (the true ones, unless the
        # recording logs commanded poses)
        out["camera_center_error"] = result.center_errors
    out.update(pose_scores(pics, result, poses))
    return out


def pose_scores(pics: RecordingPictures, result: ReconResult, true: list[Any]) -> dict[str, Any]:
    """The model's camera poses (world frame) and the logged ones against the simulator's
    true poses (``pose_error``, ``logged_pose_error``; see dmarl.recon.scoring.pose_error)."""
    import numpy as np

    from dmarl.recon.scoring import pose_error

    idx = [int(i) for i in result.camera_index]
    model = pose_error(
        result.centers,
        result.rotations,
        np.array([true[i].translation for i in idx]).reshape(-1, 3),
        np.array([true[i].rotation for i in idx]).reshape(-1, 3, 3),
    )
    logged = [(im.pose, t) for im, t in zip(pics.images, true, strict=True) if im.pose is not None]
    recorded = pose_error(
        np.array([p.translation for p, _ in logged]).reshape(-1, 3),
        np.array([p.rotation for p, _ in logged]).reshape(-1, 3, 3),
        np.array([t.translation for _, t in logged]).reshape(-1, 3),
        np.array([t.rotation for _, t in logged]).reshape(-1, 3, 3),
    )
    return {"pose_error": model.to_dict(), "logged_pose_error": recorded.to_dict()}
