"""Review a recording in Rerun: the only module of dmarl that imports ``rerun``.

``write_rrd(recording, out)`` writes an .rrd headless; ``spawn_viewer(recording)`` opens the
native viewer; :class:`LiveStream` feeds a viewer event by event at a multiple of real time
(``dmarl replay --rate``). All of them fold the events (:mod:`dmarl.replay.fold`) and log,
per event, what the fold knows. What is logged (entity paths):

- ``world`` (static, right-handed, Z up, metres): ``world/scene/boxes`` the true boxes and
  ``world/scene/ground`` the ground of a simulated recording; ``world/reconstruction`` the
  reconstruction's point cloud when ``<recording stem>.ply`` lies beside the recording.
- ``world/<drone>/camera``: the camera pose (``Transform3D``, camera-to-world) and under it
  ``.../image`` a ``Pinhole`` (OpenCV camera axes: X right, Y down, Z forward = RDF) with
  the latest picture and its ORB keypoints (green: new to the database, orange: seen).
- ``world/<drone>/trajectory``: the camera centres of the episode so far.
- ``world/cells/<plus|minus>_<axis>``: the face's viewpoint grid, one thin box per cell at the viewpoint,
  coloured by visit count (see :func:`visit_colors`).
- ``visits/<drone>``: the same counts as a 2D heatmap, one pixel per cell, with labels.
- ``metrics/{reward,return,new_features}/<drone>`` and ``metrics/database_size``.
- ``events``: episode starts and ends, faults (a text log).

Timelines: ``step`` (the mission-wide step, monotone across episodes) and ``log_time`` (the
recording's log time: a duration since the mission clock's zero for simulated recordings, a
timestamp for wall-clock ones). Rerun's own wall-clock timelines are turned off so the two
are the only ones. The default blueprint lays these out (see :func:`blueprint`).

Imports: numpy, rerun, dmarl.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from dmarl.config import MissionConfig
from dmarl.errors import ConfigError, DmarlError, RecordingError
from dmarl.log import events as ev
from dmarl.replay.fold import MissionFold, StepOutcome
from dmarl.words import counted

APP_ID = "dmarl"
STEP_TIMELINE = "step"
TIME_TIMELINE = "log_time"
EPOCH_NS_THRESHOLD = 10**18
"""Log times at or above this (2001-09-09 as Unix nanoseconds) are wall-clock timestamps;
below, they are a mission clock starting near zero (simulation) and logged as durations."""
IMAGE_PLANE_M = 0.35
"""Distance of the drawn image plane from the camera centre, metres (frustum size)."""
CELL_THICKNESS_M = 0.02
"""Thickness of a drawn grid cell along the face normal, metres."""
CELL_FILL = 0.9
"""Share of the cell pitch a drawn cell covers (leaves a gap between neighbours)."""
KEYPOINT_NEW = (40, 220, 90, 255)
KEYPOINT_SEEN = (255, 150, 30, 255)
DRONE_COLORS = (
    (230, 80, 60),
    (60, 140, 230),
    (240, 190, 40),
    (160, 90, 220),
    (60, 190, 170),
    (220, 110, 180),
)
BOX_COLOR = (196, 164, 132, 255)
GROUND_COLOR = (120, 130, 110, 255)


# ----------------------------------------------------------------------------- pure helpers


VISIT_RAMP = np.array(
    [[255, 255, 204], [161, 218, 180], [65, 182, 196], [44, 127, 184], [37, 52, 148]], float
)
"""Colours of 1 .. max_visit visits (ColorBrewer YlGnBu): never grey, so no count looks unvisited."""


def visit_colors(counts: npt.ArrayLike, max_visit: int) -> npt.NDArray[np.uint8]:
    """RGBA colour of each visit count: dark grey for 0, pale yellow through green to deep
    blue for 1..max_visit, red beyond max_visit (the -1 reward case). Shape: counts + (4,)."""
    c = np.asarray(counts, dtype=np.int64)
    out = np.empty((*c.shape, 4), dtype=np.uint8)
    # sqrt: the first revisits, the common case, get most of the colour range
    t = np.sqrt(np.clip((c - 1) / max(1, max_visit - 1), 0.0, 1.0)) * (len(VISIT_RAMP) - 1)
    k = np.minimum(np.floor(t).astype(np.int64), len(VISIT_RAMP) - 2)
    f = (t - k)[..., None]
    out[..., :3] = np.round(VISIT_RAMP[k] * (1 - f) + VISIT_RAMP[k + 1] * f).astype(np.uint8)
    out[..., 3] = 220
    out[c == 0] = (80, 80, 80, 120)
    out[c > max_visit] = (215, 25, 28, 230)
    return out


def read_ply_points(path: Path) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8] | None]:
    """Vertices (N, 3) and colours (N, 3) or None of a PLY point cloud (ascii or binary).

    Reads the ``vertex`` element's x, y, z and, when present, red, green, blue (uchar);
    other elements and properties are skipped. RecordingError when the file is not a PLY
    point cloud this reader understands.
    """
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise RecordingError(f"{path} is not a PLY file (expected a 'ply' header ending in 'end_header')")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    line_end = data.find(b"\n", end)
    if line_end < 0:  # cut right after its header (was a ValueError traceback)
        raise RecordingError(f"{path}: the PLY file ends at its header, holding no vertices")
    body = data[line_end + 1 :]
    fmt = ""
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    try:  # a damaged header line ("element vertex abc") was a ValueError traceback
        for line in header:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property" and elements:
                if parts[1] == "list" and elements[-1][0] == "vertex":
                    raise RecordingError(f"{path}: list properties of vertices are not supported")
                if parts[1] != "list":
                    elements[-1][2].append((parts[2], parts[1]))
    except (ValueError, IndexError):
        raise RecordingError(f"{path}: unreadable PLY header line {line.strip()!r}") from None
    types = {
        "char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2", "ushort": "u2",
        "int16": "i2", "uint16": "u2", "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4",
        "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    }  # fmt: skip
    if not elements or elements[0][0] != "vertex":
        raise RecordingError(f"{path}: expected the 'vertex' element first")
    _, n, props = elements[0]
    try:
        if fmt == "ascii":
            rows = body.decode("ascii").split("\n")[:n]
            table = np.array([[float(x) for x in r.split()[: len(props)]] for r in rows], dtype=np.float64)
            cols = {name: table[:, i] for i, (name, _) in enumerate(props)}
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            order = "<" if fmt == "binary_little_endian" else ">"
            dtype = np.dtype([(name, order + types[t]) for name, t in props])
            arr = np.frombuffer(body, dtype=dtype, count=n)
            cols = {name: arr[name] for name, _ in props}
        else:
            raise RecordingError(f"{path}: unknown PLY format {fmt!r}")
        xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
    except (KeyError, ValueError, IndexError) as e:
        raise RecordingError(f"{path}: unreadable PLY vertices ({e})") from None
    rgb = None
    if all(k in cols for k in ("red", "green", "blue")):
        rgb = np.stack([cols["red"], cols["green"], cols["blue"]], axis=1).astype(np.uint8)
    return xyz, rgb


def cells_entity(face: str) -> str:
    """Entity path of a face's grid of cells (``+x`` -> ``world/cells/plus_x``: Rerun
    would escape a '+' in a path)."""
    return "world/cells/" + face.replace("+", "plus_").replace("-", "minus_")


def cloud_path(recording: Path) -> Path:
    """Where the reconstruction of a recording leaves its point cloud."""
    return recording.with_suffix(".ply")


def overview_eye(cfg: MissionConfig) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(eye position, look target) of the 3D view: above and in front of the faces flown,
    far enough back to see the object and every drone's grid."""
    centers = np.array([b.center for b in cfg.scene.boxes], dtype=np.float64)
    sizes = np.array([b.size for b in cfg.scene.boxes], dtype=np.float64)
    lo, hi = (centers - sizes / 2).min(axis=0), (centers + sizes / 2).max(axis=0)
    target = (lo + hi) / 2
    direction = np.sum([_NORMALS[d.face] for d in cfg.drones], axis=0)
    if np.linalg.norm(direction) < 1e-9:
        direction = np.array([1.0, 1.0, 0.0])
    direction = direction / np.linalg.norm(direction)
    reach = (
        float(np.linalg.norm(hi - lo))
        + cfg.camera.standoff_m
        + max(cfg.grid.rows, cfg.grid.cols) * cfg.grid.cell_m
    )
    eye = target + direction * 1.1 * reach + np.array([0.0, 0.0, 0.7 * reach])
    return eye, target


def blueprint(agents: Iterable[str], cfg: MissionConfig | None = None) -> rrb.Blueprint:
    """The default layout: the 3D mission view and metrics on the left; per drone, its
    latest picture and visit heatmap on the right; the time panel on the step timeline."""
    agents = list(agents)
    eye = None
    if cfg is not None:
        position, target = overview_eye(cfg)
        eye = rrb.EyeControls3D(position=position, look_target=target, eye_up=[0.0, 0.0, 1.0])
    per_drone = [
        rrb.Horizontal(
            rrb.Spatial2DView(origin=f"world/{d}/camera/image", name=f"{d} picture"),
            rrb.Spatial2DView(origin=f"visits/{d}", name=f"{d} visits"),
            column_shares=[3, 2],
        )
        for d in agents
    ]
    metrics = rrb.Horizontal(
        rrb.TimeSeriesView(origin="metrics/reward", name="reward"),
        rrb.TimeSeriesView(origin="metrics/return", name="return"),
        rrb.TimeSeriesView(origin="metrics/new_features", name="new features"),
        rrb.TimeSeriesView(origin="metrics/database_size", name="database size"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="mission 3D", eye_controls=eye),
                metrics,
                row_shares=[3, 1.3],
            ),
            rrb.Vertical(*per_drone, rrb.TextLogView(origin="events", name="events")),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=STEP_TIMELINE),
        collapse_panels=True,
    )


# ----------------------------------------------------------------------------- logging


@dataclass
class _DroneView:
    face: str
    color: tuple[int, int, int]
    trail: list[list[float]] = field(default_factory=list)
    origin: tuple[tuple[int, int], npt.NDArray[np.float64]] | None = None
    """(cell, camera centre) of the drone's first picture: anchors its grid of cells."""


_NORMALS = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0)}


class MissionLogger:
    """Logs a folded recording to a Rerun recording stream, event by event."""

    def __init__(
        self,
        stream: rr.RecordingStream,
        cfg: MissionConfig,
        links: tuple[str, ...],
        cloud: tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8] | None] | None = None,
    ) -> None:
        self.rr = stream
        self.cfg = cfg
        self.simulated = bool(links) and all(k == "sim" for k in links)
        self.cloud = cloud
        self.drones = {
            d.name: _DroneView(d.face, DRONE_COLORS[i % len(DRONE_COLORS)]) for i, d in enumerate(cfg.drones)
        }
        self.logged = 0

    # -- static ------------------------------------------------------------------------

    def log_static(self, metadata: dict[str, str]) -> None:
        r = self.rr
        r.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        sc = self.cfg.scene
        if self.simulated:
            r.log(
                "world/scene/boxes",
                rr.Boxes3D(
                    centers=[b.center for b in sc.boxes],
                    sizes=[b.size for b in sc.boxes],
                    colors=[BOX_COLOR] * len(sc.boxes),
                    fill_mode="solid",
                    labels=[f"box {i}" for i in range(len(sc.boxes))],
                    show_labels=False,
                ),
                static=True,
            )
            # The ground is drawn around the object only (the full textured ground is large).
            reach = max(
                max(abs(c) + s / 2 for c, s in zip(b.center[:2], b.size[:2], strict=True)) for b in sc.boxes
            )
            g = min(sc.ground_size_m, 2 * (reach + self.cfg.camera.standoff_m + 1.0))
            r.log(
                "world/scene/ground",
                rr.Boxes3D(
                    centers=[(0.0, 0.0, -0.005)],
                    sizes=[(g, g, 0.01)],
                    colors=[GROUND_COLOR],
                    fill_mode="solid",
                ),
                static=True,
            )
        if self.cloud is not None:
            xyz, rgb = self.cloud
            r.log("world/reconstruction", rr.Points3D(xyz, colors=rgb, radii=0.005), static=True)
        for name, d in self.drones.items():
            for kind in ("reward", "return", "new_features"):
                r.log(f"metrics/{kind}/{name}", rr.SeriesLines(colors=[d.color], names=[name]), static=True)
            r.log(
                f"world/{name}/camera/image/keypoints",
                rr.Points2D(np.zeros((0, 2)), radii=1.5),
                static=True,
            )
        r.log("metrics/database_size", rr.SeriesLines(colors=[(90, 90, 90)], names=["database"]), static=True)
        summary = {k: v for k, v in metadata.items() if k != "config_json"}
        r.log(
            "recording",
            rr.TextDocument(
                "```json\n" + json.dumps(summary, indent=2, sort_keys=True) + "\n```",
                media_type="text/markdown",
            ),
            static=True,
        )

    # -- per event ---------------------------------------------------------------------

    def _time(self, step: int, t_ns: int) -> None:
        self.rr.set_time(STEP_TIMELINE, sequence=step)
        if t_ns >= EPOCH_NS_THRESHOLD:
            self.rr.set_time(TIME_TIMELINE, timestamp=np.datetime64(t_ns, "ns"))
        else:
            self.rr.set_time(TIME_TIMELINE, duration=np.timedelta64(t_ns, "ns"))

    def on_event(self, event: ev.Event, outcomes: list[StepOutcome], fold: MissionFold) -> None:
        """Log one event (after ``fold.apply(event)`` returned ``outcomes``)."""
        self.logged += 1
        for o in outcomes:
            self.log_step(o)
        if isinstance(event, ev.Capture):
            self._time(fold.timeline_step(event.step), event.t_ns)
            self._capture(event)
        elif isinstance(event, ev.VisitGrid):
            self._time(fold.timeline_step(event.step), event.t_ns)
            self._visits(
                event.drone, np.asarray(event.counts, dtype=np.int64).reshape(event.rows, event.cols)
            )
        elif isinstance(event, ev.EpisodeStart):
            self._time(fold.timeline_step(0), event.t_ns)
            for d in self.drones.values():
                d.trail.clear()
            self.rr.log("events", rr.TextLog(f"episode {event.episode} starts", level="INFO"))
        elif isinstance(event, ev.EpisodeEnd):
            self._time(fold.mission_step, event.t_ns)
            rets = ", ".join(f"{d} {r:.3f}" for d, r in zip(event.drones, event.returns, strict=False))
            self.rr.log(
                "events",
                rr.TextLog(
                    f"episode {event.episode} ends: returns {rets}; {counted(event.pictures, 'picture')}, "
                    f"database {event.database_size}",
                    level="INFO",
                ),
            )
        elif isinstance(event, ev.Fault):
            self._time(max(fold.mission_step, 0), event.t_ns)
            who = event.drone or "mission"
            self.rr.log("events", rr.TextLog(f"fault {event.kind} ({who}): {event.message}", level="WARN"))
        elif isinstance(event, ev.MissionEnd):
            self._time(max(fold.mission_step, 0), event.t_ns)
            self.rr.log(
                "events",
                rr.TextLog(
                    f"mission {event.status}: {counted(event.steps, 'step')}, "
                    f"{counted(event.pictures, 'picture')}"
                ),
            )

    def log_step(self, o: StepOutcome) -> None:
        """Log a folded step's reward, return, new features and database size."""
        s = o.step
        self._time(o.mission_step, s.t_ns)
        r = self.rr
        r.log(f"metrics/reward/{s.drone}", rr.Scalars([s.reward]))
        r.log(f"metrics/return/{s.drone}", rr.Scalars([o.ret_logged]))
        r.log(f"metrics/new_features/{s.drone}", rr.Scalars([s.n_new]))
        r.log("metrics/database_size", rr.Scalars([o.database_size]))
        if s.illegal:
            r.log(
                "events",
                rr.TextLog(
                    f"{s.drone} step {s.step}: illegal move {s.action} from {s.cell_before}", level="WARN"
                ),
            )

    def _capture(self, c: ev.Capture) -> None:
        r = self.rr
        d = self.drones.get(c.drone)
        if d is None:
            return
        base = f"world/{c.drone}/camera"
        r.log(base, rr.Transform3D(translation=c.pose.translation, mat3x3=c.pose.rotation))
        r.log(
            f"{base}/image",
            rr.Pinhole(
                focal_length=[c.fx, c.fy],
                principal_point=[c.cx, c.cy],
                width=c.width,
                height=c.height,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=IMAGE_PLANE_M,
                color=[*d.color, 255],
            ),
            rr.EncodedImage(contents=c.jpeg, media_type="image/jpeg"),
        )
        kps = np.asarray(c.keypoints, dtype=np.float32)
        colors = np.where(np.asarray(c.new_mask)[:, None], np.array(KEYPOINT_NEW), np.array(KEYPOINT_SEEN))
        # OpenCV keypoints have the first pixel's centre at (0, 0); Rerun at (0.5, 0.5).
        r.log(
            f"{base}/image/keypoints",
            rr.Points2D(kps[:, :2] + 0.5, colors=colors.astype(np.uint8), radii=1.5),
        )
        d.trail.append([float(x) for x in c.pose.translation])
        r.log(f"world/{c.drone}/trajectory", rr.LineStrips3D([d.trail], colors=[d.color], radii=0.01))
        if d.origin is None:
            d.origin = ((c.row, c.col), np.asarray(c.pose.translation, dtype=np.float64))

    def _visits(self, drone: str, counts: npt.NDArray[np.int64]) -> None:
        d = self.drones.get(drone)
        if d is None:
            return
        colors = visit_colors(counts, self.cfg.reward.max_visit)
        rows, cols = counts.shape
        img = np.ascontiguousarray(colors[..., :3])
        self.rr.log(f"visits/{drone}", rr.Image(img, color_model="RGB", magnification_filter="Nearest"))
        yy, xx = np.mgrid[0:rows, 0:cols]
        self.rr.log(
            f"visits/{drone}/counts",
            rr.Points2D(
                np.stack([xx.reshape(-1) + 0.5, yy.reshape(-1) + 0.5], axis=1),
                labels=[str(int(v)) for v in counts.reshape(-1)],
                radii=0.02,
                colors=[(0, 0, 0, 255)],
                show_labels=True,
            ),
        )
        if d.origin is None:
            return
        (r0, c0), p0 = d.origin
        normal = np.array(_NORMALS[d.face])
        right = np.cross(-normal, np.array([0.0, 0.0, 1.0]))
        pitch = self.cfg.grid.cell_m
        centers = [
            p0 + (c - c0) * pitch * right + (r0 - r) * pitch * np.array([0.0, 0.0, 1.0])
            for r in range(rows)
            for c in range(cols)
        ]
        size = (
            np.abs(right) * pitch * CELL_FILL
            + np.abs(normal) * CELL_THICKNESS_M
            + np.array([0, 0, pitch * CELL_FILL])
        )
        self.rr.log(
            cells_entity(d.face),
            rr.Boxes3D(
                centers=centers,
                sizes=[size] * len(centers),
                colors=colors.reshape(-1, 4),
                fill_mode="solid",
            ),
        )


# ----------------------------------------------------------------------------- sessions


@dataclass(frozen=True)
class ViewResult:
    path: Path | None
    """The .rrd written (None when sent to a viewer)."""
    events: int
    seconds: float
    cloud_points: int
    """Points of the reconstruction shown (0 without one)."""
    cloud_note: str = ""
    """Why a reconstruction beside the recording is not shown ('' when none is left out)."""


def viewer_executable() -> str | None:
    """The ``rerun`` viewer installed beside this Python (a venv's bin/), else None (PATH)."""
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.is_file() else None


def _new_stream(recording: Path) -> rr.RecordingStream:
    stream = rr.RecordingStream(APP_ID, recording_id=f"dmarl:{recording.name}")
    # Only the recording's own timelines (step, log_time): not the SDK's wall clock.
    stream.set_log_time_enabled(False)
    stream.set_log_tick_enabled(False)
    return stream


def _load_cloud(
    recording: Path,
) -> tuple[tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8] | None] | None, str]:
    """(the point cloud beside ``recording``, or None; a note when one is there but is not
    shown: its summary says it was built from another file of that name, or it is damaged)."""
    path = cloud_path(recording)
    if not path.is_file():
        return None, ""
    from dmarl.recon.recording import built_from

    if built_from(recording, path.with_suffix(".recon.json")) is False:
        return None, (
            f"{path.name} beside it was built from another file named {recording.name}: not shown"
            f" (`dmarl reconstruct {recording}` rebuilds it)"
        )
    try:
        return read_ply_points(path), ""
    except RecordingError as e:  # a damaged side file does not stop the review of the recording
        return None, f"{e}: not shown (`dmarl reconstruct {recording}` rebuilds it)"


class LiveViewer:
    """Logs a replay to Rerun as it happens: ``observe`` is a replay observer
    (``dmarl.replay.replayer.replay(observer=...)``). Paced at ``rate`` times real time
    (0 = as fast as possible). ``spawn`` opens the native viewer; otherwise pass ``save``
    (an .rrd path) or nothing (the stream stays in memory: tests)."""

    def __init__(
        self,
        recording: Path,
        rec: Any,
        cfg: MissionConfig,
        rate: float = 0.0,
        *,
        spawn: bool = True,
        save: Path | None = None,
        pacer: Pacer | None = None,
    ) -> None:
        self.recording = recording
        self.cfg = cfg
        self.metadata: dict[str, str] = dict(rec.metadata)
        self.cloud, self.cloud_note = _load_cloud(recording)
        self.pacer = pacer if pacer is not None else Pacer(rate)
        self.stream = _new_stream(recording)
        bp = blueprint(cfg.agents, cfg)
        try:
            if save is not None:
                self.stream.save(save, default_blueprint=bp)
            elif spawn:
                require_display(recording)
                rr.spawn(executable_path=viewer_executable(), default_blueprint=bp, recording=self.stream)
        except DmarlError:
            raise
        except Exception as e:  # rerun raises its own kinds for unwritable paths, missing viewer
            target = save if save is not None else "the Rerun viewer"
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise DmarlError(
                f"cannot open {target}: {first} (dmarl view --save FILE.rrd works headless)"
            ) from None
        self.logger: MissionLogger | None = None
        self.events = 0

    def observe(self, event: ev.Event, outcomes: list[StepOutcome], fold: MissionFold) -> None:
        if self.logger is None:
            links = tuple(event.links) if isinstance(event, ev.MissionStart) else ()
            self.logger = MissionLogger(self.stream, self.cfg, links, self.cloud)
            self.logger.log_static(self.metadata)
        self.pacer(event)
        self.logger.on_event(event, outcomes, fold)
        self.events += 1

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()


def _run(recording: Path, save: Path | None, on_event: Callable[[ev.Event], None] | None) -> ViewResult:
    from dmarl.log.mcap_io import open_recording
    from dmarl.replay.replayer import recording_config

    t = time.perf_counter()
    rec = open_recording(recording)
    cfg = recording_config(rec)
    viewer = LiveViewer(recording, rec, cfg, 0.0, spawn=save is None, save=save)
    fold = MissionFold(cfg, check=False)
    for event in rec.events():
        viewer.observe(event, fold.apply(event), fold)
        if on_event is not None:
            on_event(event)
    if viewer.logger is not None:
        for o in fold.finish():
            viewer.logger.log_step(o)
    viewer.close()
    cloud = 0 if viewer.cloud is None else len(viewer.cloud[0])
    return ViewResult(save, viewer.events, time.perf_counter() - t, cloud, viewer.cloud_note)


def write_rrd(recording: Path, out: Path, on_event: Callable[[ev.Event], None] | None = None) -> ViewResult:
    """Write the Rerun review of ``recording`` to ``out`` (headless), with its blueprint."""
    return _run(Path(recording), Path(out), on_event)


def require_display(recording: Path) -> None:
    """Refuse to spawn the native viewer where it cannot open a window: without a display
    the spawned viewer never binds its port and the SDK waits for it forever. The line
    names the command that works headless (`dmarl view --save`: `replay --rate` has no
    --save, and its line sent users to one)."""
    if sys.platform.startswith("linux") and not any(
        os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")
    ):
        raise DmarlError(
            "no display to open the Rerun viewer on (DISPLAY is not set): write the review with "
            f"`dmarl view {recording} --save FILE.rrd` and open it with `rerun FILE.rrd` on a "
            "machine with a screen"
        )


def spawn_viewer(recording: Path, on_event: Callable[[ev.Event], None] | None = None) -> ViewResult:
    """Open the native Rerun viewer and send it the whole recording."""
    return _run(Path(recording), None, on_event)


class Pacer:
    """Sleeps so that events reach the viewer at ``rate`` times their log-time pace
    (``rate`` 0: as fast as possible). ``clock`` and ``sleep`` are injectable for tests."""

    def __init__(
        self,
        rate: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not rate >= 0:  # nan too: it streamed at full speed, as 0 does
            raise ConfigError(
                f"bad rate {rate}: expected 0 (as fast as possible) or a positive multiple of real time"
            )
        self.rate = rate
        self.clock, self.sleep = clock, sleep
        self._t0: tuple[int, float] | None = None

    def __call__(self, event: ev.Event) -> None:
        if self.rate == 0:
            return
        now = self.clock()
        if self._t0 is None:
            self._t0 = (event.t_ns, now)
            return
        t_log, t_wall = self._t0
        due = t_wall + (event.t_ns - t_log) / 1e9 / self.rate
        if due > now:
            self.sleep(due - now)
