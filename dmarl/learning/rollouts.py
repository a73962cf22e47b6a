"""Rollouts: mission episodes flown with a given policy, one task each, on any engine.

Every rollout is a mission of one episode with a seed of its own (``episode_seed(seed,
update, index)``), flown in a *world*: the simulator of its config, or a recording served
back through replay links (``World("replay", path)``). A task is a pure function of its
fields, so ``fly_episodes`` gives the same results in this process, in worker processes or
on Ray, with any number of workers (``dmarl.parallel``). The policy travels as checkpoint
bytes (a network) or a built-in name, and is rebuilt in the worker from them, so every
engine flies exactly the same weights.

``record`` names a recording to write for the task: each is an ordinary recording of a
one-episode mission, with the checkpoint that flew it attached and, for replay worlds, the
source recording named in its metadata, so ``dmarl replay --verify`` checks it.

This is an edge module: it runs in worker processes and opens recorders itself when asked.
Environments are cached per process (one per world and config, whatever the seed).
Imports: numpy, dmarl (the environment, the mission controller, the recorder lazily).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dmarl.config import MissionConfig, to_dict
from dmarl.core.policy import Policy
from dmarl.mission import EpisodeResult, Mission
from dmarl.parallel import Engine, run_tasks

WorldKind = Literal["sim", "replay"]
Forward = Literal["torch", "numpy"]

EPISODE_BYTES = 2048
"""At least the memory one mission episode of a batch holds while the batch is flown: its
task (about 0.4 KB with its seed) and its result (measured 7 KB for a tiny episode of 10
steps a drone, 100 KB for a house one), all of a batch's at once (``fly_episodes`` returns
them together). Commands refuse a batch whose bound alone outgrows the free memory."""


@dataclass(frozen=True)
class World:
    """Where a rollout is flown."""

    kind: WorldKind = "sim"
    source: str = ""
    """The recording served back (kind 'replay')."""

    @property
    def label(self) -> str:
        return "simulator" if self.kind == "sim" else f"replay of {self.source}"


SIM = World()


@dataclass(frozen=True)
class RolloutTask:
    """One mission episode to fly."""

    cfg: MissionConfig
    """The mission, its ``seed`` this episode's own."""
    world: World
    policy: str
    """A built-in policy name (random, sweep, greedy) or the name recorded for a network."""
    checkpoint: bytes | None = None
    """The network's checkpoint bytes (None for a built-in policy)."""
    record: str = ""
    """Path of a recording to write ('' = none)."""
    forward: Forward = "torch"
    """Which forward pass flies a network: 'torch' (float32, what training differentiates:
    rollouts that train) or 'numpy' (float64, no torch import: evaluation)."""
    env_key: str = ""
    """The cache key of the environment (``environment_key``), computed once for a batch of
    simulator tasks that differ only in their seeds; '' = computed by the task (a replay
    world's config is the recording's, known only then)."""


def episode_seed(seed: int, update: int, index: int) -> int:
    """The mission seed of rollout ``index`` of update ``update`` (independent streams)."""
    return int(np.random.SeedSequence([seed, update, index]).generate_state(1)[0])


_ENVS: dict[str, Any] = {}
_VIEWS: dict[str, Any] = {}
_POLICIES: dict[bytes, Policy] = {}


def _views(source: str) -> Any:
    from dmarl.replay.views import read_views

    if source not in _VIEWS:
        _VIEWS[source] = read_views(Path(source))
    return _VIEWS[source]


def world_config(world: World, cfg: MissionConfig | None, seed: int | None = None) -> MissionConfig:
    """The config a world flies ``cfg``'s task in (a replay world takes the recording's grid,
    drones and pictures, and makes cells it never photographed no-fly; ``cfg`` None = the
    recording's own task)."""
    if world.kind == "sim":
        assert cfg is not None, "the simulator needs a mission config"
        return cfg if seed is None else cfg.replace(seed=seed)
    from dmarl.replay.views import replay_config

    return replay_config(
        _views(world.source), cfg, seed=seed if seed is not None else (cfg.seed if cfg else None)
    )


def replay_metadata(world: World) -> dict[str, str]:
    """Metadata naming the recording a replay world serves (empty for the simulator)."""
    if world.kind == "sim":
        return {}
    views = _views(world.source)
    return {"replay_source": views.source, "replay_source_sha256": views.sha256}


def environment_key(world: World, cfg: MissionConfig) -> str:
    """What the environment of ``world`` for ``cfg`` is cached under (every field but the seed)."""
    return world.kind + "|" + world.source + "|" + json.dumps(to_dict(cfg.replace(seed=0)), sort_keys=True)


def environment(world: World, cfg: MissionConfig, key: str = "") -> Any:
    """The (cached) environment of ``world`` for ``cfg``; its seed is set by each mission.
    ``key``: ``environment_key(world, cfg)`` when the caller has it."""
    from dmarl.env import MissionEnv

    key = key or environment_key(world, cfg)
    env = _ENVS.get(key)
    if env is None:
        if world.kind == "sim":
            env = MissionEnv(cfg)
        else:
            from dmarl.drones.replay import replay_links

            views = _views(world.source)
            links = replay_links(views, cfg.grid, [(d.name, d.face) for d in cfg.drones])
            env = MissionEnv(cfg, links=links)
        if len(_ENVS) >= 8:
            _ENVS.pop(next(iter(_ENVS)))
        _ENVS[key] = env
    return env


def task_policy(task: RolloutTask) -> Policy:
    """The policy of a task, rebuilt from its checkpoint bytes or its name."""
    from dmarl.learning.policies import load_policy

    if task.checkpoint is None:
        return load_policy(task.policy, task.cfg)
    key = hashlib.sha256(task.checkpoint).digest() + task.policy.encode() + task.forward.encode()
    pol = _POLICIES.get(key)
    if pol is None:
        from dmarl.learning.policies import NetworkPolicy

        if task.forward == "numpy":
            from dmarl.learning.weights import read_weights

            pol = NetworkPolicy(read_weights(task.checkpoint, task.policy), task.policy)
        else:
            from dmarl.learning import checkpoint as ck

            pol = NetworkPolicy(ck.from_bytes(task.checkpoint, task.policy), task.policy)
        if len(_POLICIES) >= 4:
            _POLICIES.pop(next(iter(_POLICIES)))
        _POLICIES[key] = pol
    return pol


def fly_task(task: RolloutTask) -> EpisodeResult:
    """Fly one task (a top-level function: engines call it in their workers)."""
    cfg = world_config(task.world, task.cfg)
    env = environment(task.world, cfg, task.env_key)
    policy = task_policy(task)
    if not task.record:
        return Mission(cfg, policy, env=env).run(1).episodes[0]
    from dmarl.log.mcap_io import RecordingWriter
    from dmarl.mission import recording_metadata

    meta = {**recording_metadata(cfg, policy), **replay_metadata(task.world)}
    attachments = (
        []
        if policy.checkpoint is None
        else [("policy.safetensors", "application/octet-stream", policy.checkpoint)]
    )
    path = Path(task.record)
    path.parent.mkdir(parents=True, exist_ok=True)
    with RecordingWriter(path, meta, attachments) as writer:
        return Mission(cfg, policy, sink=writer, env=env).run(1).episodes[0]


def fly_episodes(
    tasks: Sequence[RolloutTask],
    engine: Engine = "process",
    workers: int = 1,
    on_done: Callable[[int, int], None] | None = None,
) -> list[EpisodeResult]:
    """Fly every task; results in task order, the same on every engine."""
    results = run_tasks(fly_task, list(tasks), engine, workers, on_done)
    return [dataclasses.replace(r, episode=i) for i, r in enumerate(results)]


def make_tasks(
    cfg: MissionConfig,
    world: World,
    policy_name: str,
    checkpoint: bytes | None,
    seeds: Sequence[int],
    record: Callable[[int], str] | None = None,
    forward: Forward = "torch",
) -> list[RolloutTask]:
    """One task per seed; the scene stays the one of ``cfg`` (``scene.seed`` pinned) while
    every episode gets its own mission seed, so each recording names the scene it was flown in."""
    pinned = cfg.replace(scene=dataclasses.replace(cfg.scene, seed=cfg.scene_seed))
    key = environment_key(world, pinned) if world.kind == "sim" else ""  # a sim task flies cfg as is
    return [
        RolloutTask(
            pinned.replace(seed=s), world, policy_name, checkpoint, record(i) if record else "", forward, key
        )
        for i, s in enumerate(seeds)
    ]
