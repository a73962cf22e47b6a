"""Known-pose matching: the fundamental matrix of two recorded poses, matches the poses
allow (epipolar band, in front of both cameras), pairing by view overlap, and rebuilds with
either SIFT extractor."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmarl.config import preset
from dmarl.core.geometry import Pose, intrinsics_matrix
from dmarl.errors import ReconstructionError
from dmarl.recon import guided
from dmarl.recon.data import ImageInput, Intrinsics, ReconOptions
from dmarl.recon.pipeline import choose_modes, reconstruct
from dmarl.world.viewcache import ViewCache
from dmarl.world.viewpoints import look_rotation

K = intrinsics_matrix(200.0, 200.0, 160.0, 120.0)
SIZE = (320, 240)


def project(pose: Pose, x: np.ndarray) -> np.ndarray:
    cam = (x - pose.translation) @ pose.rotation
    return (cam @ K.T)[:, :2] / cam[:, 2:3]


def two_views() -> tuple[Pose, Pose, np.ndarray]:
    a = Pose(look_rotation([0.0, 1.0, -0.3]), np.array([0.0, -3.0, 1.5]))
    b = Pose(look_rotation([0.2, 1.0, -0.3]), np.array([0.7, -3.1, 1.4]))
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -0.5, 0.0], [1, 0.5, 1.2], size=(200, 3))
    return a, b, pts


def test_true_correspondences_lie_on_their_epipolar_lines() -> None:
    a, b, pts = two_views()
    xa, xb = project(a, pts), project(b, pts)
    f = guided.fundamental(a, b, K)
    assert guided.epipolar_distance(xa, xb, f).max() < 1e-6
    za, zb = guided.ray_depths(xa, xb, a, b, K)
    np.testing.assert_allclose(za, ((pts - a.translation) @ a.rotation)[:, 2], rtol=1e-9)
    np.testing.assert_allclose(zb, ((pts - b.translation) @ b.rotation)[:, 2], rtol=1e-9)


def test_only_matches_the_poses_allow_are_kept() -> None:
    a, b, pts = two_views()
    xa, xb = project(a, pts), project(b, pts)
    f = guided.fundamental(a, b, K)
    line = np.c_[xa, np.ones(len(xa))] @ f.T  # epipolar lines in b
    normal = line[:, :2] / np.hypot(line[:, 0], line[:, 1])[:, None]
    xb_off = xb.copy()
    xb_off[:50] += 3.0 * normal[:50]  # 3 px off the line
    xb_off[50:100] += 1.0 * normal[50:100]  # 1 px off: within a 2 px band
    behind = pts[100:120] + 2.5 * (pts[100:120] - a.translation)  # same rays, but...
    behind = 2 * a.translation - behind  # ...mirrored behind camera a
    xa_b, xb_b = project(a, behind), project(b, behind)
    allx_a = np.concatenate([xa, xa_b])
    allx_b = np.concatenate([xb_off, xb_b])
    matches = np.c_[np.arange(len(allx_a)), np.arange(len(allx_a))]
    kept = guided.allowed_matches(matches, allx_a, allx_b, a, b, K, band_px=2.0)
    kept_set = set(kept[:, 0].tolist())
    assert kept_set.isdisjoint(range(50))
    assert set(range(50, 200)) <= kept_set
    assert kept_set.isdisjoint(range(200, 220)), "points behind a camera are refused"
    assert guided.allowed_matches(np.zeros((0, 2)), xa, xb, a, b, K, 2.0).shape == (0, 2)


def test_view_overlap_and_pairs() -> None:
    a, _, _ = two_views()
    assert guided.view_overlap(a, a, K, SIZE, 3.0) == 1.0
    away = Pose(look_rotation([0.0, -1.0, -0.3]), a.translation)
    assert guided.view_overlap(a, away, K, SIZE, 3.0) == 0.0
    side = Pose(look_rotation([1.0, 0.0, -0.3]), np.array([-3.0, 0.0, 1.5]))  # 90 degrees round
    wide = guided.view_overlap(a, side, K, SIZE, 3.0)
    assert wide > 0.2 and guided.view_overlap(a, side, K, SIZE, 3.0, max_angle_deg=40.0) < 0.2 * wide
    row = [Pose(a.rotation, a.translation + np.array([0.5 * i, 0.0, 0.0])) for i in range(10)]
    every = guided.overlap_pairs(row, K, SIZE, [3.0] * 10, 0.3)
    capped = guided.overlap_pairs(row, K, SIZE, [3.0] * 10, 0.3, neighbors=2)
    assert (0, 1) in capped and (4, 5) in capped and (0, 9) not in capped
    assert set(capped) <= set(every) and len(capped) <= 2 * 10 < len(every)


def test_known_poses_with_viewing_distances_pair_by_overlap() -> None:
    pose = Pose(np.eye(3), np.zeros(3))
    pics = [
        ImageInput(f"{i}.png", rgb=np.zeros((4, 4, 3), np.uint8), pose=pose, depth_m=2.0) for i in range(5)
    ]
    p, q, why = choose_modes(pics, ReconOptions())
    assert (p, q) == ("known", "overlap") and "overlap" in why
    bare = [ImageInput(f"{i}.png", rgb=np.zeros((4, 4, 3), np.uint8), pose=pose) for i in range(5)]
    with pytest.raises(ReconstructionError, match="viewing distance"):
        choose_modes(bare, ReconOptions(pairs="overlap"))


@pytest.mark.parametrize("extractor", ["opencv", "colmap"])
def test_both_extractors_rebuild_a_face_with_known_poses(extractor: str, tmp_path: Path) -> None:
    cfg = preset("tiny")
    cache = ViewCache(cfg)
    images = []
    for r in range(cfg.grid.rows):
        for c in range(cfg.grid.cols):
            img, pose = cache.get("+x", (r, c))
            images.append(ImageInput(f"{r}{c}.png", rgb=np.array(img), pose=pose, face="+x", depth_m=2.8))
    cam = cfg.camera
    k = Intrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    res = reconstruct(images, k, tmp_path / "m", ReconOptions(extractor=extractor, dense="off"))  # type: ignore[arg-type]
    assert res.poses == "known" and res.pairs == "overlap"
    assert res.registered == len(images) and res.points > 100
    assert res.mean_reprojection_error_px < 1.0
