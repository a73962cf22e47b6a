"""The pretraining grid world and pretraining: the vectorised world equals the plain one,
a short seeded run measurably teaches the rules, runs are reproducible."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dmarl.core import grid
from dmarl.errors import CheckpointError, ConfigError
from dmarl.learning.gridworld import GridWorld, GridWorldConfig, VecGridWorld, pretrain_reward
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.pretrain import (
    PretrainConfig,
    _Forward,
    evaluate_gridworld,
    new_network,
    numpy_update,
    pretrain,
    pretrain_naive,
    rollout,
    rollout_steps,
)
from dmarl.learning.reinforce import ReinforceConfig, batch_loss, update


def test_pretrain_reward_cases() -> None:
    cfg = GridWorldConfig(max_visit=2, revisit=-0.1)
    assert pretrain_reward(cfg, 0, legal=True) == 1.0
    assert pretrain_reward(cfg, 1, legal=True) == -0.1
    assert pretrain_reward(cfg, 2, legal=True) == -0.1
    assert pretrain_reward(cfg, 3, legal=True) == -1.0
    assert pretrain_reward(cfg, 0, legal=False) == -1.0


@pytest.mark.parametrize(
    "world",
    [
        GridWorldConfig(rows=3, cols=3, max_steps=20, max_visit=2),
        GridWorldConfig(rows=2, cols=3, max_steps=9, illegal_rule="terminate"),
        GridWorldConfig(rows=4, cols=2, max_steps=12, start=(-1, 0), end_when_covered=False),
    ],
)
def test_vectorised_world_equals_the_plain_python_world(world: GridWorldConfig) -> None:
    _check_vectorised_world(world)


def test_vectorised_world_equals_the_plain_one_where_it_clips_counts(monkeypatch: pytest.MonkeyPatch) -> None:
    # episodes too long for count tables over every reachable count: the tables stop at
    # max_visit + 1 and counts are clipped (here from 3 entries on, with many revisits)
    from dmarl.learning import gridworld

    monkeypatch.setattr(gridworld, "_MAX_COUNT_TABLE", 3)
    world = GridWorldConfig(rows=2, cols=2, max_steps=40, max_visit=1, end_when_covered=False)
    assert VecGridWorld(world, 1)._clip
    _check_vectorised_world(world)


def _check_vectorised_world(world: GridWorldConfig) -> None:
    n = 64
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, size=(world.max_steps, n))
    env = VecGridWorld(world, n)
    obs = env.reset(np.random.default_rng(0))
    plain = [GridWorld(world) for _ in range(n)]
    plain_obs = [
        p.reset((int(c) // world.cols, int(c) % world.cols)) for p, c in zip(plain, env.cell, strict=True)
    ]
    assert np.array_equal(obs, np.stack(plain_obs)) and obs.dtype == np.float32
    for t in range(world.max_steps):
        out = env.step(actions[t])
        for i, p in enumerate(plain):
            if p.done:
                assert float(out.reward[i]) == 0.0 and not bool(out.done[i])
                continue
            o, r, done, illegal = p.step(int(actions[t, i]))
            assert float(out.reward[i]) == pytest.approx(r)
            assert bool(out.done[i]) == done and bool(out.illegal[i]) == illegal
            assert np.array_equal(out.obs[i], o)
            assert np.array_equal(out.obs[i], grid.encode_observation(p.cell, p.visits, world.max_visit))
    assert not bool(env.active.any())
    cov = env.coverage()
    for i, p in enumerate(plain):
        assert float(cov[i]) == pytest.approx(grid.coverage(p.visits))


def test_observation_is_the_simulators_encoding() -> None:
    world = GridWorldConfig(rows=3, cols=4, start=(1, 2))
    env = VecGridWorld(world, 1)
    obs = env.reset(np.random.default_rng())
    visits = np.zeros((3, 4), dtype=np.int64)
    visits[1, 2] = 1
    assert np.array_equal(obs[0], grid.encode_observation((1, 2), visits, world.max_visit))


def test_a_rollout_is_the_same_episodes_replayed_in_the_plain_world() -> None:
    world = GridWorldConfig(rows=3, cols=3, max_steps=15)
    net = PolicyNetwork(world.obs_dim, generator=torch.Generator().manual_seed(0))
    env = VecGridWorld(world, 32)
    batch, stats = rollout(net, env, torch.Generator().manual_seed(5))
    assert batch.illegal is not None
    for i in range(32):
        k = int(batch.mask[i].sum())
        assert torch.all(batch.mask[i, :k]) and not torch.any(batch.mask[i, k:])
        start = grid.decode_cell(batch.obs[i, 0].numpy(), 3, 3)
        p = GridWorld(world)
        p.reset(start)
        for t in range(k):
            assert np.array_equal(p.observation(), batch.obs[i, t].numpy())
            _, r, done, illegal = p.step(int(batch.actions[i, t]))
            assert float(batch.rewards[i, t]) == pytest.approx(r) and bool(batch.illegal[i, t]) == illegal
            assert done == (t == k - 1)
        assert float(stats.coverage[i]) == pytest.approx(grid.coverage(p.visits))


def _plain_cumulative(net: PolicyNetwork, obs: np.ndarray) -> np.ndarray:
    """The rollout's forward pass written plainly, a fresh array per operation."""
    layers = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in net.body if hasattr(m, "weight")]
    x = obs
    for k, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if k < len(layers) - 1:
            x = np.tanh(x)
    return np.cumsum(np.exp(x - x.max(axis=1, keepdims=True)), axis=1)


@pytest.mark.parametrize("hidden", [(64,), (32, 16)])
def test_the_rollouts_forward_pass_is_the_plain_one_bit_for_bit(hidden: tuple[int, ...]) -> None:
    # the rollout's buffers and cheaper reductions must not change a bit: every draw, every
    # pretrained network and every pretraining figure in the docs depend on them
    world = GridWorldConfig(rows=3, cols=4, max_steps=25)
    net = PolicyNetwork(world.obs_dim, hidden, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        for m in net.body:  # large logits too, where exp and the maximum matter
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(6.0)
    env = VecGridWorld(world, 200)
    forward = _Forward(net, 200)
    obs = env.reset(np.random.default_rng(3))
    for _ in range(world.max_steps):  # observations of every kind a rollout meets
        got = forward.cumulative(obs)
        assert got.dtype == np.float32
        assert np.array_equal(got.view(np.uint32), _plain_cumulative(net, obs).view(np.uint32))
        actions = np.random.default_rng(int(obs.sum() * 1000)).integers(0, 4, 200)
        obs = env.step(actions).obs


def short_config(seed: int = 0, episodes: int = 3000) -> PretrainConfig:
    return PretrainConfig(
        episodes=episodes,
        world=GridWorldConfig(rows=3, cols=3, max_steps=20),
        reinforce=ReinforceConfig(lr=1e-2, baseline="mean", batch_episodes=100),
        seed=seed,
    )


def test_short_seeded_pretraining_teaches_the_rules() -> None:
    cfg = short_config()
    before = evaluate_gridworld(
        new_network(cfg, torch.Generator().manual_seed(0)), cfg.world, 1000, torch.Generator().manual_seed(7)
    )
    result = pretrain(cfg)
    after = evaluate_gridworld(result.net, cfg.world, 1000, torch.Generator().manual_seed(7))
    # untrained: ~6.5 illegal moves per episode, ~74% coverage, ~0% clean full coverage
    assert after.illegal_per_episode < 0.25 * before.illegal_per_episode
    assert after.coverage_mean > before.coverage_mean + 0.08
    assert after.clean_full_rate > before.clean_full_rate + 0.15
    assert len(result.curves.return_mean) == cfg.updates == 30
    assert result.curves.return_mean[-1] > result.curves.return_mean[0] + 2.0
    assert result.curves.illegal_rate[-1] < result.curves.illegal_rate[0]


def test_pretraining_is_a_function_of_its_seed() -> None:
    a = pretrain(short_config(seed=3, episodes=300)).net
    b = pretrain(short_config(seed=3, episodes=300)).net
    c = pretrain(short_config(seed=4, episodes=300)).net
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(a.parameters(), c.parameters(), strict=True))


def test_the_naive_loop_runs_the_same_algorithm_and_learns() -> None:
    cfg = short_config(episodes=600)
    result = pretrain_naive(cfg)
    assert result.curves.episodes == [100 * (i + 1) for i in range(6)]
    assert result.curves.illegal_rate[-1] < result.curves.illegal_rate[0]


def test_last_batch_may_be_partial() -> None:
    cfg = dataclasses.replace(short_config(episodes=250))
    assert pretrain(cfg).curves.episodes == [100, 200, 250]


def test_a_network_for_another_grid_is_refused() -> None:
    cfg = short_config(episodes=100)
    with pytest.raises(CheckpointError, match="3x3 grid needs 18"):
        pretrain(cfg, PolicyNetwork(12))


def test_bad_world_config_is_refused() -> None:
    with pytest.raises(ConfigError, match="start"):
        GridWorldConfig(rows=2, cols=2, start=(5, 0)).validate()
    with pytest.raises(ConfigError, match="revisit"):
        GridWorldConfig(revisit=-3.0).validate()


def test_adam_is_torch_adam_bit_for_bit() -> None:
    from dmarl.learning.adam import Adam

    a = PolicyNetwork(18, (32, 16), generator=torch.Generator().manual_seed(1))
    b = PolicyNetwork(18, (32, 16), generator=torch.Generator().manual_seed(1))
    ours, theirs = Adam(a.parameters(), 3e-3), torch.optim.Adam(b.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(2)
    for i in range(60):
        x = torch.randn(40, 18, generator=g)
        w = torch.randn(40, generator=g)
        for net, opt in ((a, ours), (b, theirs)):
            opt.zero_grad(set_to_none=True)
            (net.log_probs(x)[:, i % 4] * w).sum().backward()
            if i % 5 == 0:  # a parameter without a gradient is left alone, its moments too
                net.body[0].bias.grad = None
            opt.step()
        assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True)), i


def test_pretraining_does_not_import_torch_dynamo() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from dmarl.learning.pretrain import PretrainConfig, pretrain\n"
        "pretrain(PretrainConfig(episodes=200))\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_an_evaluation_keeps_no_observations_and_draws_the_same_episodes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dmarl.learning.pretrain import PretrainConfig, update_bytes

    world = GridWorldConfig(rows=4, cols=5)
    net = PolicyNetwork(world.obs_dim, generator=torch.Generator().manual_seed(0))
    kept, stats = rollout(net, VecGridWorld(world, 64), torch.Generator().manual_seed(5))
    lean, lean_stats = rollout(net, VecGridWorld(world, 64), torch.Generator().manual_seed(5), keep_obs=False)
    assert lean.obs.shape == (64, 0, world.obs_dim) and kept.obs.shape[1] > 0
    for a, b in ((kept.actions, lean.actions), (kept.rewards, lean.rewards), (kept.mask, lean.mask)):
        assert torch.equal(a, b)
    assert np.array_equal(stats.coverage, lean_stats.coverage)
    # the evaluation after pretraining is such a rollout
    from dmarl.learning import pretrain as pretrain_module

    seen: list[bool] = []

    def spy(*args: object, keep_obs: bool = True) -> object:
        seen.append(keep_obs)
        return rollout(*args, keep_obs=keep_obs)  # type: ignore[arg-type]

    monkeypatch.setattr(pretrain_module, "rollout", spy)
    pretrain_module.evaluate_gridworld(net, world, 8, torch.Generator().manual_seed(1))
    assert seen == [False]
    # the memory estimate of an update covers what a rollout really holds for it (every
    # observation and every layer's activations) on a grid where the observations dominate,
    # and not by much more
    big = GridWorldConfig(rows=12, cols=12, max_steps=40)
    wide = PolicyNetwork(big.obs_dim, generator=torch.Generator().manual_seed(0))
    steps, _ = rollout_steps(wide, VecGridWorld(big, 16), np.random.default_rng(2))
    assert steps.obs.shape == (big.max_steps, 16, big.obs_dim)  # 40 moves never cover 144 cells
    held = steps.obs.nbytes + sum(a.nbytes for a in steps.layers)
    estimate = update_bytes(PretrainConfig(episodes=16, world=big))
    assert held <= estimate <= 2 * held


class _NoStep:
    """An optimiser that leaves the parameters alone (the gradients stay to be read)."""

    def step(self) -> None:
        pass


@pytest.mark.parametrize(
    "hidden, cfg",
    [
        ((64,), ReinforceConfig(baseline="mean", grad_clip=0.0)),
        ((32, 16), ReinforceConfig(baseline="whiten", entropy_coef=0.05, grad_clip=0.0)),
        ((8,), ReinforceConfig(baseline="none", entropy_coef=0.01, gamma=1.0, grad_clip=0.0)),
        ((16,), ReinforceConfig(baseline="mean", is_clip=0.5, grad_clip=0.0)),
    ],
)
def test_the_numpy_update_has_autograds_gradient(hidden: tuple[int, ...], cfg: ReinforceConfig) -> None:
    # pretraining's update writes the gradient out by hand from the rollout's activations:
    # it must be the gradient torch's autograd takes of the same loss, on every layer
    world = GridWorldConfig(rows=2, cols=3, max_steps=15)
    net = PolicyNetwork(world.obs_dim, hidden, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():  # a sharper policy than a fresh one: unequal probabilities
        for m in net.body:
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(3.0)
    steps, _ = rollout_steps(net, VecGridWorld(world, 50), np.random.default_rng(0))
    batch = steps.batch()
    assert not bool(batch.mask.all()) and bool(batch.mask[:, -1].any())  # padded steps, which must not count
    assert batch.illegal is not None and bool(batch.illegal.any())
    loss, stats = batch_loss(net, batch, cfg)
    net.zero_grad()
    loss.backward()  # type: ignore[no-untyped-call]
    want = [p.grad.clone() for p in net.parameters() if p.grad is not None]
    net.zero_grad(set_to_none=True)  # every gradient read below is numpy_update's own
    got_stats = numpy_update(net, _NoStep(), steps, cfg)  # type: ignore[arg-type]
    got = [p.grad for p in net.parameters()]
    lean, _ = rollout_steps(net, VecGridWorld(world, 5), np.random.default_rng(0), keep=False)
    with pytest.raises(ValueError, match="keep=True"):
        numpy_update(net, _NoStep(), lean, cfg)  # type: ignore[arg-type]
    assert len(got) == len(want) == 2 * (len(hidden) + 1)
    for w, g in zip(want, got, strict=True):
        assert g is not None and g.shape == w.shape and g.dtype == torch.float32
        assert float((g - w).abs().max()) <= 1e-5 * float(w.abs().max()) + 1e-9
    assert got_stats.loss == pytest.approx(float(loss.detach()), rel=1e-5, abs=1e-7)
    for key in ("return_mean", "length_mean", "illegal_rate", "weight_mean", "weighted_return_mean"):
        assert getattr(got_stats, key) == pytest.approx(stats[key], rel=1e-12), key
    assert got_stats.entropy == pytest.approx(stats["entropy"], rel=1e-6)


def test_the_numpy_update_steps_as_torchs_update_does() -> None:
    # clipping and Adam on top of the gradient: twenty updates from the same rollouts leave
    # the same network up to float32 rounding
    world = GridWorldConfig(rows=3, cols=3, max_steps=20)
    cfg = ReinforceConfig(lr=1e-2, grad_clip=0.5, entropy_coef=0.01)
    ours = PolicyNetwork(world.obs_dim, generator=torch.Generator().manual_seed(4))
    theirs = PolicyNetwork(world.obs_dim, generator=torch.Generator().manual_seed(4))
    from dmarl.learning.adam import Adam

    opt_ours, opt_theirs = Adam(ours.parameters(), cfg.lr), Adam(theirs.parameters(), cfg.lr)
    env, rng = VecGridWorld(world, 40), np.random.default_rng(1)
    for _ in range(20):
        steps, _ = rollout_steps(ours, env, rng)  # both learn from the episodes ours flew
        a = numpy_update(ours, opt_ours, steps, cfg)  # type: ignore[arg-type]
        b = update(theirs, opt_theirs, steps.batch(), cfg)  # type: ignore[arg-type]
        assert a.grad_norm == pytest.approx(b.grad_norm, rel=1e-4)
    for p, q in zip(ours.parameters(), theirs.parameters(), strict=True):
        assert torch.allclose(p, q, rtol=1e-4, atol=1e-5)
    assert not torch.equal(
        ours.body[0].weight,
        PolicyNetwork(world.obs_dim, generator=torch.Generator().manual_seed(4)).body[0].weight,
    )


def test_pretraining_gives_the_same_network_whatever_blas_threads_the_machine_has() -> None:
    # OpenBLAS splits a product's sum between its threads: unpinned, the trained bits would
    # depend on the core count (and OPENBLAS_NUM_THREADS) of the machine that ran it
    import os
    import subprocess
    import sys

    code = (
        "import hashlib, torch\n"
        "torch.set_num_threads(1)\n"
        "from dmarl.learning.pretrain import PretrainConfig, pretrain\n"
        "net = pretrain(PretrainConfig(episodes=1000)).net\n"
        "bits = b''.join(p.detach().numpy().tobytes() for p in net.parameters())\n"
        "print(hashlib.sha256(bits).hexdigest())\n"
    )
    from threadpoolctl import threadpool_info

    from dmarl.learning.pretrain import one_blas_thread

    with one_blas_thread():  # the limit reaches numpy's BLAS (else the hashes below agree vacuously)
        blas = [lib for lib in threadpool_info() if lib["user_api"] == "blas"]
        assert blas and all(lib["num_threads"] == 1 for lib in blas)
    hashes = set()
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads}
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
        hashes.add(out.stdout.strip())
    assert len(hashes) == 1


@pytest.mark.parametrize("table", [4096, 3])
def test_a_huge_visit_scale_builds_tables_of_the_reachable_counts_only(
    monkeypatch: pytest.MonkeyPatch, table: int
) -> None:
    # `dmarl pretrain --max-visit 10**23` ended in numpy's "Maximum allowed size exceeded"
    # traceback, and 10**9 built a table of max_visit + 2 rewards, a Python call each
    from dmarl.config import MAX_VISIT
    from dmarl.learning import gridworld

    monkeypatch.setattr(gridworld, "_MAX_COUNT_TABLE", table)  # 3: where counts are clipped
    world = GridWorldConfig(rows=2, cols=2, max_steps=40, max_visit=MAX_VISIT, end_when_covered=False)
    env = VecGridWorld(world, 1)
    assert len(env._reward) <= 2 + (world.max_steps + 1) // 2
    _check_vectorised_world(world)
    for bad in (10**23, MAX_VISIT + 1):
        with pytest.raises(ConfigError, match=r"max_visit: .*expected an integer 1 \.\. 10{18}$"):
            GridWorldConfig(max_visit=bad).validate()
