"""Rebuild every recording of a folder: skip up-to-date models, run the rest in parallel.

A model is up to date when its ``<stem>.recon.json`` names the same source (same size and
modification time, or failing that the same SHA-256: a copied or touched file is not
rebuilt) and the same options, and its PLY and COLMAP project exist. Models run in worker
processes (``concurrent.futures`` with the ``spawn`` start method; COLMAP's threads are split
between them), or on a Ray cluster with ``engine="ray"`` when Ray is installed (the
optional scale-out engine).

Each recording gets the verdict ``dmarl reconstruct FILE`` gives it: one the doctor rejects
(cut off, damaged) is ``refused``, its row holding the single command's one line (naming
``dmarl recover``), and nothing of its model is written or taken away; the others are built.
An entry named ``*.mcap`` that is not a file (a folder, a link to nothing) is ``refused`` in
its row too, its line saying what it is.
A model whose summary predates that check (summary version 1) is up to date only when its
recording is sound.

Imports: dmarl.recon, dmarl.errors, dmarl.replay.doctor (the verdict), dmarl.parallel (ray
lazily, through it).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

from dmarl.errors import DmarlError, ReconstructionError, RecordingError
from dmarl.parallel import quiet_worker, workers_start_masked
from dmarl.recon.data import ReconOptions
from dmarl.recon.recording import (
    SOUND_SUMMARY_VERSION,
    Outputs,
    built_from,
    options_key,
    rebuild_recording,
)
from dmarl.stopping import as_stop, signals_held

Engine = Literal["process", "ray"]
THREADS_PER_JOB = 2
"""COLMAP threads per model when the jobs are chosen automatically (SIFT and matching scale
well to 2 threads; more models at once use the cores better than more threads per model)."""


@dataclass
class BatchRow:
    recording: str
    status: str
    """built, up-to-date, refused (the doctor rejects the recording, or the entry is no
    recording at all: a folder or a broken link named ``*.mcap``; ``message`` says why and
    what to do) or failed (the rebuild did not succeed: ``message``)."""
    pictures: int | None = None
    registered: int | None = None
    points: int | None = None
    fscore: float | None = None
    seconds: float | None = None
    message: str = ""
    notes: tuple[str, ...] = ()
    """The rebuild's notes (an unusable view store, pictures with too few features, ...)."""


def find_recordings(folder: Path) -> list[Path]:
    """The entries named ``*.mcap`` directly inside ``folder``, sorted by name: the
    recordings, and what only bears the name (``not_a_recording`` says which)."""
    if not folder.is_dir():
        raise ReconstructionError(f"{folder} is not a folder: --all rebuilds every recording in a folder")
    return sorted(p for p in folder.iterdir() if p.suffix == ".mcap")


def not_a_recording(path: Path) -> str | None:
    """Why an entry named ``*.mcap`` cannot be a recording (a folder, a link to nothing, a
    FIFO...), in one line; None for a file (the doctor judges what is in it)."""
    if path.is_file():
        return None
    if path.is_dir():
        return (
            f"{path} is a folder, not a recording: rename it, or rebuild the recordings in it "
            f"with `dmarl reconstruct {path} --all`"
        )
    if path.is_symlink() and not path.exists():
        return f"{path} is a link to {os.readlink(path)}, which does not exist: mend the link or remove it"
    return f"{path} is not a file: expected a .mcap recording (a regular file)"


def up_to_date(recording: Path, outputs: Outputs, options: ReconOptions, tau_m: float) -> bool:
    """Whether the model beside ``recording`` was built from this file with these options."""
    if not (
        outputs.summary.is_file() and outputs.ply.is_file() and (outputs.project / "sparse" / "0").is_dir()
    ):
        return False
    try:
        old = json.loads(outputs.summary.read_text(encoding="utf-8"))
    except (OSError, ValueError):  # unreadable, not JSON, or not UTF-8 text (was a traceback)
        return False
    if not isinstance(old, dict):  # JSON, but not a summary
        return False
    if old.get("options") != json.loads(json.dumps(options_key(options, tau_m))):
        return False
    return bool(built_from(recording, outputs.summary))


def _row(summary: dict[str, Any], path: Path, status: str) -> BatchRow:
    return BatchRow(
        recording=str(path),
        status=status,
        pictures=summary.get("pictures"),
        registered=summary.get("registered"),
        points=summary.get("points"),
        fscore=summary.get("fscore"),
        seconds=(summary.get("seconds") or {}).get("total"),
        notes=tuple(str(n) for n in summary.get("notes") or ()),
    )


def rebuild_one(path: Path, out_dir: Path | None, options: ReconOptions, tau_m: float) -> BatchRow:
    """One recording, errors reported in the row (what a worker runs)."""
    t0 = time.perf_counter()
    try:
        summary = rebuild_recording(path, out_dir, options, tau_m)
    except DmarlError as e:
        status = "refused" if isinstance(e, RecordingError) else "failed"
        return BatchRow(str(path), status, seconds=round(time.perf_counter() - t0, 3), message=str(e))
    return _row(summary, path, "built")


def _refusal(path: Path) -> BatchRow | None:
    """The refused row of a recording the doctor rejects; None for a sound one."""
    from dmarl.replay.doctor import require_sound

    try:
        require_sound(path)
    except RecordingError as e:
        return BatchRow(str(path), "refused", message=str(e))
    return None


def rebuild_all(
    folder: Path,
    out_dir: Path | None = None,
    options: ReconOptions | None = None,
    tau_m: float = 0.02,
    jobs: int | None = None,
    force: bool = False,
    engine: Engine = "process",
    on_done: Callable[[BatchRow], None] | None = None,
) -> list[BatchRow]:
    """Rebuild every recording in ``folder`` that is not up to date; a row per recording."""
    opts = options or ReconOptions()
    rows: dict[Path, BatchRow] = {}
    todo: list[Path] = []
    for rec in find_recordings(folder):
        outputs = Outputs.beside(rec, out_dir)
        why = not_a_recording(rec)
        if why is not None:  # said in its row, not skipped in silence
            rows[rec] = BatchRow(str(rec), "refused", message=why)
            if on_done is not None:
                on_done(rows[rec])
        elif not force and up_to_date(rec, outputs, opts, tau_m):
            old = json.loads(outputs.summary.read_text(encoding="utf-8"))
            # a version 1 summary was written without asking the doctor: ask now
            version = old.get("summary_version")
            old_kind = not isinstance(version, int) or version < SOUND_SUMMARY_VERSION
            refused = _refusal(rec) if old_kind else None
            rows[rec] = refused or _row(old, rec, "up-to-date")
            if on_done is not None:
                on_done(rows[rec])
        else:
            todo.append(rec)
    cores = os.cpu_count() or 1
    n_jobs = max(1, min(len(todo), jobs if jobs is not None else max(1, cores // THREADS_PER_JOB)))
    threads = opts.num_threads if opts.num_threads > 0 else max(1, cores // n_jobs)
    job_opts = replace(opts, num_threads=threads)
    if engine == "ray":
        for row in _run_ray(todo, out_dir, job_opts, tau_m, n_jobs):
            rows[Path(row.recording)] = row
            if on_done is not None:
                on_done(row)
    elif n_jobs == 1:
        for rec in todo:
            rows[rec] = rebuild_one(rec, out_dir, job_opts, tau_m)
            if on_done is not None:
                on_done(rows[rec])
    elif todo:
        ctx = multiprocessing.get_context("spawn")
        # the kernel's death signal too: this thread submits every task and ends the pool
        # before it returns, so the workers it starts never outlive it
        pool = ProcessPoolExecutor(
            max_workers=n_jobs, mp_context=ctx, initializer=quiet_worker, initargs=(True,)
        )
        try:
            with workers_start_masked():  # submit() starts the workers
                futures = {pool.submit(rebuild_one, rec, out_dir, job_opts, tau_m): rec for rec in todo}
            for fut in as_completed(futures):
                rec = futures[fut]
                rows[rec] = fut.result()
                if on_done is not None:
                    on_done(rows[rec])
        except BaseException as e:
            if as_stop(e) is not None:  # Ctrl-C or SIGTERM: the rebuilds stop with the batch
                _stop_now(pool)
            raise  # another error: the running and queued rebuilds finish first, as before
        finally:
            pool.shutdown(wait=True)
    return [rows[p] for p in sorted(rows)]


def _stop_now(pool: ProcessPoolExecutor) -> None:
    """End a stopped batch's rebuilds with it: a batch stopped by Ctrl-C at the command alone
    or SIGTERM used to wait, at the pool's shutdown, for every rebuild still running or queued
    to finish (tens of seconds for a large model) before it said so. A killed rebuild's model
    is left without its summary, so it is rebuilt next time, and its folder's lock goes with
    the process. A second Ctrl-C meanwhile is held until every worker is killed."""
    workers = list(getattr(pool, "_processes", {}).values())  # the pool's only handle on them
    with signals_held():
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers:
            with contextlib.suppress(Exception):
                proc.kill()
        for proc in workers:
            with contextlib.suppress(Exception):
                proc.join(timeout=10)


def _rebuild_task(task: tuple[Path, Path | None, ReconOptions, float]) -> BatchRow:
    return rebuild_one(*task)


def _run_ray(
    todo: list[Path], out_dir: Path | None, options: ReconOptions, tau_m: float, jobs: int
) -> list[BatchRow]:
    """Ray tasks, ``jobs`` at once on a local instance (as many CPUs as that: each rebuild
    has its ``options.num_threads`` share of the cores, as in worker processes); a cluster's
    CPUs set the parallelism there."""
    from dmarl.parallel import run_tasks

    return run_tasks(_rebuild_task, [(rec, out_dir, options, tau_m) for rec in todo], "ray", jobs)
