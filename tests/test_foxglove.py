"""A recording opens in Foxglove as is: proved with an independent decoder.

Nothing of dmarl's reader is used here: the mcap library reads the file and
mcap_protobuf's DecoderFactory builds the message classes from the schemas embedded in it,
exactly what Foxglove (or any MCAP tool) does. The pictures, calibrations, camera poses,
transforms and grids must use Foxglove's well-known schemas, by name and by field.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

GOLDEN_DIR = Path(__file__).resolve().parent.parent / "recordings" / "golden"
WELL_KNOWN = {
    "image": CompressedImage,
    "calibration": CameraCalibration,
    "pose": PoseInFrame,
    "visits": Grid,
}
FACE_NORMALS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0)}


def decoded(path: Path) -> tuple[Any, list[tuple[str, Any, int]]]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        msgs = [(ch.topic, proto, msg.log_time) for _, ch, msg, proto in reader.iter_decoded_messages()]
    return summary, msgs


def quat_to_matrix(q: Any) -> np.ndarray[Any, Any]:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.fixture(scope="module")
def sweep() -> tuple[Any, list[tuple[str, Any, int]]]:
    return decoded(GOLDEN_DIR / "tiny_sweep_s1.mcap")


def test_every_channel_is_protobuf_with_its_schema_embedded(sweep: tuple[Any, Any]) -> None:
    summary, _ = sweep
    assert summary.channels
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "protobuf" and schema.encoding == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        names = {f"{f.package}.{m.name}" for f in fds.file for m in f.message_type}
        assert schema.name in names, (
            f"{ch.topic}: schema {schema.name} not defined by its embedded descriptors"
        )


def test_well_known_topics_use_foxglove_schemas_field_for_field(sweep: tuple[Any, Any]) -> None:
    summary, _ = sweep
    seen = set()
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        kind = "tf" if ch.topic == "/tf" else ch.topic.rsplit("/", 1)[-1]
        official = FrameTransform if kind == "tf" else WELL_KNOWN.get(kind)
        if official is None:
            continue
        seen.add(kind)
        assert schema.name == official.DESCRIPTOR.full_name
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        msg = next(m for f in fds.file for m in f.message_type if f"{f.package}.{m.name}" == schema.name)
        assert [(f.name, f.number, f.type) for f in msg.field] == [
            (f.name, f.number, f.type) for f in official.DESCRIPTOR.fields
        ]
    assert seen == {"image", "calibration", "pose", "visits", "tf"}


def test_pictures_calibrations_and_poses_decode_consistently(sweep: tuple[Any, Any]) -> None:
    _, msgs = sweep
    by_time: dict[tuple[str, int], dict[str, Any]] = collections.defaultdict(dict)
    tfs: dict[tuple[str, int], Any] = {}
    for topic, proto, t in msgs:
        parts = topic.split("/")
        if topic == "/tf":
            tfs[(proto.child_frame_id, t)] = proto
        elif len(parts) == 3 and parts[2] in ("image", "calibration", "pose"):
            by_time[(parts[1], t)][parts[2]] = proto
    assert len(by_time) >= 12
    faces = {"drone_0": "+x", "drone_1": "+y"}
    for (drone, t), parts in by_time.items():
        img, cal, pose = parts["image"], parts["calibration"], parts["pose"]
        assert img.format == "jpeg"
        rgb = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
        assert rgb is not None and rgb.shape == (cal.height, cal.width, 3) == (120, 160, 3)
        assert img.frame_id == cal.frame_id == f"{drone}/camera"
        k = np.array(cal.K).reshape(3, 3)
        assert k[0, 0] == 125.0 and k[1, 1] == 125.0 and (k[0, 2], k[1, 2]) == (80.0, 60.0) and k[2, 2] == 1.0
        assert len(cal.P) == 12 and cal.distortion_model == "plumb_bob"
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == t
        # the camera pose, as Foxglove reads it from /tf, matches the PoseInFrame
        tf = tfs[(img.frame_id, t)]
        assert tf.parent_frame_id == pose.frame_id == "world"
        p, q = pose.pose.position, pose.pose.orientation
        assert (tf.translation.x, tf.translation.y, tf.translation.z) == (p.x, p.y, p.z)
        assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1) < 1e-9
        # optical axis (camera +Z) looks at the drone's face and pitched down
        forward = quat_to_matrix(q)[:, 2]
        normal = np.array(FACE_NORMALS[faces[drone]], dtype=float)
        assert forward @ normal < -0.5 and forward[2] < -0.3
        # the camera stands in front of its face
        assert np.array([p.x, p.y, p.z]) @ normal > 1.0


def test_visit_grids_decode_as_foxglove_grids(sweep: tuple[Any, Any]) -> None:
    _, msgs = sweep
    grids = [(topic, proto) for topic, proto, _ in msgs if topic.endswith("/visits")]
    assert len(grids) == 12  # 2 drones x (start + 5 steps)
    last: dict[str, np.ndarray[Any, Any]] = {}
    for topic, g in grids:
        fields = {f.name: (f.offset, f.type) for f in g.fields}
        assert fields["visits"] == (0, 5)  # UINT32 at offset 0 (Foxglove NumericType UINT32 = 5)
        assert g.column_count == 3 and g.cell_stride == 12 and g.row_stride == 36
        assert len(g.data) == 2 * g.row_stride
        cells = np.frombuffer(
            g.data, dtype=np.dtype([("visits", "<u4"), ("episode", "<u4"), ("step", "<u4")])
        )
        last[topic] = cells["visits"].reshape(2, 3)
        assert g.frame_id == topic.split("/")[1] + "/grid"
    # a sweep of a 2x3 face visits every cell once
    assert all(np.array_equal(v, np.ones((2, 3))) for v in last.values())
