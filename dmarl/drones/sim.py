"""The simulated drone link: moves on the grid of one face, pictures from the view cache.

A revisit picks one of the scene's jitter variants at random (first visits use the exact
pose, variant 0), so a revisit gives a slightly different picture, as on a real drone.
With ``scene.log_commanded_pose`` every visit picks a jittered variant (1 ..
jitter_variants - 1) and the picture's pose is the commanded viewpoint (variant 0's), as a
real drone logs it, while the picture is rendered from the jittered true pose.
Every picture comes with what the view cache already holds for its view: features, JPEG
bytes and its identity as a known view (``Picture.view``), so the controller extracts and
encodes nothing and the novelty check can use the views' match tables
(``novelty_index``). Landing writes the match tables computed meanwhile to the view store.
Imports: numpy, dmarl.world, dmarl.features.views.
"""

from __future__ import annotations

import numpy as np

from dmarl.config import GridConfig, SceneConfig
from dmarl.core import grid
from dmarl.core.grid import Cell
from dmarl.drones.link import LinkStatus, Picture
from dmarl.errors import LinkError
from dmarl.features.views import ViewIndex
from dmarl.world.viewcache import ViewCache


class SimLink:
    """A simulated drone flying the grid of ``face``; pictures come from ``views``."""

    kind = "sim"

    def __init__(
        self, name: str, face: str, grid_cfg: GridConfig, scene_cfg: SceneConfig, views: ViewCache
    ) -> None:
        self.name, self.face = name, face
        self.rows, self.cols = grid_cfg.rows, grid_cfg.cols
        self.variants = max(1, scene_cfg.jitter_variants)
        self.commanded = scene_cfg.log_commanded_pose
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
        if self.commanded:  # validated: variants >= 2
            variant = int(rng.integers(1, self.variants))
        else:
            variant = 0 if seen == 0 or self.variants == 1 else int(rng.integers(1, self.variants))
        image, _ = self.views.get(self.face, self.cell, variant)
        shot = self.views.shot(self.face, self.cell, variant)
        return Picture(
            image=image,
            pose=self.views.logged_pose(self.face, self.cell, variant),
            variant=variant,
            keypoints=shot.keypoints,
            descriptors=shot.descriptors,
            jpeg=shot.jpeg,
            view=shot.key,
        )

    def novelty_index(self, threshold: int) -> ViewIndex:
        """The match tables of this link's views (shared by every link of one view cache)."""
        return self.views.novelty_index(threshold)

    def land(self) -> None:
        self.flying = False
        self.views.flush()

    def status(self) -> LinkStatus:
        return LinkStatus(connected=True, flying=self.flying, battery_pct=100.0, cell=self.cell)

    def close(self) -> None:
        self.flying = False
        self.views.flush()
