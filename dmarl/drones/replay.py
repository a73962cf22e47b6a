"""The replay link: a recording served back as a drone.

A ``ReplayLink`` flies the grid of one face like the simulator, and its pictures are the
recording's own, with the pose, keypoints and descriptors exactly as logged (the JPEG bytes
too), so the novelty check and the reward run on the same data the flight produced. The
first visit of a cell in an episode shows the cell's first take; a revisit shows another
take of it chosen by the mission's generator (a simulated flight's jitter variants, a real
flight's repeated passes), or the same one again when the recording holds only one, which
then brings no new features. The picture's ``variant`` is the take's index. Cells without a
take are no-fly cells of the mission config (``dmarl.replay.views.replay_config``): the
environment never asks this link to go there.

Imports: numpy, dmarl (JPEG decoding through dmarl.features.cv, lazily).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from dmarl.config import GridConfig
from dmarl.core import grid
from dmarl.core.grid import Cell
from dmarl.drones.link import LinkStatus, Picture
from dmarl.errors import LinkError
from dmarl.replay.views import RecordedViews, Take


class ReplayLink:
    """A drone flying the grid of ``face`` inside a recording."""

    kind = "replay"

    def __init__(self, name: str, face: str, grid_cfg: GridConfig, views: RecordedViews) -> None:
        self.name, self.face = name, face
        self.rows, self.cols = grid_cfg.rows, grid_cfg.cols
        self.takes: dict[Cell, list[Take]] = {c: t for (f, c), t in views.takes.items() if f == face}
        self.cell: Cell = (0, 0)
        self.flying = False
        self.visits: dict[Cell, int] = {}
        self._images: dict[tuple[Cell, int], npt.NDArray[np.uint8]] = {}

    def connect(self) -> None:
        pass

    def takeoff(self, start: Cell) -> None:
        if start not in self.takes:
            raise LinkError(
                f"{self.name}: the recording holds no picture of start cell {start} of {self.face}"
            )
        self.cell, self.flying, self.visits = start, True, {}

    def move(self, action: int) -> Cell:
        if not self.flying:
            raise LinkError(f"{self.name}: move before takeoff")
        nxt = grid.move(self.cell, action)
        if not grid.inside(nxt, self.rows, self.cols) or nxt not in self.takes:
            raise LinkError(
                f"{self.name}: move {action} from {self.cell} leads where the recording never was"
            )
        self.cell = nxt
        return nxt

    def capture(self, rng: np.random.Generator) -> Picture:
        takes = self.takes[self.cell]
        seen = self.visits.get(self.cell, 0)
        self.visits[self.cell] = seen + 1
        index = 0 if seen == 0 or len(takes) == 1 else int(rng.integers(1, len(takes)))
        take = takes[index]
        return Picture(
            image=self._image(index, take),
            pose=take.pose,
            variant=index,
            keypoints=take.keypoints,
            descriptors=take.descriptors,
            jpeg=take.jpeg,
        )

    def _image(self, index: int, take: Take) -> npt.NDArray[np.uint8]:
        key = (self.cell, index)
        img = self._images.get(key)
        if img is None:
            from dmarl.features import cv

            img = cv.decode_jpeg(take.jpeg)
            img.setflags(write=False)
            self._images[key] = img
        return img

    def land(self) -> None:
        self.flying = False

    def status(self) -> LinkStatus:
        return LinkStatus(connected=True, flying=self.flying, battery_pct=100.0, cell=self.cell)

    def close(self) -> None:
        self.flying = False


def replay_links(
    views: RecordedViews, grid_cfg: GridConfig, drones: list[tuple[str, str]]
) -> list[ReplayLink]:
    """One replay link per (name, face)."""
    return [ReplayLink(name, face, grid_cfg, views) for name, face in drones]
