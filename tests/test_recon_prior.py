"""Commanded poses: the simulator logs where a drone was sent while rendering where it was
(``scene.log_commanded_pose``), and ``reconstruct`` refines such poses (``--poses prior``).

The tests fly paper-boxes-real (3 cm, 1 degree of jitter, commanded poses logged) with one
drone: 9 pictures of one face. (On ``tiny``'s 160x120 pictures SfM itself is off by about 2
degrees, more than the jitter, so refining cannot be shown there.) The two-drone figures are
in docs/reconstruct.md (tools/bench_prior_poses.py).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dmarl import config as c
from dmarl.core.geometry import Pose
from dmarl.errors import ConfigError
from dmarl.learning.policies import load_policy
from dmarl.log.events import Capture
from dmarl.log.mcap_io import RecordingWriter, open_recording
from dmarl.mission import Mission, recording_metadata
from dmarl.recon import scoring, truth
from dmarl.recon.data import ImageInput, ReconOptions
from dmarl.recon.plan import choose_modes
from dmarl.recon.recording import load_pictures, rebuild_recording
from dmarl.replay.replayer import replay
from dmarl.world.viewcache import ViewCache
from dmarl.world.viewpoints import viewpoint_pose


def _commanded() -> c.MissionConfig:
    """paper-boxes-real with one drone (9 pictures of one face): small enough for a test."""
    real = c.preset("paper-boxes-real")
    return real.replace(drones=real.drones[:1], seed=1)


def _fly(cfg: c.MissionConfig, path: Path) -> Path:
    pol = load_policy("sweep", cfg, seed=cfg.seed)
    with RecordingWriter(path, recording_metadata(cfg, pol)) as w:
        Mission(cfg, pol, sink=w).run(1)
    return path


@pytest.fixture(scope="module")
def commanded_rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _fly(_commanded(), tmp_path_factory.mktemp("prior") / "commanded.mcap")


# ----------------------------------------------------------------------------- config


def test_the_option_is_written_only_when_on_and_checked() -> None:
    assert "log_commanded_pose" not in c.to_dict(c.preset("tiny"))["scene"], "old configs read as before"
    real = c.preset("paper-boxes-real")
    assert c.to_dict(real)["scene"]["log_commanded_pose"] is True
    assert c.from_recorded_dict(c.to_dict(real)) == real
    with pytest.raises(ConfigError, match=r"scene\.log_commanded_pose"):
        c.from_dict({"preset": "tiny", "scene": {"log_commanded_pose": True, "jitter_variants": 1}})
    with pytest.raises(ConfigError, match=r"scene\.log_commanded_pose"):
        c.from_dict({"scene": {"log_commanded_pose": True, "pose_jitter_m": 0.0, "pose_jitter_deg": 0.0}})


# ----------------------------------------------------------------------------- simulator


def test_logged_poses_are_commanded_and_the_truth_is_recomputed(commanded_rec: Path) -> None:
    cfg = _commanded()
    views = ViewCache(cfg, store=None)
    caps = [e for e in open_recording(commanded_rec).events() if isinstance(e, Capture)]
    assert caps and all(e.variant >= 1 for e in caps), "every visit, the first too, is jittered"
    for e in caps:
        want = viewpoint_pose(cfg, views.scene, e.face, (e.row, e.col))
        np.testing.assert_array_equal(e.pose.translation, want.translation)
        np.testing.assert_array_equal(e.pose.rotation, want.rotation)
    pics = load_pictures(commanded_rec)
    true = truth.true_poses(cfg, pics.images)
    moved = [
        np.linalg.norm(t.translation - im.pose.translation)
        for im, t in zip(pics.images, true, strict=True)
        if im.pose
    ]
    assert min(moved) > 0 and max(moved) < 6 * cfg.scene.pose_jitter_m * np.sqrt(3)
    for im, t in zip(pics.images, true, strict=True):
        np.testing.assert_array_equal(t.translation, views.pose(im.face, im.cell, im.variant).translation)


def test_a_commanded_pose_recording_verifies(commanded_rec: Path) -> None:
    result = replay(open_recording(commanded_rec), verify=True)
    assert result.verify is not None and result.verify.ok, result.verify


# ----------------------------------------------------------------------------- the choice


def _image(name: str, prior: bool) -> ImageInput:
    pose = Pose(np.eye(3), np.zeros(3))
    return ImageInput(name=name, rgb=np.zeros((4, 4, 3), np.uint8), pose=pose, pose_is_prior=prior)


def test_auto_picks_prior_for_commanded_poses_and_known_otherwise(
    commanded_rec: Path, tmp_path: Path
) -> None:
    priors = [_image(f"{i}.png", True) for i in range(5)]
    poses, pairs, why = choose_modes(priors, ReconOptions())
    assert (poses, pairs) == ("prior", "exhaustive") and "where the drones were sent" in why
    # what the pipeline does with them (no bundle adjustment from the priors: docs/reconstruct.md)
    assert "aligned to the poses' centres and orientations" in why and "bundle" not in why
    assert choose_modes(priors, ReconOptions(poses="known"))[0] == "known", "asked: trusted"
    assert choose_modes([_image(f"{i}.png", False) for i in range(5)], ReconOptions())[0] == "known"
    pics = load_pictures(commanded_rec)
    assert pics.commanded and pics.simulated and all(im.pose_is_prior for im in pics.images)
    assert choose_modes(pics.images, ReconOptions())[0] == "prior"
    plain = load_pictures(_fly(c.preset("tiny").replace(seed=1), tmp_path / "plain.mcap"))
    assert not plain.commanded and not any(im.pose_is_prior for im in plain.images)
    assert choose_modes(plain.images, ReconOptions())[0] == "known"
    # a recording of a real link: the same events, the config naming a Bebop for one drone
    rec = open_recording(tmp_path / "plain.mcap")
    meta = dict(rec.metadata)
    data = json.loads(meta["config_json"])
    data["drones"][0]["link"] = "bebop"
    meta["config_json"] = json.dumps(data)
    with RecordingWriter(tmp_path / "bebop.mcap", meta, rec.attachments, fsync=False) as w:
        for e in rec.events():
            w.write(e)
            w.flush_step()
    real = load_pictures(tmp_path / "bebop.mcap")
    assert real.commanded and not real.simulated
    assert choose_modes(real.images, ReconOptions())[0] == "prior"


# ----------------------------------------------------------------------------- pure parts


def test_pose_error_measures_position_and_angle() -> None:
    rot = Pose.from_quat_xyzw(
        np.array([0.0, 0.0, np.sin(np.radians(1.0)), np.cos(np.radians(1.0))]), np.zeros(3)
    )
    e = scoring.pose_error(
        np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
        np.stack([np.eye(3), rot.rotation]),
        np.array([[0.0, 0.0, 0.03], [1.0, 0.0, 0.0]]),
        np.stack([np.eye(3), np.eye(3)]),
    )
    assert e.cameras == 2 and e.position_max_m == pytest.approx(0.03)
    assert e.rotation_mean_deg == pytest.approx(1.0) and e.position_median_m == pytest.approx(0.015)


def test_aligning_to_priors_uses_the_orientations() -> None:
    rng = np.random.default_rng(4)
    n = 18
    model_c = np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.uniform(0, 0.2, n)], 1)
    model_r = np.stack([Pose.from_quat_xyzw(rng.normal(size=4), np.zeros(3)).rotation for _ in range(n)])
    true = scoring.Similarity(
        2.0, Pose.from_quat_xyzw(np.array([0.1, 0.2, 0.3, 0.9]), np.zeros(3)).rotation, np.ones(3)
    )
    true_c = true.apply(model_c)
    true_r = np.einsum("ij,njk->nik", true.rotation, model_r)
    exact = scoring.align_to_priors(model_c, model_r, true_c, true_r, 0.03, np.radians(1.0))
    np.testing.assert_allclose(exact.apply(model_c), true_c, atol=1e-9)
    angle_err: dict[str, list[float]] = {"umeyama": [], "both": []}
    for _ in range(20):
        noisy_c = true_c + rng.normal(0, 0.03, true_c.shape)
        noisy_r = np.stack([r @ _small_rotation(rng, np.radians(1.0)) for r in true_r])
        for name, sim in (
            ("umeyama", scoring.umeyama(model_c, noisy_c)),
            ("both", scoring.align_to_priors(model_c, model_r, noisy_c, noisy_r, 0.03, np.radians(1.0))),
        ):
            rel = sim.rotation.T @ true.rotation
            angle_err[name].append(np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))))
    assert np.mean(angle_err["both"]) < 0.6 * np.mean(angle_err["umeyama"])


def _small_rotation(rng: np.random.Generator, sigma: float) -> Any:
    from dmarl.core.geometry import rotation_about

    rv = rng.normal(0, sigma, 3)
    return rotation_about(rv / np.linalg.norm(rv), float(np.linalg.norm(rv)))


# ----------------------------------------------------------------------------- end to end


def test_prior_rebuild_refines_the_commanded_poses(commanded_rec: Path, tmp_path: Path) -> None:
    trusted = rebuild_recording(
        commanded_rec, tmp_path / "known", ReconOptions(poses="known", dense="off"), 0.1
    )
    refined = rebuild_recording(commanded_rec, tmp_path / "prior", ReconOptions(dense="off"), 0.1)
    assert trusted["poses"] == "known" and refined["poses"] == "prior"
    assert refined["registered"] == refined["pictures"]
    logged = refined["logged_pose_error"]
    assert trusted["pose_error"] == logged, "trusting the priors keeps their error"
    got = refined["pose_error"]
    assert got["position_mean_m"] < logged["position_mean_m"]
    assert got["rotation_mean_deg"] < logged["rotation_mean_deg"]
