"""Checkpoints: round trip, refusal of corrupt or foreign files and of other grids, and the
policies a mission loads from them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from dmarl.config import preset
from dmarl.core import grid
from dmarl.errors import CheckpointError
from dmarl.learning import checkpoint as ck
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.policies import NetworkPolicy, load_policy


def make_net(rows: int = 2, cols: int = 3, seed: int = 0) -> PolicyNetwork:
    return PolicyNetwork(
        grid.observation_size(rows, cols), (8,), generator=torch.Generator().manual_seed(seed)
    )


def test_round_trip_keeps_weights_grid_and_config(tmp_path: Path) -> None:
    net = make_net()
    path = ck.save(tmp_path / "p.safetensors", net, (2, 3), {"lr": 0.01})
    back = ck.load(path)
    assert back.grid == (2, 3) and back.train_config == {"lr": 0.01} and back.network.hidden == (8,)
    x = torch.rand(5, 12, generator=torch.Generator().manual_seed(1))
    assert torch.equal(net(x), back.network(x))
    assert back.sha256 == ck.load(path).sha256 and len(back.sha256) == 64


def test_seeded_networks_are_reproducible_and_differ_by_seed() -> None:
    a, b, c = make_net(seed=1), make_net(seed=1), make_net(seed=2)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(a.parameters(), c.parameters(), strict=True))


@pytest.mark.parametrize(
    ("mangle", "needle"),
    [
        (lambda data: data[: len(data) // 2], "not a dmarl policy checkpoint"),
        (lambda data: b"\x00" * 3, "not a dmarl policy checkpoint"),
        (lambda data: b"hello, I am a text file\n" * 10, "not a dmarl policy checkpoint"),
    ],
)
def test_corrupt_checkpoint_gives_a_clear_error(tmp_path: Path, mangle: object, needle: str) -> None:
    good = ck.save(tmp_path / "good.safetensors", make_net(), (2, 3))
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(mangle(good.read_bytes()))  # type: ignore[operator]
    with pytest.raises(CheckpointError, match=needle) as info:
        ck.load(bad)
    assert str(bad) in str(info.value)


def test_a_foreign_safetensors_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(path))
    with pytest.raises(CheckpointError, match="not a dmarl policy checkpoint"):
        ck.load(path)


def test_missing_checkpoint_is_reported(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        ck.load(tmp_path / "nope.safetensors")


def test_weights_that_do_not_match_the_metadata_are_refused(tmp_path: Path) -> None:
    data = ck.to_bytes(make_net(), (2, 3))
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"]["hidden"] = "[16]"
    new_header = json.dumps(header).encode()
    new_header += b" " * (-len(new_header) % 8)
    forged = len(new_header).to_bytes(8, "little") + new_header + data[8 + n :]
    with pytest.raises(CheckpointError, match="do not match"):
        ck.from_bytes(forged, "forged")


def _with_metadata(data: bytes, **changes: str) -> bytes:
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"].update(changes)
    new_header = json.dumps(header).encode()
    new_header += b" " * (-len(new_header) % 8)
    return len(new_header).to_bytes(8, "little") + new_header + data[8 + n :]


SOUND = "give a checkpoint that dmarl pretrain, train or train-from-log wrote"


@pytest.mark.parametrize(
    ("changes", "said"),
    [
        ({"hidden": "[16]"}, "weights do not match the network its metadata describes"),
        ({"obs_dim": "abc"}, "unreadable checkpoint metadata"),
        ({"grid": "3"}, "unreadable checkpoint metadata"),
    ],
)
def test_every_refusal_of_a_damaged_checkpoint_says_what_to_do(
    tmp_path: Path, changes: dict[str, str], said: str
) -> None:
    """`...: weights do not match the network its metadata describes` and `... has unreadable
    checkpoint metadata (...)` said what was wrong and nothing of what to do, where the other
    refusals name the commands that write a sound checkpoint."""
    path = tmp_path / "bad.safetensors"
    path.write_bytes(_with_metadata(ck.to_bytes(make_net(), (2, 3)), **changes))
    loaders = [  # the file read by the torch loader and by the numpy one, and bytes given as such
        lambda: ck.load(path),
        lambda: load_policy(str(path), preset("tiny")),
        lambda: ck.from_bytes(path.read_bytes(), str(path)),
    ]
    for load in loaders:
        with pytest.raises(CheckpointError) as info:
            load()
        message = str(info.value)
        assert message.startswith(str(path)) and said in message, message
        assert SOUND in message and "\n" not in message, message


def test_a_network_that_does_not_fit_the_grid_says_what_to_do() -> None:
    """Both refusals said only the sizes: `the initial network takes observations of size 12
    but a 3x3 grid needs 18`."""
    from dmarl.learning.pretrain import PretrainConfig, pretrain
    from dmarl.learning.simtrain import check_network_fits

    with pytest.raises(CheckpointError) as info:
        check_network_fits(make_net(), preset("paper-boxes"), "init.safetensors")
    assert str(info.value).endswith("grid gives 18: train one for this grid (dmarl pretrain --grid 3x3)")
    with pytest.raises(CheckpointError) as info:
        pretrain(PretrainConfig(episodes=10), make_net())
    assert str(info.value).endswith(
        "grid needs 18: give --init a checkpoint trained for a 3x3 grid, or --init none"
    )


@pytest.mark.parametrize(
    "changes",
    [
        {"obs_dim": "-5"},  # torch refused to build the network: a traceback
        {"hidden": "[100000000000]"},  # torch tried to allocate 7.2 TB for it
        {"hidden": "[0]"},
    ],
)
def test_metadata_describing_an_impossible_network_is_refused_before_building_it(
    changes: dict[str, str],
) -> None:
    forged = _with_metadata(ck.to_bytes(make_net(), (2, 3)), **changes)
    with pytest.raises(CheckpointError, match="do not match") as info:
        ck.from_bytes(forged, "forged")
    assert "forged" in str(info.value)


def test_checkpoint_of_another_grid_names_both_grids(tmp_path: Path) -> None:
    path = ck.save(tmp_path / "p33.safetensors", make_net(3, 3), (3, 3))
    with pytest.raises(CheckpointError, match=r"3x3 grid but the mission's grid is 2x3"):
        load_policy(str(path), preset("tiny"))


def test_network_policy_samples_from_its_softmax(tmp_path: Path) -> None:
    path = ck.save(tmp_path / "p.safetensors", make_net(), (2, 3))
    pol = load_policy(str(path), preset("tiny"))
    assert isinstance(pol, NetworkPolicy) and pol.checkpoint == path.read_bytes()
    visits = np.zeros((2, 3), dtype=np.int64)
    visits[1, 0] = 1
    obs = grid.encode_observation((1, 0), visits, 10)
    rng = np.random.default_rng(0)
    choices = [pol.act("drone_0", obs, (False, True, True, False), rng) for _ in range(400)]
    probs = np.array(choices[0].probs)
    assert probs.sum() == pytest.approx(1.0)
    for c in choices[:5]:
        assert c.logp == pytest.approx(np.log(c.probs[c.action]))
    freq = np.bincount([c.action for c in choices], minlength=4) / len(choices)
    assert np.abs(freq - probs).max() < 0.08


def test_untrained_policy_is_seeded() -> None:
    a = load_policy("untrained", preset("tiny"), seed=5)
    b = load_policy("untrained", preset("tiny"), seed=5)
    c = load_policy("untrained", preset("tiny"), seed=6)
    assert a.checkpoint == b.checkpoint != c.checkpoint


def test_a_run_stopped_while_saving_leaves_the_previous_files_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dmarl.learning import artifacts
    from dmarl.learning.network import PolicyNetwork

    net = PolicyNetwork(18, (8,), generator=torch.Generator().manual_seed(0))
    curves = {"return_mean": [1.0, 2.0], "length_mean": [5.0, 4.0]}
    files = artifacts.save_run(tmp_path / "p.safetensors", net, (3, 3), {"tool": "test"}, curves, "first")
    before = {p: p.read_bytes() for p in (files.checkpoint, files.curves, files.plot)}
    assert all(before.values())

    def stopped(*a: object, **k: object) -> None:
        raise KeyboardInterrupt  # Ctrl-C while the picture is drawn

    monkeypatch.setattr(artifacts, "plot_curves", stopped)
    with torch.no_grad():
        next(net.parameters()).add_(1.0)
    with pytest.raises(KeyboardInterrupt):
        artifacts.save_run(tmp_path / "p.safetensors", net, (3, 3), {"tool": "test"}, curves, "second")
    assert {p: p.read_bytes() for p in before} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.curves.json", "p.png", "p.safetensors"]


def test_two_runs_saving_to_one_out_never_share_a_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two `train --out same` runs wrote one `same.safetensors.tmp`: the second's rename found
    the file gone, or moved the first's half-written bytes into place."""
    from dmarl.learning import artifacts

    out = tmp_path / "same.safetensors"
    mine = artifacts.run_paths(out)
    monkeypatch.setattr(artifacts.os, "getpid", lambda: 999_999_999)
    other = artifacts.run_paths(out)
    finals = {out, artifacts.curves_path(out), artifacts.plot_path(out)}
    assert set(mine) & set(other) == finals  # the same final files, no temporary one shared
    assert other[4].suffix == ".png"  # savefig reads the format from the name


def test_a_save_that_fails_on_a_full_disk_names_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """matplotlib's and a write's OSError on a full disk carry no file name: the line read
    "error: No space left on device; check the path, ..." after a whole training run."""
    import errno

    from dmarl.learning import artifacts
    from dmarl.learning.network import PolicyNetwork

    def disk_full(curves: object, path: Path, title: str) -> Path:
        path.write_bytes(b"\x89PNG half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(artifacts, "plot_curves", disk_full)
    net = PolicyNetwork(18, (8,), generator=torch.Generator().manual_seed(0))
    out = tmp_path / "p.safetensors"
    with pytest.raises(OSError, match="No space left") as info:
        artifacts.save_run(out, net, (3, 3), {}, {"return_mean": [1.0], "length_mean": [5.0]}, "t")
    assert info.value.filename == str(tmp_path / "p.png")
    assert list(tmp_path.iterdir()) == []


def test_a_save_that_fails_on_a_temporary_file_names_the_file_it_stands_for(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failed rename named the temporary file (`p.safetensors.13415.tmp`), a name the user
    never gave."""
    import errno

    from dmarl.learning import artifacts
    from dmarl.learning.network import PolicyNetwork

    def refused(src: object, dst: object) -> None:
        raise OSError(errno.EXDEV, "Invalid cross-device link", str(src), str(dst))

    monkeypatch.setattr(artifacts.os, "replace", refused)
    net = PolicyNetwork(18, (8,), generator=torch.Generator().manual_seed(0))
    out = tmp_path / "p.safetensors"
    with pytest.raises(OSError, match="cross-device") as info:
        artifacts.save_run(out, net, (3, 3), {}, {"return_mean": [1.0], "length_mean": [5.0]}, "t")
    assert info.value.filename == str(out)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_weights_that_are_not_finite_are_refused_when_loaded_naming_the_file(
    tmp_path: Path, value: float
) -> None:
    """Such a checkpoint used to be accepted: `dmarl fly` took off, photographed the start
    cells and stopped at the first step ("policy ... gives no probabilities"), and under
    train --init the line named the policy "training", not the file."""
    from dmarl.learning.weights import read_weights

    net = make_net()
    with torch.no_grad():
        net.body[0].weight[0, 0] = value
    path = ck.save(tmp_path / "bad.safetensors", net, (2, 3))
    for load in (lambda: ck.load(path), lambda: read_weights(path.read_bytes(), str(path))):
        with pytest.raises(CheckpointError, match="NaN or infinite") as info:
            load()
        assert str(path) in str(info.value)
    with pytest.raises(CheckpointError, match="NaN or infinite"):
        load_policy(str(path), preset("tiny"))


@pytest.mark.parametrize(
    "dtype", [torch.bfloat16, torch.float8_e4m3fn, torch.int32, torch.bool, torch.complex64]
)
def test_weights_of_a_dtype_other_than_float_are_refused_by_both_loaders(
    tmp_path: Path, dtype: torch.dtype
) -> None:
    """bfloat16 and float8 weights were a KeyError traceback in the numpy loader (evaluate,
    fly); ints, bools and complex numbers were taken as weights by both."""
    from safetensors import safe_open

    from dmarl.learning.weights import read_weights

    good = ck.save(tmp_path / "good.safetensors", make_net(), (2, 3))
    with safe_open(str(good), "pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k).to(dtype) for k in f.keys()}  # noqa: SIM118
    path = tmp_path / "other.safetensors"
    save_file(tensors, str(path), metadata=meta)
    for load in (lambda: ck.load(path), lambda: read_weights(path.read_bytes(), str(path))):
        with pytest.raises(CheckpointError, match="weights of dtype") as info:
            load()
        assert str(path) in str(info.value)
    for dtype_ok in (torch.float16, torch.float64):
        save_file(
            {k: (v.real if v.is_complex() else v).to(torch.float32).to(dtype_ok) for k, v in tensors.items()},
            str(path),
            metadata=meta,
        )
        assert ck.load(path).grid == read_weights(path.read_bytes()).meta.grid == (2, 3)


def test_a_large_foreign_safetensors_file_is_refused_from_its_header_alone(tmp_path: Path) -> None:
    """A model's weights from elsewhere (gigabytes) were read whole, several times over,
    before the missing dmarl metadata was noticed: a 1 GB file took 2.1 GB and 5 s to
    refuse, so a 10 GB one ended in the OOM killer instead of one line."""
    import tracemalloc

    from dmarl.learning.policies import load_policy

    size = 256 * 2**20
    header = json.dumps({"w": {"dtype": "F32", "shape": [size // 4], "data_offsets": [0, size]}}).encode()
    header += b" " * (-len(header) % 8)
    path = tmp_path / "model.safetensors"
    with path.open("wb") as f:
        f.write(len(header).to_bytes(8, "little") + header)
        f.truncate(8 + len(header) + size)  # sparse: no disk used
    own = ck.save(tmp_path / "own.safetensors", make_net(), (2, 3))
    with own.open("ab") as f:
        f.write(b"\0" * 2**20)  # a dmarl checkpoint's header with far more data than its network
    for load in (lambda p: ck.load(p), lambda p: load_policy(str(p), preset("tiny"))):
        tracemalloc.start()
        try:
            with pytest.raises(CheckpointError, match="not a dmarl policy checkpoint"):
                load(path)
            with pytest.raises(CheckpointError, match="do not match"):
                load(own)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 2**20 // 2


def test_the_visit_scale_is_read_from_each_training_config_dmarl_writes() -> None:
    from dmarl.learning.policies import default_checkpoint_path
    from dmarl.learning.weights import parse_metadata, visit_scale

    assert visit_scale({"reward": {"max_visit": 4}, "world": {"max_visit": 9}}) == 4  # train, train-from-log
    assert visit_scale({"world": {"max_visit": 7}}) == 7  # pretrain
    assert visit_scale({"pretrain": {"world": {"max_visit": 6}}, "simulator": {}}) == 6  # shipped
    for unknown in ({}, {"reward": {"max_visit": "10"}}, {"world": {"max_visit": True}}, {"reward": 3}):
        assert visit_scale(unknown) is None
    for name in ("tiny", "paper-boxes", "house", "patchy"):
        cfg = preset(name)
        path = default_checkpoint_path(cfg.grid.rows, cfg.grid.cols, name)
        assert path is not None
        assert visit_scale(parse_metadata(path.read_bytes(), str(path)).train_config) == cfg.reward.max_visit


def test_a_checkpoint_trained_with_another_max_visit_is_refused_naming_both(tmp_path: Path) -> None:
    """A visit count enters the network as count / (max_visit + 1): a policy trained with
    max_visit 4 read every count of a max_visit 10 mission as less than half of what it
    learnt, and nothing said so."""
    import dataclasses

    from dmarl.commands.common import initial_network

    path = ck.save(tmp_path / "p.safetensors", make_net(), (2, 3), {"reward": {"max_visit": 4}})
    cfg = preset("tiny")
    with pytest.raises(
        CheckpointError, match=r"trained with reward.max_visit 4 but the mission's is 10"
    ) as info:
        load_policy(str(path), cfg)
    assert str(path) in str(info.value) and "set reward.max_visit = 4" in str(info.value)
    with pytest.raises(CheckpointError, match=r"reward.max_visit 4 but the mission's is 10"):
        initial_network(str(path), 2, 3, (8,), 0, max_visit=10)
    same = cfg.replace(reward=dataclasses.replace(cfg.reward, max_visit=4))
    assert isinstance(load_policy(str(path), same), NetworkPolicy)
    assert initial_network(str(path), 2, 3, (8,), 0, max_visit=4)[1] == str(path)
    silent = ck.save(tmp_path / "q.safetensors", make_net(), (2, 3), {"lr": 0.01})  # says nothing: taken
    assert isinstance(load_policy(str(silent), cfg), NetworkPolicy)


def test_default_flies_sweep_when_the_shipped_policy_has_another_max_visit() -> None:
    import dataclasses

    from dmarl.learning.policies import SweepPolicy, default_checkpoint

    cfg = preset("tiny")
    assert isinstance(load_policy("default", cfg), NetworkPolicy) and default_checkpoint(cfg)[1] == ""
    other = cfg.replace(reward=dataclasses.replace(cfg.reward, max_visit=3))
    assert isinstance(load_policy("default", other), SweepPolicy)
    path, why = default_checkpoint(other)
    assert path is None and "trained with reward.max_visit 10, this mission's is 3" in why


def test_curves_json_is_standard_json(tmp_path: Path) -> None:
    """A curve with no value for an update (pretraining's new features) was written as NaN,
    which is not JSON: JSON.parse and other strict readers refused every pretraining's
    NAME.curves.json. It is null there, and NaN again when dmarl reads it back."""
    from dmarl.learning import artifacts

    net = PolicyNetwork(18, (8,), generator=torch.Generator().manual_seed(0))
    nan = float("nan")
    curves = {
        "episodes": [10, 20],
        "return_mean": [1.0, 2.0],
        "length_mean": [5.0, 4.0],
        "new_features": [nan, nan],
    }
    files = artifacts.save_run(tmp_path / "p.safetensors", net, (3, 3), {"tool": "test"}, curves, "t")

    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not JSON")

    data = json.loads(files.curves.read_text(encoding="utf-8"), parse_constant=refuse)
    assert data["new_features"] == [None, None] and data["episodes"] == [10, 20]
    back = artifacts.load_curves(files.checkpoint)
    assert back["return_mean"] == [1.0, 2.0] and all(np.isnan(back["new_features"]))
    assert back["episodes"] == [10.0, 20.0] and all(type(x) is float for x in back["episodes"])
    for bad, why in (
        ("[1, 2]", "not a JSON object"),
        ('{"return_mean": [1, "two"]}', "'return_mean' in .* holds something other than numbers"),
        ('{"return_mean": [true]}', "holds something other than numbers"),
        ('{"return_mean": [1', "cannot read learning curves .*: Expecting .*same --seed"),
        ('{"return_mean": [1' + "0" * 400 + "]}", "'return_mean' in .* holds a number too large"),
    ):
        files.curves.write_text(bad, encoding="utf-8")
        with pytest.raises(CheckpointError, match=why):
            artifacts.load_curves(files.checkpoint)
    files.curves.unlink()
    with pytest.raises(CheckpointError, match="no learning curves at"):
        artifacts.load_curves(files.checkpoint)
    files.curves.mkdir()  # unreadable: the advice is not to train again, and the path is said once
    with pytest.raises(CheckpointError) as err:
        artifacts.load_curves(files.checkpoint)
    assert str(err.value) == f"cannot read learning curves {files.curves}: Is a directory", err.value
