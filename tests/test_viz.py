"""The Rerun review: what `dmarl view --save` writes, read back with Rerun's own reader and
checked with `rerun rrd verify`; the pure helpers (colours, PLY reader, pacing)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from dmarl.cli import app
from dmarl.config import preset
from dmarl.errors import ConfigError, RecordingError
from dmarl.log import events as ev
from dmarl.log.mcap_io import open_recording
from dmarl.replay.replayer import Selection, recording_config, replay
from dmarl.viz import rerun_view as rv

GOLDEN = Path(__file__).resolve().parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap"
runner = CliRunner()


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def entities(path: Path) -> tuple[set[str], set[str], dict[str, int]]:
    """Entity paths, timelines and rows per entity of an .rrd's recording store."""
    reader = RrdReader(path)
    assert len(reader.blueprints()) == 1, "the default blueprint travels with the file"
    chunks = list(reader.stream().to_chunks())
    rows: dict[str, int] = {}
    for c in chunks:
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    return {c.entity_path for c in chunks}, {t for c in chunks for t in c.timeline_names}, rows


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("view") / GOLDEN.name
    shutil.copy(GOLDEN, src)
    out = src.with_suffix(".rrd")
    res = runner.invoke(app, ["view", str(src), "--save", str(out)])
    assert res.exit_code == 0, res.output
    assert "114 events" in res.output
    return out


def test_rrd_passes_rerun_verify(rrd: Path) -> None:
    proc = subprocess.run(
        [rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "verified without error" in proc.stdout + proc.stderr


def test_rrd_holds_scene_cameras_cells_heatmaps_and_series(rrd: Path) -> None:
    paths, timelines, rows = entities(rrd)
    for d in ("drone_0", "drone_1"):
        for p in (
            f"/world/{d}/camera",
            f"/world/{d}/camera/image",
            f"/world/{d}/camera/image/keypoints",
            f"/world/{d}/trajectory",
            f"/visits/{d}",
            f"/metrics/reward/{d}",
            f"/metrics/return/{d}",
            f"/metrics/new_features/{d}",
        ):
            assert p in paths, p
        # one reward point per step: 2 episodes x 10 steps, plus the static series style
        assert rows[f"/metrics/reward/{d}"] == 20 + 1
    for p in ("/world/scene/boxes", "/world/scene/ground", "/world/cells/plus_x", "/world/cells/plus_y"):
        assert p in paths
    assert "/metrics/database_size" in paths and "/events" in paths
    assert "/world/reconstruction" not in paths  # no point cloud beside this recording
    assert {"step", "log_time"} <= timelines
    assert "log_tick" not in timelines  # only the recording's own timelines


def test_point_cloud_beside_the_recording_is_shown(tmp_path: Path) -> None:
    src = tmp_path / GOLDEN.name
    shutil.copy(GOLDEN, src)
    pts = np.array([[0.0, 0.0, 0.5], [0.8, 0.6, 0.9], [-0.4, 0.2, 1.2]], dtype=np.float32)
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
    header += "property float x\nproperty float y\nproperty float z\n"
    header += "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    body = np.zeros(
        3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
    )
    body["x"], body["y"], body["z"], body["r"] = pts[:, 0], pts[:, 1], pts[:, 2], 200
    src.with_suffix(".ply").write_bytes(header.encode() + body.tobytes())
    res = rv.write_rrd(src, tmp_path / "out.rrd")
    assert res.cloud_points == 3 and res.cloud_note == ""
    paths, _, _ = entities(tmp_path / "out.rrd")
    assert "/world/reconstruction" in paths


def test_a_point_cloud_built_from_another_file_of_the_name_is_not_shown(tmp_path: Path) -> None:
    """A recording flown again under the name of one that was rebuilt showed the old cloud."""
    from dmarl.recon.recording import fingerprint

    src = tmp_path / GOLDEN.name
    shutil.copy(GOLDEN, src)
    src.with_suffix(".ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 1\n"
    )
    summary = src.with_suffix(".recon.json")
    summary.write_text(json.dumps({"source": fingerprint(src)}))
    assert rv.write_rrd(src, tmp_path / "a.rrd").cloud_points == 1  # built from this very file
    other = {**fingerprint(src), "size": 1, "sha256": "0" * 64}
    summary.write_text(json.dumps({"source": other}))
    res = runner.invoke(app, ["view", str(src), "--save", str(tmp_path / "b.rrd")])
    assert res.exit_code == 0, res.output
    assert "reconstruction" not in res.stdout and "built from another file" in res.stderr
    paths, _, _ = entities(tmp_path / "b.rrd")
    assert "/world/reconstruction" not in paths


@pytest.mark.parametrize(
    ("ply", "needle"),
    [
        (b"ply\nformat ascii 1.0\nelement vertex abc\nend_header\n", "unreadable PLY header line"),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nend_header\n",
            "vertices",
        ),
        (b"\x00\x01 not a ply at all", "is not a PLY file"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header", "ends at its header"),
    ],
)
def test_a_damaged_point_cloud_beside_the_recording_is_a_note_not_the_end_of_the_review(
    tmp_path: Path, ply: bytes, needle: str
) -> None:
    """A damaged <stem>.ply refused the whole `view` ('unreadable PLY vertices', nothing to
    do said), and a header line 'element vertex abc' ended it in a ValueError traceback."""
    src = tmp_path / GOLDEN.name
    shutil.copy(GOLDEN, src)
    src.with_suffix(".ply").write_bytes(ply)
    res = runner.invoke(app, ["view", str(src), "--save", str(tmp_path / "b.rrd")])
    assert res.exit_code == 0, res.output
    assert needle in res.stderr and f"not shown (`dmarl reconstruct {src}` rebuilds it)" in res.stderr
    paths, _, _ = entities(tmp_path / "b.rrd")
    assert "/world/reconstruction" not in paths
    assert src.with_suffix(".ply").read_bytes() == ply  # left as it was


def test_read_ply_ascii_and_errors(tmp_path: Path) -> None:
    p = tmp_path / "a.ply"
    p.write_text(
        "ply\nformat ascii 1.0\ncomment x\nelement vertex 2\nproperty double x\nproperty double y\n"
        "property double z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
        "1 2 3\n4 5 6\n"
    )
    xyz, rgb = rv.read_ply_points(p)
    assert xyz.tolist() == [[1, 2, 3], [4, 5, 6]] and rgb is None
    bad = tmp_path / "b.ply"
    bad.write_text("not a ply")
    with pytest.raises(RecordingError, match="not a PLY"):
        rv.read_ply_points(bad)


def test_visit_colors() -> None:
    c = rv.visit_colors([[0, 1, 2], [5, 10, 11]], max_visit=10)
    assert c.shape == (2, 3, 4)
    grey, first, second, tenth, over = c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2]
    assert grey[0] == grey[1] == grey[2]  # unvisited: grey
    assert tuple(over[:3]) == (215, 25, 28)  # beyond max_visit (reward -1): red
    # more visits, darker blue end of the ramp
    lum = [int(x[:3].astype(int).sum()) for x in (first, second, c[1, 0], tenth)]
    assert lum == sorted(lum, reverse=True) and len(set(lum)) == 4


def test_pacer_follows_log_time_at_the_rate() -> None:
    now = [100.0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    pacer = rv.Pacer(2.0, clock=lambda: now[0], sleep=sleep)
    for t in (0, 2_000_000_000, 4_000_000_000, 4_000_000_000):
        pacer(ev.Fault(t_ns=t, drone="", kind="k", message="m"))
    assert slept == [1.0, 1.0]  # 2 s of log time per second at rate 2
    fast = rv.Pacer(0.0, clock=lambda: 0.0, sleep=lambda s: slept.append(-1))
    fast(ev.Fault(t_ns=0, drone="", kind="k", message="m"))
    fast(ev.Fault(t_ns=10**12, drone="", kind="k", message="m"))
    assert slept == [1.0, 1.0]
    for bad in (-1.0, float("nan")):  # nan streamed at full speed, as 0 does
        with pytest.raises(ConfigError, match="bad rate"):
            rv.Pacer(bad)


def test_live_viewer_streams_a_replay(tmp_path: Path) -> None:
    rec = open_recording(GOLDEN)
    cfg = recording_config(rec)
    out = tmp_path / "live.rrd"
    viewer = rv.LiveViewer(GOLDEN, rec, cfg, 0.0, spawn=False, save=out)
    res = replay(rec, Selection(), observer=viewer.observe)
    viewer.close()
    assert viewer.events == res.events == 114
    paths, _, _ = entities(out)
    assert "/world/drone_1/camera/image" in paths


def test_overview_eye_looks_at_the_object_from_the_flown_faces() -> None:
    cfg = preset("tiny")
    eye, target = rv.overview_eye(cfg)
    assert eye[0] > target[0] and eye[1] > target[1] and eye[2] > target[2]  # drones on +x and +y


def test_view_refuses_a_save_path_that_is_not_rrd(tmp_path: Path) -> None:
    res = runner.invoke(app, ["view", str(GOLDEN), "--save", str(tmp_path / "x.png")])
    assert res.exit_code != 0
    assert isinstance(res.exception, ConfigError)


def test_view_save_takes_an_rrd_name_in_any_case(tmp_path: Path) -> None:
    """--save v.RRD was refused, while --heatmap takes .PNG."""
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_random_s2.mcap"
    out = tmp_path / "v.RRD"
    proc = subprocess.run(
        [sys.executable, "-m", "dmarl", "view", str(golden), "--save", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0
