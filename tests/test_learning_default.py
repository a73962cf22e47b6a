"""The trained policies shipped in the package, and the helpers that report on training."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from dmarl.config import preset
from dmarl.learning import checkpoint as ck
from dmarl.learning.gridworld import GridWorldConfig
from dmarl.learning.plots import smooth, updates_to_reach
from dmarl.learning.policies import NetworkPolicy, default_checkpoint_path, load_policy
from dmarl.learning.pretrain import evaluate_gridworld


@pytest.mark.parametrize("name", ["paper-boxes", "tiny", "house"])
def test_a_trained_policy_ships_for_the_preset_and_covers_its_grid(name: str) -> None:
    cfg = preset(name)
    rows, cols = cfg.grid.rows, cfg.grid.cols
    path = default_checkpoint_path(rows, cols)
    assert path is not None and path.stat().st_size < 64_000
    pol = load_policy("default", cfg)
    assert isinstance(pol, NetworkPolicy) and pol.name.startswith("default:")
    ckpt = ck.load(path)
    assert ckpt.grid == (rows, cols) and ckpt.train_config["tool"] == "make_default_policy"
    world = GridWorldConfig(
        rows=rows, cols=cols, max_steps=cfg.episode.max_steps, max_visit=cfg.reward.max_visit
    )
    gen = torch.Generator().manual_seed(0)
    for start in (cfg.drones[0].start_cell(cfg.grid), None):
        ev = evaluate_gridworld(ckpt.network, dataclasses.replace(world, start=start), 1000, gen)
        assert ev.clean_full_rate >= 0.95, (start, ev)


def test_smooth_is_a_trailing_mean() -> None:
    assert smooth([1.0, 3.0, 5.0, 7.0], 2).tolist() == [1.0, 2.0, 4.0, 6.0]
    assert smooth([2.0, 4.0], 1).tolist() == [2.0, 4.0]


def test_updates_to_reach_is_one_based_and_none_when_never() -> None:
    assert updates_to_reach([0.0, 5.0, 8.0, 8.0], 7.5) == 3
    assert updates_to_reach([8.0], 7.5) == 1
    assert updates_to_reach([0.0, 1.0], 7.5) is None
    assert updates_to_reach([0.0, 10.0, 10.0], 7.5, window=2) == 3
    assert not math.isnan(smooth([1.0], 5)[0])


def test_the_patchy_policy_ships_and_finds_more_than_the_sweep() -> None:
    """Where cells differ in value, the shipped learned policy spends its picture budget
    better than the sweep (the full figures: tools/bench_learning.py, docs/learning.md)."""
    from dmarl.learning.evaluate import evaluate
    from dmarl.learning.policies import policy_spec

    cfg = preset("patchy")
    path = default_checkpoint_path(3, 3, "patchy")
    assert path is not None and path.name == "policy_patchy.safetensors"
    name, data = policy_spec("default", cfg)
    assert name == "default:policy_patchy.safetensors" and data is not None
    learned = evaluate(cfg, name, data, 3, seed=1000)
    sweep = evaluate(cfg, "sweep", None, 3, seed=1000)
    assert learned.pictures.mean == sweep.pictures.mean == 10.0  # the same budget
    assert learned.new_features.mean > 1.15 * sweep.new_features.mean
    assert load_policy("default", preset("paper-boxes")).name == "default:policy_3x3.safetensors"
