"""Training in the simulator: REINFORCE with pictures and the novelty reward.

Each update flies ``ceil(batch_episodes / drones)`` mission episodes with the network being
trained (sampled from its softmax by the mission controller, as in any mission), each a
rollout of its own seeded with ``episode_seed(seed, update, index)``
(``dmarl.learning.rollouts``), on the chosen engine (this process, worker processes or
Ray: the same results whichever). Every drone's trajectory becomes one row of the batch,
the drones of one mission episode one group (they shared the descriptor database), and the
update is the estimator of ``dmarl.learning.reinforce`` (team credit by default).

``record`` (the CLI's ``--record DIR``) names a recording per rollout: ordinary one-episode
missions, each with the exact checkpoint that flew it attached and the scene pinned by
``scene.seed``, so every one verifies with ``dmarl replay --verify``.
Imports: numpy, torch, dmarl (rollouts; recorders are opened by the rollout workers).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from dmarl.config import MAX_SEED, MissionConfig
from dmarl.core import grid
from dmarl.errors import CheckpointError, ConfigError
from dmarl.learning import checkpoint as ck
from dmarl.learning.curves import Curves
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.reinforce import EpisodeBatch, ReinforceConfig, UpdateStats, make_optimizer, update
from dmarl.learning.rollouts import SIM, World, episode_seed, fly_episodes, make_tasks
from dmarl.mission import EpisodeResult
from dmarl.parallel import Engine

Progress = Callable[[int, int], None]
"""progress(updates_done, updates_total)."""
RecordPath = Callable[[int, int], str]
"""(update index, rollout index) -> path of the rollout's recording."""


def episodes_batch(episodes: Sequence[EpisodeResult], rows: int, cols: int) -> EpisodeBatch:
    """A padded batch of mission episodes: one row per drone trajectory, one group per
    mission episode (rows in agent order: the order pictures met the database)."""
    trajs = [(g, d, tr) for g, e in enumerate(episodes) for d, tr in enumerate(e.trajectories.values())]
    n = len(trajs)
    t = max([1, *(len(tr.actions) for _, _, tr in trajs)])
    dim = grid.observation_size(rows, cols)
    obs = torch.zeros(n, t, dim)
    actions = torch.zeros(n, t, dtype=torch.int64)
    rewards = torch.zeros(n, t)
    mask = torch.zeros(n, t, dtype=torch.bool)
    illegal = torch.zeros(n, t, dtype=torch.bool)
    for i, (_, _, tr) in enumerate(trajs):
        k = len(tr.actions)
        if k == 0:
            continue
        obs[i, :k] = torch.from_numpy(np.stack(tr.observations).astype(np.float32))
        actions[i, :k] = torch.tensor(tr.actions)
        rewards[i, :k] = torch.tensor(tr.rewards, dtype=torch.float32)
        mask[i, :k] = True
        illegal[i, :k] = torch.tensor(tr.illegal_steps, dtype=torch.bool)
    return EpisodeBatch(
        obs,
        actions,
        rewards,
        mask,
        illegal=illegal,
        groups=torch.tensor([g for g, _, _ in trajs], dtype=torch.int64),
        order=torch.tensor([d for _, d, _ in trajs], dtype=torch.int64),
    )


@dataclass(frozen=True)
class SimTrainConfig:
    """A training run in the simulator (written into the checkpoint)."""

    updates: int = 40
    """REINFORCE updates."""
    reinforce: ReinforceConfig = field(default_factory=lambda: ReinforceConfig(lr=1e-2, batch_episodes=16))
    """Hyper-parameters; ``batch_episodes`` counts drone trajectories (a mission episode
    gives one per drone)."""
    hidden: tuple[int, ...] = (64,)
    """Hidden widths of a network trained from scratch."""
    seed: int = 0
    """Seed of a fresh network and of every update's rollouts."""

    def validate(self) -> SimTrainConfig:
        if self.updates < 1:
            raise ConfigError(f"bad value for updates: {self.updates}; expected an integer >= 1")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"bad value for seed: {self.seed}; expected an integer 0 .. {MAX_SEED}")
        self.reinforce.validate()
        return self

    def mission_episodes(self, drones: int) -> int:
        return max(1, math.ceil(self.reinforce.batch_episodes / drones))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stage"] = "simulator"
        return d


@dataclass
class SimTrainResult:
    net: PolicyNetwork
    curves: Curves


@dataclass(frozen=True)
class BatchSummary:
    """What the rollouts of one update looked like (besides the update's own statistics)."""

    coverage_mean: float
    new_per_picture: float
    new_features_mean: float
    """Distinct new descriptors per mission episode."""


def summarise(episodes: Sequence[EpisodeResult]) -> BatchSummary:
    trajs = [t for e in episodes for t in e.trajectories.values()]
    cov = [c for e in episodes for c in e.coverage.values()]
    pictures = sum(t.pictures for t in trajs)
    new = sum(t.new_features for t in trajs)
    return BatchSummary(
        coverage_mean=float(np.mean(cov)) if cov else math.nan,
        new_per_picture=new / pictures if pictures else math.nan,
        new_features_mean=new / len(episodes) if episodes else math.nan,
    )


def checkpoint_bytes(net: PolicyNetwork, rows: int, cols: int, train_config: dict[str, Any]) -> bytes:
    """The network's current weights as checkpoint bytes (what the rollouts fly)."""
    return ck.to_bytes(net, (rows, cols), train_config)


def fly_update(
    mission_cfg: MissionConfig,
    world: World,
    data: bytes,
    n_episodes: int,
    update_index: int,
    seed: int,
    *,
    engine: Engine = "process",
    workers: int = 1,
    record: RecordPath | None = None,
    name: str = "training",
) -> list[EpisodeResult]:
    """One update's rollouts with the network of checkpoint ``data``."""
    seeds = [episode_seed(seed, update_index, i) for i in range(n_episodes)]
    rec = (lambda i: record(update_index, i)) if record is not None else None
    tasks = make_tasks(mission_cfg, world, name, data, seeds, rec)
    return fly_episodes(tasks, engine, workers)


def new_network(mission_cfg: MissionConfig, hidden: Sequence[int], seed: int) -> PolicyNetwork:
    obs_dim = grid.observation_size(mission_cfg.grid.rows, mission_cfg.grid.cols)
    return PolicyNetwork(obs_dim, hidden, generator=torch.Generator().manual_seed(seed))


def check_network_fits(net: PolicyNetwork, mission_cfg: MissionConfig, source: str) -> None:
    want = grid.observation_size(mission_cfg.grid.rows, mission_cfg.grid.cols)
    if net.obs_dim != want:
        raise CheckpointError(
            f"{source} takes observations of size {net.obs_dim}, but the mission's "
            f"{mission_cfg.grid.rows}x{mission_cfg.grid.cols} grid gives {want}: train one for this "
            f"grid (dmarl pretrain --grid {mission_cfg.grid.rows}x{mission_cfg.grid.cols})"
        )


def train_in_sim(
    mission_cfg: MissionConfig,
    cfg: SimTrainConfig,
    net: PolicyNetwork | None = None,
    *,
    engine: Engine = "process",
    workers: int = 1,
    record: RecordPath | None = None,
    progress: Progress | None = None,
    train_config: dict[str, Any] | None = None,
) -> SimTrainResult:
    """Train ``net`` (or a fresh network) in the simulated mission for ``cfg.updates``."""
    cfg.validate()
    rows, cols = mission_cfg.grid.rows, mission_cfg.grid.cols
    net = net if net is not None else new_network(mission_cfg, cfg.hidden, cfg.seed)
    check_network_fits(net, mission_cfg, "the initial network")
    net.train()
    opt = make_optimizer(net, cfg.reinforce)
    curves = Curves()
    n_eps = cfg.mission_episodes(len(mission_cfg.drones))
    tc = train_config or cfg.to_dict()
    seen = 0
    for u in range(cfg.updates):
        data = checkpoint_bytes(net, rows, cols, tc)
        episodes = fly_update(
            mission_cfg, SIM, data, n_eps, u, cfg.seed, engine=engine, workers=workers, record=record
        )
        summary = summarise(episodes)
        batch = episodes_batch(episodes, rows, cols)
        st: UpdateStats = update(net, opt, batch, cfg.reinforce)
        seen += batch.n_episodes
        curves.add(
            seen,
            st.return_mean,
            st.length_mean,
            st.illegal_rate,
            summary.coverage_mean,
            summary.new_per_picture,
            new_features=summary.new_features_mean,
        )
        if progress is not None:
            progress(u + 1, cfg.updates)
    net.eval()
    return SimTrainResult(net, curves)
