"""The policy-gradient estimator against the exact gradient, by enumerating every episode.

Tiny missions run through the real environment and reward code, with links that serve
fixed synthetic descriptors (so a flight is a deterministic function of its actions and the
drones' pictures overlap, which makes one drone's rewards depend on the other's moves). For
every action sequence we know its probability under the behaviour policy mu and the target
pi, so the expectation of the estimator over mu can be computed exactly and compared with
the exact gradient of pi's expected return, grad sum_tau P_pi(tau) R(tau), from autograd.

Every option that claims to be unbiased (team credit; baseline none or leave-one-out mean;
no truncation; gamma = 1) must match to float precision; the others are measured.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from dmarl.config import DroneConfig, EpisodeConfig, GridConfig, MissionConfig, preset
from dmarl.core import grid
from dmarl.core.geometry import Pose
from dmarl.core.grid import Cell
from dmarl.drones.link import LinkStatus, Picture
from dmarl.env import MissionEnv
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.reinforce import (
    UNBIASED_BASELINES,
    EpisodeBatch,
    ReinforceConfig,
    advantages,
    batch_loss,
)

N_REF = 16


def _descriptors(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, 32), dtype=np.uint8)


class ViewLink:
    """A drone whose picture at each cell is a fixed set of descriptors."""

    kind = "fake"

    def __init__(self, name: str, face: str, views: dict[Cell, np.ndarray]) -> None:
        self.name, self.face, self.views = name, face, views
        self.cell: Cell = (0, 0)

    def connect(self) -> None:
        pass

    def takeoff(self, start: Cell) -> None:
        self.cell = start

    def move(self, action: int) -> Cell:
        self.cell = grid.move(self.cell, action)
        return self.cell

    def capture(self, rng: np.random.Generator) -> Picture:
        desc = self.views[self.cell]
        kps = np.zeros((len(desc), 4), dtype=np.float32)
        return Picture(
            np.zeros((2, 2, 3), np.uint8), Pose(np.eye(3), np.zeros(3)), 0, keypoints=kps, descriptors=desc
        )

    def land(self) -> None:
        pass

    def status(self) -> LinkStatus:
        return LinkStatus(True, True, 100.0, self.cell)

    def close(self) -> None:
        pass


def mission(rows: int, cols: int, drones: int, max_steps: int) -> tuple[MissionConfig, list[ViewLink]]:
    """A mission whose drones' views share descriptors: drone_1's views repeat part of
    drone_0's, and neighbouring cells of a face overlap."""
    base = preset("tiny")
    faces = ("+x", "+y")
    cfg = base.replace(
        grid=GridConfig(rows=rows, cols=cols, cell_m=0.5),
        drones=tuple(DroneConfig(name=f"drone_{i}", face=faces[i], start=(0, 0)) for i in range(drones)),
        episode=EpisodeConfig(max_steps=max_steps, n_features=N_REF),
    )
    cells = [(r, c) for r in range(rows) for c in range(cols)]
    own = {
        (d, cell): _descriptors(100 * d + 10 * cell[0] + cell[1], 8 + 2 * cell[1])
        for d in range(drones)
        for cell in cells
    }
    links = []
    for d in range(drones):
        views = {}
        for i, cell in enumerate(cells):
            parts = [own[(d, cell)]]
            if i > 0:
                parts.append(own[(d, cells[i - 1])][:3])  # overlap with the previous cell of the face
            if d == 1 and i > 0:
                parts.append(own[(0, cell)][:5])  # whoever photographs these first finds them new
            views[cell] = np.concatenate(parts)
        links.append(ViewLink(f"drone_{d}", faces[d], views))
    return cfg, links


@dataclass
class Flight:
    """One enumerated mission episode: per drone its steps (obs, action, reward)."""

    obs: list[list[np.ndarray]]
    actions: list[list[int]]
    rewards: list[list[float]]


def fly(cfg: MissionConfig, links: Sequence[ViewLink], joint: Sequence[tuple[int, ...]]) -> Flight | None:
    """Fly the joint actions (one tuple per mission step, one action per drone still flying);
    None when the sequence does not match the episode's length."""
    env = MissionEnv(cfg, links=list(links))
    obs, _ = env.reset(seed=0)
    agents = list(env.possible_agents)
    f = Flight([[] for _ in agents], [[] for _ in agents], [[] for _ in agents])
    for acts in joint:
        if len(acts) != len(env.agents):
            return None
        active = list(env.agents)
        nxt, rew, *_ = env.step(dict(zip(active, acts, strict=True)))
        for a, act in zip(active, acts, strict=True):
            i = agents.index(a)
            f.obs[i].append(obs[a])
            f.actions[i].append(act)
            f.rewards[i].append(rew[a])
        obs = {**obs, **nxt}
    return f if not env.agents else None


def enumerate_flights(cfg: MissionConfig, links: Sequence[ViewLink]) -> list[Flight]:
    """Every possible mission episode, by depth-first search over joint actions."""
    out: list[Flight] = []

    def extend(prefix: list[tuple[int, ...]]) -> None:
        env = MissionEnv(cfg, links=list(links))
        env.reset(seed=0)
        for acts in prefix:
            env.step(dict(zip(list(env.agents), acts, strict=True)))
        if not env.agents:
            flight = fly(cfg, links, prefix)
            assert flight is not None
            out.append(flight)
            return
        for acts in itertools.product(range(grid.N_ACTIONS), repeat=len(env.agents)):
            extend([*prefix, acts])

    extend([])
    return out


def as_batch(flights: Sequence[Flight], obs_dim: int) -> tuple[EpisodeBatch, torch.Tensor]:
    """All flights as one batch (one group each) and each group's behaviour probability
    under the uniform policy."""
    rows = [(g, d) for g, f in enumerate(flights) for d in range(len(f.actions))]
    t = max(len(f.actions[d]) for f in flights for d in range(len(f.actions)))
    n = len(rows)
    obs = torch.zeros(n, t, obs_dim)
    actions = torch.zeros(n, t, dtype=torch.int64)
    rewards = torch.zeros(n, t)
    mask = torch.zeros(n, t, dtype=torch.bool)
    for i, (g, d) in enumerate(rows):
        k = len(flights[g].actions[d])
        if k:
            obs[i, :k] = torch.from_numpy(np.stack(flights[g].obs[d]))
            actions[i, :k] = torch.tensor(flights[g].actions[d])
            rewards[i, :k] = torch.tensor(flights[g].rewards[d], dtype=torch.float32)
            mask[i, :k] = True
    groups = torch.tensor([g for g, _ in rows])
    order = torch.tensor([d for _, d in rows])
    behaviour = torch.full((n, t), float(np.log(0.25)), dtype=torch.float64)
    n_actions = torch.zeros(len(flights)).index_add_(0, groups, mask.sum(1).to(torch.float32))
    p_mu = torch.exp(n_actions.to(torch.float64) * np.log(0.25))
    batch = EpisodeBatch(obs, actions, rewards, mask, behaviour_logp=behaviour, groups=groups, order=order)
    return batch, p_mu


def target_network(obs_dim: int) -> PolicyNetwork:
    net = PolicyNetwork(obs_dim, (8,), generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        net.body[-1].bias.copy_(torch.tensor([0.3, 1.0, -0.4, -0.2]))  # far from uniform
    return net.double()


def step_logp(net: PolicyNetwork, batch: EpisodeBatch) -> torch.Tensor:
    logp = net.log_probs(batch.obs.double()).gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    return logp * batch.mask


def flat_grad(loss: torch.Tensor, net: PolicyNetwork) -> torch.Tensor:
    grads = torch.autograd.grad(loss, list(net.parameters()))
    return torch.cat([g.reshape(-1) for g in grads])


def exact_gradient(net: PolicyNetwork, batch: EpisodeBatch) -> torch.Tensor:
    """grad of J = sum_tau P_pi(tau) R(tau), R the undiscounted mission return."""
    assert batch.groups is not None
    g = batch.groups
    logp = torch.zeros(batch.n_groups, dtype=torch.float64).index_add(0, g, step_logp(net, batch).sum(1))
    ret = torch.zeros(batch.n_groups, dtype=torch.float64).index_add(
        0, g, (batch.rewards.double() * batch.mask).sum(1)
    )
    return flat_grad((torch.exp(logp) * ret).sum(), net)


def expected_estimate(
    net: PolicyNetwork,
    batch: EpisodeBatch,
    p_mu: torch.Tensor,
    cfg: ReinforceConfig,
    *,
    pairs: bool = False,
    on_policy: bool = False,
) -> torch.Tensor:
    """E over batches drawn from mu (one episode, or two independent ones with ``pairs``) of
    the estimator (1/G) sum adv * grad log pi, computed exactly."""
    assert batch.groups is not None and batch.order is not None
    if pairs:
        batch, weights, pools = _pair_batch(batch, p_mu)
        per_pool = 2.0
    else:
        weights, pools, per_pool = p_mu, torch.arange(batch.n_groups), 1.0
    logp = step_logp(net, batch)
    team = cfg.credit == "team"
    log_ratio = None if on_policy else (logp.detach() - batch.behaviour_logp.double()) * batch.mask  # type: ignore[union-attr]
    if on_policy:  # episodes drawn from pi itself: reweight the enumeration by pi instead of mu
        g = batch.groups
        weights = torch.exp(
            torch.zeros(batch.n_groups, dtype=torch.float64).index_add(0, g, logp.detach().sum(1))
        )
        if pairs:
            weights = weights.reshape(-1, 2).prod(1).repeat_interleave(2)
    adv, _ = advantages(
        batch.rewards,
        batch.mask,
        cfg.gamma,
        cfg.baseline,
        log_ratio=log_ratio,
        groups=batch.groups if team else None,
        order=batch.order if team else None,
        is_clip=cfg.is_clip,
        pools=pools if team else _row_pools(batch, pools),
    )
    # per mission episode: the sum over its drones (the trainer's 1/groups or 1/rows is a
    # positive scale, checked by test_batch_loss_gradient_is_the_estimator)
    row_w = weights[batch.groups] / per_pool
    return flat_grad((row_w[:, None] * adv.detach() * logp).sum(), net)


def _row_pools(batch: EpisodeBatch, group_pools: torch.Tensor) -> torch.Tensor:
    assert batch.groups is not None
    return group_pools[batch.groups]


def _pair_batch(batch: EpisodeBatch, p_mu: torch.Tensor) -> tuple[EpisodeBatch, torch.Tensor, torch.Tensor]:
    """Every ordered pair of flights as a two-group pool; each group's weight is the pair's
    probability (both drawn independently)."""
    assert batch.groups is not None and batch.order is not None and batch.behaviour_logp is not None
    n = batch.n_groups
    first, second = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    pair_groups = torch.stack([first.reshape(-1), second.reshape(-1)], dim=1).reshape(-1)  # (2P,)
    rows_of = [torch.nonzero(batch.groups == g).reshape(-1) for g in range(n)]
    idx = torch.cat([rows_of[int(g)] for g in pair_groups])
    new_groups = torch.cat([torch.full((len(rows_of[int(g)]),), i) for i, g in enumerate(pair_groups)])
    paired = EpisodeBatch(
        batch.obs[idx],
        batch.actions[idx],
        batch.rewards[idx],
        batch.mask[idx],
        behaviour_logp=batch.behaviour_logp[idx],
        groups=new_groups,
        order=batch.order[idx],
    )
    pools = torch.arange(len(pair_groups)) // 2
    weights = (p_mu[pair_groups].reshape(-1, 2).prod(1)).repeat_interleave(2)
    return paired, weights, pools


def relative_error(est: torch.Tensor, exact: torch.Tensor) -> float:
    return float(torch.linalg.vector_norm(est - exact) / torch.linalg.vector_norm(exact))


@pytest.fixture(scope="module")
def single() -> tuple[PolicyNetwork, EpisodeBatch, torch.Tensor]:
    """One drone on a 2x2 grid, 3 moves: all 64 action sequences (the issue's setting)."""
    cfg, links = mission(2, 2, 1, 3)
    cfg = cfg.replace(episode=dataclasses.replace(cfg.episode, end_when_covered=False))
    flights = enumerate_flights(cfg, links)
    assert len(flights) == 64
    batch, p_mu = as_batch(flights, grid.observation_size(2, 2))
    assert float(p_mu.sum()) == pytest.approx(1.0)
    return target_network(grid.observation_size(2, 2)), batch, p_mu


@pytest.fixture(scope="module")
def pair_of_drones() -> tuple[PolicyNetwork, EpisodeBatch, torch.Tensor]:
    """Two drones sharing descriptors, 1x2 grids, episodes end on coverage or after 2 moves."""
    cfg, links = mission(1, 2, 2, 2)
    flights = enumerate_flights(cfg, links)
    assert len(flights) == 13 * 13  # per drone: Right at once, or 3 other moves then any of 4
    batch, p_mu = as_batch(flights, grid.observation_size(1, 2))
    assert float(p_mu.sum()) == pytest.approx(1.0)
    return target_network(grid.observation_size(1, 2)), batch, p_mu


@pytest.mark.parametrize("baseline", UNBIASED_BASELINES)
def test_single_drone_off_policy_estimate_equals_the_exact_gradient(
    single: tuple[PolicyNetwork, EpisodeBatch, torch.Tensor], baseline: str
) -> None:
    net, batch, p_mu = single
    exact = exact_gradient(net, batch)
    for credit in ("team", "drone"):  # the same thing for one drone
        cfg = ReinforceConfig(gamma=1.0, baseline=baseline, credit=credit)  # type: ignore[arg-type]
        est = expected_estimate(net, batch, p_mu, cfg, pairs=baseline == "mean")
        assert relative_error(est, exact) < 1e-9, (credit, baseline)


@pytest.mark.parametrize("baseline", UNBIASED_BASELINES)
def test_team_credit_with_joint_ratios_is_unbiased_for_drones_that_share_a_database(
    pair_of_drones: tuple[PolicyNetwork, EpisodeBatch, torch.Tensor], baseline: str
) -> None:
    net, batch, p_mu = pair_of_drones
    exact = exact_gradient(net, batch)
    cfg = ReinforceConfig(gamma=1.0, baseline=baseline, credit="team")  # type: ignore[arg-type]
    assert relative_error(expected_estimate(net, batch, p_mu, cfg, pairs=baseline == "mean"), exact) < 1e-9
    on = expected_estimate(net, batch, p_mu, cfg, pairs=baseline == "mean", on_policy=True)
    assert relative_error(on, exact) < 1e-9


def test_per_drone_credit_is_biased_when_drones_share_features(
    pair_of_drones: tuple[PolicyNetwork, EpisodeBatch, torch.Tensor],
) -> None:
    """The stated approximation: measured, not hidden (docs/learning.md quotes the figure)."""
    net, batch, p_mu = pair_of_drones
    exact = exact_gradient(net, batch)
    err = relative_error(
        expected_estimate(net, batch, p_mu, ReinforceConfig(gamma=1.0, baseline="none", credit="drone")),
        exact,
    )
    assert 0.01 < err < 1.0


def test_truncated_weights_are_biased(single: tuple[PolicyNetwork, EpisodeBatch, torch.Tensor]) -> None:
    net, batch, p_mu = single
    exact = exact_gradient(net, batch)
    errors = {}
    for clip in (1.0, 2.0, 10.0):
        cfg = ReinforceConfig(gamma=1.0, baseline="none", is_clip=clip)
        errors[clip] = relative_error(expected_estimate(net, batch, p_mu, cfg), exact)
    assert errors[1.0] > 0.05 and errors[10.0] < errors[1.0]


@pytest.mark.parametrize("gamma", [0.5, 0.95])
def test_off_policy_estimate_has_the_on_policy_expectation_for_any_gamma(
    pair_of_drones: tuple[PolicyNetwork, EpisodeBatch, torch.Tensor], gamma: float
) -> None:
    net, batch, p_mu = pair_of_drones
    cfg = ReinforceConfig(gamma=gamma, baseline="none", credit="team")
    off = expected_estimate(net, batch, p_mu, cfg)
    on = expected_estimate(net, batch, p_mu, cfg, on_policy=True)
    assert relative_error(off, on) < 1e-9


def test_batch_loss_gradient_is_the_estimator(
    pair_of_drones: tuple[PolicyNetwork, EpisodeBatch, torch.Tensor],
) -> None:
    """What the trainer differentiates is (1/G) sum adv * log pi with the advantages above."""
    _, batch, _ = pair_of_drones
    net32 = target_network(batch.obs.shape[-1]).float()
    small = EpisodeBatch(
        batch.obs[:40],
        batch.actions[:40],
        batch.rewards[:40],
        batch.mask[:40],
        behaviour_logp=batch.behaviour_logp[:40] if batch.behaviour_logp is not None else None,
        groups=batch.groups[:40] if batch.groups is not None else None,
        order=batch.order[:40] if batch.order is not None else None,
    )
    for credit in ("team", "drone"):
        cfg = ReinforceConfig(gamma=0.9, baseline="mean", credit=credit)  # type: ignore[arg-type]
        loss, _ = batch_loss(net32, small, cfg)
        got = flat_grad(loss, net32)
        logp = net32.log_probs(small.obs).gather(-1, small.actions.unsqueeze(-1)).squeeze(-1) * small.mask
        team = credit == "team"
        adv, _ = advantages(
            small.rewards,
            small.mask,
            0.9,
            "mean",
            log_ratio=(logp.detach().double() - small.behaviour_logp.double()) * small.mask,  # type: ignore[union-attr]
            groups=small.groups if team else None,
            order=small.order if team else None,
        )
        n = small.n_groups if team else small.n_episodes
        want = flat_grad(-(adv.float() * logp).sum() / n, net32)
        assert torch.allclose(got, want, atol=1e-6)
