"""dmarl.log: the mission events and their MCAP recordings.

``dmarl.log.events`` defines the events once, on the field machinery of ``dmarl.log.fields``
(cheap to import: numpy only);
``dmarl.log.schema`` derives their protobuf wire form; ``writer``, ``stream_reader``,
``reader``, ``recover`` and ``summary`` write, check, read and recover recordings (the only
mcap importers; ``dmarl.log.mcap_io`` names them all); ``closing`` derives the end of a
stopped mission. The I/O names re-exported here are imported lazily, so
``from dmarl.log import Step`` does not load mcap or protobuf.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dmarl.log.events import (
    EVENT_TYPES,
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
    event_from_dict,
    event_to_dict,
    topic_of,
)

if TYPE_CHECKING:
    from dmarl.log.mcap_io import (
        CorruptRecording,
        NotDmarlRecording,
        NothingToRecover,
        NotMcapFile,
        Recording,
        RecordingNotFound,
        RecordingWriter,
        RecoverReport,
        TruncatedRecording,
        UnsupportedSchemaVersion,
        metadata_for,
        open_recording,
        recover,
        summarize,
    )

_LAZY = frozenset(
    {
        "CorruptRecording",
        "NotDmarlRecording",
        "NotMcapFile",
        "NothingToRecover",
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
    }
)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from dmarl.log import mcap_io

        return getattr(mcap_io, name)
    raise AttributeError(f"module 'dmarl.log' has no attribute {name!r}")


__all__ = [
    "EVENT_TYPES",
    "READABLE_SCHEMA_VERSIONS",
    "SCHEMA_VERSION",
    "Capture",
    "CorruptRecording",
    "EpisodeEnd",
    "EpisodeStart",
    "Event",
    "Fault",
    "MissionEnd",
    "MissionStart",
    "NotDmarlRecording",
    "NotMcapFile",
    "NothingToRecover",
    "Recording",
    "RecordingNotFound",
    "RecordingWriter",
    "RecoverReport",
    "Step",
    "TruncatedRecording",
    "UnsupportedSchemaVersion",
    "VisitGrid",
    "event_from_dict",
    "event_to_dict",
    "metadata_for",
    "open_recording",
    "recover",
    "summarize",
    "topic_of",
]
