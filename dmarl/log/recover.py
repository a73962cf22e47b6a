"""``recover``: a complete, closed recording from whatever a crashed, stopped or damaged one holds.

It reads the source with the reader's rules (every whole chunk before the first cut or damaged
record, without a trailing partial step), and writes a new file with:

- the source's metadata, the keys that MissionStart also carries taken from MissionStart
  (its chunk has a CRC; a metadata record has none of its own), and its attachments (one
  that fails its CRC is left out and named in the recovery record);
- every kept event, one chunk per source chunk, except MissionEnd;
- the open episode closed with its true totals (``dmarl.log.closing``): reason ``killed`` when
  the source has no MissionEnd, else the source's status;
- a MissionEnd with the true counts: the source's status, or ``killed``;
- a ``dmarl.recovery`` metadata record (source, bytes lost, events dropped, what was added).

A source that is already sound comes out with the same events. Nothing to save (no step and
no picture) raises ``NothingToRecover``. ``src`` is only read; ``dst`` is written beside
itself as ``dst.PID.part``, checked by ``check`` when one is given (the CLI passes ``dmarl
doctor``), and renamed only when complete and accepted, never over a file that appeared at
``dst`` meanwhile.

Imports: dmarl.log (reader, writer, closing, events), dmarl.errors.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import errno
import os
import resource
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from dmarl.errors import RecordingError, RecordingExists
from dmarl.log.closing import Tally
from dmarl.log.events import (
    RECOVERY_METADATA_NAME,
    SCHEMA_VERSION,
    Capture,
    EpisodeEnd,
    Event,
    MissionEnd,
    MissionStart,
    Step,
)
from dmarl.log.reader import EventStream, Recording, open_recording
from dmarl.log.writer import (
    RecordingCreateError,
    RecordingWriteError,
    RecordingWriter,
    fsync_folder,
    metadata_for,
    utc_now,
)

KILLED = "killed"
"""Status and episode reason of a mission whose writer stopped without closing the file."""


class NothingToRecover(RecordingError):
    """The source holds no step and no picture."""


@dataclass(frozen=True)
class RecoverReport:
    """What ``recover`` kept and dropped."""

    src: Path
    dst: Path
    source_complete: bool
    """The source was already sound (it is copied through all the same)."""
    events: int
    """Events written to dst (including what was added)."""
    steps: int
    captures: int
    episodes: int
    """Closed episodes (EpisodeEnd events, an added one included)."""
    dropped_partial: bool
    """A trailing partial step was dropped."""
    dropped_events: int
    lost_bytes: int
    """Bytes of src after its last whole, valid record (a cut-off chunk, or damage)."""
    mission_end_added: bool
    """src had no MissionEnd, so one with status 'killed' was appended."""
    episode_closed: str | None
    """The reason an open episode was closed with, or None when none was open."""
    status: str
    """The MissionEnd status of dst."""


def part_path(dst: Path) -> Path:
    """The temporary file ``recover`` writes before renaming it to ``dst``: this process's own,
    so that it is never a file of another's."""
    return dst.with_name(f"{dst.name}.{os.getpid()}.part")


def _into_place(part: Path, out: Path, overwrite: bool) -> None:
    """Rename ``part`` to ``out``; without ``overwrite``, never over a file that appeared at
    ``out`` since it was checked (another process's recording): a hard link refuses to
    replace one, and where the file system has no hard links ``out`` is checked once more."""
    if overwrite:
        os.replace(part, out)
        return
    taken = RecordingExists(
        f"{out} appeared while recovering into it: it is kept as it is; choose another --out"
    )
    try:
        os.link(part, out)
    except FileExistsError:
        raise taken from None
    except OSError:  # no hard links on this file system
        if os.path.lexists(out):
            raise taken from None
        os.replace(part, out)
    else:
        part.unlink()


def recover(
    src: Path | str,
    dst: Path | str,
    *,
    overwrite: bool = False,
    check: Callable[[Path], list[str]] | None = None,
) -> RecoverReport:
    """Write a complete recording at ``dst`` from what ``src`` holds (see the module docstring).

    ``check(path)`` returns the problems of the written file; any problem removes it and
    raises RecordingError naming the first.
    """
    rec = open_recording(src)
    out = Path(dst)
    if out.exists() and out.resolve() == rec.path.resolve():
        raise RecordingError(f"recover writes a new file: give a destination other than {rec.path}")
    if out.exists() and not overwrite:
        raise RecordingError(f"{out} already exists: choose a new path or pass overwrite")
    stream = EventStream(rec)
    events = iter(stream)
    first = next(events, None)
    if not isinstance(first, tuple) or not isinstance(first[0], MissionStart):
        raise NothingToRecover(
            f"nothing to recover: {rec.path} holds no MissionStart event (the mission stopped before its "
            "first step was written)"
        )
    part = part_path(out)
    tally, counts = Tally(), collections.Counter[type]()
    source_end: MissionEnd | None = None
    made = [d for d in (out.parent, *out.parent.parents) if not d.exists()]  # innermost first
    out.parent.mkdir(parents=True, exist_ok=True)
    recovered = False
    try:
        with RecordingWriter(
            part,
            _metadata(rec, first[0]),
            rec.attachments,
            fsync=False,
            overwrite=True,
            extra_metadata={k: v for k, v in rec.other_metadata.items() if k != RECOVERY_METADATA_NAME},
        ) as w:
            for ev in _regrouped(w, first, events):
                if isinstance(ev, MissionEnd):
                    source_end = source_end or ev
                    continue
                w.write(ev)
                tally.feed(ev)
                counts[type(ev)] += 1
            if counts[Step] == 0 and counts[Capture] == 0:
                raise NothingToRecover(
                    f"nothing to recover: {rec.path} holds no step and no picture (the mission stopped "
                    "before its first step was written)"
                )
            status = source_end.status if source_end is not None else KILLED
            if tally.open_episode is not None and status == "completed":
                status = KILLED  # a completed mission closes its episodes: this one was cut short
            closing = tally.close_episode(status)
            if closing is not None:
                w.flush_step()
                w.write(closing)
                tally.feed(closing)
            end = tally.mission_end(status, source_end.t_ns if source_end is not None else None)
            lost = rec.size_bytes - rec.readable_bytes if not rec.data_whole else 0
            w.add_metadata(
                RECOVERY_METADATA_NAME,
                {
                    "source": rec.path.name,
                    "source_state": rec.state,
                    "source_problem": rec.problems[0] if rec.problems else "",
                    "source_bytes": str(rec.size_bytes),
                    "source_schema_version": str(rec.schema_version),
                    "lost_bytes": str(lost),
                    "dropped_attachments": ",".join(rec.damaged_attachments),
                    "dropped_events": str(stream.dropped),
                    "episode_closed": closing.reason if closing is not None else "",
                    "mission_end_added": str(source_end is None).lower(),
                    "recovered_utc": utc_now(),
                },
            )
            w.write(end)
            w.flush_step()
        problems = check(part) if check is not None else []
        if problems:
            raise RecordingError(f"recover could not write a sound copy of {rec.path}: {problems[0]}")
        _into_place(part, out, overwrite)
        fsync_folder(out)
        recovered = True
    except (RecordingCreateError, RecordingWriteError) as e:
        # named after the destination, not its working file; the folders made for it are
        # removed below: the advice names the one that stays
        raise RecordingError(
            f"cannot write the recovered recording {out}: {e.strerror}; nothing was written and "
            f"{rec.path} is untouched ({_write_advice(e.errno, made[-1].parent if made else out.parent)})"
        ) from None
    finally:
        part.unlink(missing_ok=True)
        for d in made if not recovered else ():  # nothing written: the folders made for it go too
            with contextlib.suppress(OSError):
                d.rmdir()
    return RecoverReport(
        src=rec.path,
        dst=out,
        source_complete=rec.complete,
        events=sum(counts.values()) + int(closing is not None) + 1,
        steps=counts[Step],
        captures=counts[Capture],
        episodes=counts[EpisodeEnd] + int(closing is not None),
        dropped_partial=stream.dropped > 0,
        dropped_events=stream.dropped,
        lost_bytes=lost,
        mission_end_added=source_end is None,
        episode_closed=closing.reason if closing is not None else None,
        status=end.status,
    )


_FULL = (errno.ENOSPC, errno.EDQUOT)
_DENIED = (errno.EACCES, errno.EPERM)


def _write_advice(code: int | None, folder: Path) -> str:
    """What to do about a write into ``folder`` that failed with ``code`` (an errno)."""
    where = "the current folder" if str(folder) == "." else str(folder)
    if code in _FULL:
        return f"free some space on the disk of {where}, or give an --out on another disk"
    if code == errno.EFBIG:
        if resource.getrlimit(resource.RLIMIT_FSIZE)[0] != resource.RLIM_INFINITY:
            return "the file outgrew this shell's file size limit (ulimit -f): raise it and recover again"
        return f"the file system of {where} holds no file this large: give an --out on another disk"
    if code == errno.EROFS:
        return (
            f"the file system of {where} is read-only (mounted so, or remounted after a disk error): "
            "give an --out elsewhere"
        )
    if code in _DENIED:
        return f"{where} may not be written to: check its permissions, or give an --out elsewhere"
    return f"check the free space and permissions of {where}"


def _metadata(rec: Recording, start: MissionStart) -> dict[str, str]:
    """The source's metadata, with what MissionStart also says taken from MissionStart."""
    meta = dict(rec.metadata)
    meta.update(metadata_for(start, created_utc=rec.metadata.get("created_utc") or None))
    meta["schema_version"] = str(SCHEMA_VERSION)  # the events are written in today's schema
    return meta


def _regrouped(
    w: RecordingWriter, first: tuple[Event, int], rest: Iterator[tuple[Event, int]]
) -> Iterator[Event]:
    """The events, with a ``flush_step`` wherever the source started a new chunk."""
    group = first[1]
    yield _upgraded(first[0])
    for ev, chunk in rest:
        if chunk != group:
            w.flush_step()
            group = chunk
        yield ev


def _upgraded(start: Event) -> Event:
    """MissionStart says the schema its events are written in: today's."""
    if isinstance(start, MissionStart) and start.schema_version != SCHEMA_VERSION:
        return dataclasses.replace(start, schema_version=SCHEMA_VERSION)
    return start


__all__ = ["KILLED", "NothingToRecover", "RecoverReport", "recover"]
