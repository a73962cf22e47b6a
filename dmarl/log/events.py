"""Domain events of a dmarl mission, defined once.

Every reader and writer derives from the dataclasses below: the protobuf schemas
(``dmarl.log.schema``), the JSON form (``event_to_dict`` / ``event_from_dict``) and the
recording's channel table are all built from the fields declared here, so the format is
defined in this one place. Each event carries its log time ``t_ns`` (nanoseconds on the
mission clock) and a ``topic`` class variable; per-drone topics hold ``{drone}``.

Field kinds and the coercion every constructor applies are in ``dmarl.log.fields``
(``fields_of``, ``FieldSpec``, ``array_meta``; named here too).

Imports: numpy, dmarl.core.geometry, dmarl.log.fields, dmarl.errors (no I/O, no protobuf).
"""

from __future__ import annotations

import base64
import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from dmarl.core.geometry import Pose
from dmarl.errors import RecordingError
from dmarl.log.fields import (
    BoolArray,
    EventBase,
    F32Array,
    FieldSpec,
    U8Array,
    array_meta,
    fields_of,
)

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

SCHEMA_VERSION = 2
"""Version of the event schema written by this dmarl; bump it on any change of the events
(see docs/recording.md, "Schema versions"). 2: ``EpisodeEnd.reason``; the MissionEnd statuses
terminated, killed and link_lost; a data-section CRC in every file."""
READABLE_SCHEMA_VERSIONS: tuple[int, ...] = (1, 2)
"""Schema versions this dmarl can read (version 1 files read as version 2: their EpisodeEnd
events have ``reason`` '', which is what they meant)."""

STOP_REASONS: tuple[str, ...] = ("interrupted", "terminated", "killed", "link_lost", "failed")
"""Why a mission stopped before its end: Ctrl-C (SIGINT), SIGTERM, the writer died without
closing the file (SIGKILL, power loss; set by ``recover``), a drone could not be reached or
stopped answering, an error."""
MISSION_STATUSES: tuple[str, ...] = ("completed", *STOP_REASONS)
EPISODE_END_REASONS: tuple[str, ...] = ("", *STOP_REASONS)

# ----------------------------------------------------------------------------- events


@dataclass(frozen=True)
class MissionStart(EventBase):
    """The first event of a recording: what the mission is and which policy flies it."""

    topic: ClassVar[str] = "/dmarl/mission"
    t_ns: int
    """Log time, ns."""
    schema_version: int
    """Event schema version the recording was written with (SCHEMA_VERSION)."""
    dmarl_version: str
    """dmarl package version that wrote the recording."""
    preset: str
    """Config preset the mission started from."""
    seed: int
    """Seed of everything stochastic in the mission."""
    config_json: str
    """The full resolved mission config as JSON (``config.to_dict``)."""
    policy: str
    """Policy description (e.g. 'random', 'checkpoint:policy.safetensors')."""
    policy_sha256: str
    """SHA-256 of the policy checkpoint ('' when the policy has none)."""
    agents: tuple[str, ...]
    """Drone names (agent ids), in config order."""
    links: tuple[str, ...]
    """Link kind of each drone ('sim', 'bebop', ...), in agents order."""

    def _check(self) -> None:
        if len(self.links) != len(self.agents):
            raise ValueError(f"MissionStart.links: {len(self.links)} links for {len(self.agents)} agents")


@dataclass(frozen=True)
class EpisodeStart(EventBase):
    """An episode begins; every drone is placed on its start cell."""

    topic: ClassVar[str] = "/dmarl/episode"
    t_ns: int
    """Log time, ns."""
    episode: int
    """Episode index (0-based)."""
    cells: tuple[int, ...]
    """Flattened (row, col) start cell of each agent, in MissionStart.agents order."""

    def _check(self) -> None:
        if len(self.cells) % 2:
            raise ValueError(f"EpisodeStart.cells: {len(self.cells)} values, expected (row, col) pairs")


@dataclass(frozen=True, eq=False)
class Capture(EventBase):
    """A picture a drone took, with its camera, pose and ORB features.

    Written as several messages (see docs/recording.md): the JPEG as foxglove.CompressedImage,
    the intrinsics as foxglove.CameraCalibration, the pose as foxglove.PoseInFrame and a
    /tf foxglove.FrameTransform, the rest as dmarl.Features; the reader joins them back.
    """

    topic: ClassVar[str] = "/{drone}/features"
    t_ns: int
    """Log time, ns."""
    drone: str
    """Drone name."""
    episode: int
    """Episode index."""
    step: int
    """Step within the episode (0 = the picture at the start cell)."""
    face: str
    """Face of the object the drone scans (+x, -x, +y, -y)."""
    row: int
    """Grid row of the viewpoint (0 = top)."""
    col: int
    """Grid column of the viewpoint (0 = left as the drone sees the face)."""
    variant: int
    """Jitter variant of the render (simulator), 0 for real pictures."""
    jpeg: bytes
    """The picture, JPEG-encoded."""
    width: int
    """Picture width, px."""
    height: int
    """Picture height, px."""
    fx: float
    """Focal length x, px (pinhole, no distortion)."""
    fy: float
    """Focal length y, px."""
    cx: float
    """Principal point x, px."""
    cy: float
    """Principal point y, px."""
    pose: Pose
    """Camera-to-world pose (OpenCV camera frame) when the picture was taken."""
    keypoints: F32Array = field(metadata=array_meta("float32", 4))
    """(N, 4) float32: x, y (px), size (px), angle (deg) of each keypoint."""
    descriptors: U8Array = field(metadata=array_meta("uint8", 32))
    """(N, 32) uint8: the 256-bit ORB descriptors."""
    new_mask: BoolArray = field(metadata=array_meta("bool", packbits=True))
    """(N,) bool: the descriptor was new to the mission database."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Capture):
            return NotImplemented
        for spec in fields_of(Capture):
            a, b = getattr(self, spec.name), getattr(other, spec.name)
            if spec.kind == "array":
                if a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # holds arrays: not hashable

    def _check(self) -> None:
        if not (0 < self.width < 2**32 and 0 < self.height < 2**32):
            raise ValueError(f"Capture: picture size {self.width}x{self.height} px must be positive")

    @property
    def n(self) -> int:
        """Number of keypoints / descriptors."""
        return len(self.descriptors)


@dataclass(frozen=True)
class Step(EventBase):
    """One move of one drone: what offline learning and replay need."""

    topic: ClassVar[str] = "/{drone}/step"
    t_ns: int
    """Log time, ns."""
    drone: str
    """Drone name."""
    episode: int
    """Episode index."""
    step: int
    """Step within the episode, 1..T."""
    observation: tuple[float, ...]
    """Observation the policy saw (encoded state)."""
    action: int
    """Action taken: 0 left, 1 right, 2 up, 3 down."""
    action_probs: tuple[float, ...]
    """Behaviour policy's action probabilities."""
    logp: float
    """Log-probability of the action under the behaviour policy."""
    legal_mask: tuple[bool, ...]
    """Which actions stay inside the grid."""
    cell_before: tuple[int, int]
    """(row, col) before the move."""
    cell_after: tuple[int, int]
    """(row, col) after the move (= cell_before when illegal)."""
    illegal: bool
    """The move would have left the grid."""
    picture: bool
    """A picture was taken after the move (its Capture has the same drone, episode, step)."""
    reward: float
    """Reward of the step."""
    reward_case: str
    """Which branch of the reward applied (e.g. 'first_visit', 'revisit', 'overvisit', 'illegal')."""
    visits_before: int
    """Visit count of cell_after before the move."""
    n_descriptors: int
    """Descriptors in the picture (0 without a picture)."""
    n_new: int
    """Descriptors new to the database."""
    n_existing: int
    """|E| of the reward (picture's or database's descriptors, per reward.existing)."""
    terminated: bool
    """The drone's episode ended (covered, or illegal with rule 'terminate')."""
    truncated: bool
    """The drone's episode hit max_steps."""


@dataclass(frozen=True)
class VisitGrid(EventBase):
    """Visit counts of one drone's face grid (written as foxglove.Grid)."""

    topic: ClassVar[str] = "/{drone}/visits"
    t_ns: int
    """Log time, ns."""
    drone: str
    """Drone name."""
    episode: int
    """Episode index (>= 0)."""
    step: int
    """Step within the episode (>= 0)."""
    rows: int
    """Grid rows."""
    cols: int
    """Grid columns."""
    counts: tuple[int, ...]
    """Row-major visit counts, row 0 (top) first; rows * cols values."""

    def _check(self) -> None:
        if self.rows < 1 or self.cols < 1 or len(self.counts) != self.rows * self.cols:
            raise ValueError(
                f"VisitGrid: {len(self.counts)} counts for a {self.rows}x{self.cols} grid "
                "(expected rows, cols >= 1 and rows*cols counts)"
            )
        values = (self.episode, self.step, *self.counts)
        if min(values) < 0 or max(values) >= 2**32:
            raise ValueError("VisitGrid: episode, step and counts must be in 0..2**32-1 (uint32 grid cells)")


@dataclass(frozen=True)
class EpisodeEnd(EventBase):
    """An episode ended; per-drone results in ``drones`` order."""

    topic: ClassVar[str] = "/dmarl/episode_end"
    t_ns: int
    """Log time, ns."""
    episode: int
    """Episode index."""
    drones: tuple[str, ...]
    """Drone names."""
    returns: tuple[float, ...]
    """Undiscounted return of each drone."""
    lengths: tuple[int, ...]
    """Steps each drone took."""
    coverage: tuple[float, ...]
    """Share of its face's cells each drone visited, 0..1."""
    pictures: int
    """Pictures taken in the episode (all drones)."""
    database_size: int
    """Descriptors in the mission database at the end of the episode."""
    reason: str = field(default="", metadata={"choices": EPISODE_END_REASONS})
    """'' when every drone's episode ended (terminated or truncated); otherwise why the
    mission stopped during the episode (one of STOP_REASONS): the totals are then those of
    the steps recorded."""

    def _check(self) -> None:
        n = len(self.drones)
        if not len(self.returns) == len(self.lengths) == len(self.coverage) == n:
            raise ValueError(f"EpisodeEnd: returns, lengths and coverage need {n} values each (a drone each)")


@dataclass(frozen=True)
class Fault(EventBase):
    """Something went wrong with a drone or the mission (logged, then handled)."""

    topic: ClassVar[str] = "/dmarl/fault"
    t_ns: int
    """Log time, ns."""
    drone: str
    """Drone name, '' for a mission-wide fault."""
    kind: str
    """Short machine-readable kind ('link_lost', 'battery_low', 'safety', ...)."""
    message: str
    """Human-readable description."""


@dataclass(frozen=True)
class MissionEnd(EventBase):
    """The last event of a recording."""

    topic: ClassVar[str] = "/dmarl/mission_end"
    t_ns: int
    """Log time, ns."""
    status: str = field(metadata={"choices": MISSION_STATUSES})
    """How the mission ended: 'completed' or one of STOP_REASONS."""
    episodes: int
    """Episodes closed (EpisodeEnd events, a stopped episode's included)."""
    steps: int
    """Step events written."""
    pictures: int
    """Capture events written."""


Event = MissionStart | EpisodeStart | Capture | Step | VisitGrid | EpisodeEnd | Fault | MissionEnd
"""Any dmarl event."""

EVENT_TYPES: tuple[type[Event], ...] = typing.get_args(Event)
EVENT_BY_NAME: dict[str, type[Event]] = {c.__name__: c for c in EVENT_TYPES}
DRONE_PREFIX = "{drone}"


def topic_of(event: Event) -> str:
    """The topic an event is written on (its primary topic, for a Capture)."""
    t = type(event).topic
    return t.format(drone=event.drone) if DRONE_PREFIX in t else t  # type: ignore[union-attr]


# ----------------------------------------------------------------------------- JSON form


def _to_json(spec: FieldSpec, v: Any) -> Any:
    k = spec.kind
    if k in ("int", "float", "bool", "str"):
        return v
    if k == "bytes":
        return base64.b64encode(v).decode("ascii")
    if k == "pose":
        return {"rotation": v.rotation.tolist(), "translation": v.translation.tolist()}
    if k == "array":
        assert spec.array is not None
        if spec.array.dtype == "uint8" and spec.array.columns is not None:
            return [row.tobytes().hex() for row in v]  # descriptors: one hex string each
        return v.tolist()
    return list(v)


def event_to_dict(event: Event) -> dict[str, Any]:
    """A JSON-able dict of an event: ``{"type": "Step", "t_ns": ..., ...}``.

    Exact: ``event_from_dict(event_to_dict(e)) == e``. Bytes are base64, descriptors one hex
    string per row, other arrays nested lists, a pose its rotation matrix and translation.
    """
    out: dict[str, Any] = {"type": type(event).__name__}
    for spec in fields_of(type(event)):
        out[spec.name] = _to_json(spec, getattr(event, spec.name))
    return out


def _from_json(spec: FieldSpec, v: Any) -> Any:
    k = spec.kind
    if k == "bytes":
        if not isinstance(v, str):
            raise TypeError(f"{spec.name}: expected a base64 string")
        return base64.b64decode(v.encode("ascii"), validate=True)
    if k == "pose":
        if not isinstance(v, Mapping) or set(v) != {"rotation", "translation"}:
            raise TypeError(f"{spec.name}: expected {{'rotation': 3x3, 'translation': 3}}")
        r, t = np.asarray(v["rotation"], dtype=np.float64), np.asarray(v["translation"], dtype=np.float64)
        if r.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"{spec.name}: expected a 3x3 rotation and 3 translation values")
        return Pose(r, t)
    if k == "array":
        assert spec.array is not None
        if spec.array.dtype == "uint8" and spec.array.columns is not None:
            cols = spec.array.columns
            rows = [bytes.fromhex(h) for h in v]
            if any(len(r) != cols for r in rows):
                raise ValueError(f"{spec.name}: expected hex strings of {cols} bytes")
            return np.frombuffer(b"".join(rows), dtype=np.uint8).reshape(len(rows), cols)
        if spec.array.dtype == "bool":
            b = np.asarray(v)
            if b.size == 0:
                return np.zeros(0, dtype=np.bool_)
            if b.dtype != np.bool_:
                raise TypeError(f"{spec.name}: expected a list of true/false")
            return b
        a = np.asarray(v, dtype=np.float64)
        return a.reshape(spec.array.shape(0)) if a.size == 0 else a
    if k in ("ints", "floats", "bools", "strs") and not isinstance(v, list):
        raise TypeError(f"{spec.name}: expected a list")
    if k == "float" and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    if k == "floats" and isinstance(v, list):
        return [float(x) if isinstance(x, int) and not isinstance(x, bool) else x for x in v]
    return v


def event_from_dict(data: Mapping[str, Any]) -> Event:
    """The event ``event_to_dict`` made; RecordingError naming the problem otherwise."""
    name = data.get("type")
    cls = EVENT_BY_NAME.get(name) if isinstance(name, str) else None
    if cls is None:
        raise RecordingError(f"unknown event type {name!r}: expected one of {', '.join(EVENT_BY_NAME)}")
    specs = fields_of(cls)
    optional = {f.name for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
    want = {s.name for s in specs}
    got = set(data) - {"type"}
    if not want - optional <= got <= want:
        missing, extra = sorted(want - optional - got), sorted(got - want)
        raise RecordingError(f"{name} event: missing fields {missing}, unknown fields {extra}")
    try:
        return cls(**{s.name: _from_json(s, data[s.name]) for s in specs if s.name in data})
    except (TypeError, ValueError) as e:
        raise RecordingError(f"bad {name} event: {e}") from None
