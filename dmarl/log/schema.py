"""Protobuf wire format of dmarl events (no I/O).

dmarl's own messages (package ``dmarl``: ``dmarl.MissionStart``, ``dmarl.Step``,
``dmarl.Features``, ...) are protobuf descriptors built at import time from the event
dataclasses' fields (``dmarl.log.fields.fields_of``); nothing is hand-written, so the format
is defined once. Field numbers follow declaration order. Kinds map to protobuf types:
int -> sint64, float -> double, bool -> bool, str -> string, bytes -> bytes, tuples ->
packed repeated fields, Pose -> ``dmarl.Pose`` (row-major rotation, translation), numpy
arrays -> bytes (little-endian; bool masks ``np.packbits``), with their row count in ``n``.

Well-known data uses Foxglove's schemas so Foxglove and Rerun open a recording as is:
a ``Capture`` is split into a foxglove.CompressedImage, a foxglove.CameraCalibration, a
foxglove.PoseInFrame, a foxglove.FrameTransform on /tf and a dmarl.Features (everything
else, including the exact camera pose); a ``VisitGrid`` is one foxglove.Grid.
``encode`` turns an event into (topic, message) pairs; ``EventDecoder`` joins messages back
into events. Imports: numpy, protobuf, foxglove_schemas_protobuf, dmarl.log.events.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Pose_pb2 import Pose as FoxPose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError
from google.protobuf.timestamp_pb2 import Timestamp

from dmarl.core.geometry import Pose
from dmarl.errors import RecordingError
from dmarl.log.events import EVENT_TYPES, Capture, Event, VisitGrid, topic_of
from dmarl.log.fields import FieldSpec, fields_of

PACKAGE = "dmarl"
WORLD_FRAME = "world"
"""Foxglove frame of the world (right-handed, metres, Z up)."""
CAMERA_FRAME = "{drone}/camera"
"""Foxglove frame of a drone's camera (optical: X right, Y down, Z forward)."""
GRID_FRAME = "{drone}/grid"
"""Foxglove frame of a drone's visit grid (cells of 1 x 1 in its x-y plane)."""

# Capture fields carried verbatim by Foxglove messages rather than by dmarl.Features.
CAPTURE_IN_IMAGE = ("jpeg",)
CAPTURE_IN_CALIBRATION = ("width", "height", "fx", "fy", "cx", "cy")
_CAPTURE_ELSEWHERE = frozenset(CAPTURE_IN_IMAGE + CAPTURE_IN_CALIBRATION)

FDP = descriptor_pb2.FieldDescriptorProto
_PROTO_TYPE = {
    "int": FDP.TYPE_SINT64,
    "float": FDP.TYPE_DOUBLE,
    "bool": FDP.TYPE_BOOL,
    "str": FDP.TYPE_STRING,
    "bytes": FDP.TYPE_BYTES,
    "ints": FDP.TYPE_SINT64,
    "floats": FDP.TYPE_DOUBLE,
    "bools": FDP.TYPE_BOOL,
    "strs": FDP.TYPE_STRING,
    "array": FDP.TYPE_BYTES,
}
_N = FieldSpec("n", "int")  # row count of a message's arrays


def wire_fields(cls: type) -> tuple[FieldSpec, ...]:
    """The fields of the dmarl message of an event class, in field-number order."""
    specs = fields_of(cls)
    if cls is Capture:
        specs = tuple(s for s in specs if s.name not in _CAPTURE_ELSEWHERE)
    if any(s.kind == "array" for s in specs):
        first = next(i for i, s in enumerate(specs) if s.kind in ("array", "pose"))
        specs = (*specs[:first], _N, *specs[first:])
    return specs


def message_name(cls: type) -> str:
    """Full protobuf name of the dmarl message of an event class."""
    return f"{PACKAGE}.Features" if cls is Capture else f"{PACKAGE}.{cls.__name__}"


def _pose_file() -> descriptor_pb2.FileDescriptorProto:
    f = descriptor_pb2.FileDescriptorProto(name="dmarl/Pose.proto", package=PACKAGE, syntax="proto3")
    m = f.message_type.add(name="Pose")
    for i, name in enumerate(("rotation", "translation"), start=1):
        m.field.add(name=name, number=i, type=FDP.TYPE_DOUBLE, label=FDP.LABEL_REPEATED, json_name=name)
    return f


def _event_file(cls: type, full_name: str | None = None) -> descriptor_pb2.FileDescriptorProto:
    package, short = (full_name or message_name(cls)).rsplit(".", 1)
    path = package.replace(".", "/")
    f = descriptor_pb2.FileDescriptorProto(name=f"{path}/{short}.proto", package=package, syntax="proto3")
    m = f.message_type.add(name=short)
    for number, spec in enumerate(wire_fields(cls), start=1):
        fd = m.field.add(name=spec.name, number=number, json_name=spec.name)
        if spec.kind == "pose":
            fd.type, fd.type_name, fd.label = FDP.TYPE_MESSAGE, f".{PACKAGE}.Pose", FDP.LABEL_OPTIONAL
            if "dmarl/Pose.proto" not in f.dependency:
                f.dependency.append("dmarl/Pose.proto")
        else:
            fd.type = _PROTO_TYPE[spec.kind]
            repeated = spec.kind in ("ints", "floats", "bools", "strs")
            fd.label = FDP.LABEL_REPEATED if repeated else FDP.LABEL_OPTIONAL
    return f


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_pose_file())
_DMARL_CLASSES: dict[type, Any] = {}
for _cls in EVENT_TYPES:
    if _cls is VisitGrid:
        continue  # written as foxglove.Grid only
    _POOL.Add(_event_file(_cls))
    _DMARL_CLASSES[_cls] = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(message_name(_cls)))

_EVENT_BY_MESSAGE: dict[str, type[Event]] = {message_name(c): c for c in _DMARL_CLASSES}


def register_message(cls: type, full_name: str) -> Any:
    """The protobuf class of any dataclass built on ``dmarl.log.fields`` (the network
    messages of ``dmarl.net``), under ``full_name`` (not ``dmarl.*``: those are the
    recording's); ``to_dmarl_message`` / ``from_dmarl_message`` then work on it too."""
    if cls not in _DMARL_CLASSES:
        if full_name.rsplit(".", 1)[0] == PACKAGE:
            raise ValueError(f"{full_name}: the package {PACKAGE} holds the recording's messages only")
        _POOL.Add(_event_file(cls, full_name))
        _DMARL_CLASSES[cls] = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(full_name))
    return _DMARL_CLASSES[cls]


def message_class(cls: type) -> Any:
    """The generated protobuf class of an event class's dmarl message."""
    return _DMARL_CLASSES[cls]


def topics_of(event: Event) -> tuple[str, ...]:
    """Every topic an event is written on."""
    if isinstance(event, Capture):
        d = event.drone
        return (f"/{d}/image", f"/{d}/calibration", f"/{d}/pose", "/tf", f"/{d}/features")
    return (topic_of(event),)


# ----------------------------------------------------------------------------- encode


def _timestamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _array_bytes(spec: FieldSpec, a: np.ndarray[Any, Any]) -> bytes:
    assert spec.array is not None
    if spec.array.packbits:
        return np.packbits(a.astype(np.bool_)).tobytes()
    return np.ascontiguousarray(a, dtype=spec.array.np_dtype).tobytes()


def to_dmarl_message(event: Event) -> Any:
    """The dmarl protobuf message of an event (all its fields but those Foxglove carries)."""
    cls = type(event)
    msg = _DMARL_CLASSES[cls]()
    for spec in wire_fields(cls):
        if spec is _N:
            msg.n = event.n  # type: ignore[union-attr]
            continue
        v = getattr(event, spec.name)
        k = spec.kind
        if k == "array":
            setattr(msg, spec.name, _array_bytes(spec, v))
        elif k == "pose":
            msg.pose.rotation.extend(v.rotation.reshape(9).tolist())
            msg.pose.translation.extend(v.translation.tolist())
        elif k in ("ints", "floats", "bools", "strs"):
            getattr(msg, spec.name).extend(v)
        else:
            setattr(msg, spec.name, v)
    return msg


def _camera_messages(c: Capture) -> tuple[Any, Any, Any, Any]:
    ts = _timestamp(c.t_ns)
    frame = CAMERA_FRAME.format(drone=c.drone)
    image = CompressedImage(timestamp=ts, frame_id=frame, data=c.jpeg, format="jpeg")
    calibration = CameraCalibration(
        timestamp=ts,
        frame_id=frame,
        width=c.width,
        height=c.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=[c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )
    x, y, z, w = (float(q) for q in c.pose.quaternion_xyzw())
    tx, ty, tz = (float(t) for t in c.pose.translation)
    pose = PoseInFrame(
        timestamp=ts,
        frame_id=WORLD_FRAME,
        pose=FoxPose(position=Vector3(x=tx, y=ty, z=tz), orientation=Quaternion(x=x, y=y, z=z, w=w)),
    )
    tf = FrameTransform(
        timestamp=ts,
        parent_frame_id=WORLD_FRAME,
        child_frame_id=frame,
        translation=Vector3(x=tx, y=ty, z=tz),
        rotation=Quaternion(x=x, y=y, z=z, w=w),
    )
    return image, calibration, pose, tf


# A foxglove.Grid cell: visits, episode, step as little-endian uint32. Foxglove's Grid has no
# header fields for episode/step, so they ride along as two constant extra layers.
_GRID_CELL = np.dtype([("visits", "<u4"), ("episode", "<u4"), ("step", "<u4")])
_GRID_FIELDS = tuple(
    PackedElementField(name=name, offset=4 * i, type=PackedElementField.UINT32)
    for i, name in enumerate(("visits", "episode", "step"))
)


def to_grid(g: VisitGrid) -> Any:
    """A VisitGrid as a foxglove.Grid in frame "<drone>/grid".

    Foxglove places data row k at y = k (y up when seen from +z), so the data holds the
    bottom row first: the face's row 0 is drawn at the top and column 0 at the left, as the
    drone sees the face. Cells are 1 x 1; the grid's corner is the frame's origin.
    """
    cells = np.zeros((g.rows, g.cols), dtype=_GRID_CELL)
    cells["visits"] = np.asarray(g.counts, dtype=np.int64).reshape(g.rows, g.cols)[::-1]
    cells["episode"] = g.episode
    cells["step"] = g.step
    return Grid(
        timestamp=_timestamp(g.t_ns),
        frame_id=GRID_FRAME.format(drone=g.drone),
        pose=FoxPose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0, y=0, z=0, w=1.0)),
        column_count=g.cols,
        cell_size=Vector2(x=1.0, y=1.0),
        row_stride=g.cols * _GRID_CELL.itemsize,
        cell_stride=_GRID_CELL.itemsize,
        fields=_GRID_FIELDS,
        data=cells.tobytes(),
    )


def encode(event: Event) -> list[tuple[str, Any]]:
    """The (topic, protobuf message) pairs an event is written as, in writing order.

    A Capture's dmarl.Features comes last, so a reader has every part once it sees it.
    """
    if isinstance(event, VisitGrid):
        return [(topic_of(event), to_grid(event))]
    msg = to_dmarl_message(event)
    if isinstance(event, Capture):
        return list(zip(topics_of(event), (*_camera_messages(event), msg), strict=True))
    return [(topic_of(event), msg)]


def schema_names(event: Event) -> tuple[str, ...]:
    """The schema name of each message ``encode`` returns."""
    return tuple(type(m).DESCRIPTOR.full_name for _, m in encode(event))


# ----------------------------------------------------------------------------- decode


def _from_wire(spec: FieldSpec, msg: Any, n: int) -> Any:
    k = spec.kind
    if k == "array":
        assert spec.array is not None
        raw: bytes = getattr(msg, spec.name)
        if spec.array.packbits:
            if len(raw) != (n + 7) // 8:
                raise ValueError(f"{spec.name}: {len(raw)} bytes of flags for n = {n}")
            return np.unpackbits(np.frombuffer(raw, dtype=np.uint8), count=n).astype(np.bool_)
        a = np.frombuffer(raw, dtype=spec.array.np_dtype)
        shape = spec.array.shape(n)
        if a.size != int(np.prod(shape)):
            raise ValueError(f"{spec.name}: {len(raw)} bytes do not hold an array of shape {shape}")
        return a.reshape(shape)
    if k == "pose":
        r, t = list(msg.pose.rotation), list(msg.pose.translation)
        if len(r) != 9 or len(t) != 3:
            raise ValueError(f"pose: {len(r)} rotation and {len(t)} translation values, expected 9 and 3")
        pose = Pose(np.array(r).reshape(3, 3), np.array(t))
        pose.rotation.setflags(write=False)  # decoded events are immutable (a recording may keep them)
        pose.translation.setflags(write=False)
        return pose
    v = getattr(msg, spec.name)
    return tuple(v) if k in ("ints", "floats", "bools", "strs") else v


def from_dmarl_message(cls: type[Event], msg: Any, **elsewhere: Any) -> Event:
    """The event of a dmarl message (plus, for a Capture, the fields Foxglove carries)."""
    n = int(getattr(msg, "n", 0))
    values = {s.name: _from_wire(s, msg, n) for s in wire_fields(cls) if s is not _N}
    values.update(elsewhere)
    return cls(**values)


def from_grid(drone: str, grid: Any) -> VisitGrid:
    """The VisitGrid of a foxglove.Grid written by ``to_grid``."""
    layout = [(f.name, f.offset, f.type) for f in grid.fields]
    if layout != [(f.name, f.offset, f.type) for f in _GRID_FIELDS]:
        raise ValueError(f"grid fields {layout} are not dmarl's (visits, episode, step as uint32)")
    cols, stride = grid.column_count, grid.row_stride
    if cols < 1 or stride != cols * _GRID_CELL.itemsize or len(grid.data) % stride or not grid.data:
        raise ValueError(f"grid of {len(grid.data)} bytes, {cols} columns, row stride {stride} is malformed")
    cells = np.frombuffer(grid.data, dtype=_GRID_CELL).reshape(-1, cols)[::-1]
    return VisitGrid(
        t_ns=grid.timestamp.seconds * 1_000_000_000 + grid.timestamp.nanos,
        drone=drone,
        episode=int(cells["episode"][0, 0]),
        step=int(cells["step"][0, 0]),
        rows=cells.shape[0],
        cols=cols,
        counts=tuple(int(v) for v in cells["visits"].reshape(-1)),
    )


def split_topic(topic: str) -> tuple[str, str] | None:
    """(drone, kind) of a per-drone topic '/<drone>/<kind>', else None."""
    parts = topic.split("/")
    if len(parts) != 3 or parts[0] or not parts[1] or parts[1] == PACKAGE:
        return None
    return parts[1], parts[2]


# schema name expected on each kind of topic
DRONE_TOPIC_SCHEMAS: dict[str, str] = {
    "image": "foxglove.CompressedImage",
    "calibration": "foxglove.CameraCalibration",
    "pose": "foxglove.PoseInFrame",
    "features": f"{PACKAGE}.Features",
    "step": f"{PACKAGE}.Step",
    "visits": "foxglove.Grid",
}
GLOBAL_TOPIC_SCHEMAS: dict[str, str] = {
    c.topic: message_name(c) for c in EVENT_TYPES if "{drone}" not in c.topic
} | {"/tf": "foxglove.FrameTransform"}
_PARSERS: dict[str, Any] = {
    "foxglove.CompressedImage": CompressedImage,
    "foxglove.CameraCalibration": CameraCalibration,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.FrameTransform": FrameTransform,
    "foxglove.Grid": Grid,
    **{message_name(c): k for c, k in _DMARL_CLASSES.items()},
}


def expected_schema(topic: str) -> str | None:
    """The schema name dmarl writes on a topic, None for a topic that is not dmarl's."""
    if topic in GLOBAL_TOPIC_SCHEMAS:
        return GLOBAL_TOPIC_SCHEMAS[topic]
    parsed = split_topic(topic)
    return DRONE_TOPIC_SCHEMAS.get(parsed[1]) if parsed else None


@dataclasses.dataclass
class _PendingCapture:
    log_time: int
    image: Any = None
    calibration: Any = None


class EventDecoder:
    """Turns a recording's messages, in file order, back into events.

    ``feed`` returns the completed event or None (a part of a Capture, a view such as
    /tf, or a topic that is not dmarl's). The messages one event was split into share the
    MCAP log time and sequence number, which is the join key. Raises RecordingError on a
    message that does not decode.
    """

    def __init__(self) -> None:
        self._pending: dict[tuple[str, int], _PendingCapture] = {}

    @property
    def pending_parts(self) -> int:
        """Captures started (image or calibration seen) whose dmarl.Features has not come."""
        return len(self._pending)

    def feed(self, topic: str, schema_name: str, log_time: int, sequence: int, data: bytes) -> Event | None:
        expected = expected_schema(topic)
        if expected is None:
            return None
        if schema_name != expected:
            raise RecordingError(f"topic {topic} has schema {schema_name!r}; dmarl writes {expected!r} there")
        try:
            msg = _PARSERS[schema_name].FromString(data)
            return self._event(topic, schema_name, log_time, sequence, msg)
        except (DecodeError, ValueError, TypeError) as e:
            raise RecordingError(f"message on {topic} at log time {log_time} does not decode: {e}") from None

    def _event(self, topic: str, schema_name: str, log_time: int, sequence: int, msg: Any) -> Event | None:
        parsed = split_topic(topic)
        if parsed is None:
            if schema_name == "foxglove.FrameTransform":
                return None  # a view of the pose in dmarl.Features
            return from_dmarl_message(_EVENT_BY_MESSAGE[schema_name], msg)
        drone, kind = parsed
        if kind in ("step", "features") and msg.drone != drone:
            raise ValueError(f"it names drone {msg.drone!r} on drone {drone!r}'s topic")
        if kind == "step":
            return from_dmarl_message(_EVENT_BY_MESSAGE[schema_name], msg)
        if kind == "visits":
            return from_grid(drone, msg)
        if kind == "pose":
            return None  # a view of the pose in dmarl.Features
        key = (drone, sequence)
        part = self._pending.get(key)
        if part is None or part.log_time != log_time:
            part = self._pending[key] = _PendingCapture(log_time)
        if kind == "image":
            part.image = msg
            return None
        if kind == "calibration":
            part.calibration = msg
            return None
        # kind == "features": the last part of a Capture
        del self._pending[key]
        if part.image is None or part.calibration is None:
            missing = "image" if part.image is None else "calibration"
            raise ValueError(f"its /{drone}/{missing} (same log time and sequence {sequence}) is missing")
        cal = part.calibration
        k = list(cal.K)
        if len(k) != 9:
            raise ValueError(f"/{drone}/calibration K has {len(k)} values, expected 9")
        return from_dmarl_message(
            Capture,
            msg,
            jpeg=part.image.data,
            width=cal.width,
            height=cal.height,
            fx=k[0],
            fy=k[4],
            cx=k[2],
            cy=k[5],
        )
