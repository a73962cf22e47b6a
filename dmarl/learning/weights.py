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
too). Imports: numpy, safetensors.numpy, dmarl.core, dmarl.errors.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from safetensors import SafetensorError
from safetensors.numpy import load as st_load

from dmarl.core.grid import N_ACTIONS
from dmarl.errors import CheckpointError

FORMAT_VERSION = "1"
"""``dmarl_checkpoint`` in a checkpoint's metadata."""

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CheckpointMeta:
    obs_dim: int
    hidden: tuple[int, ...]
    grid: tuple[int, int]
    train_config: dict[str, Any]


def header_metadata(data: bytes) -> dict[str, str]:
    """The ``__metadata__`` table of a safetensors file's JSON header (empty when unreadable)."""
    # safetensors layout: 8-byte little-endian header length, then a JSON header.
    try:
        n = int.from_bytes(data[:8], "little")
        header = json.loads(data[8 : 8 + n])
    except (ValueError, UnicodeDecodeError):
        return {}
    meta = header.get("__metadata__", {}) if isinstance(header, dict) else {}
    return {str(k): str(v) for k, v in meta.items()} if isinstance(meta, dict) else {}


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
            f"{source} is a safetensors file but not a dmarl policy checkpoint ({what}): give a "
            "checkpoint that dmarl pretrain, train or train-from-log wrote"
        )
    try:
        obs_dim = int(meta["obs_dim"])
        hidden = tuple(int(h) for h in json.loads(meta["hidden"]))
        r, c = (int(x) for x in meta["grid"].split("x"))
        train_config = json.loads(meta.get("train_config", "{}"))
    except (KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"{source} has unreadable checkpoint metadata ({e})") from None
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
    try:
        tensors = load(data)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(
            f"{source} is not a dmarl policy checkpoint (not a safetensors file: {e}): give a "
            "checkpoint that dmarl pretrain, train or train-from-log wrote"
        ) from None
    return tensors, parse_metadata(data, source)


def read_weights(data: bytes, source: str = "checkpoint") -> Weights:
    """The weights of a dmarl checkpoint (CheckpointError when it is not one)."""
    tensors, meta = load_checked(st_load, data, source)
    widths = [meta.obs_dim, *meta.hidden, -1]
    layers: list[tuple[F64, F64]] = []
    for k in range(len(meta.hidden) + 1):
        w, b = tensors.pop(f"body.{2 * k}.weight", None), tensors.pop(f"body.{2 * k}.bias", None)
        if w is None or b is None or w.ndim != 2 or b.shape != (w.shape[0],) or w.shape[1] != widths[k]:
            break
        if w.shape[0] != (widths[k + 1] if k < len(meta.hidden) else N_ACTIONS):
            break
        layers.append((w.astype(np.float64), b.astype(np.float64)))
    if len(layers) != len(meta.hidden) + 1 or tensors:
        raise CheckpointError(f"{source}: weights do not match the network its metadata describes")
    return Weights(meta, tuple(layers), data)


def check_grid(trained: tuple[int, int], rows: int, cols: int, source: str) -> None:
    """CheckpointError unless a network trained for ``trained`` fits a rows x cols grid."""
    if trained != (rows, cols):
        raise CheckpointError(
            f"{source} was trained for a {trained[0]}x{trained[1]} grid but the mission's grid is "
            f"{rows}x{cols}: train one for this grid (dmarl pretrain --grid {rows}x{cols})"
        )
