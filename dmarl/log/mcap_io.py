"""Crash-safe MCAP recorder, reader and recovery for dmarl recordings.

The only module that imports ``mcap`` and ``mcap_protobuf``. Events go in and come out
typed (``dmarl.log.events``); their wire form is ``dmarl.log.schema``. Layout of a
recording (see docs/recording.md):

- Header, then the metadata record ``dmarl`` (schema_version, dmarl_version, preset, seed,
  config_json, policy, policy_sha256, created_utc, ...), then the attachments (the policy
  checkpoint). These reach the disk before the first event.
- One chunk per ``flush_step()``: the events of a mission step (their schemas and channels
  are registered inside the chunk that first uses them). ``flush_step`` finishes the
  chunk, flushes the file and fsyncs it, so a killed mission loses at most the step in
  flight.
- ``close()`` writes the summary (schemas, channels, statistics, chunk/attachment/metadata
  indexes) and the footer.

A file without a summary (a crash) is read by streaming its records and stopping at the
first incomplete or damaged one (every chunk's CRC is checked), then dropping a trailing
partial step. ``recover`` writes a complete file from what a crashed one holds.

Imports: mcap, mcap_protobuf, dmarl.log.events, dmarl.log.schema, dmarl.errors.
"""

from __future__ import annotations

import collections
import datetime
import io
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, BinaryIO, Literal, cast

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from dmarl.errors import RecordingError
from dmarl.log import schema as wire
from dmarl.log.events import (
    READABLE_SCHEMA_VERSIONS,
    SCHEMA_VERSION,
    Capture,
    EpisodeEnd,
    EpisodeStart,
    Event,
    Fault,
    MissionEnd,
    MissionStart,
    Step,
    VisitGrid,
)

if not hasattr(Writer, "flush"):  # pragma: no cover - guards an old install
    raise ImportError("dmarl needs mcap >= 1.6 (Writer.flush finishes a chunk on demand)")

MAGIC = b"\x89MCAP0\r\n"
METADATA_NAME = "dmarl"
"""Name of the metadata record every dmarl recording starts with."""
RECOVERY_METADATA_NAME = "dmarl.recovery"
"""Metadata record ``recover`` adds (source, bytes lost, events dropped)."""
METADATA_KEYS = (
    "schema_version",
    "dmarl_version",
    "preset",
    "seed",
    "config_json",
    "policy",
    "policy_sha256",
    "agents",
    "created_utc",
)
"""Keys of the ``dmarl`` metadata record written by ``metadata_for``."""
DEFAULT_CHUNK_LIMIT = 64 * 1024 * 1024
_DRONE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


# ----------------------------------------------------------------------------- errors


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
    """A finished recording whose records do not decode."""


# ----------------------------------------------------------------------------- writer


def metadata_for(start: MissionStart, created_utc: str | None = None) -> dict[str, str]:
    """The ``dmarl`` metadata record of a mission, from its MissionStart event."""
    return {
        "schema_version": str(start.schema_version),
        "dmarl_version": start.dmarl_version,
        "preset": start.preset,
        "seed": str(start.seed),
        "config_json": start.config_json,
        "policy": start.policy,
        "policy_sha256": start.policy_sha256,
        "agents": ",".join(start.agents),
        "created_utc": created_utc or _utc_now(),
    }


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


class RecordingWriter:
    """Writes events to a new MCAP recording, one chunk per mission step.

    ``write(event)`` buffers an event in the current chunk; ``flush_step()`` is the crash
    point: it finishes the chunk, writes it, flushes the file and (``fsync=True``) fsyncs
    it, so a SIGKILL or power loss afterwards loses nothing written before. Events must
    come in non-decreasing ``t_ns``. A step larger than ``chunk_limit_bytes`` is split
    into several chunks (the reader then drops a partial trailing step after a crash).
    ``close()`` (or leaving the ``with`` block, also on an exception) writes the summary.

    Refuses to overwrite an existing file unless ``overwrite=True``.
    """

    def __init__(
        self,
        path: Path | str,
        metadata: Mapping[str, str],
        attachments: Sequence[tuple[str, str, bytes]] = (),
        *,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        fsync: bool = True,
        overwrite: bool = False,
        chunk_limit_bytes: int = DEFAULT_CHUNK_LIMIT,
        extra_metadata: Mapping[str, Mapping[str, str]] | None = None,
    ) -> None:
        self.path = Path(path)
        meta = _checked_metadata(metadata)
        self._fsync = fsync
        self._closed = False
        self._last_t = 0
        self._seq = 0
        self._events = 0
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._drones: set[str] = set()
        self._on_disk = 0
        try:
            self._file: BinaryIO = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise RecordingError(
                f"{self.path} already exists: choose a new path (recordings are never overwritten)"
            ) from None
        except OSError as e:
            raise RecordingError(f"cannot create recording {self.path}: {e.strerror}") from None
        try:
            self._mcap = Writer(
                self._file, chunk_size=chunk_limit_bytes, compression=_COMPRESSION[compression]
            )
            library = f"dmarl/{meta.get('dmarl_version', '?')} {LIBRARY_IDENTIFIER}"
            self._mcap.start(profile="", library=library)
            self._mcap.add_metadata(METADATA_NAME, meta)
            for name, records in (extra_metadata or {}).items():
                self._mcap.add_metadata(name, _checked_strings(records))
            for name, media_type, data in attachments:
                self._mcap.add_attachment(
                    create_time=0, log_time=0, name=name, media_type=media_type, data=data
                )
            self._sync()
        except BaseException:
            self._file.close()
            raise

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def events_written(self) -> int:
        return self._events

    def write(self, event: Event) -> None:
        """Add one event to the step in progress (nothing is durable until ``flush_step``)."""
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed: cannot write {type(event).__name__}")
        t = event.t_ns
        if t < self._last_t:
            raise RecordingError(
                f"{type(event).__name__} at t_ns={t} is earlier than the previous event"
                f" (t_ns={self._last_t}): events must be written in log-time order"
            )
        if isinstance(event, Capture | Step | VisitGrid) and event.drone not in self._drones:
            if not _DRONE_NAME.fullmatch(event.drone) or event.drone == wire.PACKAGE:
                raise RecordingError(
                    f"drone name {event.drone!r} cannot prefix a topic: use letters, digits, '_', '-', '.'"
                    f" (and not {wire.PACKAGE!r})"
                )
            self._drones.add(event.drone)
        self._last_t = t
        self._seq = self._seq % 0xFFFFFFFF + 1  # MCAP sequence is u32; it is only a local join key
        for topic, msg in wire.encode(event):
            cid = self._channels.get(topic)
            if cid is None:
                cid = self._register(topic, msg)
            self._mcap.add_message(
                channel_id=cid, log_time=t, data=msg.SerializeToString(), publish_time=t, sequence=self._seq
            )
        self._events += 1

    @property
    def bytes_on_disk(self) -> int:
        """Size of the file as of the last ``flush_step`` (or creation)."""
        return self._on_disk

    def flush_step(self) -> None:
        """Make everything written so far durable: the crash point, call it after each step."""
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")
        self._mcap.flush()  # type: ignore[no-untyped-call]  # finishes the chunk, flushes the stream
        if self._fsync:
            os.fsync(self._file.fileno())
        self._on_disk = self._file.tell()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()  # type: ignore[no-untyped-call]
            self._sync()
        finally:
            self._file.close()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add another named metadata record (the ``dmarl`` record is written at creation)."""
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")
        if name == METADATA_NAME:
            raise RecordingError(
                f"the {METADATA_NAME!r} metadata record is written once, when the recording is created"
            )
        self._mcap.add_metadata(name, dict(_checked_strings(data)))

    def _register(self, topic: str, msg: Any) -> int:
        name = type(msg).DESCRIPTOR.full_name
        sid = self._schemas.get(name)
        if sid is None:
            data = build_file_descriptor_set(type(msg)).SerializeToString()
            sid = self._schemas[name] = self._mcap.register_schema(name, SchemaEncoding.Protobuf, data)
        cid: int = self._mcap.register_channel(topic, MessageEncoding.Protobuf, sid)
        self._channels[topic] = cid
        return cid

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())
        self._on_disk = self._file.tell()


def _checked_strings(data: Mapping[str, str]) -> dict[str, str]:
    out = dict(data)
    for k, v in out.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise RecordingError(f"recording metadata must map strings to strings; got {k!r}: {v!r}")
    return out


def _checked_metadata(metadata: Mapping[str, str]) -> dict[str, str]:
    meta = _checked_strings(metadata)
    version = meta.setdefault("schema_version", str(SCHEMA_VERSION))
    if version != str(SCHEMA_VERSION):
        raise RecordingError(
            f"metadata schema_version {version!r} does not match the events this dmarl writes"
            f" ({SCHEMA_VERSION})"
        )
    meta.setdefault("created_utc", _utc_now())
    return meta


# ----------------------------------------------------------------------------- low-level reading


class _Truncated(Exception):
    """The file ends inside a record."""


class _ExactReader(io.BufferedIOBase):
    """A file view whose reads return exactly what is asked, or raise _Truncated.

    mcap's stream reader takes a short read for data; with this it stops cleanly at the
    record a crash cut off (and never allocates a bogus huge length).
    """

    def __init__(self, f: BinaryIO, size: int) -> None:
        self._f = f
        self._size = size

    def readable(self) -> bool:
        return True

    def read(self, n: int | None = -1) -> bytes:
        if n is None or n < 0:
            return self._f.read()
        pos = self._f.tell()
        if pos + n > self._size:
            raise _Truncated(pos)
        data = self._f.read(n)
        if len(data) != n:  # pragma: no cover - the file shrank while being read
            raise _Truncated(pos)
        return data

    def tell(self) -> int:
        return self._f.tell()


@dataclass
class _Records:
    """Records of a recording's data section in file order, chunks opened.

    Iterating yields (chunk number, record); afterwards ``error`` says why it stopped early
    (None at the data end) and ``good_bytes`` is where the last whole record ended.
    """

    f: BinaryIO
    size: int
    error: str | None = None
    good_bytes: int = 0

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        self.f.seek(0)
        reader = _ExactReader(self.f, self.size)
        chunk_no = 0
        try:
            stream = StreamReader(cast(IO[bytes], reader), emit_chunks=True, validate_crcs=True)
            for rec in stream.records:
                if isinstance(rec, Chunk):
                    inner = breakup_chunk(rec, validate_crc=True)
                    chunk_no += 1
                    self.good_bytes = reader.tell()
                    for r in inner:
                        yield chunk_no, r
                    continue
                self.good_bytes = reader.tell()
                if isinstance(rec, DataEnd | Footer):
                    return
                yield chunk_no, rec
            self.error = "no data-end record"  # pragma: no cover - a footer without data end
        except _Truncated as e:
            at = e.args[0]
            self.error = (
                f"the file ends after its last whole record (byte {at}), without a summary"
                if at == self.good_bytes
                else f"the file ends inside a record that starts at byte {self.good_bytes}"
            )
        except Exception as e:  # mcap, zstd, lz4 and struct raise many kinds on damaged bytes
            self.error = f"damaged record after byte {self.good_bytes}: {type(e).__name__}: {e}"


@dataclass
class _Scan:
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)
    channels: dict[str, str] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    header: bool = False
    good_bytes: int = 0
    complete: bool = False


def _read_summary(f: BinaryIO, size: int) -> _Scan | None:
    """What the summary and indexes of a finished file say; None without a usable summary."""
    if size < 2 * len(MAGIC) + 29:
        return None
    f.seek(size - len(MAGIC))
    if f.read(len(MAGIC)) != MAGIC:
        return None
    try:
        f.seek(0)
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            return None
        scan = _Scan(header=True, good_bytes=size, complete=True)
        for m in reader.iter_metadata():
            scan.metadata[m.name] = dict(m.metadata)
        scan.attachments = [(a.name, a.media_type, bytes(a.data)) for a in reader.iter_attachments()]
        schemas = {i: s.name for i, s in summary.schemas.items()}
        stats = summary.statistics
        for cid, ch in summary.channels.items():
            scan.channels[ch.topic] = schemas.get(ch.schema_id, "")
            scan.counts[ch.topic] = stats.channel_message_counts.get(cid, 0) if stats else 0
        if stats is not None and stats.message_count:
            scan.start_ns, scan.end_ns = stats.message_start_time, stats.message_end_time
        return scan
    except Exception:  # a damaged summary: read the file as if it had none
        return None


def _scan_stream(f: BinaryIO, size: int) -> _Scan:
    """Everything readable in a file without a summary, up to the first incomplete record."""
    scan = _Scan()
    recs = _Records(f, size)
    schemas: dict[int, str] = {}
    topics: dict[int, str] = {}
    for _, rec in recs:
        if isinstance(rec, Metadata):
            scan.metadata[rec.name] = dict(rec.metadata)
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
    scan.good_bytes = recs.good_bytes
    return scan


# ----------------------------------------------------------------------------- events


class _TailGuard:
    """Holds back events while a drone's latest step or picture still waits for its pair.

    A Step with picture=True and the Capture of the same (drone, episode, step > 0) are a
    pair, written in either order within one flush. After a crash, events from the first
    still-unpaired one on form the partial step in flight, and are dropped.
    """

    def __init__(self) -> None:
        self._held: collections.deque[tuple[Event, int]] = collections.deque()
        self._base = 0
        self._open: dict[str, tuple[tuple[int, int], type, int]] = {}

    def push(self, event: Event, chunk: int) -> list[tuple[Event, int]]:
        pos = self._base + len(self._held)
        self._held.append((event, chunk))
        if isinstance(event, Step | Capture):
            key = (event.episode, event.step)
            cur = self._open.pop(event.drone, None)
            matched = cur is not None and cur[0] == key and cur[1] is not type(event)
            waits = event.picture if isinstance(event, Step) else event.step > 0
            if waits and not matched:
                self._open[event.drone] = (key, type(event), pos)
        keep_from = min((p for _, _, p in self._open.values()), default=pos + 1)
        out: list[tuple[Event, int]] = []
        while self._held and self._base < keep_from:
            out.append(self._held.popleft())
            self._base += 1
        return out

    def held(self) -> list[tuple[Event, int]]:
        return list(self._held)


@dataclass
class _EventStream:
    """(event, chunk number) of a recording in file order (= log-time order).

    ``salvage``: stop quietly at the first unreadable record and drop a trailing partial
    step (used for files without a summary and by ``recover``); otherwise an unreadable
    record raises CorruptRecording. After iterating, ``dropped`` counts the events held
    back and ``stopped`` says why reading ended early.
    """

    path: Path
    salvage: bool
    dropped: int = 0
    stopped: str | None = None
    good_bytes: int = 0

    def __iter__(self) -> Iterator[tuple[Event, int]]:
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            recs = _Records(f, size)
            decoder = wire.EventDecoder()
            guard = _TailGuard()
            schemas: dict[int, str] = {}
            channels: dict[int, tuple[str, str]] = {}
            for chunk, rec in recs:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                elif isinstance(rec, Message):
                    topic, schema_name = channels.get(rec.channel_id, ("", ""))
                    ev = decoder.feed(topic, schema_name, rec.log_time, rec.sequence, rec.data)
                    if ev is None:
                        continue
                    if self.salvage:
                        yield from guard.push(ev, chunk)
                    else:  # a finished recording: nothing to hold back
                        yield ev, chunk
            self.stopped, self.good_bytes = recs.error, recs.good_bytes
            if self.stopped is not None and not self.salvage:
                raise CorruptRecording(
                    f"{self.path} is damaged ({self.stopped}): run `dmarl recover` to keep what precedes it"
                )
            if self.salvage and (self.stopped is not None or not _has_footer(f, size)):
                self.dropped = len(guard.held())
            else:
                yield from guard.held()


def _has_footer(f: BinaryIO, size: int) -> bool:
    if size < len(MAGIC):
        return False
    f.seek(size - len(MAGIC))
    return f.read(len(MAGIC)) == MAGIC


@dataclass(frozen=True)
class Recording:
    """An opened dmarl recording (see ``open_recording``)."""

    path: Path
    metadata: dict[str, str]
    """The ``dmarl`` metadata record."""
    attachments: list[tuple[str, str, bytes]]
    """(name, media type, data) of each attachment (the policy checkpoint)."""
    complete: bool
    """The file was closed properly (it has its summary); False after a crash."""
    channels: dict[str, str]
    """Topic -> schema name of every channel (in the readable part of a crashed file)."""
    message_counts: dict[str, int]
    """Topic -> messages (from the statistics, or counted in the readable part)."""
    size_bytes: int
    schema_version: int
    readable_bytes: int
    """Bytes up to the end of the last whole record (= size_bytes when complete)."""
    start_ns: int | None
    end_ns: int | None
    other_metadata: dict[str, dict[str, str]]
    """Metadata records other than ``dmarl`` (e.g. ``dmarl.recovery``)."""

    def events(self) -> Iterator[Event]:
        """Every event, typed, in log-time order.

        For a crashed file: the events of every whole chunk, without a trailing partial step.
        """
        for ev, _ in _EventStream(self.path, salvage=not self.complete):
            yield ev


def open_recording(path: Path | str) -> Recording:
    """Open a dmarl recording, finished or crashed; RecordingError saying what is wrong."""
    p = Path(path)
    if not p.exists():
        raise RecordingNotFound(f"recording {p} not found: check the path")
    if not p.is_file():
        raise RecordingError(f"{p} is not a file: give the path of a .mcap recording")
    size = p.stat().st_size
    try:
        with open(p, "rb") as f:
            head = f.read(len(MAGIC))
            if size == 0:
                raise TruncatedRecording(
                    f"{p} is empty (0 bytes): the mission stopped before recording anything"
                )
            if head != MAGIC[: len(head)]:
                raise NotMcapFile(
                    f"{p} is not an MCAP file (it starts with {head!r}, expected {MAGIC!r}): "
                    "give a .mcap recording written by dmarl"
                )
            scan = _read_summary(f, size) or _scan_stream(f, size)
    except OSError as e:
        raise RecordingError(f"cannot read {p}: {e.strerror}") from None
    meta = scan.metadata.get(METADATA_NAME)
    if meta is None:
        if not scan.header or not (scan.metadata or scan.channels or scan.attachments):
            raise TruncatedRecording(
                f"{p} ends after {scan.good_bytes} of {size} bytes, before any dmarl data "
                "(no metadata, no messages): the mission stopped at once; there is nothing to read or recover"
            )
        topics = ", ".join(sorted(scan.channels)) or "none"
        raise NotDmarlRecording(
            f"{p} is an MCAP file but not a dmarl recording (no '{METADATA_NAME}' metadata record; "
            f"topics: {topics}): open it with Foxglove instead"
        )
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
    return Recording(
        path=p,
        metadata=meta,
        attachments=scan.attachments,
        complete=scan.complete,
        channels=scan.channels,
        message_counts=scan.counts,
        size_bytes=size,
        schema_version=version,
        readable_bytes=scan.good_bytes,
        start_ns=scan.start_ns,
        end_ns=scan.end_ns,
        other_metadata={k: v for k, v in scan.metadata.items() if k != METADATA_NAME},
    )


# ----------------------------------------------------------------------------- recover


@dataclass(frozen=True)
class RecoverReport:
    """What ``recover`` kept and dropped."""

    src: Path
    dst: Path
    source_complete: bool
    """The source already had its summary (it is copied through all the same)."""
    events: int
    """Events written to dst (including an added MissionEnd)."""
    steps: int
    captures: int
    episodes: int
    """Completed episodes (EpisodeEnd events)."""
    dropped_partial: bool
    """A trailing partial step was dropped."""
    dropped_events: int
    lost_bytes: int
    """Bytes of src after its last whole record (the chunk in flight at the crash)."""
    mission_end_added: bool
    """src had no MissionEnd, so one with status 'interrupted' was appended."""


def recover(src: Path | str, dst: Path | str, *, overwrite: bool = False) -> RecoverReport:
    """Write a complete recording at ``dst`` from what ``src`` (crashed or not) holds.

    Keeps the metadata, attachments and every event of the whole steps, drops a trailing
    partial step, appends ``MissionEnd(status="interrupted")`` when there is none, and adds
    a ``dmarl.recovery`` metadata record. ``src`` is only read. ``dst`` appears only once
    complete (it is written beside it and renamed).
    """
    rec = open_recording(src)
    out = Path(dst)
    if out.exists() and out.resolve() == rec.path.resolve():
        raise RecordingError(f"recover writes a new file: give a destination other than {rec.path}")
    if out.exists() and not overwrite:
        raise RecordingError(f"{out} already exists: choose a new path or pass overwrite")
    part = out.with_name(out.name + ".part")
    stream = _EventStream(rec.path, salvage=True)
    counts: collections.Counter[type] = collections.Counter()
    last: Event | None = None
    try:
        with RecordingWriter(
            part,
            rec.metadata,
            rec.attachments,
            fsync=False,
            overwrite=True,
            extra_metadata={k: v for k, v in rec.other_metadata.items() if k != RECOVERY_METADATA_NAME},
        ) as w:
            group = None
            for ev, chunk in stream:
                if group is not None and chunk != group:
                    w.flush_step()
                group = chunk
                w.write(ev)
                counts[type(ev)] += 1
                last = ev
            added = not isinstance(last, MissionEnd)
            w.add_metadata(
                RECOVERY_METADATA_NAME,
                {
                    "source": rec.path.name,
                    "source_complete": str(rec.complete).lower(),
                    "source_bytes": str(rec.size_bytes),
                    "lost_bytes": str(rec.size_bytes - stream.good_bytes if stream.stopped else 0),
                    "dropped_events": str(stream.dropped),
                    "mission_end_added": str(added).lower(),
                    "recovered_utc": _utc_now(),
                },
            )
            if added:
                w.write(
                    MissionEnd(
                        t_ns=last.t_ns if last is not None else 0,
                        status="interrupted",
                        episodes=counts[EpisodeEnd],
                        steps=counts[Step],
                        pictures=counts[Capture],
                    )
                )
            w.flush_step()
        os.replace(part, out)
    finally:
        part.unlink(missing_ok=True)
    return RecoverReport(
        src=rec.path,
        dst=out,
        source_complete=rec.complete,
        events=sum(counts.values()) + int(added),
        steps=counts[Step],
        captures=counts[Capture],
        episodes=counts[EpisodeEnd],
        dropped_partial=stream.dropped > 0,
        dropped_events=stream.dropped,
        lost_bytes=rec.size_bytes - stream.good_bytes if stream.stopped else 0,
        mission_end_added=added,
    )


# ----------------------------------------------------------------------------- summarize


def summarize(rec: Recording) -> dict[str, Any]:
    """What ``dmarl inspect`` shows: counts, drones, duration, status, size."""
    status: str | None = None
    start, end = rec.start_ns, rec.end_ns
    channels: dict[str, int]
    if rec.complete:
        channels = dict(rec.message_counts)
        for ev in _events_on(rec, (MissionEnd.topic,)):
            status = ev.status if isinstance(ev, MissionEnd) else status
    else:
        channels = collections.Counter()
        start = end = None
        for ev in rec.events():
            for t in wire.topics_of(ev):
                channels[t] += 1
            start = ev.t_ns if start is None else start
            end = ev.t_ns
            if isinstance(ev, MissionEnd):
                status = ev.status
    per: collections.Counter[str] = collections.Counter()
    drones: set[str] = set()
    for topic, n in channels.items():
        parsed = wire.split_topic(topic)
        if parsed is not None and parsed[1] in wire.DRONE_TOPIC_SCHEMAS:
            drones.add(parsed[0])
            per[parsed[1]] += n
    return {
        "path": str(rec.path),
        "complete": rec.complete,
        "status": status,
        "schema_version": rec.schema_version,
        "dmarl_version": rec.metadata.get("dmarl_version", ""),
        "preset": rec.metadata.get("preset", ""),
        "seed": rec.metadata.get("seed", ""),
        "created_utc": rec.metadata.get("created_utc", ""),
        "drones": sorted(drones),
        "episodes": channels.get(EpisodeStart.topic, 0),
        "episodes_completed": channels.get(EpisodeEnd.topic, 0),
        "steps": per["step"],
        "pictures": per["features"],
        "faults": channels.get(Fault.topic, 0),
        "channels": dict(sorted(channels.items())),
        "duration_s": (end - start) / 1e9 if start is not None and end is not None else 0.0,
        "size_bytes": rec.size_bytes,
        "attachments": [name for name, _, _ in rec.attachments],
    }


def _events_on(rec: Recording, topics: Sequence[str]) -> Iterator[Event]:
    """Events of some global topics of a finished recording, read through its index."""
    with open(rec.path, "rb") as f:
        reader = make_reader(f)
        dec = wire.EventDecoder()
        for sch, ch, msg in reader.iter_messages(topics=list(topics)):
            ev = dec.feed(ch.topic, sch.name if sch else "", msg.log_time, msg.sequence, msg.data)
            if ev is not None:
                yield ev


__all__ = [
    "METADATA_KEYS",
    "METADATA_NAME",
    "RECOVERY_METADATA_NAME",
    "CorruptRecording",
    "NotDmarlRecording",
    "NotMcapFile",
    "Recording",
    "RecordingNotFound",
    "RecordingWriter",
    "RecoverReport",
    "TruncatedRecording",
    "UnsupportedSchemaVersion",
    "metadata_for",
    "open_recording",
    "recover",
    "summarize",
]
