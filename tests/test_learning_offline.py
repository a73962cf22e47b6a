"""Learning from recordings: logged episodes, recomputed rewards, grid refusal, importance
weights of 1 under the behaviour policy, and ``train-from-log`` on a ``dmarl fly`` recording."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from dmarl.commands import evaluate, pretrain, train
from dmarl.config import preset
from dmarl.errors import RecordingError
from dmarl.learning import checkpoint as ck
from dmarl.learning.offline import (
    OfflineConfig,
    concat_batches,
    logged_batch,
    read_logged_episodes,
    train_from_log,
)
from dmarl.learning.reinforce import ReinforceConfig, batch_loss
from dmarl.learning.simtrain import new_network
from dmarl.log import events as ev
from dmarl.log.mcap_io import open_recording


def fly(tmp: Path, name: str, *args: str) -> Path:
    out = tmp / f"{name}.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "fly", "--preset", "tiny", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("recordings")
    net_path = ck.save(tmp / "net.safetensors", new_network(preset("tiny"), (64,), seed=11), (2, 3))
    return {
        "random": fly(tmp, "random", "--policy", "random", "--episodes", "2", "--seed", "4"),
        "network": fly(tmp, "network", "--policy", str(net_path), "--episodes", "2", "--seed", "5"),
        "net_path": net_path,
    }


def app() -> typer.Typer:
    a = typer.Typer()
    for module in (pretrain, train, evaluate):
        module.register(a)
    return a


def test_logged_episodes_are_the_recorded_steps(recordings: dict[str, Path]) -> None:
    rec = recordings["random"]
    data = read_logged_episodes([rec], 2, 3, 10)
    steps = [e for e in open_recording(rec).events() if isinstance(e, ev.Step)]
    assert len(data.episodes) == 2 * 2 and data.steps == len(steps) and data.dropped_incomplete == 0
    first = data.episodes[0]
    logged = [s for s in steps if (s.episode, s.drone) == (first.episode, first.drone)]
    assert np.array_equal(first.obs, np.asarray([s.observation for s in logged], dtype=np.float32))
    assert first.actions.tolist() == [s.action for s in logged]
    assert np.allclose(first.behaviour_logp, math.log(0.25))
    assert first.rewards.tolist() == pytest.approx([s.reward for s in logged])


def test_recomputed_rewards_reproduce_the_log_and_follow_another_config(recordings: dict[str, Path]) -> None:
    rec = recordings["random"]
    cfg = preset("tiny")
    same = read_logged_episodes([rec], 2, 3, 10, cfg.reward)
    for e in same.episodes:
        assert np.array_equal(e.rewards, e.logged_rewards)
    other = dataclasses.replace(cfg.reward, existing="database", illegal_penalty=-0.5)
    what_if = read_logged_episodes([rec], 2, 3, 10, other)
    changed = [e for e in what_if.episodes if not np.array_equal(e.rewards, e.logged_rewards)]
    assert changed, "another reward config must change some rewards"
    for e in what_if.episodes:
        assert np.all(e.rewards[e.illegal] == -0.5)


def test_a_recording_of_another_grid_is_refused_naming_both_grids(recordings: dict[str, Path]) -> None:
    with pytest.raises(RecordingError, match=r"flown on a 2x3 grid but the policy is for 3x3"):
        read_logged_episodes([recordings["random"]], 3, 3, 10)


def test_a_folder_without_recordings_is_refused(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"holds no \.mcap recordings"):
        read_logged_episodes([tmp_path], 2, 3, 10)


def test_behaviour_policy_as_target_gives_weights_one_and_the_on_policy_loss(
    recordings: dict[str, Path],
) -> None:
    data = read_logged_episodes([recordings["network"]], 2, 3, 10)
    net = ck.load(recordings["net_path"]).network
    cfg = ReinforceConfig(gamma=0.9, baseline="mean")
    logged = logged_batch(data.episodes, 12)
    loss_off, st_off = batch_loss(net, logged, cfg)
    on = dataclasses.replace(logged, behaviour_logp=None, on_policy=None)
    loss_on, _ = batch_loss(net, on, cfg)
    assert st_off["weight_mean"] == pytest.approx(1.0, abs=1e-5)
    assert float(loss_off.detach()) == pytest.approx(float(loss_on.detach()), rel=1e-4, abs=1e-6)
    g_off = torch.autograd.grad(loss_off, list(net.parameters()))
    g_on = torch.autograd.grad(loss_on, list(net.parameters()))
    for a, b in zip(g_off, g_on, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


def test_another_policy_gets_weights_below_one_and_fresh_rollouts_weight_one(
    recordings: dict[str, Path],
) -> None:
    data = read_logged_episodes([recordings["random"]], 2, 3, 10)
    net = ck.load(recordings["net_path"]).network
    logged = logged_batch(data.episodes, 12)
    fresh = dataclasses.replace(logged_batch(data.episodes[:1], 12), behaviour_logp=None, on_policy=None)
    mixed = concat_batches(logged, fresh)
    assert mixed.on_policy is not None and mixed.on_policy.tolist() == [False] * len(data.episodes) + [True]
    _, st = batch_loss(net, mixed, ReinforceConfig())
    assert 0.0 < st["weight_mean"] < 1.0


def test_offline_training_changes_the_policy_and_is_seeded(recordings: dict[str, Path]) -> None:
    data = read_logged_episodes([recordings["random"]], 2, 3, 10)
    cfg = OfflineConfig(updates=3, logged_per_update=2, reinforce=ReinforceConfig(lr=0.01), seed=1)
    a = train_from_log(data.episodes, new_network(preset("tiny"), (64,), 0), cfg, 2, 3)
    b = train_from_log(data.episodes, new_network(preset("tiny"), (64,), 0), cfg, 2, 3)
    fresh = new_network(preset("tiny"), (64,), 0)
    assert len(a.curves) == 3 and a.curves.episodes == [2, 4, 6]
    assert all(torch.equal(p, q) for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(a.net.parameters(), fresh.parameters(), strict=True))


def test_train_from_log_runs_on_a_dmarl_fly_recording(recordings: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "off.safetensors"
    result = CliRunner().invoke(
        app(),
        [
            "train-from-log",
            str(recordings["random"]),
            "--updates",
            "2",
            "--fresh-rollouts",
            "1",
            "--recompute-rewards",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "0 episode(s) changed" in result.output
    back = ck.load(out)
    assert back.grid == (2, 3) and back.train_config["stage"] == "offline"
    assert back.train_config["recordings"] == [str(recordings["random"])]
    assert out.with_suffix(".png").is_file() and out.with_suffix(".curves.json").is_file()


def test_train_from_log_refuses_a_checkpoint_of_another_grid(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    other = ck.save(tmp_path / "p33.safetensors", new_network(preset("paper-boxes"), (8,), 0), (3, 3))
    result = CliRunner().invoke(app(), ["train-from-log", str(recordings["random"]), "--init", str(other)])
    assert result.exit_code != 0
    assert "3x3 grid but the mission's grid is 2x3" in str(result.exception)
