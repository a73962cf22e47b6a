"""The crash-safe recorder: writes dmarl events to a new MCAP file, one chunk per step.

Layout of a recording (docs/recording.md):

- the magic and Header, then the metadata record ``dmarl`` (schema_version, dmarl_version,
  preset, seed, config_json, policy, policy_sha256, agents, created_utc, ...), then the
  attachments (the policy checkpoint). These reach the disk, and the file's name reaches
  its folder, before the first event.
- One chunk per ``flush_step()``: the events of a mission step (their schemas and channels
  are registered inside the chunk that first uses them). ``flush_step`` finishes the chunk,
  flushes the file and fsyncs it, so a killed mission loses at most the step in flight.
- ``close()`` writes the data end (with the CRC of the whole data section), the summary
  (schemas, channels, statistics, chunk/attachment/metadata indexes, with its own CRC) and
  the footer.

Every part of the file is covered by a CRC: each chunk and attachment by its own, the
header, metadata and message indexes by the data-section CRC, the summary by the summary
CRC. The reader (``dmarl.log.stream_reader``) checks all of them.

Imports: mcap (writer), mcap_protobuf (schemas), dmarl.log.events, dmarl.log.schema, dmarl.config,
dmarl.errors.
"""

from __future__ import annotations

import contextlib
import datetime
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO, Literal

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from dmarl.config import DRONE_NAME  # the one rule, also checked when a config is loaded
from dmarl.errors import RecordingError, RecordingExists
from dmarl.log import schema as wire
from dmarl.log.events import (  # the metadata names live with the events (the reader needs no writer)
    METADATA_NAME,
    SCHEMA_VERSION,
    Capture,
    Event,
    MissionStart,
    Step,
    VisitGrid,
)

if not hasattr(Writer, "flush"):  # pragma: no cover - guards an old install
    raise ImportError("dmarl needs mcap >= 1.6 (Writer.flush finishes a chunk on demand)")

DEFAULT_CHUNK_LIMIT = 64 * 1024 * 1024
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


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
        "created_utc": created_utc or utc_now(),
    }


def utc_now() -> str:
    """The current time as ISO 8601 UTC with a Z, to the second; ``SOURCE_DATE_EPOCH``
    (seconds since 1970, the reproducible-builds convention) stands in for the clock, so
    that two runs of the same mission write the same bytes."""
    raw = os.environ.get("SOURCE_DATE_EPOCH")
    if raw is None:
        when = datetime.datetime.now(datetime.UTC)
    else:
        try:
            when = datetime.datetime.fromtimestamp(int(raw), datetime.UTC)
        except (ValueError, OverflowError, OSError):
            raise RecordingError(
                f"bad SOURCE_DATE_EPOCH={raw!r}: expected whole seconds since 1970-01-01 UTC (or unset it)"
            ) from None
    return when.isoformat(timespec="seconds").replace("+00:00", "Z")


def fsync_folder(path: Path) -> None:
    """Make a new or renamed entry of ``path``'s folder durable (POSIX; a no-op elsewhere)."""
    if os.name != "posix":  # pragma: no cover - Windows has no directory fsync
        return
    fd = os.open(path.parent if str(path.parent) else Path("."), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class RecordingWriteError(OSError):
    """An OSError of a recording's own file (its disk full, its device gone): the writer
    raises it in place of the one it met, with the same errno and strerror and the
    recording as its filename, so that a caller tells the recording's failures from any
    other OSError met meanwhile (``dmarl fly`` words only these as the recording's)."""


class RecordingCreateError(RecordingError):
    """A recording's file could not be created; ``errno`` and ``strerror`` are the OSError's
    (``recover`` words its advice by them)."""

    def __init__(self, message: str, errno: int | None, strerror: str | None) -> None:
        super().__init__(message)
        self.errno, self.strerror = errno, strerror


class RecordingWriter:
    """Writes events to a new MCAP recording, one chunk per mission step.

    ``write(event)`` buffers an event in the current chunk; ``flush_step()`` is the crash
    point: it finishes the chunk, writes it, flushes the file and (``fsync=True``) fsyncs
    it, so a SIGKILL or power loss afterwards loses nothing written before. Events must
    come in non-decreasing ``t_ns``. A step larger than ``chunk_limit_bytes`` is split
    into several chunks (the reader then drops a partial trailing step after a crash).
    ``close()`` (or leaving the ``with`` block, also on an exception) writes the summary.

    Refuses to overwrite an existing file unless ``overwrite=True``. An OSError of the file
    (after it was created) is raised as a :class:`RecordingWriteError`.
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
            raise RecordingExists(
                f"{self.path} already exists: choose a new path (recordings are never overwritten)"
            ) from None
        except OSError as e:
            raise RecordingCreateError(
                f"cannot create recording {self.path}: {e.strerror}", e.errno, e.strerror
            ) from None
        try:
            self._mcap = Writer(
                self._file,
                chunk_size=chunk_limit_bytes,
                compression=_COMPRESSION[compression],
                enable_data_crcs=True,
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
            if fsync:
                fsync_folder(self.path)  # the file's name survives a power loss too
        except BaseException as e:
            with contextlib.suppress(OSError):  # what was not written is the error raised
                self._file.close()
            if isinstance(e, OSError):
                raise self._own(e) from e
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
            if not DRONE_NAME.fullmatch(event.drone) or event.drone == wire.PACKAGE:
                raise RecordingError(
                    f"drone name {event.drone!r} cannot prefix a topic: use letters, digits, '_', '-', '.'"
                    f" (and not {wire.PACKAGE!r})"
                )
            self._drones.add(event.drone)
        self._last_t = t
        self._seq = self._seq % 0xFFFFFFFF + 1  # MCAP sequence is u32; it is only a local join key
        try:
            for topic, msg in wire.encode(event):
                cid = self._channels.get(topic)
                if cid is None:
                    cid = self._register(topic, msg)
                data = msg.SerializeToString()
                self._mcap.add_message(  # a chunk that outgrows its limit is written here
                    channel_id=cid, log_time=t, data=data, publish_time=t, sequence=self._seq
                )
        except OSError as e:
            raise self._own(e) from e
        self._events += 1

    @property
    def bytes_on_disk(self) -> int:
        """Size of the file as of the last ``flush_step`` (or creation)."""
        return self._on_disk

    def flush_step(self) -> None:
        """Make everything written so far durable: the crash point, call it after each step."""
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")
        try:
            self._mcap.flush()  # type: ignore[no-untyped-call]  # finishes the chunk, flushes the stream
            if self._fsync:
                os.fsync(self._file.fileno())
            self._on_disk = self._file.tell()
        except OSError as e:
            raise self._own(e) from e

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            try:
                self._mcap.finish()  # type: ignore[no-untyped-call]
                self._sync()
            finally:
                self._file.close()
        except OSError as e:
            raise self._own(e) from e

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add another named metadata record (the ``dmarl`` record is written at creation)."""
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")
        if name == METADATA_NAME:
            raise RecordingError(
                f"the {METADATA_NAME!r} metadata record is written once, when the recording is created"
            )
        try:
            self._mcap.add_metadata(name, dict(_checked_strings(data)))
        except OSError as e:
            raise self._own(e) from e

    def _own(self, e: OSError) -> RecordingWriteError:
        """``e``, an error of this recording's file, as a RecordingWriteError naming it."""
        return RecordingWriteError(e.errno, e.strerror or str(e), str(self.path))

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
    meta.setdefault("created_utc", utc_now())
    return meta
