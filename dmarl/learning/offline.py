"""Learning from recordings: each one flown again as a world, or its episodes re-weighted,
mixed with fresh simulated rollouts.

A recording teaches in one of two ways (``plan``, per recording; the summary says which
and why):

- **replay** (on-policy, no weights): the recording is served back as a drone link
  (``dmarl.drones.replay``) and the current policy flies as many mission episodes in it as
  it likes, with rewards from the same novelty check and reward code. Chosen whenever every
  cell of every face was photographed; also when some were not but the behaviour policy was
  deterministic (a sweep or greedy flight logs probability 1 for every action, so importance
  weights could teach nothing): those cells are then no-fly in the replay.
- **importance** (off-policy): the logged mission episodes, re-weighted by the joint
  per-decision importance ratios of ``dmarl.learning.reinforce``. Chosen when some cells
  were never photographed and the behaviour policy was stochastic: the logged episodes say
  something about every policy, the replay would have to forbid those cells.

``--estimator replay|importance`` forces one for every recording. Nothing here depends on
the link that made a recording: a real flight is trained on like a simulated one.

Every logged reward is recomputed under the training reward config by
``dmarl.replay.fold.MissionFold`` (the logged descriptors meet a fresh database in the
logged order): under the recording's own config that reproduces the logged rewards
exactly. Each update's batch is: replay rollouts (``replay_rollouts`` mission episodes,
spread over the replay recordings), logged mission episodes (all, or
``logged_per_update``), and ``fresh_rollouts`` mission episodes in the simulator; every
mission episode is one group of the batch. Imports: numpy, torch, dmarl (the recording
reader through dmarl.log.mcap_io, the fold of dmarl.replay, rollouts).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from dmarl.config import MAX_SEED, MissionConfig, RewardConfig
from dmarl.core import grid
from dmarl.errors import ConfigError, RecordingError
from dmarl.learning.curves import Curves
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.reinforce import EpisodeBatch, ReinforceConfig, make_optimizer, update
from dmarl.learning.rollouts import SIM, World
from dmarl.learning.simtrain import RecordPath, checkpoint_bytes, episodes_batch, fly_update, summarise
from dmarl.log import events as ev
from dmarl.parallel import Engine
from dmarl.words import counted

EstimatorChoice = Literal["auto", "replay", "importance"]
ESTIMATOR_CHOICES: tuple[str, ...] = ("auto", "replay", "importance")


@dataclass(frozen=True)
class LoggedEpisode:
    """One drone's episode as a recording holds it."""

    source: str
    """The recording's path."""
    episode: int
    drone: str
    order: int
    """The drone's place in the recording's agent order."""
    obs: npt.NDArray[np.float32]
    """(T, D) observations the behaviour policy saw."""
    actions: npt.NDArray[np.int64]
    behaviour_logp: npt.NDArray[np.float64]
    """(T,) log-probability of each action under the policy that flew it."""
    rewards: npt.NDArray[np.float32]
    """(T,) rewards recomputed under the training reward config."""
    illegal: npt.NDArray[np.bool_]
    logged_rewards: npt.NDArray[np.float32]
    """(T,) the rewards as logged."""

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class LoggedData:
    """The finished mission episodes of recordings (each a list of drone episodes)."""

    missions: list[list[LoggedEpisode]] = field(default_factory=list)
    recordings: list[str] = field(default_factory=list)
    dropped_incomplete: int = 0
    """Mission episodes left out because the recording stops before one of its drones ended."""
    steps: int = 0

    @property
    def episodes(self) -> list[LoggedEpisode]:
        return [e for m in self.missions for e in m]


def expand_paths(paths: Iterable[Path]) -> list[Path]:
    """Recordings named directly, and the ``*.mcap`` files directly inside named folders."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise RecordingError(f"{p} holds no .mcap recordings")
            for f in found:  # named like a recording, but none: said, not met midway
                if not f.is_file():
                    what = "a folder" if f.is_dir() else "a link to nothing" if f.is_symlink() else "no file"
                    raise RecordingError(
                        f"{f} is {what}, not a recording: remove or rename it, or name the recordings to use"
                    )
            out.extend(found)
        elif not p.exists():
            raise RecordingError(f"recording {p} not found: check the path")
        else:
            out.append(p)
    if not out:
        raise RecordingError("no recordings given: name .mcap files or folders holding them")
    seen: dict[Path, Path] = {}
    for p in out:  # one file twice would count its episodes twice
        first = seen.setdefault(p.resolve(), p)
        if first is not p:
            also = "" if first == p else f" (also as {first})"
            raise RecordingError(f"recording {p} is given twice{also}: name each recording once")
    return out


def check_compatible(cfg: MissionConfig, source: str, rows: int, cols: int, max_visit: int) -> None:
    """Refuse a recording whose steps the policy cannot learn from, naming the mismatch."""
    if (cfg.grid.rows, cfg.grid.cols) != (rows, cols):
        raise RecordingError(
            f"{source} was flown on a {cfg.grid.rows}x{cfg.grid.cols} grid but the policy is for "
            f"{rows}x{cols} (the grid of --preset/--config, else the first recording): train on "
            f"recordings of one grid, with no --preset/--config or one of that grid"
        )
    if cfg.reward.max_visit != max_visit:
        raise RecordingError(
            f"{source} scales its observations with reward.max_visit {cfg.reward.max_visit} but training "
            f"uses {max_visit}: the logged observations would mean something else"
        )


def _missions_from_steps(
    steps: Iterable[tuple[ev.Step, float]], source: str, agents: Sequence[str], data: LoggedData, obs_dim: int
) -> None:
    groups: dict[int, dict[str, list[tuple[ev.Step, float]]]] = {}
    for s, r in steps:
        groups.setdefault(s.episode, {}).setdefault(s.drone, []).append((s, r))
    for episode, drones in sorted(groups.items()):
        mission: list[LoggedEpisode] = []
        finished = True
        for drone, items in drones.items():
            items.sort(key=lambda x: x[0].step)
            last = items[-1][0]
            finished = finished and (last.terminated or last.truncated)
            obs = np.asarray([s.observation for s, _ in items], dtype=np.float32)
            if obs.shape[1] != obs_dim:
                raise RecordingError(f"{source}: observations of size {obs.shape[1]}, expected {obs_dim}")
            logp = np.asarray([s.logp for s, _ in items], dtype=np.float64)
            if not np.all(np.isfinite(logp)) or np.any(logp > 1e-9):
                raise RecordingError(
                    f"{source}: episode {episode} of {drone} logs a behaviour log-probability that is not a "
                    "finite value <= 0; its steps cannot be re-weighted"
                )
            mission.append(
                LoggedEpisode(
                    source=source,
                    episode=episode,
                    drone=drone,
                    order=list(agents).index(drone) if drone in agents else len(agents),
                    obs=obs,
                    actions=np.asarray([s.action for s, _ in items], dtype=np.int64),
                    behaviour_logp=logp,
                    rewards=np.asarray([r for _, r in items], dtype=np.float32),
                    illegal=np.asarray([s.illegal for s, _ in items], dtype=np.bool_),
                    logged_rewards=np.asarray([s.reward for s, _ in items], dtype=np.float32),
                )
            )
        if not finished or len(mission) != len(agents):
            data.dropped_incomplete += 1
            continue
        mission.sort(key=lambda e: e.order)
        data.missions.append(mission)
        data.steps += sum(len(e) for e in mission)


def read_logged_episodes(
    paths: Sequence[Path],
    rows: int,
    cols: int,
    max_visit: int,
    reward_cfg: RewardConfig | None = None,
    on_recording: Callable[[int, int], None] | None = None,
) -> LoggedData:
    """Every finished mission episode of the recordings, rewards recomputed under
    ``reward_cfg`` (None: each recording's own config, which reproduces the logged rewards)."""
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
        rcfg = reward_cfg if reward_cfg is not None else cfg.reward
        if rcfg.illegal_rule != cfg.reward.illegal_rule:
            raise ConfigError(
                f"{path}: reward.illegal_rule {rcfg.illegal_rule!r} differs from the recording's "
                f"{cfg.reward.illegal_rule!r}; that changes the flight, not only its rewards"
            )
        fold = MissionFold(cfg, reward_cfg=rcfg, check=False)
        steps = ((o.step, o.parts.reward) for o in fold.run(rec.events()))
        _missions_from_steps(steps, str(path), cfg.agents, data, obs_dim)
        data.recordings.append(str(path))
        if on_recording is not None:
            on_recording(i + 1, len(files))
    return data


@dataclass(frozen=True)
class RecordingPlan:
    """How one recording is learned from, and why."""

    source: str
    estimator: Literal["replay", "importance"]
    reason: str
    missions: int
    """Finished mission episodes it logs."""
    unseen: int
    """Cells (summed over faces) it never photographed."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def plan(
    source: str, complete: bool, unseen: int, missions: Sequence[Sequence[LoggedEpisode]], choice: str
) -> RecordingPlan:
    """Pick the estimator of one recording (see the module docstring)."""
    stochastic = any(bool(np.any(e.behaviour_logp < -1e-9)) for m in missions for e in m)
    n = len(missions)
    if choice == "replay":
        return RecordingPlan(source, "replay", "asked for (--estimator replay)", n, unseen)
    if choice == "importance":
        if not missions:
            raise RecordingError(
                f"{source} logs no finished mission episode to re-weight (--estimator importance)"
            )
        why = "asked for (--estimator importance)" + ("" if stochastic else "; its policy was deterministic")
        return RecordingPlan(source, "importance", why, n, unseen)
    if complete:
        why = "every cell of every face was photographed: the policy flies in the recording, on-policy"
        return RecordingPlan(source, "replay", why, n, unseen)
    if stochastic and missions:
        why = (
            f"{counted(unseen, 'cell')} never photographed and a stochastic behaviour policy: its "
            f"{counted(n, 'mission episode')} {'is' if n == 1 else 'are'} re-weighted"
        )
        return RecordingPlan(source, "importance", why, n, unseen)
    why = (
        f"{counted(unseen, 'cell')} never photographed, but a deterministic behaviour policy "
        "(importance weights would teach nothing): flown in the recording with those cells no-fly"
    )
    return RecordingPlan(source, "replay", why, n, unseen)


def logged_batch(missions: Sequence[Sequence[LoggedEpisode]], obs_dim: int) -> EpisodeBatch:
    """A padded batch of logged mission episodes (one group each), with the behaviour
    log-probabilities."""
    rows = [(g, e) for g, m in enumerate(missions) for e in m]
    n = len(rows)
    t = max([1, *(len(e) for _, e in rows)])
    obs = torch.zeros(n, t, obs_dim)
    actions = torch.zeros(n, t, dtype=torch.int64)
    rewards = torch.zeros(n, t)
    mask = torch.zeros(n, t, dtype=torch.bool)
    illegal = torch.zeros(n, t, dtype=torch.bool)
    logp = torch.zeros(n, t, dtype=torch.float64)
    for i, (_, e) in enumerate(rows):
        k = len(e)
        obs[i, :k] = torch.from_numpy(e.obs)
        actions[i, :k] = torch.from_numpy(e.actions)
        rewards[i, :k] = torch.from_numpy(e.rewards)
        mask[i, :k] = True
        illegal[i, :k] = torch.from_numpy(e.illegal)
        logp[i, :k] = torch.from_numpy(e.behaviour_logp)
    return EpisodeBatch(
        obs,
        actions,
        rewards,
        mask,
        behaviour_logp=logp,
        illegal=illegal,
        on_policy=torch.zeros(n, dtype=torch.bool),
        groups=torch.tensor([g for g, _ in rows], dtype=torch.int64),
        order=torch.tensor([e.order for _, e in rows], dtype=torch.int64),
    )


def concat_batches(parts: Sequence[EpisodeBatch]) -> EpisodeBatch:
    """One batch of all parts (padded to the longest; groups renumbered); a part without
    behaviour log-probabilities is on-policy."""
    t = max(p.mask.shape[1] for p in parts)

    def pad(x: torch.Tensor) -> torch.Tensor:
        extra = t - x.shape[1]
        if extra == 0:
            return x
        return torch.cat([x, torch.zeros((x.shape[0], extra, *x.shape[2:]), dtype=x.dtype)], dim=1)

    def logp(x: EpisodeBatch) -> torch.Tensor:
        return (
            x.behaviour_logp
            if x.behaviour_logp is not None
            else torch.zeros(x.mask.shape, dtype=torch.float64)
        )

    def on(x: EpisodeBatch) -> torch.Tensor:
        if x.on_policy is not None:
            return x.on_policy
        return torch.full((x.n_episodes,), x.behaviour_logp is None, dtype=torch.bool)

    def ill(x: EpisodeBatch) -> torch.Tensor:
        return x.illegal if x.illegal is not None else torch.zeros(x.mask.shape, dtype=torch.bool)

    groups, offset = [], 0
    for p in parts:
        g = p.groups if p.groups is not None else torch.arange(p.n_episodes)
        groups.append(g + offset)
        offset += int(g.max()) + 1 if g.numel() else 0
    return EpisodeBatch(
        obs=torch.cat([pad(p.obs) for p in parts]),
        actions=torch.cat([pad(p.actions) for p in parts]),
        rewards=torch.cat([pad(p.rewards) for p in parts]),
        mask=torch.cat([pad(p.mask) for p in parts]),
        behaviour_logp=torch.cat([pad(logp(p).to(torch.float64)) for p in parts]),
        illegal=torch.cat([pad(ill(p)) for p in parts]),
        on_policy=torch.cat([on(p) for p in parts]),
        groups=torch.cat(groups),
        order=torch.cat(
            [p.order if p.order is not None else torch.zeros(p.n_episodes, dtype=torch.int64) for p in parts]
        ),
    )


@dataclass(frozen=True)
class OfflineConfig:
    """A train-from-log run (written into the checkpoint)."""

    updates: int = 60
    """REINFORCE updates."""
    replay_rollouts: int = 8
    """Mission episodes flown per update inside the replay recordings (spread over them)."""
    logged_per_update: int = 0
    """Logged mission episodes per update of the importance recordings (0 = all of them)."""
    fresh_rollouts: int = 0
    """Mission episodes flown in the simulator with the current network per update."""
    reinforce: ReinforceConfig = field(default_factory=lambda: ReinforceConfig(lr=1e-2))
    """Hyper-parameters (``batch_episodes`` is unused: the batch is the above)."""
    seed: int = 0
    """Seed of the logged-episode draws and of every rollout."""

    def validate(self) -> OfflineConfig:
        if self.updates < 1:
            raise ConfigError(f"bad value for updates: {self.updates}; expected an integer >= 1")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"bad value for seed: {self.seed}; expected an integer 0 .. {MAX_SEED}")
        for name in ("replay_rollouts", "logged_per_update", "fresh_rollouts"):
            if getattr(self, name) < 0:
                raise ConfigError(f"bad value for {name}: {getattr(self, name)}; expected an integer >= 0")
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
    """return_mean: the batch's mean weighted drone-episode return (replay and fresh rollouts
    at weight 1, logged episodes importance-weighted)."""


def train_from_log(
    net: PolicyNetwork,
    cfg: OfflineConfig,
    task: MissionConfig,
    *,
    replay: Sequence[str] = (),
    logged: Sequence[Sequence[LoggedEpisode]] = (),
    engine: Engine = "process",
    workers: int = 1,
    record: RecordPath | None = None,
    progress: Callable[[int, int], None] | None = None,
    train_config: dict[str, Any] | None = None,
) -> OfflineResult:
    """``cfg.updates`` updates from rollouts inside the ``replay`` recordings, the ``logged``
    mission episodes (importance-weighted) and fresh simulated rollouts of ``task``."""
    cfg.validate()
    rows, cols = task.grid.rows, task.grid.cols
    if not replay and not logged and cfg.fresh_rollouts == 0:
        raise RecordingError(
            "nothing to learn from: no recording to replay, no finished episode, no fresh rollouts"
        )
    if replay and cfg.replay_rollouts == 0 and not logged and cfg.fresh_rollouts == 0:
        raise ConfigError("--replay-rollouts 0 leaves nothing to learn from")
    obs_dim = grid.observation_size(rows, cols)
    if net.obs_dim != obs_dim:
        raise RecordingError(
            f"the policy takes observations of size {net.obs_dim}; the recordings' grid gives {obs_dim}"
        )
    net.train()
    opt = make_optimizer(net, cfg.reinforce)
    rng = np.random.default_rng(cfg.seed)
    order: list[int] = []
    curves = Curves()
    tc = train_config or cfg.to_dict()
    seen = 0
    for u in range(cfg.updates):
        data = checkpoint_bytes(net, rows, cols, tc)
        parts: list[EpisodeBatch] = []
        flown = []
        if replay and cfg.replay_rollouts:
            per = [
                cfg.replay_rollouts // len(replay) + (i < cfg.replay_rollouts % len(replay))
                for i in range(len(replay))
            ]
            for i, (source, n) in enumerate(zip(replay, per, strict=True)):
                if n == 0:
                    continue
                rec = (lambda uu, k, i=i: record(uu, 1000 * (i + 1) + k)) if record is not None else None
                eps = fly_update(
                    task,
                    World("replay", source),
                    data,
                    n,
                    u,
                    cfg.seed + 7919 * (i + 1),
                    engine=engine,
                    workers=workers,
                    record=rec,
                )
                flown.extend(eps)
                parts.append(episodes_batch(eps, rows, cols))
        if logged:
            k = len(logged) if cfg.logged_per_update == 0 else min(cfg.logged_per_update, len(logged))
            if k == len(logged):
                idx = list(range(len(logged)))
            else:
                while len(order) < k:
                    order.extend(int(i) for i in rng.permutation(len(logged)))
                idx, order = order[:k], order[k:]
            parts.append(logged_batch([logged[i] for i in idx], obs_dim))
        if cfg.fresh_rollouts:
            eps = fly_update(
                task,
                SIM,
                data,
                cfg.fresh_rollouts,
                u,
                cfg.seed,
                engine=engine,
                workers=workers,
                record=record,
            )
            flown.extend(eps)
            parts.append(episodes_batch(eps, rows, cols))
        batch = parts[0] if len(parts) == 1 else concat_batches(parts)
        st = update(net, opt, batch, cfg.reinforce)
        seen += batch.n_episodes
        summary = summarise(flown) if flown else None
        curves.add(
            seen,
            st.weighted_return_mean,
            st.length_mean,
            st.illegal_rate,
            summary.coverage_mean if summary else math.nan,
            summary.new_per_picture if summary else math.nan,
            st.weight_mean,
            new_features=summary.new_features_mean if summary else math.nan,
        )
        if progress is not None:
            progress(u + 1, cfg.updates)
    net.eval()
    return OfflineResult(net, curves)
