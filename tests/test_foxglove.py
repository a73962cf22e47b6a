"""A recording opens in Foxglove as is: proved with an independent decoder.

Nothing of dmarl's reader is used here: the mcap library reads the file and
mcap_protobuf's DecoderFactory builds the message classes from the schemas embedded in it,
exactly what Foxglove (or any MCAP tool) does. The pictures, calibrations, camera poses,
transforms and grids must use Foxglove's well-known schemas, by name and by field.
"""

from __future__ import annotations

import collections
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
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


# -- the readers of Foxglove's app and of Rerun, which share no code with mcap's Python package

MCAP_TS = Path(__file__).resolve().parent.parent / "tools" / "mcap_ts"
RECORDINGS = sorted(GOLDEN_DIR.rglob("*.mcap"))


@pytest.fixture(scope="session")
def recovered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recording as `dmarl recover` writes it, from a golden cut in its middle."""
    from dmarl.log.mcap_io import recover

    folder = tmp_path_factory.mktemp("recovered")
    data = (GOLDEN_DIR / "tiny_random_s2.mcap").read_bytes()
    cut = folder / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    recover(cut, folder / "recovered.mcap")
    return folder / "recovered.mcap"


@pytest.fixture(scope="session")
def mcap_ts() -> Callable[..., tuple[int, dict[str, Any]]]:
    """check(path, *args) -> (exit code, JSON) of tools/mcap_ts/check.mjs, which reads a
    recording with @mcap/core, the MCAP library of Foxglove's app, and protobufjs. Its
    packages (pinned by its package-lock.json) are installed with `npm ci` when missing."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are not installed: the check with Foxglove's MCAP library needs them")
    packages = json.loads((MCAP_TS / "package.json").read_text())["dependencies"]
    if not all((MCAP_TS / "node_modules" / name / "package.json").is_file() for name in packages):
        subprocess.run(
            [npm, "ci", "--silent", "--no-audit", "--no-fund"], cwd=MCAP_TS, check=True, timeout=600
        )

    def check(path: Path, *args: str) -> tuple[int, dict[str, Any]]:
        proc = subprocess.run(
            [node, str(MCAP_TS / "check.mjs"), str(path), *args], capture_output=True, text=True, timeout=120
        )
        assert proc.stdout, proc.stderr
        return proc.returncode, json.loads(proc.stdout)

    return check


def python_counts(path: Path) -> dict[str, int]:
    """Messages per topic, as mcap's Python reader counts them from the file's summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    return {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}


def logged_steps(path: Path) -> list[tuple[str, int, int, int, float]]:
    from dmarl.log import events as ev
    from dmarl.log.mcap_io import open_recording

    return [
        (e.drone, e.episode, e.step, e.action, e.reward)
        for e in open_recording(path).events()
        if isinstance(e, ev.Step)
    ]


@pytest.mark.parametrize("name", [str(p.relative_to(GOLDEN_DIR)) for p in RECORDINGS] + ["recovered"])
def test_foxglove_s_mcap_library_reads_every_message(
    name: str, recovered: Path, mcap_ts: Callable[..., tuple[int, dict[str, Any]]]
) -> None:
    path = recovered if name == "recovered" else GOLDEN_DIR / name
    rc, out = mcap_ts(path, "--steps")
    assert (rc, out["problems"]) == (0, [])
    assert {t: v["count"] for t, v in out["topics"].items()} == python_counts(path)
    assert "dmarl" in {m["name"] for m in out["metadata"]}
    schemas = {v["schema"] for v in out["topics"].values()}
    assert {"foxglove.CompressedImage", "foxglove.CameraCalibration", "foxglove.Grid"} <= schemas
    # the numbers a reviewer reads in Foxglove are the ones dmarl's own reader gives
    got = [(s["drone"], s["episode"], s["step"], s["action"], s["reward"]) for s in out["steps"]]
    assert got == logged_steps(path) and got


def test_foxglove_s_mcap_library_catches_a_flipped_bit_and_a_cut(
    tmp_path: Path, mcap_ts: Callable[..., tuple[int, dict[str, Any]]]
) -> None:
    data = bytearray((GOLDEN_DIR / "tiny_sweep_s1.mcap").read_bytes())
    data[len(data) // 2] ^= 0x10  # inside a chunk of pictures
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(data)
    rc, out = mcap_ts(flipped)
    assert rc == 1 and out["problems"]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((GOLDEN_DIR / "tiny_sweep_s1.mcap").read_bytes()[:-100])
    rc, out = mcap_ts(cut)
    assert rc == 1 and out["problems"]


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


@pytest.mark.parametrize("name", ["tiny_sweep_s1.mcap", "recovered"])
def test_rerun_s_mcap_loader_shows_pictures_cameras_and_decodes_dmarl_s_events(
    name: str, recovered: Path, tmp_path: Path
) -> None:
    """`rerun FILE.mcap` loads a recording with Rerun's own (Rust) MCAP reader: pictures become
    images, calibrations pinhole cameras, /tf transforms, and dmarl's events structured
    messages decoded through the schemas embedded in the file."""
    from rerun.chunk import RrdReader

    path = recovered if name == "recovered" else GOLDEN_DIR / name
    check = subprocess.run(
        [rerun_cli(), "mcap", "check", str(path)], capture_output=True, text=True, timeout=120
    )
    assert check.returncode == 0, check.stdout + check.stderr
    rows = [
        line.split() for line in check.stdout.splitlines() if line.split()[1:2] and line.split()[1].isdigit()
    ]
    assert rows and all(r[0] == "ok" for r in rows), check.stdout
    rrd = tmp_path / "converted.rrd"
    conv = subprocess.run(
        [rerun_cli(), "mcap", "convert", str(path), "-o", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert conv.returncode == 0, conv.stderr
    columns: dict[str, set[str]] = collections.defaultdict(set)
    counted: dict[tuple[str, str], int] = collections.Counter()
    steps = []
    for chunk in RrdReader(rrd).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns[chunk.entity_path] |= set(batch.schema.names)
        for col in batch.schema.names:
            counted[(chunk.entity_path, col)] += chunk.num_rows
        if "dmarl.Step:message" in batch.schema.names:
            for cell in batch.column("dmarl.Step:message").to_pylist():
                s = cell[0]
                steps.append((s["t_ns"], s["drone"], s["episode"], s["step"], s["action"], s["reward"]))
    counts = python_counts(path)
    for drone in ("drone_0", "drone_1"):
        assert counted[(f"/{drone}/image", "EncodedImage:blob")] == counts[f"/{drone}/image"]
        assert (
            counted[(f"/{drone}/calibration", "Pinhole:image_from_camera")] == counts[f"/{drone}/calibration"]
        )
        assert counted[(f"/{drone}/pose", "InstancePoses3D:quaternions")] == counts[f"/{drone}/pose"]
        assert counted[(f"/{drone}/visits", "foxglove.Grid:message")] == counts[f"/{drone}/visits"]
        assert counted[(f"/{drone}/features", "dmarl.Features:message")] == counts[f"/{drone}/features"]
    assert counted[("/tf", "Transform3D:quaternion")] == counts["/tf"]
    assert "dmarl.MissionStart:message" in columns["/dmarl/mission"]
    assert sorted(s[1:] for s in steps) == sorted(logged_steps(path)) and steps
