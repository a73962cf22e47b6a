"""The simulated drone link: moves on the grid of one face, pictures from the renderer.

A revisit picks one of the scene's jitter variants at random (first visits use the exact
pose, variant 0), so a revisit gives a slightly different picture, as on a real drone.
Imports: numpy, dmarl.world.
"""

from __future__ import annotations

import numpy as np

from dmarl.config import GridConfig, SceneConfig
from dmarl.core import grid
from dmarl.core.grid import Cell
from dmarl.drones.link import LinkStatus, Picture
from dmarl.errors import LinkError
from dmarl.world.render import ViewCache


class SimLink:
    """A simulated drone flying the grid of ``face``; pictures come from ``views``."""

    kind = "sim"

    def __init__(
        self, name: str, face: str, grid_cfg: GridConfig, scene_cfg: SceneConfig, views: ViewCache
    ) -> None:
        self.name, self.face = name, face
        self.rows, self.cols = grid_cfg.rows, grid_cfg.cols
        self.variants = max(1, scene_cfg.jitter_variants)
        self.views = views
        self.cell: Cell = (0, 0)
        self.flying = False
        self.visits: dict[Cell, int] = {}

    def connect(self) -> None:
        pass

    def takeoff(self, start: Cell) -> None:
        if not grid.inside(start, self.rows, self.cols):
            raise LinkError(f"{self.name}: start cell {start} is outside the {self.rows}x{self.cols} grid")
        self.cell, self.flying, self.visits = start, True, {}

    def move(self, action: int) -> Cell:
        if not self.flying:
            raise LinkError(f"{self.name}: move before takeoff")
        nxt = grid.move(self.cell, action)
        if not grid.inside(nxt, self.rows, self.cols):
            raise LinkError(f"{self.name}: move {action} from {self.cell} leaves the grid")
        self.cell = nxt
        return nxt

    def capture(self, rng: np.random.Generator) -> Picture:
        seen = self.visits.get(self.cell, 0)
        self.visits[self.cell] = seen + 1
        variant = 0 if seen == 0 or self.variants == 1 else int(rng.integers(1, self.variants))
        image, pose = self.views.get(self.face, self.cell, variant)
        return Picture(image=image, pose=pose, variant=variant)

    def land(self) -> None:
        self.flying = False

    def status(self) -> LinkStatus:
        return LinkStatus(connected=True, flying=self.flying, battery_pct=100.0, cell=self.cell)

    def close(self) -> None:
        self.flying = False
