"""Learning curves: one entry per update of any trainer (pretraining, simulator, offline).

Plain lists so they go to JSON and to ``dmarl.learning.plots`` as they are. Imports:
stdlib only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field


@dataclass
class Curves:
    """Learning curves: one entry per update."""

    episodes: list[int] = field(default_factory=list)
    """Episodes (drone trajectories) seen after each update."""
    return_mean: list[float] = field(default_factory=list)
    """Mean undiscounted episode return of the update's batch."""
    length_mean: list[float] = field(default_factory=list)
    """Mean episode length (moves) of the batch."""
    illegal_rate: list[float] = field(default_factory=list)
    """Share of the batch's moves that were illegal."""
    coverage_mean: list[float] = field(default_factory=list)
    """Mean share of cells visited at the end of the batch's episodes."""
    new_per_picture: list[float] = field(default_factory=list)
    """Mean new descriptors per picture (simulator batches only)."""
    weight_mean: list[float] = field(default_factory=list)
    """Mean importance weight of the batch (1 on-policy; offline training only)."""
    new_features: list[float] = field(default_factory=list)
    """Distinct new descriptors per mission episode of the batch's rollouts (NaN when the
    batch flew none)."""

    def add(
        self,
        episodes: int,
        ret: float,
        length: float,
        illegal: float,
        coverage: float,
        new_per_picture: float = math.nan,
        weight_mean: float = 1.0,
        new_features: float = math.nan,
    ) -> None:
        self.episodes.append(episodes)
        self.return_mean.append(ret)
        self.length_mean.append(length)
        self.illegal_rate.append(illegal)
        self.coverage_mean.append(coverage)
        self.new_per_picture.append(new_per_picture)
        self.weight_mean.append(weight_mean)
        self.new_features.append(new_features)

    def __len__(self) -> int:
        return len(self.episodes)

    def to_dict(self) -> dict[str, list[float] | list[int]]:
        return asdict(self)
