"""Evaluation: seeded simulated missions of a policy, summarised with 95% intervals.

Every drone's episode is one sample of: return (undiscounted), episode length (moves),
coverage (cells visited / cells), new features per picture (the start picture included)
and illegal moves. ``evaluate`` reports the mean and a 95% confidence interval of each
(normal approximation, mean +- 1.96 s / sqrt(n)), the share of episodes that covered the
whole face, and per face the share of episodes in which each cell was visited (the
coverage heatmap). Imports: numpy, dmarl (the environment and the mission controller).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dmarl.config import MissionConfig
from dmarl.core.policy import Policy
from dmarl.errors import ConfigError
from dmarl.mission import Mission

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
    illegal: Stat
    """Illegal moves per drone episode."""
    illegal_total: int
    full_coverage_rate: float
    """Share of drone episodes that visited every cell."""
    max_steps: int
    heatmaps: dict[str, npt.NDArray[np.float64]]
    """Face -> (rows, cols) share of episodes that visited each cell."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "policy": self.policy,
            "preset": self.preset,
            "seed": self.seed,
            "episodes": self.episodes,
            "samples": self.samples,
            "max_steps": self.max_steps,
            "illegal_moves_total": self.illegal_total,
            "full_coverage_rate": self.full_coverage_rate,
            "coverage_heatmaps": {f: h.round(4).tolist() for f, h in self.heatmaps.items()},
        }
        for key, st in (
            ("return", self.returns),
            ("length", self.length),
            ("coverage", self.coverage),
            ("new_per_picture", self.new_per_picture),
        ):
            out[f"{key}_mean"] = st.mean
            out[f"{key}_ci95"] = st.ci95
        out["illegal_moves"] = self.illegal.mean
        out["illegal_moves_ci95"] = self.illegal.ci95
        return out


def evaluate(
    cfg: MissionConfig,
    policy: Policy,
    episodes: int,
    seed: int,
    *,
    env: Any = None,
    on_episode: Callable[[int, int], None] | None = None,
) -> EvalReport:
    """Fly ``episodes`` seeded episodes of ``policy`` (no recording) and summarise them."""
    from dmarl.env import MissionEnv

    if episodes < 1:
        raise ConfigError(f"bad value for episodes: {episodes}; expected an integer >= 1")
    cfg = cfg.replace(seed=seed)
    env = env if env is not None else MissionEnv(cfg)
    mission = Mission(cfg, policy, env=env)
    rows, cols = cfg.grid.rows, cfg.grid.cols
    faces = {d.name: d.face for d in cfg.drones}
    visited = {d.face: np.zeros((rows, cols), dtype=np.float64) for d in cfg.drones}
    rets, lens, covs, npp, ill = [], [], [], [], []
    full = 0
    try:
        for e in range(episodes):
            res = mission.run_episode(e)
            for agent, tr in res.trajectories.items():
                visits = env.visits[agent]
                visited[faces[agent]] += visits > 0
                rets.append(float(sum(tr.rewards)))
                lens.append(float(len(tr.actions)))
                covs.append(res.coverage[agent])
                full += int(res.coverage[agent] >= 1.0)
                npp.append(tr.new_features / tr.pictures if tr.pictures else 0.0)
                ill.append(float(tr.illegal))
            if on_episode is not None:
                on_episode(e + 1, episodes)
    finally:
        for link in env.links.values():
            link.land()
    n = len(rets)
    return EvalReport(
        policy=policy.name,
        preset=cfg.preset,
        seed=seed,
        episodes=episodes,
        samples=n,
        returns=Stat.of(rets),
        length=Stat.of(lens),
        coverage=Stat.of(covs),
        new_per_picture=Stat.of(npp),
        illegal=Stat.of(ill),
        illegal_total=int(sum(ill)),
        full_coverage_rate=full / n if n else math.nan,
        max_steps=cfg.episode.max_steps,
        heatmaps={f: v / episodes for f, v in visited.items()},
    )
