"""The recording I/O of dmarl under one name (kept for importers; the code lives in modules
split the way mcap's own package is):

- ``dmarl.log.writer``: the crash-safe recorder (``RecordingWriter``, ``RecordingWriteError``,
  ``metadata_for``);
- ``dmarl.log.stream_reader``: streams and checks the records of a file (every CRC), gives its
  verdict (complete, incomplete, damaged);
- ``dmarl.log.reader``: ``open_recording``, ``recording_file`` (that a file opens at all),
  ``Recording`` and its typed events, the errors;
- ``dmarl.log.closing``: the EpisodeEnd and MissionEnd a stopped mission's events imply;
- ``dmarl.log.recover``: a complete recording from a crashed, stopped or damaged one;
- ``dmarl.log.summary``: what ``dmarl inspect`` shows.

Only these modules of dmarl import ``mcap`` and ``mcap_protobuf``; this one imports each
of them when one of its names is first used.
Imports: dmarl.log (lazily).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from dmarl.log.events import METADATA_KEYS, METADATA_NAME, RECOVERY_METADATA_NAME

if TYPE_CHECKING:
    from dmarl.log.reader import (
        CorruptRecording,
        NotDmarlRecording,
        NotMcapFile,
        Recording,
        RecordingNotFound,
        TruncatedRecording,
        UnsupportedSchemaVersion,
        open_recording,
        recording_file,
    )
    from dmarl.log.recover import NothingToRecover, RecoverReport, part_path, recover
    from dmarl.log.stream_reader import MAGIC
    from dmarl.log.summary import summarize
    from dmarl.log.writer import RecordingWriteError, RecordingWriter, metadata_for

_HOME = {
    "CorruptRecording": "reader",
    "NotDmarlRecording": "reader",
    "NotMcapFile": "reader",
    "Recording": "reader",
    "RecordingNotFound": "reader",
    "TruncatedRecording": "reader",
    "UnsupportedSchemaVersion": "reader",
    "open_recording": "reader",
    "recording_file": "reader",
    "NothingToRecover": "recover",
    "RecoverReport": "recover",
    "part_path": "recover",
    "recover": "recover",
    "MAGIC": "stream_reader",
    "summarize": "summary",
    "RecordingWriter": "writer",
    "RecordingWriteError": "writer",
    "metadata_for": "writer",
}
"""Name -> the module of dmarl.log it lives in, imported on first use: a command that only
reads a recording does not load the writer (mcap's writer reads its package metadata on
import: 20 ms of `dmarl replay --verify`), nor recover and summary."""


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'dmarl.log.mcap_io' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"dmarl.log.{home}"), name)
    globals()[name] = value
    return value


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
    "RecordingWriteError",
    "RecordingWriter",
    "RecoverReport",
    "TruncatedRecording",
    "UnsupportedSchemaVersion",
    "metadata_for",
    "open_recording",
    "part_path",
    "recording_file",
    "recover",
    "summarize",
]
