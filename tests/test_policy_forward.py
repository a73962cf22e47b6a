"""A network policy flown without torch: the float64 numpy forward pass of a checkpoint gives
the network's probabilities, ``dmarl fly`` of a checkpoint never imports torch, and
``replay --verify`` reproduces recordings flown by either forward pass (training's torch
pass included) while still catching an altered probability."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dmarl.config import preset
from dmarl.core import grid
from dmarl.errors import CheckpointError
from dmarl.learning import checkpoint as ck
from dmarl.learning.policies import NetworkPolicy, default_checkpoint_path, load_policy
from dmarl.learning.reinforce import ReinforceConfig
from dmarl.learning.simtrain import SimTrainConfig, train_in_sim
from dmarl.learning.weights import read_weights
from dmarl.log import events as ev
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.mission import Mission, recording_metadata
from dmarl.replay.replayer import replay


def observations(rows: int, cols: int, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        cell = (int(rng.integers(rows)), int(rng.integers(cols)))
        out.append(grid.encode_observation(cell, rng.integers(0, 13, (rows, cols)), 10))
    return out


@pytest.mark.parametrize("size", [(3, 3), (2, 3), (5, 5)])
def test_the_numpy_forward_pass_is_the_network(size: tuple[int, int]) -> None:
    path = default_checkpoint_path(*size)
    assert path is not None
    weights = read_weights(path.read_bytes(), str(path))
    net = ck.load(path).network
    for obs in observations(*size, 300, np.random.default_rng(0)):
        with torch.no_grad():
            want = net(torch.from_numpy(obs)).double().numpy()
        got = weights.probabilities(obs)
        assert got.dtype == np.float64 and abs(got.sum() - 1.0) < 1e-12
        assert np.abs(got - want).max() < 2e-6  # float32 torch against float64 numpy


def test_checkpoints_that_are_not_dmarl_networks_are_refused(tmp_path: Path) -> None:
    data = (default_checkpoint_path(2, 3) or Path()).read_bytes()
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        read_weights(b"\x00" * 64)
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"]["hidden"] = "[16]"
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    with pytest.raises(CheckpointError, match="do not match"):
        read_weights(len(text).to_bytes(8, "little") + text + data[8 + n :])
    header["__metadata__"]["dmarl_checkpoint"] = "7"
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    with pytest.raises(CheckpointError, match="not a dmarl policy checkpoint"):
        read_weights(len(text).to_bytes(8, "little") + text + data[8 + n :])
    with pytest.raises(CheckpointError, match="trained for a 2x3 grid"):
        path = tmp_path / "p.safetensors"
        path.write_bytes(data)
        load_policy(str(path), preset("paper-boxes"))


def test_flying_a_checkpoint_does_not_import_torch(tmp_path: Path) -> None:
    code = (
        "import sys; from dmarl.cli import app\n"
        "try:\n"
        "    app(['fly', '--preset', 'tiny', '--out', sys.argv[1], '--json'])\n"
        "except SystemExit as e:\n"
        "    assert not e.code, e.code\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "f.mcap")], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip().splitlines()[-1] == "False"
    res = replay(open_recording(tmp_path / "f.mcap"), verify=True)
    assert res.verify is not None and res.verify.ok, res.verify.first
    assert res.verify.checked["probabilities"] == res.verify.checked["steps"] > 0


def _record(path: Path, policy: NetworkPolicy, seed: int) -> Path:
    cfg = preset("tiny").replace(seed=seed)
    data = policy.checkpoint
    assert data is not None
    with RecordingWriter(path, recording_metadata(cfg, policy), [("policy.safetensors", "x", data)]) as w:
        Mission(cfg, policy, sink=w).run(1)
    return path


def test_verify_reproduces_either_forward_pass_and_catches_a_changed_probability(tmp_path: Path) -> None:
    path = default_checkpoint_path(2, 3)
    assert path is not None
    by_numpy = _record(tmp_path / "numpy.mcap", NetworkPolicy(read_weights(path.read_bytes()), "n"), 4)
    by_torch = _record(tmp_path / "torch.mcap", NetworkPolicy(ck.load(path), "t"), 4)
    probs = {}
    for rec_path in (by_numpy, by_torch):
        res = replay(open_recording(rec_path), verify=True, rerender=False)
        assert res.verify is not None and res.verify.ok, res.verify.first
        probs[rec_path.stem] = [
            e.action_probs for e in open_recording(rec_path).events() if isinstance(e, ev.Step)
        ]
    assert probs["numpy"] != probs["torch"]  # the two passes differ in the last float32 bits
    src = open_recording(by_numpy)
    bad = tmp_path / "altered.mcap"
    with RecordingWriter(bad, src.metadata, src.attachments, fsync=False) as w:
        done = False
        for e in src.events():
            if isinstance(e, ev.Step) and not done:
                p = list(e.action_probs)
                p[0] += 1e-7
                e = dataclasses.replace(e, action_probs=tuple(p))
                done = True
            w.write(e)
            w.flush_step()
    res = replay(open_recording(bad), verify=True, rerender=False)
    assert res.verify is not None and res.verify.first is not None
    assert res.verify.first.field == "action_probs"


def test_training_recordings_flown_by_torch_verify(tmp_path: Path) -> None:
    cfg = preset("tiny")
    paths: list[Path] = []

    def record(update: int, index: int) -> str:
        paths.append(tmp_path / f"u{update}_{index}.mcap")
        return str(paths[-1])

    tc = SimTrainConfig(updates=2, reinforce=ReinforceConfig(lr=0.05, batch_episodes=2), seed=3)
    train_in_sim(cfg, tc, record=record)
    assert paths
    for p in paths:
        res = replay(open_recording(p), verify=True)
        assert res.verify is not None and res.verify.ok, res.verify.first
        assert res.verify.checked["probabilities"] > 0
