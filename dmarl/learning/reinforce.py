"""REINFORCE as the paper describes it, as pure tensor functions plus one update step.

The paper's "modified Monte Carlo": sample actions from the softmax, collect whole
episodes, and update only when a batch of ``batch_episodes`` episodes is full. A batch is
padded to a rectangle: tensors of shape (B, T) with a boolean ``mask`` marking the steps
that happened (an episode of length L has ``mask[b, :L] = True``). Every drone's
trajectory is one episode of the shared policy.

The gradient estimate (returns and weights are constants, no gradient flows through them)::

    loss = -(1/B) * sum_b sum_t  mask * logpi(a_t | s_t) * (G_t - baseline_t)
           - entropy_coef * mean_t H(pi(. | s_t))
    G_t  = sum_{k >= t} gamma^(k - t) * w_k * r_k

with ``w_k = 1`` on-policy. Off-policy (logged episodes of a behaviour policy mu),
``w_k = min(c, prod_{j <= k} pi(a_j|s_j) / mu(a_j|s_j))``: the per-decision importance
sampling estimator (each reward is weighted by the ratio of the actions that led to it),
truncated at ``c`` (``is_clip``); see docs/learning.md. ``baseline='none'`` and
``entropy_coef=0`` reproduce the paper (the default baseline is 'mean'). Imports: torch.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

import torch

from dmarl.learning.network import PolicyNetwork

Baseline = Literal["none", "mean", "whiten"]
Estimator = Literal["per-decision", "per-step"]
BASELINES: tuple[str, ...] = ("none", "mean", "whiten")
ESTIMATORS: tuple[str, ...] = ("per-decision", "per-step")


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
    """Return baseline: 'mean' (batch mean of G_t at the same step t; measured to learn
    more reliably), 'none' (the paper), 'whiten' (subtract the batch mean of G and divide
    by its standard deviation)."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus (0 = paper)."""
    grad_clip: float = 1.0
    """Clip the gradient's global L2 norm to this (0 = no clipping)."""
    is_clip: float = 1.0
    """Truncation c of importance weights of logged episodes (off-policy only)."""
    estimator: Estimator = "per-decision"
    """Off-policy weighting: 'per-decision' (reward k weighted by the truncated product
    of ratios up to k) or 'per-step' (step t's term weighted by its own truncated ratio)."""

    def validate(self) -> ReinforceConfig:
        from dmarl.errors import ConfigError

        checks = [
            (self.lr > 0, "lr", "a positive learning rate"),
            (0.0 <= self.gamma <= 1.0, "gamma", "0..1"),
            (self.batch_episodes >= 1, "batch_episodes", "an integer >= 1"),
            (self.baseline in BASELINES, "baseline", ", ".join(BASELINES)),
            (self.entropy_coef >= 0, "entropy_coef", ">= 0"),
            (self.grad_clip >= 0, "grad_clip", ">= 0 (0 = off)"),
            (self.is_clip > 0, "is_clip", "> 0"),
            (self.estimator in ESTIMATORS, "estimator", ", ".join(ESTIMATORS)),
        ]
        for ok, key, allowed in checks:
            if not ok:
                raise ConfigError(f"bad value for {key}: {getattr(self, key)!r}; expected {allowed}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class EpisodeBatch:
    """A padded batch of whole episodes, shape (B, T[, D])."""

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

    @property
    def n_episodes(self) -> int:
        return int(self.mask.shape[0])


def discounted_returns(rewards: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """G[b, t] = sum_{k >= t} gamma^(k - t) r[b, k] over the steps that happened (B, T).

    One matrix product with the (T, T) upper-triangular discount matrix; 0 where masked.
    """
    r = (rewards * mask).to(torch.float64)
    t = rewards.shape[-1]
    idx = torch.arange(t)
    lag = idx[:, None] - idx[None, :]  # lag[k, t] = k - t
    disc = torch.where(lag >= 0, torch.tensor(gamma, dtype=torch.float64) ** lag.clamp(min=0), 0.0)
    out = (r @ disc).to(rewards.dtype)
    return out * mask


def apply_baseline(returns: torch.Tensor, mask: torch.Tensor, kind: Baseline) -> torch.Tensor:
    """Advantages: the returns minus the chosen baseline, 0 where masked."""
    m = mask.to(returns.dtype)
    if kind == "none":
        return returns * m
    if kind == "mean":
        count = m.sum(dim=0).clamp(min=1.0)
        per_t = (returns * m).sum(dim=0) / count
        return (returns - per_t[None, :]) * m
    if kind == "whiten":
        n = m.sum().clamp(min=1.0)
        mean = (returns * m).sum() / n
        var = (((returns - mean) * m) ** 2).sum() / n
        return (returns - mean) / torch.sqrt(var + 1e-8) * m
    raise ValueError(f"unknown baseline {kind!r}")


def importance_weights(
    target_logp: torch.Tensor,
    behaviour_logp: torch.Tensor,
    mask: torch.Tensor,
    clip: float,
    estimator: Estimator,
) -> torch.Tensor:
    """Truncated importance weights (B, T), 1 where masked out; computed in log space.

    'per-decision': w_k = min(clip, prod_{j<=k} pi_j / mu_j); 'per-step': min(clip, pi_k / mu_k).
    """
    log_ratio = (target_logp - behaviour_logp) * mask
    if estimator == "per-decision":
        log_ratio = torch.cumsum(log_ratio, dim=-1)
    w = torch.exp(torch.clamp(log_ratio, max=math.log(clip)))
    return torch.where(mask, w, torch.ones_like(w))


def reinforce_loss(
    logp: torch.Tensor,
    entropy: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    entropy_coef: float,
    step_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """The REINFORCE loss of a batch (scalar); ``advantages`` and weights are constants."""
    m = mask.to(logp.dtype)
    adv = advantages.detach()
    if step_weights is not None:
        adv = adv * step_weights.detach()
    n_episodes = max(1, mask.shape[0])
    pg = -(logp * adv * m).sum() / n_episodes
    if entropy_coef:
        pg = pg - entropy_coef * (entropy * m).sum() / m.sum().clamp(min=1.0)
    return pg


@dataclass(frozen=True)
class UpdateStats:
    """What one update saw and did (one point of the learning curves)."""

    return_mean: float
    """Mean undiscounted episode return of the batch (logged rewards)."""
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
    """Mean importance weight (1 on-policy)."""
    weighted_return_mean: float
    """Mean of sum_k w_k r_k: the (truncated) importance-sampling estimate of the current
    policy's undiscounted return (= return_mean on-policy)."""


def batch_loss(
    net: PolicyNetwork, batch: EpisodeBatch, cfg: ReinforceConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of a batch under the current network, with the statistics of the batch."""
    logp_all = net.log_probs(batch.obs)
    logp = logp_all.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1)
    rewards = batch.rewards
    step_w: torch.Tensor | None = None
    weight_mean = 1.0
    if batch.behaviour_logp is not None:
        behaviour = batch.behaviour_logp
        if batch.on_policy is not None:
            behaviour = torch.where(batch.on_policy[:, None], logp.detach(), behaviour)
        w = importance_weights(logp.detach(), behaviour, batch.mask, cfg.is_clip, cfg.estimator)
        weight_mean = float(w[batch.mask].mean()) if bool(batch.mask.any()) else 1.0
        if cfg.estimator == "per-decision":
            rewards = rewards * w
        else:
            step_w = w
    returns = discounted_returns(rewards, batch.mask, cfg.gamma)
    adv = apply_baseline(returns, batch.mask, cfg.baseline)
    loss = reinforce_loss(logp, entropy, adv, batch.mask, cfg.entropy_coef, step_w)
    m = batch.mask
    n_steps = max(1, int(m.sum()))
    stats = {
        "return_mean": float((batch.rewards * m).sum(-1).mean()),
        "length_mean": float(m.sum(-1).to(torch.float32).mean()),
        "entropy": float((entropy.detach() * m).sum()) / n_steps,
        "illegal_rate": float((batch.illegal & m).sum()) / n_steps if batch.illegal is not None else math.nan,
        "weight_mean": weight_mean,
        "weighted_return_mean": float((rewards * m).sum(-1).mean())
        if step_w is None
        else float((batch.rewards * step_w * m).sum(-1).mean()),
    }
    return loss, stats


def update(
    net: PolicyNetwork, optimizer: torch.optim.Optimizer, batch: EpisodeBatch, cfg: ReinforceConfig
) -> UpdateStats:
    """One REINFORCE update from a full batch of episodes."""
    optimizer.zero_grad(set_to_none=True)
    loss, stats = batch_loss(net, batch, cfg)
    loss.backward()  # type: ignore[no-untyped-call]
    params = [p for p in net.parameters() if p.grad is not None]
    if cfg.grad_clip > 0:
        norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    else:
        grads = [p.grad for p in params if p.grad is not None]
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    optimizer.step()
    return UpdateStats(loss=float(loss.detach()), grad_norm=float(norm), **stats)


def make_optimizer(net: PolicyNetwork, cfg: ReinforceConfig) -> torch.optim.Optimizer:
    return torch.optim.Adam(net.parameters(), lr=cfg.lr)
