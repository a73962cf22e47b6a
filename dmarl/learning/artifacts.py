"""The files a training run leaves: checkpoint, curves (JSON) and learning-curve PNG.

``save_run`` writes ``NAME.safetensors`` with ``NAME.curves.json`` and ``NAME.png``
beside it (the PNG next to the checkpoint, as the CLI promises). ``load_curves`` reads the
JSON back for comparison plots. Imports: json, os, dmarl.learning, dmarl.stopping.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmarl.errors import CheckpointError
from dmarl.learning import checkpoint as ck
from dmarl.learning.network import PolicyNetwork
from dmarl.learning.plots import plot_curves
from dmarl.stopping import signals_held


@dataclass(frozen=True)
class RunFiles:
    checkpoint: Path
    curves: Path
    plot: Path


def curves_path(checkpoint: Path) -> Path:
    return checkpoint.with_suffix(".curves.json")


def plot_path(checkpoint: Path) -> Path:
    return checkpoint.with_suffix(".png")


def save_run(
    out: Path,
    net: PolicyNetwork,
    grid: tuple[int, int],
    train_config: Mapping[str, Any],
    curves: Mapping[str, Sequence[float] | Sequence[int]],
    title: str,
) -> RunFiles:
    """Write the checkpoint, its curves and their picture; the paths. The three replace a
    previous run's as a set: each is written to a temporary file first, and the three are
    renamed into place with Ctrl-C and SIGTERM held, so a run stopped while saving leaves
    the previous set whole (a stop used to leave a truncated PNG, or a new checkpoint beside
    an old picture)."""
    if out.suffix != ".safetensors":
        out = out.with_name(out.name + ".safetensors")
    out.parent.mkdir(parents=True, exist_ok=True)
    cp, png = curves_path(out), plot_path(out)
    moves = [(out.with_name(out.name + ".tmp"), out), (cp.with_name(cp.name + ".tmp"), cp)]
    moves.append((png.with_name(png.stem + ".tmp.png"), png))  # savefig reads the format from the suffix
    try:
        moves[0][0].write_bytes(ck.to_bytes(net, grid, dict(train_config)))
        text = json.dumps({"title": title, **curves}, indent=1, default=float) + "\n"
        moves[1][0].write_text(text, encoding="utf-8")
        plot_curves({k: [float(x) for x in v] for k, v in curves.items()}, moves[2][0], title)
        with signals_held():
            for tmp, final in moves:
                os.replace(tmp, final)
    finally:
        for tmp, _ in moves:
            tmp.unlink(missing_ok=True)
    return RunFiles(out, cp, png)


def load_curves(path: Path) -> dict[str, list[float]]:
    """Curves saved by ``save_run`` (give the checkpoint or the .curves.json path)."""
    p = path if path.name.endswith(".curves.json") else curves_path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(
            f"no learning curves at {p} (expected the .curves.json a training run writes)"
        ) from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"cannot read learning curves {p}: {e}") from None
    return {k: list(v) for k, v in data.items() if isinstance(v, list)}
