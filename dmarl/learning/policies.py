"""Policies a mission can fly: random, sweep, greedy, and the shared network.

Every policy answers ``act(agent, obs, legal, rng)`` with the action, the behaviour
probabilities over the 4 actions and the log-probability of the action taken; these are
recorded with every step so offline learning can re-weight logged episodes.
``load_policy(spec, cfg)`` resolves a CLI ``--policy`` value.
Imports: numpy, safetensors (numpy API); torch lazily (the untrained network and training).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from dmarl.config import MissionConfig
from dmarl.core import grid
from dmarl.core.policy import ActionChoice, Obs, Policy
from dmarl.errors import CheckpointError
from dmarl.learning.weights import (
    Weights,
    check_grid,
    check_visit_scale,
    parse_metadata,
    read_checkpoint_file,
    read_weights,
    visit_scale,
)

if TYPE_CHECKING:
    from dmarl.learning.checkpoint import Checkpoint


def _deterministic(action: int) -> ActionChoice:
    probs = [0.0] * grid.N_ACTIONS
    probs[action] = 1.0
    return ActionChoice(action, (probs[0], probs[1], probs[2], probs[3]), 0.0)


class RandomPolicy:
    """Uniform over the 4 actions, legal or not (the paper's untrained baseline)."""

    name = "random"
    checkpoint = None

    def reset(self, starts: dict[str, grid.Cell]) -> None:
        pass

    def act(self, agent: str, obs: Obs, legal: tuple[bool, ...], rng: np.random.Generator) -> ActionChoice:
        a = int(rng.integers(grid.N_ACTIONS))
        return ActionChoice(a, (0.25, 0.25, 0.25, 0.25), math.log(0.25))


class SweepPolicy:
    """Boustrophedon over the face from the start cell (the classic survey pattern)."""

    name = "sweep"
    checkpoint = None

    def __init__(self, rows: int, cols: int) -> None:
        self.rows, self.cols = rows, cols
        self.starts: dict[str, grid.Cell] = {}

    def reset(self, starts: dict[str, grid.Cell]) -> None:
        self.starts = dict(starts)

    def act(self, agent: str, obs: Obs, legal: tuple[bool, ...], rng: np.random.Generator) -> ActionChoice:
        cell = grid.decode_cell(obs, self.rows, self.cols)
        return _deterministic(grid.sweep_action(cell, self.rows, self.cols, self.starts.get(agent, cell)))


class GreedyPolicy:
    """Move to the least-visited legal neighbour (ties: Left, Right, Up, Down order)."""

    name = "greedy"
    checkpoint = None

    def __init__(self, rows: int, cols: int) -> None:
        self.rows, self.cols = rows, cols

    def reset(self, starts: dict[str, grid.Cell]) -> None:
        pass

    def act(self, agent: str, obs: Obs, legal: tuple[bool, ...], rng: np.random.Generator) -> ActionChoice:
        n = self.rows * self.cols
        cell = grid.decode_cell(obs, self.rows, self.cols)
        visits = obs[n:]
        best, best_v = -1, math.inf
        for a in range(grid.N_ACTIONS):
            if not legal[a]:
                continue
            r, c = grid.move(cell, a)
            v = float(visits[r * self.cols + c])
            if v < best_v:
                best, best_v = a, v
        return _deterministic(best)


class NetworkPolicy:
    """The shared policy network; actions sampled from its softmax (never argmax).

    Built from a torch :class:`~dmarl.learning.checkpoint.Checkpoint` it runs the network's
    own float32 forward pass (training flies this way); built from
    :class:`~dmarl.learning.weights.Weights` (``load_policy`` of a checkpoint file or the
    shipped default) it runs the float64 numpy forward pass and never imports torch.
    """

    def __init__(self, ckpt: Checkpoint | Weights, name: str) -> None:
        self.ckpt = ckpt
        self.name = name
        self.engine = "numpy" if isinstance(ckpt, Weights) else "torch"
        """Which forward pass computes the probabilities: 'torch' (float32) or 'numpy' (float64)."""
        if not isinstance(ckpt, Weights):
            import torch

            self._torch = torch
            self.net = ckpt.network
            self._layers = _torch_layers(self.net)

    @property
    def checkpoint(self) -> bytes | None:
        return self.ckpt.data

    def reset(self, starts: dict[str, grid.Cell]) -> None:
        pass

    def probabilities(self, obs: Obs) -> npt.NDArray[np.float64]:
        if isinstance(self.ckpt, Weights):
            return self.ckpt.probabilities(obs)
        torch = self._torch
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32))
        if self._layers is None:
            with torch.no_grad():
                p = self.net(x)
        else:  # the network's own kernels, without the module calls around them
            linear = torch.nn.functional.linear
            *hidden, (w_out, b_out) = self._layers
            for w, b in hidden:
                x = linear(x, w, b).tanh_()
            p = linear(x, w_out, b_out).softmax(-1)
        return np.asarray(p.numpy(), dtype=np.float64)  # float32 to float64: exact

    def act(self, agent: str, obs: Obs, legal: tuple[bool, ...], rng: np.random.Generator) -> ActionChoice:
        choice = choose(self.probabilities(obs), rng)
        if choice is None:
            raise CheckpointError(
                f"policy {self.name} gives no probabilities ({self.probabilities(obs).tolist()}): "
                "its weights are not a usable network; retrain it or use another checkpoint"
            )
        return choice


def choose(p: npt.NDArray[np.float64], rng: np.random.Generator) -> ActionChoice | None:
    """The action drawn from the (4,) weights ``p`` normalised, with its probabilities and
    log-probability; None when ``p`` is no distribution (negative, not finite, or all 0).

    The arithmetic of ``choose_reference`` on Python floats (a network step costs more in
    numpy's call overheads than in its sums): the same sequential sums, divisions and
    right-side search, so bit for bit the same answer from the same generator state.
    """
    w = p.tolist()
    total = 0.0
    for x in w:
        total += x
    if not (math.isfinite(total) and total > 0 and all(x >= 0 for x in w)):
        return None
    q = [x / total for x in w]
    cdf = []
    acc = 0.0
    for x in q:
        acc += x
        cdf.append(acc)
    last = cdf[-1]
    u = rng.random()
    a = sum(1 for c in cdf if c / last <= u)  # u < 1 = cdf[-1] / last, so a < len(q)
    return ActionChoice(a, (q[0], q[1], q[2], q[3]), math.log(max(q[a], 1e-300)))


def choose_reference(p: npt.NDArray[np.float64], rng: np.random.Generator) -> ActionChoice | None:
    """``choose`` in numpy (its definition: normalise, then ``sample``)."""
    total = float(p.sum())
    if not (math.isfinite(total) and total > 0 and bool(np.all(p >= 0))):
        return None
    p = p / total
    a = sample(p, rng)
    return ActionChoice(
        a, (float(p[0]), float(p[1]), float(p[2]), float(p[3])), float(math.log(max(p[a], 1e-300)))
    )


def _torch_layers(net: Any) -> list[tuple[Any, Any]] | None:
    """The (weight, bias) parameters of a :class:`~dmarl.learning.network.PolicyNetwork`
    whose body is exactly Linear, Tanh, ..., Linear, detached (views of the parameters'
    storage, so an optimiser's in-place updates are seen, and no graph is built); None for
    any other network (it is called)."""
    from torch import nn

    body = getattr(net, "body", None)
    if type(net).forward is not _network_forward() or not isinstance(body, nn.Sequential):
        return None
    mods = list(body)
    if not mods or len(mods) % 2 != 1:
        return None
    layers = []
    for i, m in enumerate(mods):
        if i % 2 == 1:
            if type(m) is not nn.Tanh:
                return None
            continue
        if type(m) is not nn.Linear or not isinstance(m, nn.Linear) or m.bias is None:
            return None
        layers.append((m.weight.detach(), m.bias.detach()))
    return layers


def _network_forward() -> Any:
    from dmarl.learning.network import PolicyNetwork

    return PolicyNetwork.forward


def sample(p: npt.NDArray[np.float64], rng: np.random.Generator) -> int:
    """``int(rng.choice(len(p), p=p))`` for probabilities that sum to 1, without its checks:
    the same draw (one ``rng.random()``) and the same arithmetic (normalised cumulative sum,
    right-side search), so the same action from the same generator state."""
    cdf = np.cumsum(p)
    cdf /= cdf[-1]
    return int(np.searchsorted(cdf, rng.random(), side="right"))


def default_checkpoint_path(rows: int, cols: int, preset: str | None = None) -> Path | None:
    """The trained checkpoint shipped in the package for this preset (a policy learns the
    object it was trained on), else for this grid size, if any."""
    from importlib import resources

    data = resources.files("dmarl") / "data"
    names = ([f"policy_{preset}.safetensors"] if preset else []) + [f"policy_{rows}x{cols}.safetensors"]
    for name in names:
        path = Path(str(data / name))
        if path.is_file():
            return path
    return None


POLICY_NAMES = ("default", "random", "sweep", "greedy", "untrained")


def load_policy(spec: str, cfg: MissionConfig, seed: int = 0) -> Policy:
    """Resolve a ``--policy`` value: a name in POLICY_NAMES or a checkpoint path.

    ``default`` is the trained checkpoint shipped for the mission's preset or grid size;
    where none ships for it, or the shipped one was trained with another
    ``reward.max_visit``, it falls back to ``sweep`` (:func:`default_checkpoint` says why:
    tell the user). A checkpoint file trained for another grid or ``max_visit`` is refused.
    """
    rows, cols = cfg.grid.rows, cfg.grid.cols
    if not spec:
        raise CheckpointError(
            f"--policy is empty: give one of {', '.join(POLICY_NAMES)}, or a checkpoint file"
        )
    if spec == "random":
        return RandomPolicy()
    if spec == "sweep":
        return SweepPolicy(rows, cols)
    if spec == "greedy":
        return GreedyPolicy(rows, cols)
    if spec == "untrained":
        import torch

        from dmarl.learning import checkpoint as ck
        from dmarl.learning.network import PolicyNetwork

        net = PolicyNetwork(grid.observation_size(rows, cols), generator=torch.Generator().manual_seed(seed))
        data = ck.to_bytes(net, (rows, cols), {"untrained": True, "seed": seed})
        return NetworkPolicy(ck.from_bytes(data, "untrained network"), "untrained")
    if spec == "default":
        path, _ = default_checkpoint(cfg)
        if path is None:
            return SweepPolicy(rows, cols)
        return NetworkPolicy(_read(path), f"default:{path.name}")
    path = Path(spec)
    if not path.exists():
        if path.suffix == ".safetensors" or "/" in spec or "\\" in spec:
            raise CheckpointError(f"checkpoint {spec} not found: check the path")
        raise CheckpointError(
            f"unknown policy {spec!r}: expected one of {', '.join(POLICY_NAMES)} or a checkpoint file"
        )
    weights = _read(path)
    check_grid(weights.meta.grid, rows, cols, str(path))
    check_visit_scale(weights.meta.train_config, cfg.reward.max_visit, str(path))
    return NetworkPolicy(weights, str(path))


def default_checkpoint(cfg: MissionConfig) -> tuple[Path | None, str]:
    """(the shipped checkpoint ``--policy default`` flies on this mission, "") or (None, why
    none fits: then ``default`` flies ``sweep``)."""
    rows, cols = cfg.grid.rows, cfg.grid.cols
    path = default_checkpoint_path(rows, cols, cfg.preset)
    if path is None:
        return None, f"no trained policy ships for a {rows}x{cols} grid"
    trained = visit_scale(parse_metadata(read_checkpoint_file(path), str(path)).train_config)
    if trained is not None and trained != cfg.reward.max_visit:
        return None, (
            f"the trained policy shipped for a {rows}x{cols} grid was trained with reward.max_visit "
            f"{trained}, this mission's is {cfg.reward.max_visit}"
        )
    return path, ""


def _read(path: Path) -> Weights:
    return read_weights(read_checkpoint_file(path), str(path))


def policy_spec(spec: str, cfg: MissionConfig, seed: int = 0) -> tuple[str, bytes | None]:
    """A ``--policy`` value as rollouts carry it: (name, checkpoint bytes) for a network,
    (name, None) for a built-in policy (``default`` without a shipped checkpoint: sweep)."""
    pol = load_policy(spec, cfg, seed)
    return pol.name, pol.checkpoint
