"""Opens dmarl recordings, finished or not, and reads their events back, typed.

``open_recording(path)`` reads the whole file once through ``dmarl.log.stream_reader`` (every
CRC and record checked) and returns a ``Recording``: its metadata, attachments, channels and
message counts, and the file's verdict (``state``: complete, incomplete or damaged, with the
``problems`` found). ``Recording.events()`` yields the events in file order (= log-time
order); a recording of up to 32 MB keeps them after the first whole pass (they are immutable:
frozen dataclasses, read-only arrays), so a command that checks a recording and then folds it
decodes it once, and later passes see the file as it was read first. When the data section
could not be read to its end (a crash, or damage) it yields the events of every whole chunk
before the stop and drops a trailing partial step: a drone's step (its Step, Capture and
VisitGrid, in any order, the VisitGrid last as the controller writes them) is kept only when
its VisitGrid is there.

A file that is not a dmarl recording at all raises a ``RecordingError`` subclass naming the
file, what was found and what to do.

Imports: dmarl.log.stream_reader, dmarl.log.schema, dmarl.log.events
(names of the metadata records), dmarl.errors.
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

from dmarl.errors import RecordingError
from dmarl.log import schema as wire
from dmarl.log.events import METADATA_NAME, READABLE_SCHEMA_VERSIONS, Capture, Event, Step, VisitGrid
from dmarl.log.stream_reader import MAGIC, FileStream, Verdict, read_magic
from dmarl.words import counted

FIRST_DATA_CRC_VERSION = 2
"""Schema version from which every recording carries a data-section CRC."""


class RecordingNotFound(RecordingError):
    """The recording file does not exist."""


class NotMcapFile(RecordingError):
    """The file does not start with the MCAP magic."""


class TruncatedRecording(RecordingError):
    """The file is empty or ends before any dmarl data."""


class UnsupportedSchemaVersion(RecordingError):
    """The recording's event schema version is not one this dmarl reads."""


class NotDmarlRecording(RecordingError):
    """A valid MCAP file that dmarl did not write."""


class CorruptRecording(RecordingError):
    """A recording damaged before any of its events, or one that changed while being read."""


@dataclass
class _Scan:
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)
    channels: dict[str, str] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    header: bool = False


def _scan(stream: FileStream) -> _Scan:
    scan = _Scan()
    schemas: dict[int, str] = {}
    topics: dict[int, str] = {}
    for _, rec in stream:
        if isinstance(rec, Metadata):
            scan.metadata.setdefault(rec.name, dict(rec.metadata))
        elif isinstance(rec, Attachment):
            scan.attachments.append((rec.name, rec.media_type, bytes(rec.data)))
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            topics[rec.id] = rec.topic
            scan.channels[rec.topic] = schemas.get(rec.schema_id, "")
        elif isinstance(rec, Message):
            topic = topics.get(rec.channel_id, f"<channel {rec.channel_id}>")
            scan.counts[topic] = scan.counts.get(topic, 0) + 1
            scan.start_ns = rec.log_time if scan.start_ns is None else min(scan.start_ns, rec.log_time)
            scan.end_ns = rec.log_time if scan.end_ns is None else max(scan.end_ns, rec.log_time)
        elif isinstance(rec, Header):
            scan.header = True
    return scan


class _TailGuard:
    """Holds back a drone's events until its step is whole (its VisitGrid has come).

    After a stop, events from the first step still missing its VisitGrid on form the partial
    step in flight, and are dropped.
    """

    def __init__(self) -> None:
        self._held: collections.deque[tuple[Event, int]] = collections.deque()
        self._base = 0
        self._open: dict[str, tuple[tuple[int, int], int]] = {}

    def push(self, event: Event, chunk: int) -> list[tuple[Event, int]]:
        pos = self._base + len(self._held)
        self._held.append((event, chunk))
        if isinstance(event, Step | Capture | VisitGrid):
            key = (event.episode, event.step)
            cur = self._open.get(event.drone)
            if isinstance(event, VisitGrid):
                if cur is not None and cur[0] == key:
                    del self._open[event.drone]
            elif cur is None or cur[0] != key:
                self._open[event.drone] = (key, pos)
        keep_from = min((p for _, p in self._open.values()), default=pos + 1)
        out: list[tuple[Event, int]] = []
        while self._held and self._base < keep_from:
            out.append(self._held.popleft())
            self._base += 1
        return out

    def held(self) -> list[tuple[Event, int]]:
        return list(self._held)


EVENT_CACHE_MAX_BYTES = 32 << 20
"""Recordings up to this size keep their decoded events after the first whole pass."""


@dataclass(frozen=True)
class Recording:
    """An opened dmarl recording (see ``open_recording``)."""

    path: Path
    metadata: dict[str, str]
    """The ``dmarl`` metadata record."""
    attachments: list[tuple[str, str, bytes]]
    """(name, media type, data) of each attachment (the policy checkpoint)."""
    state: Verdict
    """complete (closed properly, every check passed), incomplete (cut off: the writer was
    killed) or damaged."""
    problems: tuple[str, ...]
    """What is wrong with the file, one line each (empty when complete)."""
    data_whole: bool
    """The data section was read to its end: no event is missing (True when complete)."""
    channels: dict[str, str]
    """Topic -> schema name of every channel (in the readable part of the file)."""
    message_counts: dict[str, int]
    """Topic -> messages in the readable part."""
    size_bytes: int
    schema_version: int
    readable_bytes: int
    """Bytes up to the end of the last whole, valid record of the data section."""
    start_ns: int | None
    end_ns: int | None
    other_metadata: dict[str, dict[str, str]]
    """Metadata records other than ``dmarl`` (e.g. ``dmarl.recovery``)."""
    damaged_attachments: tuple[str, ...] = ()
    """Attachments left out of ``attachments`` because they fail their CRC."""
    _decoded: list[tuple[Event, ...]] = field(default_factory=list, init=False, repr=False, compare=False)
    """The events of the first whole pass (recordings up to EVENT_CACHE_MAX_BYTES)."""

    @property
    def complete(self) -> bool:
        """Closed properly and every check passed."""
        return self.state == "complete"

    def events(self) -> Iterator[Event]:
        """Every event, typed, in log-time order.

        When the data section was not read to its end: the events of every whole chunk before
        the stop, without a trailing partial step.
        """
        if self._decoded:
            yield from self._decoded[0]
            return
        keep: list[Event] | None = [] if self.size_bytes <= EVENT_CACHE_MAX_BYTES else None
        for ev, _ in EventStream(self):
            if keep is not None:
                keep.append(ev)
            yield ev
        if keep is not None and not self._decoded:  # a pass read to its end, without an error
            self._decoded.append(tuple(keep))


@dataclass
class EventStream:
    """(event, number of the chunk it came in) of a recording, as ``Recording.events``;
    afterwards ``dropped`` counts the events held back as a trailing partial step."""

    rec: Recording
    dropped: int = 0

    def __iter__(self) -> Iterator[tuple[Event, int]]:
        rec = self.rec
        with open(rec.path, "rb") as f:
            stream = FileStream(f, rec.path.stat().st_size)
            guard = _TailGuard()
            for ev, chunk in _decode(stream):
                if rec.data_whole:
                    yield ev, chunk
                else:
                    yield from guard.push(ev, chunk)
            if stream.good_bytes < rec.readable_bytes or stream.data_whole != rec.data_whole:
                raise CorruptRecording(f"{rec.path} changed while it was being read: open it again")
            self.dropped = len(guard.held())


def _decode(stream: FileStream) -> Iterator[tuple[Event, int]]:
    decoder = wire.EventDecoder()
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    for chunk, rec in stream:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
        elif isinstance(rec, Message):
            topic, schema_name = channels.get(rec.channel_id, ("", ""))
            ev = decoder.feed(topic, schema_name, rec.log_time, rec.sequence, rec.data)
            if ev is not None:
                yield ev, chunk


def recording_file(path: Path | str) -> Path:
    """``path`` when it names a file this process can open; otherwise RecordingError (missing,
    a folder or anything else that is not a file, unreadable): what nothing in the file can
    tell, so ``dmarl doctor`` says it in one line, as every command does, not as a report."""
    p = Path(path)
    if not p.exists():
        raise RecordingNotFound(f"recording {p} not found: check the path")
    if not p.is_file():
        raise RecordingError(f"{p} is not a file: give the path of a .mcap recording")
    try:
        with open(p, "rb"):
            pass
    except OSError as e:
        raise RecordingError(f"cannot read {p}: {e.strerror}; check its permissions") from None
    return p


def open_recording(path: Path | str) -> Recording:
    """Open a dmarl recording, finished or not; RecordingError saying what is wrong."""
    p = recording_file(path)
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = read_magic(f)
            if size == 0:
                raise TruncatedRecording(
                    f"{p} is empty (0 bytes): the mission stopped before recording anything"
                )
            if head != MAGIC[: len(head)]:
                raise NotMcapFile(
                    f"{p} is not an MCAP file (it starts with {head!r}, expected {MAGIC!r}): "
                    "give a .mcap recording written by dmarl"
                )
            stream = FileStream(f, size)
            scan = _scan(stream)
    except OSError as e:
        raise RecordingError(f"cannot read {p}: {e.strerror}") from None
    meta = scan.metadata.get(METADATA_NAME)
    if meta is None:
        raise _no_metadata(p, size, stream, scan)
    version = _schema_version(p, meta)
    problems = list(stream.problems)
    if stream.data_whole and stream.data_crc == 0 and version >= FIRST_DATA_CRC_VERSION:
        problems.append("the data section has no CRC (dmarl writes one since schema version 2)")
    state: Verdict = stream.verdict if problems == stream.problems else "damaged"
    return Recording(
        path=p,
        metadata=meta,
        attachments=scan.attachments,
        state=state,
        problems=tuple(problems),
        data_whole=stream.data_whole,
        channels=scan.channels,
        message_counts=scan.counts,
        size_bytes=size,
        schema_version=version,
        readable_bytes=stream.good_bytes,
        start_ns=scan.start_ns,
        end_ns=scan.end_ns,
        other_metadata={k: v for k, v in scan.metadata.items() if k != METADATA_NAME},
        damaged_attachments=tuple(stream.damaged_attachments),
    )


def _no_metadata(p: Path, size: int, stream: FileStream, scan: _Scan) -> RecordingError:
    if stream.problems and not stream.cut:
        if stream.stopped_at is None:  # read to the end, a CRC or the summary wrong
            where, why = "", stream.problems[0]
        else:
            where, why = f" at byte {stream.stopped_at} (of {counted(size, 'byte')})", stream.stop_reason
        return CorruptRecording(
            f"{p} is damaged{where}, before its dmarl metadata ({why}): nothing before the damage "
            "holds dmarl data, so there is nothing to read or recover; use another copy of the "
            "recording, or fly the mission again"
        )
    if not scan.header or not (scan.metadata or scan.channels or scan.attachments):
        return TruncatedRecording(
            f"{p} ends after {counted(size, 'byte')}, {_cut_inside(size, stream, scan)}, before any "
            "dmarl data (no metadata, no messages): the mission stopped at once; there is nothing to "
            "read or recover"
        )
    topics = ", ".join(sorted(scan.channels)) or "none"
    return NotDmarlRecording(
        f"{p} is an MCAP file but not a dmarl recording (no '{METADATA_NAME}' metadata record; "
        f"topics: {topics}): open it with Foxglove instead"
    )


def _cut_inside(size: int, stream: FileStream, scan: _Scan) -> str:
    """Where a file cut before any dmarl data ends, in words."""
    if size < len(MAGIC):
        return "inside the MCAP magic"
    at = stream.stopped_at if stream.stopped_at is not None else stream.good_bytes
    if not scan.header:
        return "inside its first record" if at < size else "right after the MCAP magic"
    return f"inside the record at byte {at}" if at < size else "right after its header"


def _schema_version(p: Path, meta: dict[str, str]) -> int:
    raw = meta.get("schema_version", "")
    readable = ", ".join(map(str, READABLE_SCHEMA_VERSIONS))
    if not raw.isdigit():
        raise UnsupportedSchemaVersion(
            f"{p} has schema_version {raw!r} in its metadata, expected a number (this dmarl reads {readable})"
        )
    version = int(raw)
    if version not in READABLE_SCHEMA_VERSIONS:
        advice = "upgrade dmarl" if version > max(READABLE_SCHEMA_VERSIONS) else "read it with an older dmarl"
        raise UnsupportedSchemaVersion(
            f"{p} was written with event schema version {version}; this dmarl reads version"
            f" {readable}: {advice}"
        )
    return version


__all__ = [
    "CorruptRecording",
    "EventStream",
    "NotDmarlRecording",
    "NotMcapFile",
    "Recording",
    "RecordingNotFound",
    "TruncatedRecording",
    "UnsupportedSchemaVersion",
    "open_recording",
]
