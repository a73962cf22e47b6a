"""What a mission asks of a policy: the ``Policy`` protocol and its answer, ``ActionChoice``.

The mission controller (``dmarl.mission``) consumes this protocol; the policies themselves
(random, sweep, greedy, the shared network) live in ``dmarl.learning.policies``. Keeping the
protocol here, below both, means the mission never imports the learning layer.
Imports: numpy, dmarl.core.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from dmarl.core.grid import Cell

Obs = npt.NDArray[np.float32]


@dataclass(frozen=True)
class ActionChoice:
    """A policy's answer for one drone: the action, the behaviour probabilities of all four
    actions and the log-probability of the one taken (recorded with every step)."""

    action: int
    probs: tuple[float, float, float, float]
    logp: float


class Policy(Protocol):
    name: str
    """Name recorded in the recording's metadata (random, sweep, greedy, a checkpoint path)."""

    def reset(self, starts: dict[str, Cell]) -> None:
        """Called at each episode start with every agent's start cell."""

    def act(self, agent: str, obs: Obs, legal: tuple[bool, ...], rng: np.random.Generator) -> ActionChoice:
        """Pick the agent's next action."""
        ...

    @property
    def checkpoint(self) -> bytes | None:
        """The checkpoint file's bytes (attached to recordings), or None."""
        ...
