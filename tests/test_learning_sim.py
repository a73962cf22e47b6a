"""Training in the simulator, evaluation against baselines, and the learning CLI commands."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from dmarl.commands import evaluate as evaluate_cmds
from dmarl.commands import pretrain, train
from dmarl.config import preset
from dmarl.errors import ConfigError
from dmarl.learning import checkpoint as ck
from dmarl.learning.evaluate import evaluate
from dmarl.learning.policies import load_policy
from dmarl.learning.reinforce import ReinforceConfig
from dmarl.learning.rollouts import episode_seed
from dmarl.learning.simtrain import SimTrainConfig, new_network, train_in_sim
from dmarl.log.mcap_io import open_recording


def app() -> typer.Typer:
    a = typer.Typer()
    for module in (pretrain, train, evaluate_cmds):
        module.register(a)
    return a


def test_sim_training_makes_one_update_per_batch_and_is_seeded() -> None:
    cfg = preset("tiny")
    tc = SimTrainConfig(updates=2, reinforce=ReinforceConfig(lr=0.01, batch_episodes=4), seed=3)
    a = train_in_sim(cfg, tc)
    b = train_in_sim(cfg, tc)
    assert a.curves.episodes == [4, 8]  # 2 mission episodes x 2 drones per update
    assert all(torch.equal(p, q) for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True))
    assert a.curves.return_mean == b.curves.return_mean
    assert all(0.0 <= c <= 1.0 for c in a.curves.coverage_mean)
    assert all(n > 0 for n in a.curves.new_per_picture) and all(n > 0 for n in a.curves.new_features)


def test_training_rollouts_are_the_same_in_worker_processes() -> None:
    cfg = preset("tiny")
    tc = SimTrainConfig(updates=2, reinforce=ReinforceConfig(lr=0.05, batch_episodes=6), seed=2)
    one = train_in_sim(cfg, tc)
    two = train_in_sim(cfg, tc, workers=2)
    assert one.curves.to_dict() == two.curves.to_dict()
    assert all(torch.equal(p, q) for p, q in zip(one.net.parameters(), two.net.parameters(), strict=True))


def test_recorded_training_rollouts_carry_their_policy_and_verify(tmp_path: Path) -> None:
    """Every rollout's recording names its own mission seed, the scene it was flown in and
    the exact checkpoint that flew it, so `dmarl replay --verify` reproduces it."""
    from dmarl.cli import app as dmarl_app

    cfg = preset("tiny")
    tc = SimTrainConfig(updates=2, reinforce=ReinforceConfig(lr=0.05, batch_episodes=2), seed=1)
    train_in_sim(cfg, tc, record=lambda u, i: str(tmp_path / f"u{u}_{i}.mcap"))
    paths = sorted(tmp_path.glob("*.mcap"))
    assert [p.name for p in paths] == ["u0_0.mcap", "u1_0.mcap"]
    hashes = []
    for u, path in enumerate(paths):
        rec = open_recording(path)
        assert rec.metadata["seed"] == str(episode_seed(1, u, 0))
        assert json.loads(rec.metadata["config_json"])["scene"]["seed"] == cfg.seed
        ((_, _, data),) = rec.attachments
        ckpt = ck.from_bytes(data)
        hashes.append(ckpt.sha256)
        assert rec.metadata["policy_sha256"] == ckpt.sha256
        res = CliRunner().invoke(dmarl_app, ["replay", str(path), "--verify", "--json"])
        assert res.exit_code == 0, res.output
        report = json.loads(res.output)["verify"]
        assert report["ok"] and report["checked"]["renders"] > 0 and report["checked"]["probabilities"] > 0
    assert hashes[0] != hashes[1]  # the update between them changed the weights


def test_evaluate_reports_baselines_honestly() -> None:
    cfg = preset("tiny")
    sweep = evaluate(cfg, "sweep", None, 3, seed=0)
    rand = evaluate(cfg, "random", None, 3, seed=0)
    assert sweep.samples == 6 and sweep.coverage.mean == 1.0 and sweep.full_coverage_rate == 1.0
    assert sweep.length.mean == 5.0 and sweep.illegal_total == 0 and sweep.returns.ci95 >= 0
    assert sweep.pictures.mean == 12.0 and sweep.new_features.mean > 0
    assert rand.illegal.mean > 0 and rand.coverage.mean < 1.0
    for face, h in sweep.heatmaps.items():
        assert face in ("+x", "+y") and h.shape == (2, 3) and np.all(h == 1.0)
    d = sweep.to_dict()
    for key in ("return_mean", "length_mean", "coverage_mean", "illegal_moves", "new_features_mean"):
        assert key in d
    again = evaluate(cfg, "random", None, 3, seed=0, workers=2)
    assert again.to_dict() == rand.to_dict()


def test_new_features_mean_is_the_distinct_descriptors_of_each_mission_episode() -> None:
    from dmarl.mission import Mission

    cfg = preset("tiny")
    report = evaluate(cfg, "random", None, 2, seed=5)
    scene = dataclasses.replace(
        cfg.scene, seed=5
    )  # --seed 5 picks the scene; episodes get seeds of their own
    sizes = []
    for i in range(2):
        one = cfg.replace(seed=episode_seed(5, 0, i), scene=scene)
        res = Mission(one, load_policy("random", cfg)).run(1).episodes[0]
        assert res.new_features == res.database_size
        sizes.append(res.database_size)
    assert report.new_features.mean == pytest.approx(sum(sizes) / 2)


def test_evaluate_cli_prints_json_and_draws_heatmaps(tmp_path: Path) -> None:
    heat = tmp_path / "heat.png"
    args = [
        "evaluate",
        "--policy",
        "sweep",
        "--preset",
        "tiny",
        "--episodes",
        "2",
        "--json",
        "--heatmap",
        str(heat),
    ]
    result = CliRunner().invoke(app(), args)
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["coverage_mean"] == 1.0 and data["illegal_moves"] == 0.0 and data["episodes"] == 2
    assert heat.is_file() and heat.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from dmarl.features import cv

    picture = cv.decode_png(heat.read_bytes())
    yellow = np.all(picture == cv.viridis(1.0), axis=-1)  # every cell visited in both episodes
    assert yellow.sum() > 0.1 * picture.shape[0] * picture.shape[1]


def test_heatmap_cells_take_the_colour_of_their_value_and_long_titles_fit() -> None:
    from dmarl.features import cv
    from dmarl.learning.heatmap import heatmap_image

    values = np.array([[0.0, 0.25, 1.0], [0.5, 0.75, 0.1]])
    img = heatmap_image({"+x": values, "-y": values[::-1]}, "t")
    for face_values in (values, values[::-1]):
        for v in face_values.ravel():
            # each cell is a block of its colour (the value's text covers only its middle)
            assert np.all(img == cv.viridis(v), axis=-1).sum() > 200
    title = "a policy with a long name on a preset: 50 episodes in a_recording_with_a_long_name.mcap"
    wide = heatmap_image({"+x": np.zeros((1, 2))}, title)
    assert wide.shape[1] >= cv.text_size(title, 0.5)[0] + 20
    dark = np.any(wide[:30] < 128, axis=-1)  # the title's ink, inside the picture on both sides
    cols = np.flatnonzero(dark.any(axis=0))
    assert cols.min() > 0 and cols.max() < wide.shape[1] - 1


def test_heatmap_marks_no_fly_cells() -> None:
    """A no-fly cell (in a replay: one the recording never saw) was drawn as a dark 0.00
    cell, as if the policy had missed it; it is light grey, marked no-fly."""
    from dmarl.features import cv
    from dmarl.learning.heatmap import NO_FLY, heatmap_image

    values = np.array([[0.0, 1.0], [0.5, 0.0]])
    img = heatmap_image({"+x": values}, "t", {"+x": [(1, 1)]})
    assert np.all(img == NO_FLY, axis=-1).sum() > 200
    assert (
        np.all(img == cv.viridis(0.0), axis=-1).sum()
        < 0.6 * np.all(heatmap_image({"+x": values}, "t") == cv.viridis(0.0), axis=-1).sum()
    )


def test_a_heatmap_that_cannot_be_written_whole_leaves_the_previous_one_and_names_its_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full disk left a truncated PNG in the heatmap's place (over the previous one), and
    the error line named no file: "error: No space left on device; check the path, ..."."""
    import errno

    from dmarl.learning.heatmap import write_heatmaps

    path = tmp_path / "h.png"
    write_heatmaps({"+x": np.ones((2, 3))}, path, "before")
    before = path.read_bytes()
    real_write = Path.write_bytes

    def disk_full(self: Path, data: bytes) -> int:
        real_write(self, bytes(data)[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", disk_full)
    with pytest.raises(OSError, match="No space left") as info:
        write_heatmaps({"+x": np.zeros((2, 3))}, path, "after")
    assert info.value.filename == str(path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["h.png"]


def test_two_evaluations_writing_one_heatmap_never_share_its_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two `evaluate --heatmap same.png` runs wrote one `same.tmp.png`: the later rename found
    it gone ("No such file or directory: same.png") after the whole evaluation."""
    from dmarl.learning import heatmap

    path = tmp_path / "h.png"
    real_replace = heatmap.os.replace

    def other_run_first(src: str, dst: str) -> None:  # another process writes meanwhile
        with monkeypatch.context() as m:
            m.setattr(heatmap.os, "getpid", lambda: 999_999_999)
            m.setattr(heatmap.os, "replace", real_replace)
            heatmap.write_heatmaps({"+x": np.zeros((2, 3))}, path, "other")
        real_replace(src, dst)

    monkeypatch.setattr(heatmap.os, "replace", other_run_first)
    heatmap.write_heatmaps({"+x": np.ones((2, 3))}, path, "mine")
    assert heatmap.temporary_path(path).suffix == ".png"  # the encoder reads the format from it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.png"]


def test_init_default_starts_from_the_policy_shipped_for_the_preset(tmp_path: Path) -> None:
    """`--policy default` on patchy flies policy_patchy, but `train --preset patchy --init
    default` started from policy_3x3 (the grid's), not the policy shipped for the preset."""
    out = tmp_path / "t.safetensors"
    args = ["train", "--preset", "patchy", "--init", "default", "--updates", "1", "--batch-episodes", "2"]
    r = CliRunner().invoke(app(), [*args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert Path(ck.load(out).train_config["init"]).name == "policy_patchy.safetensors"
    assert load_policy("default", preset("patchy")).name == "default:policy_patchy.safetensors"


def test_record_into_a_folder_of_an_earlier_run_is_refused_before_any_rollout(tmp_path: Path) -> None:
    """A second `train --record DIR` met the first run's DIR/train_0003_0000.mcap at its
    fourth update: three updates flown, then "already exists: choose a new path", the
    training lost."""
    rec = tmp_path / "rec"
    rec.mkdir()
    earlier = rec / "train_0003_0000.mcap"
    earlier.write_bytes(b"an earlier run's recording")
    out = tmp_path / "t.safetensors"
    args = ["train", "--preset", "tiny", "--init", "none", "--updates", "4", "--batch-episodes", "2"]
    r = CliRunner().invoke(app(), [*args, "--record", str(rec), "--out", str(out)])
    assert r.exit_code != 0
    assert "--record" in str(r.exception) and "train_0003_0000.mcap" in str(r.exception)
    assert sorted(p.name for p in rec.iterdir()) == ["train_0003_0000.mcap"]  # nothing flown
    assert earlier.read_bytes() == b"an earlier run's recording" and not out.exists()


def test_record_into_a_file_is_one_line_saying_so(tmp_path: Path) -> None:
    """`train --record run.mcap` (a recording, not a folder) said "run.mcap: File exists;
    check the path, its permissions and free space"."""
    victim = tmp_path / "run.mcap"
    victim.write_bytes(b"a recording that must survive")
    out = tmp_path / "t.safetensors"
    args = ["train", "--preset", "tiny", "--init", "none", "--updates", "1", "--batch-episodes", "2"]
    for record, needle in ((victim, "is not a folder:"), (victim / "sub", "run.mcap is a file")):
        r = CliRunner().invoke(app(), [*args, "--record", str(record), "--out", str(out)])
        assert r.exit_code != 0 and isinstance(r.exception, ConfigError), r.output
        message = str(r.exception)
        assert needle in message and "give a folder for the rollouts' recordings" in message
        assert "permissions" not in message
    assert victim.read_bytes() == b"a recording that must survive" and not out.exists()


def test_train_cli_from_a_pretrained_checkpoint_and_records(tmp_path: Path) -> None:
    pre = tmp_path / "pre.safetensors"
    r = CliRunner().invoke(
        app(), ["pretrain", "--grid", "2x3", "--episodes", "300", "--out", str(pre), "--eval-episodes", "50"]
    )
    assert r.exit_code == 0, r.output
    assert pre.is_file() and pre.with_suffix(".png").is_file()
    meta = ck.load(pre).train_config
    assert meta["stage"] == "pretrain" and meta["world"]["rows"] == 2 and meta["world"]["max_steps"] == 10
    out, rec = tmp_path / "trained.safetensors", tmp_path / "rec"
    r = CliRunner().invoke(
        app(),
        [
            "train",
            "--preset",
            "tiny",
            "--init",
            str(pre),
            "--updates",
            "2",
            "--batch-episodes",
            "2",
            "--out",
            str(out),
            "--record",
            str(rec),
        ],
    )
    assert r.exit_code == 0, r.output
    trained = ck.load(out)
    assert trained.grid == (2, 3) and trained.train_config["init"] == str(pre)
    assert sorted(p.name for p in rec.glob("*.mcap")) == ["train_0000_0000.mcap", "train_0001_0000.mcap"]
    assert out.with_suffix(".curves.json").is_file()


def test_pretrain_refuses_a_bad_grid_in_one_line() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "pretrain", "--grid", "3by3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip() == "error: bad grid '3by3': expected ROWSxCOLS, e.g. 3x3"


def test_train_refuses_a_checkpoint_of_another_grid(tmp_path: Path) -> None:
    other = ck.save(tmp_path / "p55.safetensors", new_network(preset("house"), (8,), 0), (5, 5))
    r = CliRunner().invoke(app(), ["train", "--preset", "tiny", "--init", str(other), "--updates", "1"])
    assert r.exit_code != 0 and "5x5 grid but the mission's grid is 2x3" in str(r.exception)


def test_evaluate_of_a_config_flies_its_seed_as_fly_does(tmp_path: Path) -> None:
    # `dmarl evaluate --config mission.toml` flew seed 0 whatever the file's `seed`, so its
    # scene and episodes were not the mission `dmarl fly --config` and `dmarl train --config`
    # fly; --seed still overrides it, and a preset (seed 0) evaluates as before
    mission = tmp_path / "mission.toml"
    mission.write_text('preset = "tiny"\nseed = 7\n')

    def run(*extra: str) -> dict[str, Any]:
        args = ["evaluate", "--policy", "sweep", "--episodes", "1", "--no-heatmap", "--json", *extra]
        result = CliRunner().invoke(app(), args)
        assert result.exit_code == 0, result.output
        return json.loads(result.output)  # type: ignore[no-any-return]

    from_file = run("--config", str(mission))
    assert from_file["seed"] == 7
    assert run("--config", str(mission), "--seed", "7") == from_file
    assert run("--config", str(mission), "--seed", "0")["seed"] == 0
    assert run("--preset", "tiny")["seed"] == 0
    cfg = preset("tiny").replace(seed=7)
    flown = evaluate(cfg, "sweep", None, 1, seed=7).to_dict()
    assert from_file["new_features_mean"] == flown["new_features_mean"]
