"""Pretraining: REINFORCE on the vectorised grid world (the paper's first stage).

Each update is one batch of ``batch_episodes`` episodes stepping at once in a
``VecGridWorld``; the network picks every episode's action in one forward pass (float32
numpy on the network's own parameters), actions are sampled from its softmax with an
explicit ``numpy.random.Generator`` seeded from the run's seed, and the update
(``numpy_update``) is ``dmarl.learning.reinforce.update``'s (the same loss, advantages,
clipping and :class:`dmarl.learning.adam.Adam` step: torch.optim.Adam's arithmetic, without
its second of imports) with the gradient written out in numpy from the activations the
rollout kept, instead of a second forward pass through torch and autograd. ``pretrain_naive`` is the
same algorithm as a plain per-step Python loop (one episode, one step, one forward pass at
a time, torch's update), kept as the reference and the benchmark baseline (tools/bench_train.py).
Pure: no I/O and no clock; progress is reported through a callback. Imports: torch,
numpy, dmarl.core, dmarl.learning.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any, cast

import numpy as np
import numpy.typing as npt
import torch

from dmarl.config import MAX_SEED
from dmarl.learning.adam import Adam
from dmarl.learning.curves import Curves
from dmarl.learning.gridworld import GridWorld, GridWorldConfig, VecGridWorld
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.reinforce import (
    EpisodeBatch,
    ReinforceConfig,
    UpdateStats,
    advantages,
    make_optimizer,
    step_with_gradients,
    unit_weights,
    update,
)

Progress = Callable[[int, int], None]
"""Called as progress(episodes_done, episodes_total) after each update."""


@dataclass(frozen=True)
class PretrainConfig:
    """Everything a pretraining run depends on (written into the checkpoint)."""

    episodes: int = 10_000
    """Episodes in total; updates = ceil(episodes / batch_episodes)."""
    world: GridWorldConfig = field(default_factory=GridWorldConfig)
    """The grid world and its visit-only reward."""
    reinforce: ReinforceConfig = field(default_factory=ReinforceConfig)
    """REINFORCE hyper-parameters."""
    hidden: tuple[int, ...] = (64,)
    """Hidden layer widths of a fresh network."""
    seed: int = 0
    """Seed of the network's initialisation and of every sampled action and start cell."""

    def validate(self) -> PretrainConfig:
        from dmarl.errors import ConfigError

        if self.episodes < 1:
            raise ConfigError(f"bad value for episodes: {self.episodes}; expected an integer >= 1")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"bad value for hidden: {self.hidden}; expected widths >= 1")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"bad value for seed: {self.seed}; expected an integer 0 .. {MAX_SEED}")
        self.world.validate()
        self.reinforce.validate()
        return self

    @property
    def updates(self) -> int:
        return math.ceil(self.episodes / self.reinforce.batch_episodes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stage"] = "pretrain"
        return d


@dataclass
class PretrainResult:
    net: PolicyNetwork
    curves: Curves


@dataclass(frozen=True)
class RolloutStats:
    coverage: npt.NDArray[np.float64]
    """Share of cells visited per episode (n,)."""
    clean_full: npt.NDArray[np.bool_]
    """True where the episode covered every cell with no illegal move (n,)."""


_ROLLOUT_TAG = 0x5EED
"""Domain tag of the numpy stream of a pretraining run's sampled actions and start cells."""


def numpy_rng(generator: torch.Generator | np.random.Generator) -> np.random.Generator:
    """A numpy generator for rollouts: the one given, or one seeded by a single draw of a
    torch generator (so a seeded torch generator still fixes every rollout)."""
    if isinstance(generator, np.random.Generator):
        return generator
    seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    return np.random.default_rng(np.random.SeedSequence([seed, _ROLLOUT_TAG]))


def _layers(net: PolicyNetwork) -> list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]]:
    """The network's (weight, bias) per linear layer as numpy views of its parameters (they
    follow the optimiser's in-place updates); tanh between them, as ``PolicyNetwork`` is."""
    mods = list(net.body)
    linear = [m for m in mods if isinstance(m, torch.nn.Linear)]
    if len(mods) != 2 * len(linear) - 1 or not all(isinstance(m, torch.nn.Tanh) for m in mods[1::2]):
        raise ValueError("rollout expects PolicyNetwork's layers: Linear, then (Tanh, Linear) repeated")
    return [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in linear]


class _Forward:
    """The network's unnormalised cumulative action probabilities, float32 numpy: for each
    row, ``cumsum(exp(z - max z))`` of the logits ``z`` (linear layers with tanh between).

    Each layer writes into a buffer of its own, reused every step: the same operations as
    ``x @ w.T + b``, tanh, ``x.max`` and ``np.cumsum`` on fresh arrays, so the same bits
    (tested), without an allocation per operation in the rollout's inner loop."""

    def __init__(self, net: PolicyNetwork, rows: int) -> None:
        self.layers = [(w.T, b) for w, b in _layers(net)]
        self.buffers = [np.empty((rows, wt.shape[1]), dtype=np.float32) for wt, _ in self.layers]
        self.n_actions = self.layers[-1][0].shape[1]

    def cumulative(
        self, obs: npt.NDArray[np.float32], outs: list[npt.NDArray[np.float32]] | None = None
    ) -> npt.NDArray[np.float32]:
        """``outs``: where each layer writes its output (after tanh; the last one, the logits)
        instead of the reused buffers (C-contiguous (rows, width) arrays; the same bits)."""
        x = obs
        last = len(self.layers) - 1
        for k, (wt, b) in enumerate(self.layers):
            y = self.buffers[k] if outs is None else outs[k]
            np.matmul(x, wt, out=y)
            np.add(y, b, out=y)
            if k < last:
                np.tanh(y, out=y)
            x = y
        top = x[:, :1]
        for j in range(1, self.n_actions):  # the row maxima, column by column (exact, as x.max)
            top = np.maximum(top, x[:, j : j + 1])
        out: npt.NDArray[np.float32] = np.add.accumulate(np.exp(x - top), axis=1)  # = np.cumsum
        return out


@dataclass
class Steps:
    """A rollout's steps, time-major: step t of episode i at [t, i]. What a pretraining update
    needs, the network's activations included, so that it runs no second forward pass."""

    obs: npt.NDArray[np.float32]
    """Observations before each move (T, n, D); (0, n, D) when not kept."""
    actions: npt.NDArray[np.int64]
    """(T, n)"""
    rewards: npt.NDArray[np.float32]
    """(T, n), 0 after an episode ended"""
    mask: npt.NDArray[np.bool_]
    """True where the step happened (T, n)."""
    illegal: npt.NDArray[np.bool_]
    """(T, n)"""
    layers: list[npt.NDArray[np.float32]]
    """Each layer's output at every step, (T, n, width): the hidden layers after tanh, then
    the logits (empty when not kept)."""

    def batch(self) -> EpisodeBatch:
        """The steps as an ``EpisodeBatch`` (episode-major (n, T), contiguous)."""

        def bt(a: npt.NDArray[Any]) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a.swapaxes(0, 1)))

        return EpisodeBatch(
            obs=bt(self.obs),
            actions=bt(self.actions),
            rewards=bt(self.rewards),
            mask=bt(self.mask),
            illegal=bt(self.illegal),
        )


def rollout(
    net: PolicyNetwork,
    env: VecGridWorld,
    generator: torch.Generator | np.random.Generator,
    keep_obs: bool = True,
) -> tuple[EpisodeBatch, RolloutStats]:
    """Run ``env.n`` whole episodes at once with actions sampled from ``net``'s softmax.

    The network's forward pass runs in float32 numpy on its own parameters and each action
    is drawn by inverting the cumulative probabilities with one uniform number: an exact
    sample of the network's policy, without torch's per-call overhead in the inner loop.
    ``keep_obs`` False (an evaluation: no update follows) keeps no observations, the batch's
    ``obs`` is empty (B, 0, D), and the memory is that of one step's (the draws are the same)."""
    steps, stats = rollout_steps(net, env, generator, keep=keep_obs, activations=False)
    return steps.batch(), stats


def rollout_steps(
    net: PolicyNetwork,
    env: VecGridWorld,
    generator: torch.Generator | np.random.Generator,
    keep: bool = True,
    activations: bool | None = None,
) -> tuple[Steps, RolloutStats]:
    """``rollout``'s episodes as time-major :class:`Steps`; ``keep`` also keeps every
    observation, and ``activations`` (default: as ``keep``) every layer's activations, both
    needed by :func:`numpy_update`."""
    rng = numpy_rng(generator)
    forward = _Forward(net, env.n)
    ones = np.ones(forward.n_actions, dtype=np.int64)
    widths = [b.shape[0] for _, b in forward.layers]
    cap = env.cfg.max_steps
    # written step by step: one copy of the observations (pages of unused steps are never touched)
    store = (
        [np.empty((cap, env.n, w), dtype=np.float32) for w in widths]
        if (keep if activations is None else activations)
        else []
    )
    obs_store = np.empty((cap if keep else 0, env.n, env.cfg.obs_dim), dtype=np.float32)
    obs = env.reset(rng)
    act_l, rew_l, mask_l, ill_l = [], [], [], []
    any_illegal = np.zeros(env.n, dtype=bool)
    t = 0
    while t < cap:
        alive = env.active
        if keep:
            obs_store[t] = obs
        cdf = forward.cumulative(obs, [a[t] for a in store] if store else None)
        u = rng.random((env.n, 1)) * cdf[:, -1:]
        actions = (cdf <= u) @ ones  # the count of cumulative probabilities <= u
        out = env.step(actions)
        act_l.append(actions)
        rew_l.append(out.reward)
        mask_l.append(alive)
        ill_l.append(out.illegal)
        any_illegal |= out.illegal
        obs = out.obs
        t += 1
        if not env.active.any():
            break
    steps = Steps(
        obs=obs_store[:t],
        actions=np.stack(act_l).astype(np.int64),
        rewards=np.stack(rew_l),
        mask=np.stack(mask_l),
        illegal=np.stack(ill_l),
        layers=[a[:t] for a in store],
    )
    cov = env.coverage()
    return steps, RolloutStats(coverage=cov, clean_full=(cov >= 1.0) & ~any_illegal)


def numpy_update(
    net: PolicyNetwork, optimizer: torch.optim.Optimizer, steps: Steps, cfg: ReinforceConfig
) -> UpdateStats:
    """``dmarl.learning.reinforce.update`` on a rollout's :class:`Steps`, its gradient
    written out in float32 numpy from the activations the rollout kept (no second forward
    pass, no autograd; the steps that did not happen get a zero gradient): the same loss,
    advantages, clipping and Adam step, its gradient equal to autograd's up to float32
    rounding (tested).

    The loss of every row that happened, with ``c`` = ``entropy_coef`` and N rows:
    ``-(1/B) sum A log pi(a) - (c/N) sum H``. Its gradient by the logits z is
    ``(A/B) (pi - onehot(a)) + (c/N) pi (log pi + H)``, then back through the layers
    (tanh' = 1 - tanh^2)."""
    if steps.obs.shape[0] != steps.mask.shape[0] or len(steps.layers) != len(net.body) // 2 + 1:
        raise ValueError(
            "numpy_update needs the steps of rollout_steps(keep=True): observations and activations"
        )
    mask_bt = torch.from_numpy(np.ascontiguousarray(steps.mask.T))
    rewards_bt = torch.from_numpy(np.ascontiguousarray(steps.rewards.T))
    adv, w = advantages(rewards_bt, mask_bt, cfg.gamma, cfg.baseline, is_clip=cfg.is_clip)
    sel = steps.mask.reshape(-1)
    n_rows = int(sel.sum())
    n_episodes = steps.mask.shape[1]
    acts = [steps.obs.reshape(sel.size, -1)] + [a.reshape(sel.size, -1) for a in steps.layers]
    z = acts.pop()[sel]
    a = steps.actions.reshape(-1)[sel]
    rows = np.arange(n_rows)
    # log_softmax as torch computes it: z - max - log(sum(exp(z - max)))
    shifted = z - z.max(axis=1, keepdims=True)
    logp_all = shifted - np.log(np.exp(shifted).sum(axis=1, keepdims=True))
    p = np.exp(logp_all)
    entropy = -(p * logp_all).sum(axis=1)
    coef = adv.numpy().T.reshape(-1)[sel].astype(np.float32) / np.float32(max(1, n_episodes))
    g_rows = p * coef[:, None]
    g_rows[rows, a] -= coef
    loss = -float((logp_all[rows, a] * coef).sum(dtype=np.float64))
    if cfg.entropy_coef:
        scale = np.float32(cfg.entropy_coef / max(1, n_rows))
        g_rows += scale * p * (logp_all + entropy[:, None])
        loss -= cfg.entropy_coef * float(entropy.sum(dtype=np.float64)) / max(1, n_rows)
    # back through the layers on every step's row, 0 on the steps that did not happen: no
    # copy of the observations (the largest array of a big grid), the activations read in place
    g = np.zeros((sel.size, z.shape[1]), dtype=np.float32)
    g[sel] = g_rows
    linear = [m for m in net.body if isinstance(m, torch.nn.Linear)]
    for k in range(len(linear) - 1, -1, -1):
        layer = linear[k]
        layer.weight.grad = torch.from_numpy(g.T @ acts[k])
        layer.bias.grad = torch.from_numpy(g.sum(axis=0))
        if k:
            g = (g @ layer.weight.detach().numpy()) * (np.float32(1.0) - acts[k] * acts[k])
    norm = step_with_gradients(net, optimizer, cfg)
    m = steps.mask
    n_steps = max(1, n_rows)
    returns = (steps.rewards.astype(np.float64) * m).sum(axis=0)
    stats: dict[str, float] = {
        "return_mean": float(returns.mean()),
        "length_mean": float(m.sum(axis=0).astype(np.float32).mean()),
        "entropy": float(entropy.sum(dtype=np.float64)) / n_steps,
        "illegal_rate": float((steps.illegal & m).sum()) / n_steps,
    }
    if unit_weights(None, cfg.is_clip):
        stats["weight_mean"] = 1.0
        stats["weighted_return_mean"] = stats["return_mean"]
    else:
        stats["weight_mean"] = float(w[mask_bt].mean())
        stats["weighted_return_mean"] = float((rewards_bt.to(torch.float64) * mask_bt * w).sum(-1).mean())
    return UpdateStats(loss=loss, grad_norm=norm, **stats)


def update_bytes(cfg: PretrainConfig) -> int:
    """About the memory one update holds: every observation of a batch once (float32, as the
    rollout writes them), and for each layer's width its activations at every step, their
    gradient and the backward pass's two temporaries. It grows with the square of the cells
    (moves and observation size both grow with them): a 10x10 grid takes about 0.04 GB, a
    100x100 one about 160 GB (measured peaks above the process's own 0.22 GB: 0.37 GB at 20x20
    and 1.52 GB at 30x30, against 0.35 and 1.50 estimated)."""
    b = min(cfg.reinforce.batch_episodes, cfg.episodes)
    steps, dim = cfg.world.max_steps, cfg.world.obs_dim
    return 4 * b * steps * (dim + 4 * sum(cfg.hidden) + 4 * 5)


def evaluation_bytes(world: GridWorldConfig, hidden: Sequence[int], episodes: int) -> int:
    """About the memory :func:`evaluate_gridworld` holds: all its episodes at once, each with
    its visits and observations (about 40 bytes a cell) and every step's records (about 32
    bytes a move). Measured peaks above the process's own: 0.93 GB for 1,000,000 episodes of
    2x3 (14 moves), 1.30 GB for 200,000 of 3x3 (200 moves), 0.20 GB for 20,000 of 10x10 (202
    moves), against 1.01, 1.42 and 0.22 estimated."""
    return 4 * episodes * (10 * world.cells + 8 * world.max_steps + sum(hidden) + 16)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """numpy's BLAS on one thread for the duration (the previous limits restored after).

    Pretraining's products are small (a batch's rows by a layer's width): a second BLAS
    thread made ``dmarl pretrain`` 2-3x slower here while another process used the other
    core, and OpenBLAS splits a product's sum between its threads, so the trained bits
    would depend on the machine's core count (torch's own threads are ``--threads``)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def new_network(cfg: PretrainConfig, generator: torch.Generator) -> PolicyNetwork:
    return PolicyNetwork(cfg.world.obs_dim, cfg.hidden, generator=generator)


def pretrain(
    cfg: PretrainConfig,
    net: PolicyNetwork | None = None,
    progress: Progress | None = None,
) -> PretrainResult:
    """Pretrain ``net`` (or a fresh network) for ``cfg.episodes`` episodes, vectorised."""
    cfg.validate()
    gen = torch.Generator().manual_seed(cfg.seed)
    net = net if net is not None else new_network(cfg, gen)
    _check_fits(net, cfg)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, _ROLLOUT_TAG]))
    # torch.optim.Adam's arithmetic without torch.optim's import of torch._dynamo (dmarl.learning.adam)
    opt = cast("torch.optim.Optimizer", Adam(net.parameters(), cfg.reinforce.lr))
    curves = Curves()
    done = 0
    envs: dict[int, VecGridWorld] = {}
    with one_blas_thread():
        while done < cfg.episodes:
            n = min(cfg.reinforce.batch_episodes, cfg.episodes - done)
            env = envs[n] if n in envs else envs.setdefault(n, VecGridWorld(cfg.world, n))
            steps, rs = rollout_steps(net, env, rng)
            st = numpy_update(net, opt, steps, cfg.reinforce)
            del steps  # not held while the next batch is flown
            done += n
            curves.add(done, st.return_mean, st.length_mean, st.illegal_rate, float(rs.coverage.mean()))
            if progress is not None:
                progress(done, cfg.episodes)
    net.eval()
    return PretrainResult(net, curves)


def _pad_episodes(
    episodes: list[tuple[list[np.ndarray], list[int], list[float], list[bool]]], obs_dim: int
) -> EpisodeBatch:
    n = len(episodes)
    t = max(len(e[1]) for e in episodes)
    obs = torch.zeros(n, t, obs_dim)
    actions = torch.zeros(n, t, dtype=torch.int64)
    rewards = torch.zeros(n, t)
    mask = torch.zeros(n, t, dtype=torch.bool)
    illegal = torch.zeros(n, t, dtype=torch.bool)
    for b, (o, a, r, ill) in enumerate(episodes):
        k = len(a)
        obs[b, :k] = torch.from_numpy(np.stack(o))
        actions[b, :k] = torch.tensor(a)
        rewards[b, :k] = torch.tensor(r)
        mask[b, :k] = True
        illegal[b, :k] = torch.tensor(ill)
    return EpisodeBatch(obs, actions, rewards, mask, illegal=illegal)


def pretrain_naive(
    cfg: PretrainConfig,
    net: PolicyNetwork | None = None,
    progress: Progress | None = None,
) -> PretrainResult:
    """The same algorithm as ``pretrain`` as a plain per-step Python loop (reference)."""
    cfg.validate()
    gen = torch.Generator().manual_seed(cfg.seed)
    net = net if net is not None else new_network(cfg, gen)
    _check_fits(net, cfg)
    opt = make_optimizer(net, cfg.reinforce)
    world = GridWorld(cfg.world)
    fixed = cfg.world.start_cell()
    curves = Curves()
    done = 0
    while done < cfg.episodes:
        n = min(cfg.reinforce.batch_episodes, cfg.episodes - done)
        episodes = []
        coverage = 0.0
        for _ in range(n):
            if fixed is None:
                i = int(torch.randint(cfg.world.cells, (1,), generator=gen))
                start = (i // cfg.world.cols, i % cfg.world.cols)
            else:
                start = fixed
            obs = world.reset(start)
            o_l, a_l, r_l, ill_l = [], [], [], []
            finished = False
            while not finished:
                with torch.no_grad():
                    probs = net(torch.from_numpy(obs))
                a = int(torch.multinomial(probs, 1, generator=gen))
                nxt, r, finished, illegal = world.step(a)
                o_l.append(obs)
                a_l.append(a)
                r_l.append(r)
                ill_l.append(illegal)
                obs = nxt
            coverage += float(np.count_nonzero(world.visits)) / world.visits.size
            episodes.append((o_l, a_l, r_l, ill_l))
        st = update(net, opt, _pad_episodes(episodes, cfg.world.obs_dim), cfg.reinforce)
        done += n
        curves.add(done, st.return_mean, st.length_mean, st.illegal_rate, coverage / n)
        if progress is not None:
            progress(done, cfg.episodes)
    net.eval()
    return PretrainResult(net, curves)


def _check_fits(net: PolicyNetwork, cfg: PretrainConfig) -> None:
    from dmarl.errors import CheckpointError

    if net.obs_dim != cfg.world.obs_dim:
        raise CheckpointError(
            f"the initial network takes observations of size {net.obs_dim} but a "
            f"{cfg.world.rows}x{cfg.world.cols} grid needs {cfg.world.obs_dim}: give --init a "
            f"checkpoint trained for a {cfg.world.rows}x{cfg.world.cols} grid, or --init none"
        )


@dataclass(frozen=True)
class GridEvaluation:
    """Sampled (not argmax) episodes of a policy in the grid world."""

    episodes: int
    clean_full_rate: float
    """Share of episodes that covered every cell with no illegal move."""
    coverage_mean: float
    illegal_per_episode: float
    length_mean: float
    return_mean: float


def evaluate_gridworld(
    net: PolicyNetwork,
    world: GridWorldConfig,
    episodes: int,
    generator: torch.Generator | np.random.Generator,
) -> GridEvaluation:
    """Run ``episodes`` sampled episodes at once and summarise them."""
    env = VecGridWorld(world, episodes)
    with one_blas_thread():
        batch, rs = rollout(net, env, generator, keep_obs=False)
    m = batch.mask
    assert batch.illegal is not None
    return GridEvaluation(
        episodes=episodes,
        clean_full_rate=float(rs.clean_full.mean()),
        coverage_mean=float(rs.coverage.mean()),
        illegal_per_episode=float((batch.illegal & m).sum(-1).to(torch.float32).mean()),
        length_mean=float(m.sum(-1).to(torch.float32).mean()),
        return_mean=float((batch.rewards * m).sum(-1).mean()),
    )
