"""The files a training run leaves: checkpoint, curves (JSON) and learning-curve PNG.

``save_run`` writes ``NAME.safetensors`` with ``NAME.curves.json`` and ``NAME.png``
beside it (the PNG next to the checkpoint, as the CLI promises). ``load_curves`` reads the
JSON back for comparison plots (a missing value, null in the JSON, as NaN). Imports: json,
math, numbers, os, dmarl.learning, dmarl.stopping.
"""

from __future__ import annotations

import json
import math
import numbers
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


def checkpoint_path(out: Path) -> Path:
    """The checkpoint ``save_run`` writes for ``--out OUT``: ``OUT`` itself, with ``.safetensors``
    added when it has no suffix (``--out runs/pre`` writes ``runs/pre.safetensors``). Another
    suffix stays, for the command to refuse (``--out p.txt`` wrote ``p.txt.safetensors``)."""
    return out if out.suffix else out.with_name(out.name + ".safetensors")


def _moves(out: Path) -> list[tuple[Path, Path]]:
    """(temporary, final) of each file ``save_run`` writes for the checkpoint ``out``; the
    temporary names carry the process id, so two runs saving to one ``--out`` never write
    into each other's files (the later rename wins)."""
    cp, png, tag = curves_path(out), plot_path(out), f".{os.getpid()}.tmp"
    moves = [(out.with_name(out.name + tag), out), (cp.with_name(cp.name + tag), cp)]
    moves.append((png.with_name(png.stem + tag + ".png"), png))  # savefig reads the format from the suffix
    return moves


def _json_value(x: Any) -> Any:
    """A curve's value as JSON holds it: NaN (the update has no such value) as null, which
    JSON has (NaN is not JSON: strict readers refuse the whole file)."""
    if isinstance(x, numbers.Integral):
        return int(x)
    f = float(x)
    return f if math.isfinite(f) else None


def run_paths(out: Path) -> list[Path]:
    """Every path ``save_run`` writes for ``--out OUT``, its temporary files too (a command
    checks them all before the training, not after)."""
    return [p for pair in _moves(checkpoint_path(out)) for p in pair]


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
    out = checkpoint_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cp, png = curves_path(out), plot_path(out)
    moves = _moves(out)
    writing = out
    try:
        moves[0][0].write_bytes(ck.to_bytes(net, grid, dict(train_config)))
        writing = cp
        values = {k: [_json_value(x) for x in v] for k, v in curves.items()}
        text = json.dumps({"title": title, **values}, indent=1, allow_nan=False) + "\n"
        moves[1][0].write_text(text, encoding="utf-8")
        writing = png
        plot_curves({k: [float(x) for x in v] for k, v in curves.items()}, moves[2][0], title)
        with signals_held():
            for tmp, final in moves:
                os.replace(tmp, final)
    except OSError as e:
        stands_for = {str(tmp): dest for tmp, dest in moves}
        if e.filename is not None and str(e.filename) not in stands_for:
            raise
        # a full disk's error carries no name (a write's, matplotlib's): the file it was; a
        # temporary file's name is the file it stands for (the user never named the former)
        named = writing if e.filename is None else stands_for[str(e.filename)]
        raise OSError(e.errno, e.strerror or str(e), str(named)) from None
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
    except OSError as e:  # the file is there but cannot be read: its permissions, a folder
        raise CheckpointError(f"cannot read learning curves {p}: {e.strerror or e}") from None
    except ValueError as e:  # not JSON (a cut or edited file)
        raise CheckpointError(f"cannot read learning curves {p}: {e}{_RETRAIN}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{p} holds no learning curves (not a JSON object){_RETRAIN}")
    out: dict[str, list[float]] = {}
    for k, v in data.items():
        if not isinstance(v, list):
            continue  # not a curve (the file's other entries)
        if not all(x is None or (isinstance(x, int | float) and not isinstance(x, bool)) for x in v):
            raise CheckpointError(f"curve {k!r} in {p} holds something other than numbers{_RETRAIN}")
        try:
            out[k] = [math.nan if x is None else float(x) for x in v]
        except OverflowError:  # an integer past any float
            raise CheckpointError(f"curve {k!r} in {p} holds a number too large{_RETRAIN}") from None
    return out


_RETRAIN = "; the training that wrote it writes it again (same --seed)"
