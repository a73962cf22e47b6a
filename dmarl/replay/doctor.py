"""`dmarl doctor`: validate a recording's structure and list every problem found.

Checks, each reported under its name:

- ``file``: the file opens as a dmarl recording, was closed properly, and passes every check
  of ``dmarl.log.stream_reader`` (each chunk's and attachment's CRC, the data-section CRC,
  the summary CRC, record lengths, nothing after the end); every record decodes.
- ``metadata``: the ``dmarl`` metadata record has every key a recording needs to explain
  itself, its config parses, and the MissionStart event agrees with it; a policy with a
  checkpoint hash has the checkpoint attached, with that hash.
- ``schemas``: every channel has a schema, and it is the one dmarl writes on that topic
  (Foxglove's well-known schemas for pictures, calibration, poses, /tf and grids).
- ``time``: log times never go backwards.
- ``steps``: per drone and episode, the start picture first, then steps 1, 2, ... without
  gaps or repeats, none after the drone's episode ended; drones are the configured ones.
- ``pictures``: every step that took a picture has its Capture and every Capture of a step
  has its Step; descriptors, keypoints and novelty flags have one row per feature, the
  Step's descriptor count matches, and the JPEG decodes to the recorded size.
- ``visits``: every step (and start picture) has its visit grid, of the grid's shape.
- ``episodes``: episodes are numbered 0, 1, ... and each is closed by its EpisodeEnd, whose
  drone list is the mission's; MissionStart comes first and MissionEnd last, with totals that
  match the events. An EpisodeEnd with no ``reason`` closes an episode every drone ended
  (terminated or truncated); one with a reason closes a stopped episode, the last one.

A stopped mission (MissionEnd status interrupted, terminated, killed, link_lost or failed)
whose episodes are all closed and whose totals are true is a sound recording: the stop is a
note, not a problem (exit 0). Unknown (non-dmarl) topics and faults are notes too. Whether
the logged values reproduce is `dmarl replay --verify`'s job, not the doctor's.

The file, metadata and schema checks are here; the checks of the event stream are in
``dmarl.replay.doctor_checks``. ``require_sound(path)`` is the one verdict every command that
builds on a recording asks for first: the recording, or a one-line RecordingError.

Imports: stdlib, dmarl (cv2 only through dmarl.features.cv to decode pictures).
"""

from __future__ import annotations

import collections
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dmarl.errors import DmarlError, RecordingError
from dmarl.log import events as ev
from dmarl.log.mcap_io import METADATA_KEYS
from dmarl.replay.doctor_checks import EventChecker

if TYPE_CHECKING:
    from dmarl.log.mcap_io import Recording

REQUIRED_METADATA = METADATA_KEYS
"""Metadata keys a recording must have: those the writer records (policy_sha256 may be
empty: no checkpoint)."""
POLICY_ATTACHMENT = "policy.safetensors"
REPAIR = {
    "complete": "",
    "incomplete": "`dmarl recover` writes a complete, closed copy of everything before the cut",
    "damaged": "`dmarl recover` writes a complete, closed copy of everything before the damage",
}
"""What to do about a file, by its state."""
NOTHING_TO_RECOVER = {
    "complete": "",
    "incomplete": "no step or picture was written before the cut, so `dmarl recover` has nothing "
    "to save: fly the mission again",
    "damaged": "no step or picture is readable before the damage, so `dmarl recover` has nothing "
    "to save: fly the mission again",
}
"""What to do about a file in which nothing could be recovered (``dmarl recover`` would say
"nothing to recover"), by its state."""
CHECKS = ("file", "metadata", "schemas", "time", "steps", "pictures", "visits", "episodes")


@dataclass(frozen=True)
class Problem:
    check: str
    """Which check found it (one of CHECKS)."""
    message: str

    def __str__(self) -> str:
        return f"{self.check}: {self.message}"

    def to_dict(self) -> dict[str, str]:
        return {"check": self.check, "message": self.message}


@dataclass
class DoctorReport:
    path: Path
    problems: list[Problem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=lambda: collections.Counter())

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, check: str, message: str) -> None:
        self.problems.append(Problem(check, message))

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "ok": self.ok,
            "problems": [p.to_dict() for p in self.problems],
            "notes": list(self.notes),
            "counts": dict(self.counts),
        }


def _check_metadata(
    report: DoctorReport, rec: Any
) -> tuple[tuple[str, ...], int, int, dict[str, Any] | None]:
    meta: dict[str, str] = rec.metadata
    for key in REQUIRED_METADATA:
        if key not in meta:
            report.add("metadata", f"metadata has no {key!r}: expected {', '.join(REQUIRED_METADATA)}")
    cfg_data: dict[str, Any] | None = None
    agents: tuple[str, ...] = ()
    rows = cols = 0
    try:
        from dmarl.replay.replayer import recording_config

        cfg = recording_config(rec)
        agents, rows, cols = cfg.agents, cfg.grid.rows, cfg.grid.cols
        cfg_data = json.loads(meta["config_json"])
        if meta.get("seed") not in (None, str(cfg.seed)):
            report.add(
                "metadata", f"metadata seed {meta.get('seed')!r} differs from the config's seed {cfg.seed}"
            )
        if meta.get("preset") not in (None, cfg.preset):
            report.add(
                "metadata", f"metadata preset {meta.get('preset')!r} differs from the config's {cfg.preset!r}"
            )
    except DmarlError as e:
        report.add("metadata", str(e))
    want = meta.get("policy_sha256", "")
    blobs = {name: data for name, _, data in rec.attachments}
    dropped = rec.other_metadata.get("dmarl.recovery", {}).get("dropped_attachments", "").split(",")
    if want:
        data = blobs.get(POLICY_ATTACHMENT)
        if data is None and POLICY_ATTACHMENT in dropped:
            report.notes.append(
                f"the {POLICY_ATTACHMENT} of the source failed its CRC and was left out by recover: "
                "the policy cannot be checked"
            )
        elif data is None and POLICY_ATTACHMENT not in rec.damaged_attachments:
            report.add("metadata", f"policy_sha256 is set but no {POLICY_ATTACHMENT} is attached")
        elif data is not None and hashlib.sha256(data).hexdigest() != want:
            report.add(
                "metadata",
                f"the attached {POLICY_ATTACHMENT} does not have the policy_sha256 of the metadata",
            )
    elif POLICY_ATTACHMENT in blobs:
        report.add("metadata", f"{POLICY_ATTACHMENT} is attached but the metadata's policy_sha256 is empty")
    return agents, rows, cols, cfg_data


def _check_schemas(report: DoctorReport, rec: Any) -> None:
    from dmarl.log.schema import expected_schema

    for topic, schema in sorted(rec.channels.items()):
        want = expected_schema(topic)
        if want is None:
            report.notes.append(f"topic {topic} ({schema or 'no schema'}) is not dmarl's: ignored")
        elif not schema:
            report.add("schemas", f"channel {topic} has no schema: expected {want}")
        elif schema != want:
            report.add("schemas", f"channel {topic} has schema {schema}, expected {want}")


def diagnose(recording: Path | Recording, decode_pictures: bool = True) -> DoctorReport:
    """Validate a recording (a path, or one already open); a report listing every problem found."""
    from dmarl.log.mcap_io import open_recording

    if isinstance(recording, Path | str):
        report = DoctorReport(Path(recording))
        try:
            rec = open_recording(recording)
        except DmarlError as exc:
            report.add("file", str(exc))
            return report
    else:
        rec = recording
        report = DoctorReport(rec.path)
    for problem in rec.problems:
        report.add("file", problem)
    # the last of the file's problems gets the advice, once the events tell which one applies
    advice_at = len(report.problems) - 1 if rec.problems else None
    agents, rows, cols, _ = _check_metadata(report, rec)
    _check_schemas(report, rec)
    checker = EventChecker(report, agents, rows, cols, decode_pictures)
    meta = rec.metadata
    started = worked = False
    try:
        for e in rec.events():
            started = started or isinstance(e, ev.MissionStart)
            worked = worked or isinstance(e, ev.Step | ev.Capture)
            if isinstance(e, ev.MissionStart):
                for name, got in (
                    ("config_json", e.config_json),
                    ("policy", e.policy),
                    ("policy_sha256", e.policy_sha256),
                    ("seed", str(e.seed)),
                ):
                    if name in meta and meta[name] != got:
                        report.add("metadata", f"MissionStart.{name} differs from the metadata's {name}")
                if agents and tuple(e.agents) != agents:
                    report.add("metadata", f"MissionStart lists drones {e.agents}, the config's are {agents}")
            checker.feed(e)
    except DmarlError as exc:
        report.add("file", f"reading stopped: {exc}")
    checker.finish(rec.complete)
    if advice_at is not None:
        last = report.problems[advice_at]
        advice = REPAIR[rec.state] if started and worked else NOTHING_TO_RECOVER[rec.state]
        report.problems[advice_at] = Problem(
            last.check, f"{last.message}: {advice}" if advice else last.message
        )
    report.counts["channels"] = len(rec.channels)
    report.counts["size_bytes"] = rec.size_bytes
    return report


def require_sound(path: Path) -> Recording:
    """The recording at ``path`` when the doctor finds no problem in it (pictures not decoded);
    otherwise RecordingError, one line: the file's state, the first problem, what to do."""
    from dmarl.log.mcap_io import open_recording

    rec = open_recording(path)
    report = diagnose(rec, decode_pictures=False)
    if report.ok:
        return rec
    first = report.problems[0]
    n_more = len(report.problems) - 1
    more = f" (and {n_more} more problem{'s' if n_more > 1 else ''})" if n_more else ""
    fix = "" if "`dmarl recover`" in first.message else "; `dmarl recover` writes a sound copy when it can"
    what = {"incomplete": "incomplete", "damaged": "damaged"}.get(rec.state, "not a sound recording")
    raise RecordingError(f"{path} is {what}: {first}{more}{fix}; `dmarl doctor {path}` lists every problem")
