"""The drone link interface: what the controller can ask of any drone.

Links: the simulator (``dmarl.drones.sim``), Parrot Bebop 2 through pyparrot
(``dmarl.drones.bebop``), a multirotor in AirSim (``dmarl.drones.airsim``). Real links are
wrapped by the safety layer (``dmarl.drones.safety``), which refuses any move that would
leave the grid.
Imports: numpy, dmarl.core.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from dmarl.core.geometry import Pose
from dmarl.core.grid import Cell


@dataclass(frozen=True)
class Picture:
    image: npt.NDArray[np.uint8]
    """RGB picture, (H, W, 3) uint8."""
    pose: Pose
    """Camera-to-world pose the picture was taken from (ground truth in simulation,
    the commanded viewpoint for a Bebop, the pose AirSim reports for an AirSim drone)."""
    variant: int = 0
    """Simulated jitter variant (0 = exact pose; always 0 for real drones)."""
    keypoints: npt.NDArray[np.float32] | None = None
    """(N, 4) keypoints already extracted from ``image`` (x, y, size, angle_deg), or None:
    links that serve known views (a view store, a recording) hand their features over so
    the controller does not extract them again; real drones leave this None."""
    descriptors: npt.NDArray[np.uint8] | None = None
    """(N, 32) descriptors matching ``keypoints``; given together with them."""
    jpeg: bytes | None = None
    """The picture as recorded JPEG bytes, when the link already has them (a recording
    served back keeps its bytes exactly); None = the recorder encodes ``image``."""
    view: str | None = None
    """Identity of a known view (the simulator's view store key): the same identity always
    comes with the same descriptors, which lets the novelty check use the match tables of
    known views (``dmarl.features.views``); None for pictures of no known view (real drones)."""


@dataclass(frozen=True)
class LinkStatus:
    connected: bool
    flying: bool
    battery_pct: float
    """Battery charge, percent (100 for the simulator)."""
    cell: Cell
    """The cell the drone is at (as far as the link knows)."""


class DroneLink(Protocol):
    """One drone, as the controller sees it. Every method may raise LinkError."""

    name: str
    face: str
    kind: str
    """'sim', 'bebop', 'airsim' or 'replay'."""

    def connect(self) -> None: ...

    def takeoff(self, start: Cell) -> None:
        """Take off and fly to the start cell."""

    def move(self, action: int) -> Cell:
        """Move one cell (0 Left, 1 Right, 2 Up, 3 Down); returns the new cell. A move
        that would leave the grid is never executed (the safety layer raises
        SafetyViolation on real links; the simulator's caller checks legality first)."""
        ...

    def capture(self, rng: np.random.Generator) -> Picture:
        """Take a picture at the current cell."""
        ...

    def land(self) -> None: ...

    def status(self) -> LinkStatus: ...

    def close(self) -> None: ...
