from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from dmarl import make_env
from dmarl.config import RewardConfig, preset
from dmarl.core import grid
from dmarl.drones.sim import SimLink
from dmarl.env import MissionEnv, sim_links
from dmarl.world.render import ViewCache
from dmarl.world.scene import build_scene


def test_pettingzoo_parallel_api() -> None:
    parallel_api_test(make_env("tiny"), num_cycles=40)


def test_pettingzoo_seed_test_on_tiny() -> None:
    parallel_seed_test(lambda: make_env("tiny"))


@pytest.mark.parametrize("name", ["paper-boxes", "house"])
def test_pettingzoo_checks_pass_on_every_preset(name: str) -> None:
    """The two environments of the seed test share one render cache: same pictures, rendered once."""
    cfg = preset(name)
    views = ViewCache(cfg, build_scene(cfg))

    def env() -> MissionEnv:
        return MissionEnv(
            cfg, links=[SimLink(d.name, d.face, cfg.grid, cfg.scene, views) for d in cfg.drones]
        )

    parallel_api_test(env(), num_cycles=3)
    parallel_seed_test(env, num_cycles=3)


def test_reset_takes_a_picture_at_every_start_cell() -> None:
    env = make_env("tiny")
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents) == {"drone_0", "drone_1"}
    for agent, info in infos.items():
        cap = info["capture"]
        assert cap is not None and cap.descriptors.shape[1] == 32 and len(cap.descriptors) > 0
        assert info["visits"].sum() == 1
        assert obs[agent].shape == env.observation_space(agent).shape
    # the second drone's start picture was checked against the first one's descriptors
    assert infos["drone_1"]["capture"].database_size_before == int(infos["drone_0"]["capture"].new_mask.sum())


class SpyLinks:
    """Wraps sim links and records every move sent to them."""

    def __init__(self, cfg) -> None:  # type: ignore[no-untyped-def]
        self.sent: list[tuple[str, int]] = []
        self.links = sim_links(cfg)
        for link in self.links:
            orig = link.move

            def move(action: int, _orig=orig, _name=link.name) -> tuple[int, int]:  # type: ignore[no-untyped-def]
                self.sent.append((_name, action))
                return _orig(action)

            link.move = move  # type: ignore[method-assign]


@pytest.mark.parametrize("rule", ["stay", "terminate"])
def test_illegal_moves_are_penalised_and_never_sent_to_a_link(rule: str) -> None:
    cfg = preset("tiny")
    cfg = cfg.replace(reward=RewardConfig(illegal_rule=rule))  # type: ignore[arg-type]
    spy = SpyLinks(cfg)
    env = MissionEnv(cfg, links=spy.links)
    env.reset(seed=0)
    start = env.cells["drone_0"]  # bottom-left: Left and Down are illegal
    assert grid.legal_mask(start, 2, 3) == (False, True, True, False)
    _, rew, term, _, infos = env.step({"drone_0": grid.LEFT, "drone_1": grid.RIGHT})
    assert rew["drone_0"] == -1.0 and infos["drone_0"]["illegal"] and infos["drone_0"]["capture"] is None
    assert env.cells["drone_0"] == start
    assert ("drone_0", grid.LEFT) not in spy.sent and ("drone_1", grid.RIGHT) in spy.sent
    assert term["drone_0"] is (rule == "terminate")


def test_episode_ends_when_the_face_is_covered_or_at_max_steps() -> None:
    cfg = preset("tiny")
    env = MissionEnv(cfg)
    env.reset(seed=0)
    start = env.starts["drone_0"]
    rewards = []
    for _ in range(cfg.grid.cells - 1):
        acts = {a: grid.sweep_action(env.cells[a], 2, 3, env.starts[a]) for a in env.agents}
        _, rew, term, trunc, _ = env.step(acts)
        rewards.append(rew["drone_0"])
    assert term == {"drone_0": True, "drone_1": True} and env.agents == []
    assert all(r > -cfg.reward.step_cost for r in rewards)  # every move into a new cell earns features
    assert start == (1, 0)

    env.reset(seed=0)
    steps = 0
    while env.agents:  # bounce between two cells: never covers
        acts = {a: (grid.RIGHT if env.cells[a][1] == 0 else grid.LEFT) for a in env.agents}
        _, _, term, trunc, _ = env.step(acts)
        steps += 1
    assert steps == cfg.episode.max_steps and all(trunc.values()) and not any(term.values())


def test_features_objective_pays_new_features_on_first_visits_and_nothing_for_revisits() -> None:
    cfg = preset("tiny")
    env = MissionEnv(cfg)
    env.reset(seed=0)
    _, rew, _, _, infos = env.step({"drone_0": grid.RIGHT, "drone_1": grid.RIGHT})
    for a in env.possible_agents:
        parts = infos[a]["reward_parts"]
        assert parts.case == "first" and parts.n_existing == cfg.episode.n_features
        assert parts.n_new == int(infos[a]["capture"].new_mask.sum()) > 0
        assert rew[a] == pytest.approx(parts.n_new / cfg.episode.n_features - cfg.reward.step_cost)
    _, rew, _, _, infos = env.step({"drone_0": grid.LEFT, "drone_1": grid.LEFT})
    for a in env.possible_agents:
        assert infos[a]["reward_parts"].case == "revisit" and infos[a]["reward_parts"].n_new > 0
        assert rew[a] == -cfg.reward.step_cost  # re-photographing earns nothing, whatever it shows


def test_no_fly_cells_are_refused_like_the_edge_and_left_out_of_coverage() -> None:
    base = preset("tiny")
    drones = tuple(dataclasses.replace(d, no_fly=((1, 1),)) for d in base.drones)
    env = MissionEnv(base.replace(drones=drones))
    obs, infos = env.reset(seed=0)
    assert infos["drone_0"]["legal_mask"] == (False, False, True, False)  # (1,0): right is no-fly
    assert obs["drone_0"][6 + 4] == 1.0  # the no-fly cell reads "used up"
    _, rew, _, _, infos = env.step({"drone_0": grid.RIGHT, "drone_1": grid.UP})
    assert infos["drone_0"]["reward_parts"].case == "no_fly" and infos["drone_0"]["illegal"]
    assert rew["drone_0"] == base.reward.illegal_penalty and env.cells["drone_0"] == (1, 0)
    path = [grid.UP, grid.RIGHT, grid.RIGHT, grid.DOWN]  # (1,0) -> (0,0) -> (0,1) -> (0,2) -> (1,2)
    for a in path:
        _, _, term, _, _ = env.step({x: a for x in env.agents})
    assert term["drone_0"] and env.visits["drone_0"][1, 1] == 0  # covered without the no-fly cell


def test_a_face_ends_covered_exactly_when_every_allowed_cell_is_visited() -> None:
    """The environment counts unvisited cells instead of scanning the visit counts: over
    random flights, with and without no-fly cells, a drone's episode ends covered exactly
    when ``grid.covered`` says so."""
    base = preset("tiny")
    rng = np.random.default_rng(3)
    for no_fly in ((), ((1, 1),), ((0, 2), (1, 1))):
        drones = tuple(dataclasses.replace(d, no_fly=no_fly) for d in base.drones)
        env = MissionEnv(base.replace(drones=drones))
        for episode in range(15):
            env.reset(seed=episode)
            while env.agents:
                acts = {a: int(rng.integers(4)) for a in env.agents}
                _, _, term, _, _ = env.step(acts)
                for a, ended in term.items():
                    covered = grid.covered(env.visits[a], env.blocked[a])
                    assert ended == covered, (no_fly, episode, a, env.visits[a])


def test_picture_budget_truncates_a_drone_episode() -> None:
    cfg = preset("tiny")
    cfg = cfg.replace(episode=dataclasses.replace(cfg.episode, max_pictures=3))
    env = MissionEnv(cfg)
    env.reset(seed=0)
    _, _, _, trunc, _ = env.step({"drone_0": grid.LEFT, "drone_1": grid.RIGHT})  # drone_0 illegal
    assert not any(trunc.values())
    _, _, _, trunc, _ = env.step({"drone_0": grid.RIGHT, "drone_1": grid.RIGHT})
    assert trunc == {"drone_0": False, "drone_1": True}  # drone_1 took its 3rd picture
    assert env.agents == ["drone_0"]


def test_revisit_reward_is_the_share_of_new_descriptors_under_the_paper_objective() -> None:
    cfg = preset("tiny")
    env = MissionEnv(cfg.replace(reward=dataclasses.replace(cfg.reward, objective="paper")))
    env.reset(seed=0)
    env.step({"drone_0": grid.RIGHT, "drone_1": grid.RIGHT})
    _, rew, _, _, infos = env.step({"drone_0": grid.LEFT, "drone_1": grid.LEFT})
    for a in env.possible_agents:
        parts = infos[a]["reward_parts"]
        assert parts.case == "revisit" and parts.visits_before == 1
        assert parts.n_existing == infos[a]["capture"].descriptors.shape[0]  # the 'picture' reading
        assert rew[a] == pytest.approx(min(1.0, parts.n_new / parts.n_existing))
        assert rew[a] < 0.5  # a revisit mostly sees known features


def test_same_seed_same_observations_and_rewards() -> None:
    def run(seed: int) -> list[object]:
        env = make_env("tiny")
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        out: list[object] = []
        while env.agents:
            obs, rew, *_ = env.step({a: int(rng.integers(4)) for a in env.agents})
            out.append(sorted((a, o.tobytes(), rew[a]) for a, o in obs.items()))
        return out

    assert run(3) == run(3)
