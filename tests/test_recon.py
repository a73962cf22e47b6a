"""dmarl reconstruct: pair selection, scoring, ground truth, the pipeline, the CLI, --all.

The end-to-end tests fly the ``tiny`` preset (2 drones, 2x3 cells, 160x120 pictures) with
the sweep policy and rebuild it with the defaults (known poses, CPU densification). At
160x120 the model's median error is about 1.3 cm, so its floor is stated at tau = 10 cm:
measured F-score 0.91 there (0.69 for the sparse points alone); the floor is 0.8. (The
640x480 paper-boxes figures are in docs/reconstruct.md.)
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from dmarl.cli import app
from dmarl.config import preset
from dmarl.core.geometry import Pose
from dmarl.errors import ReconstructionError
from dmarl.log.mcap_io import open_recording
from dmarl.recon import pairs, scoring, truth
from dmarl.recon.data import ImageInput, Intrinsics, ReconOptions
from dmarl.recon.pipeline import choose_modes, reconstruct
from dmarl.recon.recording import Outputs, rebuild_recording
from dmarl.world.render import ViewCache
from dmarl.world.scene import build_scene

TINY_TAU_M = 0.1
TINY_FSCORE_FLOOR = 0.8

runner = CliRunner()


# ----------------------------------------------------------------------------- pure parts


def test_exhaustive_pairs_are_every_pair() -> None:
    assert pairs.exhaustive_pairs(4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


def test_spatial_pairs_take_nearest_and_skip_opposite_views() -> None:
    # a row of 10 cameras 1 m apart looking +y, and one far camera looking -y at the same spot
    centers = np.array([[x, 0.0, 0.0] for x in range(10)] + [[0.5, 0.0, 0.0]])
    axes = np.array([[0.0, 1.0, 0.0]] * 10 + [[0.0, -1.0, 0.0]])
    got = pairs.spatial_pairs(centers, axes, neighbors=2, max_angle_deg=90.0)
    assert all(i < j for i, j in got)
    assert len(got) <= 11 * 2
    assert (4, 5) in got and (5, 6) in got and (3, 5) not in got and (0, 9) not in got
    assert not any(10 in p for p in got), "a camera looking the other way is never paired"
    assert len(pairs.spatial_pairs(centers, axes, neighbors=2)) > len(got)


def test_sequential_pairs_stay_within_a_drone_in_time_order() -> None:
    groups = ["a", "b", "a", "b", "a"]
    times = [0, 0, 2, 1, 1]
    got = pairs.sequential_pairs(groups, times, overlap=1)
    # drone a in time order: 0 (t0), 4 (t1), 2 (t2); drone b: 1, 3
    assert got == [(0, 4), (1, 3), (2, 4)]


def test_nearest_within_equals_brute_force() -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, size=(300, 3))
    r = rng.uniform(-1, 1, size=(200, 3))
    d, i = scoring.nearest_within(q, r, 0.3)
    full = np.linalg.norm(q[:, None] - r[None], axis=2)
    best = full.min(1)
    near = best < 0.3
    np.testing.assert_allclose(d[near], best[near])
    np.testing.assert_array_equal(i[near], full.argmin(1)[near])
    assert np.all(np.isinf(d[~near])) and np.all(i[~near] == -1)


def test_umeyama_recovers_a_similarity() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    q = rng.normal(size=4)
    rot = Pose.from_quat_xyzw(q, np.zeros(3)).rotation
    dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 0.5])
    sim = scoring.umeyama(src, dst)
    assert sim.scale == pytest.approx(2.5)
    np.testing.assert_allclose(sim.apply(src), dst, atol=1e-9)
    err, _ = scoring.center_error(src, dst)
    assert err.median_m < 1e-9
    with pytest.raises(ValueError, match="collinear"):
        scoring.umeyama(np.outer(np.arange(5.0), [1.0, 0.0, 0.0]), np.outer(np.arange(5.0), [0.0, 1.0, 0.0]))


def test_score_cloud_perfect_and_shifted() -> None:
    g = np.linspace(0, 1, 51)
    yy, zz = np.meshgrid(g, g)
    samples = np.stack([np.zeros(yy.size), yy.ravel(), zz.ravel()], axis=1)
    labels = np.array(["+x"] * len(samples))
    perfect = scoring.score_cloud(samples, np.zeros(len(samples)), samples, labels, 0.02)
    assert perfect.fscore == pytest.approx(1.0) and perfect.accuracy_m == 0.0
    half = samples[samples[:, 1] <= 0.5]
    s = scoring.score_cloud(half, np.zeros(len(half)), samples, labels, 0.02)
    assert s.precision == 1.0 and 0.5 < s.completeness < 0.56
    shifted = samples + np.array([0.05, 0.0, 0.0])
    bad = scoring.score_cloud(
        shifted, np.full(len(samples), 0.05), samples, labels, 0.02, assign_radius_m=0.1
    )
    assert bad.precision == 0.0 and bad.completeness == 0.0 and bad.fscore == 0.0
    assert bad.faces["+x"].accuracy_m == pytest.approx(0.05)


def test_seen_reference_is_the_flown_side_only() -> None:
    cfg = preset("tiny")
    scene = build_scene(cfg)
    cache = ViewCache(cfg, scene)
    poses = [cache.pose("+x", (r, c)) for r in range(cfg.grid.rows) for c in range(cfg.grid.cols)]
    cam = cfg.camera
    k = Intrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    ref = truth.seen_reference(scene, poses, k, 0.02)
    labels = set(ref.labels.tolist())
    assert "+x" in labels
    assert labels <= {"+x", "top", "+y", "-y"}, "the far side is never seen from +x"
    assert "-x" not in labels and "ground" not in labels
    # everything seen lies on the true surface
    assert scene.distance_to_surface(ref.samples).max() < 1e-9


def _image(name: str, pose: Pose | None) -> ImageInput:
    return ImageInput(name=name, rgb=np.zeros((4, 4, 3), dtype=np.uint8), pose=pose)


def test_choose_modes_prefers_known_poses_and_explains() -> None:
    pose = Pose(np.eye(3), np.zeros(3))
    with_poses = [_image(f"{i}.png", pose) for i in range(5)]
    p, q, why = choose_modes(with_poses, ReconOptions())
    assert (p, q) == ("known", "exhaustive") and "poses known" in why
    many = [_image(f"{i}.png", pose) for i in range(100)]
    assert choose_modes(many, ReconOptions())[1] == "spatial"
    no_pose = [_image(f"{i}.png", None) for i in range(100)]
    assert choose_modes(no_pose, ReconOptions())[:2] == ("free", "sequential")
    with pytest.raises(ReconstructionError, match="--poses known needs every picture's pose"):
        choose_modes(no_pose, ReconOptions(poses="known"))
    with pytest.raises(ReconstructionError, match="--pairs spatial needs recorded positions"):
        choose_modes(no_pose, ReconOptions(pairs="spatial"))


# ----------------------------------------------------------------------------- end to end


def _fly(tmp: Path, name: str, extra: list[str]) -> Path:
    out = tmp / f"{name}.mcap"
    result = runner.invoke(app, ["fly", *extra, "--policy", "sweep", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def tiny_rec(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    folder = tmp_path_factory.mktemp("recs")
    rec = _fly(folder, "tiny", ["--preset", "tiny"])
    result = runner.invoke(app, ["reconstruct", str(rec), "--tau", str(TINY_TAU_M), "--json"])
    assert result.exit_code == 0, result.output
    return rec, json.loads(result.output)


def test_tiny_recording_reconstructs_every_picture(tiny_rec: tuple[Path, dict[str, Any]]) -> None:
    rec, s = tiny_rec
    assert s["pictures"] == s["registered"] == 12
    assert s["poses"] == "known" and s["connected"] is True
    assert isinstance(s["points"], int) and s["points"] > 100
    assert isinstance(s["fscore"], float) and s["fscore"] >= TINY_FSCORE_FLOOR
    for key in ("completeness", "accuracy_m", "mean_reprojection_error_px", "mean_track_length", "seconds"):
        assert key in s
    assert set(s["seconds"]) >= {"extract", "match", "map"}
    out = Outputs.beside(rec)
    assert (out.project / "sparse" / "0" / "points3D.bin").is_file()
    assert (out.project / "database.db").is_file() and len(list((out.project / "images").iterdir())) == 12
    assert json.loads(out.summary.read_text())["points"] == s["points"]
    from dmarl.recon.ply import read_ply

    xyz, rgb = read_ply(out.ply)
    assert len(xyz) == s["cloud_points"] and rgb.dtype == np.uint8
    assert s["dense"] == "cpu" and s["cloud_points"] == s["points"] + s["dense_points"]


def test_all_skips_up_to_date_models(tiny_rec: tuple[Path, dict[str, Any]]) -> None:
    from dmarl.recon.batch import rebuild_all

    rec, s = tiny_rec
    opts = ReconOptions()
    rows = rebuild_all(rec.parent, options=opts, tau_m=TINY_TAU_M)
    assert [(Path(r.recording).name, r.status) for r in rows] == [("tiny.mcap", "up-to-date")]
    assert rows[0].points == s["points"]
    st = rec.stat()
    os.utime(rec, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # touched, same bytes
    assert rebuild_all(rec.parent, options=opts, tau_m=TINY_TAU_M)[0].status == "up-to-date"
    result = runner.invoke(app, ["reconstruct", str(rec.parent), "--all", "--tau", str(TINY_TAU_M)])
    assert result.exit_code == 0, result.output
    assert "up-to-date" in result.output and "tiny.mcap" in result.output


def test_a_stopped_rebuild_is_never_up_to_date_and_two_at_once_are_refused(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import fcntl

    from dmarl.recon import recording
    from dmarl.recon.batch import rebuild_all

    rec = Path(shutil.copy(tiny_rec[0], tmp_path / "t.mcap"))
    opts = ReconOptions()
    rebuild_recording(rec, options=opts, tau_m=TINY_TAU_M)
    outputs = recording.Outputs.beside(rec, None)
    assert outputs.summary.is_file()

    def stopped(*a: Any, **k: Any) -> None:
        raise KeyboardInterrupt  # Ctrl-C in the middle: the old model half torn down

    monkeypatch.setattr(recording, "_run", stopped)
    with pytest.raises(KeyboardInterrupt):
        rebuild_recording(rec, options=opts, tau_m=TINY_TAU_M)
    monkeypatch.undo()
    assert not outputs.summary.exists()  # so --all rebuilds it instead of trusting it
    assert [r.status for r in rebuild_all(tmp_path, options=opts, tau_m=TINY_TAU_M)] == ["built"]
    fd = os.open(outputs.project, os.O_RDONLY)  # another rebuild holds the folder
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ReconstructionError, match="another dmarl reconstruct is writing"):
            rebuild_recording(rec, options=opts, tau_m=TINY_TAU_M)
    finally:
        os.close(fd)
    assert outputs.summary.is_file()  # the refused one touched nothing


def test_a_failed_rebuild_leaves_nothing_of_the_old_model_behind(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A rebuild that failed took the old summary (and, from its write stage on, sparse/ and
    dense/) away but kept the old PLY, which `dmarl view` then showed as the recording's
    model. A failed rebuild now leaves none of the old model: not the PLY, nor the COLMAP
    parts, also when it fails before the pipeline writes anything."""
    from dmarl.recon import pipeline
    from dmarl.viz.rerun_view import cloud_path

    rec = Path(shutil.copy(tiny_rec[0], tmp_path / "t.mcap"))
    outputs = Outputs.beside(rec)
    args = ["reconstruct", str(rec), "--tau", str(TINY_TAU_M)]

    def fails(*a: Any, **k: Any) -> None:
        raise ReconstructionError("no model this time")

    # before the project is touched; after the new sparse/0 is written, before the PLY
    for stage in ("_check_inputs", "_dense"):
        assert runner.invoke(app, args).exit_code == 0
        assert outputs.ply.is_file() and (outputs.project / "dense").is_dir()
        monkeypatch.setattr(pipeline, stage, fails)
        r = runner.invoke(app, args)
        monkeypatch.undo()
        assert r.exit_code == 1 and str(r.exception) == "no model this time", (stage, r.output)
        assert not outputs.summary.exists(), stage
        assert not outputs.ply.exists() and not cloud_path(rec).exists(), stage  # what dmarl view shows
        assert not (outputs.project / "dense").exists(), stage
        if stage == "_check_inputs":
            left = sorted(p.name for p in outputs.project.iterdir())
            assert left == [], left  # no old sparse/, images/, database.db either
    assert runner.invoke(app, args).exit_code == 0 and outputs.ply.is_file()  # and builds again


def test_dense_cuda_without_cuda_is_refused_before_any_work_and_keeps_the_old_model(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """It failed only after extraction, matching and mapping, and took the old model away."""
    from dmarl.recon import colmap, pipeline

    rec = Path(shutil.copy(tiny_rec[0], tmp_path / "t.mcap"))
    outputs = Outputs.beside(rec)
    args = ["reconstruct", str(rec), "--tau", str(TINY_TAU_M)]
    assert runner.invoke(app, args).exit_code == 0
    before = {p: p.read_bytes() for p in (outputs.ply, outputs.summary)}
    monkeypatch.setattr(colmap, "has_cuda", lambda: False)
    monkeypatch.setattr(pipeline, "_check_inputs", lambda *a: pytest.fail("the rebuild started"))
    r = runner.invoke(app, [*args, "--dense", "cuda"])
    assert r.exit_code == 1 and str(r.exception) == pipeline.CUDA_MISSING, r.output
    assert {p: p.read_bytes() for p in before} == before


def test_all_shows_each_rebuilds_notes_in_its_table(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rec, _ = tiny_rec
    shutil.copy(rec, tmp_path / "t.mcap")
    (tmp_path / "not-a-folder").write_text("")
    monkeypatch.setenv("DMARL_CACHE_DIR", str(tmp_path / "not-a-folder"))  # an unusable store: a note
    result = runner.invoke(app, ["reconstruct", str(tmp_path), "--all", "--tau", str(TINY_TAU_M)])
    assert result.exit_code == 0, result.output
    assert "t.mcap: SIFT not kept between rebuilds" in " ".join(result.output.split())


def _half(rec: Path, out: Path) -> Path:
    """The first half of a recording: what a killed writer leaves (``dmarl recover`` mends it)."""
    data = rec.read_bytes()
    out.write_bytes(data[: len(data) // 2])
    return out


def test_all_refuses_the_recordings_reconstruct_refuses(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """--all gives each recording the single command's verdict: a cut-off one is refused in
    the single command's one line (naming `dmarl recover`), nothing of its model is written,
    the others are built, and the command exits 1 as for a failed rebuild."""
    rec, s = tiny_rec
    shutil.copy(rec, tmp_path / "a.mcap")
    half = _half(rec, tmp_path / "half.mcap")
    single = runner.invoke(app, ["reconstruct", str(half), "--tau", str(TINY_TAU_M)])
    assert single.exit_code == 1 and "dmarl recover" in str(single.exception)
    result = runner.invoke(  # two worker processes
        app, ["reconstruct", str(tmp_path), "--all", "--jobs", "2", "--tau", str(TINY_TAU_M), "--json"]
    )
    assert result.exit_code == 1, result.output
    rows = {Path(r["recording"]).name: r for r in json.loads(result.output)}
    assert rows["a.mcap"]["status"] == "built" and rows["a.mcap"]["points"] == s["points"]
    assert rows["half.mcap"]["status"] == "refused"
    assert rows["half.mcap"]["message"] == str(single.exception)
    assert not Outputs.beside(half).project.exists() and not Outputs.beside(half).summary.exists()
    table = runner.invoke(app, ["reconstruct", str(tmp_path), "--all", "--tau", str(TINY_TAU_M)])
    assert table.exit_code == 1
    text = " ".join(table.output.split())
    assert "a.mcap │ up-to-date" in text and "half.mcap │ refused" in text
    assert f"half.mcap: {single.exception}" in text


def test_all_refuses_each_mcap_entry_that_is_no_recording_in_a_line(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """--all skipped a broken `*.mcap` link and a folder named `x.mcap` without a word (and
    exited 0): each is a refused row now, its line saying what the entry is and what to do,
    nothing of a model is written for it, and the command exits 1."""
    rec, s = tiny_rec
    shutil.copy(rec, tmp_path / "a.mcap")
    (tmp_path / "gone.mcap").symlink_to(tmp_path / "moved" / "gone.mcap")
    (tmp_path / "x.mcap").mkdir()
    args = ["reconstruct", str(tmp_path), "--all", "--tau", str(TINY_TAU_M)]
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 1, result.output
    rows = {Path(r["recording"]).name: r for r in json.loads(result.output)}
    assert rows["a.mcap"]["status"] == "built" and rows["a.mcap"]["points"] == s["points"]
    gone, folder = rows["gone.mcap"], rows["x.mcap"]
    assert gone["status"] == "refused" and folder["status"] == "refused"
    assert "is a link to" in gone["message"] and "which does not exist" in gone["message"]
    assert "is a folder, not a recording" in folder["message"]
    for name in ("gone.mcap", "x.mcap"):
        assert not Outputs.beside(tmp_path / name).project.exists()
    table = runner.invoke(app, args)
    assert table.exit_code == 1
    text = " ".join(table.output.split())
    assert "a.mcap │ up-to-date" in text and "gone.mcap │ refused" in text and "x.mcap │ refused" in text
    assert f"x.mcap: {folder['message']}" in text and f"gone.mcap: {gone['message']}" in text
    (tmp_path / "a.mcap").unlink()  # nothing else: the rows still, not "holds no .mcap recordings"
    only = runner.invoke(app, [*args, "--json"])
    assert only.exit_code == 1, only.output
    assert [r["status"] for r in json.loads(only.output)] == ["refused", "refused"]


def test_a_model_built_before_the_check_is_up_to_date_only_for_a_sound_recording(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """A summary of version 1 was written for cut-off recordings too: --all asks the doctor
    before calling its model up to date, and leaves the old model where it is."""
    from dmarl.recon.batch import rebuild_all
    from dmarl.recon.recording import fingerprint

    rec, s = tiny_rec
    half = _half(rec, tmp_path / "half.mcap")
    shutil.copy(rec, tmp_path / "a.mcap")
    for src in (tmp_path / "a.mcap", half):  # models as the old code left them
        built, there = Outputs.beside(rec), Outputs.beside(src)
        shutil.copytree(built.project, there.project)
        shutil.copy(built.ply, there.ply)
        old = json.loads(built.summary.read_text())
        old.update(summary_version=1, source=fingerprint(src))
        there.summary.write_text(json.dumps(old))
    rows = rebuild_all(tmp_path, tau_m=TINY_TAU_M)
    assert [(Path(r.recording).name, r.status) for r in rows] == [
        ("a.mcap", "up-to-date"),
        ("half.mcap", "refused"),
    ]
    assert rows[0].points == s["points"] and "dmarl recover" in rows[1].message
    assert json.loads(Outputs.beside(half).summary.read_text())["summary_version"] == 1  # kept


@pytest.mark.slow
def test_all_builds_in_parallel_worker_processes(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """Worker processes build exactly the model this process builds with the same options.

    COLMAP is deterministic for a fixed seed only on one thread: with more, the order its
    threads finish in changes a few points from run to run (measured here under CPU load: 1
    build in 15 with all cores had 619 points instead of 618; 20 of 20 on one thread agreed).
    So both sides build on one COLMAP thread.
    """
    from dmarl.recon.batch import rebuild_all

    rec, _ = tiny_rec
    one_thread = ReconOptions(num_threads=1)
    (tmp_path / "ref").mkdir()
    reference = rebuild_recording(
        shutil.copy(rec, tmp_path / "ref" / "tiny.mcap"), options=one_thread, tau_m=TINY_TAU_M
    )
    for name in ("a.mcap", "b.mcap"):
        (tmp_path / name).write_bytes(rec.read_bytes())
    (tmp_path / "notes.txt").write_text("not a recording")
    rows = rebuild_all(tmp_path, options=one_thread, tau_m=TINY_TAU_M, jobs=2)
    assert [(Path(r.recording).name, r.status) for r in rows] == [("a.mcap", "built"), ("b.mcap", "built")]
    assert all(r.registered == 12 and r.points == reference["points"] for r in rows)
    assert all(r.fscore == reference["fscore"] for r in rows)
    assert (tmp_path / "a.ply").is_file() and (tmp_path / "b.colmap" / "sparse" / "0").is_dir()


def test_a_stopped_batch_stops_its_running_rebuilds(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """Ctrl-C or SIGTERM at the command alone used to wait, at the pool's shutdown, for every
    rebuild still running or queued to finish; they are now stopped with it, and a stopped
    rebuild leaves no summary, so the next --all rebuilds it."""
    import multiprocessing

    from dmarl.recon.batch import rebuild_all

    rec, _ = tiny_rec
    names = ("a.mcap", "b.mcap", "c.mcap")  # two workers: c waits for the first to finish
    for name in names:
        (tmp_path / name).write_bytes(rec.read_bytes())
    done: list[str] = []

    def stop(row: Any) -> None:  # the stop arrives as the first model is done
        done.append(Path(row.recording).name)
        raise KeyboardInterrupt

    def workers() -> set[int]:  # pids of this process's worker processes (other tests' pools too)
        return {p.pid for p in multiprocessing.active_children() if p.pid is not None}

    def running(pid: int) -> bool:  # a process that ended, reaped or not, is not running
        try:
            return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
        except OSError:
            return False

    before = workers()
    with pytest.raises(KeyboardInterrupt):
        rebuild_all(tmp_path, options=ReconOptions(num_threads=1), tau_m=TINY_TAU_M, jobs=2, on_done=stop)
    deadline = time.monotonic() + 20  # killed at once; allowing for the kernel on a loaded machine
    while any(running(pid) for pid in workers() - before) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(running(pid) for pid in workers() - before)  # the batch's workers are gone
    summaries = [name for name in names if Outputs.beside(tmp_path / name).summary.exists()]
    # the model reported done keeps its summary; the other running one (a and b are the same
    # rebuild, started together) may have finished in its worker just before the stop reached
    # it, and then its summary is whole (written by rename); c, queued until a worker was
    # free, was stopped seconds before it could finish and left none
    assert set(done) <= set(summaries) <= {"a.mcap", "b.mcap"} and len(done) == 1
    for name in summaries:
        assert json.loads(Outputs.beside(tmp_path / name).summary.read_text())["registered"] == 12


def test_an_error_in_a_batch_lets_the_other_rebuilds_finish(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """Only a stop ends the running rebuilds: after an unexpected error (a full disk, say) the
    others still finish and write their models, so the next --all skips them."""
    from dmarl.recon.batch import rebuild_all

    rec, _ = tiny_rec
    names = ("a.mcap", "b.mcap", "c.mcap")
    for name in names:
        (tmp_path / name).write_bytes(rec.read_bytes())

    def fail(row: Any) -> None:
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space"):
        rebuild_all(tmp_path, options=ReconOptions(num_threads=1), tau_m=TINY_TAU_M, jobs=2, on_done=fail)
    assert all(Outputs.beside(tmp_path / name).summary.exists() for name in names)


def test_all_on_ray_runs_as_many_rebuilds_at_once_as_jobs(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A local Ray instance gets --jobs CPUs, not one per recording: each rebuild already
    has its cores / jobs threads (a folder of 4 recordings on 2 cores ran 4 rebuilds at once:
    a tiny one took 2.8-4.2 s instead of 0.4-0.6 s)."""
    from dmarl import parallel
    from dmarl.recon.batch import rebuild_all

    rec, _ = tiny_rec
    for name in ("a.mcap", "b.mcap", "c.mcap"):
        (tmp_path / name).write_bytes(rec.read_bytes())
    asked: list[tuple[str, int, int]] = []

    def in_process(
        fn: Any, tasks: Any, engine: str = "process", workers: int = 1, on_done: Any = None
    ) -> Any:
        asked.append((engine, workers, len(tasks)))
        return [fn(t) for t in tasks]

    monkeypatch.setattr(parallel, "run_tasks", in_process)
    rows = rebuild_all(tmp_path, options=ReconOptions(num_threads=1), tau_m=TINY_TAU_M, jobs=2, engine="ray")
    assert asked == [("ray", 2, 3)] and [r.status for r in rows] == ["built"] * 3
    asked.clear()
    rebuild_all(tmp_path, tau_m=TINY_TAU_M, force=True, engine="ray")  # the default: cores / 2
    assert asked == [("ray", max(1, min(3, (os.cpu_count() or 1) // 2)), 3)]


@pytest.mark.slow
def test_all_runs_on_a_local_ray_instance(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ray workers build the model this process builds on one thread (see the test above:
    only one COLMAP thread is deterministic; CI once saw 598 points against 618 when this
    process used both cores and the workers one each)."""

    rec, _ = tiny_rec
    (tmp_path / "ref").mkdir()
    ref = shutil.copy(rec, tmp_path / "ref" / "tiny.mcap")
    reference = rebuild_recording(ref, options=ReconOptions(num_threads=1), tau_m=TINY_TAU_M)
    for name in ("a.mcap", "b.mcap"):
        (tmp_path / name).write_bytes(rec.read_bytes())
    half = _half(rec, tmp_path / "half.mcap")  # refused in its task, as by the single command
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    result = runner.invoke(
        app,
        [
            *("reconstruct", str(tmp_path), "--all", "--engine", "ray"),
            *("--jobs", "2", "--threads", "1", "--tau", str(TINY_TAU_M)),
        ],
    )
    assert result.exit_code == 1, result.output
    text = " ".join(result.output.split())
    assert "a.mcap │ built" in text and "b.mcap │ built" in text and "failed" not in text
    assert "half.mcap │ refused" in text
    assert f"half.mcap: {half} is incomplete" in text and "`dmarl recover`" in text
    assert not Outputs.beside(half).summary.exists()
    for name in ("a", "b"):
        summary = json.loads((tmp_path / f"{name}.recon.json").read_text())
        assert summary["registered"] == 12 and summary["points"] == reference["points"]
        assert summary["fscore"] == reference["fscore"]
    from dmarl.parallel import ray_shutdown

    ray_shutdown()


# ----------------------------------------------------------------------------- SIFT kept


def _cloud_and_model(summary: dict[str, Any]) -> tuple[bytes, dict[str, Any]]:
    """The point cloud's bytes and the summary without what differs between rebuilds of the
    same pictures into other folders (paths, timings, where SIFT came from)."""
    skip = {"seconds", "cpu_seconds", "ply", "project", "model_dir", "sift_from_store"}
    return Path(summary["ply"]).read_bytes(), {k: v for k, v in summary.items() if k not in skip}


def test_a_second_rebuild_reads_the_pictures_sift_back_and_builds_the_same_model(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dmarl.features import cv
    from dmarl.world.store import ViewStore

    rec, _ = tiny_rec
    store = ViewStore(tmp_path / "store")
    opts = ReconOptions(num_threads=1)  # COLMAP's model is reproducible bit for bit on one thread
    off = rebuild_recording(rec, tmp_path / "off", opts, TINY_TAU_M, store=None)
    first = rebuild_recording(rec, tmp_path / "first", opts, TINY_TAU_M, store=store)
    assert off["sift_from_store"] == first["sift_from_store"] == 0
    assert store.info().entries == {"sift": 12}

    def no_sift(*args: object, **kwargs: object) -> None:
        raise AssertionError("SIFT extracted although every picture's is stored")

    with monkeypatch.context() as m:
        m.setattr(cv, "extract_sift", no_sift)
        second = rebuild_recording(rec, tmp_path / "second", opts, TINY_TAU_M, store=store)
    assert second["sift_from_store"] == 12
    assert _cloud_and_model(second) == _cloud_and_model(first) == _cloud_and_model(off)
    # other settings are other pictures' SIFT: described afresh, kept beside
    fewer = rebuild_recording(
        rec, tmp_path / "fewer", replace(opts, max_features=300), TINY_TAU_M, store=store
    )
    assert fewer["sift_from_store"] == 0 and store.info().entries == {"sift": 24}


def test_a_damaged_or_foreign_sift_entry_is_described_again(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    from dmarl.recon import known
    from dmarl.recon.recording import load_pictures
    from dmarl.world.store import ViewStore

    rec, _ = tiny_rec
    store = ViewStore(tmp_path / "store")
    opts = ReconOptions()
    images = load_pictures(rec).images
    want, n = known.opencv_sift(images, opts, None)
    assert n == 0
    assert known.opencv_sift(images, opts, store)[1] == 0
    keys = [known.sift_key(im, opts) for im in images]
    # a cut entry fails its checksum; an entry of another layout passes it but is not SIFT
    path = store.path("sift", keys[0])
    path.write_bytes(path.read_bytes()[:-9])
    store.put("sift", keys[1], {"keypoints": np.zeros((5, 3), np.float32), "descriptors": np.zeros((5, 128))})
    store.put("sift", keys[2], {"keypoints": np.zeros((5, 4), np.float32)})
    got, n = known.opencv_sift(images, opts, store)
    assert n == len(images) - 3
    for (kw, dw), (kg, dg) in zip(want, got, strict=True):
        assert kg.dtype == dg.dtype == np.float32
        assert np.array_equal(kw, kg) and np.array_equal(dw, dg)
    assert known.opencv_sift(images, opts, store)[1] == len(images)  # both replaced by good ones


def test_sift_is_keyed_by_the_picture_bytes_and_the_settings(tiny_rec: tuple[Path, dict[str, Any]]) -> None:
    from dmarl.features import cv
    from dmarl.recon import known
    from dmarl.recon.recording import load_pictures

    im = load_pictures(tiny_rec[0]).images[0]
    assert im.jpeg is not None
    opts = ReconOptions()
    key = known.sift_key(im, opts)
    assert key == known.sift_key(replace(im, name="other.jpg", face="", pose=None), opts)  # only the bytes
    rgb = cv.decode_jpeg(im.jpeg)
    others = {
        known.sift_key(replace(im, jpeg=im.jpeg[:-1] + bytes([im.jpeg[-1] ^ 1])), opts),
        known.sift_key(replace(im, jpeg=None, rgb=rgb), opts),
        known.sift_key(replace(im, jpeg=None, rgb=np.ascontiguousarray(rgb[:, :-1])), opts),
        known.sift_key(im, replace(opts, sift_contrast=0.04)),
        known.sift_key(im, replace(opts, max_features=100)),
    }
    assert key not in others and len(others) == 5
    # OpenCV's SSE, AVX2 and AVX-512 SIFT differ in their bits: levels switched off are
    # another machine's SIFT
    from dmarl.world import store

    assert known._SOURCE
    saved = list(known._SOURCE)
    try:
        known._SOURCE.clear()
        os.environ["OPENCV_CPU_DISABLE"] = "AVX2"
        assert "opencv-without:AVX2" in store.dispatch_levels()
        assert known.sift_key(im, opts) != key
    finally:
        os.environ.pop("OPENCV_CPU_DISABLE", None)
        known._SOURCE[:] = saved
    assert known.sift_key(im, opts) == key


def test_a_rebuild_goes_on_without_a_usable_store(
    tiny_rec: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    full_disk_under: Callable[[Path], None],
) -> None:
    from dmarl.errors import CacheError
    from dmarl.recon import known
    from dmarl.recon.recording import load_pictures
    from dmarl.world.store import ViewStore

    rec, _ = tiny_rec
    blocked = tmp_path / "a-file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("DMARL_CACHE_DIR", str(blocked))
    result = runner.invoke(
        app, ["reconstruct", str(rec), "--out", str(tmp_path / "m"), "--tau", str(TINY_TAU_M)]
    )
    assert result.exit_code == 0, result.output
    assert "note: SIFT not kept between rebuilds: view store folder" in result.output
    assert "Traceback" not in result.output
    # a store that fails its writes (a full disk): the same features, nothing kept, one note
    store = ViewStore(tmp_path / "store")
    full_disk_under(store.root)
    images = load_pictures(rec).images
    notes: list[str] = []
    got, n = known.opencv_sift(images, ReconOptions(), store, notes)
    want, _ = known.opencv_sift(images, ReconOptions(), None)
    assert n == 0 and all(np.array_equal(a[1], b[1]) for a, b in zip(got, want, strict=True))
    assert store.info().entries == {} and store.stats.unwritable == 1, store.stats
    assert len(notes) == 1, notes
    assert notes[0].startswith(f"SIFT not kept between rebuilds: view store folder {store.root} cannot take")
    assert "No space left on device" in notes[0], notes

    def full(*args: object) -> None:
        raise CacheError("disk full")

    # a store that fails its reads (an unreadable folder): every picture described again
    kept = ViewStore(tmp_path / "kept")
    known.opencv_sift(images, ReconOptions(), kept)
    monkeypatch.setattr(kept, "get", full)
    notes.clear()
    got, n = known.opencv_sift(images, ReconOptions(), kept, notes)
    assert n == 0 and notes[0] == "SIFT not read from the view store: disk full"
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(got, want, strict=True))


def test_featureless_scene_gives_a_clear_error(tmp_path: Path) -> None:
    cfg = preset("tiny")
    toml = tmp_path / "flat.toml"
    toml.write_text('preset = "tiny"\n[scene]\nfeatureless = true\n')
    rec = _fly(tmp_path, "flat", ["--config", str(toml)])
    with pytest.raises(ReconstructionError, match=r"no usable pictures.*featureless"):
        from dmarl.recon.recording import rebuild_recording

        rebuild_recording(rec)
    assert cfg.scene.featureless is False


def test_cli_prints_one_line_for_a_recording_without_pictures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from dmarl.cli import main
    from dmarl.learning.policies import load_policy
    from dmarl.log import events as ev
    from dmarl.log.mcap_io import RecordingWriter
    from dmarl.mission import Mission, recording_metadata

    cfg = preset("tiny")
    rec = tmp_path / "empty.mcap"
    policy = load_policy("sweep", cfg)
    with RecordingWriter(rec, recording_metadata(cfg, policy)) as w:  # a mission that never flew
        mission = Mission(cfg, policy, sink=w)
        mission.start()
        mission.finish("link_lost")
    assert [type(e) for e in open_recording(rec).events()] == [ev.MissionStart, ev.MissionEnd]
    monkeypatch.setattr(sys, "argv", ["dmarl", "reconstruct", str(rec)])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "holds no pictures" in err and "Traceback" not in err


def test_folder_without_all_and_bad_mode_are_refused(tmp_path: Path) -> None:
    r = runner.invoke(app, ["reconstruct", str(tmp_path)])
    assert isinstance(r.exception, ReconstructionError) and "add --all" in str(r.exception)
    r = runner.invoke(app, ["reconstruct", str(tmp_path / "x.mcap"), "--poses", "guess"])
    assert isinstance(r.exception, ReconstructionError) and "bad --poses" in str(r.exception)
    r = runner.invoke(app, ["reconstruct", str(tmp_path), "--all"])
    assert isinstance(r.exception, ReconstructionError) and "no .mcap recordings" in str(r.exception)
    r = runner.invoke(app, ["reconstruct", str(tmp_path), "--all", "--matcher", "fastest"])
    assert isinstance(r.exception, ReconstructionError) and "bad --matcher" in str(r.exception)
    for opt in ("--threads", "--jobs"):  # a range typer checks: a usage error, exit 2, as elsewhere
        r = runner.invoke(app, ["reconstruct", str(tmp_path), "--all", opt, "0"])
        assert r.exit_code == 2 and "0 is not in the range x>=1" in r.output, r.output
    for opt, value in (("--engine", "ray"), ("--jobs", "2")):  # --all's options, given without it
        r = runner.invoke(app, ["reconstruct", str(tmp_path / "x.mcap"), opt, value])
        assert isinstance(r.exception, ReconstructionError) and "add --all" in str(r.exception)


@pytest.mark.parametrize("tau", ["inf", "nan", "0", "-0.02"])
def test_a_tau_that_is_not_a_positive_finite_distance_is_refused(tmp_path: Path, tau: str) -> None:
    """--tau inf was taken: every score read 1.000 and the summary's JSON held Infinity,
    which strict JSON readers refuse."""
    for args in ([str(tmp_path / "x.mcap")], [str(tmp_path), "--all"]):
        r = runner.invoke(app, ["reconstruct", *args, "--tau", tau])
        assert isinstance(r.exception, ReconstructionError) and "bad --tau" in str(r.exception), r.output
    with pytest.raises(ReconstructionError, match="bad --tau"):
        rebuild_recording(tmp_path / "x.mcap", tau_m=float(tau))


def test_free_poses_align_to_the_recorded_centres(tmp_path: Path) -> None:
    # one face of the tiny scene, rendered directly: incremental SfM, then Umeyama alignment
    cfg = preset("tiny")
    scene = build_scene(cfg)
    cache = ViewCache(cfg, scene)
    images = []
    for r in range(cfg.grid.rows):
        for c in range(cfg.grid.cols):
            img, pose = cache.get("+x", (r, c))
            images.append(
                ImageInput(name=f"{r}{c}.png", rgb=np.array(img), pose=pose, face="+x", cell=(r, c))
            )
    cam = cfg.camera
    k = Intrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    res = reconstruct(images, k, tmp_path / "free", ReconOptions(poses="free", dense="off"))
    assert res.poses == "free" and res.models >= 1 and res.aligned
    assert res.center_errors and res.center_errors[0]["median_m"] < 0.05


def test_depth_prior_is_exact_on_a_plane_and_voxels_merge() -> None:
    from dmarl.recon import mvs

    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 100, size=(400, 2))
    inv_z = 0.3 + 0.002 * uv[:, 0] - 0.001 * uv[:, 1]  # a plane: 1/z affine in (u, v)
    rows, cols = np.arange(1, 100, 3), np.arange(1, 100, 3)
    got = mvs.prior_inverse_depth(uv, inv_z, rows, cols, max_edge=40.0)
    cc, rr = np.meshgrid(cols + 0.5, rows + 0.5)
    want = 0.3 + 0.002 * cc - 0.001 * rr
    inside = np.isfinite(got)
    assert inside.mean() > 0.8
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-9)
    assert np.all(np.isnan(mvs.prior_inverse_depth(uv, inv_z, rows, cols, max_edge=1.0)))
    with pytest.raises(ValueError, match="an odd window"):
        mvs.DensifyOptions(window=4)  # the window is centred on its lattice point
    # the compiled rasterisation gives the same values, also off the plane
    bumpy = inv_z + rng.normal(0, 0.01, len(uv))
    np.testing.assert_array_equal(
        mvs.prior_inverse_depth(uv, bumpy, rows, cols, 40.0, compiled=True),
        mvs.prior_inverse_depth(uv, bumpy, rows, cols, 40.0),
    )
    xyz, rgb = mvs.merge_voxels(
        np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.5, 0.5, 0.5]]),
        np.array([[0, 0, 0], [100, 100, 100], [7, 7, 7]], dtype=np.uint8),
        0.01,
    )
    assert len(xyz) == 2
    np.testing.assert_allclose(xyz[0], [0.002, 0.002, 0.002])
    assert rgb[0].tolist() == [50, 50, 50]


def test_compiled_depth_search_gives_the_numpy_densifier_points(
    tiny_rec: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The numba kernel and the numpy loop search the same depths the same way: the same
    dense points to rounding (a point or two may fall on the other side of a threshold)."""
    from dmarl.recon import mvs

    rec, _ = tiny_rec
    seen: list[tuple[Any, Any]] = []
    real = mvs.densify

    def capture(*a: Any, **k: Any) -> Any:
        seen.append((a, k))
        return real(*a, **k)

    monkeypatch.setattr(mvs, "densify", capture)
    rebuild_recording(
        shutil.copy(rec, tmp_path / "t.mcap"), options=ReconOptions(dense="cpu"), tau_m=TINY_TAU_M
    )
    (a, k) = seen[0]
    clouds = {c: real(*a, **{**k, "compiled": c})[0] for c in (True, False)}
    assert len(clouds[False]) > 1000
    keys = {c: {tuple(p) for p in np.round(xyz / 1e-5).astype(np.int64)} for c, xyz in clouds.items()}
    assert len(keys[True] ^ keys[False]) <= 0.002 * len(keys[False])


def test_the_summary_gives_every_camera_error_in_mm(capsys: pytest.CaptureFixture[str]) -> None:
    """The centre-alignment residual was printed as `median 0.000234... m` beside pose errors
    in mm; now both are in mm."""
    from dmarl.commands.recon import _print_summary

    summary: dict[str, Any] = {
        "recording": "r.mcap",
        "choice": "known poses",
        "pictures": 18,
        "captures": 18,
        "registered": 18,
        "points": 900,
        "mean_reprojection_error_px": 0.5,
        "mean_track_length": 3.0,
        "connected": True,
        "model_sizes": [18],
        "pairs_matched": 40,
        "pairs_verified": 38,
        "models": 1,
        "center_error": [{"model": 0, "median_m": 0.000234567, "max_m": 0.0125, "cameras": 18}],
        "pose_error": {"cameras": 18, "position_mean_m": 0.0021, "rotation_mean_deg": 0.01},
        "logged_pose_error": {"cameras": 18, "position_mean_m": 0.002, "rotation_mean_deg": 0.01},
        "seconds": {"total": 1.0},
        "cpu_seconds": {},
        "dense": "off",
        "project": "p",
        "ply": "p.ply",
        "cloud_points": 900,
    }
    _print_summary(summary)
    out = capsys.readouterr().out
    assert "median 0.23 mm, max 12.5 mm over 18 cameras" in out, out
    assert "position mean 2.10 mm" in out and " m," not in out.replace(" mm,", "")


def test_a_file_where_the_model_folder_goes_is_one_line_saying_what_to_do(tmp_path: Path) -> None:
    """A file of the model folder's name (or --out naming a file) said only 'File exists' /
    'Not a directory'; both files stay as they were."""
    golden = Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap"
    rec = tmp_path / "tiny.mcap"
    shutil.copy(golden, rec)
    in_place = tmp_path / "tiny.colmap"
    in_place.write_bytes(b"someone's file")
    r = CliRunner().invoke(app, ["reconstruct", str(rec)])
    assert r.exit_code == 1 and isinstance(r.exception, ReconstructionError), r.output
    assert f"{in_place} is a file, not a folder: move it away, or give --out another folder" in str(
        r.exception
    )
    r = CliRunner().invoke(app, ["reconstruct", str(rec), "--out", str(rec)])
    assert r.exit_code == 1 and f"{rec} is a file, not a folder" in str(r.exception), r.output
    assert in_place.read_bytes() == b"someone's file" and rec.read_bytes() == golden.read_bytes()


@pytest.mark.parametrize("summary", [b"\xff\xfe not UTF-8", b"[1, 2]", b"42"])
def test_a_damaged_summary_means_not_up_to_date_not_a_traceback(tmp_path: Path, summary: bytes) -> None:
    """A .recon.json that was not UTF-8 text ended `reconstruct --all` and `view` in a
    UnicodeDecodeError traceback; one of other JSON (a list) in an AttributeError."""
    from dmarl.recon.batch import up_to_date
    from dmarl.recon.recording import built_from

    rec = tmp_path / "tiny.mcap"
    shutil.copy(Path(__file__).parent.parent / "recordings" / "golden" / "tiny_sweep_s1.mcap", rec)
    outputs = Outputs.beside(rec)
    (outputs.project / "sparse" / "0").mkdir(parents=True)
    outputs.ply.write_bytes(b"ply\n")
    outputs.summary.write_bytes(summary)
    assert up_to_date(rec, outputs, ReconOptions(), 0.02) is False
    assert built_from(rec, outputs.summary) is None
