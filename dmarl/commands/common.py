"""Shared pieces of the CLI commands: option types, parsers, progress, tables, JSON.

Every command module imports these instead of repeating them. Imports: typer, rich
(lazily), dmarl; torch and the recorder only inside the helpers that need them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from dmarl.errors import ConfigError


def parse_grid(text: str) -> tuple[int, int]:
    """'RxC' -> (R, C)."""
    try:
        r, c = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"bad grid {text!r}: expected ROWSxCOLS, e.g. 3x3") from None
    if r < 1 or c < 1 or r * c < 2:
        raise ConfigError(f"bad grid {text!r}: expected at least 2 cells")
    return r, c


def parse_cell(text: str) -> tuple[int, int] | None:
    """'random' -> None; 'R,C' -> (R, C) (negative counts from the end)."""
    if text == "random":
        return None
    try:
        r, c = (int(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"bad start cell {text!r}: expected 'random' or ROW,COL such as -1,0") from None
    return r, c


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(
            f"bad hidden sizes {text!r}: expected widths separated by commas, e.g. 64 or 64,64"
        ) from None
    if not out or any(h < 1 for h in out):
        raise ConfigError(f"bad hidden sizes {text!r}: expected positive widths")
    return out


def default_max_steps(rows: int, cols: int) -> int:
    """The episode limit of the preset with this grid size, else 2 * cells + 2."""
    from dmarl.config import PRESETS

    for make in PRESETS.values():
        cfg = make()
        if (cfg.grid.rows, cfg.grid.cols) == (rows, cols):
            return cfg.episode.max_steps
    return 2 * rows * cols + 2


@contextmanager
def progress_bar(description: str, total: int) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar; yields a progress(done, total) callback."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        transient=True,
    ) as bar:
        task = bar.add_task(description, total=total)

        def advance(done: int, total_: int) -> None:
            bar.update(task, completed=done, total=total_)

        yield advance


def print_table(title: str, rows: list[tuple[str, str]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False)
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)


Episodes = Annotated[int, typer.Option("--episodes", help="Episodes in total.")]
Seed = Annotated[int, typer.Option("--seed", help="Seed of initialisation, sampling and start cells.")]
Lr = Annotated[float, typer.Option("--lr", help="Adam learning rate.")]
Gamma = Annotated[float, typer.Option("--gamma", help="Discount factor.")]
BaselineOpt = Annotated[str, typer.Option("--baseline", help="Return baseline: none (paper), mean, whiten.")]
Entropy = Annotated[float, typer.Option("--entropy-coef", help="Entropy bonus weight (0 = paper).")]
Clip = Annotated[float, typer.Option("--grad-clip", help="Clip the gradient norm (0 = off).")]
Threads = Annotated[
    int, typer.Option("--threads", help="torch intra-op threads (tiny networks run best on 1).")
]


def mission_config(preset_name: str | None, config: Path | None, seed: int | None) -> Any:
    from dmarl.commands.fly import load_config

    return load_config(preset_name, config, seed)


def initial_network(
    init: str | None, rows: int, cols: int, hidden: tuple[int, ...], seed: int
) -> tuple[Any, str]:
    """The network to start from: a checkpoint, the shipped default, or a fresh one."""
    import torch

    from dmarl.core import grid
    from dmarl.errors import CheckpointError
    from dmarl.learning import checkpoint as ck
    from dmarl.learning.network import PolicyNetwork
    from dmarl.learning.policies import default_checkpoint_path

    if init is None or init in ("none", "scratch"):
        net = PolicyNetwork(
            grid.observation_size(rows, cols), hidden, generator=torch.Generator().manual_seed(seed)
        )
        return net, "scratch"
    path = default_checkpoint_path(rows, cols) if init == "default" else Path(init)
    if path is None:
        raise CheckpointError(f"no default checkpoint ships for a {rows}x{cols} grid: give a checkpoint file")
    ckpt = ck.load(path)
    ck.check_fits(ckpt, rows, cols, str(path))
    return ckpt.network, str(path)


def set_torch_threads(threads: int) -> None:
    """``--threads``: torch's intra-op threads, when torch is in use (never imports it)."""
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(max(1, threads))


def record_paths(record: Path | None, prefix: str) -> Any:
    """--record DIR: every rollout becomes one recording ``DIR/PREFIX_UUUU_EEEE.mcap``."""
    if record is None:
        return None
    record.mkdir(parents=True, exist_ok=True)

    def path(update_index: int, rollout: int) -> str:
        return str(record / f"{prefix}_{update_index:04d}_{rollout:04d}.mcap")

    return path


def parse_world(text: str) -> Any:
    """``--link``: 'sim' or 'replay:FILE.mcap' (a recording served back as the drones)."""
    from dmarl.learning.rollouts import SIM, World

    if text == "sim":
        return SIM
    if text.startswith("replay:") and len(text) > len("replay:"):
        path = Path(text[len("replay:") :])
        if not path.is_file():
            raise ConfigError(f"--link {text}: recording {path} not found")
        return World("replay", str(path))
    raise ConfigError(f"bad --link {text!r}: expected sim or replay:FILE.mcap")


Preset = Annotated[
    str | None, typer.Option("--preset", help="Mission preset: paper-boxes, patchy, house, tiny.")
]
ConfigOpt = Annotated[Path | None, typer.Option("--config", help="Mission TOML file (instead of --preset).")]
Record = Annotated[
    Path | None, typer.Option("--record", help="Record every rollout as a mission in this folder.")
]
EngineOpt = Annotated[
    str, typer.Option("--engine", help="Where rollouts fly: process (local processes) or ray.")
]
Workers = Annotated[int, typer.Option("--workers", help="Parallel rollout workers (1 = this process).")]
LinkOpt = Annotated[
    str,
    typer.Option("--link", help="sim (the simulator) or replay:FILE.mcap (fly inside a recording)."),
]


def json_dump(data: Any) -> str:
    return json.dumps(data, indent=1, sort_keys=True, default=float)
