"""Policy checkpoints: safetensors weights plus the config they were trained with.

A checkpoint is one .safetensors file; its metadata holds ``dmarl_checkpoint`` (format
version), ``obs_dim``, ``hidden`` (JSON list), ``grid`` ("RxC") and ``train_config``
(JSON). Nothing is ever unpickled; :mod:`dmarl.learning.weights` reads the same files without
torch. Imports: torch, safetensors, dmarl.learning.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from dmarl.learning.network import PolicyNetwork
from dmarl.learning.weights import (
    FORMAT_VERSION,
    check_finite,
    check_grid,
    check_shapes,
    load_checked,
    read_checkpoint_file,
    weights_mismatch,
)


@dataclass(frozen=True)
class Checkpoint:
    network: PolicyNetwork
    grid: tuple[int, int]
    train_config: dict[str, Any]
    data: bytes
    """The file's bytes (attached to recordings)."""

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.data).hexdigest()


def to_bytes(net: PolicyNetwork, grid: tuple[int, int], train_config: dict[str, Any] | None = None) -> bytes:
    meta = {
        "dmarl_checkpoint": FORMAT_VERSION,
        "obs_dim": str(net.obs_dim),
        "hidden": json.dumps(list(net.hidden)),
        "grid": f"{grid[0]}x{grid[1]}",
        "train_config": json.dumps(train_config or {}, sort_keys=True),
    }
    tensors = {k: v.detach().contiguous().clone() for k, v in net.state_dict().items()}
    data: bytes = st_save(tensors, metadata=meta)
    return _canonical(data)


def _canonical(data: bytes) -> bytes:
    """The same file with its JSON header's keys sorted: safetensors writes the metadata
    in hash-map order, which differs between calls, and a checkpoint's hash must be a
    function of its content (recordings carry it)."""
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    ordered = {"__metadata__": dict(sorted(meta.items())), **dict(sorted(header.items()))}
    text = json.dumps(ordered, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data[8 + n :]


def save(
    path: Path, net: PolicyNetwork, grid: tuple[int, int], train_config: dict[str, Any] | None = None
) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(to_bytes(net, grid, train_config))
    tmp.replace(path)
    return path


def from_bytes(data: bytes, source: str = "checkpoint", *, finite: bool = True) -> Checkpoint:
    """The checkpoint in ``data``; ``finite`` as in :func:`dmarl.learning.weights.read_weights`."""
    tensors, meta = load_checked(st_load, data, source)
    check_shapes({k: tuple(v.shape) for k, v in tensors.items()}, meta, source)
    if finite:
        check_finite(all(bool(torch.isfinite(v).all()) for v in tensors.values()), source)
    net = PolicyNetwork(meta.obs_dim, meta.hidden)
    try:
        net.load_state_dict(tensors, strict=True)
    except RuntimeError:
        raise weights_mismatch(source) from None
    net.eval()
    return Checkpoint(net, meta.grid, meta.train_config, data)


def load(path: Path) -> Checkpoint:
    return from_bytes(read_checkpoint_file(path), str(path))


def check_fits(ckpt: Checkpoint, rows: int, cols: int, source: str) -> None:
    check_grid(ckpt.grid, rows, cols, source)
