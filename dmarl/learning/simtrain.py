"""Training in the simulator: REINFORCE with pictures and the novelty reward.

Each update flies ``ceil(batch_episodes / drones)`` mission episodes with the network being
trained (``LivePolicy``: actions sampled from its softmax by the mission controller, as
in any mission), turns every drone's trajectory into one episode of the batch, and makes
one REINFORCE update (``dmarl.learning.reinforce``). The rollouts of update ``u`` are a
mission of their own, seeded with ``update_seed(seed, u)``; a ``sink_factory`` (the CLI's
``--record DIR``) gives each update's mission a recorder, so a training run leaves
ordinary recordings, each with the exact checkpoint that flew it attached.
Imports: numpy, torch, dmarl (the environment and the mission controller); no file I/O
here: recorders come from the caller.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from dmarl.config import MissionConfig
from dmarl.core import grid
from dmarl.errors import CheckpointError, ConfigError
from dmarl.learning import checkpoint as ck
from dmarl.learning.curves import Curves
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.policies import NetworkPolicy
from dmarl.learning.reinforce import EpisodeBatch, ReinforceConfig, UpdateStats, make_optimizer, update
from dmarl.mission import EpisodeResult, EventSink, Mission, Trajectory

SinkFactory = Callable[[int, MissionConfig, "LivePolicy"], AbstractContextManager[EventSink | None]]
"""(update index, the update's mission config, the policy) -> a context giving the recorder."""
Progress = Callable[[int, int], None]
"""progress(updates_done, updates_total)."""


def update_seed(seed: int, update_index: int) -> int:
    """The mission seed of one update's rollouts (independent streams per update)."""
    return int(np.random.SeedSequence([seed, update_index]).generate_state(1)[0])


class LivePolicy(NetworkPolicy):
    """The network being trained, flown as a mission policy (sampled, never argmax).

    ``checkpoint`` is the network's current weights as checkpoint bytes (made when asked
    and kept until ``changed()`` says the weights moved), so a recording of training
    rollouts carries the exact policy that flew it.
    """

    def __init__(
        self, net: PolicyNetwork, grid_size: tuple[int, int], name: str, train_config: dict[str, Any]
    ) -> None:
        self._grid = grid_size
        self._train_config = dict(train_config)
        self._data: bytes | None = None
        super().__init__(ck.Checkpoint(net, grid_size, self._train_config, b""), name)

    def changed(self) -> None:
        """The weights were updated: the next ``checkpoint`` is made afresh."""
        self._data = None

    @property
    def checkpoint(self) -> bytes | None:
        if self._data is None:
            self._data = ck.to_bytes(self.net, self._grid, self._train_config)
            self.ckpt = ck.Checkpoint(self.net, self._grid, self._train_config, self._data)
        return self._data


def _legal_flags(
    observations: Sequence[np.ndarray], actions: Sequence[int], rows: int, cols: int
) -> list[bool]:
    out = []
    for obs, a in zip(observations, actions, strict=True):
        cell = grid.decode_cell(obs, rows, cols)
        out.append(not grid.legal_mask(cell, rows, cols)[a])
    return out


def trajectories_batch(
    trajs: Sequence[Trajectory], rows: int, cols: int, behaviour: bool = False
) -> EpisodeBatch:
    """A padded batch of drone trajectories (``behaviour``: keep their logged logp)."""
    n = len(trajs)
    t = max(1, max(len(tr.actions) for tr in trajs))
    d = grid.observation_size(rows, cols)
    obs = torch.zeros(n, t, d)
    actions = torch.zeros(n, t, dtype=torch.int64)
    rewards = torch.zeros(n, t)
    mask = torch.zeros(n, t, dtype=torch.bool)
    illegal = torch.zeros(n, t, dtype=torch.bool)
    logp = torch.zeros(n, t, dtype=torch.float32)
    for i, tr in enumerate(trajs):
        k = len(tr.actions)
        if k == 0:
            continue
        obs[i, :k] = torch.from_numpy(np.stack(tr.observations).astype(np.float32))
        actions[i, :k] = torch.tensor(tr.actions)
        rewards[i, :k] = torch.tensor(tr.rewards, dtype=torch.float32)
        mask[i, :k] = True
        illegal[i, :k] = torch.tensor(_legal_flags(tr.observations, tr.actions, rows, cols))
        logp[i, :k] = torch.tensor(tr.logps, dtype=torch.float32)
    return EpisodeBatch(
        obs, actions, rewards, mask, behaviour_logp=logp if behaviour else None, illegal=illegal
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
    trajectories: list[Trajectory]


def summarise(episodes: Sequence[EpisodeResult]) -> BatchSummary:
    trajs = [t for e in episodes for t in e.trajectories.values()]
    cov = [c for e in episodes for c in e.coverage.values()]
    pictures = sum(t.pictures for t in trajs)
    new = sum(t.new_features for t in trajs)
    return BatchSummary(
        coverage_mean=float(np.mean(cov)) if cov else math.nan,
        new_per_picture=new / pictures if pictures else math.nan,
        trajectories=trajs,
    )


@contextmanager
def _no_sink(update_index: int, cfg: MissionConfig, policy: LivePolicy) -> Iterator[EventSink | None]:
    yield None


def fly_rollouts(
    mission_cfg: MissionConfig,
    policy: LivePolicy,
    episodes: int,
    update_index: int,
    seed: int,
    env: Any,
    sink_factory: SinkFactory | None = None,
) -> list[EpisodeResult]:
    """One update's rollouts: ``episodes`` mission episodes with the current network."""
    cfg_u = mission_cfg.replace(seed=update_seed(seed, update_index))
    factory = sink_factory or _no_sink
    with factory(update_index, cfg_u, policy) as sink:
        result = Mission(cfg_u, policy, sink=sink, env=env).run(episodes)
    return result.episodes


def new_network(mission_cfg: MissionConfig, hidden: Sequence[int], seed: int) -> PolicyNetwork:
    obs_dim = grid.observation_size(mission_cfg.grid.rows, mission_cfg.grid.cols)
    return PolicyNetwork(obs_dim, hidden, generator=torch.Generator().manual_seed(seed))


def check_network_fits(net: PolicyNetwork, mission_cfg: MissionConfig, source: str) -> None:
    want = grid.observation_size(mission_cfg.grid.rows, mission_cfg.grid.cols)
    if net.obs_dim != want:
        raise CheckpointError(
            f"{source} takes observations of size {net.obs_dim}, but the mission's "
            f"{mission_cfg.grid.rows}x{mission_cfg.grid.cols} grid gives {want}"
        )


def train_in_sim(
    mission_cfg: MissionConfig,
    cfg: SimTrainConfig,
    net: PolicyNetwork | None = None,
    *,
    env: Any = None,
    sink_factory: SinkFactory | None = None,
    progress: Progress | None = None,
    train_config: dict[str, Any] | None = None,
) -> SimTrainResult:
    """Train ``net`` (or a fresh network) in the simulated mission for ``cfg.updates``."""
    from dmarl.env import MissionEnv

    cfg.validate()
    rows, cols = mission_cfg.grid.rows, mission_cfg.grid.cols
    net = net if net is not None else new_network(mission_cfg, cfg.hidden, cfg.seed)
    check_network_fits(net, mission_cfg, "the initial network")
    net.train()
    env = env if env is not None else MissionEnv(mission_cfg)
    policy = LivePolicy(net, (rows, cols), "training", train_config or cfg.to_dict())
    opt = make_optimizer(net, cfg.reinforce)
    curves = Curves()
    n_eps = cfg.mission_episodes(len(mission_cfg.drones))
    seen = 0
    for u in range(cfg.updates):
        episodes = fly_rollouts(mission_cfg, policy, n_eps, u, cfg.seed, env, sink_factory)
        summary = summarise(episodes)
        batch = trajectories_batch(summary.trajectories, rows, cols)
        st: UpdateStats = update(net, opt, batch, cfg.reinforce)
        policy.changed()
        seen += batch.n_episodes
        curves.add(
            seen,
            st.return_mean,
            st.length_mean,
            st.illegal_rate,
            summary.coverage_mean,
            summary.new_per_picture,
        )
        if progress is not None:
            progress(u + 1, cfg.updates)
    net.eval()
    return SimTrainResult(net, curves)
