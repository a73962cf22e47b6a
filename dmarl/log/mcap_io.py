"""The recording I/O of dmarl under one name (kept for importers; the code lives in modules
split the way mcap's own package is):

- ``dmarl.log.writer``: the crash-safe recorder (``RecordingWriter``, ``metadata_for``);
- ``dmarl.log.stream_reader``: streams and checks the records of a file (every CRC), gives its
  verdict (complete, incomplete, damaged);
- ``dmarl.log.reader``: ``open_recording``, ``Recording`` and its typed events, the errors;
- ``dmarl.log.closing``: the EpisodeEnd and MissionEnd a stopped mission's events imply;
- ``dmarl.log.recover``: a complete recording from a crashed, stopped or damaged one;
- ``dmarl.log.summary``: what ``dmarl inspect`` shows.

Only these modules of dmarl import ``mcap`` and ``mcap_protobuf``.
Imports: dmarl.log.
"""

from __future__ import annotations

from dmarl.log.reader import (
    CorruptRecording,
    NotDmarlRecording,
    NotMcapFile,
    Recording,
    RecordingNotFound,
    TruncatedRecording,
    UnsupportedSchemaVersion,
    open_recording,
)
from dmarl.log.recover import NothingToRecover, RecoverReport, recover
from dmarl.log.stream_reader import MAGIC
from dmarl.log.summary import summarize
from dmarl.log.writer import (
    METADATA_KEYS,
    METADATA_NAME,
    RECOVERY_METADATA_NAME,
    RecordingWriter,
    metadata_for,
)

__all__ = [
    "MAGIC",
    "METADATA_KEYS",
    "METADATA_NAME",
    "RECOVERY_METADATA_NAME",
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
]
