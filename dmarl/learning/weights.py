"""A policy checkpoint without torch: its metadata, its weights as numpy, its forward pass.

Role: ``read_weights(data, source)`` parses a dmarl checkpoint (one safetensors file, see
:mod:`dmarl.learning.checkpoint`) with safetensors' numpy API into :class:`Weights`, whose
``probabilities(obs)`` is the network's forward pass (tanh hidden layers, softmax) in
float64 numpy. Flying a checkpoint this way needs no torch import (about 1 s of a
``dmarl fly``), and float64 arithmetic makes the probabilities the same to about 1e-16 on
any CPU, well inside the 1e-9 that ``replay --verify`` allows. The float32 torch forward
pass of the same weights (training, ``--policy untrained``) differs from it in the last
float32 bits; verify therefore recomputes a recording's probabilities with whichever of
the two reproduces them.

``parse_metadata`` is the one reader of a checkpoint's metadata (the torch loader uses it
too), ``read_checkpoint_file`` the one reader of a checkpoint file (its header first, so a
foreign model's gigabytes are refused unread). Imports: os, numpy, safetensors.numpy,
dmarl.core, dmarl.errors.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from safetensors import SafetensorError
from safetensors.numpy import load as st_load

from dmarl.core.grid import N_ACTIONS, observation_size
from dmarl.errors import CheckpointError

FORMAT_VERSION = "1"
"""``dmarl_checkpoint`` in a checkpoint's metadata."""

SOUND_CHECKPOINT = "give a checkpoint that dmarl pretrain, train or train-from-log wrote"
"""What to do, at the end of every refusal of a file that is not a sound dmarl checkpoint."""

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CheckpointMeta:
    obs_dim: int
    hidden: tuple[int, ...]
    grid: tuple[int, int]
    train_config: dict[str, Any]


FLOAT_DTYPES = ("F16", "F32", "F64")
"""The safetensors dtypes a checkpoint's weights may have (dmarl writes F32): both loaders
read them as real numbers; bfloat16 and float8 the numpy loader cannot read at all."""


def _header(data: bytes) -> dict[str, Any]:
    # safetensors layout: 8-byte little-endian header length, then a JSON header.
    try:
        n = int.from_bytes(data[:8], "little")
        header = json.loads(data[8 : 8 + n])
    except (ValueError, UnicodeDecodeError):
        return {}
    return header if isinstance(header, dict) else {}


def header_metadata(data: bytes) -> dict[str, str]:
    """The ``__metadata__`` table of a safetensors file's JSON header (empty when unreadable)."""
    meta = _header(data).get("__metadata__", {})
    return {str(k): str(v) for k, v in meta.items()} if isinstance(meta, dict) else {}


def header_dtypes(data: bytes) -> set[str]:
    """The dtypes of the tensors a safetensors file's JSON header lists (empty when unreadable)."""
    header = _header(data)
    return {str(v.get("dtype")) for k, v in header.items() if k != "__metadata__" and isinstance(v, dict)}


def parse_metadata(data: bytes, source: str) -> CheckpointMeta:
    """The network shape, grid and training config a checkpoint's metadata describes."""
    meta = header_metadata(data)
    found = meta.get("dmarl_checkpoint")
    if found != FORMAT_VERSION:
        what = (
            "written by another version of dmarl's checkpoint format "
            f"({found}; this dmarl reads {FORMAT_VERSION})"
            if found is not None
            else "without dmarl's checkpoint metadata"
        )
        raise CheckpointError(
            f"{source} is a safetensors file but not a dmarl policy checkpoint ({what}): {SOUND_CHECKPOINT}"
        )
    try:
        obs_dim = int(meta["obs_dim"])
        hidden = tuple(int(h) for h in json.loads(meta["hidden"]))
        r, c = (int(x) for x in meta["grid"].split("x"))
        train_config = json.loads(meta.get("train_config", "{}"))
    except (KeyError, ValueError, TypeError) as e:
        raise CheckpointError(
            f"{source} has unreadable checkpoint metadata ({e}): the file was damaged or changed after "
            f"dmarl wrote it; {SOUND_CHECKPOINT}"
        ) from None
    return CheckpointMeta(obs_dim, hidden, (r, c), train_config)


@dataclass(frozen=True)
class Weights:
    """A checkpoint's layers as float64 arrays: ``(W, b)`` per linear layer, in order."""

    meta: CheckpointMeta
    layers: tuple[tuple[F64, F64], ...]
    data: bytes
    """The checkpoint file's bytes."""

    def probabilities(self, obs: npt.ArrayLike) -> F64:
        """Action probabilities (4,) of one observation: tanh layers, then a softmax."""
        x = np.asarray(obs, dtype=np.float64)
        *hidden, (w_out, b_out) = self.layers
        for w, b in hidden:
            x = np.tanh(w @ x + b)
        logits = w_out @ x + b_out
        e = np.exp(logits - logits.max())
        p: F64 = e / e.sum()
        return p


def load_checked(
    load: Callable[[bytes], dict[str, Any]], data: bytes, source: str
) -> tuple[dict[str, Any], CheckpointMeta]:
    """(tensors, metadata) of a checkpoint through a safetensors loader (numpy or torch);
    CheckpointError when the bytes are not a dmarl checkpoint."""
    other = sorted(header_dtypes(data) - set(FLOAT_DTYPES))
    if other:
        raise CheckpointError(
            f"{source} holds weights of dtype {', '.join(other)}; a checkpoint's are "
            f"{', '.join(FLOAT_DTYPES)}: {SOUND_CHECKPOINT}"
        )
    try:
        tensors = load(data)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(
            f"{source} is not a dmarl policy checkpoint (not a safetensors file: {e}): {SOUND_CHECKPOINT}"
        ) from None
    return tensors, parse_metadata(data, source)


def expected_shapes(meta: CheckpointMeta) -> dict[str, tuple[int, ...]]:
    """Tensor name -> shape of the network ``meta`` describes (``PolicyNetwork``'s names)."""
    widths = [meta.obs_dim, *meta.hidden, N_ACTIONS]
    shapes: dict[str, tuple[int, ...]] = {}
    for k in range(len(meta.hidden) + 1):
        shapes[f"body.{2 * k}.weight"] = (widths[k + 1], widths[k])
        shapes[f"body.{2 * k}.bias"] = (widths[k + 1],)
    return shapes


def check_shapes(shapes: Mapping[str, tuple[int, ...]], meta: CheckpointMeta, source: str) -> None:
    """CheckpointError unless the tensors (name -> shape) are exactly the network ``meta``
    describes, and that network takes the observations of the grid ``meta`` names; checked
    before a network is built from ``meta`` (a forged width would otherwise be allocated, or
    refused by torch in a traceback)."""
    if dict(shapes) != expected_shapes(meta):
        raise weights_mismatch(source)
    rows, cols = meta.grid
    if meta.obs_dim != observation_size(rows, cols):  # a numpy traceback once a mission flew it
        raise CheckpointError(
            f"{source}: its network takes observations of size {meta.obs_dim}, but the {rows}x{cols} "
            f"grid its metadata names gives {observation_size(rows, cols)} (the file was damaged or "
            f"changed after dmarl wrote it): {SOUND_CHECKPOINT}"
        )


def weights_mismatch(source: str) -> CheckpointError:
    """The refusal of a checkpoint whose weights are not the network its metadata describes."""
    return CheckpointError(
        f"{source}: weights do not match the network its metadata describes (the file was damaged "
        f"or changed after dmarl wrote it): {SOUND_CHECKPOINT}, or train the policy again"
    )


def check_finite(finite: bool, source: str) -> None:
    """CheckpointError unless every weight is finite (``finite``): a NaN or infinite one
    gives no probabilities, which a mission would find only after take-off."""
    if not finite:
        raise CheckpointError(
            f"{source}: its weights hold NaN or infinite values, not a usable network: retrain it "
            "or use another checkpoint"
        )


def read_weights(data: bytes, source: str = "checkpoint", *, finite: bool = True) -> Weights:
    """The weights of a dmarl checkpoint (CheckpointError when it is not one, or with
    ``finite`` when a weight is NaN or infinite; ``replay --verify`` reads a recording's
    checkpoint as it is, to report what it computed)."""
    tensors, meta = load_checked(st_load, data, source)
    check_shapes({k: tuple(v.shape) for k, v in tensors.items()}, meta, source)
    if finite:
        check_finite(all(bool(np.isfinite(v).all()) for v in tensors.values()), source)
    layers = tuple(
        (
            tensors[f"body.{2 * k}.weight"].astype(np.float64),
            tensors[f"body.{2 * k}.bias"].astype(np.float64),
        )
        for k in range(len(meta.hidden) + 1)
    )
    return Weights(meta, layers, data)


_MAX_HEADER = 100_000_000
"""safetensors' own bound on the JSON header's length."""


def read_checkpoint_file(path: Path) -> bytes:
    """A checkpoint file's bytes, read no further than its network can take: the header
    first, then (when its metadata is dmarl's) at most the bytes of the weights it
    describes. A foreign safetensors file (a model's gigabytes) is refused from its header
    alone; one whose header does not parse goes to the loader as read so far, which says
    so. CheckpointError when missing or unreadable."""
    try:
        with path.open("rb") as f:
            data = f.read(8)
            n = int.from_bytes(data, "little") if len(data) == 8 else 0
            if 0 < n <= _MAX_HEADER:
                data += f.read(n)
                if _header(data):  # a safetensors header: its metadata must be dmarl's
                    shapes = expected_shapes(parse_metadata(data, str(path))).values()
                    limit = len(data) + 8 * sum(math.prod(s) for s in shapes)  # float64 at most
                    if min(min(s) for s in shapes) < 1 or os.fstat(f.fileno()).st_size > limit:
                        raise weights_mismatch(str(path))
                    data += f.read()
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} not found: check the path") from None
    except IsADirectoryError:
        raise CheckpointError(
            f"checkpoint {path} is a folder: give a checkpoint file (.safetensors)"
        ) from None
    except OSError as e:
        raise CheckpointError(
            f"cannot read checkpoint {path}: {e.strerror}; check its permissions, or give another checkpoint"
        ) from None
    return data


def visit_scale(train_config: Mapping[str, Any]) -> int | None:
    """The ``max_visit`` a checkpoint's observations were scaled with in training (a visit
    count enters the network as ``count / (max_visit + 1)``), from its ``train_config``: the
    mission's ``reward`` (``dmarl train``, ``train-from-log``), the grid world's ``world``
    (``dmarl pretrain``) or its ``pretrain`` stage's (the shipped checkpoints, whose
    simulator stage used the same value); None when the config does not say."""
    for keys in (("reward",), ("world",), ("pretrain", "world")):
        node: Any = train_config
        for k in keys:
            node = node.get(k) if isinstance(node, Mapping) else None
        value = node.get("max_visit") if isinstance(node, Mapping) else None
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    return None


def check_visit_scale(train_config: Mapping[str, Any], max_visit: int, source: str) -> None:
    """CheckpointError when the checkpoint was trained with another ``reward.max_visit``
    than ``max_visit``: the same visit count would reach the network as another number."""
    trained = visit_scale(train_config)
    if trained is not None and trained != max_visit:
        raise CheckpointError(
            f"{source} was trained with reward.max_visit {trained} but the mission's is {max_visit}: "
            f"its visit counts would mean something else to it; set reward.max_visit = {trained} in "
            "the mission's config, or train a policy with this one"
        )


def check_grid(trained: tuple[int, int], rows: int, cols: int, source: str) -> None:
    """CheckpointError unless a network trained for ``trained`` fits a rows x cols grid."""
    if trained != (rows, cols):
        raise CheckpointError(
            f"{source} was trained for a {trained[0]}x{trained[1]} grid but the mission's grid is "
            f"{rows}x{cols}: train one for this grid (dmarl pretrain --grid {rows}x{cols})"
        )
