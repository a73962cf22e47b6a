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
                p[0] += 1e-5  # five times what another CPU's float32 rounding may move it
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


def test_choose_is_the_numpy_definition_bit_for_bit() -> None:
    """The Python-float draw of a network step gives exactly the action, probabilities and
    log-probability of the numpy definition, from the same generator state: on random
    weights, float32 softmax outputs, zeros, and weights near the float64 limits."""
    from dmarl.learning.policies import choose, choose_reference

    g = np.random.default_rng(1)
    drawn = 0
    for i in range(20000):
        kind = i % 4
        if kind == 0:
            p = g.random(4)
        elif kind == 1:
            p = np.exp(g.normal(0, 5, 4)).astype(np.float32).astype(np.float64)
        elif kind == 2:
            p = g.random(4)
            p[g.integers(4)] = 0.0
            if i % 8 == 2:
                p[:3] = 0.0
        else:
            p = g.random(4) * 10.0 ** float(g.integers(-300, 300))
        seed = int(g.integers(1 << 62))
        got = choose(p, np.random.default_rng(seed))
        assert got == choose_reference(p, np.random.default_rng(seed))
        drawn += got is not None
    assert drawn > 19000  # (some of the zeroed weights are all zeros: no distribution)
    for bad in ([0.0, 0.0, 0.0, 0.0], [np.nan, 1, 1, 1], [-1e-9, 1, 1, 1], [np.inf, 1, 1, 1]):
        p = np.array(bad, dtype=np.float64)
        assert choose(p, np.random.default_rng(0)) is None
        assert choose_reference(p, np.random.default_rng(0)) is None


def test_the_torch_pass_without_module_calls_is_the_module_bit_for_bit() -> None:
    """A torch policy calls the network's own kernels directly: the same float32 bits as
    calling the module, also after the parameters are updated in place; a network of
    another shape is called as a module."""
    path = default_checkpoint_path(3, 3)
    assert path is not None
    policy = NetworkPolicy(ck.load(path), "t")
    assert policy._layers is not None
    net = policy.net
    rng = np.random.default_rng(0)
    for step in range(3):
        for obs in observations(3, 3, 100, rng):
            with torch.no_grad():
                want = net(torch.from_numpy(obs)).double().numpy()
            assert np.array_equal(policy.probabilities(obs), want)
        with torch.no_grad():  # an optimiser's step: in place
            for prm in net.parameters():
                prm.add_(torch.full_like(prm, 0.01 * (step + 1)))
    from dmarl.learning.policies import _torch_layers

    other = ck.load(path).network
    other.body.append(torch.nn.Tanh())
    assert _torch_layers(other) is None


def _step(
    names: list[str], i: int, obs: np.ndarray, legal: tuple[bool, ...], choice: object, cell: grid.Cell
) -> ev.Step:
    kw: dict[str, object] = {
        "t_ns": 0,
        "drone": "drone_0",
        "episode": 0,
        "step": i + 1,
        "observation": tuple(float(x) for x in obs),
        "action": choice.action,  # type: ignore[attr-defined]
        "action_probs": choice.probs,  # type: ignore[attr-defined]
        "logp": choice.logp,  # type: ignore[attr-defined]
        "legal_mask": legal,
        "cell_before": cell,
        "cell_after": cell,
        "reward_case": "x",
    }
    for k in names:
        kw.setdefault(
            k,
            0.0 if k == "reward" else False if k in ("illegal", "picture", "terminated", "truncated") else 0,
        )
    return ev.Step(**{k: v for k, v in kw.items() if k in names})  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["policy_5x5.safetensors", "policy_patchy.safetensors"])
def test_steps_flown_by_either_pass_verify_probabilities_and_log_probabilities(name: str) -> None:
    """A float32 (torch) step's probabilities can lie within the tolerance of the float64 pass
    while the log-probability of a small one does not: the oracle must then try the torch
    pass instead of reporting a divergence (found on 5 of 6000 steps of these networks)."""
    from dmarl.learning import checkpoint as ck
    from dmarl.replay.verify import PolicyOracle

    data = (Path(str(default_checkpoint_path(3, 3))).parent / name).read_bytes()
    weights = read_weights(data, name)
    rows, cols = weights.meta.grid
    names = [f.name for f in dataclasses.fields(ev.Step)]
    for flown_by in (NetworkPolicy(ck.from_bytes(data, name), "t"), NetworkPolicy(weights, "n")):
        oracle = PolicyOracle(
            NetworkPolicy(weights, "n"),
            network=True,
            alternatives=[lambda: NetworkPolicy(ck.from_bytes(data, name), "t")],
        )
        oracle.reset({})
        rng = np.random.default_rng(2)
        for i in range(3000):
            cell = (int(rng.integers(rows)), int(rng.integers(cols)))
            obs = grid.encode_observation(cell, rng.integers(0, 5, (rows, cols)).astype(np.int64), 3)
            legal = grid.legal_mask(cell, rows, cols)
            step = _step(names, i, obs, legal, flown_by.act("drone_0", obs, legal, rng), cell)
            assert oracle.check(step) == [], (flown_by.engine, i)
        altered = dataclasses.replace(step, logp=step.logp + 1e-4)
        assert [d.field for d in oracle.check(altered)] == ["logp"]
