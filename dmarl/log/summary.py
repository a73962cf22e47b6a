"""What ``dmarl inspect`` shows of a recording: counts, drones, duration, status, size.

Counted from the events the reader yields (so a cut-off file's partial step is not counted).
Imports: dmarl.log (reader, schema, events).
"""

from __future__ import annotations

import collections
from typing import Any

from dmarl.log import schema as wire
from dmarl.log.events import EpisodeEnd, EpisodeStart, Fault, MissionEnd
from dmarl.log.reader import Recording


def summarize(rec: Recording) -> dict[str, Any]:
    """Counts, drones, duration, status and size of a recording."""
    status: str | None = None
    stopped: list[dict[str, Any]] = []
    channels: collections.Counter[str] = collections.Counter()
    start = end = None
    for ev in rec.events():
        for t in wire.topics_of(ev):
            channels[t] += 1
        start = ev.t_ns if start is None else start
        end = ev.t_ns
        if isinstance(ev, MissionEnd):
            status = ev.status
        elif isinstance(ev, EpisodeEnd) and ev.reason:
            stopped.append({"episode": ev.episode, "reason": ev.reason, "steps": sum(ev.lengths)})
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
        "state": rec.state,
        "problems": list(rec.problems),
        "status": status,
        "stopped_episodes": stopped,
        "schema_version": rec.schema_version,
        "dmarl_version": rec.metadata.get("dmarl_version", ""),
        "preset": rec.metadata.get("preset", ""),
        "seed": _seed(rec.metadata.get("seed", "")),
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


def _seed(raw: str) -> int | None:
    """The mission seed as a number (metadata holds text; ``evaluate --json`` gives a number
    too), or None when the recording holds none a mission could have been flown with."""
    return int(raw) if raw.isascii() and raw.isdigit() else None


__all__ = ["summarize"]
