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

Imports: stdlib, dmarl (cv2 only through dmarl.features.cv to decode pictures).
"""

from __future__ import annotations

import collections
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dmarl.errors import DmarlError
from dmarl.log import events as ev
from dmarl.log.mcap_io import METADATA_KEYS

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


def _where(e: ev.Step | ev.Capture | ev.VisitGrid) -> str:
    return f"episode {e.episode} step {e.step} drone {e.drone}"


class _Checker:
    """Streams the events once, collecting problems."""

    def __init__(
        self, report: DoctorReport, agents: tuple[str, ...], rows: int, cols: int, decode: bool
    ) -> None:
        self.r = report
        self.agents = agents
        self.rows, self.cols = rows, cols
        self.decode = decode
        self.last_t = -1
        self.first = True
        self.ended: ev.MissionEnd | None = None
        self.after_end = False
        self.episode: int | None = None
        self.stopped: ev.EpisodeEnd | None = None
        self.episodes_started: list[int] = []
        self.episodes_closed: set[int] = set()
        self.step: dict[str, int] = {}
        self.done: dict[str, bool] = {}
        self.started: dict[str, bool] = {}
        self.want_picture: dict[tuple[str, int, int], ev.Step] = {}
        self.pictures: set[tuple[str, int, int]] = set()
        self.visits: set[tuple[str, int, int]] = set()
        self.want_visits: set[tuple[str, int, int]] = set()
        self.total = collections.Counter[str]()

    def feed(self, e: ev.Event) -> None:
        r = self.r
        self.total[type(e).__name__] += 1
        if e.t_ns < self.last_t:
            r.add(
                "time",
                f"{type(e).__name__} at t_ns={e.t_ns} follows t_ns={self.last_t}: log time went backwards",
            )
        self.last_t = max(self.last_t, e.t_ns)
        if self.first and not isinstance(e, ev.MissionStart):
            r.add("episodes", f"the first event is {type(e).__name__}, expected MissionStart")
        self.first = False
        if self.ended is not None and not self.after_end:
            self.after_end = True
            r.add(
                "episodes", f"{type(e).__name__} after MissionEnd: expected MissionEnd to be the last event"
            )
        if isinstance(e, ev.EpisodeStart):
            self._episode_start(e)
        elif isinstance(e, ev.Step):
            self._step(e)
        elif isinstance(e, ev.Capture):
            self._capture(e)
        elif isinstance(e, ev.VisitGrid):
            self._visit(e)
        elif isinstance(e, ev.EpisodeEnd):
            self._episode_end(e)
        elif isinstance(e, ev.MissionEnd):
            self.ended = e
        elif isinstance(e, ev.Fault):
            r.notes.append(f"fault at t_ns={e.t_ns} ({e.drone or 'mission'}): {e.kind}: {e.message}")

    def _episode_start(self, e: ev.EpisodeStart) -> None:
        if self.stopped is not None:
            self.r.add(
                "episodes",
                f"episode {e.episode} starts after episode {self.stopped.episode} was stopped "
                f"({self.stopped.reason}): a stopped episode is the last one",
            )
        want = len(self.episodes_started)
        if e.episode != want:
            self.r.add("episodes", f"episode {e.episode} starts where episode {want} was expected")
        if self.episode is not None and self.episode not in self.episodes_closed:
            self.r.add(
                "episodes", f"episode {self.episode} has no EpisodeEnd before episode {e.episode} starts"
            )
        self.episode = e.episode
        self.episodes_started.append(e.episode)
        if len(e.cells) != 2 * len(self.agents):
            self.r.add(
                "episodes",
                f"episode {e.episode}: {len(e.cells) // 2} start cells for {len(self.agents)} drones",
            )
        self.step = {a: 0 for a in self.agents}
        self.done = {a: False for a in self.agents}
        self.started = {a: False for a in self.agents}

    def _known(self, e: ev.Step | ev.Capture | ev.VisitGrid) -> bool:
        if e.drone not in self.agents:
            self.r.add(
                "steps",
                f"{_where(e)}: {type(e).__name__} of a drone not in the mission ({', '.join(self.agents)})",
            )
            return False
        if self.episode is None or e.episode != self.episode:
            self.r.add(
                "steps", f"{_where(e)}: {type(e).__name__} outside its episode (open episode: {self.episode})"
            )
            return False
        return True

    def _step(self, s: ev.Step) -> None:
        if not self._known(s):
            return
        if not self.started[s.drone]:
            self.r.add("steps", f"{_where(s)}: step before the drone's start picture (step 0)")
            self.started[s.drone] = True
        if self.done[s.drone]:
            self.r.add(
                "steps", f"{_where(s)}: step after the drone's episode ended (terminated or truncated)"
            )
        want = self.step[s.drone] + 1
        if s.step != want:
            self.r.add(
                "steps", f"{_where(s)}: step {s.step} follows step {self.step[s.drone]}, expected step {want}"
            )
        self.step[s.drone] = s.step
        self.done[s.drone] = s.terminated or s.truncated
        key = (s.drone, s.episode, s.step)
        self.want_visits.add(key)
        if s.picture:
            self.want_picture[key] = s

    def _capture(self, c: ev.Capture) -> None:
        if not self._known(c):
            return
        key = (c.drone, c.episode, c.step)
        if key in self.pictures:
            self.r.add("pictures", f"{_where(c)}: a second picture for the same step")
        self.pictures.add(key)
        if c.step == 0:
            if self.started[c.drone]:
                self.r.add("steps", f"{_where(c)}: a start picture after the drone's first step or picture")
            self.started[c.drone] = True
            self.want_visits.add(key)
        else:
            s = self.want_picture.pop(key, None)
            if s is None:
                self.r.add("pictures", f"{_where(c)}: a Capture with no Step that took a picture")
            elif s.n_descriptors != c.n:
                self.r.add(
                    "pictures",
                    f"{_where(c)}: the Step counts {s.n_descriptors} descriptors, the Capture has {c.n}",
                )
        n = len(c.descriptors)
        if not (len(c.keypoints) == len(c.new_mask) == n):
            self.r.add(
                "pictures",
                f"{_where(c)}: {len(c.keypoints)} keypoints, {n} descriptors, "
                f"{len(c.new_mask)} novelty flags: expected one each per feature",
            )
        if self.decode:
            from dmarl.features import cv

            try:
                img = cv.decode_jpeg(c.jpeg)
            except DmarlError as exc:
                self.r.add("pictures", f"{_where(c)}: the picture does not decode ({exc})")
            else:
                if img.shape[:2] != (c.height, c.width):
                    self.r.add(
                        "pictures",
                        f"{_where(c)}: the JPEG is {img.shape[1]}x{img.shape[0]}, "
                        f"the Capture says {c.width}x{c.height}",
                    )

    def _visit(self, g: ev.VisitGrid) -> None:
        if not self._known(g):
            return
        self.visits.add((g.drone, g.episode, g.step))
        if (g.rows, g.cols) != (self.rows, self.cols):
            self.r.add(
                "visits",
                f"{_where(g)}: a {g.rows}x{g.cols} visit grid, the mission's grid is {self.rows}x{self.cols}",
            )

    def _episode_end(self, e: ev.EpisodeEnd) -> None:
        if e.episode != self.episode:
            self.r.add("episodes", f"EpisodeEnd of episode {e.episode} while episode {self.episode} is open")
        elif e.episode in self.episodes_closed:
            self.r.add("episodes", f"episode {e.episode} ends twice")
        self.episodes_closed.add(e.episode)
        if tuple(e.drones) != self.agents:
            self.r.add(
                "episodes",
                f"EpisodeEnd of episode {e.episode} lists drones {e.drones}, the mission's are {self.agents}",
            )
        for d, n in zip(e.drones, e.lengths, strict=False):
            if d in self.step and self.step[d] != n:
                self.r.add(
                    "episodes",
                    f"EpisodeEnd of episode {e.episode}: {d} took {self.step[d]} steps, it says {n}",
                )
        if e.reason:
            self.stopped = e
            self.r.notes.append(
                f"episode {e.episode} was stopped ({e.reason}) after {max(e.lengths, default=0)} steps: "
                "its EpisodeEnd holds the totals of the steps recorded"
            )
            return
        running = [d for d in self.agents if d in self.done and not self.done[d]]
        if running and e.episode == self.episode:
            self.r.add(
                "episodes",
                f"EpisodeEnd of episode {e.episode} closes it as ended, but the last step of "
                f"{', '.join(running)} neither terminated nor truncated (a stopped episode names its reason)",
            )

    def finish(self, complete_file: bool) -> None:
        r = self.r
        for (d, ep, step), _ in sorted(self.want_picture.items()):
            r.add(
                "pictures",
                f"episode {ep} step {step} drone {d}: the Step took a picture but there is no Capture",
            )
        for d, ep, step in sorted(self.want_visits - self.visits):
            r.add("visits", f"episode {ep} step {step} drone {d}: no visit grid")
        open_eps = [e for e in self.episodes_started if e not in self.episodes_closed]
        for e in open_eps:
            r.add("episodes", f"episode {e} was never closed (no EpisodeEnd)")
        if self.total["MissionStart"] == 0:
            r.add("episodes", "no MissionStart event")
        if self.ended is None:
            r.add(
                "episodes",
                "no MissionEnd event: the mission did not finish" + ("" if complete_file else " (crashed)"),
            )
        else:
            if self.ended.status != "completed":
                end = self.ended
                r.notes.append(
                    f"the mission stopped ({end.status}) and was closed: "
                    f"{end.episodes} episode(s), {end.steps} steps, {end.pictures} pictures"
                )
            elif self.stopped is not None:
                r.add(
                    "episodes",
                    f"MissionEnd says completed, but episode {self.stopped.episode} was stopped "
                    f"({self.stopped.reason})",
                )
            for name, got, want in (
                ("episodes", self.ended.episodes, len(self.episodes_closed)),
                ("steps", self.ended.steps, self.total["Step"]),
                ("pictures", self.ended.pictures, self.total["Capture"]),
            ):
                if got != want:
                    r.add("episodes", f"MissionEnd counts {got} {name}, the recording holds {want}")
        r.counts.update({k: v for k, v in self.total.items()})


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
    for i, problem in enumerate(rec.problems):
        report.add("file", problem + (f": {REPAIR[rec.state]}" if i == len(rec.problems) - 1 else ""))
    agents, rows, cols, _ = _check_metadata(report, rec)
    _check_schemas(report, rec)
    checker = _Checker(report, agents, rows, cols, decode_pictures)
    meta = rec.metadata
    try:
        for e in rec.events():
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
    report.counts["channels"] = len(rec.channels)
    report.counts["size_bytes"] = rec.size_bytes
    return report
