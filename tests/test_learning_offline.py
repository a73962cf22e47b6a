"""Learning from recordings: logged episodes and recomputed rewards, the recording served
back as a world (replay link), the per-recording choice of estimator, importance weights of
1 under the behaviour policy, and ``train-from-log`` / ``fly --link replay:`` end to end."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from dmarl.cli import app as dmarl_app
from dmarl.commands import evaluate, pretrain, train
from dmarl.config import preset
from dmarl.errors import ConfigError, RecordingError
from dmarl.learning import checkpoint as ck
from dmarl.learning.evaluate import evaluate as evaluate_policy
from dmarl.learning.offline import (
    OfflineConfig,
    concat_batches,
    logged_batch,
    plan,
    read_logged_episodes,
    train_from_log,
)
from dmarl.learning.reinforce import ReinforceConfig, batch_loss
from dmarl.learning.rollouts import World, environment, world_config
from dmarl.learning.simtrain import new_network
from dmarl.log import events as ev
from dmarl.log.mcap_io import open_recording
from dmarl.mission import Mission
from dmarl.replay.views import read_views


def fly(tmp: Path, name: str, *args: str) -> Path:
    out = tmp / f"{name}.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "fly", "--out", str(out), *args],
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
    tiny = ("--preset", "tiny")
    return {
        "random": fly(tmp, "random", *tiny, "--policy", "random", "--episodes", "2", "--seed", "4"),
        "network": fly(tmp, "network", *tiny, "--policy", str(net_path), "--episodes", "2", "--seed", "5"),
        "sweep": fly(tmp, "sweep", *tiny, "--policy", "sweep", "--seed", "6"),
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
    assert len(data.missions) == 2 and len(data.episodes) == 2 * 2
    assert data.steps == len(steps) and data.dropped_incomplete == 0
    first = data.episodes[0]
    logged = [s for s in steps if (s.episode, s.drone) == (first.episode, first.drone)]
    assert np.array_equal(first.obs, np.asarray([s.observation for s in logged], dtype=np.float32))
    assert first.actions.tolist() == [s.action for s in logged]
    assert np.allclose(first.behaviour_logp, math.log(0.25))
    assert first.rewards.tolist() == pytest.approx([s.reward for s in logged])
    assert [e.order for e in data.missions[0]] == [0, 1]


def test_recomputed_rewards_reproduce_the_log_and_follow_another_config(recordings: dict[str, Path]) -> None:
    rec = recordings["random"]
    cfg = preset("tiny")
    same = read_logged_episodes([rec], 2, 3, 10, cfg.reward)
    for e in same.episodes:
        assert np.array_equal(e.rewards, e.logged_rewards)
    other = dataclasses.replace(cfg.reward, objective="paper", illegal_penalty=-0.5)
    what_if = read_logged_episodes([rec], 2, 3, 10, other)
    changed = [e for e in what_if.episodes if not np.array_equal(e.rewards, e.logged_rewards)]
    assert changed, "another reward config must change some rewards"
    for e in what_if.episodes:
        assert np.all(e.rewards[e.illegal] == -0.5)


def test_a_recording_of_another_grid_is_refused_naming_both_grids(recordings: dict[str, Path]) -> None:
    with pytest.raises(RecordingError, match=r"flown on a 2x3 grid but the policy is for 3x3"):
        read_logged_episodes([recordings["random"]], 3, 3, 10)


def test_a_recording_of_another_grid_is_told_what_sets_the_policys_grid(recordings: dict[str, Path]) -> None:
    """The refusal used to advise "--init a 2x3 checkpoint"; but the policy's grid is the
    task's (--preset/--config, else the first recording) and --init must fit it, so that
    advice only led to a second refusal."""
    with pytest.raises(RecordingError) as info:
        read_logged_episodes([recordings["random"]], 3, 3, 10)
    message = str(info.value)
    assert "--init" not in message
    assert "--preset/--config, else the first recording" in message and "of one grid" in message


def test_a_folder_without_recordings_is_refused(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"holds no \.mcap recordings"):
        read_logged_episodes([tmp_path], 2, 3, 10)


def test_a_folder_entry_named_like_a_recording_that_is_none_is_named(tmp_path: Path) -> None:
    from dmarl.learning.offline import expand_paths

    (tmp_path / "a.mcap").write_bytes(b"")
    (tmp_path / "x.mcap").mkdir()
    with pytest.raises(RecordingError, match=r"x\.mcap is a folder, not a recording"):
        expand_paths([tmp_path])
    (tmp_path / "x.mcap").rmdir()
    (tmp_path / "x.mcap").symlink_to(tmp_path / "gone.mcap")
    with pytest.raises(RecordingError, match=r"x\.mcap is a link to nothing, not a recording"):
        expand_paths([tmp_path])


def test_a_recording_given_twice_is_refused_not_counted_twice(tmp_path: Path) -> None:
    """`train-from-log recordings/a.mcap recordings/` weighted a.mcap's episodes double."""
    from dmarl.learning.offline import expand_paths

    (tmp_path / "a.mcap").write_bytes(b"")
    (tmp_path / "b.mcap").write_bytes(b"")
    assert expand_paths([tmp_path]) == [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    with pytest.raises(RecordingError, match=r"a\.mcap is given twice: name each recording once"):
        expand_paths([tmp_path / "a.mcap", tmp_path])
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "link.mcap").symlink_to(tmp_path / "b.mcap")
    with pytest.raises(RecordingError, match=r"link\.mcap is given twice \(also as .*b\.mcap\)"):
        expand_paths([tmp_path / "b.mcap", tmp_path / "elsewhere" / "link.mcap"])


def test_behaviour_policy_as_target_gives_weights_one_and_the_on_policy_loss(
    recordings: dict[str, Path],
) -> None:
    data = read_logged_episodes([recordings["network"]], 2, 3, 10)
    net = ck.load(recordings["net_path"]).network
    cfg = ReinforceConfig(gamma=0.9, baseline="mean")
    logged = logged_batch(data.missions, 12)
    loss_off, st_off = batch_loss(net, logged, cfg)
    on = dataclasses.replace(logged, behaviour_logp=None, on_policy=None)
    loss_on, _ = batch_loss(net, on, cfg)
    assert st_off["weight_mean"] == pytest.approx(1.0, abs=1e-5)
    assert float(loss_off.detach()) == pytest.approx(float(loss_on.detach()), rel=1e-4, abs=1e-6)
    g_off = torch.autograd.grad(loss_off, list(net.parameters()))
    g_on = torch.autograd.grad(loss_on, list(net.parameters()))
    for a, b in zip(g_off, g_on, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


def test_another_policy_gets_weights_unlike_one_and_on_policy_parts_weight_one(
    recordings: dict[str, Path],
) -> None:
    data = read_logged_episodes([recordings["random"]], 2, 3, 10)
    net = ck.load(recordings["net_path"]).network
    logged = logged_batch(data.missions, 12)
    fresh = dataclasses.replace(logged_batch(data.missions[:1], 12), behaviour_logp=None, on_policy=None)
    mixed = concat_batches([logged, fresh])
    assert mixed.on_policy is not None and mixed.on_policy.tolist() == [False] * 4 + [True] * 2
    assert mixed.groups is not None and mixed.groups.tolist() == [0, 0, 1, 1, 2, 2]
    _, st = batch_loss(net, mixed, ReinforceConfig())
    assert st["weight_mean"] != pytest.approx(1.0)


# ----------------------------------------------------------------------------- a recording as a world


def test_the_replay_link_serves_the_logged_pictures_and_reproduces_the_flight(
    recordings: dict[str, Path],
) -> None:
    """The sweep flown again inside its own recording meets the same pictures in the same
    order: every reward, novelty mask and picture is the logged one."""
    rec = open_recording(recordings["sweep"])
    views = read_views(recordings["sweep"])
    assert views.complete and views.pictures == 12
    world = World("replay", str(recordings["sweep"]))
    cfg = world_config(world, None, seed=6)
    assert all(d.link == "replay" and d.no_fly == () for d in cfg.drones)
    from dmarl.learning.policies import load_policy

    sink_events: list[ev.Event] = []

    class Sink:
        def write(self, e: ev.Event) -> None:
            sink_events.append(e)

        def flush_step(self) -> None:
            pass

    Mission(cfg, load_policy("sweep", cfg), sink=Sink(), env=environment(world, cfg)).run(1)
    logged = [e for e in rec.events() if isinstance(e, (ev.Step, ev.Capture))]
    again = [e for e in sink_events if isinstance(e, (ev.Step, ev.Capture))]
    assert len(logged) == len(again)
    for a, b in zip(logged, again, strict=True):
        if isinstance(a, ev.Step):
            assert isinstance(b, ev.Step) and (a.action, a.reward, a.n_new) == (b.action, b.reward, b.n_new)
        else:
            assert isinstance(b, ev.Capture) and a.jpeg == b.jpeg
            assert np.array_equal(a.descriptors, b.descriptors) and np.array_equal(a.new_mask, b.new_mask)


def test_cells_a_recording_never_saw_are_no_fly_and_counted(tmp_path: Path) -> None:
    """A sweep with a picture budget sees 3 of 6 cells per face; flown again in it, a random
    policy is refused the others (and they are counted), never sent there."""
    short = tmp_path / "short.toml"
    short.write_text('preset = "tiny"\n[episode]\nmax_pictures = 3\n')
    src = fly(tmp_path, "budget", "--config", str(short), "--policy", "sweep")
    views = read_views(src)
    assert not views.complete and all(len(views.unseen(d.face)) == 3 for d in views.cfg.drones)
    world = World("replay", str(src))
    task = preset("tiny")
    report = evaluate_policy(task, "random", None, 4, seed=1, world=world)
    assert report.no_fly_total > 0 and report.coverage.mean <= 1.0
    assert report.heatmaps["+x"][0, 0] == 0.0  # top-left was never photographed: never entered
    assert "replay of" in report.world
    # the picture drew those cells as 0.00, like cells no episode happened to reach, while
    # the coverage it sits beside leaves them out: they are marked no-fly, in the JSON too
    assert all(len(report.no_fly_cells[d.face]) == 3 for d in views.cfg.drones)
    assert (0, 0) in report.no_fly_cells["+x"]
    assert report.to_dict()["no_fly_cells"]["+x"] == [list(c) for c in report.no_fly_cells["+x"]]


def test_estimator_plan_per_recording(recordings: dict[str, Path], tmp_path: Path) -> None:
    sweep = read_logged_episodes([recordings["sweep"]], 2, 3, 10)
    rand = read_logged_episodes([recordings["random"]], 2, 3, 10)
    assert plan("s", True, 0, sweep.missions, "auto").estimator == "replay"
    assert plan("r", False, 2, rand.missions, "auto").estimator == "importance"
    masked = plan("s", False, 3, sweep.missions, "auto")
    assert masked.estimator == "replay" and "deterministic" in masked.reason
    assert plan("r", True, 0, rand.missions, "importance").estimator == "importance"
    with pytest.raises(RecordingError, match="no finished mission episode"):
        plan("x", False, 1, [], "importance")


def test_deterministic_flights_teach_through_the_replay(recordings: dict[str, Path]) -> None:
    """A sweep's episodes give the importance estimator a zero gradient (every logged episode
    is the same, so the baseline cancels the return); flown in as a world they teach."""
    task = preset("tiny")
    cfg = OfflineConfig(updates=3, replay_rollouts=4, reinforce=ReinforceConfig(lr=0.05), seed=1)
    a = train_from_log(new_network(task, (32,), 0), cfg, task, replay=[str(recordings["sweep"])])
    b = train_from_log(new_network(task, (32,), 0), cfg, task, replay=[str(recordings["sweep"])])
    fresh = new_network(task, (32,), 0)
    assert a.curves.episodes == [8, 16, 24]
    assert all(torch.equal(p, q) for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(a.net.parameters(), fresh.parameters(), strict=True))
    logged = read_logged_episodes([recordings["sweep"]], 2, 3, 10).missions
    net = new_network(task, (32,), 0)
    loss, _ = batch_loss(net, logged_batch(logged + logged, 12), ReinforceConfig(baseline="mean"))
    grads = torch.autograd.grad(loss, list(net.parameters()))
    assert all(float(g.abs().max()) < 1e-6 for g in grads)  # zero, up to rounding


def test_offline_training_from_logged_episodes_is_seeded(recordings: dict[str, Path]) -> None:
    task = preset("tiny")
    data = read_logged_episodes([recordings["random"]], 2, 3, 10)
    cfg = OfflineConfig(updates=3, logged_per_update=1, reinforce=ReinforceConfig(lr=0.01), seed=1)
    a = train_from_log(new_network(task, (64,), 0), cfg, task, logged=data.missions)
    b = train_from_log(new_network(task, (64,), 0), cfg, task, logged=data.missions)
    assert len(a.curves) == 3 and a.curves.episodes == [2, 4, 6]
    assert all(torch.equal(p, q) for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True))


def test_train_from_log_cli_says_which_estimator_each_recording_got(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "off.safetensors"
    args = ["train-from-log", str(recordings["sweep"]), str(recordings["random"]), "--updates", "2"]
    result = CliRunner().invoke(
        app(), [*args, "--replay-rollouts", "2", "--fresh-rollouts", "1", "--init", "none", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "sweep.mcap: replay" in result.output and "random.mcap: replay" in result.output
    back = ck.load(out)
    assert back.grid == (2, 3) and back.train_config["stage"] == "offline"
    assert set(back.train_config["estimators"].values()) == {"replay"}
    assert out.with_suffix(".png").is_file() and out.with_suffix(".curves.json").is_file()
    forced = CliRunner().invoke(
        app(), [*args, "--estimator", "importance", "--out", str(tmp_path / "imp.safetensors")]
    )
    assert forced.exit_code == 0, forced.output
    assert "sweep.mcap: importance" in forced.output and "deterministic" in forced.output


def test_train_from_log_refuses_a_checkpoint_of_another_grid(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    other = ck.save(tmp_path / "p33.safetensors", new_network(preset("paper-boxes"), (8,), 0), (3, 3))
    result = CliRunner().invoke(app(), ["train-from-log", str(recordings["random"]), "--init", str(other)])
    assert result.exit_code != 0


def test_a_flight_inside_a_recording_is_recorded_and_verifies(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "inside.mcap"
    res = CliRunner().invoke(
        dmarl_app,
        [
            "fly",
            "--link",
            f"replay:{recordings['sweep']}",
            "--policy",
            "random",
            "--seed",
            "3",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    rec = open_recording(out)
    assert rec.metadata["links"] == "replay,replay"
    assert rec.metadata["replay_source"] == str(recordings["sweep"])
    res = CliRunner().invoke(dmarl_app, ["replay", str(out), "--verify", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)["verify"]
    assert report["ok"] and report["checked"]["source_pictures"] == report["checked"]["pictures"] > 0
    # the line says the pictures were checked against the source (it said only "0 views
    # rendered again or read back from the view store", as if they had not been checked)
    res = CliRunner().invoke(dmarl_app, ["replay", str(out), "--verify"])
    assert res.exit_code == 0, res.output
    n = report["checked"]["pictures"]
    assert f"{n} pictures ({n} checked against the source recording's takes)" in res.output, res.output


def test_a_damaged_recording_is_no_world(recordings: dict[str, Path], tmp_path: Path) -> None:
    """--link replay: gives a recording the doctor's verdict, like every other command: a cut
    copy is refused in one line, and nothing is flown or written."""
    cut = tmp_path / "cut.mcap"
    data = recordings["sweep"].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "inside.mcap"
    for args in (
        ["fly", "--link", f"replay:{cut}", "--out", str(out)],
        ["evaluate", "--policy", "sweep", "--link", f"replay:{cut}", "--episodes", "1"],
    ):
        res = CliRunner().invoke(dmarl_app, args)
        assert res.exit_code == 1, res.output
        assert "is incomplete" in str(res.exception) and "dmarl doctor" in str(res.exception)
    assert not out.exists()


def test_a_folder_is_no_world(recordings: dict[str, Path], tmp_path: Path) -> None:
    """--link replay:DIR said the recording DIR was "not found": it says that DIR is a folder
    and that replay: takes one .mcap recording (fly and evaluate share the parser), and
    nothing is flown or written."""
    folder = tmp_path / "recs"
    folder.mkdir()
    shutil.copy(recordings["sweep"], folder / "sweep.mcap")
    out = tmp_path / "inside.mcap"
    for args in (
        ["fly", "--link", f"replay:{folder}", "--out", str(out)],
        ["evaluate", "--policy", "sweep", "--link", f"replay:{folder}", "--episodes", "1"],
    ):
        res = CliRunner().invoke(dmarl_app, args)
        assert res.exit_code == 1, res.output
        assert isinstance(res.exception, ConfigError), res.output
        message = str(res.exception)
        assert f"{folder} is a folder" in message and "replay: takes one .mcap recording" in message
        assert "not found" not in message
    assert not out.exists()


def test_every_recording_train_from_log_writes_verifies(recordings: dict[str, Path], tmp_path: Path) -> None:
    """--record keeps the rollouts flown inside the recordings and in the simulator; every one
    passes `dmarl replay --verify` (pictures checked against the source recording or re-rendered)."""
    rec_dir = tmp_path / "rec"
    args = ["train-from-log", str(recordings["sweep"]), "--updates", "1", "--replay-rollouts", "1"]
    res = CliRunner().invoke(
        app(),
        [*args, "--fresh-rollouts", "1", "--record", str(rec_dir), "--out", str(tmp_path / "o.safetensors")],
    )
    assert res.exit_code == 0, res.output
    paths = sorted(rec_dir.glob("*.mcap"))
    assert len(paths) == 2
    kinds = set()
    for path in paths:
        kinds.add(open_recording(path).metadata["links"])
        out = CliRunner().invoke(dmarl_app, ["replay", str(path), "--verify", "--json"])
        assert out.exit_code == 0, out.output
        report = json.loads(out.output)["verify"]
        assert report["ok"] and report["checked"]["renders"] + report["checked"]["source_pictures"] > 0
    assert kinds == {"replay,replay", "sim,sim"}


def test_a_real_flights_recording_is_a_world_like_any_other(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    """The same flight as if a Bebop 2 had flown drone_0: the links differ, nothing else; it is
    planned, replayed and trained on the same way (nothing depends on the link)."""
    from dmarl.log.writer import RecordingWriter

    src = open_recording(recordings["sweep"])
    cfg = json.loads(src.metadata["config_json"])
    cfg["drones"][0]["link"] = "bebop"
    config_json = json.dumps(cfg, sort_keys=True)
    meta = {**src.metadata, "config_json": config_json, "links": "bebop,sim"}
    real = tmp_path / "real.mcap"
    with RecordingWriter(real, meta, src.attachments, fsync=False) as w:
        for e in src.events():
            if isinstance(e, ev.MissionStart):
                e = dataclasses.replace(e, links=("bebop", "sim"), config_json=config_json)
            w.write(e)
            w.flush_step()
    views = read_views(real)
    assert views.complete and views.cfg.drones[0].link == "bebop"
    res = CliRunner().invoke(
        app(),
        [
            "train-from-log",
            str(real),
            "--updates",
            "2",
            "--replay-rollouts",
            "2",
            "--init",
            "none",
            "--out",
            str(tmp_path / "r.safetensors"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "real.mcap: replay" in res.output
    report = evaluate_policy(preset("tiny"), "sweep", None, 2, seed=6, world=World("replay", str(real)))
    assert report.coverage.mean == 1.0 and report.no_fly_total == 0


def test_an_evaluation_inside_a_recording_keeps_its_own_heatmap(
    recordings: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    heatmaps = []
    for link in ("sim", f"replay:{recordings['sweep']}"):
        args = ["--preset", "tiny", "--episodes", "1", "--link", link, "--json"]
        res = CliRunner().invoke(dmarl_app, ["evaluate", "--policy", "sweep", *args])
        assert res.exit_code == 0, res.output
        heatmaps.append(Path(json.loads(res.output)["heatmap"]))
    assert heatmaps[0] != heatmaps[1] and all(h.is_file() for h in heatmaps)
    assert heatmaps[1].name == f"evaluate_sweep.coverage_tiny_in_{recordings['sweep'].stem}.png"


def test_fresh_rollouts_fly_the_scene_of_the_task_they_join(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    # the fresh simulated rollouts flew the scene of --seed (0 by default), not that of the
    # recording (or --config) whose task they follow, as `dmarl train --config` flies it
    def scene_of_fresh_rollout(name: str, *task: str) -> int:
        rec = tmp_path / name
        args = [
            "train-from-log", str(recordings["sweep"]), *task, "--init", "none", "--updates", "1",
            "--replay-rollouts", "1", "--fresh-rollouts", "1", "--record", str(rec),
            "--out", str(tmp_path / f"{name}.safetensors"),
        ]  # fmt: skip
        result = CliRunner().invoke(app(), args)
        assert result.exit_code == 0, result.output
        start = next(iter(open_recording(rec / "offline_0000_0000.mcap").events()))
        assert isinstance(start, ev.MissionStart)
        return int(json.loads(start.config_json)["scene"]["seed"])

    assert read_views(recordings["sweep"]).cfg.seed == 6
    assert scene_of_fresh_rollout("from_recording") == 6
    mission = tmp_path / "mission.toml"
    mission.write_text('preset = "tiny"\nseed = 3\n')
    assert scene_of_fresh_rollout("from_config", "--config", str(mission)) == 3
