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
    advantages,
    batch_loss,
    discounted_returns,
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


def naive_advantages(
    rewards: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
    baseline: str,
    log_ratio: torch.Tensor | None,
    groups: list[int],
    order: list[int],
    clip: float,
) -> list[list[float]]:
    """The estimator's advantages with plain loops (the definition in the module docstring)."""
    n, t_len = mask.shape
    gids = sorted(set(groups))
    rows_of = {g: [i for i in range(n) if groups[i] == g] for g in gids}

    def alive(i: int, t: int) -> bool:
        return bool(mask[i, t])

    weights: dict[int, list[float]] = {}
    team: dict[int, list[float]] = {}
    for g in gids:
        w, acc = [], 0.0
        for t in range(t_len):
            for i in rows_of[g]:
                if alive(i, t) and log_ratio is not None:
                    acc += float(log_ratio[i, t])
            w.append(min(math.exp(acc), clip) if clip > 0 else math.exp(acc))
        weights[g] = w
        team[g] = [sum(float(rewards[i, t]) for i in rows_of[g] if alive(i, t)) for t in range(t_len)]

    def rtg(g: int, t: int) -> float:  # sum_{k>=t} gamma^(k-t) W_k R_k
        return sum(gamma ** (k - t) * weights[g][k] * team[g][k] for k in range(t, t_len))

    def credit(i: int, t: int) -> float:  # all later rewards, minus same-step rewards of earlier drones
        g = groups[i]
        earlier = sum(float(rewards[j, t]) for j in rows_of[g] if alive(j, t) and order[j] < order[i])
        return rtg(g, t) - weights[g][t] * earlier

    out = [[0.0] * t_len for _ in range(n)]
    for i in range(n):
        g = groups[i]
        for t in range(t_len):
            if not alive(i, t):
                continue
            a = credit(i, t)
            if baseline != "none":
                others = [
                    credit(j, t) / weights[groups[j]][t]
                    for j in range(n)
                    if groups[j] != g and order[j] == order[i] and alive(j, t)
                ]
                a -= weights[g][t] * (sum(others) / len(others) if others else 0.0)
            out[i][t] = a
    if baseline == "whiten":
        vals = [out[i][t] for i in range(n) for t in range(t_len) if alive(i, t)]
        mean = sum(vals) / len(vals)
        std = math.sqrt(sum((v - mean) ** 2 for v in vals) / len(vals))
        out = [[v / (std + 1e-8) for v in row] for row in out]
    return out


@pytest.mark.parametrize("baseline", ["none", "mean", "whiten"])
@pytest.mark.parametrize("off_policy", [False, True])
@pytest.mark.parametrize("clip", [0.0, 1.5])
def test_vectorised_advantages_equal_the_naive_loops(baseline: str, off_policy: bool, clip: float) -> None:
    b = random_batch(2, n=9, t=6)
    g = torch.Generator().manual_seed(4)
    groups = [0, 0, 1, 1, 1, 2, 3, 3, 4]
    order = [0, 1, 0, 1, 2, 0, 1, 0, 0]
    log_ratio = (torch.rand(b.mask.shape, generator=g, dtype=torch.float64) - 0.5) if off_policy else None
    got, w = advantages(
        b.rewards,
        b.mask,
        0.9,
        baseline,  # type: ignore[arg-type]
        log_ratio=log_ratio,
        groups=torch.tensor(groups),
        order=torch.tensor(order),
        is_clip=clip,
    )
    want = naive_advantages(b.rewards, b.mask, 0.9, baseline, log_ratio, groups, order, clip)
    assert torch.allclose(got, torch.tensor(want, dtype=torch.float64), atol=1e-9)
    assert torch.all(w[~b.mask] == 1.0)
    if clip:
        assert float(w.max()) <= clip + 1e-12


@pytest.mark.parametrize("baseline", ["none", "mean", "whiten"])
@pytest.mark.parametrize("clip", [0.0, 0.5, 1.0, 3.0])
@pytest.mark.parametrize("gamma", [1.0, 0.9])
@pytest.mark.parametrize("layout", ["rows", "time-major"])
def test_on_policy_rows_take_a_shortcut_with_the_same_bits(
    baseline: str, clip: float, gamma: float, layout: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without groups, order or weights (pretraining), advantages skip the products by 1 and
    the identity gathers: the answer must be the general path's bit for bit (a pool given
    explicitly takes the general path), in any memory layout, and the naive loops' (every
    row its own group). A truncation below 1 (clip 0.5) makes weights and takes no shortcut."""
    from dmarl.learning import reinforce

    taken: list[int] = []
    shortcut = reinforce._advantages_rows_on_policy
    monkeypatch.setattr(reinforce, "_advantages_rows_on_policy", lambda *a: taken.append(1) or shortcut(*a))
    b = random_batch(5, n=10, t=13)  # a shape whose time-major product sums in another order
    rewards, mask = b.rewards.clone(), b.mask
    rewards[~mask] = -1.0  # padding that must not count
    rewards[1, 0] = -0.0
    if layout == "time-major":  # the same values stored column by column
        rewards, mask = rewards.T.contiguous().T, mask.T.contiguous().T
    fast, w_fast = advantages(rewards, mask, gamma, baseline, is_clip=clip)  # type: ignore[arg-type]
    assert taken == ([] if clip == 0.5 else [1])
    general, w_general = advantages(
        rewards,
        mask,
        gamma,
        baseline,
        is_clip=clip,
        pools=torch.zeros(10, dtype=torch.int64),  # type: ignore[arg-type]
    )
    assert len(taken) <= 1
    for got, want in ((fast, general), (w_fast, w_general)):
        assert got.dtype == want.dtype == torch.float64
        assert torch.equal(got.view(torch.int64), want.view(torch.int64))  # the same bits, signed zeros too
    want = naive_advantages(rewards, mask, gamma, baseline, None, list(range(10)), [0] * 10, clip)
    assert torch.allclose(fast, torch.tensor(want, dtype=torch.float64), atol=1e-9)


def test_a_kept_discount_matrix_serves_gradients_after_inference_mode() -> None:
    rewards = torch.rand(3, 37)
    with torch.inference_mode():
        discounted_returns(rewards, torch.ones(3, 37, dtype=torch.bool), 0.77)
    x = rewards.clone().requires_grad_()
    discounted_returns(x, torch.ones(3, 37, dtype=torch.bool), 0.77).sum().backward()  # type: ignore[no-untyped-call]
    assert x.grad is not None and x.grad.shape == (3, 37)


def test_whitened_advantages_have_unit_std_over_steps() -> None:
    b = random_batch(3)
    adv, _ = advantages(b.rewards, b.mask, 0.9, "whiten")
    vals = adv[b.mask]
    assert float(vals.std(unbiased=False)) == pytest.approx(1.0, abs=1e-3)
    assert torch.all(adv[~b.mask] == 0)


def test_drones_before_this_one_in_a_step_are_not_credited_to_its_action() -> None:
    rewards = torch.tensor([[1.0, 0.0], [10.0, 0.0]])
    mask = torch.tensor([[True, False], [True, False]])
    adv, _ = advantages(rewards, mask, 1.0, "none", groups=torch.tensor([0, 0]), order=torch.tensor([0, 1]))
    assert adv[:, 0].tolist() == [11.0, 10.0]  # drone 0's move can change drone 1's novelty, not back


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


def test_behaviour_equal_to_target_gives_weights_one_and_the_on_policy_update() -> None:
    b = random_batch(6)
    b.groups = torch.tensor([0, 0, 1, 2, 2, 3, 4])
    b.order = torch.tensor([0, 1, 0, 0, 1, 0, 0])
    net = PolicyNetwork(12, (16,), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        logp = net.log_probs(b.obs).gather(-1, b.actions.unsqueeze(-1)).squeeze(-1)
    cfg = ReinforceConfig(lr=0.05, gamma=0.9, baseline="mean")
    on, off = net, copy.deepcopy(net)
    st_on = update(on, make_optimizer(on, cfg), b, cfg)
    logged = EpisodeBatch(
        b.obs, b.actions, b.rewards, b.mask, behaviour_logp=logp, groups=b.groups, order=b.order
    )
    st_off = update(off, make_optimizer(off, cfg), logged, cfg)
    assert st_off.weight_mean == pytest.approx(1.0) and st_on.loss == pytest.approx(st_off.loss, abs=1e-6)
    for p, q in zip(on.parameters(), off.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-7)
    fresh = PolicyNetwork(12, (16,), generator=torch.Generator().manual_seed(1))
    assert any(not torch.equal(p, q) for p, q in zip(on.parameters(), fresh.parameters(), strict=True))


def test_truncation_bounds_the_weights_of_a_much_likelier_target() -> None:
    b = random_batch(7)
    log_ratio = torch.full(b.mask.shape, math.log(0.9 / 0.01), dtype=torch.float64)
    _, w = advantages(b.rewards, b.mask, 0.9, "none", log_ratio=log_ratio, is_clip=1.5)
    assert float(w.max()) == pytest.approx(1.5)
    _, w = advantages(b.rewards, b.mask, 0.9, "none", log_ratio=log_ratio)
    assert float(w.max()) > 1e10  # no truncation by default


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
        ({"is_clip": -1.0}, "is_clip"),
        ({"credit": "shared"}, "credit"),
    ],
)
def test_bad_hyper_parameters_are_refused_naming_the_key(change: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        ReinforceConfig(**change).validate()  # type: ignore[arg-type]


@pytest.mark.parametrize("key", ["lr", "gamma", "entropy_coef", "grad_clip", "is_clip"])
@pytest.mark.parametrize("value", [float("inf"), float("nan")])
def test_a_non_finite_hyper_parameter_is_refused_before_training(key: str, value: float) -> None:
    # --lr inf used to train to a checkpoint of non-finite weights
    with pytest.raises(ConfigError, match=rf"bad value for {key}: {value}"):
        ReinforceConfig(**{key: value}).validate()
