"""A recording as a world: the pictures it holds, per (face, cell), ready to be served back.

Grid moves are deterministic and known; what a flight teaches is the pictures seen at each
(face, cell). :func:`read_views` collects every distinct picture of a
recording ("takes": a simulated flight's jitter variants, a real flight's repeated passes)
with its pose, keypoints and descriptors exactly as logged; :func:`replay_config` makes the
mission config of a flight against them, and :class:`dmarl.drones.replay.ReplayLink` serves
them as a drone link, so any policy can fly (and be trained, on-policy) inside a recording,
whichever link made it.

**The world and the task.** The grid, the drones (names, faces, start cells), the camera,
the scene and ``episode.n_features`` come from the recording: they are what the pictures
are of. The reward, the episode limits (``max_steps``, ``end_when_covered``,
``max_pictures``) and the seed may come from another config (``task``): a survey flown
without a picture budget can train a budgeted policy.

**Cells the recording never photographed** become ``no_fly`` cells of their drone: the
environment refuses a move into one like a move off the grid (reward case ``no_fly``, the
illegal penalty, no picture), reports it masked out of the legal actions, and counts it.

Imports: stdlib, numpy, dmarl (the recording reader through dmarl.log.mcap_io).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from dmarl.config import MissionConfig
from dmarl.core.geometry import Pose
from dmarl.core.grid import Cell
from dmarl.errors import RecordingError
from dmarl.log import events as ev


@dataclass(frozen=True)
class Take:
    """One distinct logged picture of a viewpoint."""

    jpeg: bytes
    width: int
    height: int
    pose: Pose
    keypoints: npt.NDArray[np.float32]
    descriptors: npt.NDArray[np.uint8]


@dataclass
class RecordedViews:
    """Every distinct picture of a recording, by drone face and cell, in first-seen order."""

    source: str
    """The recording's path."""
    sha256: str
    """SHA-256 of the recording file (recorded by flights against it)."""
    cfg: MissionConfig
    """The config the recording was flown with."""
    takes: dict[tuple[str, Cell], list[Take]] = field(default_factory=dict)

    def cells(self, face: str) -> frozenset[Cell]:
        """Cells of ``face`` with at least one picture."""
        return frozenset(c for (f, c) in self.takes if f == face)

    def unseen(self, face: str) -> frozenset[Cell]:
        """Cells of ``face``'s grid the recording never photographed."""
        g = self.cfg.grid
        every = {(r, c) for r in range(g.rows) for c in range(g.cols)}
        return frozenset(every - self.cells(face))

    @property
    def complete(self) -> bool:
        """Every cell of every drone's face has at least one picture."""
        return all(not self.unseen(d.face) for d in self.cfg.drones)

    @property
    def pictures(self) -> int:
        return sum(len(t) for t in self.takes.values())


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_views(path: Path) -> RecordedViews:
    """The pictures of a recording (a crashed one's too: whatever was recorded)."""
    from dmarl.log.mcap_io import open_recording
    from dmarl.replay.replayer import recording_config

    rec = open_recording(path)
    cfg = recording_config(rec)
    views = RecordedViews(str(path), file_sha256(path), cfg)
    faces = {d.name: d.face for d in cfg.drones}
    seen: set[bytes] = set()
    for e in rec.events():
        if not isinstance(e, ev.Capture):
            continue
        if faces.get(e.drone) != e.face:
            raise RecordingError(
                f"{path}: a picture of {e.drone} is of face {e.face}, but the config gives it "
                f"{faces.get(e.drone, 'no face')}: the recording contradicts itself"
            )
        key = hashlib.sha256(e.jpeg + e.descriptors.tobytes()).digest()
        if key in seen:
            continue
        seen.add(key)
        take = Take(e.jpeg, e.width, e.height, e.pose, e.keypoints, e.descriptors)
        views.takes.setdefault((e.face, (e.row, e.col)), []).append(take)
    if not views.takes:
        raise RecordingError(f"{path} holds no pictures: nothing to fly against")
    return views


def replay_config(
    views: RecordedViews, task: MissionConfig | None = None, seed: int | None = None
) -> MissionConfig:
    """The mission config of a flight against ``views``: the recording's world, the task's
    reward and episode limits (the recording's own without ``task``), unseen cells no-fly."""
    rec = views.cfg
    if task is not None and (task.grid.rows, task.grid.cols) != (rec.grid.rows, rec.grid.cols):
        raise RecordingError(
            f"{views.source} was flown on a {rec.grid.rows}x{rec.grid.cols} grid, the task is "
            f"{task.grid.rows}x{task.grid.cols}: fly it with a config of its own grid"
        )
    drones = tuple(
        dataclasses.replace(
            d,
            link="replay",
            no_fly=tuple(sorted(d.no_fly_cells(rec.grid) | views.unseen(d.face))),
        )
        for d in rec.drones
    )
    episode = rec.episode
    if task is not None:
        episode = dataclasses.replace(task.episode, n_features=rec.episode.n_features)
    cfg = rec.replace(
        drones=drones,
        reward=task.reward if task is not None else rec.reward,
        episode=episode,
        preset=task.preset if task is not None else rec.preset,
        scene=dataclasses.replace(rec.scene, seed=rec.scene_seed),
    )
    return cfg.replace(seed=seed) if seed is not None else cfg
