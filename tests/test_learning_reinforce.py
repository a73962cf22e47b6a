"""REINFORCE's pure parts: returns, baselines, importance weights and the loss equal
plain loops; behaviour = target gives weights 1 and the on-policy update."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from dmarl.errors import ConfigError
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.reinforce import (
    EpisodeBatch,
    ReinforceConfig,
    apply_baseline,
    batch_loss,
    discounted_returns,
    importance_weights,
    make_optimizer,
    update,
)


def random_batch(seed: int, n: int = 7, t: int = 9, obs_dim: int = 12) -> EpisodeBatch:
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, t + 1, (n,), generator=g)
    lengths[0] = t  # at least one full-length episode
    mask = torch.arange(t)[None, :] < lengths[:, None]
    return EpisodeBatch(
        obs=torch.rand(n, t, obs_dim, generator=g),
        actions=torch.randint(0, 4, (n, t), generator=g),
        rewards=torch.rand(n, t, generator=g) * 2 - 1,
        mask=mask,
    )


def naive_returns(rewards: list[float], gamma: float) -> list[float]:
    out, g = [0.0] * len(rewards), 0.0
    for i in reversed(range(len(rewards))):
        g = rewards[i] + gamma * g
        out[i] = g
    return out


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.95, 1.0])
def test_discounted_returns_equal_a_backward_loop(gamma: float) -> None:
    b = random_batch(1)
    got = discounted_returns(b.rewards, b.mask, gamma)
    for i in range(b.n_episodes):
        k = int(b.mask[i].sum())
        want = naive_returns(b.rewards[i, :k].tolist(), gamma)
        assert torch.allclose(got[i, :k], torch.tensor(want), atol=1e-5)
        assert torch.all(got[i, k:] == 0)


def test_mean_baseline_is_the_per_step_mean_over_running_episodes() -> None:
    b = random_batch(2)
    g = discounted_returns(b.rewards, b.mask, 0.9)
    adv = apply_baseline(g, b.mask, "mean")
    for t in range(b.mask.shape[1]):
        alive = [i for i in range(b.n_episodes) if b.mask[i, t]]
        mean = sum(float(g[i, t]) for i in alive) / len(alive)
        for i in range(b.n_episodes):
            want = float(g[i, t]) - mean if b.mask[i, t] else 0.0
            assert float(adv[i, t]) == pytest.approx(want, abs=1e-5)


def test_whitened_advantages_have_zero_mean_and_unit_std_over_steps() -> None:
    b = random_batch(3)
    adv = apply_baseline(discounted_returns(b.rewards, b.mask, 0.9), b.mask, "whiten")
    vals = adv[b.mask]
    assert float(vals.mean()) == pytest.approx(0.0, abs=1e-5)
    assert float(vals.std(unbiased=False)) == pytest.approx(1.0, abs=1e-3)
    assert torch.all(adv[~b.mask] == 0)


def naive_loss(net: PolicyNetwork, b: EpisodeBatch, gamma: float, entropy_coef: float) -> torch.Tensor:
    """The REINFORCE loss episode by episode, step by step."""
    total = torch.zeros(())
    ent_sum, steps = torch.zeros(()), 0
    for i in range(b.n_episodes):
        k = int(b.mask[i].sum())
        returns = naive_returns(b.rewards[i, :k].tolist(), gamma)
        for t in range(k):
            logp = torch.log_softmax(net.logits(b.obs[i, t]), dim=-1)
            total = total - logp[b.actions[i, t]] * returns[t]
            ent_sum = ent_sum - (logp.exp() * logp).sum()
            steps += 1
    return total / b.n_episodes - entropy_coef * ent_sum / steps


@pytest.mark.parametrize("entropy_coef", [0.0, 0.05])
def test_batched_loss_and_gradient_equal_the_naive_loop(entropy_coef: float) -> None:
    b = random_batch(4)
    net = PolicyNetwork(12, (16,), generator=torch.Generator().manual_seed(0))
    cfg = ReinforceConfig(gamma=0.9, baseline="none", entropy_coef=entropy_coef)
    loss, _ = batch_loss(net, b, cfg)
    grads = torch.autograd.grad(loss, list(net.parameters()))
    want = naive_loss(net, b, 0.9, entropy_coef)
    want_grads = torch.autograd.grad(want, list(net.parameters()))
    assert float(loss.detach()) == pytest.approx(float(want.detach()), rel=1e-5, abs=1e-6)
    for g, w in zip(grads, want_grads, strict=True):
        assert torch.allclose(g, w, atol=1e-5)


def test_importance_weights_per_decision_and_per_step_match_a_loop() -> None:
    b = random_batch(5)
    g = torch.Generator().manual_seed(9)
    target = torch.log(torch.rand(b.mask.shape, generator=g) * 0.9 + 0.05)
    behaviour = torch.log(torch.rand(b.mask.shape, generator=g) * 0.9 + 0.05)
    pd = importance_weights(target, behaviour, b.mask, 2.0, "per-decision")
    ps = importance_weights(target, behaviour, b.mask, 2.0, "per-step")
    for i in range(b.n_episodes):
        prod = 1.0
        for t in range(b.mask.shape[1]):
            if not b.mask[i, t]:
                assert float(pd[i, t]) == 1.0 and float(ps[i, t]) == 1.0
                continue
            ratio = math.exp(float(target[i, t]) - float(behaviour[i, t]))
            prod *= ratio
            assert float(pd[i, t]) == pytest.approx(min(2.0, prod), rel=1e-4)
            assert float(ps[i, t]) == pytest.approx(min(2.0, ratio), rel=1e-4)


@pytest.mark.parametrize("estimator", ["per-decision", "per-step"])
def test_behaviour_equal_to_target_gives_weights_one_and_the_on_policy_update(estimator: str) -> None:
    b = random_batch(6)
    net = PolicyNetwork(12, (16,), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        logp = net.log_probs(b.obs).gather(-1, b.actions.unsqueeze(-1)).squeeze(-1)
    w = importance_weights(logp, logp, b.mask, 1.0, estimator)  # type: ignore[arg-type]
    assert torch.all(w == 1.0)
    cfg = ReinforceConfig(lr=0.05, gamma=0.9, baseline="mean", estimator=estimator)  # type: ignore[arg-type]
    on, off = net, copy.deepcopy(net)
    st_on = update(on, make_optimizer(on, cfg), b, cfg)
    logged = EpisodeBatch(b.obs, b.actions, b.rewards, b.mask, behaviour_logp=logp)
    st_off = update(off, make_optimizer(off, cfg), logged, cfg)
    assert st_off.weight_mean == 1.0 and st_on.loss == pytest.approx(st_off.loss, abs=1e-6)
    for p, q in zip(on.parameters(), off.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-7)
    fresh = PolicyNetwork(12, (16,), generator=torch.Generator().manual_seed(1))
    assert any(not torch.equal(p, q) for p, q in zip(on.parameters(), fresh.parameters(), strict=True))


def test_truncation_bounds_the_weights_of_a_much_likelier_target() -> None:
    b = random_batch(7)
    behaviour = torch.full(b.mask.shape, math.log(0.01))
    target = torch.full(b.mask.shape, math.log(0.9))
    w = importance_weights(target, behaviour, b.mask, 1.5, "per-decision")
    assert float(w.max()) == pytest.approx(1.5)


def test_gradient_is_clipped_to_the_configured_norm() -> None:
    b = random_batch(8)
    b.rewards *= 100.0
    net = PolicyNetwork(12, (16,), generator=torch.Generator().manual_seed(2))
    cfg = ReinforceConfig(grad_clip=0.5)
    st = update(net, torch.optim.SGD(net.parameters(), lr=0.0), b, cfg)
    total = torch.linalg.vector_norm(
        torch.stack([torch.linalg.vector_norm(p.grad) for p in net.parameters()])
    )  # type: ignore[arg-type]
    assert st.grad_norm > 0.5 and float(total) == pytest.approx(0.5, rel=1e-4)


def test_entropy_bonus_alone_raises_entropy() -> None:
    b = random_batch(9)
    b.rewards.zero_()
    net = PolicyNetwork(12, (16,), generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        net.body[-1].bias.copy_(torch.tensor([3.0, 0.0, 0.0, 0.0]))  # start peaked
    cfg = ReinforceConfig(lr=0.05, entropy_coef=1.0)
    opt = make_optimizer(net, cfg)
    first = update(net, opt, b, cfg).entropy
    for _ in range(20):
        last = update(net, opt, b, cfg).entropy
    assert last > first + 0.1


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"lr": 0.0}, "lr"),
        ({"gamma": 1.5}, "gamma"),
        ({"baseline": "critic"}, "baseline"),
        ({"is_clip": 0}, "is_clip"),
    ],
)
def test_bad_hyper_parameters_are_refused_naming_the_key(change: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        ReinforceConfig(**change).validate()  # type: ignore[arg-type]
