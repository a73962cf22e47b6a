"""Learning from recordings: logged episodes, re-weighted, mixed with fresh simulated rollouts.

A recording's ``Step`` events hold what REINFORCE needs from another policy's flight: the
observation, the action, the behaviour policy's log-probability of it, and the reward.
Every drone's episode becomes one ``LoggedEpisode``. An update takes a batch of logged
episodes (all of them, or ``logged_per_update`` drawn without replacement, epoch by epoch)
plus ``fresh_rollouts`` mission episodes flown now with the current network in the
simulator (on-policy, weight 1), and makes one REINFORCE update in which each logged
reward is weighted by the truncated per-decision importance ratio (see
``dmarl.learning.reinforce`` and docs/learning.md).

``recompute_rewards`` replays each recording's events under another reward config with
``dmarl.replay.fold.MissionFold``: the logged descriptors meet a fresh mission database
(``dmarl.features.novelty.DescriptorDatabase``) in the logged order, and
``dmarl.core.reward`` gives every step's reward from the replayed novelty and the logged
visit counts. Under the recording's own reward config this reproduces the logged rewards.

A recording is refused when its grid differs from the policy's, or when its observations
were scaled with another ``max_visit``, naming the mismatch. Works on recordings of real
flights as on simulated ones (nothing here depends on the link). Imports: numpy, torch,
dmarl (the recording reader through dmarl.log.mcap_io, the fold of dmarl.replay).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from dmarl.config import MissionConfig, RewardConfig
from dmarl.core import grid
from dmarl.errors import ConfigError, RecordingError
from dmarl.learning.curves import Curves
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.reinforce import EpisodeBatch, ReinforceConfig, make_optimizer, update
from dmarl.learning.simtrain import LivePolicy, SinkFactory, fly_rollouts, summarise, trajectories_batch
from dmarl.log import events as ev


@dataclass(frozen=True)
class LoggedEpisode:
    """One drone's episode as a recording holds it."""

    source: str
    """The recording's path."""
    episode: int
    drone: str
    obs: npt.NDArray[np.float32]
    """(T, D) observations the behaviour policy saw."""
    actions: npt.NDArray[np.int64]
    behaviour_logp: npt.NDArray[np.float64]
    """(T,) log-probability of each action under the policy that flew it."""
    rewards: npt.NDArray[np.float32]
    """(T,) logged rewards, or recomputed ones (``recompute_rewards``)."""
    illegal: npt.NDArray[np.bool_]
    logged_rewards: npt.NDArray[np.float32]
    """(T,) the rewards as logged."""

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class LoggedData:
    episodes: list[LoggedEpisode] = field(default_factory=list)
    recordings: list[str] = field(default_factory=list)
    dropped_incomplete: int = 0
    """Drone episodes left out because the recording stops before they ended."""
    steps: int = 0


def expand_paths(paths: Iterable[Path]) -> list[Path]:
    """Recordings named directly, and the ``*.mcap`` files directly inside named folders."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise RecordingError(f"{p} holds no .mcap recordings")
            out.extend(found)
        else:
            out.append(p)
    if not out:
        raise RecordingError("no recordings given: name .mcap files or folders holding them")
    return out


def check_compatible(cfg: MissionConfig, source: str, rows: int, cols: int, max_visit: int) -> None:
    """Refuse a recording whose steps the policy cannot learn from, naming the mismatch."""
    if (cfg.grid.rows, cfg.grid.cols) != (rows, cols):
        raise RecordingError(
            f"{source} was flown on a {cfg.grid.rows}x{cfg.grid.cols} grid but the policy is for "
            f"{rows}x{cols}: train on recordings of a {rows}x{cols} grid (or --init a {cfg.grid.rows}x"
            f"{cfg.grid.cols} checkpoint)"
        )
    if cfg.reward.max_visit != max_visit:
        raise RecordingError(
            f"{source} scales its observations with reward.max_visit {cfg.reward.max_visit} but training "
            f"uses {max_visit}: the logged observations would mean something else"
        )


def _episodes_from_steps(
    steps: Iterable[tuple[ev.Step, float]], source: str, data: LoggedData, obs_dim: int
) -> None:
    groups: dict[tuple[int, str], list[tuple[ev.Step, float]]] = {}
    for s, r in steps:
        groups.setdefault((s.episode, s.drone), []).append((s, r))
    for (episode, drone), items in sorted(groups.items()):
        items.sort(key=lambda x: x[0].step)
        last = items[-1][0]
        if not (last.terminated or last.truncated):
            data.dropped_incomplete += 1
            continue
        obs = np.asarray([s.observation for s, _ in items], dtype=np.float32)
        if obs.shape[1] != obs_dim:
            raise RecordingError(f"{source}: observations of size {obs.shape[1]}, expected {obs_dim}")
        logp = np.asarray([s.logp for s, _ in items], dtype=np.float64)
        if not np.all(np.isfinite(logp)) or np.any(logp > 1e-9):
            raise RecordingError(
                f"{source}: episode {episode} of {drone} logs a behaviour log-probability that is not a "
                "finite value <= 0; its steps cannot be re-weighted"
            )
        data.episodes.append(
            LoggedEpisode(
                source=source,
                episode=episode,
                drone=drone,
                obs=obs,
                actions=np.asarray([s.action for s, _ in items], dtype=np.int64),
                behaviour_logp=logp,
                rewards=np.asarray([r for _, r in items], dtype=np.float32),
                illegal=np.asarray([s.illegal for s, _ in items], dtype=np.bool_),
                logged_rewards=np.asarray([s.reward for s, _ in items], dtype=np.float32),
            )
        )
        data.steps += len(items)


def read_logged_episodes(
    paths: Sequence[Path],
    rows: int,
    cols: int,
    max_visit: int,
    reward_cfg: RewardConfig | None = None,
    on_recording: Callable[[int, int], None] | None = None,
) -> LoggedData:
    """Every finished drone episode of the recordings; rewards recomputed under ``reward_cfg``
    when given (``None`` keeps the logged rewards)."""
    from dmarl.log.mcap_io import open_recording
    from dmarl.replay.fold import MissionFold
    from dmarl.replay.replayer import recording_config

    files = expand_paths(paths)
    data = LoggedData()
    obs_dim = grid.observation_size(rows, cols)
    for i, path in enumerate(files):
        rec = open_recording(path)
        cfg = recording_config(rec)
        check_compatible(cfg, str(path), rows, cols, max_visit)
        if reward_cfg is None:
            steps: Iterable[tuple[ev.Step, float]] = (
                (e, e.reward) for e in rec.events() if isinstance(e, ev.Step)
            )
        else:
            if reward_cfg.illegal_rule != cfg.reward.illegal_rule:
                raise ConfigError(
                    f"{path}: reward.illegal_rule {reward_cfg.illegal_rule!r} differs from the recording's "
                    f"{cfg.reward.illegal_rule!r}; that changes the flight, not only its rewards"
                )
            fold = MissionFold(cfg, reward_cfg=reward_cfg, check=False)
            steps = ((o.step, o.parts.reward) for o in fold.run(rec.events()))
        _episodes_from_steps(steps, str(path), data, obs_dim)
        data.recordings.append(str(path))
        if on_recording is not None:
            on_recording(i + 1, len(files))
    return data


def logged_batch(episodes: Sequence[LoggedEpisode], obs_dim: int) -> EpisodeBatch:
    """A padded batch of logged episodes, with their behaviour log-probabilities."""
    n = len(episodes)
    t = max(len(e) for e in episodes)
    obs = torch.zeros(n, t, obs_dim)
    actions = torch.zeros(n, t, dtype=torch.int64)
    rewards = torch.zeros(n, t)
    mask = torch.zeros(n, t, dtype=torch.bool)
    illegal = torch.zeros(n, t, dtype=torch.bool)
    logp = torch.zeros(n, t, dtype=torch.float32)
    for i, e in enumerate(episodes):
        k = len(e)
        obs[i, :k] = torch.from_numpy(e.obs)
        actions[i, :k] = torch.from_numpy(e.actions)
        rewards[i, :k] = torch.from_numpy(e.rewards)
        mask[i, :k] = True
        illegal[i, :k] = torch.from_numpy(e.illegal)
        logp[i, :k] = torch.from_numpy(e.behaviour_logp.astype(np.float32))
    return EpisodeBatch(
        obs,
        actions,
        rewards,
        mask,
        behaviour_logp=logp,
        illegal=illegal,
        on_policy=torch.zeros(n, dtype=torch.bool),
    )


def concat_batches(a: EpisodeBatch, b: EpisodeBatch) -> EpisodeBatch:
    """One batch of both (padded to the longer); ``b`` may be on-policy."""
    t = max(a.mask.shape[1], b.mask.shape[1])

    def pad(x: torch.Tensor) -> torch.Tensor:
        extra = t - x.shape[1]
        if extra == 0:
            return x
        shape = (x.shape[0], extra, *x.shape[2:])
        return torch.cat([x, torch.zeros(shape, dtype=x.dtype)], dim=1)

    def logp(x: EpisodeBatch) -> torch.Tensor:
        return x.behaviour_logp if x.behaviour_logp is not None else torch.zeros(x.mask.shape)

    def on(x: EpisodeBatch) -> torch.Tensor:
        if x.on_policy is not None:
            return x.on_policy
        return torch.full((x.n_episodes,), x.behaviour_logp is None, dtype=torch.bool)

    def ill(x: EpisodeBatch) -> torch.Tensor:
        return x.illegal if x.illegal is not None else torch.zeros(x.mask.shape, dtype=torch.bool)

    return EpisodeBatch(
        obs=torch.cat([pad(a.obs), pad(b.obs)]),
        actions=torch.cat([pad(a.actions), pad(b.actions)]),
        rewards=torch.cat([pad(a.rewards), pad(b.rewards)]),
        mask=torch.cat([pad(a.mask), pad(b.mask)]),
        behaviour_logp=torch.cat([pad(logp(a)), pad(logp(b))]),
        illegal=torch.cat([pad(ill(a)), pad(ill(b))]),
        on_policy=torch.cat([on(a), on(b)]),
    )


@dataclass(frozen=True)
class OfflineConfig:
    """A train-from-log run (written into the checkpoint)."""

    updates: int = 50
    """REINFORCE updates."""
    logged_per_update: int = 0
    """Logged drone episodes per update (0 = all of them every update)."""
    fresh_rollouts: int = 0
    """Mission episodes flown in the simulator with the current network per update
    (0 = purely offline)."""
    reinforce: ReinforceConfig = field(default_factory=lambda: ReinforceConfig(lr=1e-3))
    """Hyper-parameters (``batch_episodes`` is unused: the batch is the above)."""
    seed: int = 0
    """Seed of the logged-episode draws and of the fresh rollouts."""

    def validate(self) -> OfflineConfig:
        if self.updates < 1:
            raise ConfigError(f"bad value for updates: {self.updates}; expected an integer >= 1")
        if self.logged_per_update < 0 or self.fresh_rollouts < 0:
            raise ConfigError("logged episodes and fresh rollouts per update must be >= 0")
        self.reinforce.validate()
        return self

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stage"] = "offline"
        return d


@dataclass
class OfflineResult:
    net: PolicyNetwork
    curves: Curves
    """return_mean: mean of the weighted logged returns sum_k w_k r_k (the truncated IS
    estimate of the current policy's return) together with the fresh rollouts' returns."""


def train_from_log(
    logged: Sequence[LoggedEpisode],
    net: PolicyNetwork,
    cfg: OfflineConfig,
    rows: int,
    cols: int,
    *,
    mission_cfg: MissionConfig | None = None,
    env: Any = None,
    sink_factory: SinkFactory | None = None,
    progress: Callable[[int, int], None] | None = None,
    train_config: dict[str, Any] | None = None,
) -> OfflineResult:
    """``cfg.updates`` updates from the logged episodes plus fresh simulated rollouts."""
    cfg.validate()
    if not logged and cfg.fresh_rollouts == 0:
        raise RecordingError(
            "the recordings hold no finished drone episode to learn from (and no fresh rollouts)"
        )
    if cfg.fresh_rollouts and mission_cfg is None:
        raise ConfigError("fresh rollouts need a mission config for the simulator")
    obs_dim = grid.observation_size(rows, cols)
    if net.obs_dim != obs_dim:
        raise RecordingError(
            f"the policy takes observations of size {net.obs_dim}; the recordings' grid gives {obs_dim}"
        )
    if cfg.fresh_rollouts and env is None:
        from dmarl.env import MissionEnv

        assert mission_cfg is not None
        env = MissionEnv(mission_cfg)
    net.train()
    opt = make_optimizer(net, cfg.reinforce)
    policy = (
        LivePolicy(net, (rows, cols), "training", train_config or cfg.to_dict())
        if cfg.fresh_rollouts
        else None
    )
    rng = np.random.default_rng(cfg.seed)
    order: list[int] = []
    curves = Curves()
    seen = 0
    for u in range(cfg.updates):
        parts: list[EpisodeBatch] = []
        if logged:
            k = len(logged) if cfg.logged_per_update == 0 else min(cfg.logged_per_update, len(logged))
            if k == len(logged):
                idx = list(range(len(logged)))
            else:
                while len(order) < k:
                    order.extend(int(i) for i in rng.permutation(len(logged)))
                idx, order = order[:k], order[k:]
            parts.append(logged_batch([logged[i] for i in idx], obs_dim))
        coverage, npp = math.nan, math.nan
        if cfg.fresh_rollouts:
            assert policy is not None and mission_cfg is not None
            episodes = fly_rollouts(mission_cfg, policy, cfg.fresh_rollouts, u, cfg.seed, env, sink_factory)
            summary = summarise(episodes)
            coverage, npp = summary.coverage_mean, summary.new_per_picture
            parts.append(trajectories_batch(summary.trajectories, rows, cols))
        batch = parts[0] if len(parts) == 1 else concat_batches(parts[0], parts[1])
        if batch.behaviour_logp is None:  # fresh rollouts only
            batch = EpisodeBatch(batch.obs, batch.actions, batch.rewards, batch.mask, illegal=batch.illegal)
        st = update(net, opt, batch, cfg.reinforce)
        if policy is not None:
            policy.changed()
        seen += batch.n_episodes
        curves.add(
            seen, st.weighted_return_mean, st.length_mean, st.illegal_rate, coverage, npp, st.weight_mean
        )
        if progress is not None:
            progress(u + 1, cfg.updates)
    net.eval()
    return OfflineResult(net, curves)
