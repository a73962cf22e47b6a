"""Shared pieces of the CLI commands: option types, parsers, progress, tables, JSON, and the
one check every command that builds on a recording makes first.

Every command module imports these instead of repeating them:

- ``progress_bar`` / ``stage_reporter``: progress on stderr; a bar on a terminal, and a plain
  line every ``PROGRESS_EVERY_S`` seconds while it runs when stderr is a log;
- ``show_table`` / ``print_table``: rich tables that wrap inside their cells on a narrow
  terminal and print at their natural width into a log, never cutting a word with "...";
- ``json_dump``: the one style of every ``--json`` (2-space indent, sorted keys, nothing
  before or after);
- ``sound_recording``: open a recording and refuse it, in one line, when ``dmarl doctor``
  finds any problem.

Imports: typer, rich (lazily), dmarl; torch and the recorder only inside the helpers that need them.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from dmarl.errors import ConfigError
from dmarl.words import counted

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    from dmarl.log.mcap_io import Recording

PROGRESS_EVERY_S = 10.0
"""Seconds between two plain progress lines when stderr is not a terminal."""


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


MAX_HIDDEN = 4096
"""The widest hidden layer a network from scratch may have (the shipped ones are 64 wide; a
4096 x 4096 layer is 64 MB)."""


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(
            f"bad hidden sizes {text!r}: expected widths separated by commas, e.g. 64 or 64,64"
        ) from None
    if not out or any(h < 1 for h in out):
        raise ConfigError(f"bad hidden sizes {text!r}: expected positive widths")
    if any(h > MAX_HIDDEN for h in out):  # 100000,100000 is a 40 GB layer: a traceback from torch
        raise ConfigError(f"bad hidden sizes {text!r}: expected widths up to {MAX_HIDDEN}")
    return out


def default_max_steps(rows: int, cols: int) -> int:
    """The episode limit of the preset with this grid size, else 2 * cells + 2."""
    from dmarl.config import PRESETS

    for make in PRESETS.values():
        cfg = make()
        if (cfg.grid.rows, cfg.grid.cols) == (rows, cols):
            return cfg.episode.max_steps
    return 2 * rows * cols + 2


def _stderr_is_terminal() -> bool:
    return sys.stderr.isatty()


def _stderr_is_a_file() -> bool:
    """stderr is a file descriptor (a log file or a pipe), not an in-memory capture."""
    try:
        sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    return True


def progress_interval_s() -> float:
    """Seconds between two progress lines in a log (``DMARL_PROGRESS_EVERY_S``, default 10)."""
    text = os.environ.get("DMARL_PROGRESS_EVERY_S")
    if text is None or text == "":
        return PROGRESS_EVERY_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"bad DMARL_PROGRESS_EVERY_S={text!r}: expected a positive number of seconds")
    return value


@contextmanager
def _log_heartbeat(render: Callable[[], str]) -> Iterator[None]:
    """When stderr is a log: ``render()`` and the seconds so far, every progress_interval_s,
    from a daemon thread; and once more at the end if anything was printed (a short command
    prints nothing)."""
    t0, every, stop = time.monotonic(), progress_interval_s(), threading.Event()
    printed = threading.Event()

    def beat() -> None:
        while not stop.wait(every):
            printed.set()
            typer.echo(f"{render()} ({time.monotonic() - t0:.0f} s)", err=True)

    thread = threading.Thread(target=beat, name="dmarl progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        if printed.is_set():
            typer.echo(f"{render()} ({time.monotonic() - t0:.0f} s)", err=True)


@contextmanager
def progress_bar(description: str, total: int, quiet: bool = False) -> Iterator[Callable[[int, int], None]]:
    """Progress on stderr; yields a progress(done, total) callback.

    On a terminal: a rich bar that disappears when done. Otherwise (a log, a pipe): a line
    ``description: done/total (N s)`` every progress_interval_s while it runs. ``quiet``
    shows nothing.
    """
    if quiet or not (_stderr_is_terminal() or _stderr_is_a_file()):
        yield lambda done, total_: None
        return
    if not _stderr_is_terminal():
        state = [0, total]

        def update(done: int, total_: int) -> None:
            state[:] = [done, total_]

        with _log_heartbeat(lambda: f"{description}: {state[0]}/{state[1]}"):
            yield update
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=text_console(stderr=True),
        transient=True,
    ) as bar:
        task = bar.add_task(description, total=total)

        def advance(done: int, total_: int) -> None:
            bar.update(task, completed=done, total=total_)

        yield advance


@contextmanager
def stage_reporter(quiet: bool = False) -> Iterator[Callable[[str], None]]:
    """Progress of work in named stages (no total): yields on_stage(text).

    On a terminal: a spinner showing the current stage. Otherwise: the current stage every
    progress_interval_s while it runs.
    """
    if quiet or not (_stderr_is_terminal() or _stderr_is_a_file()):
        yield lambda text: None
        return
    if not _stderr_is_terminal():
        current = ["starting"]

        def on_stage(text: str) -> None:
            current[0] = text

        with _log_heartbeat(lambda: current[0]):
            yield on_stage
        return
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    with Progress(
        SpinnerColumn(),
        TextColumn("{task.description}", markup=False),
        TimeElapsedColumn(),
        console=text_console(stderr=True),
        transient=True,
    ) as progress:
        task = progress.add_task("starting", total=None)
        yield lambda text: progress.update(task, description=text)


def text_console(*, stderr: bool = False, **options: Any) -> Console:
    """A rich console that prints text as it is given: no markup, no emoji codes.

    What the commands print holds paths, names and messages that come from users and files,
    and ``[...]`` or ``:name:`` in them must come out as typed (``x[/y]/r.mcap`` is a path,
    not a closing tag; ``run[bold].mcap`` keeps its brackets). Styled words go in as
    ``styled(...)``. Tables printed on it take their cells and titles literally too.
    """
    from rich.console import Console

    return Console(stderr=stderr, markup=False, emoji=False, **options)


def styled(*parts: str | tuple[str, str]) -> Text:
    """Text from plain strings and (text, style) pairs, e.g. ``styled(("verify: OK", "green"),
    " - 16 steps")``: the styles apply to those words only, and no text is read as markup."""
    from rich.text import Text

    return Text.assemble(*parts)


def show_table(table: Table) -> None:
    """Print a rich table without cutting anything: cells wrap on a terminal too narrow for
    it; into a log or pipe the table prints at its natural width. Cells print as given."""
    out = text_console()
    for col in table.columns:
        col.overflow = "fold"
        col.min_width = max(col.min_width or 0, *(len(w) for w in str(col.header).split()), 1)
    if not out.is_terminal:
        out = text_console(width=max(out.width, text_console(width=10_000).measure(table).maximum))
    out.print(table)


def print_table(title: str, rows: list[tuple[str, str]]) -> None:
    from rich.table import Table

    table = Table(title=title, show_header=False)
    for k, v in rows:
        table.add_row(k, v)
    show_table(table)


Episodes = Annotated[int, typer.Option("--episodes", min=1, help="Episodes in total.")]
Seed = Annotated[
    int,
    typer.Option("--seed", min=0, max=2**63 - 1, help="Seed of initialisation, sampling and start cells."),
]
Lr = Annotated[float, typer.Option("--lr", help="Adam learning rate.")]
Gamma = Annotated[float, typer.Option("--gamma", help="Discount factor.")]
BaselineOpt = Annotated[str, typer.Option("--baseline", help="Return baseline: none (paper), mean, whiten.")]
Entropy = Annotated[float, typer.Option("--entropy-coef", help="Entropy bonus weight (0 = paper).")]
Clip = Annotated[float, typer.Option("--grad-clip", help="Clip the gradient norm (0 = off).")]
Threads = Annotated[
    int, typer.Option("--threads", min=1, help="torch intra-op threads (tiny networks run best on 1).")
]


def _read_int(path: str) -> int | None:
    try:
        with open(path, encoding="ascii") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):  # absent, or "max" (no limit)
        return None


def human_size(n: float) -> str:
    """A size in bytes as people read it: ``512 B``, ``2.2 MB``, ``1.3 EB`` (powers of 1024)."""
    size = float(n)
    units = ("B", "KB", "MB", "GB", "TB", "PB", "EB")
    for unit in units:
        if abs(size) < 1024 or unit == units[-1]:
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def available_memory_bytes() -> int | None:
    """The memory this process can still get: Linux's MemAvailable, or less where a
    control group (a container, a batch job) sets a lower limit; None where unknown."""
    free: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    free = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        free = None
    for limit_file, used_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),  # cgroup v2
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        limit, used = _read_int(limit_file), _read_int(used_file)
        if limit is not None and used is not None and limit < 2**60:  # v1 writes "no limit" as ~2^63
            left = max(0, limit - used)
            free = left if free is None else min(free, left)
    return free


def check_batch_fits(missions: int, what: str, fix: str) -> None:
    """Refuse, in one line, ``missions`` mission episodes flown at once (an evaluation, an
    update's rollouts) whose tasks and results alone would outgrow the free memory: a huge
    --episodes filled it building the task list, before the first episode and without a word
    (the bar stayed at 0)."""
    from dmarl.learning.rollouts import EPISODE_BYTES

    need, free = missions * EPISODE_BYTES, available_memory_bytes()
    if free is not None and need > 0.8 * free:
        raise ConfigError(
            f"{what} flies {counted(missions, 'mission episode')} at once, holding at least "
            f"{human_size(need)} ({human_size(EPISODE_BYTES)} or more each), more than the "
            f"{human_size(free)} free here can take: {fix}"
        )


def check_workers_fit(engine: str, workers: int, tasks: int) -> None:
    """Say, in one note line, when ``--workers`` asks for more local worker processes than
    this machine has CPUs (a local engine runs no more, ``parallel.local_workers``; the
    results are the same), and refuse, in one line, more than the free memory can hold
    (one per task up to that count: ``--engine process``, or a local Ray instance, which
    starts a worker for each of its CPUs that has a task). A Ray cluster (``RAY_ADDRESS``)
    sizes its own workers."""
    from dmarl.parallel import WORKER_BYTES, local_workers, usable_cpus

    if engine == "ray" and os.environ.get("RAY_ADDRESS"):
        return
    runs = local_workers(workers)
    if runs < workers and tasks > runs:
        typer.echo(
            f"note: --workers {workers}: running {counted(runs, 'worker process', 'worker processes')}, "
            "one for each CPU here (more would only add their start-up; the results are the same)",
            err=True,
        )
    started = min(runs, tasks)
    free = available_memory_bytes()
    if started <= 1 or free is None:
        return
    need = started * WORKER_BYTES
    if need > 0.8 * free:
        raise ConfigError(
            f"--workers {workers} would start {started} worker processes of {human_size(WORKER_BYTES)} "
            f"or more each ({human_size(need)}), more than the {human_size(free)} free here can take: "
            f"use fewer --workers (this machine has {usable_cpus()} CPUs), or --engine ray with "
            "RAY_ADDRESS for a cluster"
        )


def writable_file(
    path: Path,
    what: str,
    suffix: str | None = None,
    *,
    make_folder: bool = True,
    also: Sequence[Path] = (),
) -> Path:
    """``path`` when a file can be written there (its folder created); a ConfigError naming
    the problem otherwise. Commands call it before the work whose result goes there. With
    ``suffix``, a path with another ending is refused (``--heatmap run.mcap`` would
    otherwise overwrite a recording with a picture). ``make_folder`` False checks that the
    missing folders could be made, and makes none (the work makes them if it writes).
    ``also``: the other files the work writes beside it (its temporary files), whose names
    must fit in the folder too. A folder that exists is tried with an empty file, removed at
    once (``_check_creates_files``)."""
    _check_name_length(path, what, also)
    if path.is_dir():
        raise ConfigError(f"{what} {path} is a folder: give a file name")
    if suffix is not None and path.suffix.lower() != suffix:
        raise ConfigError(f"{what} {path} does not end in {suffix}: give a {suffix} file name")
    blocker = next((a for a in path.parents if a.exists() and not a.is_dir()), None)
    if blocker is not None:
        raise ConfigError(
            f"cannot write {what} {path}: {blocker} is a file, not a folder; choose another path"
        )
    if make_folder:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"cannot write {what} {path}: {e.strerror}; choose another path") from None
    existing = next(a for a in (path.parent, *path.parent.parents) if a.exists())
    if not os.access(existing, os.W_OK | os.X_OK):
        where = "its folder is" if existing == path.parent else f"{existing} is"
        raise ConfigError(f"cannot write {what} {path}: {where} not writable; choose another path")
    if existing == path.parent:
        _check_creates_files(path, what)
    return path


def _check_creates_files(path: Path, what: str) -> None:
    """A ConfigError when no file can be created in the folder of ``path``, which exists:
    tried with an empty file, removed at once. Its permissions do not tell (root may write
    anywhere: ``/proc``, a read-only mount), and the work's own refusal came after it, naming
    its temporary file (``/proc/p.safetensors.13415.tmp: No such file or directory``)."""
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(prefix=".dmarl-", suffix=".probe", dir=path.parent)
    except OSError as e:
        raise ConfigError(
            f"cannot write {what} {path}: no file can be created in {path.parent} "
            f"({e.strerror or e}); choose another path"
        ) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def checkpoint_output(out: Path, *, note: bool = True) -> Path:
    """The checkpoint a training command writes for ``--out OUT`` (``NAME.safetensors``, or
    ``NAME``, which gets the suffix), checked by ``writable_file`` with the curves and picture
    beside it and their temporary files; another suffix is refused (``--out p.txt`` wrote
    ``p.txt.safetensors`` and ``p.txt.png``). Call it before the training; ``note`` False
    for a second check of the same --out (no second note)."""
    from dmarl.learning.artifacts import checkpoint_path, run_paths

    for folder in (out, checkpoint_path(out)):  # --out runs wrote runs.safetensors beside it
        if folder.is_dir():
            raise ConfigError(
                f"--out {folder} is a folder: give the checkpoint's name, such as "
                f"{folder / 'policy.safetensors'}"
            )
    path = writable_file(checkpoint_path(out), "checkpoint", ".safetensors", also=run_paths(out))
    if note and path.exists():  # checkpoints are replaced (recordings never are): said before the work
        typer.echo(
            f"note: {path} exists: a finished training replaces it, its curves and their picture", err=True
        )
    return path


def _check_name_length(path: Path, what: str, also: Sequence[Path]) -> None:
    """A ConfigError when the name of ``path`` or of one of ``also`` is longer than its
    folder's file system allows (the OS would refuse it only when the work writes it)."""
    existing = next((a for a in (path.parent, *path.parent.parents) if os.path.isdir(a)), Path("."))
    try:
        name_max = os.pathconf(existing, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    longest = max((path, *also), key=lambda p: len(os.fsencode(p.name)))
    size = len(os.fsencode(longest.name))
    if size > name_max:
        which = "its name" if longest == path else f"the name of its file {longest.name}"
        raise ConfigError(
            f"cannot write {what} {path}: {which} is {size} bytes long, more than the {name_max} "
            "its folder allows; choose a shorter name"
        )


def mission_config(
    preset_name: str | None, config: Path | None, seed: int | None, *, flown: bool = True
) -> Any:
    """As ``fly.load_config``; ``flown`` False where only the task is used (a recording's
    world flies it)."""
    from dmarl.commands.fly import load_config

    return load_config(preset_name, config, seed, flown=flown)


def initial_network(
    init: str | None,
    rows: int,
    cols: int,
    hidden: tuple[int, ...],
    seed: int,
    preset: str | None = None,
    *,
    max_visit: int,
) -> tuple[Any, str]:
    """The network to start from: a checkpoint, the shipped default (for ``preset``, else
    for the grid size, as ``--policy default``), or a fresh one. A checkpoint trained for
    another grid or another ``max_visit`` (the training's visit scale) is refused."""
    import torch

    from dmarl.core import grid
    from dmarl.errors import CheckpointError
    from dmarl.learning import checkpoint as ck
    from dmarl.learning.network import PolicyNetwork
    from dmarl.learning.policies import default_checkpoint_path
    from dmarl.learning.weights import check_visit_scale

    if init == "":
        raise ConfigError("--init is empty: give a checkpoint file, default or none")
    if init is None or init in ("none", "scratch"):
        net = PolicyNetwork(
            grid.observation_size(rows, cols), hidden, generator=torch.Generator().manual_seed(seed)
        )
        return net, "scratch"
    path = default_checkpoint_path(rows, cols, preset) if init == "default" else Path(init)
    if path is None:
        raise CheckpointError(f"no default checkpoint ships for a {rows}x{cols} grid: give a checkpoint file")
    ckpt = ck.load(path)
    ck.check_fits(ckpt, rows, cols, str(path))
    check_visit_scale(ckpt.train_config, max_visit, str(path))
    return ckpt.network, str(path)


def set_torch_threads(threads: int) -> None:
    """``--threads``: torch's intra-op threads, when torch is in use (never imports it)."""
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(max(1, threads))


def record_paths(record: Path | None, prefix: str) -> Any:
    """--record DIR: every rollout becomes one recording ``DIR/PREFIX_UUUU_EEEE.mcap``. A
    folder already holding such recordings (an earlier run's) is refused now, before any
    rollout: recordings are never overwritten, and the run would meet them midway."""
    if record is None:
        return None
    blocker = next((a for a in (record, *record.parents) if a.exists() and not a.is_dir()), None)
    if blocker is not None:  # said as such, not as "File exists; check ... free space"
        where = "" if blocker == record else f" ({blocker} is a file)"
        raise ConfigError(
            f"--record {record} is not a folder{where}: give a folder for the rollouts' recordings"
        )
    try:
        record.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(
            f"cannot make the --record folder {record}: {e.strerror or e}; choose another folder"
        ) from None
    earlier = sorted(record.glob(f"{prefix}_[0-9][0-9][0-9][0-9]_[0-9][0-9][0-9][0-9].mcap"))
    if earlier:
        raise ConfigError(
            f"--record {record} already holds {counted(len(earlier), 'recording')} of an earlier run "
            f"({earlier[0].name}, ...): give a new or empty folder (recordings are never overwritten)"
        )

    def path(update_index: int, rollout: int) -> str:
        return str(record / f"{prefix}_{update_index:04d}_{rollout:04d}.mcap")

    return path


def output_file(text: str) -> Path:
    """``--out FILE`` as typed; a path ending in '/' names a folder and is refused: Path drops
    the slash, and the output became a file of the folder's name (``--out recordings/`` wrote
    a recording named ``recordings``, where every later flight's default path goes)."""
    if not text.strip():  # Path("") is ".": "--out '' already exists" said nothing useful
        raise ConfigError("--out is empty: give a file name")
    if text.endswith(("/", os.sep)):
        raise ConfigError(
            f"--out {text} ends in '/', so it names a folder: give a file name in it ({text}NAME)"
        )
    return Path(text)


def config_file(text: str) -> Path:
    """``--config FILE`` as typed; an empty one is refused (Path("") is ".", which the
    reader called a folder: "config file . is a folder")."""
    if not text.strip():
        raise ConfigError("--config is empty: give a mission TOML file's path")
    return Path(text)


def user_path(text: str) -> Path:
    """A path as typed, with a leading ``~`` or ``~user`` expanded as a shell would have done
    where it stands at the start of a word; ConfigError when it names no home folder."""
    try:
        return Path(text).expanduser()
    except RuntimeError:
        raise ConfigError(f"{text}: its ~ names no home folder here; give the full path") from None


def parse_world(text: str) -> Any:
    """``--link``: 'sim' or 'replay:FILE.mcap' (a recording served back as the drones)."""
    from dmarl.learning.rollouts import SIM, World

    if text == "sim":
        return SIM
    if text.startswith("replay:") and len(text) > len("replay:"):
        path = user_path(text[len("replay:") :])  # the shell expands no ~ after "replay:"
        if path.is_dir():
            raise ConfigError(
                f"--link {text}: {path} is a folder: replay: takes one .mcap recording "
                f"(replay:{path / 'NAME.mcap'})"
            )
        if not path.is_file():
            raise ConfigError(f"--link {text}: recording {path} not found: check the path")
        sound_recording(path)  # a world is built from a sound recording only, as train-from-log's
        return World("replay", str(path))
    raise ConfigError(f"bad --link {text!r}: expected sim or replay:FILE.mcap")


Preset = Annotated[
    str | None,
    typer.Option("--preset", help="Mission preset: paper-boxes, patchy, house, tiny, paper-boxes-real."),
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", parser=config_file, help="Mission TOML file (instead of --preset)."),
]
RecordingOut = Annotated[
    Path | None,
    typer.Option(
        "--out",
        parser=output_file,
        metavar="<path>",
        help="Recording to write (default recordings/<utc>_<preset>.mcap).",
    ),
]
"""``--out`` of the commands that record a mission (fly, serve)."""
Record = Annotated[
    Path | None, typer.Option("--record", help="Record every rollout as a mission in this folder.")
]
EngineOpt = Annotated[
    str, typer.Option("--engine", help="Where rollouts fly: process (local processes) or ray.")
]
Workers = Annotated[
    int,
    typer.Option("--workers", min=1, help="Parallel rollout workers (1: this process; one per CPU at most)."),
]
LinkOpt = Annotated[
    str,
    typer.Option("--link", help="sim (the simulator) or replay:FILE.mcap (fly inside a recording)."),
]


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def json_dump(data: Any) -> str:
    """The one JSON style of every ``--json``: 2-space indent, sorted keys."""
    return json.dumps(data, indent=2, sort_keys=True, default=_jsonable)


def sound_recording(path: Path) -> Recording:
    """The recording at ``path``, or a one-line RecordingError when ``dmarl doctor`` finds a
    problem in it (``dmarl.replay.doctor.require_sound``)."""
    from dmarl.replay.doctor import require_sound

    return require_sound(path)
