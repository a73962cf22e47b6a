"""Evaluation: seeded missions of a policy (simulated, or inside a recording), summarised
with 95% intervals.

Every drone's episode is one sample of: return (undiscounted), episode length (moves),
coverage (cells visited / cells), new features per picture (the start picture included)
and illegal moves; every mission episode one sample of the distinct new features it found
(``new_features``: the size of its descriptor database at the end) and of its pictures.
``evaluate`` reports the mean and a 95% confidence interval of each (normal
approximation, mean +- 1.96 s / sqrt(n)), the share of episodes that covered the whole
face, and per face the share of episodes in which each cell was visited (the coverage
heatmap). Imports: numpy, dmarl (rollouts, on any engine).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import MissionConfig
from dmarl.errors import ConfigError
from dmarl.learning.rollouts import SIM, World, episode_seed, fly_episodes, make_tasks, world_config
from dmarl.parallel import Engine

Z95 = 1.959963984540054
"""Two-sided 95% quantile of the standard normal distribution."""


@dataclass(frozen=True)
class Stat:
    mean: float
    ci95: float
    """Half-width of the 95% interval (normal approximation; 0 for one sample)."""

    @staticmethod
    def of(values: list[float]) -> Stat:
        v = np.asarray(values, dtype=np.float64)
        if v.size == 0:
            return Stat(math.nan, math.nan)
        half = Z95 * float(v.std(ddof=1)) / math.sqrt(v.size) if v.size > 1 else 0.0
        return Stat(float(v.mean()), half)


@dataclass(frozen=True)
class EvalReport:
    policy: str
    preset: str
    seed: int
    episodes: int
    """Mission episodes flown."""
    samples: int
    """Drone episodes summarised (episodes x drones)."""
    returns: Stat
    length: Stat
    coverage: Stat
    new_per_picture: Stat
    new_features: Stat
    """Distinct new descriptors found per mission episode (all drones, one database)."""
    pictures: Stat
    """Pictures taken per mission episode (all drones)."""
    illegal: Stat
    """Illegal moves per drone episode."""
    illegal_total: int
    no_fly_total: int
    """Illegal moves that were into a no-fly cell (in a replay: a cell the recording never saw)."""
    full_coverage_rate: float
    """Share of drone episodes that visited every cell."""
    max_steps: int
    heatmaps: dict[str, npt.NDArray[np.float64]]
    """Face -> (rows, cols) share of episodes that visited each cell."""
    world: str = "simulator"
    """Where the episodes were flown (the simulator, or a recording served back)."""
    no_fly_cells: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    """Face -> its no-fly cells (in a replay: the cells the recording never saw), which no
    episode may enter; their heatmap share is 0."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "policy": self.policy,
            "preset": self.preset,
            "seed": self.seed,
            "episodes": self.episodes,
            "samples": self.samples,
            "max_steps": self.max_steps,
            "illegal_moves_total": self.illegal_total,
            "no_fly_moves_total": self.no_fly_total,
            "world": self.world,
            "full_coverage_rate": self.full_coverage_rate,
            "coverage_heatmaps": {f: h.round(4).tolist() for f, h in self.heatmaps.items()},
            "no_fly_cells": {f: [list(c) for c in cells] for f, cells in self.no_fly_cells.items()},
        }
        for key, st in (
            ("return", self.returns),
            ("length", self.length),
            ("coverage", self.coverage),
            ("new_per_picture", self.new_per_picture),
            ("new_features", self.new_features),
            ("pictures", self.pictures),
        ):
            out[f"{key}_mean"] = st.mean
            out[f"{key}_ci95"] = st.ci95
        out["illegal_moves"] = self.illegal.mean
        out["illegal_moves_ci95"] = self.illegal.ci95
        return out


def evaluate(
    cfg: MissionConfig,
    policy: str,
    checkpoint: bytes | None,
    episodes: int,
    seed: int,
    *,
    world: World = SIM,
    engine: Engine = "process",
    workers: int = 1,
    on_episode: Callable[[int, int], None] | None = None,
) -> EvalReport:
    """Fly ``episodes`` seeded mission episodes of a policy (a built-in name, or a network's
    name with its ``checkpoint`` bytes) in ``world`` (no recording) and summarise them.

    Episode i is a mission of its own seeded with ``episode_seed(seed, 0, i)``, so the report
    is the same on every engine and for any number of workers.
    """
    if episodes < 1:
        raise ConfigError(f"bad value for episodes: {episodes}; expected an integer >= 1")
    cfg = cfg.replace(seed=seed)
    seeds = [episode_seed(seed, 0, i) for i in range(episodes)]
    tasks = make_tasks(cfg, world, policy, checkpoint, seeds, forward="numpy")  # no training: no torch
    flown = world_config(world, tasks[0].cfg)
    results = fly_episodes(tasks, engine, workers, on_episode)
    rows, cols = flown.grid.rows, flown.grid.cols
    faces = {d.name: d.face for d in flown.drones}
    visited = {d.face: np.zeros((rows, cols), dtype=np.float64) for d in flown.drones}
    rets, lens, covs, npp, ill, nofly = [], [], [], [], [], []
    full = 0
    for res in results:
        for agent, tr in res.trajectories.items():
            visited[faces[agent]] += res.visits[agent] > 0
            rets.append(float(sum(tr.rewards)))
            lens.append(float(len(tr.actions)))
            covs.append(res.coverage[agent])
            full += int(res.coverage[agent] >= 1.0)
            npp.append(tr.new_features / tr.pictures if tr.pictures else 0.0)
            ill.append(float(tr.illegal))
            nofly.append(float(tr.no_fly))
    n = len(rets)
    return EvalReport(
        policy=policy,
        preset=cfg.preset,
        seed=seed,
        episodes=episodes,
        samples=n,
        returns=Stat.of(rets),
        length=Stat.of(lens),
        coverage=Stat.of(covs),
        new_per_picture=Stat.of(npp),
        new_features=Stat.of([float(r.new_features) for r in results]),
        pictures=Stat.of([float(r.pictures) for r in results]),
        illegal=Stat.of(ill),
        illegal_total=int(sum(ill)),
        no_fly_total=int(sum(nofly)),
        full_coverage_rate=full / n if n else math.nan,
        max_steps=cfg.episode.max_steps,
        heatmaps={f: v / episodes for f, v in visited.items()},
        world=world.label,
        no_fly_cells={d.face: sorted(d.no_fly_cells(flown.grid)) for d in flown.drones},
    )
