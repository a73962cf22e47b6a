"""REINFORCE as the paper describes it, made correct off-policy and for drones that share a
database: pure tensor functions plus one update step.

The paper's "modified Monte Carlo": sample actions from the softmax, collect whole
episodes, and update only when a batch of episodes is full. A batch is padded to a
rectangle: tensors of shape (B, T), one row per drone episode, with a boolean ``mask``
marking the steps that happened. Rows that flew together (the drones of one mission
episode, which share one descriptor database) form a *group* (``EpisodeBatch.groups``);
within a group, ``order`` is each drone's place in the order its pictures met the database.

**The estimator** (``advantages``). Let a group's per-step joint importance ratio be
``rho_t = prod_{drones d active at t} pi(a_t^d|s_t^d) / mu(a_t^d|s_t^d)`` (1 on-policy),
``W_t = prod_{j<=t} rho_j`` and ``R_k^{>=d}`` the rewards at step k of the drones at or after
d in the order (all drones for k > t). Drone d's action at step t gets::

    A_t^d = sum_{k>=t} gamma^(k-t) W_k R_k^{(>=d if k == t)}  -  W_t b_t

and ``loss = -(1/G) sum_{rows, t} mask * log pi(a_t^d|s_t^d) * A_t^d`` over G groups.

- ``credit='team'`` (default): a drone's action is credited with every drone's later
  rewards and the ratios are joint over the group, because another drone's novelty depends
  on what this one photographed. With ``gamma = 1`` and no truncation this is an unbiased
  estimate of the gradient of the expected mission return, off-policy as on-policy;
  ``credit='drone'`` makes every row its own group (its own rewards, its own ratios): the
  paper's per-drone view, an approximation whose bias the tests measure by exact
  enumeration (docs/learning.md).
- ``baseline``: ``none`` (the paper), ``mean`` (leave-one-out: ``b_t^d`` is the mean, over
  the *other* groups of the batch (``pools``) whose drone at d's place in the order is
  running at t, of that drone's credit re-weighted from t on, ``A_t / W_t`` before the
  baseline; so it is independent of the group it is subtracted from, and it is multiplied
  by that group's own ``W_t``: both are what keeps it unbiased), ``whiten`` (``mean``,
  then all advantages of the batch divided by their standard deviation: the same
  direction, a data-dependent step size; not claimed unbiased).
- ``is_clip`` truncates ``W`` at c (0 = no truncation): bounded variance, biased (measured).
- ``gamma < 1`` discounts the reward-to-go as usual; without the ``gamma^t`` factor in
  front that is the common surrogate, not the exact gradient of a discounted objective. The
  claims above are made for ``gamma = 1``; for any gamma the off-policy estimate has the
  same expectation as the on-policy one (tested).

Weights and advantages are constants (no gradient through them), computed in log space.
``baseline='none'``, ``credit='drone'``, ``entropy_coef=0`` on-policy is the paper's update.
Imports: torch.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

import torch

from dmarl.learning.network import PolicyNetwork

Baseline = Literal["none", "mean", "whiten"]
Credit = Literal["team", "drone"]
BASELINES: tuple[str, ...] = ("none", "mean", "whiten")
CREDITS: tuple[str, ...] = ("team", "drone")
UNBIASED_BASELINES: tuple[str, ...] = ("none", "mean")
"""Baselines for which the estimator is claimed unbiased (gamma = 1, no truncation, team credit)."""


@dataclass(frozen=True)
class ReinforceConfig:
    """Hyper-parameters of the REINFORCE update (written into every checkpoint)."""

    lr: float = 1e-2
    """Adam learning rate (measured, docs/learning.md; the paper's code used 1e-5)."""
    gamma: float = 0.95
    """Discount factor of the returns."""
    batch_episodes: int = 100
    """Episodes (drone trajectories) collected before each update (modified Monte Carlo)."""
    baseline: Baseline = "mean"
    """Return baseline: 'mean' (leave-one-out mean over the other episodes of the batch,
    importance-weighted like the return; unbiased), 'none' (the paper), 'whiten' ('mean',
    then advantages divided by their batch standard deviation)."""
    credit: Credit = "team"
    """Whose rewards an action is credited with: 'team' (every drone's later rewards, joint
    importance ratios over the drones that share the database; unbiased) or 'drone' (its
    own only, per-drone ratios; the paper's view, biased when drones share features)."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus (0 = paper)."""
    grad_clip: float = 1.0
    """Clip the gradient's global L2 norm to this (0 = no clipping)."""
    is_clip: float = 0.0
    """Truncation c of the cumulative importance weights of logged episodes (0 = none:
    unbiased; c > 0 bounds the variance at the price of a bias toward the behaviour policy)."""

    def validate(self) -> ReinforceConfig:
        from dmarl.errors import ConfigError

        finite = math.isfinite  # inf passed the ">= 0" checks and trained to non-finite weights
        checks = [
            (finite(self.lr) and self.lr > 0, "lr", "a positive, finite learning rate"),
            (0.0 <= self.gamma <= 1.0, "gamma", "0..1"),
            (self.batch_episodes >= 1, "batch_episodes", "an integer >= 1"),
            (self.baseline in BASELINES, "baseline", ", ".join(BASELINES)),
            (self.credit in CREDITS, "credit", ", ".join(CREDITS)),
            (finite(self.entropy_coef) and self.entropy_coef >= 0, "entropy_coef", "a finite number >= 0"),
            (finite(self.grad_clip) and self.grad_clip >= 0, "grad_clip", "a finite number >= 0 (0 = off)"),
            (
                finite(self.is_clip) and self.is_clip >= 0,
                "is_clip",
                "a finite number >= 0 (0 = no truncation)",
            ),
        ]
        for ok, key, allowed in checks:
            if not ok:
                raise ConfigError(f"bad value for {key}: {getattr(self, key)!r}; expected {allowed}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class EpisodeBatch:
    """A padded batch of whole drone episodes, shape (B, T[, D])."""

    obs: torch.Tensor
    """Encoded observations before each move, float32 (B, T, D)."""
    actions: torch.Tensor
    """Actions taken, int64 (B, T)."""
    rewards: torch.Tensor
    """Rewards, float32 (B, T)."""
    mask: torch.Tensor
    """True where the step happened, bool (B, T)."""
    behaviour_logp: torch.Tensor | None = None
    """Log-probability of each action under the policy that chose it (logged episodes);
    None = the batch is on-policy (weights 1)."""
    illegal: torch.Tensor | None = None
    """True where the move was illegal, bool (B, T) (statistics only)."""
    on_policy: torch.Tensor | None = None
    """True for the episodes the current policy sampled itself, bool (B,): their weights
    are 1 whatever ``behaviour_logp`` holds (None = as ``behaviour_logp is None``)."""
    groups: torch.Tensor | None = None
    """Mission episode of each row, int64 (B,) in 0..G-1: rows of one group flew together
    and shared a database (None = every row is its own group)."""
    order: torch.Tensor | None = None
    """Each row's place within its group, int64 (B,): the order its pictures met the
    database within a mission step (None = all 0)."""

    @property
    def n_episodes(self) -> int:
        return int(self.mask.shape[0])

    @property
    def n_groups(self) -> int:
        return (
            int(self.groups.max()) + 1 if self.groups is not None and self.groups.numel() else self.n_episodes
        )


def discounted_returns(rewards: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """G[b, t] = sum_{k >= t} gamma^(k - t) r[b, k] over the steps that happened (B, T).

    One matrix product with the (T, T) upper-triangular discount matrix; 0 where masked.
    """
    r = (rewards * mask).to(torch.float64)
    t = rewards.shape[-1]
    disc = _cached_discount_matrix(t, gamma) if t <= 512 else _discount_matrix(t, gamma)
    out = (r @ disc).to(rewards.dtype)
    return out * mask


def _discount_matrix(t: int, gamma: float) -> torch.Tensor:
    """disc[k, t] = gamma^(k - t) for k >= t, else 0 (float64 (T, T)); a normal tensor even
    under ``torch.inference_mode`` (a kept one must serve later calls that need gradients)."""
    with torch.inference_mode(False):
        idx = torch.arange(t)
        lag = idx[:, None] - idx[None, :]  # lag[k, t] = k - t
        return torch.where(lag >= 0, torch.tensor(gamma, dtype=torch.float64) ** lag.clamp(min=0), 0.0)


_cached_discount_matrix = functools.lru_cache(maxsize=16)(_discount_matrix)
"""The matrices of short episodes, kept (read only; at most 16 of 2 MB): a batch's length
varies from update to update, and building one cost a sixth of pretraining's estimator."""


def _scatter_rows(values: torch.Tensor, groups: torch.Tensor, n_groups: int) -> torch.Tensor:
    """Sum (B, T) row values into (G, T) group values."""
    out = torch.zeros((n_groups, values.shape[1]), dtype=values.dtype)
    return out.index_add_(0, groups, values)


def advantages(
    rewards: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
    baseline: Baseline,
    *,
    log_ratio: torch.Tensor | None = None,
    groups: torch.Tensor | None = None,
    order: torch.Tensor | None = None,
    is_clip: float = 0.0,
    pools: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The advantages A (B, T) of the module's estimator, and each row's weights W (B, T).

    ``log_ratio``: log pi - log mu of every step (None = on-policy). ``groups``/``order``:
    as in ``EpisodeBatch`` (None = every row alone). ``pools``: which groups share a
    leave-one-out baseline, int64 (G,) (None = the whole batch; tests use pools to evaluate
    many independent batches in one call). Float64 throughout; 0 where masked.
    """
    n_rows, t_len = mask.shape
    if groups is None and order is None and pools is None and n_rows and unit_weights(log_ratio, is_clip):
        return _advantages_rows_on_policy(rewards, mask, gamma, baseline)
    m = mask.to(torch.float64)
    grp = groups if groups is not None else torch.arange(n_rows)
    n_groups = int(grp.max()) + 1 if n_rows else 0
    r = rewards.to(torch.float64) * m
    # joint per-decision weights of each group, in log space
    if log_ratio is None:
        log_w = torch.zeros((n_groups, t_len), dtype=torch.float64)
    else:
        log_w = torch.cumsum(_scatter_rows(log_ratio.to(torch.float64) * m, grp, n_groups), dim=1)
    if is_clip > 0:
        log_w = torch.clamp(log_w, max=math.log(is_clip))
    w = torch.exp(log_w)  # (G, T)
    team = _scatter_rows(r, grp, n_groups)  # R_t: every drone's reward at step t
    full = discounted_returns(w * team, torch.ones_like(team, dtype=torch.bool), gamma).to(torch.float64)
    # same-step rewards of the drones before this one in the order do not depend on its action
    earlier = torch.zeros_like(r)
    if order is not None and n_rows:
        for o in torch.unique(order).tolist():
            before = _scatter_rows(r * (order < o)[:, None], grp, n_groups)
            rows = order == o
            earlier[rows] = before[grp[rows]]
    credit = full[grp] - w[grp] * earlier
    if baseline != "none":
        # v: each row's credit re-weighted from step t on (what the baseline estimates)
        rw = w[grp]
        v = torch.where(mask, credit / rw.clamp(min=1e-300), 0.0)
        pool = pools[grp] if pools is not None else torch.zeros(n_rows, dtype=torch.int64)
        rank = order if order is not None else torch.zeros(n_rows, dtype=torch.int64)
        key = pool * (int(rank.max()) + 1 if n_rows else 1) + rank  # same pool, same place in the order
        n_keys = int(key.max()) + 1 if n_rows else 0
        key_sum = torch.zeros((n_keys, t_len), dtype=torch.float64).index_add_(0, key, v)
        key_cnt = torch.zeros((n_keys, t_len), dtype=torch.float64).index_add_(0, key, m)
        others = key_cnt[key] - m
        b = torch.where(others > 0, (key_sum[key] - v) / others.clamp(min=1), 0.0)  # leave-one-out
        credit = credit - rw * b
    adv = credit * m
    if baseline == "whiten":
        vals = adv[mask]
        std = vals.std(unbiased=False) if vals.numel() > 1 else torch.tensor(1.0, dtype=torch.float64)
        adv = adv / (std + 1e-8)
    return adv, w[grp] * m + (1 - m)


def unit_weights(log_ratio: torch.Tensor | None, is_clip: float) -> bool:
    """Whether every weight W is exactly 1: an on-policy batch, and no truncation below 1."""
    return log_ratio is None and not 0 < is_clip < 1


def _advantages_rows_on_policy(
    rewards: torch.Tensor, mask: torch.Tensor, gamma: float, baseline: Baseline
) -> tuple[torch.Tensor, torch.Tensor]:
    """``advantages`` where every row is its own group, on-policy (W = 1) and in one pool:
    the same arithmetic with the multiplications by W = 1, the additions of zeros and the
    identity gathers left out, so the same bits (tested against the general path, inputs in
    any memory layout), in half the time (pretraining's update)."""
    m = mask.to(torch.float64)
    # row-major and + 0.0, as the general path's scatter into fresh zeros makes it: the
    # product below sums in another order on a transposed operand
    team = (rewards.to(torch.float64) * m).contiguous() + 0.0
    credit = discounted_returns(team, torch.ones_like(team, dtype=torch.bool), gamma).to(torch.float64)
    if baseline != "none":
        v = torch.where(mask, credit, 0.0)
        key = torch.zeros(mask.shape[0], dtype=torch.int64)
        key_sum = torch.zeros((1, mask.shape[1]), dtype=torch.float64).index_add_(0, key, v)
        key_cnt = torch.zeros((1, mask.shape[1]), dtype=torch.float64).index_add_(0, key, m)
        others = key_cnt - m
        credit = credit - torch.where(others > 0, (key_sum - v) / others.clamp(min=1), 0.0)
    adv = credit * m
    if baseline == "whiten":
        vals = adv[mask]
        std = vals.std(unbiased=False) if vals.numel() > 1 else torch.tensor(1.0, dtype=torch.float64)
        adv = adv / (std + 1e-8)
    return adv, torch.ones_like(m)


def reinforce_loss(
    logp: torch.Tensor,
    entropy: torch.Tensor,
    advantages_: torch.Tensor,
    mask: torch.Tensor,
    entropy_coef: float,
    n_groups: int,
) -> torch.Tensor:
    """The REINFORCE loss of a batch (scalar); ``advantages_`` are constants."""
    m = mask.to(logp.dtype)
    adv = advantages_.detach().to(logp.dtype)
    pg = -(logp * adv * m).sum() / max(1, n_groups)
    if entropy_coef:
        pg = pg - entropy_coef * (entropy * m).sum() / m.sum().clamp(min=1.0)
    return pg


@dataclass(frozen=True)
class UpdateStats:
    """What one update saw and did (one point of the learning curves)."""

    return_mean: float
    """Mean undiscounted drone-episode return of the batch (logged rewards)."""
    length_mean: float
    """Mean episode length (moves)."""
    loss: float
    grad_norm: float
    """Gradient L2 norm before clipping."""
    entropy: float
    """Mean policy entropy over the batch's steps, nats."""
    illegal_rate: float
    """Share of moves that were illegal (NaN when unknown)."""
    weight_mean: float
    """Mean importance weight W_t over the steps (1 on-policy)."""
    weighted_return_mean: float
    """Mean of sum_k W_k r_k per drone episode: the importance-sampling estimate of the
    current policy's undiscounted return (= return_mean on-policy)."""


def batch_log_ratio(logp: torch.Tensor, batch: EpisodeBatch) -> torch.Tensor | None:
    """log pi - log mu per step (None when the whole batch is on-policy)."""
    if batch.behaviour_logp is None:
        return None
    ratio = logp.detach().to(torch.float64) - batch.behaviour_logp.to(torch.float64)
    if batch.on_policy is not None:
        ratio = torch.where(batch.on_policy[:, None], 0.0, ratio)
    return ratio * batch.mask


def batch_loss(
    net: PolicyNetwork, batch: EpisodeBatch, cfg: ReinforceConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of a batch under the current network, with the statistics of the batch."""
    logp_all = net.log_probs(batch.obs)
    logp = logp_all.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1)
    team = cfg.credit == "team" and batch.groups is not None
    groups = batch.groups if team else None
    log_ratio = batch_log_ratio(logp, batch)
    adv, w = advantages(
        batch.rewards,
        batch.mask,
        cfg.gamma,
        cfg.baseline,
        log_ratio=log_ratio,
        groups=groups,
        order=batch.order if team else None,
        is_clip=cfg.is_clip,
    )
    n_groups = batch.n_groups if team else batch.n_episodes
    loss = reinforce_loss(logp, entropy, adv, batch.mask, cfg.entropy_coef, n_groups)
    m = batch.mask
    n_steps = max(1, int(m.sum()))
    rewards = batch.rewards.to(torch.float64) * m
    stats = {
        "return_mean": float(rewards.sum(-1).mean()),
        "length_mean": float(m.sum(-1).to(torch.float32).mean()),
        "entropy": float((entropy.detach() * m).sum()) / n_steps,
        "illegal_rate": float((batch.illegal & m).sum()) / n_steps if batch.illegal is not None else math.nan,
    }
    if unit_weights(log_ratio, cfg.is_clip):  # the same numbers, without the products by 1
        stats["weight_mean"] = 1.0
        stats["weighted_return_mean"] = stats["return_mean"]
    else:
        stats["weight_mean"] = float(w[m].mean()) if bool(m.any()) else 1.0
        stats["weighted_return_mean"] = float((rewards * w).sum(-1).mean())
    return loss, stats


def update(
    net: PolicyNetwork, optimizer: torch.optim.Optimizer, batch: EpisodeBatch, cfg: ReinforceConfig
) -> UpdateStats:
    """One REINFORCE update from a full batch of episodes."""
    optimizer.zero_grad(set_to_none=True)
    loss, stats = batch_loss(net, batch, cfg)
    loss.backward()  # type: ignore[no-untyped-call]
    norm = step_with_gradients(net, optimizer, cfg)
    return UpdateStats(loss=float(loss.detach()), grad_norm=norm, **stats)


def step_with_gradients(net: PolicyNetwork, optimizer: torch.optim.Optimizer, cfg: ReinforceConfig) -> float:
    """Clip the gradients in the parameters' ``grad`` to ``cfg.grad_clip`` and take the
    optimiser's step; the gradient's L2 norm before clipping."""
    params = [p for p in net.parameters() if p.grad is not None]
    if cfg.grad_clip > 0:
        norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    else:
        grads = [p.grad for p in params if p.grad is not None]
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    optimizer.step()
    return float(norm)


def make_optimizer(net: PolicyNetwork, cfg: ReinforceConfig) -> torch.optim.Optimizer:
    return torch.optim.Adam(net.parameters(), lr=cfg.lr)
